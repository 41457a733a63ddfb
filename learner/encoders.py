"""The paper's image encoder, shared by every network that reads cameras (reward models, the agent).

Per camera: strided conv stages with residual blocks, then spatial-softmax keypoints (Sec. II-D and
II-E of the reward-sketching paper); vectors (proprioception) through linear -> layer norm -> tanh.
It lives at `learner/`, beside both its users (the D4PG agent's networks, `learner.d4pg.networks`, and
the reward models, `reward_service.networks`), so that one definition keeps parameter names (and so
safetensors files) identical everywhere. Its settings are checked, without torch, by
`learner.d4pg.config.check_camera_encoder`.
"""

from __future__ import annotations

import torch
from torch import nn


def vector_embedding(in_dim: int, out_dim: int) -> nn.Sequential:
    """linear -> layer norm -> tanh, the paper's proprioception embedding."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.Tanh())


class ResidualBlock(nn.Module):
    """Pre-activation residual block: x + conv(relu(conv(relu(x))))."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(torch.relu(self.conv1(torch.relu(x))))


class SpatialSoftmax(nn.Module):
    """Keypoints: softmax over each channel's H x W logits, then the expected (x, y) in [-1, 1].

    (B, C, H, W) logits -> (B, 2C) as (x_0, y_0, x_1, y_1, ...). In training mode U[-noise, noise] is
    added to the logits first (Sec. III); in eval mode the layer is deterministic.
    """

    def __init__(self, noise: float) -> None:
        super().__init__()
        self.noise = noise

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        b, c, h, w = logits.shape
        if self.training and self.noise > 0:
            logits = logits + torch.empty_like(logits).uniform_(-self.noise, self.noise)
        attention = torch.softmax(logits.reshape(b, c, h * w), dim=-1).reshape(b, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=logits.device, dtype=logits.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=logits.device, dtype=logits.dtype)
        x = (attention.sum(dim=2) * xs).sum(dim=-1)  # (B, C): marginal over rows, then E[x]
        y = (attention.sum(dim=3) * ys).sum(dim=-1)  # (B, C)
        return torch.stack((x, y), dim=-1).reshape(b, 2 * c)


class CameraEncoder(nn.Module):
    """uint8 (B, H, W, 3) image -> (B, 2 * keypoints): strided conv stages with residual blocks, keypoints."""

    def __init__(self, channels: tuple[int, ...], keypoints: int, noise: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for ch in channels:
            layers += [nn.Conv2d(in_ch, ch, 3, stride=2, padding=1), ResidualBlock(ch)]
            in_ch = ch
        layers += [nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.keypoint_logits = nn.Conv2d(in_ch, keypoints, 1)
        self.spatial_softmax = SpatialSoftmax(noise)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = image.permute(0, 3, 1, 2).to(torch.float32) / 255.0  # (B, 3, H, W) in [0, 1]
        return self.spatial_softmax(self.keypoint_logits(self.trunk(x)))
