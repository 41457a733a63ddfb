"""The learner process: trains from fixed-ratio batches streamed from NES and broadcasts its policy.

Every `publish_every` updates it first saves a checkpoint, then puts the policy's weights
(`PolicyWeights`, version = learner step) on `flywheel/<ns>/policy/<name>`, and keeps answering
queries on that key with the latest version, so late-joining actors start from it. Because a
version is published only once its checkpoint is durable, a learner killed and restarted resumes
at or after the last version any actor saw: versions only ever rise, the lineage continues.

    with open_session(config.bus) as session:
        LearnerService(config, session).run(stop_event)
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import zenoh

from learner.d4pg.checkpoint import load_latest_checkpoint, save_checkpoint
from learner.d4pg.data import to_learner_batch
from learner.d4pg.learning import D4PGLearner
from learner.rate_limiter import RateLimit, can_sample
from learner.d4pg.weights import policy_to_safetensors
from wire import codec
from learner.d4pg.config import AgentConfig
from wire.batches import BatchStream, BatchTimeout
from wire.bus import BusConfig, declare_data_publisher, reply_latest
from wire.keys import Keys
from wire.messages import PolicyWeights, check_identifier
from wire.nes import NesClient, NesError
from wire.telemetry import Telemetry

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LearnerConfig:
    bus: BusConfig
    """How to reach storage (batches) and the actors (weights)."""
    policy_name: str = "lift_green"
    """Weights go to flywheel/<ns>/policy/<policy_name>; actors run it as `agent:<policy_name>`."""
    task: str = "lift_green"
    """Target task: 25% of each batch comes from its episodes."""
    reward_source: str = "env"
    """"env", "sketch:<annotator|any>" or "annotation:<task>:<version|latest>"."""
    task_share: float = 0.25
    """Share of each batch drawn from the target task's episodes; the rest from all of NES."""
    agent: AgentConfig = field(default_factory=lambda: AgentConfig(recurrent=False, batch_size=32, sequence_length=20))
    """Networks and losses."""
    checkpoint_dir: Path = Path("data/learner")
    """Checkpoints (and so the lineage) live here."""
    publish_every: int = 50
    """Updates between checkpoint + broadcast."""
    max_steps: int | None = None
    """Stop after this many learner steps in total (None: until stopped)."""
    prefetch: int = 4
    """Batches kept in flight from storage."""
    seed: int = 0
    learner_id: str = "learner-0"
    linger: bool = False
    """After max_steps, keep answering actors with the last weights until stopped (no more updates)."""
    rate_limit: RateLimit | None = None
    """Online runs: at most `samples_per_insert` trained rows per step durable in NES (learner/rate_limiter.py)."""
    safety_terminal: bool = False
    """Ask storage to treat the env's safety cut as a failure (SamplerConfig.safety_terminal); False: as
    recorded, a truncation."""
    all_filter: str = "complete"
    """"All of NES" the rest of each batch comes from (SQL over `episodes`); another env's learner narrows it
    to that env's episodes (`learner.d4pg.main.agent_for_spec`), whose streams its networks read."""
    image_encoder: torch.nn.Module | None = None
    """The pre-trained vision encoder's weights (`learner.pve.networks.ImageEncoder`, from
    `learner.d4pg.vision.encoder_agent`), given exactly when `agent.image_encoder` names one: a new run copies
    them into its networks, frozen; a resumed run keeps its checkpoint's copy, of the same file (its sha256)."""

    def __post_init__(self) -> None:
        check_identifier("policy_name", self.policy_name)
        check_identifier("task", self.task)
        check_identifier("learner_id", self.learner_id)
        object.__setattr__(self, "checkpoint_dir", Path(self.checkpoint_dir))
        if self.publish_every < 1 or self.prefetch < 1 or not 0 <= self.task_share <= 1:
            raise ValueError("publish_every and prefetch must be >= 1, task_share in [0, 1]")
        if (self.agent.image_encoder is None) != (self.image_encoder is None):
            raise ValueError("an agent on a pre-trained image encoder needs its weights (learner.d4pg.vision."
                             "encoder_agent), and only such an agent takes them")

    def sampler(self, agent: AgentConfig | None = None) -> dict:
        """The batch request for `agent`'s networks (default `self.agent`; a resumed run's, its checkpoint's):
        the streams they read."""
        agent = agent or self.agent
        request = {
            "task_filter": f"task = '{self.task}' AND complete",
            "task_share": self.task_share,
            "batch_size": agent.batch_size,
            "sequence_length": agent.sequence_length,
            "reward_source": self.reward_source,
            "streams": list(agent.input_keys),
            "seed": self.seed,
        }
        if self.all_filter != "complete":
            request["all_filter"] = self.all_filter
        if self.safety_terminal:  # only when asked: a storage from before the setting refuses unknown ones
            request["safety_terminal"] = True
        return request


