"""The online actor on the wire (learner.online.networks) and on the actor (online:<name>): one network for the
learner and the actors, validated weights, seeded exploration, and stored episodes back into transitions."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest
import safetensors.torch
import torch

from actors.cage import CageEnv
from actors.policies.experts import EXPERTS
from actors.policies.online import OnlinePolicy
from actors.runner import run_episode
from learner.online.loop import _episode
from learner.online.config import method_config
from learner.online.cage import state_features
from learner.online.service import episode_transitions
from learner.online.sac import OnlineLearner
from wire import codec
from wire.episode_file import read_episode_file, write_episode_file
from wire.messages import EpisodeEnd, EpisodeStart, PolicyWeights, StepBatch
from learner.online.networks import actor_from_safetensors, actor_spec
from wire.policy_weights import WeightsError

MAX = 1 << 20


def _learner(method: str = "sac-stir2", hidden=(16, 16)) -> OnlineLearner:
    learner = OnlineLearner(method_config(method, hidden_dims=hidden), state_features.dim, 7)
    learner.set_normaliser(np.linspace(-1, 1, state_features.dim), np.full(state_features.dim, 2.0))
    return learner


@pytest.mark.parametrize("method", ["sac-stir2", "ddpg-stir2"])
def test_weights_round_trip_act_like_the_learner(method):
    learner = _learner(method)
    net = actor_from_safetensors(learner.actor_safetensors(state_features), MAX)
    feats = np.random.default_rng(0).normal(size=(5, state_features.dim)).astype(np.float32)
    for f in feats:  # the mean action, as the learner computes it, after the same normaliser
        np.testing.assert_allclose(net.act(f, explore=False, rng=np.random.default_rng(0)),
                                   learner.act(f, explore=False), atol=1e-6)
    a = [net.act(feats[0], explore=True, rng=np.random.default_rng(7)) for _ in range(2)]
    b = net.act(feats[0], explore=True, rng=np.random.default_rng(8))
    assert np.array_equal(a[0], a[1]) and not np.array_equal(a[0], b)  # seeded exploration
    assert np.all(np.abs(a[0]) <= 1.0) and net.config.features == state_features


def test_bad_weights_are_rejected_with_a_reason():
    learner = _learner()
    good = learner.actor_safetensors(state_features)
    config = actor_from_safetensors(good, MAX).config
    tensors = safetensors.torch.load(good)
    meta = {"format": "flywheel-online-actor/1", "config": json.dumps(config.to_json_dict())}
    first = sorted(actor_spec(config))[0]

    def rejected(data, match):
        with pytest.raises(WeightsError, match=match):
            actor_from_safetensors(data, MAX)

    rejected(pickle.dumps(tensors), "not safetensors")
    rejected(safetensors.torch.save(tensors), "format")  # no metadata: not online-actor weights
    bigger = dataclasses.replace(config, hidden_dims=(32, 32)).to_json_dict()
    rejected(safetensors.torch.save(tensors, metadata={**meta, "config": json.dumps(bigger)}), "shape")
    rejected(safetensors.torch.save({**tensors, first: tensors[first].double()}, metadata=meta), "dtype")
    rejected(safetensors.torch.save({k: v for k, v in tensors.items() if k != "obs_std"}, metadata=meta), "missing")
    rejected(safetensors.torch.save(tensors, metadata={**meta, "config": "{}"}), "config")
    with pytest.raises(WeightsError, match="exceeds"):
        actor_from_safetensors(good, len(good) - 1)


def test_online_policy_keeps_its_network_when_offered_bad_weights():
    learner = _learner()
    good = PolicyWeights.from_bytes("reach", 5, 5, learner.actor_safetensors(state_features))
    policy = OnlinePolicy.from_weights(good)
    env = CageEnv("reach", cameras=())
    obs, _ = env.reset(seed=3)
    policy.reset(3)
    first = policy.act(obs)
    policy._offer(pickle.dumps({"weights": 1}))  # not even a wire message
    policy._offer(codec.encode(PolicyWeights.from_bytes("reach", 6, 6, pickle.dumps(torch.zeros(3)) + b"\0" * 8)))
    policy.reset(3)  # the swap point: the pickle inside valid PolicyWeights is refused here
    assert policy.rejected == 2 and policy.version == 5
    np.testing.assert_array_equal(policy.act(obs), first)  # same seed, same network: the same exploring action
    env.close()


def test_stored_episode_gives_the_in_process_transitions(tmp_path):
    """An expert episode through the actors' runner and an episode file equals the in-process loop's."""
    env, seed = CageEnv("reach", cameras=()), 11
    expert = EXPERTS["reach"](seed=seed)
    msgs = list(run_episode(env, expert, actor_id="a", seed=seed))
    start, end = msgs[0], msgs[-1]
    assert isinstance(start, EpisodeStart) and isinstance(end, EpisodeEnd)
    path = write_episode_file(tmp_path / "e.mcap", start, [m for m in msgs if isinstance(m, StepBatch)], end)
    feats, actions, rewards, terminated = episode_transitions(read_episode_file(path), state_features)
    expert = EXPERTS["reach"](seed=seed)
    expert.reset(seed)
    ref = _episode(env, lambda obs, _features, _frames: expert.act(obs), state_features, seed)
    np.testing.assert_array_equal(feats, ref[0])
    np.testing.assert_array_equal(actions, ref[1])
    np.testing.assert_array_equal(rewards, ref[2])
    assert terminated == ref[3] and end.env_success == ref[4]
    env.close()
