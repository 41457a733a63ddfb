"""The distributed online learner: SAC / DDPG + R2 / STIR2 fed by the episodes that land in NES.

    with open_session(config.bus) as session:
        OnlineLearnerService(config, session).run(stop_event)

The same `OnlineTrainer` as the one-process `OnlineLoop`, fed by storage instead of an env:

- **Data**: every `poll_interval_s` it asks NES for the task's complete episodes it has not seen
  (`scripted` ones, and `agent` ones of its own policy name), fetches each whole, turns it into
  transitions with the cage's state features (the `StateFeatures` its weights carry, so the actors
  compute the same) and adds it: `scripted` = a demonstration, `agent` = agent data, relabelled by R2
  on arrival (storage delivers whole episodes: exactly when R2 relabels). Agent episodes of version 0
  (the online actors' uniform random actions before any weights) are the random interactions; those
  of a learned version count in the success rate zeta that sets R2's bonus.
- **Updates**: once `num_initial_demos` demonstrations and `random_interactions` agent steps are in,
  the normaliser is frozen and `pretrain_updates` updates run; then updates follow the replay ratio
  with `learner.rate_limiter`'s rule: sampled transitions (updates after pre-training x batch) at most
  `replay_ratio` x the agent steps ingested since training began, plus two batches. Actors are never
  held back; if they run ahead the learner simply never waits.
- **Weights**: every `publish_every` updates the actor and normaliser go out as `PolicyWeights`
  (safetensors, `wire.online_actor`) on `flywheel/<ns>/policy/<name>`; the latest answers queries on
  that key (late joiners) and is recorded in NES's policies table. Version = the highest version NES
  has recorded for the name when the service started + its updates, so versions only rise, across
  restarts too (a restart does not resume training: there is no checkpoint of the buffers).
- **Status**: JSON on `flywheel/<ns>/status/online_learner/<id>`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
import zenoh

from learner.online_config import OnlineConfig
from learner.online_trainer import OnlineTrainer
from learner.rate_limiter import RateLimit, samples_allowed
from wire import codec
from wire.bus import BusConfig, declare_data_publisher, reply_latest
from wire.episode_file import EpisodeData
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import PolicyWeights, StepType, check_identifier
from wire.nes import NesClient, NesError
from wire.online_actor import StateFeatures

log = logging.getLogger(__name__)

NEW_EPISODES_SQL = (
    "SELECT episode_id, episode_type, policy_version, stored_time_ns FROM episodes "
    "WHERE task = ? AND complete AND file_path <> '' AND stored_time_ns >= ? "
    "AND (episode_type = 'scripted' OR (episode_type = 'agent' AND policy_name = ?)) "
    "ORDER BY stored_time_ns, episode_id"
)
WATERMARK_SLACK_NS = 10 * 10**9
"""Re-ask this far behind the newest commit seen: rows committed concurrently may carry earlier times."""


@dataclass(frozen=True)
class OnlineServiceConfig:
    bus: BusConfig
    online: OnlineConfig
    """The method: losses, buffers, R2, replay ratio, pre-training (learner.online_config)."""
    features: StateFeatures
    """Observation -> state features; sent with the weights, so actors compute the same."""
    policy_name: str = "reach"
    """Weights go to flywheel/<ns>/policy/<policy_name>; actors run it as `online:<policy_name>`."""
    task: str = "reach"
    """Only this task's episodes are learned from."""
    action_dim: int = 7
    publish_every: int = 100
    """Updates between broadcasts."""
    max_updates: int | None = None
    """Stop after this many updates (None: until stopped)."""
    poll_interval_s: float = 0.5
    """How often NES is asked for new episodes."""
    fetch_per_poll: int = 64
    """Episodes fetched per poll at most (the rest come at the next)."""
    updates_per_step: int = 20
    """Updates per `step()` at most, so polls and stop requests are never far apart."""
    learner_id: str = "online-0"

    def __post_init__(self) -> None:
        for name in ("policy_name", "task", "learner_id"):
            check_identifier(name, getattr(self, name))
        if min(self.publish_every, self.fetch_per_poll, self.updates_per_step, self.action_dim) < 1:
            raise ValueError("publish_every, fetch_per_poll, updates_per_step and action_dim must be >= 1")
        if not self.poll_interval_s > 0:
            raise ValueError("poll_interval_s must be positive")


