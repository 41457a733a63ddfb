"""The reward service: learns a reward model per task from sketches, and annotates every episode with it.

Each `step()`, for every configured task:
  1. train — when the task has `min_sketches` sketches and no model, or `retrain_every` more than the
     latest model was trained on: fetch the sketched episodes, train, save the weights under
     `<model_dir>/<task>/v<version>/` (safetensors + config), then record the version in NES;
  2. annotate — the latest version's predicted reward for up to `annotate_batch` complete episodes it
     has not annotated yet, old and new alike, each stored in NES keyed by (episode, task, version).

The network's inputs come from the task's recorded spec (`model_config_for_spec`, read from the task's first
stored episode): the cage's proprio and privileged (or cameras) for the cage's tasks, every value of the 1-D
streams for another env's (`flywheel actor --env`). Episodes whose streams do not fit a model are left
unannotated by it. With `config.encoder`, the pixel models read a pre-trained vision encoder's frozen features
(`reward_service.vision`): each model's weights hold that encoder, and its config and its NES record name the
file's sha256; a task whose newest model read another encoder (or none) gets a model on this one as soon as
it has `min_sketches` sketches.

Everything goes through NES's queryables (`wire.nes.NesClient`); nothing is kept only in memory. After
a crash the same queries find what is left; NES stores an annotation at most once per model version,
and a model version is recorded only after its weights are on disk.

    with open_session(config.bus) as session:
        RewardService(config, session).run(stop_event)
"""

from __future__ import annotations

import collections
import json
import logging
import os
import signal
import threading
import time
from dataclasses import replace

import numpy as np
import torch
import zenoh

from reward_service.config import RewardServiceConfig
from reward_service.losses import PAPER_CONSTANTS
from learner.d4pg.config import is_cage_layout, vector_streams_of
from reward_service.networks import RewardModelConfig, RewardNet, predict_rewards, shape_problem
from reward_service.training import RewardExample, TrainConfig, load_reward_model, save_reward_model, train_reward_model
from reward_service.vision import with_pretrained_encoder
from wire.keys import Keys
from wire.messages import EpisodeStart, RewardAnnotation, RewardModelRecord
from wire.nes import NesClient, NesError
from wire.specs import describe, first_episode_start
from wire.telemetry import Telemetry

log = logging.getLogger(__name__)

SKETCHES_SQL = (
    "SELECT s.episode_id, s.annotator, s.step_values FROM reward_sketches s "
    "JOIN episodes e ON e.episode_id = s.episode_id WHERE s.task = ? AND e.complete ORDER BY s.id"
)
UNANNOTATED_SQL = (
    "SELECT e.episode_id FROM episodes e WHERE e.complete AND e.file_path <> '' AND NOT EXISTS ("
    "SELECT 1 FROM reward_annotations a WHERE a.episode_id = e.episode_id AND a.task = ? AND a.version = ?) "
    "ORDER BY e.start_time_ns, e.episode_id LIMIT ?"
)


class LayoutError(ValueError):
    """A task's recorded streams cannot feed the configured reward network (one line, for the user)."""


def model_config_for_spec(variant: str, start: EpisodeStart | None) -> RewardModelConfig:
    """The reward network of a task whose first stored episode started as `start`: the cage's layout (or no
    episode yet) gives `RewardModelConfig(variant)`, as ever; another env's, the state variant on every value
    of its 1-D non-image streams in the order recorded. LayoutError for what reads the cage's layouts only
    (the pixel variant) or a spec with no 1-D stream."""
    if start is None:
        return RewardModelConfig(variant=variant)
    defaults = RewardModelConfig()
    vectors = vector_streams_of(start.streams)
    if is_cage_layout(vectors, defaults.proprio_dim, defaults.privileged_dim):
        return RewardModelConfig(variant=variant)
    theirs = f"task {start.task}: its episodes record {describe(start)}, not the cage's proprio[24] and privileged[60]"
    if variant != "state":
        raise LayoutError(f"{theirs}; the pixel reward network reads the cage's cameras and proprio only "
                          "(another env's task: --variant state, on its recorded streams)")
    if not vectors:
        raise LayoutError(f"{theirs}; the state reward network needs at least one 1-D stream that is not an image")
    try:
        return RewardModelConfig(variant="state", streams=vectors)
    except ValueError as e:
        raise LayoutError(f"{theirs}; {e}") from None


def values_from_blob(value) -> np.ndarray:
    """Per-step values as NES returns them over the bus: a hex string of little-endian float32."""
    raw = bytes.fromhex(value) if isinstance(value, str) else bytes(value)
    return np.frombuffer(raw, "<f4")


