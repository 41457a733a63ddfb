"""The in-process online loop: environment + policy + buffers + updates (thesis Algorithms 1 and 2).

    task = OnlineTask(make_env=..., features=..., make_expert=..., demo_reset_options=...)
    loop = OnlineLoop(method_config("sac-stir2", seed=0), task)
    history = loop.run(total_updates=20_000)       # EpisodeRecord per agent episode

The order of the papers' setup (thesis Sec. 5.5.1): `num_initial_demos` successful expert episodes
(R2: their last L non-final transitions get the bonus), `random_interactions` uniformly random
transitions, `pretrain_updates` updates, then repeatedly: one episode with the current (exploring)
policy, relabelled in hindsight if it succeeded and added to the buffer, then as many updates as the
replay ratio asks (batch 64 / ratio 32: one update per 2 collected transitions). New demonstrations
join whenever they fall below `demo_fraction` of the stored transitions. Each update first sets R2's
bonus from the success rate of the last `success_window` episodes (scheduled and safety decays).

Run for run reproducible: everything random is seeded by `config.seed` (the networks and the torch
generator SAC samples from, reseeded when `run` starts; `self.rng` for sampling, random actions,
DDPG's noise and resets to demos; the env's and experts' per-episode seeds), so the same config gives
the same run at the same torch thread count (tests/test_online_reproducibility.py, docs/ONLINE.md).

The loop knows nothing of the cage: the environment, the feature vector, the expert and the reset to
a demonstration's state are injected (the cage's are `learner.online.cage.cage_task`), so the loop
imports only torch and numpy.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from learner.online.config import OnlineConfig
from learner.online.trainer import EpisodeRecord, OnlineTrainer, RunSummary

__all__ = ["DEMO_SEED_OFFSET", "EpisodeRecord", "OnlineLoop", "OnlineTask", "Rollout", "RunSummary"]

log = logging.getLogger(__name__)

DEMO_SEED_OFFSET = 500_000
"""Expert episodes use seeds seed * 1e6 + 500000 + i, agent episodes seed * 1e6 + i: never the same."""


@dataclass(frozen=True)
class OnlineTask:
    """What the loop needs from an environment (a gymnasium env with `info["success"]`)."""

    make_env: Callable[[], object]
    features: Callable[[dict], np.ndarray]
    """Observation -> float32 (D,) features: privileged state (a `StateFeatures`), or a frozen encoder's
    features of the cameras and the robot's proprio (a `FrozenEncoder`, SAC-PVE)."""
    make_expert: Callable[[int], object]
    """seed -> a scripted policy with reset(seed) and act(obs)."""
    demo_reset_options: Callable[[object, list], list[dict]] | None = None
    """(env after a demo, the demo's observations) -> reset options starting from each of its states."""
    frames: Callable[[dict], np.ndarray] | None = None
    """The end-to-end pixel agent's: observation -> its cameras' uint8 frames (K, 3, S, S), stored beside the
    features (then the robot's proprio only); None for state and frozen-encoder features."""


class Rollout(NamedTuple):
    """One episode as the trainer takes it: features (T+1, D), actions (T, A), rewards (T,), whether it ended in
    a true terminal, whether it succeeded, the raw observations, and the pixel agent's frames (T+1, K, 3, S, S)."""

    feats: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    success: bool
    raw: list
    frames: np.ndarray | None


