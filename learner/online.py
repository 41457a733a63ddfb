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

The loop knows nothing of the cage: the environment, the feature vector, the expert and the reset to
a demonstration's state are injected, so the learner package keeps importing only torch and numpy.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from learner.online_config import OnlineConfig
from learner.r2 import R2Schedule, episode_bonuses, max_bonus, rolling_success
from learner.replay import ReplayBuffer, concat_samples
from learner.sac import OnlineLearner

log = logging.getLogger(__name__)

DEMO_SEED_OFFSET = 500_000
"""Expert episodes use seeds seed * 1e6 + 500000 + i, agent episodes seed * 1e6 + i: never the same."""


@dataclass(frozen=True)
class OnlineTask:
    """What the loop needs from an environment (a gymnasium env with `info["success"]`)."""

    make_env: Callable[[], object]
    features: Callable[[dict], np.ndarray]
    """Observation -> float32 (D,) state features."""
    make_expert: Callable[[int], object]
    """seed -> a scripted policy with reset(seed) and act(obs)."""
    demo_reset_options: Callable[[object, list], list[dict]] | None = None
    """(env after a demo, the demo's observations) -> reset options starting from each of its states."""


@dataclass
class EpisodeRecord:
    """One agent episode, for the learning curve."""

    episode: int
    updates: int
    """Updates done before this episode was collected (pre-training included)."""
    env_steps: int
    """Agent transitions collected so far, this episode included (random interactions included)."""
    steps: int
    success: bool
    success_rate: float
    """Over the last `success_window` agent episodes, this one included."""
    bonus: float
    wall_s: float


@dataclass
class RunSummary:
    updates: int = 0
    env_steps: int = 0
    demo_episodes: int = 0
    demo_transitions: int = 0
    demo_failures_dropped: int = 0
    wall_s: float = 0.0
    updates_per_s: float = 0.0
    history: list[EpisodeRecord] = field(default_factory=list)

    def to_json_dict(self) -> dict:
        return {**{k: v for k, v in asdict(self).items() if k != "history"},
                "history": [asdict(h) for h in self.history]}