class RewardService:
    def __init__(self, config: RewardServiceConfig, session: zenoh.Session, telemetry: Telemetry | None = None) -> None:
        if config.variant == "state" or config.encoder is not None:
            # The state MLP is tiny (so is the head on a frozen encoder's features): on a shared 2-core machine
            # two OpenMP threads made a training step ~40x slower than one (docs/REWARD.md).
            torch.set_num_threads(1)
        self.config = config
        # (a pixel config naming the encoder, its weights): EncoderRefused, one line, for one it cannot use
        self._encoder = None if config.encoder is None else \
            with_pretrained_encoder(RewardModelConfig(variant=config.variant), config.encoder)
        self.telemetry = telemetry or Telemetry.from_env(config.service_id)  # live view (docs/RERUN.md)
        self.keys = Keys(config.bus.namespace)
        self.nes = NesClient(session, self.keys, timeout_s=config.nes_timeout_s)
        self.stats: collections.Counter[str] = collections.Counter()
        self._models: dict[tuple[str, int], RewardNet] = {}
        self._kill_after = int(os.environ.get("FLYWHEEL_REWARD_KILL_AFTER", "0"))
        self._unusable: set[tuple[str, int, str]] = set()  # (task, version, episode) it cannot annotate
        self.model_configs: dict[str, RewardModelConfig] = {}  # per task, from its recorded spec
        self._status = session.declare_queryable(self.keys.status("reward", config.service_id), self._on_status)
        self._token = session.liveliness().declare_token(self.keys.alive("reward", config.service_id))

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status("reward", self.config.service_id), json.dumps(dict(self.stats)).encode())  # its own key

    # --- models ------------------------------------------------------------------------------
    def latest_model(self, task: str) -> tuple[int, int] | None:
        """(version, sketches it was trained on) of the task's newest model in NES."""
        rows = self.nes.query("SELECT version, num_sketches FROM reward_models WHERE task = ? "
                              "ORDER BY version DESC LIMIT 1", [task]).rows
        return (int(rows[0][0]), int(rows[0][1])) if rows else None

    def sketch_count(self, task: str) -> int:
        return int(self.nes.query("SELECT count(*) FROM reward_sketches WHERE task = ?", [task]).rows[0][0])

    def needs_training(self, task: str) -> bool:
        latest, count = self.latest_model(task), self.sketch_count(task)
        if latest is None or (self._encoder is not None and self.model_encoder(task, latest[0]) != self.encoder_sha256):
            return count >= self.config.min_sketches
        return count - latest[1] >= self.config.retrain_every

    @property
    def encoder_sha256(self) -> str:
        """The sha256 of the encoder file the service's models read ("" without one)."""
        return "" if self._encoder is None else self._encoder[0].image_encoder_sha256

    def model_encoder(self, task: str, version: int) -> str:
        """The sha256 of the encoder a recorded model version read, as its NES record says ("": none)."""
        rows = self.nes.query("SELECT metrics_json FROM reward_models WHERE task = ? AND version = ?", [task, version]).rows
        return str(json.loads(rows[0][0]).get("encoder_sha256", "")) if rows else ""

    def model_config(self, task: str) -> RewardModelConfig:
        """The task's reward network (`model_config_for_spec` of its first stored episode), asked of NES once
        the task has an episode; NesError if storage does not answer, LayoutError if it cannot be built."""
        if task not in self.model_configs:
            start = first_episode_start(self.nes, task)
            config = model_config_for_spec(self.config.variant, start)
            if self._encoder is not None:  # the cage's cameras through the frozen encoder
                reading = self._encoder[0]
                config = replace(config, image_encoder=reading.image_encoder,
                                 image_encoder_sha256=reading.image_encoder_sha256)
            if start is None:
                return config
            self.model_configs[task] = config
        return self.model_configs[task]

    def _examples(self, task: str, model_config: RewardModelConfig) -> list[RewardExample]:
        keys = model_config.input_keys
        episodes: dict[str, dict[str, np.ndarray]] = {}
        examples = []
        for episode_id, annotator, blob in self.nes.query(SKETCHES_SQL, [task], max_rows=100_000).rows:
            if episode_id not in episodes:
                steps = self.nes.fetch_episode(episode_id).steps
                problem = ("lacks " + str(keys)) if not set(keys) <= set(steps.observations) else \
                    shape_problem(model_config, steps.observations)
                if problem:
                    log.warning("reward: episode %s: %s; its sketches are not used", episode_id, problem)
                    episodes[episode_id] = {}
                    continue
                episodes[episode_id] = {k: steps.observations[k] for k in keys}
            if episodes[episode_id]:
                examples.append(RewardExample(episode_id, episodes[episode_id], values_from_blob(blob), annotator))
        return examples

    def train(self, task: str) -> int:
        """Train and record the task's next model version; returns it."""
        model_config = self.model_config(task)
        began = time.perf_counter()
        examples = self._examples(task, model_config)
        if not examples:
            raise RuntimeError(f"no usable sketched episodes for {task}")
        latest = self.latest_model(task)
        version = 1 if latest is None else latest[0] + 1
        constants = replace(PAPER_CONSTANTS, mu_s=self.config.mu_s, mu_r=self.config.mu_r)
        weights = self._encoder[1] if model_config.image_encoder is not None else None
        model, report = train_reward_model(examples, model_config, self.config.train_steps, seed=self.config.seed + version,
                                           train_config=TrainConfig(constants=constants), image_encoder=weights)
        save_reward_model(model, self.config.model_dir / task / f"v{version}")  # weights first, then the record
        metrics = {**report.to_json_dict(), "episodes": len({x.episode_id for x in examples}),
                   "wall_s": round(time.perf_counter() - began, 2), "variant": self.config.variant,
                   "train_steps": self.config.train_steps, "mu_s": self.config.mu_s, "mu_r": self.config.mu_r}
        if model_config.image_encoder is not None:  # which encoder this version, and every annotation it makes, reads
            metrics.update(encoder=str(self.config.encoder), encoder_sha256=model_config.image_encoder_sha256)
        self.nes.record(RewardModelRecord(task, version, len(examples), json.dumps(metrics, default=float),
                                          created_time_ns=time.time_ns()))
        self._models[(task, version)] = model
        self.stats["models_trained"] += 1
        self._show_model(task, version, model, examples, report.val_episode_ids, metrics)
        log.info("reward: %s v%d trained on %d sketches of %d episodes in %.1f s", task, version, len(examples),
                 metrics["episodes"], metrics["wall_s"])
        return version

    def _show_model(self, task: str, version: int, model: RewardNet, examples: list[RewardExample],
                    val_ids: list[str], metrics: dict) -> None:
        """Live view: the model's metrics, and one sketched episode's sketch vs prediction: a held-out one if
        any, the one whose sketch rises most (a flat sketch says little about the model)."""
        if not self.telemetry.enabled:
            return
        self.telemetry.reward_model(task, version, metrics)
        held_out = [x for x in examples if x.episode_id in set(val_ids)] or examples
        shown = max(held_out, key=lambda x: float(np.ptp(x.sketch)))
        predicted = predict_rewards(model, {k: shown.observations[k] for k in model.config.input_keys})
        self.telemetry.reward_curves(task, version, shown.episode_id, shown.sketch, predicted)

    def model(self, task: str, version: int) -> RewardNet | None:
        if (task, version) not in self._models:
            directory = self.config.model_dir / task / f"v{version}"
            if not directory.exists():
                log.error("reward: %s v%d is in NES but its weights are not in %s", task, version, directory)
                return None
            self._models[(task, version)] = load_reward_model(directory)
        return self._models[(task, version)]

    # --- annotation --------------------------------------------------------------------------------
    def annotate(self, task: str, version: int) -> int:
        """Annotate up to `annotate_batch` episodes with (task, version); returns how many."""
        model = self.model(task, version)
        if model is None:
            return 0
        keys = model.config.input_keys
        ids = [r[0] for r in self.nes.query(UNANNOTATED_SQL, [task, version, self.config.annotate_batch + len(self._unusable)]).rows]
        done = 0
        for episode_id in ids:
            if (task, version, episode_id) in self._unusable or done >= self.config.annotate_batch:
                continue
            steps = self.nes.fetch_episode(episode_id).steps
            if not set(keys) <= set(steps.observations) or shape_problem(model.config, steps.observations):
                self._unusable.add((task, version, episode_id))  # another env's episode, or one without a stream
                continue
            values = predict_rewards(model, {k: steps.observations[k] for k in keys})
            status = self.nes.record(RewardAnnotation(episode_id, task, version, values, created_time_ns=time.time_ns()))
            self.stats[f"annotations_{status}"] += 1
            self.stats["frames_annotated"] += len(values)
            self.telemetry.reward_annotated(task, version, self.stats["annotations_stored"])
            done += 1
            if self._kill_after and self.stats["annotations_stored"] >= self._kill_after:
                # Test hook (FLYWHEEL_REWARD_KILL_AFTER=<n>): die like a crash right after the n-th annotation.
                log.warning("reward: fault injection: SIGKILL after %d annotations", self._kill_after)
                os.kill(os.getpid(), signal.SIGKILL)
        return done

    # --- the loop ------------------------------------------------------------------------------------
    def step(self) -> bool:
        """One round over the tasks; True if anything was trained or annotated."""
        busy = False
        for task in self.config.tasks:
            try:
                if self.needs_training(task):
                    self.train(task)
                    busy = True
                latest = self.latest_model(task)
                if latest is not None:
                    busy |= self.annotate(task, latest[0]) > 0
            except NesError as e:  # storage away or refusing: try again next round
                self.stats["nes_errors"] += 1
                log.warning("reward: %s: %s", task, e)
            except LayoutError as e:  # episodes of an env this variant cannot read arrived after the start
                self.stats["layout_errors"] += 1
                if self.stats["layout_errors"] == 1 or self.stats["layout_errors"] % 100 == 0:
                    log.error("reward: %s", e)
        return busy

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            if not self.step():
                stop.wait(self.config.poll_interval_s)

    def close(self) -> None:
        self.telemetry.flush()
        self._token.undeclare()
        self._status.undeclare()
