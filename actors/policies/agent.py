"""`agent:<name>`: the learner's policy, received over the bus and switched between episodes.

Weights arrive as PolicyWeights on `flywheel/<ns>/policy/<name>` (and, for a late joiner, from the
learner's queryable on the same key). Each is checked before anything is loaded: the codec's checks
(sha256 of the bytes), then the safetensors header — a known AgentConfig in its metadata, exactly the
tensor names, shapes and dtypes that config's Policy has, a size cap — and only then loaded. A
rejected payload is logged and counted, and the actor keeps its current policy. New weights take
effect at the next `reset`, never inside an episode, and only if their version is newer.
Until the first weights arrive the agent holds still (zero action), as version 0.

Any env: the network reads the streams its config names (the cage's proprio and privileged, or another
env's recorded 1-D streams, `AgentConfig.streams`: a plain Box observation is the stream "state") and acts
in [-1, 1]; its actions are scaled to the bounds the config carries, which must be the env's
(`learner.d4pg.config.to_env_actions`; the cage's [-1, 1] leaves them as they are). Received weights whose
streams, widths, action width or bounds are not the env's are refused, as any other bad payload.

`exploration_noise` sigma > 0 adds N(0, sigma^2) to every action the network takes (not to the
actions it holds at 0), clipped to [-1, 1] (before the scaling to the env's bounds): D4PG's Gaussian exploration, for collecting agent data
to put back into the store. The noise is drawn from a generator seeded by the episode's seed at each
reset, so an episode is reproducible from (seed, policy version, sigma). Sigma 0 (the default) acts
exactly as the learner's policy, as `flywheel eval` needs.
"""

from __future__ import annotations

import hashlib
import logging
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zenoh

from actors.runner import observation_streams
from wire import codec
from learner.d4pg.config import to_env_actions
from learner.d4pg.networks import Policy
from learner.d4pg.weights import policy_from_safetensors
from wire.bus import sender_problem
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import PolicyWeights
from wire.policy_weights import WeightsError, read_header

log = logging.getLogger(__name__)

MAX_WEIGHTS_BYTES = 64 * 1024 * 1024


def policy_from_weights(weights: PolicyWeights, max_bytes: int = MAX_WEIGHTS_BYTES) -> Policy:
    """Validate received weights and build the policy they describe; raises WeightsError."""
    return policy_from_safetensors(weights.safetensors, max_bytes)


def checked_noise(sigma: float) -> float:
    """`sigma` as the exploration noise, or ValueError outside [0, 1] (actions live in [-1, 1])."""
    if not 0.0 <= sigma <= 1.0:
        raise ValueError(f"exploration_noise must be in [0, 1], got {sigma}")
    return float(sigma)


@dataclass(frozen=True)
class EnvSpec:
    """What the actor's env takes and gives: received networks must fit it."""

    observations: dict[str, tuple[int, ...]]
    """Stream name -> per-step shape."""
    action_dim: int
    action_low: tuple[float, ...] = ()
    """The env's lowest value of each action dimension; () for [-1, 1] (the cage's)."""
    action_high: tuple[float, ...] = ()

    @classmethod
    def of(cls, env) -> EnvSpec:
        """The spec of `env` as the actor records it (actors.runner.streams_of: a Box observation is "state")."""
        from actors.runner import action_bounds, streams_of

        low, high = action_bounds(env.action_space)
        return cls({s.name: s.shape for s in streams_of(env.observation_space)}, int(np.prod(env.action_space.shape)),
                   low, high)