class CheckpointMismatch(ValueError):
    """The checkpoint directory holds a run whose networks read other inputs than the task's episodes give, or
    read the cameras through another pre-trained encoder."""


def layout_of(agent: AgentConfig) -> tuple:
    """What a run's networks take and give: input streams and widths, action width and bounds."""
    return (agent.variant, agent.vector_widths, agent.action_dim, agent.action_bounds())


def encoder_reads(agent: AgentConfig) -> str:
    """A run's pre-trained encoder and the cameras its networks read through it, in words: "no pre-trained
    encoder", or "encoder sha256 0123456789ab on front_left, wrist"."""
    if agent.image_encoder is None:
        return "no pre-trained encoder"
    return f"encoder sha256 {agent.image_encoder_sha256[:12]} on {', '.join(agent.cameras)}"


def checkpoint_mismatch(saved: AgentConfig, now: AgentConfig, directory: Path, run_id: str) -> str | None:
    """Why a checkpoint's run (`saved`) cannot resume as `now`, in one line, or None: another pre-trained
    encoder (its file's sha256) or other cameras through it, or networks of other inputs or actions."""
    if (saved.image_encoder_sha256, saved.cameras if saved.image_encoder else ()) != \
            (now.image_encoder_sha256, now.cameras if now.image_encoder else ()):
        return (f"{directory} holds run {run_id}, trained with {encoder_reads(saved)}; this run has "
                f"{encoder_reads(now)}: give the same --encoder and --encoder-cameras, or another --checkpoint-dir")
    if layout_of(saved) != layout_of(now):
        return (f"{directory} holds run {run_id}, whose networks read "
                f"{', '.join(f'{n}[{w}]' for n, w in saved.vector_widths)} and act with {saved.action_dim} actions, "
                f"not this task's {', '.join(f'{n}[{w}]' for n, w in now.vector_widths)} and "
                f"{now.action_dim}; give another --checkpoint-dir")
    return None