def episode_transitions(data: EpisodeData, features: StateFeatures) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """A stored episode (dm_env rows) as the trainer's episode: features (T+1, D) of every observation,
    actions (T, A) (the LAST row's zero action dropped), rewards (T,) received after each action (rows
    1..T), and whether it ended in a true terminal (discount 0 on LAST) rather than a time-limit cut."""
    steps = data.steps
    if steps is None or len(steps.step_type) < 2 or int(steps.step_type[-1]) != StepType.LAST:
        raise WireError("episode", f"{data.start.episode_id}: not a complete episode of at least one transition")
    feats = features({k: np.asarray(v) for k, v in steps.observations.items()})
    return (feats, np.array(steps.action[:-1], np.float32), np.array(steps.reward[1:], np.float32),
            bool(steps.discount[-1] == 0.0))


class OnlineLearnerService:
    """See the module docstring: `step()` polls, trains and publishes; `run(stop)` loops over it."""

    def __init__(self, config: OnlineServiceConfig, session: zenoh.Session) -> None:
        torch.set_num_threads(1)  # small networks on a shared machine (docs/BENCHMARKS.md)
        torch.manual_seed(config.online.seed)
        self.config = config
        self.keys = Keys(config.bus.namespace)
        self.nes = NesClient(session, self.keys, timeout_s=5.0)
        self.trainer = OnlineTrainer(config.online, config.features.dim, config.action_dim)
        c = config.online
        self.limit = RateLimit(c.replay_ratio, 1, tolerance=2.0 * c.batch_size)
        self.counts = {"demos": 0, "agent_episodes": 0, "random_episodes": 0, "bad_episodes": 0, "nes_errors": 0,
                       "rate_limited": 0}
        self.seen: dict[str, int] = {}
        """Episode id -> stored_time_ns of the episodes taken, pruned below the query's window."""
        self._watermark_ns = 0
        self._polled_at = float("-inf")
        self.started = False
        """True once the initial buffer is in and the normaliser is frozen."""
        self.online_steps = 0
        """Agent steps ingested since training began: the rate limiter's inserts."""
        self.published, self.version, self._latest = 0, 0, None
        self.base_version = self._recorded_version()
        self._began = time.monotonic()
        self._publisher = declare_data_publisher(session, self.keys.policy(config.policy_name))
        self._queryable = session.declare_queryable(self.keys.policy(config.policy_name), self._on_latest)
        self._status = session.declare_queryable(self.keys.status("online_learner", config.learner_id), self._on_status)
        self._token = session.liveliness().declare_token(self.keys.alive("online_learner", config.learner_id))

    def _recorded_version(self, attempts: int = 10) -> int:
        """The newest version NES has for the policy name (0 if none): new versions go above it."""
        for attempt in range(attempts):
            try:
                rows = self.nes.query("SELECT coalesce(max(version), 0) FROM policies WHERE name = ?",
                                      [self.config.policy_name]).rows
                return int(rows[0][0])
            except NesError as e:
                log.warning("online learner: no recorded versions yet (%s); attempt %d", e, attempt + 1)
                time.sleep(1.0)
        raise RuntimeError("storage did not answer: cannot know which policy versions exist")

    # --- bus callbacks ----------------------------------------------------------------------------
    def _on_latest(self, query: zenoh.Query) -> None:
        reply_latest(query, self._latest)

    def status(self) -> dict:
        t = self.trainer
        rate = t.summary.history[-1].success_rate if t.summary.history else 0.0
        return {"learner_id": self.config.learner_id, "policy": self.config.policy_name, "task": self.config.task,
                "algorithm": self.config.online.algorithm, "updates": t.summary.updates, "version": self.version,
                "published": self.published, "started": self.started, "demo_transitions": t.summary.demo_transitions,
                "agent_steps": t.summary.env_steps, "success_rate": rate, "r2_bonus": float(t.schedule.bonus),
                "updates_per_s": t.summary.updates / max(1e-9, time.monotonic() - self._began), **self.counts}

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status("online_learner", self.config.learner_id), json.dumps(self.status()).encode())

    # --- data ---------------------------------------------------------------------------------------
    def ingest(self) -> int:
        """Fetch and add the episodes NES has that this learner has not seen; returns how many were added."""
        c = self.config
        since = max(0, self._watermark_ns - WATERMARK_SLACK_NS)
        self.seen = {k: t for k, t in self.seen.items() if t >= since}  # older ones the query no longer returns
        rows = self.nes.query(NEW_EPISODES_SQL, [c.task, since, c.policy_name], max_rows=100_000).rows
        added = 0
        for episode_id, episode_type, version, stored_ns in rows:
            if episode_id in self.seen:
                continue
            if added >= c.fetch_per_poll:
                break
            data = self.nes.fetch_episode(episode_id)  # NesError: tried again at the next poll
            self.seen[episode_id] = int(stored_ns)
            self._watermark_ns = max(self._watermark_ns, int(stored_ns))
            try:
                feats, actions, rewards, terminated = episode_transitions(data, c.features)
            except (WireError, KeyError, IndexError, ValueError) as e:
                self.counts["bad_episodes"] += 1
                log.error("online learner: skipped episode %s: %s", episode_id, e)
                continue
            success = bool(data.end.env_success) if data.end is not None else False
            self._add(episode_type, int(version), feats, actions, rewards, terminated, success)
            added += 1
        return added

    def _add(self, episode_type: str, version: int, feats, actions, rewards, terminated: bool, success: bool) -> None:
        t = self.trainer
        if episode_type == "scripted":
            self.counts["demos"] += t.add_demo_episode(feats, actions, rewards, terminated, success)
            return
        t.add_agent_episode(feats, actions, rewards, terminated, success)
        if self.started:
            self.online_steps += len(actions)
        if version == 0:  # before any weights: uniform random actions, the papers' random interactions
            self.counts["random_episodes"] += 1
            return
        self.counts["agent_episodes"] += 1
        record = t.record_episode(len(actions), success, time.monotonic() - self._began)
        if record.episode % 20 == 0:
            log.info("online learner: agent episode %d (v%d) updates %d success rate %.2f bonus %.2f",
                     record.episode, version, record.updates, record.success_rate, record.bonus)

    def ready(self) -> bool:
        c, s = self.config.online, self.trainer.summary
        return s.demo_episodes >= c.num_initial_demos and s.env_steps >= c.random_interactions and s.env_steps > 0

    # --- updates and weights -----------------------------------------------------------------------
    def updates_allowed(self) -> int:
        """Updates the replay ratio allows now: pre-training first, then rate_limiter's rule."""
        c, updates = self.config.online, self.trainer.summary.updates
        if updates < c.pretrain_updates:
            return c.pretrain_updates - updates
        return samples_allowed(self.limit, self.online_steps + 1, (updates - c.pretrain_updates) * c.batch_size) // c.batch_size

    def publish(self) -> PolicyWeights:
        """The actor and normaliser as version base + updates, broadcast, kept for queries, recorded in NES."""
        updates = self.trainer.summary.updates
        data = self.trainer.learner.actor_safetensors(self.config.features)
        weights = PolicyWeights.from_bytes(self.config.policy_name, self.base_version + updates, updates, data,
                                           created_time_ns=time.time_ns())
        payload = codec.encode(weights)
        self._latest = payload
        self._publisher.put(payload)
        self.published, self.version = self.published + 1, weights.version
        try:
            self.nes.record(weights)
        except NesError as e:  # storage away: the broadcast stands, the row is missing
            log.warning("online learner: could not record v%d in NES: %s", weights.version, e)
        log.info("online learner: published %s v%d (%d updates)", self.config.policy_name, weights.version, updates)
        return weights

    def step(self) -> bool:
        """Poll NES if due, then up to `updates_per_step` updates; False if nothing could be done."""
        now = time.monotonic()
        if now - self._polled_at >= self.config.poll_interval_s:
            self._polled_at = now
            try:
                self.ingest()
            except NesError as e:
                self.counts["nes_errors"] += 1
                log.warning("online learner: NES: %s", e)
        if not self.started:
            if not self.ready():
                return False
            self.trainer.start_training()
            self.started = True
            log.info("online learner: %d demos, %d agent steps in; training", self.trainer.summary.demo_episodes,
                     self.trainer.summary.env_steps)
        n = min(self.updates_allowed(), self.config.updates_per_step)
        if self.config.max_updates is not None:
            n = min(n, self.config.max_updates - self.trainer.summary.updates)
        if n <= 0:
            self.counts["rate_limited"] += 1
            return False
        for _ in range(n):
            self.trainer.update()
            if self.trainer.summary.updates % self.config.publish_every == 0:
                self.publish()
        return True

    def done(self) -> bool:
        return self.config.max_updates is not None and self.trainer.summary.updates >= self.config.max_updates

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set() and not self.done():
            if not self.step():
                stop.wait(min(0.2, self.config.poll_interval_s))
        if self.started and self.trainer.summary.updates and self.trainer.summary.updates % self.config.publish_every:
            self.publish()  # what was learned since the last broadcast is sent

    def close(self) -> None:
        self._token.undeclare()
        self._status.undeclare()
        self._queryable.undeclare()
        self._publisher.undeclare()
