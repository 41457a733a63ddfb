"""`online:<name>`: the online learner's SAC / DDPG actor, received over the bus, exploring.

The same machinery as `agent:<name>` (actors.policies.agent: subscribe to `flywheel/<ns>/policy/<name>`,
fetch the latest at start, decode and check every payload, swap only between episodes and only to a
newer version, log and count rejects), with the network of `learner.online.networks`: the weights'
metadata says SAC or DDPG, the hidden sizes and which proprio / privileged entries make the features, or
(SAC-PVE) which cameras a frozen image encoder reads before the proprio entries, its weights in the same
payload: the actor runs that encoder on its rendered frames before the policy. Names, shapes, dtypes and
size are checked before anything is loaded.

Exploration as the learner's own loop: SAC samples tanh(N(mu, sigma)), DDPG adds N(0, 0.2) noise.
The noise is drawn from a generator seeded by the episode's seed at each reset, so an episode is
reproducible from (seed, policy version). Until the first weights arrive the actor acts uniformly at
random in [-1, 1] (version 0): those episodes are the papers' random interactions.
"""

from __future__ import annotations

import numpy as np

from actors.policies.agent import MAX_WEIGHTS_BYTES, AgentPolicy, EnvSpec
from actors.runner import observation_streams
from learner.online.networks import OnlineActorNet, actor_from_safetensors, input_problems
from wire.messages import PolicyWeights
from wire.policy_weights import WeightsError

ACTION_DIM = 7


class OnlinePolicy(AgentPolicy):
    explore = True
    """Sample exploring actions (False: SAC's mean action tanh(mu), DDPG without noise)."""

    def __init__(self, policy_name: str, session, keys, *, fetch_timeout_s: float = 3.0,
                 env_spec: EnvSpec | None = None) -> None:
        self._rng = np.random.default_rng(0)
        super().__init__(policy_name, session, keys, fetch_timeout_s=fetch_timeout_s, env_spec=env_spec)

    def _network(self, weights: PolicyWeights) -> OnlineActorNet:
        return actor_from_safetensors(weights.safetensors, MAX_WEIGHTS_BYTES)

    def _check_fits(self, net: OnlineActorNet, spec: EnvSpec) -> None:
        """The feature indices lie inside the env's streams (an encoder's cameras are rendered, as images) and
        the action width is the env's."""
        c, problems = net.config, []
        if c.action_dim != spec.action_dim:
            problems.append(f"action_dim {c.action_dim} != the env's {spec.action_dim}")
        problems += input_problems(c.features, spec.observations)
        if problems:
            raise WeightsError("policy does not fit this actor's env: " + "; ".join(problems))

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._rng = np.random.default_rng(seed)

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        """The network's action in [-1, 1] (uniformly random before any weights), scaled to the env's bounds."""
        if self._net is None:
            width = self.env_spec.action_dim if self.env_spec is not None else ACTION_DIM
            return self._to_env(self._rng.uniform(-1.0, 1.0, width).astype(np.float32))
        features = self._net.features(observation_streams(observation))  # with an encoder: it runs here
        unit = self._checked(self._net.act(features, explore=self.explore, rng=self._rng))
        return self._to_env(unit)

    def _to_env(self, unit: np.ndarray) -> np.ndarray:
        """[-1, 1] -> [action_low, action_high] of the env (the learner trains on actions scaled the other way:
        learner.online.service.unit_actions); unchanged where the env's bounds are [-1, 1]."""
        spec = self.env_spec
        if spec is None or not spec.action_low or (all(v == -1 for v in spec.action_low)
                                                    and all(v == 1 for v in spec.action_high)):
            return unit
        low, high = np.array(spec.action_low, np.float32), np.array(spec.action_high, np.float32)
        return (low + (unit + 1.0) * 0.5 * (high - low)).astype(np.float32)
