"""What the pre-trained encoder's tests share: a tiny encoder config, random encoders saved by the real save
path (`learner.pve.training.save_encoder`), and a few real cage frames of two cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from actors.cage import CageEnv
from learner.pve.config import EncoderConfig
from learner.pve.networks import PveModel
from learner.pve.training import save_encoder

TINY_ENCODER = EncoderConfig(image_size=16, channels=(4, 8), feature_dim=8, regression_dim=5, regression_hidden=16)


def random_encoder(directory, seed: int = 0, config: EncoderConfig = TINY_ENCODER):
    """A randomly initialised encoder (seeded) saved as the next version under `directory`; its folder."""
    torch.manual_seed(seed)
    return save_encoder(PveModel(config).eval(), directory, {"note": f"random init, seed {seed}"})


@pytest.fixture(scope="module")
def encoders(tmp_path_factory):
    """Two tiny random encoders (front_left, wrist) saved by the real save path: v1 (seed 0) and v2 (seed 1)."""
    out = tmp_path_factory.mktemp("encoders")
    return random_encoder(out, 0), random_encoder(out, 1)


def cage_frames() -> dict[str, np.ndarray]:
    """Six steps of reach's front_left and wrist frames, (6, H, W, 3) uint8 each, and proprio (6, 24)."""
    env = CageEnv("reach", cameras=("front_left", "wrist"))
    try:
        steps = [env.reset(seed=2)[0]] + [env.step(env.action_space.sample())[0] for _ in range(5)]
    finally:
        env.close()
    return {k: np.stack([s[k] for s in steps]) for k in ("front_left", "wrist", "proprio")}
