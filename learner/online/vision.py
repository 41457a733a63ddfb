"""SAC-PVE's observations for the online learner: a pre-trained vision encoder (`learner.pve`), loaded,
checked and frozen, and what holding its features instead of frames saves in the replay.

    encoder = load_frozen_encoder("data/encoders/v1", cameras=(), proprio=robot_features)  # or EncoderRefused
    features = encoder(obs)            # float32 (K x F + P,): the cameras' features, then the robot's proprio
    memory = replay_memory(trainer.agent_buffer, obs, encoder)   # bytes per transition: features vs frames

Frozen: the file is loaded by `learner.pve.training.load_encoder`, with every check its files get; only its
image encoder is kept (the decoders and the regression head serve its training only); it is in eval mode,
no parameter of it requires a gradient, and it runs under inference mode (`networks.FrozenEncoder`). The
file's sha256 names the encoder in the features' description, so runs and checkpoints record which one.
"""

from __future__ import annotations

import os

import numpy as np

from learner.online.networks import FrozenEncoder, PixelFeatures, StateFeatures
from learner.online.replay import ReplayBuffer
from learner.pve.training import EncoderRefused, file_sha256, load_pretrained_encoder

__all__ = ["EncoderRefused", "file_sha256", "load_frozen_encoder", "replay_memory"]


def load_frozen_encoder(path: str | os.PathLike, cameras: tuple[str, ...], proprio: StateFeatures) -> FrozenEncoder:
    """The encoder at `path` (a v<n>/ directory or its encoder.safetensors), frozen, reading `cameras` (empty: all
    of the encoder's, in its order) and then `proprio`'s entries. Raises EncoderRefused, one line: no such file,
    not a loadable encoder (`load_encoder`'s WeightsError), a camera the encoder was not trained on
    (`learner.pve.training.load_pretrained_encoder`)."""
    loaded = load_pretrained_encoder(path, cameras)
    return FrozenEncoder(PixelFeatures(loaded.config, loaded.cameras, proprio, loaded.sha256), loaded.encoder)


def replay_memory(buffer: ReplayBuffer, observation: dict, encoder: FrozenEncoder) -> dict:
    """Bytes per stored transition, measured: `buffer` as it is (every array it allocated / its capacity),
    and the same buffer holding, for each of its two observations per transition (s and s'), the raw frames
    of the encoder's cameras (uint8, as `observation` has them) and the proprio entries (float32) instead
    of the feature vector."""
    per_transition = buffer.nbytes / buffer.capacity
    feature_row = buffer.obs.itemsize * buffer.obs.shape[1]
    frames_row = (sum(np.asarray(observation[c]).nbytes for c in encoder.cameras)
                  + np.dtype(np.float32).itemsize * encoder.spec.proprio.dim)
    observations = (buffer.obs.nbytes + buffer.next_obs.nbytes) // (buffer.capacity * feature_row)  # 2: s and s'
    with_frames = per_transition + observations * (frames_row - feature_row)
    return {"features_bytes_per_transition": round(per_transition, 1), "frames_bytes_per_transition": round(with_frames, 1),
            "feature_row_bytes": feature_row, "frames_row_bytes": frames_row,
            "observations_per_transition": observations, "frames_over_features": round(with_frames / per_transition, 1)}
