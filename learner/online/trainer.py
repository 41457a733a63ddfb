"""Buffers + R2 + updates of the online learners, fed whole episodes by whoever collects them.

    trainer = OnlineTrainer(method_config("sac-stir2"), obs_dim=21, action_dim=7)
    trainer.add_demo_episode(feats, actions, rewards, terminated, success)    # R2: bonus if it succeeded
    trainer.add_agent_episode(feats, actions, rewards, terminated, success)   # hindsight relabelling
    trainer.record_episode(steps, success, wall_s)                            # the success rate zeta
    trainer.start_training()                                                  # the normaliser, once
    metrics = trainer.update()                                                # R2 schedule, batch, step, PER

An episode is features (T+1, D) of every observation, actions (T, A), rewards (T,) received after
each action, `terminated` (a true terminal, not a time-limit cut) and `success`. R2 relabels when an
episode arrives whole: its last L non-final transitions get the current bonus b_k if it succeeded.
Two collectors drive it: `learner.online.loop.OnlineLoop` (its own env, one process) and
`learner.online.service.OnlineLearnerService` (episodes from NES, the distributed cluster).
"""

from __future__ import annotations

import collections
from dataclasses import asdict, dataclass, field

import numpy as np

from learner.online.config import OnlineConfig
from learner.online.r2 import R2Schedule, episode_bonuses, max_bonus, rolling_success
from learner.online.pixels import make_buffer, make_learner
from learner.online.replay import ReplayBuffer, concat_samples, discounted_return_to_go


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
    """Successes among the last `success_window` agent episodes (this one included) / `success_window`:
    episodes not yet seen count as failures until the window is full (thesis eq. 4.3's zeta)."""
    bonus: float
    wall_s: float
    critic_loss: float | None = None
    """The critic loss of the last update before this episode was recorded (None before any update)."""
    actor_loss: float | None = None
    """The actor loss of that update (SAC's or DDPG's term, without BC and L2, as `OnlineLearner.update` reports it)."""
    q_target: float | None = None
    """Mean 1-step Q target of the updates since the previous record (None before any update)."""
    bc_filter_pass: float | None = None
    """Share of the batches' demonstrations the BC Q-filter let through over those updates (None: no BC or no filter)."""
    sail_correction: float | None = None
    """Mean SAIL correction lambda (max(G, Q') - V) added to the batches' rewards over those updates (None: no SAIL)."""
    q_episode: float | None = None
    """Mean over this episode's steps of the critic's Q(s_t, a_t) (SAC: the smaller twin), from the critic that was
    current when it was collected (None before any update, and for the end-to-end pixel agent)."""
    return_episode: float | None = None
    """Mean over its steps of the Monte-Carlo return G_t = sum_k gamma^k r_{t+k} of the env's rewards to the episode's
    end (without R2's bonus or SAIL's correction); q_episode - return_episode is the critic's over-estimation. A
    time-limit cut counts nothing after it, so on failed episodes G_t is a lower bound."""
    return_episode_relabelled: float | None = None
    """The same with the R2 bonus this episode was relabelled with (the rewards its transitions train the critic
    on, SAIL's correction apart); equal to return_episode without R2 or when it failed."""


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


