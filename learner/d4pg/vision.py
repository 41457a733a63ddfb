"""The D4PG pixel agent on a pre-trained vision encoder (issue 17, item 3): the frozen encoder of SAC-PVE
(`learner.pve`, `flywheel encoder train`) reads every camera instead of the per-camera ResNet + keypoints.

    agent, weights = with_pretrained_encoder(AgentConfig(variant="pixel"), "data/encoders/v1")  # or EncoderRefused
    learner = D4PGLearner(agent, seed=0, image_encoder=weights)
    agent, weights = encoder_agent(AgentConfig(), "data/encoders/v1")  # `flywheel learner --encoder`: its cameras

The agent config records the encoder's network and its file's sha256 (`AgentConfig.image_encoder`,
`image_encoder_sha256`); the learner copies the weights into the policy's and the critic's observation
encoders, frozen (no parameter in an optimiser, eval mode, no gradient), so the broadcast policy carries
them and an `agent:` actor rebuilds and runs exactly that encoder, its tensors checked like the rest.
"""

from __future__ import annotations

import dataclasses
import os

from learner.d4pg.config import AgentConfig
from learner.pve.networks import ImageEncoder
from learner.pve.training import EncoderRefused, load_pretrained_encoder

__all__ = ["EncoderRefused", "encoder_agent", "with_pretrained_encoder"]


def with_pretrained_encoder(agent: AgentConfig, path: str | os.PathLike) -> tuple[AgentConfig, ImageEncoder]:
    """`agent` (the pixel variant) reading its cameras through the encoder at `path` (a v<n>/ directory or its
    encoder.safetensors), and the encoder's weights for `D4PGLearner`. EncoderRefused, one line: the state
    variant, no such file, not a loadable encoder, a camera of `agent` the encoder was not trained on."""
    if agent.variant != "pixel":
        raise EncoderRefused(f"encoder {path}: the {agent.variant} variant reads no cameras (the pixel variant does)")
    loaded = load_pretrained_encoder(path, agent.cameras)
    return dataclasses.replace(agent, image_encoder=loaded.config, image_encoder_sha256=loaded.sha256), loaded.encoder


def encoder_agent(agent: AgentConfig, path: str | os.PathLike,
                  cameras: tuple[str, ...] = ()) -> tuple[AgentConfig, ImageEncoder]:
    """`agent`'s settings as the pixel variant reading `cameras` (empty: every camera the encoder was trained on,
    in its order) and proprio through the encoder at `path`, and the encoder's weights: what `flywheel learner
    --encoder` trains. EncoderRefused, one line, as `with_pretrained_encoder`."""
    loaded = load_pretrained_encoder(path, cameras)
    try:
        pixel = dataclasses.replace(agent, variant="pixel", cameras=loaded.cameras, image_encoder=loaded.config,
                                    image_encoder_sha256=loaded.sha256)
    except ValueError as e:  # what the pixel variant does not take (another env's streams)
        raise EncoderRefused(f"encoder {path}: {e}") from None
    return pixel, loaded.encoder