class LearnerService:
    def __init__(self, config: LearnerConfig, session: zenoh.Session, telemetry: Telemetry | None = None) -> None:
        torch.set_num_threads(1)  # small networks on a shared 2-core machine (docs/BENCHMARKS.md)
        self.config = config
        self.telemetry = telemetry or Telemetry.from_env(config.learner_id)  # live view (docs/RERUN.md)
        self.keys = Keys(config.bus.namespace)
        self.learner = load_latest_checkpoint(config.checkpoint_dir)
        if self.learner is None:
            self.learner = D4PGLearner(config.agent, seed=config.seed, image_encoder=config.image_encoder)
            log.info("learner: new run %s", self.learner.run_id)
        else:
            log.info("learner: resumed run %s at step %d", self.learner.run_id, self.learner.steps)
            problem = checkpoint_mismatch(self.learner.config, config.agent, config.checkpoint_dir, self.learner.run_id)
            if problem:
                raise CheckpointMismatch(problem)
        self.metrics: dict[str, float] = {}
        self.published = 0
        self._published_step: int | None = None  # the learner step of the last broadcast
        self._latest: bytes | None = None
        self._publisher = declare_data_publisher(session, self.keys.policy(config.policy_name))
        self._queryable = session.declare_queryable(self.keys.policy(config.policy_name), self._on_latest)
        self._status = session.declare_queryable(self.keys.status("learner", config.learner_id), self._on_status)
        self._token = session.liveliness().declare_token(self.keys.alive("learner", config.learner_id))
        self.nes = NesClient(session, self.keys, timeout_s=5.0)
        self.stream = BatchStream(session, self.keys, config.sampler(self.learner.config), prefetch=config.prefetch, timeout_s=10.0)
        self.rate_limited = 0
        """step() calls that found the rate limit reached."""
        self._inserted, self._inserted_at = 0, float("-inf")
        if self.learner.steps:
            self.publish()  # late joiners get the resumed weights at once

    def _on_latest(self, query: zenoh.Query) -> None:
        reply_latest(query, self._latest)

    def _on_status(self, query: zenoh.Query) -> None:
        body = {"steps": self.learner.steps, "published": self.published, "run_id": self.learner.run_id,
                "lineage": self.learner.lineage[-5:], "waiting_for": self.stream.waiting_for, "rate_limited": self.rate_limited, **self.metrics}
        query.reply(self.keys.status("learner", self.config.learner_id), json.dumps(body).encode())  # its own key: who answers a wildcard

    def publish(self) -> PolicyWeights:
        """Checkpoint, then broadcast the policy as version = learner step."""
        save_checkpoint(self.config.checkpoint_dir, self.learner)
        weights = PolicyWeights.from_bytes(self.config.policy_name, self.learner.steps, self.learner.steps,
                                           policy_to_safetensors(self.learner), created_time_ns=time.time_ns())
        payload = codec.encode(weights)
        self._latest = payload
        self._publisher.put(payload)
        self.published += 1
        self._published_step = self.learner.steps
        self.telemetry.learner_published(self.learner.steps, weights.version)
        try:
            self.nes.record(weights)  # the policies table: lineage queryable by SQL
        except NesError as e:  # storage away: the broadcast stands, the row is missing
            log.warning("learner: could not record v%d in NES: %s", weights.version, e)
        log.info("learner: published %s v%d", self.config.policy_name, weights.version)
        return weights

    def inserted_steps(self, max_age_s: float = 1.0) -> int:
        """Time steps of complete episodes in NES (what the sampler draws from), re-asked at most every max_age_s."""
        if time.monotonic() - self._inserted_at >= max_age_s:
            try:
                rows = self.nes.query("SELECT coalesce(sum(num_steps), 0) FROM episodes WHERE complete "
                                      "AND file_path <> ''").rows
                self._inserted, self._inserted_at = int(rows[0][0]), time.monotonic()
            except NesError as e:  # storage away: keep the last count (the stream waits for storage anyway)
                log.warning("learner: cannot count inserted steps: %s", e)
        return self._inserted

    def rate_allows(self) -> bool:
        """True if the rate limit (if any) allows one more update of batch_size rows."""
        limit, rows = self.config.rate_limit, self.config.agent.batch_size
        if limit is None:
            return True
        sampled = self.learner.steps * rows  # checkpoints restore steps, so a restart keeps the ratio
        return can_sample(limit, self._inserted, sampled, rows) or can_sample(limit, self.inserted_steps(), sampled, rows)

    def step(self) -> bool:
        """One update (waiting at most the stream's timeout for a batch); False if none came or the
        rate limit holds the learner back (then it waits up to 0.2 s for new episodes first)."""
        if not self.rate_allows():
            self.rate_limited += 1
            time.sleep(0.2)  # a bounded wait for actors to insert; stop requests are checked between steps
            return False
        try:
            batch = self.stream.next(timeout_s=1.0)
        except BatchTimeout:
            return False
        agent = self.learner.config
        self.metrics = self.learner.step(to_learner_batch(batch, agent.action_low, agent.action_high))
        self.telemetry.learner_update(self.learner.steps, self.metrics)
        if self.learner.steps % self.config.publish_every == 0:
            self.publish()
        return True

    def done(self) -> bool:
        return self.config.max_steps is not None and self.learner.steps >= self.config.max_steps

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set() and not self.done():
            self.step()
        if self._published_step != self.learner.steps:
            self.publish()  # what was learned since the last broadcast is kept, and sent (and served, lingering)
        if self.config.linger and not stop.is_set():
            self.stream.close()  # no more batches: only late joiners' queries from here on
            log.info("learner: done at step %d; serving v%d until stopped", self.learner.steps, self.learner.steps)
            stop.wait()

    def close(self) -> None:
        self.stream.close()
        self.telemetry.flush()
        self._token.undeclare()
        self._status.undeclare()
        self._queryable.undeclare()
        self._publisher.undeclare()