def _episode(env, act: Callable[[dict], np.ndarray], features: Callable[[dict], np.ndarray], seed: int,
             reset_options: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool, list]:
    """Run one episode; returns features (T+1, D), actions (T, A), rewards (T,), terminated, success, raw obs."""
    obs, info = env.reset(seed=seed, options=reset_options)
    raw, feats, actions, rewards = [obs], [features(obs)], [], []
    terminated = False
    while True:
        action = act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        raw.append(obs)
        feats.append(features(obs))
        actions.append(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    success = bool(info.get("episode_success", info.get("success", False)))
    return (np.asarray(feats, np.float32), np.asarray(actions, np.float32), np.asarray(rewards, np.float32),
            bool(terminated), success, raw)


class OnlineLoop:
    """See the module docstring. `run` may be called once."""

    def __init__(self, config: OnlineConfig, task: OnlineTask) -> None:
        self.config = config
        self.task = task
        self.env = task.make_env()
        self.rng = np.random.default_rng(config.seed)
        probe, _ = self.env.reset(seed=config.seed)
        self.obs_dim = int(task.features(probe).shape[0])
        self.action_dim = int(np.prod(self.env.action_space.shape))
        self.learner = OnlineLearner(config, self.obs_dim, self.action_dim)
        kwargs = dict(prioritized=config.prioritized, priority_exponent=config.priority_exponent, discount=config.discount)
        self.agent_buffer = ReplayBuffer(self.obs_dim, self.action_dim, config.replay_capacity, **kwargs)
        self.demo_buffer = (ReplayBuffer(self.obs_dim, self.action_dim, config.replay_capacity, **kwargs)
                            if config.demo_buffer == "separate" else self.agent_buffer)
        bonus = config.r2_bonus if config.r2_bonus is not None else max_bonus(
            config.success_reward, config.discount, config.r2_relabel_steps)
        self.schedule = R2Schedule(bonus if config.r2 else 0.0, config.r2_safety_patience,
                                   config.r2_safety_decay_updates, config.r2_scheduled_decay)
        self.successes: collections.deque[bool] = collections.deque(maxlen=config.success_window)
        self.demo_starts: list[dict] = []
        self.summary = RunSummary()
        self._agent_episodes = 0
        self._demo_seed = 0

    # --- data -----------------------------------------------------------------------------------

    def _bonuses(self, steps: int, success: bool) -> np.ndarray:
        return episode_bonuses(steps, success, self.schedule.bonus if self.config.r2 else 0.0, self.config.r2_relabel_steps)

    def _agent_transitions(self) -> int:
        return len(self.agent_buffer) - (self.agent_buffer.demo_transitions if self.demo_buffer is self.agent_buffer else 0)

    def add_demo(self) -> None:
        """One more successful expert episode in the demo buffer (failed ones are dropped, counted)."""
        for _ in range(50):
            seed = self.config.seed * 1_000_000 + DEMO_SEED_OFFSET + self._demo_seed
            self._demo_seed += 1
            expert = self.task.make_expert(seed)
            expert.reset(seed)
            feats, actions, rewards, terminated, success, raw = _episode(self.env, expert.act, self.task.features, seed)
            if success or not self.config.demos_successful_only:
                self.demo_buffer.add_episode(feats, actions, rewards, terminated, self._bonuses(len(actions), success),
                                             is_demo=True)
                self.summary.demo_episodes += 1
                self.summary.demo_transitions += len(actions)
                if self.config.reset_to_demo_fraction > 0 and self.task.demo_reset_options is not None:
                    self.demo_starts.extend(self.task.demo_reset_options(self.env.unwrapped, raw[:-1]))
                return
            self.summary.demo_failures_dropped += 1
        raise RuntimeError("the expert failed 50 episodes in a row")

    def _keep_demo_fraction(self) -> None:
        if self.config.num_initial_demos == 0:
            return  # the no-demonstrations experiment never adds any
        f = self.config.demo_fraction
        while self.demo_buffer.demo_transitions < f / (1.0 - f) * self._agent_transitions():
            self.add_demo()

    def _add_agent_episode(self, feats, actions, rewards, terminated, success) -> None:
        relabel = success and self.config.r2_relabel_online
        self.agent_buffer.add_episode(feats, actions, rewards, terminated, self._bonuses(len(actions), relabel))
        self.summary.env_steps += len(actions)

    def _random_interactions(self) -> None:
        while self.summary.env_steps < self.config.random_interactions:
            seed = self.config.seed * 1_000_000 + 900_000 + self.summary.env_steps
            act = lambda _obs: self.rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)  # noqa: E731
            feats, actions, rewards, terminated, success, _ = _episode(self.env, act, self.task.features, seed)
            self._add_agent_episode(feats, actions, rewards, terminated, success)

    def feature_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of every stored observation (both buffers)."""
        buffers = {id(b): b for b in (self.agent_buffer, self.demo_buffer)}.values()
        stacked = np.concatenate([b.obs[: len(b)] for b in buffers if len(b)])
        return stacked.mean(axis=0), stacked.std(axis=0)

    # --- updates --------------------------------------------------------------------------------

    def _beta(self) -> float:
        c = self.config
        return min(1.0, c.is_exponent_start + (1.0 - c.is_exponent_start) * self.summary.updates / c.is_anneal_updates)

    def sample_batch(self) -> list[tuple[ReplayBuffer, object]]:
        """Set R2's bonus for this update, then draw the batch: (buffer, Sample) parts; with a separate
        demo buffer round(B * demo_fraction) of the B transitions come from it."""
        c = self.config
        if c.r2:
            self.schedule.update(self.summary.updates, rolling_success(self.successes, c.success_window))
        kwargs = dict(beta=self._beta(), n_step=c.n_step, bonus_active=c.r2 and self.schedule.active)
        if self.demo_buffer is self.agent_buffer or len(self.demo_buffer) == 0:
            return [(self.agent_buffer, self.agent_buffer.sample(c.batch_size, self.rng, **kwargs))]
        n_demo = int(round(c.batch_size * c.demo_fraction))
        return [(self.agent_buffer, self.agent_buffer.sample(c.batch_size - n_demo, self.rng, **kwargs)),
                (self.demo_buffer, self.demo_buffer.sample(n_demo, self.rng, **kwargs))]

    def update(self) -> dict:
        """One update on a fresh batch, then the new priorities of its transitions."""
        c = self.config
        parts = self.sample_batch()
        metrics = self.learner.update(concat_samples([s for _, s in parts]))
        start = 0
        for buffer, part in parts:
            n = len(part.indices)
            buffer.update_priorities(part.indices, metrics["td_errors"][start:start + n], priority_eps=c.priority_eps,
                                     demo_bonus=c.demo_priority_bonus)
            start += n
        self.summary.updates += 1
        return metrics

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
        if c.normalise_observations:
            self.learner.set_normaliser(*self.feature_statistics())
        metrics: dict = {}
        for _ in range(min(c.pretrain_updates, total_updates)):
            metrics = self.update()
        owed = 0.0
        while self.summary.updates < total_updates:
            seed = c.seed * 1_000_000 + self._agent_episodes
            from_demo = bool(self.demo_starts) and self.rng.random() < c.reset_to_demo_fraction
            options = self.demo_starts[int(self.rng.integers(len(self.demo_starts)))] if from_demo else None
            act = lambda obs: self.learner.act(self.task.features(obs), explore=True, rng=self.rng)  # noqa: E731
            feats, actions, rewards, terminated, success, _ = _episode(self.env, act, self.task.features, seed, options)
            self._add_agent_episode(feats, actions, rewards, terminated, success)
            self._agent_episodes += 1
            if not from_demo:  # episodes started from a demo's state are not the task's success rate
                self.successes.append(success)
                record = EpisodeRecord(
                    episode=len(self.summary.history), updates=self.summary.updates, env_steps=self.summary.env_steps,
                    steps=len(actions), success=success,
                    success_rate=rolling_success(self.successes, c.success_window),
                    bonus=float(self.schedule.bonus), wall_s=time.perf_counter() - start)
                self.summary.history.append(record)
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
