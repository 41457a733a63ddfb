"""The four objectives of the pre-trained vision encoder (chapter 6, "Training the Encoder", eq. 6.1-6.5).

Every image loss looks hardest at the objects (the segmentation's object class), which are a tiny part of
each frame and which the agent needs most. With N images of H x W pixels, c the target class of a pixel,
w_c its class weight, I_obj the object mask and mu = 0.1:

    L_segmentation = 1/N sum_i 1/(HW) sum_(n,m) -w_c log softmax(logits_i(n, m))_c                (6.1)
    L_depth        = 1/N sum_i 1/(HW) || (D_i - D^_i) * ((1 - mu) I_obj + mu) ||_1                (6.2)
    L_auto-enc     = 1/N sum_i 1/(HW) || (Im_i - Im^_i) * I_obj ||_2^2   (RGB in [0, 1], 3 channels) (6.3)
    L_regression   = 1/N sum_i || s_i - s^_i ||_2^2                                                (6.4)
    L_total        = L_regression + l_rgb L_auto-enc + l_depth L_depth + l_segm L_segmentation    (6.5)

Two choices the thesis leaves open: each image's sum over pixels is divided by its pixel count, so the
lambdas do not change with image size (a constant factor the lambdas absorb; eq. 6.1 as printed also
has no 1/N, which would tie l_segm to the batch size); and the regression target is standardised per
dimension with the training frames' mean and std (positions in metres, velocities and quaternions differ
in scale), so L_regression is in squared standard deviations, summed over the target's dimensions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from learner.pve.config import EncoderConfig


def class_weights(config: EncoderConfig) -> torch.Tensor:
    """(C,) float32: 1 for every class, `object_weight` for the object class (the thesis: 10 vs 1)."""
    w = torch.ones(config.num_classes)
    w[config.object_class] = config.object_weight
    return w


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Eq. 6.1. logits (N, C, H, W), target (N, H, W) integer classes, weights (C,) -> scalar: the per-pixel
    weighted cross entropy, averaged over pixels and images (not renormalised by the weights' sum)."""
    ce = F.cross_entropy(logits, target.long(), weight=weights.to(logits), reduction="none")  # (N, H, W): w_c * -log p_c
    return ce.mean()


def depth_loss(pred: torch.Tensor, target: torch.Tensor, object_mask: torch.Tensor, mu: float) -> torch.Tensor:
    """Eq. 6.2. pred, target (N, H, W) metres, object_mask (N, H, W) bool -> scalar: the L1 error with
    object pixels weighted 1 and the rest mu, averaged over pixels and images."""
    weight = (1.0 - mu) * object_mask.to(pred) + mu
    return ((target - pred).abs() * weight).mean()


def auto_encoding_loss(pred: torch.Tensor, target: torch.Tensor, object_mask: torch.Tensor) -> torch.Tensor:
    """Eq. 6.3. pred, target (N, 3, H, W) in [0, 1], object_mask (N, H, W) bool -> scalar: the squared error of
    object pixels only, summed over channels, averaged over pixels and images."""
    masked = (target - pred) * object_mask.unsqueeze(1).to(pred)
    return masked.pow(2).sum(dim=1).mean()


def regression_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 6.4. pred, target (N, D) -> scalar: the squared L2 error summed over dimensions, mean over frames."""
    return (target - pred).pow(2).sum(dim=-1).mean()


def total_loss(losses: dict[str, torch.Tensor], config: EncoderConfig) -> torch.Tensor:
    """Eq. 6.5 from {"regression", "auto_encoding", "depth", "segmentation"}."""
    return (losses["regression"] + config.lambda_rgb * losses["auto_encoding"]
            + config.lambda_depth * losses["depth"] + config.lambda_segm * losses["segmentation"])


LOSS_NAMES = ("total", "regression", "auto_encoding", "depth", "segmentation")
"""The losses a training reports, in this order."""


def pve_losses(outputs: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], config: EncoderConfig) -> dict[str, torch.Tensor]:
    """All four losses and their total for a model's `outputs` (PveModel.forward) on a `batch`
    (LabelledFrames.batch): images of every camera count as separate images i."""
    seg = batch["segmentation"].flatten(0, 1)  # (B*K, S, S)
    mask = seg == config.object_class
    rgb = batch["rgb"].flatten(0, 1).to(torch.float32) / 255.0  # (B*K, 3, S, S)
    losses = {
        "regression": regression_loss(outputs["state"], batch["state"]),
        "auto_encoding": auto_encoding_loss(outputs["rgb"].flatten(0, 1), rgb, mask),
        "depth": depth_loss(outputs["depth"].flatten(0, 1), batch["depth"].flatten(0, 1), mask, config.depth_mu),
        "segmentation": segmentation_loss(outputs["segmentation"].flatten(0, 1), seg, class_weights(config)),
    }
    return {"total": total_loss(losses, config), **losses}
