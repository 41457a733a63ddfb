"""The pixel reward model on a pre-trained vision encoder (issue 17, item 3): SAC-PVE's frozen encoder
(`learner.pve`, `flywheel encoder train`) reads every camera instead of the per-camera ResNet + keypoints,
and only a small head on its features and the proprio embedding trains.

    config, weights = with_pretrained_encoder(RewardModelConfig(variant="pixel"), "data/encoders/v1")  # or EncoderRefused
    model, report = train_reward_model(examples, config, steps=4000, image_encoder=weights)

The file is loaded with every check `learner.pve.training.load_encoder` gives it (`load_pretrained_encoder`,
the online and D4PG learners' loader); the model's config records the encoder's network and its file's
sha256 (`RewardModelConfig.image_encoder`, `image_encoder_sha256`), and its weights hold the encoder's, so
a saved model annotates with exactly the encoder it was trained on.
"""

from __future__ import annotations

import dataclasses
import os

from learner.pve.networks import ImageEncoder
from learner.pve.training import EncoderRefused, load_pretrained_encoder
from reward_service.networks import RewardModelConfig

__all__ = ["EncoderRefused", "with_pretrained_encoder"]


def with_pretrained_encoder(config: RewardModelConfig, path: str | os.PathLike) -> tuple[RewardModelConfig, ImageEncoder]:
    """`config` (the pixel variant) reading its cameras through the encoder at `path` (a v<n>/ directory or its
    encoder.safetensors), and the encoder's weights for `train_reward_model`. EncoderRefused, one line: the
    state variant, no such file, not a loadable encoder (a pickle, another format, weights that do not fit
    their config, NaN), a camera of `config` the encoder was not trained on."""
    if config.variant != "pixel":
        raise EncoderRefused(f"encoder {path}: the {config.variant} reward model reads no cameras (--variant pixel does)")
    loaded = load_pretrained_encoder(path, config.cameras)
    return dataclasses.replace(config, image_encoder=loaded.config, image_encoder_sha256=loaded.sha256), loaded.encoder
