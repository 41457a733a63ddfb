"""The D4PG pixel agent on SAC-PVE's pre-trained encoder (issue 17, item 3): the frozen encoder reads every camera
instead of the per-camera ResNet + keypoints, its weights in the policy's payload. Real MuJoCo frames."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from learner.d4pg.config import AgentConfig
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.networks import IMAGE_FEATURES
from learner.d4pg.service import LearnerConfig
from learner.d4pg.vision import EncoderRefused, with_pretrained_encoder
from learner.d4pg.weights import policy_from_safetensors, policy_to_safetensors
from learner.pve.networks import PveModel
from learner.pve.training import WEIGHTS_FILE, file_sha256, save_encoder
from wire.bus import BusConfig
from tests.pve_fixtures import TINY_ENCODER, cage_frames

TINY_AGENT = dict(variant="pixel", embed_dim=8, torso_dim=16, core_dim=16, num_atoms=11, v_max=10.0, n_step=2,
                  sequence_length=5, recurrent=False)


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    torch.manual_seed(0)
    return save_encoder(PveModel(TINY_ENCODER).eval(), tmp_path_factory.mktemp("encoders"), {"note": "random init"})


@pytest.fixture(scope="module")
def frames() -> dict[str, np.ndarray]:
    return cage_frames()


def _batch(frames: dict, b: int = 2) -> dict:
    obs = {k: torch.as_tensor(np.stack([v[:5]] * b)) for k, v in frames.items()}  # (B, 5, ...)
    gen = torch.Generator().manual_seed(0)
    return {"observation": obs, "action": torch.rand(b, 5, 7, generator=gen) * 2 - 1, "reward": torch.rand(b, 5, generator=gen),
            "discount": torch.ones(b, 5), "mask": torch.ones(b, 5)}


def test_pve_d4pg_pixel_agent_reads_the_frozen_encoders_features(encoder_dir, frames):
    agent, weights = with_pretrained_encoder(AgentConfig(**TINY_AGENT), encoder_dir)
    assert agent.image_encoder == TINY_ENCODER and agent.image_encoder_sha256 == file_sha256(encoder_dir / WEIGHTS_FILE)
    learner = D4PGLearner(agent, seed=0, image_encoder=weights)
    for net in (learner.policy, learner.critic):
        observation = net.encoder
        assert observation.feature_dim == 8 + 2 * 8 and not observation.cameras  # no per-camera ResNet
        assert all(torch.equal(a, b) for a, b in zip(observation.image_encoder.state_dict().values(),
                                                     weights.state_dict().values()))
        assert not any(p.requires_grad for p in observation.image_encoder.parameters())
    batch = _batch(frames)
    features = learner.policy.encoder(batch["observation"])  # (B, T, embed + 2 x 8)
    assert features.shape == (2, 5, 24)
    with torch.no_grad():  # the image part is the encoder's features of each camera, as SAC-PVE's
        np.testing.assert_allclose(features[0, :, 8:16].numpy(), weights.encode(frames["front_left"][:5]).numpy(), atol=1e-5)
        np.testing.assert_allclose(features[0, :, 16:].numpy(), weights.encode(frames["wrist"][:5]).numpy(), atol=1e-5)
    assert learner.policy(batch["observation"]).shape == (2, 5, 7)
    assert learner.critic(batch["observation"], batch["action"]).shape == (2, 5, 11)
    trainable = {id(p) for g in learner.policy_optimizer.param_groups + learner.critic_optimizer.param_groups for p in g["params"]}
    assert not trainable & {id(p) for p in learner.policy.encoder.image_encoder.parameters()}
    head_before = learner.critic.head.weight.clone()
    encoder_before = {k: v.clone() for k, v in learner.critic.encoder.image_encoder.state_dict().items()}
    for _ in range(3):
        metrics = learner.step(batch)
    assert np.isfinite(metrics["critic_loss"]) and not torch.equal(head_before, learner.critic.head.weight)
    after = learner.critic.encoder.image_encoder.state_dict()
    assert all(torch.equal(encoder_before[k], after[k]) for k in after)  # frozen through every update
    assert not learner.policy.encoder.image_encoder.training  # even with the policy in training mode


def test_pve_d4pg_policy_payload_carries_the_encoder_and_its_config(encoder_dir, frames):
    agent, weights = with_pretrained_encoder(AgentConfig(**{**TINY_AGENT, "cameras": ("wrist",)}), encoder_dir)
    learner = D4PGLearner(agent, seed=0, image_encoder=weights)
    d = json.loads(json.dumps(agent.to_json_dict()))
    assert d["image_encoder"]["feature_dim"] == 8 and AgentConfig.from_json_dict(d) == agent
    assert "image_encoder" not in AgentConfig().to_json_dict()  # other configs read as before
    policy = policy_from_safetensors(policy_to_safetensors(learner), 64 << 20)
    assert policy.config.image_encoder == TINY_ENCODER
    obs = {k: torch.as_tensor(frames[k][:1]) for k in ("wrist", "proprio")}
    with torch.no_grad():
        ours, theirs = learner.policy.step(obs)[0], policy.step(obs)[0]
    torch.testing.assert_close(ours, theirs)


def test_pve_d4pg_refuses_an_encoder_it_cannot_use_in_one_line(encoder_dir, tmp_path):
    for agent, path, message in (
        (AgentConfig(**{**TINY_AGENT, "variant": "state"}), encoder_dir, "the state variant reads no cameras"),
        (AgentConfig(**{**TINY_AGENT, "cameras": ("back_left",)}), encoder_dir, "was trained on front_left, wrist, not on back_left"),
        (AgentConfig(**TINY_AGENT), tmp_path / "nowhere", "No such file"),
    ):
        with pytest.raises(EncoderRefused, match=message) as e:
            with_pretrained_encoder(agent, path)
        assert "\n" not in str(e.value)
    good, weights = with_pretrained_encoder(AgentConfig(**TINY_AGENT), encoder_dir)
    for changes, message in (({"variant": "state"}, "the pixel variant's"),
                             ({"cameras": ("back_left",)}, "not on back_left"),
                             ({"image_encoder_sha256": "abc"}, "64 lowercase hex"),
                             ({"image_encoder": None}, "names an image_encoder")):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(good, **changes)
    with pytest.raises(ValueError, match="needs its weights"):
        D4PGLearner(good)
    with pytest.raises(ValueError, match="only such a config takes them"):
        D4PGLearner(AgentConfig(**TINY_AGENT), image_encoder=weights)
    bus = BusConfig(multicast_scouting=True)
    with pytest.raises(ValueError, match="needs its weights"):  # the service's config: the same contract
        LearnerConfig(bus=bus, agent=good)
    with pytest.raises(ValueError, match="only such an agent takes them"):
        LearnerConfig(bus=bus, agent=AgentConfig(**TINY_AGENT), image_encoder=weights)
    assert LearnerConfig(bus=bus, agent=good, image_encoder=weights).image_encoder is weights


def test_pve_d4pg_networks_read_features_encoded_once_as_they_read_the_frames(encoder_dir, frames):
    """The learner encodes a batch's frames once for all four networks (`with_image_features`): each network
    gives the same outputs from those features as from the frames themselves."""
    agent, weights = with_pretrained_encoder(AgentConfig(**TINY_AGENT), encoder_dir)
    learner = D4PGLearner(agent, seed=0, image_encoder=weights)
    batch = _batch(frames)
    obs = batch["observation"]
    encoded = learner.policy.encoder.with_image_features(obs)
    assert set(encoded) == {"proprio", IMAGE_FEATURES} and encoded[IMAGE_FEATURES].shape == (2, 5, 2 * 8)
    with torch.no_grad():
        for net in (learner.policy, learner.target_policy):
            torch.testing.assert_close(net(encoded), net(obs), rtol=0, atol=1e-6)
        for net in (learner.critic, learner.target_critic):
            torch.testing.assert_close(net(encoded, batch["action"]), net(obs, batch["action"]), rtol=0, atol=1e-6)
    before = learner.critic.head.weight.clone()
    metrics = learner.step(batch)
    assert np.isfinite(metrics["critic_loss"]) and not torch.equal(before, learner.critic.head.weight)