def _episode(env, act: Callable[[dict, np.ndarray, np.ndarray | None], np.ndarray], features: Callable[[dict], np.ndarray],
             seed: int, reset_options: dict | None = None, frames: Callable[[dict], np.ndarray] | None = None) -> Rollout:
    """Run one episode, `act(observation, its features, its frames or None)` choosing each action. Each
    observation's features (with an encoder, the costly part of a step) and frames are computed once."""
    obs, info = env.reset(seed=seed, options=reset_options)
    raw, feats, actions, rewards = [obs], [features(obs)], [], []
    pictures = [frames(obs)] if frames is not None else None
    terminated = False
    while True:
        action = act(obs, feats[-1], pictures[-1] if pictures is not None else None)
        obs, reward, terminated, truncated, info = env.step(action)
        raw.append(obs)
        feats.append(features(obs))
        if pictures is not None:
            pictures.append(frames(obs))
        actions.append(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    success = bool(info.get("episode_success", info.get("success", False)))
    return Rollout(np.asarray(feats, np.float32), np.asarray(actions, np.float32), np.asarray(rewards, np.float32),
                   bool(terminated), success, raw, None if pictures is None else np.stack(pictures))


class OnlineLoop(OnlineTrainer):
    """See the module docstring: an `OnlineTrainer` fed by its own environment. `run` may be called once."""

    def __init__(self, config: OnlineConfig, task: OnlineTask) -> None:
        self.task = task
        self.env = task.make_env()
        probe, _ = self.env.reset(seed=config.seed)
        super().__init__(config, int(task.features(probe).shape[0]), int(np.prod(self.env.action_space.shape)))
        self.demo_starts: list[dict] = []
        self._agent_episodes = 0
        self._demo_seed = 0

    # --- data -----------------------------------------------------------------------------------

    def add_demo(self) -> None:
        """One more successful expert episode in the demo buffer (failed ones are dropped, counted)."""
        for _ in range(50):
            seed = self.config.seed * 1_000_000 + DEMO_SEED_OFFSET + self._demo_seed
            self._demo_seed += 1
            expert = self.task.make_expert(seed)
            expert.reset(seed)
            act = lambda obs, _features, _frames: expert.act(obs)  # noqa: E731
            ep = _episode(self.env, act, self.task.features, seed, frames=self.task.frames)
            if self.add_demo_episode(*ep[:5], frames=ep.frames):
                if self.config.reset_to_demo_fraction > 0 and self.task.demo_reset_options is not None:
                    self.demo_starts.extend(self.task.demo_reset_options(self.env.unwrapped, ep.raw[:-1]))
                return
        raise RuntimeError("the expert failed 50 episodes in a row")

    def _keep_demo_fraction(self) -> None:
        while self.demos_wanted():
            self.add_demo()

    def _random_interactions(self) -> None:
        while self.summary.env_steps < self.config.random_interactions:
            seed = self.config.seed * 1_000_000 + 900_000 + self.summary.env_steps
            act = lambda _obs, _features, _frames: self.rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)  # noqa: E731
            ep = _episode(self.env, act, self.task.features, seed, frames=self.task.frames)
            self.add_agent_episode(*ep[:5], frames=ep.frames)

    # --- the loop -------------------------------------------------------------------------------

    def run(self, total_updates: int, log_every_episodes: int = 20,
            on_episode: Callable[[EpisodeRecord], None] | None = None) -> RunSummary:
        """Collect and train until `total_updates` updates (pre-training included) are done."""
        c = self.config
        torch.manual_seed(c.seed)
        start = time.perf_counter()
        for _ in range(c.num_initial_demos):
            self.add_demo()
        self._random_interactions()
        self.start_training()
        metrics: dict = {}
        for _ in range(min(c.pretrain_updates, total_updates)):
            metrics = self.update()
        owed = 0.0
        while self.summary.updates < total_updates:
            seed = c.seed * 1_000_000 + self._agent_episodes
            from_demo = bool(self.demo_starts) and self.rng.random() < c.reset_to_demo_fraction
            options = self.demo_starts[int(self.rng.integers(len(self.demo_starts)))] if from_demo else None
            act = lambda _obs, features, frames: self.learner.act(features, explore=True, rng=self.rng, frames=frames)  # noqa: E731
            ep = _episode(self.env, act, self.task.features, seed, options, frames=self.task.frames)
            self.add_agent_episode(*ep[:5], frames=ep.frames)
            self._agent_episodes += 1
            actions = ep.actions
            if not from_demo:  # episodes started from a demo's state are not the task's success rate
                record = self.record_episode(len(actions), ep.success, time.perf_counter() - start)
                if on_episode is not None:
                    on_episode(record)
                if record.episode % log_every_episodes == 0:
                    log.info("episode %d updates %d env steps %d success rate %.2f bonus %.2f critic %.3g alpha %s",
                             record.episode, record.updates, record.env_steps, record.success_rate, record.bonus,
                             metrics.get("critic_loss", float("nan")), metrics.get("alpha", "-"))
            self._keep_demo_fraction()
            owed += len(actions) / c.env_steps_per_update
            while owed >= 1.0 and self.summary.updates < total_updates:
                metrics = self.update()
                owed -= 1.0
        self.summary.wall_s = time.perf_counter() - start
        self.summary.updates_per_s = self.summary.updates / max(1e-9, self.summary.wall_s)
        return self.summary
