"""Weights from an untrusted peer that pass the format's checks but would crash or mislead an actor: NaN
values, a config asking for absurd sizes, a network that does not fit the actor's env, a non-finite
output. Each is refused (the actor keeps what it had) or held still, never fatal."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import safetensors.torch

from actors.cage import CageEnv
from actors.policies.agent import AgentPolicy, EnvSpec
from actors.policies.online import OnlinePolicy
from learner.d4pg.config import AgentConfig
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.weights import policy_from_safetensors, policy_to_safetensors
from learner.online.cage import state_features
from learner.online.config import method_config
from learner.online.networks import StateFeatures, actor_from_safetensors
from learner.online.sac import OnlineLearner
from wire import codec
from wire.messages import PolicyWeights
from wire.policy_weights import WeightsError

TINY = AgentConfig(recurrent=False, torso_dim=16, core_dim=16, embed_dim=8)
MAX = 64 << 20
SPEC = EnvSpec.of(CageEnv("lift_green", cameras=()))


def _d4pg(config: AgentConfig = TINY) -> bytes:
    return policy_to_safetensors(D4PGLearner(config, seed=0))


def _poisoned(data: bytes) -> bytes:
    tensors = safetensors.torch.load(data)
    meta = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])["__metadata__"]
    first = sorted(tensors)[0]
    tensors[first] = tensors[first].clone()
    tensors[first].view(-1)[0] = float("nan")
    return safetensors.torch.save(tensors, metadata=meta)


def test_nan_weights_are_refused_by_both_families():
    with pytest.raises(WeightsError, match="non-finite"):
        policy_from_safetensors(_poisoned(_d4pg()), MAX)
    learner = OnlineLearner(method_config("sac-stir2", hidden_dims=(8,)), state_features.dim, 7)
    with pytest.raises(WeightsError, match="non-finite"):
        actor_from_safetensors(_poisoned(learner.actor_safetensors(state_features)), MAX)


def test_a_config_asking_for_absurd_sizes_is_refused_before_anything_is_built():
    good = safetensors.torch.load(_d4pg())
    meta = {"format": "flywheel-policy/1", "policy_version": "x@1",
            "config": json.dumps({**TINY.to_json_dict(), "torso_dim": 10**9})}
    began = time.monotonic()
    with pytest.raises(WeightsError, match="over the limit"):
        policy_from_safetensors(safetensors.torch.save(good, metadata=meta), MAX)
    assert time.monotonic() - began < 5  # a 4 TB network described, none allocated
    learner = OnlineLearner(method_config("sac-stir2", hidden_dims=(8,)), state_features.dim, 7)
    payload = learner.actor_safetensors(state_features)
    tensors = safetensors.torch.load(payload)
    config = actor_from_safetensors(payload, MAX).config.to_json_dict()
    huge = {"format": "flywheel-online-actor/1", "config": json.dumps({**config, "hidden_dims": [4096] * 16})}
    with pytest.raises(WeightsError, match="over the limit"):
        actor_from_safetensors(safetensors.torch.save(tensors, metadata=huge), MAX)
    deep = {"format": "flywheel-online-actor/1", "config": json.dumps({**config, "hidden_dims": [1] * 20_000})}
    began = time.monotonic()
    with pytest.raises(WeightsError, match="at most 16"):
        actor_from_safetensors(safetensors.torch.save(tensors, metadata=deep), MAX)
    assert time.monotonic() - began < 1  # refused by the config's bounds, not after building 20,000 layers


def _rewrite_header(data: bytes, change) -> bytes:
    """`data` with its JSON header replaced by `change(header)` (a dict, or the raw text when it returns bytes)."""
    length = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + length])
    new = change(header)
    raw = new if isinstance(new, bytes) else json.dumps(new).encode()
    return len(raw).to_bytes(8, "little") + raw + data[8 + length:]


def _first(header: dict) -> str:
    return sorted(k for k in header if k != "__metadata__")[0]


@pytest.mark.parametrize("change", [
    lambda h: {**h, _first(h): {**h[_first(h)], "shape": 2}},
    lambda h: {**h, _first(h): {**h[_first(h)], "shape": None}},
    lambda h: {**h, _first(h): {**h[_first(h)], "data_offsets": {"a": 1}}},
    lambda h: {**h, _first(h): {**h[_first(h)], "data_offsets": ["0", "4"]}},
    lambda h: b"{" + b'"a":[' * 5000 + b"]" * 5000 + b"}",
    lambda h: {**h, "__metadata__": {**h["__metadata__"], "config": "[" * 5000 + "]" * 5000}},
    lambda h: {**h, "__metadata__": {**h["__metadata__"], "config": json.dumps({**TINY.to_json_dict(), "torso_dim": 16.5})}},
    lambda h: {**h, "__metadata__": {**h["__metadata__"], "config": json.dumps({**TINY.to_json_dict(), "keypoints": 2.0})}},
])
def test_malformed_headers_and_configs_are_weights_errors_and_the_actor_keeps_its_policy(change):
    bad = _rewrite_header(_d4pg(), change)
    with pytest.raises(WeightsError):
        policy_from_safetensors(bad, MAX)
    agent = AgentPolicy("p", None, None, env_spec=SPEC)
    _offer(agent, _d4pg(), 1)
    _offer(agent, bad, 2)  # refused, logged, counted: never an exception out of reset
    assert agent.version == 1 and agent.rejected == 1


def _offer(policy: AgentPolicy, data: bytes, version: int) -> None:
    policy._offer(codec.encode(PolicyWeights.from_bytes(policy.name, version, version, data)))
    policy.reset(0)  # new weights take effect between episodes


def test_an_agent_refuses_a_network_that_does_not_fit_its_env_and_keeps_its_own():
    agent = AgentPolicy("p", None, None, env_spec=SPEC)
    _offer(agent, _d4pg(), 1)
    assert agent.version == 1 and agent.rejected == 0
    _offer(agent, _d4pg(AgentConfig(recurrent=False, torso_dim=16, core_dim=16, embed_dim=8, proprio_dim=5)), 2)
    _offer(agent, _d4pg(AgentConfig(recurrent=False, torso_dim=16, core_dim=16, embed_dim=8, action_dim=3)), 3)
    assert agent.version == 1 and agent.rejected == 2
    obs, _ = CageEnv("lift_green", cameras=()).reset(seed=0)
    assert agent.act(obs).shape == (7,)


def test_an_online_actor_refuses_features_outside_its_env():
    learner = OnlineLearner(method_config("sac-stir2", hidden_dims=(8,)), 3, 7)
    wide = StateFeatures(proprio_indices=(0, 1, 500))  # proprio has 24 values
    policy = OnlinePolicy("o", None, None, env_spec=SPEC)
    _offer(policy, learner.actor_safetensors(wide), 1)
    assert policy.version == 0 and policy.rejected == 1


def test_a_non_finite_action_is_never_sent_to_the_robot():
    agent = AgentPolicy("p", None, None, env_spec=SPEC)
    for bad in (np.full(7, np.nan, np.float32), np.ones(3, np.float32), np.array([np.inf] * 7, np.float32)):
        assert np.array_equal(agent._checked(bad), np.zeros(7, np.float32))
    assert agent.bad_actions == 3
    good = np.linspace(-1, 1, 7).astype(np.float32)
    assert agent._checked(good) is good
