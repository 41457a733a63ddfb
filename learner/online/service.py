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
  (safetensors, `learner.online.networks`) on `flywheel/<ns>/policy/<name>`; the latest answers queries on
  that key (late joiners) and is recorded in NES's policies table. Version = base + updates, base =
  the highest version NES has recorded for the name when the service started, so versions only rise,
  across restarts too.
- **Checkpoints** (`checkpoint_dir`, `learner.online.checkpoint`): before every broadcast, an atomic
  checkpoint of everything but the buffers (networks, targets, optimisers, log alpha, the frozen
  normaliser, R2's state and zeta's successes, the update count, the replay-ratio accounting, the NES
  watermark, the version). At start the newest readable one is resumed: training goes on from its
  update count S, pre-training not redone (only what remained of it), and base = max(recorded, the
  checkpoint's version) - S, so the first new version is above every earlier one. The buffers are
  refilled from NES: a fresh service's first query starts at time 0, so it takes every stored complete
  episode of the task again; those the
  checkpointed learner had taken (below its watermark's window, or among the ids it had seen) are not
  counted again in the replay ratio or zeta. Training resumes once a poll has caught up with NES. A
  checkpoint written under another config (`checkpoint_identity`) raises `CheckpointMismatch`.
- **Status**: JSON on `flywheel/<ns>/status/online_learner/<id>`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zenoh

from learner.online.checkpoint import (OnlineCheckpoint, load_latest_online_checkpoint, restore_trainer,
                                       save_online_checkpoint)
from learner.online.config import OnlineConfig
from learner.online.trainer import OnlineTrainer
from learner.online.r2 import rolling_success
from learner.rate_limiter import RateLimit, samples_allowed
from wire import codec
from wire.bus import BusConfig, declare_data_publisher, reply_latest
from wire.episode_file import EpisodeData
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import EpisodeStart, PolicyWeights, StepType, check_identifier
from wire.nes import NesClient, NesError
from wire.specs import wait_for_first_episode_start
from learner.online.networks import FrozenEncoder, StateFeatures, input_problems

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
    """The method: losses, buffers, R2, replay ratio, pre-training (learner.online.config)."""
    features: StateFeatures | FrozenEncoder
    """Observation -> features: state entries, or (SAC-PVE) a frozen encoder's features of cameras + proprio;
    sent with the weights (the encoder's too), so actors compute the same."""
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
    checkpoint_dir: Path | None = None
    """Where a checkpoint is saved before every broadcast and resumed from at start (None: no checkpoints)."""

    def __post_init__(self) -> None:
        if self.checkpoint_dir is not None:
            object.__setattr__(self, "checkpoint_dir", Path(self.checkpoint_dir))
        for name in ("policy_name", "task", "learner_id"):
            check_identifier(name, getattr(self, name))
        if min(self.publish_every, self.fetch_per_poll, self.updates_per_step, self.action_dim) < 1:
            raise ValueError("publish_every, fetch_per_poll, updates_per_step and action_dim must be >= 1")
        if not self.poll_interval_s > 0:
            raise ValueError("poll_interval_s must be positive")


def checkpoint_identity(config: OnlineServiceConfig) -> dict:
    """What a checkpoint must have been written under to be resumed: the method config and what sets the
    networks' shapes and the data (task, policy name, features, action size; with an encoder its path, in
    the method config, and its file's sha256, cameras and config, in the features). Publishing and polling
    settings may change across a restart."""
    return {"online": config.online.to_json_dict(), "policy_name": config.policy_name, "task": config.task,
            "action_dim": config.action_dim, "features": config.features.to_json_dict()}


def unit_actions(actions: np.ndarray, start: EpisodeStart) -> np.ndarray:
    """Actions as recorded, in the env's units (T, A), scaled to the [-1, 1] the tanh actors act in by the
    bounds the episode's start records (its env's action space); unchanged for [-1, 1] (the cage's). The
    `online:` actors scale back (actors.policies.online)."""
    low, high = start.action_bounds()
    if (low == -1).all() and (high == 1).all():
        return np.asarray(actions, np.float32)
    span = high - low
    unit = np.where(span > 0, 2.0 * (actions - low) / np.where(span > 0, span, 1.0) - 1.0, 0.0)
    return np.clip(unit, -1.0, 1.0).astype(np.float32)


def spec_problems(start: EpisodeStart, features: StateFeatures | FrozenEncoder, action_dim: int) -> list[str]:
    """Why an episode's recorded spec (its streams and action width) does not fit the learner's features and
    networks; [] if it does."""
    problems = [] if start.action_dim == action_dim else [f"action_dim {start.action_dim} != the learner's {action_dim}"]
    spec = features.spec if isinstance(features, FrozenEncoder) else features
    return problems + input_problems(spec, {s.name: tuple(s.shape) for s in start.streams})


def episode_transitions(data: EpisodeData, features: StateFeatures | FrozenEncoder) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """A stored episode (dm_env rows) as the trainer's episode: features (T+1, D) of every observation,
    actions (T, A) in [-1, 1] (`unit_actions`; the LAST row's zero action dropped), rewards (T,) received
    after each action (rows 1..T), and whether it ended in a true terminal (discount 0 on LAST) rather than
    a time-limit cut."""
    steps = data.steps
    if steps is None or len(steps.step_type) < 2 or int(steps.step_type[-1]) != StepType.LAST:
        raise WireError("episode", f"{data.start.episode_id}: not a complete episode of at least one transition")
    feats = features({k: np.asarray(v) for k, v in steps.observations.items()})
    return (feats, unit_actions(np.array(steps.action[:-1], np.float32), data.start),
            np.array(steps.reward[1:], np.float32), bool(steps.discount[-1] == 0.0))


def task_spec(nes: NesClient, task: str, stop: threading.Event, poll_interval_s: float = 1.0) -> EpisodeStart | None:
    """The start of the task's first complete stored episode: its streams, action width and bounds are what
    the learner's inputs are built from (for an env the learner knows nothing else about). Waits for one
    until `stop` (None then); storage not answering is retried."""
    return wait_for_first_episode_start(nes, task, stop, poll_interval_s, who="online learner")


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
        self.agent_steps_at_start = 0
        """Agent steps in the buffer when training began (the random interactions)."""
        self.caught_up = False
        """Whether the last poll took every episode NES had for this learner."""
        self.published, self.version, self._latest = 0, 0, None
        self.run_id = uuid.uuid4().hex[:12]
        self.resumed_from: OnlineCheckpoint | None = None
        self._refilling = False
        """Resumed after training had begun: waiting for NES's episodes to refill the buffers."""
        self._counted_since_ns: int | None = None
        self._counted_ids: frozenset[str] = frozenset()
        checkpoint = None
        if config.checkpoint_dir is not None:  # before anything is declared: a mismatch is raised right away
            checkpoint = load_latest_online_checkpoint(config.checkpoint_dir, checkpoint_identity(config))
        self.base_version = self._recorded_version()
        if checkpoint is not None:
            self._resume(checkpoint)
        self._began = time.monotonic()
        self._publisher = declare_data_publisher(session, self.keys.policy(config.policy_name))
        self._queryable = session.declare_queryable(self.keys.policy(config.policy_name), self._on_latest)
        self._status = session.declare_queryable(self.keys.status("online_learner", config.learner_id), self._on_status)
        self._token = session.liveliness().declare_token(self.keys.alive("online_learner", config.learner_id))

    def _resume(self, checkpoint: OnlineCheckpoint) -> None:
        """Networks, optimisers, R2 and counters from `checkpoint`; versions go on above every earlier one."""
        restore_trainer(self.trainer, checkpoint)
        state, updates = checkpoint.service, checkpoint.updates
        self.resumed_from, self.run_id = checkpoint, checkpoint.meta["run_id"]
        self.online_steps, self.agent_steps_at_start = int(state["online_steps"]), int(state["agent_steps_at_start"])
        # Episodes the checkpointed learner had taken: below its query window, or in the window's seen ids.
        # Refilled into the buffers again, but already counted in online_steps and the success rate.
        self._counted_since_ns = int(state["watermark_ns"]) - WATERMARK_SLACK_NS
        self._counted_ids = frozenset(state["seen"])
        self._refilling = bool(state["started"])
        # The next version is base + (more than `updates`): above the checkpoint's and every recorded one.
        self.base_version = max(self.base_version, int(state["version"])) - updates
        self.version = int(state["version"])
        weights = PolicyWeights.from_bytes(self.config.policy_name, self.version, updates,
                                           self.trainer.learner.actor_safetensors(self.config.features),
                                           created_time_ns=int(state["created_time_ns"]))
        self._latest = codec.encode(weights)  # late joiners get the checkpoint's (already published) version
        log.info("online learner: resumed at update %d from checkpoint %s (run %s, v%d, pre-training %s); "
                 "refilling the buffers from NES", updates, checkpoint.path, self.run_id, self.version,
                 "done" if state["pretraining_done"] else "not done")

    def _counted_before(self, episode_id: str, stored_ns: int) -> bool:
        """Whether the checkpointed learner this one resumed had already taken the episode."""
        if self._counted_since_ns is None:
            return False
        return stored_ns < self._counted_since_ns or episode_id in self._counted_ids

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
        rate = rolling_success(t.successes, self.config.online.success_window) if t.successes else 0.0
        resumed = self.resumed_from.updates if self.resumed_from is not None else None
        return {"learner_id": self.config.learner_id, "policy": self.config.policy_name, "task": self.config.task,
                "algorithm": self.config.online.algorithm, "updates": t.summary.updates, "version": self.version,
                "published": self.published, "started": self.started, "run_id": self.run_id,
                "resumed_from_update": resumed, "refilling": self._refilling,
                "demo_transitions": t.summary.demo_transitions,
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
        self.caught_up = False
        rows = self.nes.query(NEW_EPISODES_SQL, [c.task, since, c.policy_name], max_rows=100_000).rows
        added, caught_up = 0, True
        for episode_id, episode_type, version, stored_ns in rows:
            if episode_id in self.seen:
                continue
            if added >= c.fetch_per_poll:
                caught_up = False
                break
            data = self.nes.fetch_episode(episode_id)  # NesError: tried again at the next poll
            self.seen[episode_id] = int(stored_ns)
            self._watermark_ns = max(self._watermark_ns, int(stored_ns))
            try:
                problems = spec_problems(data.start, c.features, c.action_dim)
                if problems:
                    raise WireError("episode", f"its spec does not fit this learner: {'; '.join(problems)}")
                feats, actions, rewards, terminated = episode_transitions(data, c.features)
            except (WireError, KeyError, IndexError, ValueError) as e:
                self.counts["bad_episodes"] += 1
                log.error("online learner: skipped episode %s: %s", episode_id, e)
                continue
            success = bool(data.end.env_success) if data.end is not None else False
            counted = not self._counted_before(episode_id, int(stored_ns))
            self._add(episode_type, int(version), feats, actions, rewards, terminated, success, counted)
            added += 1
        self.caught_up = caught_up
        return added

    def _add(self, episode_type: str, version: int, feats, actions, rewards, terminated: bool, success: bool,
             counted: bool = True) -> None:
        """Into the buffers; `counted` False for an episode the checkpoint resumed from had already counted."""
        t = self.trainer
        if episode_type == "scripted":
            self.counts["demos"] += t.add_demo_episode(feats, actions, rewards, terminated, success)
            return
        t.add_agent_episode(feats, actions, rewards, terminated, success)
        if counted and (self.started or self._refilling):
            self.online_steps += len(actions)
        if version == 0:  # before any weights: uniform random actions, the papers' random interactions
            self.counts["random_episodes"] += 1
            return
        self.counts["agent_episodes"] += 1
        if not counted:
            return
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

    def save_checkpoint(self, version: int, created_time_ns: int) -> Path:
        """Everything but the buffers, as the checkpoint that `version` (about to be published) resumes from."""
        c, updates = self.config, self.trainer.summary.updates
        state = {"version": version, "base_version": self.base_version, "created_time_ns": created_time_ns,
                 "started": self.started, "pretraining_done": updates >= c.online.pretrain_updates,
                 "online_steps": self.online_steps, "agent_steps_at_start": self.agent_steps_at_start,
                 "watermark_ns": self._watermark_ns, "seen": sorted(self.seen), "counts": dict(self.counts),
                 "learner_id": c.learner_id, "publish_every": c.publish_every}
        path = save_online_checkpoint(c.checkpoint_dir, self.trainer, checkpoint_identity(c), state, self.run_id)
        log.debug("online learner: checkpoint %s", path)
        return path

    def publish(self) -> PolicyWeights:
        """Checkpoint (if configured), then the actor and normaliser as version base + updates: broadcast, kept
        for queries, recorded in NES. A failed save raises before anything is published."""
        updates = self.trainer.summary.updates
        version, created_ns = self.base_version + updates, time.time_ns()
        if self.config.checkpoint_dir is not None:
            self.save_checkpoint(version, created_ns)
        data = self.trainer.learner.actor_safetensors(self.config.features)
        weights = PolicyWeights.from_bytes(self.config.policy_name, version, updates, data, created_time_ns=created_ns)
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
        if not self.started and not self._begin():
            return False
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

    def _begin(self) -> bool:
        """Whether training can go on: fresh, once the initial buffer is in (the normaliser is then frozen);
        resumed, once the buffers are refilled (every stored episode taken; the normaliser is the checkpoint's)."""
        s = self.trainer.summary
        if self._refilling:
            if not (self.caught_up and s.env_steps > 0):
                return False
            self._refilling, self.started = False, True
            log.info("online learner: buffers refilled from NES (%d demos, %d agent steps); training on from "
                     "update %d", s.demo_episodes, s.env_steps, s.updates)
            return True
        if not self.ready():
            return False
        self.agent_steps_at_start = s.env_steps
        self.trainer.start_training()
        self.started = True
        log.info("online learner: %d demos, %d agent steps in; training (%d pre-training updates)", s.demo_episodes,
                 s.env_steps, max(0, self.config.online.pretrain_updates - s.updates))
        return True

    def done(self) -> bool:
        return self.config.max_updates is not None and self.trainer.summary.updates >= self.config.max_updates

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set() and not self.done():
            if not self.step():
                stop.wait(min(0.2, self.config.poll_interval_s))
        updates = self.trainer.summary.updates
        if self.started and updates % self.config.publish_every and self.base_version + updates > self.version:
            self.publish()  # what was learned since the last broadcast is sent (not again after a bare resume)

    def close(self) -> None:
        self._token.undeclare()
        self._status.undeclare()
        self._queryable.undeclare()
        self._publisher.undeclare()