class OnlineTrainer:
    """The learner, its buffers and R2's schedule; see the module docstring."""

    def __init__(self, config: OnlineConfig, obs_dim: int, action_dim: int) -> None:
        self.config = config
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.rng = np.random.default_rng(config.seed)
        self.learner = make_learner(config, obs_dim, action_dim)  # with `pixels`, obs_dim is the proprio's width
        self.agent_buffer = make_buffer(config, obs_dim, action_dim)
        self.demo_buffer = make_buffer(config, obs_dim, action_dim) if config.demo_buffer == "separate" else self.agent_buffer
        bonus = config.r2_bonus if config.r2_bonus is not None else max_bonus(
            config.success_reward, config.discount, config.r2_relabel_steps)
        self.schedule = R2Schedule(bonus if config.r2 else 0.0, config.r2_safety_patience,
                                   config.r2_safety_decay_updates, config.r2_scheduled_decay)
        self.successes: collections.deque[bool] = collections.deque(maxlen=config.success_window)
        self.summary = RunSummary()
        self.last_losses: tuple[float, float] | None = None
        """(critic, actor) loss of the latest update, for the history."""
        self._since_record = collections.Counter()
        """Sums over the updates since the last record: Q targets, BC demonstrations and passes, SAIL corrections."""
        self._last_agent_episode: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        """The features, actions, env rewards and R2 bonuses of the agent episode added last."""

    # --- data -----------------------------------------------------------------------------------

    def _bonuses(self, steps: int, success: bool) -> np.ndarray:
        return episode_bonuses(steps, success, self.schedule.bonus if self.config.r2 else 0.0, self.config.r2_relabel_steps)

    def _agent_transitions(self) -> int:
        return len(self.agent_buffer) - (self.agent_buffer.demo_transitions if self.demo_buffer is self.agent_buffer else 0)

    def add_demo_episode(self, feats, actions, rewards, terminated: bool, success: bool, frames=None) -> bool:
        """A demonstration into the demo buffer (R2: the bonus if it succeeded); a failed one is dropped
        and counted when `demos_successful_only`. Returns whether it was kept. `frames` (T+1, K, 3, S, S):
        the pixel agent's."""
        if not success and self.config.demos_successful_only:
            self.summary.demo_failures_dropped += 1
            return False
        self.demo_buffer.add_episode(feats, actions, rewards, terminated, self._bonuses(len(actions), success), is_demo=True,
                                     frames=frames)
        self.summary.demo_episodes += 1
        self.summary.demo_transitions += len(actions)
        return True

    def demos_wanted(self) -> bool:
        """True while demonstrations are below `demo_fraction` of the stored transitions (never without demos)."""
        if self.config.num_initial_demos == 0:
            return False  # the no-demonstrations experiment never adds any
        f = self.config.demo_fraction
        return self.demo_buffer.demo_transitions < f / (1.0 - f) * self._agent_transitions()

    def add_agent_episode(self, feats, actions, rewards, terminated: bool, success: bool, frames=None) -> None:
        """An agent episode into the buffer, relabelled in hindsight by R2 if it succeeded."""
        relabel = success and self.config.r2_relabel_online
        terminated = bool(terminated) or self.config.time_limit_terminal
        bonuses = self._bonuses(len(actions), relabel)
        self._last_agent_episode = (np.asarray(feats)[: len(actions)], np.asarray(actions), np.asarray(rewards), bonuses)
        self.agent_buffer.add_episode(feats, actions, rewards, terminated, bonuses, frames=frames)
        self.summary.env_steps += len(actions)

    def record_episode(self, steps: int, success: bool, wall_s: float) -> EpisodeRecord:
        """Count an agent episode in the success rate zeta and the history."""
        self.successes.append(success)
        record = EpisodeRecord(
            episode=len(self.summary.history), updates=self.summary.updates, env_steps=self.summary.env_steps,
            steps=steps, success=success, success_rate=rolling_success(self.successes, self.config.success_window),
            bonus=float(self.schedule.bonus), wall_s=wall_s,
            **(dict(zip(("critic_loss", "actor_loss"), self.last_losses)) if self.last_losses else {}),
            **self._update_statistics(), **self._value_gap())
        self.summary.history.append(record)
        return record

    def _update_statistics(self) -> dict:
        """The record's means over the updates since the previous record, then start counting afresh."""
        n, out = self._since_record, {}
        if n["updates"]:
            out["q_target"] = n["q_target"] / n["updates"]
            if n["sail_updates"]:
                out["sail_correction"] = n["sail_correction"] / n["sail_updates"]
        if n["bc_demos"] and n["bc_filtered"]:
            out["bc_filter_pass"] = n["bc_passed"] / n["bc_demos"]
        self._since_record = collections.Counter()
        return out

    def _value_gap(self) -> dict:
        """q_episode and return_episode of the agent episode added last (see EpisodeRecord)."""
        if self._last_agent_episode is None or self.summary.updates == 0 or self.config.pixels:
            return {}
        feats, actions, rewards, bonuses = self._last_agent_episode
        self._last_agent_episode = None
        q = self.learner.q_values(feats, actions)
        return {"q_episode": float(np.mean(q)), "return_episode": self._mean_return(rewards),
                "return_episode_relabelled": self._mean_return(rewards + bonuses)}

    def _mean_return(self, rewards: np.ndarray) -> float:
        """Mean over t of G_t = sum_k gamma^k r_{t+k} to the episode's end."""
        return float(discounted_return_to_go(rewards, self.config.discount).mean())

    def feature_statistics(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of every stored observation (both buffers)."""
        buffers = {id(b): b for b in (self.agent_buffer, self.demo_buffer)}.values()
        stacked = np.concatenate([b.obs[: len(b)] for b in buffers if len(b)])
        return stacked.mean(axis=0), stacked.std(axis=0)

    def start_training(self) -> None:
        """Freeze the normaliser on what is stored now (the initial buffer), if the config asks for it."""
        if self.config.normalise_observations:
            self.learner.set_normaliser(*self.feature_statistics())

    # --- updates --------------------------------------------------------------------------------

    def _beta(self) -> float:
        c = self.config
        return min(1.0, c.is_exponent_start + (1.0 - c.is_exponent_start) * self.summary.updates / c.is_anneal_updates)

    def sample_batch(self) -> list[tuple[ReplayBuffer, object]]:
        """Set R2's bonus for this update, then draw the batch: (buffer, Sample) parts; with a separate
        demo buffer round(B * demo_fraction) of the B transitions come from it."""
        c = self.config
        if c.r2:  # zeta over the whole window, the safety clock only once it is full (r2.py, eq. 4.3)
            self.schedule.update(self.summary.updates, rolling_success(self.successes, c.success_window),
                                 window_full=len(self.successes) >= c.success_window)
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
        self.last_losses = (metrics["critic_loss"], metrics["actor_loss"])
        n = self._since_record
        n["updates"] += 1
        n["q_target"] += metrics["q_mean"]
        if "sail_correction" in metrics:
            n["sail_updates"] += 1
            n["sail_correction"] += metrics["sail_correction"]
        if "bc_passed" in metrics:
            n["bc_filtered"] += 1
            n["bc_demos"] += metrics["bc_demos"]
            n["bc_passed"] += metrics["bc_passed"]
        return metrics