class AgentPolicy:
    def __init__(self, policy_name: str, session: zenoh.Session | None, keys: Keys | None, *,
                 fetch_timeout_s: float = 3.0, exploration_noise: float = 0.0,
                 env_spec: EnvSpec | None = None) -> None:
        """Follow `policy_name`'s broadcasts on the bus (session None: no bus, see `from_weights`). With
        `env_spec` (the actor's env), weights whose network does not fit it are refused."""
        self.name = policy_name
        self.env_spec = env_spec
        self.bad_actions = 0
        """Steps whose network output was not a finite action of the env's width (a zero action instead)."""
        self.exploration_noise = checked_noise(exploration_noise)
        self._noise = np.random.default_rng(0)
        self.version = 0
        self.rejected = 0
        self._net: Policy | None = None
        self._state: list = []
        self._pending: PolicyWeights | None = None
        self._lock = threading.Lock()
        self._sub = None
        self._session = session
        if session is not None:
            self._sub = session.declare_subscriber(keys.policy(policy_name), self._on_sample)
            for reply in session.get(keys.policy(policy_name), timeout=fetch_timeout_s):  # late joiner: the latest
                if reply.ok is not None:
                    self._on_sample(reply.ok)
            self._swap()

    @classmethod
    def from_weights(cls, weights: PolicyWeights, exploration_noise: float = 0.0) -> AgentPolicy:
        """The same policy code without a bus, holding `weights` (validated; raises WeightsError)."""
        agent = cls(weights.name, None, None)
        agent.exploration_noise = checked_noise(exploration_noise)
        agent._net, agent.version = agent._build(weights), weights.version
        return agent

    @classmethod
    def from_file(cls, path: str, max_bytes: int = MAX_WEIGHTS_BYTES, env_spec: EnvSpec | None = None) -> AgentPolicy:
        """A policy file as the learner exports it (safetensors: `learner.d4pg.weights`), validated like
        broadcast weights (and against `env_spec`); named after the file, its version the learner step in its
        metadata (else 0), its provenance (path, sha256, format, config) in `settings()`."""
        file = Path(path)
        size = file.stat().st_size
        if size > max_bytes:
            raise WeightsError(f"{file}: {size} bytes exceed the limit of {max_bytes}")
        data = file.read_bytes()
        agent = cls(re.sub(r"[^A-Za-z0-9_.-]", "_", file.stem)[:64] or "file", None, None, env_spec=env_spec)
        agent._net = agent._build_checked(policy_from_safetensors(data, max_bytes))
        metadata = read_header(data).get("__metadata__") or {}
        step = str(metadata.get("policy_version", "0"))[:64].rpartition("@")[2]
        agent.version = int(step) if step.isdigit() and int(step) < 2**63 else 0
        agent._settings = {"policy": "file", "path": str(file)[:1024], "sha256": hashlib.sha256(data).hexdigest(),
                           "format": str(metadata.get("format", ""))[:64],
                           "policy_version": str(metadata.get("policy_version", ""))[:64],
                           "config": agent._net.config.to_json_dict()}
        return agent

    def settings(self) -> dict:
        """What the episode records about this policy: a file's provenance, the bus policy's exploration."""
        return getattr(self, "_settings", None) or {"policy": "agent", "name": self.name,
                                                     "exploration_noise": self.exploration_noise}

    def _build(self, weights: PolicyWeights):
        """The network that validated `weights` describe, checked against the env (raises WeightsError)."""
        return self._build_checked(self._network(weights))

    def _build_checked(self, net):
        if self.env_spec is not None:
            self._check_fits(net, self.env_spec)
        return net

    def _network(self, weights: PolicyWeights):
        """The network that validated `weights` describe; subclasses run other networks."""
        return policy_from_weights(weights)

    def _check_fits(self, net, spec: EnvSpec) -> None:
        """The D4PG policy's input streams and widths, action width and action bounds are the env's (a
        sender's config is its own word)."""
        c = net.config
        problems = [] if c.action_dim == spec.action_dim else [f"action_dim {c.action_dim} != the env's {spec.action_dim}"]
        vectors = dict(c.vector_widths)
        for key, width in vectors.items():
            if spec.observations.get(key) != (width,):
                shape = spec.observations.get(key)
                problems.append(f"{key} of {width} values != the env's "
                                f"{'no such stream' if shape is None else list(shape)}")
        problems += [f"no camera {k!r} in the env" for k in c.input_keys if k not in vectors and k not in spec.observations]
        if not problems:
            env_low = spec.action_low or (-1.0,) * spec.action_dim
            env_high = spec.action_high or (1.0,) * spec.action_dim
            low, high = c.action_bounds()
            if not (np.allclose(low, env_low, rtol=1e-6, atol=1e-6) and np.allclose(high, env_high, rtol=1e-6, atol=1e-6)):
                problems.append(f"actions in [{', '.join(f'{v:g}' for v in low)}] .. [{', '.join(f'{v:g}' for v in high)}] "
                                f"!= the env's [{', '.join(f'{v:g}' for v in env_low)}] .. "
                                f"[{', '.join(f'{v:g}' for v in env_high)}]")
        if problems:
            raise WeightsError("policy does not fit this actor's env: " + "; ".join(problems)[:1000])

    def _checked(self, action: np.ndarray) -> np.ndarray:
        """The network's action if it is finite and of the env's width; else a zero action (counted, logged)."""
        width = self.env_spec.action_dim if self.env_spec is not None else action.shape[-1]
        if action.shape == (width,) and np.isfinite(action).all():
            return action
        self.bad_actions += 1
        if self.bad_actions == 1 or self.bad_actions % 1000 == 0:
            log.error("policy %s v%d: output %s is not a finite action of %d values; holding still (%d steps)",
                      self.name, self.version, action.shape, width, self.bad_actions)
        return np.zeros(width, np.float32)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        forged = sender_problem(self._session, sample, "learner", payload)  # None without certificates
        if forged:  # weights only from a learner: a forged v10^15 would otherwise shadow every real version
            self.rejected += 1
            log.error("agent %s: rejected weights on %s: %s", self.name, sample.key_expr, forged)
            return
        self._offer(payload)

    def _offer(self, payload: bytes) -> None:
        try:
            weights = codec.decode(payload, max_bytes=MAX_WEIGHTS_BYTES + (1 << 20))
            if not isinstance(weights, PolicyWeights) or weights.name != self.name:
                raise WireError("message", f"expected PolicyWeights of {self.name!r}")
        except WireError as e:
            self.rejected += 1
            log.error("agent %s: rejected weights: %s", self.name, e)
            return
        with self._lock:
            newest = self._pending.version if self._pending else self.version
            if weights.version > newest:
                self._pending = weights

    def _swap(self) -> None:
        with self._lock:
            weights, self._pending = self._pending, None
        if weights is None or weights.version <= self.version:
            return
        try:
            self._net = self._build(weights)
        except WeightsError as e:
            self.rejected += 1
            log.error("agent %s: rejected weights v%d: %s", self.name, weights.version, e)
            return
        self.version = weights.version
        log.info("agent %s: now running v%d", self.name, self.version)

    def reset(self, seed: int) -> None:
        self._swap()  # between episodes only
        self._state = []
        self._noise = np.random.default_rng(seed)

    def act(self, observation) -> np.ndarray:
        """The network's action for `observation` (the env's: a dict of streams, or a plain Box's array),
        scaled from [-1, 1] to the bounds of its config (the env's, checked); zeros before any weights."""
        if self._net is None:
            width = self.env_spec.action_dim if self.env_spec is not None else 7
            if self.env_spec is None or not self.env_spec.action_low:
                return np.zeros(width, np.float32)
            return to_env_actions(np.zeros(width, np.float32), self.env_spec.action_low, self.env_spec.action_high)
        streams = observation_streams(observation)
        with torch.no_grad():
            obs = {k: torch.from_numpy(np.array(streams[k])).unsqueeze(0) for k in self._net.config.input_keys}
            action, self._state = self._net.step(obs, self._state)
        action = self._checked(action[0].numpy().astype(np.float32))
        if self.exploration_noise:
            noise = self._noise.normal(0.0, self.exploration_noise, action.shape) * self._net.keep.numpy()
            action = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
        return to_env_actions(action, *self._net.config.action_bounds())

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
