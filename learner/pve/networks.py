"""The pre-trained vision encoder's networks: one ResNet-style encoder shared by every camera, a decoder
shared by segmentation, depth and object auto-encoding up to their single-layer heads, and an MLP that
regresses the scene's state from all cameras' features (chapter 6, "Architecture").

    model = PveModel(EncoderConfig(cameras=("front_left", "wrist")))
    features = model.encode(images)               # uint8 (B, H, W, 3), any H, W -> (B, feature_dim)
    state = model.image_state(observations)       # {camera: (B, H, W, 3)} -> (B, cameras x feature_dim)
    out = model(rgb)                              # uint8 (B, K, 3, S, S) -> features, decodings, state

Trained from scratch (the thesis fine-tunes an ImageNet ResNet-50; this one is sized for a CPU). The
residual block is the project's (`learner.encoders.ResidualBlock`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learner.encoders import ResidualBlock
from learner.pve.config import EncoderConfig


def resize_rgb(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, size, size) in [0, 1], by area averaging."""
    x = images.permute(0, 3, 1, 2).to(torch.float32) / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="area")
    return x


def resize_labels(labels: torch.Tensor, size: int) -> torch.Tensor:
    """(N, H, W) depth or classes -> (N, size, size) of the same dtype, by nearest pixel (no mixed labels)."""
    if labels.shape[-2:] == (size, size):
        return labels
    out = F.interpolate(labels.unsqueeze(1).to(torch.float32), size=(size, size), mode="nearest-exact")
    return out.squeeze(1).to(labels.dtype)


class ImageEncoder(nn.Module):
    """float (N, 3, S, S) in [0, 1] -> (N, feature_dim): stride-2 conv + residual blocks per stage, then
    the last (S / 2^stages)^2 map flattened through linear -> layer norm (positions survive: no pooling)."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.image_size = config.image_size
        layers: list[nn.Module] = []
        in_ch = 3
        for ch in config.channels:
            layers.append(nn.Conv2d(in_ch, ch, 3, stride=2, padding=1))
            layers += [ResidualBlock(ch) for _ in range(config.blocks)]
            in_ch = ch
        layers.append(nn.ReLU())
        self.trunk = nn.Sequential(*layers)
        side = config.image_size // 2 ** len(config.channels)
        self.project = nn.Linear(in_ch * side * side, config.feature_dim)
        self.norm = nn.LayerNorm(config.feature_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.project(self.trunk(x).flatten(1)))

    def encode(self, images: torch.Tensor | np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) images of one camera (any size; resized as in training) -> (B, feature_dim)."""
        if isinstance(images, np.ndarray) and not images.flags.writeable:
            images = images.copy()  # torch wants writable memory (stored episodes' arrays are read-only)
        images = torch.as_tensor(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != torch.uint8:
            raise ValueError(f"expected uint8 (B, H, W, 3) images, got {images.dtype} {tuple(images.shape)}")
        rgb = (resize_rgb(images, self.image_size) * 255.0).round()  # the uint8 grid training saw
        return self(rgb / 255.0)


class ImageDecoder(nn.Module):
    """(N, feature_dim) -> segmentation logits (N, C, S, S), depth (N, S, S) metres, RGB (N, 3, S, S) in [0, 1].

    Linear to the encoder's last map, then per stage (reversed) a residual block and a x2 nearest upsample
    with a 3x3 conv; the three objectives share all of it but their single 3x3 conv heads."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        widths = config.channels[::-1]
        self.side = config.image_size // 2 ** len(widths)
        self.widths = widths
        self.expand = nn.Linear(config.feature_dim, widths[0] * self.side * self.side)
        layers: list[nn.Module] = []
        for ch, out_ch in zip(widths, widths[1:] + (widths[-1],)):
            layers += [ResidualBlock(ch), nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(ch, out_ch, 3, padding=1)]
        layers.append(nn.ReLU())
        self.trunk = nn.Sequential(*layers)
        self.segmentation_head = nn.Conv2d(widths[-1], config.num_classes, 3, padding=1)
        self.depth_head = nn.Conv2d(widths[-1], 1, 3, padding=1)
        self.rgb_head = nn.Conv2d(widths[-1], 3, 3, padding=1)
        with torch.no_grad():
            self.depth_head.bias.fill_(config.depth_clip_m / 3)  # start near the cage's distances, not at 0 m

    def forward(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.expand(features).reshape(-1, self.widths[0], self.side, self.side)
        x = self.trunk(x)
        return {"segmentation": self.segmentation_head(x), "depth": self.depth_head(x).squeeze(1),
                "rgb": torch.sigmoid(self.rgb_head(x))}


STATE_STD_FLOOR = 0.01
"""Smallest std the regression target is divided by: a dimension nearly constant in training (an object
at rest: velocities of 1e-5 m/s) would otherwise turn a validation frame's millimetre into hundreds of
standard deviations. 0.01 is a centimetre, a centimetre per second, a hundredth of a quaternion unit."""


class PveModel(nn.Module):
    """The encoder, the shared decoder and the state-regression MLP, with the regression target's
    standardisation (buffers, fitted on the training frames)."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ImageEncoder(config)
        self.decoder = ImageDecoder(config)
        k, d = len(config.cameras), config.regression_dim
        self.regression = nn.Sequential(nn.Linear(k * config.feature_dim, config.regression_hidden), nn.ReLU(),
                                        nn.Linear(config.regression_hidden, d))
        self.register_buffer("state_mean", torch.zeros(d))
        self.register_buffer("state_std", torch.ones(d))

    def fit_state_normalization(self, states: np.ndarray) -> None:
        """Standardise the regression target with (N, D) training states' mean and std (at least STATE_STD_FLOOR)."""
        states = torch.as_tensor(np.asarray(states, np.float32))
        self.state_mean.copy_(states.mean(dim=0))
        self.state_std.copy_(states.std(dim=0, unbiased=False).clamp(min=STATE_STD_FLOOR))

    def standardize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def forward(self, rgb: torch.Tensor) -> dict[str, torch.Tensor]:
        """rgb uint8 (B, K, 3, S, S), K = len(cameras) in config order, already resized ->
        features (B, K, F), segmentation (B, K, C, S, S), depth (B, K, S, S), rgb (B, K, 3, S, S),
        state (B, D) standardised (see `predict_state` for its units)."""
        b, k = rgb.shape[:2]
        features = self.encoder(rgb.flatten(0, 1).to(torch.float32) / 255.0)  # (B*K, F)
        decoded = self.decoder(features)
        out = {name: value.reshape(b, k, *value.shape[1:]) for name, value in decoded.items()}
        out["features"] = features.reshape(b, k, -1)
        out["state"] = self.regression(features.reshape(b, -1))
        return out

    def encode(self, images: torch.Tensor | np.ndarray) -> torch.Tensor:
        """uint8 (B, H, W, 3) images of one camera (any size; resized as in training) -> (B, feature_dim)."""
        return self.encoder.encode(images)

    def image_state(self, observations: Mapping[str, torch.Tensor | np.ndarray]) -> torch.Tensor:
        """{camera: uint8 (B, H, W, 3)} -> (B, len(cameras) x feature_dim): the thesis's s~_image."""
        missing = [c for c in self.config.cameras if c not in observations]
        if missing:
            raise ValueError(f"observations lack the encoder's cameras {missing}")
        return torch.cat([self.encode(observations[c]) for c in self.config.cameras], dim=-1)

    def predict_state(self, rgb: torch.Tensor) -> torch.Tensor:
        """rgb as `forward` -> (B, D) regressed state in the streams' own units."""
        return self(rgb)["state"] * self.state_std + self.state_mean
