"""End-to-end pixel SAC: the thesis's "SAC-Demo (end to end)" baseline of Table 6.1, against which SAC-PVE's
frozen pre-trained encoder is measured.

The agent trains its own convolutional encoder of the cameras from the critic's loss, as pixel SAC does
(SAC-AE, Yarats et al. 2019; DrQ, Kostrikov et al. 2020): the twin critics share the encoder and their TD
loss's gradient trains it; the actor reads the same encoder's features detached, so its loss never reaches
the encoder; the target critics read a Polyak-averaged target copy of it (the critics' tau). Its input is
the cameras' features, then the robot's proprio (normalised as the state agent's features are): SAC-PVE's
layout, with an encoder that learns instead of a frozen one.

    frames = PixelFrames(("front_left", "wrist"), image_size=64)      # obs -> uint8 (K, 3, S, S)
    learner = PixelLearner(config, obs_dim=18, action_dim=7)          # config.pixels: SAC, not SAIL
    action = learner.act(proprio_features, explore=True, frames=frames(obs))
    metrics = learner.update(sample)    # a replay.Sample with frames, next_frames, n_frames

The replay holds the frames as uint8 at the encoder's input size (`ReplayBuffer(frame_shape=...)`), resized
once, when the observation arrives, as the vision encoder resizes them (`learner.pve.networks.resize_rgb`),
so both agents see the same pictures. In one process only: the weights are not broadcast to actors.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from learner.online.config import OnlineConfig
from learner.online.replay import ReplayBuffer, Sample
from learner.online.sac import OnlineLearner, _adam
from learner.pve.networks import resize_rgb


class PixelEncoder(nn.Module):
    """uint8 frames (B, K, 3, S, S) -> float32 (B, K x feature_dim) in (-1, 1): every camera through the same
    trunk of stride-2 3x3 convolutions with ReLUs, flattened, then linear -> layer norm -> tanh (SAC-AE's head)."""

    def __init__(self, cameras: int, image_size: int, channels: tuple[int, ...], feature_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for ch in channels:
            layers += [nn.Conv2d(in_ch, ch, 3, stride=2, padding=1), nn.ReLU()]
            in_ch = ch
        self.trunk = nn.Sequential(*layers)
        side = image_size // 2 ** len(channels)
        self.head = nn.Sequential(nn.Linear(in_ch * side * side, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.cameras, self.feature_dim = cameras, feature_dim

    @property
    def dim(self) -> int:
        return self.cameras * self.feature_dim

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        b, k = frames.shape[:2]
        x = frames.flatten(0, 1).to(torch.float32) / 255.0  # (B*K, 3, S, S)
        return self.head(self.trunk(x).flatten(1)).reshape(b, k * self.feature_dim)


def pixel_encoder(config: OnlineConfig) -> PixelEncoder:
    return PixelEncoder(len(config.pixel_camera_names), config.pixel_image_size, config.pixel_channels,
                        config.pixel_feature_dim)


def frame_shape(config: OnlineConfig) -> tuple[int, int, int, int]:
    """One observation's frames in the pixel replay: (K, 3, S, S)."""
    return (len(config.pixel_camera_names), 3, config.pixel_image_size, config.pixel_image_size)


class PixelFrames:
    """obs {camera: uint8 (H, W, 3), ...} -> uint8 (K, 3, S, S): the cameras' frames, in order, resized to S x S
    by area averaging and rounded back to uint8, exactly as the vision encoder resizes its input."""

    def __init__(self, cameras: tuple[str, ...], image_size: int) -> None:
        self.cameras, self.image_size = tuple(cameras), int(image_size)

    @classmethod
    def of(cls, config: OnlineConfig) -> PixelFrames:
        return cls(config.pixel_camera_names, config.pixel_image_size)

    def __call__(self, obs: dict) -> np.ndarray:
        missing = [c for c in self.cameras if c not in obs]
        if missing:
            raise KeyError(f"the observation lacks the pixel agent's cameras {missing}")
        # each camera alone: they differ in size (front_left 80 x 128, wrist 96 x 128)
        resized = [resize_rgb(torch.as_tensor(np.asarray(obs[c]))[None], self.image_size) for c in self.cameras]
        return (torch.cat(resized) * 255.0).round().to(torch.uint8).numpy()  # (K, 3, S, S)


class PixelLearner(OnlineLearner):
    """`OnlineLearner`'s SAC on [the encoder's features of the frames, normalised proprio]; `obs_dim` is the
    proprio's width (what the replay's vectors and the normaliser hold), the networks' input is wider by the
    encoder's K x feature_dim. The critic optimiser steps the encoder with the critics (its gradient clipped
    with theirs); L2 applies to the critics' and actor's matrices, not the encoder's."""

    def __init__(self, config: OnlineConfig, obs_dim: int, action_dim: int) -> None:
        if not config.pixels:
            raise ValueError("PixelLearner needs a config with pixels on")
        encoder_dim = len(config.pixel_camera_names) * config.pixel_feature_dim
        super().__init__(config, encoder_dim + obs_dim, action_dim)  # seeds torch, builds actor and critics
        self.encoder = pixel_encoder(config)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        self.critic_opt = _adam(list(self.critics.parameters()) + list(self.encoder.parameters()), config.critic_lr)
        self._critic_params = list(self.critics.parameters()) + list(self.encoder.parameters())
        self._polyak_targets.append(list(self.target_encoder.parameters()))
        self._polyak_online.append(list(self.encoder.parameters()))
        self.obs_mean, self.obs_std = torch.zeros(obs_dim), torch.ones(obs_dim)

    def _act_input(self, features: np.ndarray, frames: np.ndarray | None) -> torch.Tensor:
        if frames is None:
            raise ValueError("the pixel agent acts on its cameras' frames")
        return torch.cat((self.encoder(torch.as_tensor(frames)[None]), self._norm(features).reshape(1, -1)), dim=-1)

    def _inputs(self, sample: Sample, use_n: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if sample.frames is None:
            raise ValueError("the pixel agent's batches need frames (a replay built with frame_shape)")
        obs = torch.cat((self.encoder(torch.as_tensor(sample.frames)), self._norm(sample.obs)), dim=-1)
        with torch.no_grad():
            both = use_n
            next_frames = torch.as_tensor(np.concatenate((sample.next_frames, sample.n_frames)) if both else sample.next_frames)
            proprio = self._norm(np.concatenate((sample.next_obs, sample.n_obs)) if both else sample.next_obs)
            actor_obs = torch.cat((self.encoder(next_frames), proprio), dim=-1)
            critic_obs = torch.cat((self.target_encoder(next_frames), proprio), dim=-1)
        return obs, actor_obs, critic_obs

    def actor_config(self, features):
        raise NotImplementedError("the end-to-end pixel agent runs in one process: its weights are not broadcast")

    def actor_safetensors(self, features):
        raise NotImplementedError("the end-to-end pixel agent runs in one process: its weights are not broadcast")


def make_learner(config: OnlineConfig, obs_dim: int, action_dim: int) -> OnlineLearner:
    """The pixel learner for a `pixels` config, else the state / SAC-PVE one."""
    return (PixelLearner if config.pixels else OnlineLearner)(config, obs_dim, action_dim)


def make_buffer(config: OnlineConfig, obs_dim: int, action_dim: int) -> ReplayBuffer:
    """A replay for `config`: with `pixels` it holds each transition's uint8 frames of s and s' too."""
    return ReplayBuffer(obs_dim, action_dim, config.replay_capacity, prioritized=config.prioritized,
                        priority_exponent=config.priority_exponent, discount=config.discount,
                        frame_shape=frame_shape(config) if config.pixels else None)


def pixel_replay_memory(buffer: ReplayBuffer) -> dict:
    """Bytes per stored transition of a pixel replay, measured (every array it allocated / its capacity), and
    the part of it that is frames."""
    frames = buffer.frames.nbytes + buffer.next_frames.nbytes
    return {"pixels_bytes_per_transition": round(buffer.nbytes / buffer.capacity, 1),
            "frames_bytes_per_transition": round(frames / buffer.capacity, 1),
            "frame_row_bytes": int(np.prod(buffer.frame_shape)), "frame_shape": list(buffer.frame_shape)}
