"""The actor process: runs episodes in the cage and streams every one of them to storage over Zenoh.

Delivery is certain: each message is appended to the spool before it is published, an episode
leaves the spool only when storage acknowledges it, and unacknowledged episodes are resent whole —
when storage (re)appears on the bus, after `resend_after_s` without an answer, and on restart. An
episode storage rejects (a `rejected` Ack: it can never be stored from these bytes) is moved aside
to the spool's dead letters, kept, logged once and counted, and no longer resent.

    with open_session(config.bus) as session:
        ActorService(config, session).run(stop_event)
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator

import zenoh

from actors import plugins
from actors.cage import CageEnv
from actors.config import ActorConfig
from actors.policies import BUS_PREFIXES, INTERVENE_PREFIX, bus_policy, make_policy
from actors.runner import run_episode, type_by_who_acted
from actors.sinks import McapDirectorySink
from actors.spool import DEAD_LETTERS, Spool
from wire import codec
from wire.bus import put_data, sender_problem
from wire.errors import WireError
from wire.keys import Keys
from wire.messages import Ack, AckStatus, EpisodeEnd, EpisodeStart, EpisodeType, Message, StepBatch
from wire.telemetry import Telemetry

log = logging.getLogger(__name__)


class ActorService:
    def __init__(self, config: ActorConfig, session: zenoh.Session, telemetry: Telemetry | None = None) -> None:
        self.config = config
        self.telemetry = telemetry or Telemetry.from_env(config.actor_id)  # live view (docs/RERUN.md)
        self.session = session
        self.keys = Keys(config.bus.namespace)
        self.spool = Spool(config.spool_dir / config.actor_id)
        self.recovered = self.spool.recover()
        self.episodes_done = 0
        self.successes: list[bool] = []  # env success of each episode this run finished
        self.returns: list[float] = []  # total reward of each episode this run finished
        self.acked = 0
        self.resent = 0
        self.forged_acks = 0  # acks not signed by storage (with certificates): ignored, the episode kept
        self.dead_letters = 0  # episodes storage rejected, moved aside by this run
        self._acks: queue.SimpleQueue[tuple[str, str | None]] = queue.SimpleQueue()  # (episode id, rejection or None)
        self._storage_appeared = threading.Event()
        self._last_sent: dict[str, float] = {}  # episode id -> monotonic time of its last (re)send
        self._ack_sub = session.declare_subscriber(self.keys.acks_for(config.actor_id), self._on_ack)
        self._storage_watch = session.liveliness().declare_subscriber(
            f"{self.keys.prefix}/alive/storage/*", self._on_storage_liveliness, history=True
        )
        self._token = session.liveliness().declare_token(self.keys.alive("actor", config.actor_id))
        self.steps = 0  # environment steps produced by this process
        self._began = time.monotonic()
        self._policy = None  # until make_policy: a status query may arrive while the env and policy are built
        self._status = session.declare_queryable(self.keys.status("actor", config.actor_id), self._on_status)
        self._env = self.make_env()
        self._policy = self.make_policy()
        self._copy = McapDirectorySink(config.record_dir) if config.record_dir else None
        self.on_episode: Callable[[ActorService, EpisodeEnd], None] | None = None
        """Called after each finished episode (the command line prints a progress line from it)."""

    # --- what a variant of the actor may change (actors.teleop wraps both) ---------------------
    def make_env(self):
        if self.config.env is not None:  # any Gymnasium env (actors.plugins)
            return plugins.make_env(self.config.env, self.config.env_kwargs)
        return CageEnv(task=self.config.task, cameras=self.config.cameras, condition=self.config.condition,
                       labels=self.config.labels)

    def make_policy(self):
        if self.config.policy.startswith(BUS_PREFIXES):  # agent:, online:, intervene:<name>: weights from the bus
            policy = bus_policy(self.config.policy, self.session, self.keys, self.config.exploration_noise,
                                env=self._env, task=self.config.task, mistakes=self.config.mistakes,
                                rules=self.config.intervention_rules)
            if self.config.episode_type == EpisodeType.EVALUATION and hasattr(policy, "explore"):
                policy.explore = False  # evaluated as it would act, not as it explores
            return policy
        if plugins.is_plugin_policy(self.config.policy):
            return plugins.plugin_policy(self.config.policy, self._env)
        return make_policy(self.config.policy, self.config.task, self.config.seed, self.config.mistakes, env=self._env)

    def episode_messages(self, seed: int, options: dict | None) -> Iterator[Message]:
        """One episode's messages, as they are spooled and published. A policy that may hand over (the
        simulated intervener) has its episode held to its end, then typed by who acted."""
        messages = run_episode(self._env, self._policy, actor_id=self.config.actor_id, seed=seed,
                               condition=self.config.condition, reset_options=options,
                               episode_type=self.config.episode_type, batch_steps=self.config.batch_steps,
                               task=self.config.task if self.config.env is not None else None,
                               control_period_s=self.config.control_period_s)
        if not self.config.policy.startswith(INTERVENE_PREFIX):
            return messages
        held = list(messages)
        held[0] = type_by_who_acted(held[0], [m for m in held if isinstance(m, StepBatch)])
        return iter(held)

    @property
    def policy_version(self) -> int:
        """The version the current policy records on its episodes (0 for scripted policies)."""
        return getattr(self._policy, "version", 0)

    def status(self) -> dict:
        """What `flywheel up` and other tools see on the actor's status key."""
        elapsed = max(time.monotonic() - self._began, 1e-9)
        return {"actor_id": self.config.actor_id, "policy": self.config.policy, "task": self.config.task,
                "episodes": self.episodes_done, "acknowledged": self.acked, "in_spool": len(self.spool),
                "successes": sum(self.successes), "steps": self.steps, "steps_per_s": self.steps / elapsed,
                "forged_acks": self.forged_acks, "dead_letters": len(self.spool.dead_letters()),
                "policy_version": self.policy_version, "pid": os.getpid()}

    # --- bus callbacks (Zenoh threads): hand over to the actor loop ---------------------------
    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status("actor", self.config.actor_id), json.dumps(self.status()).encode())  # its own key: who answers a wildcard

    def _on_ack(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        forged = sender_problem(self.session, sample, "storage", payload)  # None without certificates
        if forged:  # never delete a spooled episode on the word of anyone but storage
            self.forged_acks += 1
            log.warning("actor %s: ignored an ack on %s: %s", self.config.actor_id, sample.key_expr, forged)
            return
        try:
            ack = codec.decode(payload)
        except WireError as e:
            log.warning("actor %s: bad ack on %s: %s", self.config.actor_id, sample.key_expr, e)
            return
        if isinstance(ack, Ack) and ack.status in (AckStatus.STORED, AckStatus.DUPLICATE):
            self._acks.put((ack.episode_id, None))
        elif isinstance(ack, Ack):  # the actor loop moves it aside (and logs it, once)
            self._acks.put((ack.episode_id, ack.detail or "rejected"))

    def _on_storage_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._storage_appeared.set()

    # --- publishing ------------------------------------------------------------------------------
    def _key(self, msg: Message) -> str:
        if isinstance(msg, EpisodeStart):
            return self.keys.episode_start(self.config.actor_id, msg.episode_id)
        if isinstance(msg, StepBatch):
            return self.keys.episode_steps(self.config.actor_id, msg.episode_id, msg.batch_index)
        return self.keys.episode_end(self.config.actor_id, msg.episode_id)

    def _publish(self, msg: Message, payload: bytes) -> None:
        put_data(self.session, self._key(msg), payload)

    def _resend(self, episode_id: str) -> None:
        for frame in self.spool.frames(episode_id):
            self._publish(codec.decode(frame), frame)
        self._last_sent[episode_id] = time.monotonic()
        self.resent += 1

    def service_spool(self) -> None:
        """Apply acknowledgements; resend what storage has not confirmed."""
        while True:
            try:
                episode_id, rejection = self._acks.get_nowait()
            except queue.Empty:
                break
            if rejection is None:
                if self.spool.acknowledge(episode_id):
                    self.acked += 1
            elif self.spool.dead_letter(episode_id, rejection):
                self.dead_letters += 1
                log.error("actor %s: storage rejected episode %s: %s; kept in %s, not resent", self.config.actor_id,
                          episode_id, rejection, self.spool.directory / DEAD_LETTERS)
            self._last_sent.pop(episode_id, None)
        resend_all = self._storage_appeared.is_set()
        self._storage_appeared.clear()
        now = time.monotonic()
        for episode_id in self.spool.pending():
            last = self._last_sent.get(episode_id)
            if resend_all or last is None or now - last >= self.config.resend_after_s:
                self._resend(episode_id)

    # --- the loop ------------------------------------------------------------------------------------
    def episodes(self, stop: threading.Event) -> Iterator[int]:
        i = self.episodes_done
        while not stop.is_set() and (self.config.episodes is None or i < self.config.episodes):
            yield i
            i += 1

    def run_one_episode(self, index: int, stop: threading.Event) -> bool:
        """Stream one episode; False if stopped mid-way (the spool then seals it as aborted)."""
        seed = self.config.seed + index
        cage_set = self.config.condition != "train" and self.config.env is None  # the cage's evaluation sets
        options = {"eval_set": self.config.condition, "index": index % 10} if cage_set else None
        for msg in self.episode_messages(seed, options):
            payload = self.spool.append(msg)
            self._publish(msg, payload)
            self.telemetry.actor_message(self.config.actor_id, msg)
            if self._copy is not None:
                self._copy.send(msg)
            if isinstance(msg, StepBatch):
                self.steps += msg.num_steps
            if isinstance(msg, EpisodeEnd):
                self._last_sent[msg.episode_id] = time.monotonic()
                self.successes.append(msg.env_success)
                self.returns.append(msg.total_reward)
                end = msg
            else:
                self.service_spool()
            if stop.is_set() and not isinstance(msg, EpisodeEnd):
                if self._copy is not None:
                    self._copy.close()
                self.spool.close()
                self.spool.recover()
                return False
        self.episodes_done += 1
        if self.on_episode is not None:
            self.service_spool()  # the acknowledgements so far, so the progress line counts them
            self.on_episode(self, end)
        return True

    def drain(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for every spooled episode to be acknowledged."""
        deadline = time.monotonic() + timeout_s
        while len(self.spool) and (remaining := deadline - time.monotonic()) > 0:
            try:  # wake on the next acknowledgement (or every 0.5 s to check resend timers)
                self._acks.put(self._acks.get(timeout=min(0.5, remaining)))
            except queue.Empty:
                pass
            self.service_spool()
        return len(self.spool) == 0

    def run(self, stop: threading.Event) -> int:
        """Produce the configured episodes, then drain the spool. Returns the episodes left unacknowledged."""
        self.service_spool()  # resend what a previous run left
        for index in self.episodes(stop):
            if not self.run_one_episode(index, stop):
                break
        drained = self.drain(self.config.stop_drain_timeout_s if stop.is_set() else self.config.drain_timeout_s)
        left = len(self.spool)
        log.info("actor %s: %d episodes, %d acknowledged, %d rejected (dead letters), %d resends, %d left in spool%s",
                 self.config.actor_id, self.episodes_done, self.acked, self.dead_letters, self.resent, left,
                 "" if drained else " (storage did not confirm)")
        return left

    def close(self) -> None:
        if hasattr(self._policy, "close"):
            self._policy.close()
        if self._copy is not None:
            self._copy.close()
        self.spool.close()
        self._env.close()
        self.telemetry.flush()
        self._status.undeclare()
        self._token.undeclare()
        self._storage_watch.undeclare()
        self._ack_sub.undeclare()
