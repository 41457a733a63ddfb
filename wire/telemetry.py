"""Live telemetry: every process logs into the run's one Rerun recording (docs/RERUN.md).

A process asks `Telemetry.from_env(process_name)`. When `flywheel up` (deploy/rerun_hub.py) has set
FLYWHEEL_RERUN_URL and FLYWHEEL_RERUN_RECORDING_ID, it streams over gRPC to the hub, which shows the
run live and saves it to `<data-dir>/run.rrd`; otherwise every method returns at once (a no-op).
Entity paths are data, built here, so that the blueprint and the tests agree with the loggers:

    actors/<actor_id>/camera/<camera>       JPEG frames, every FLYWHEEL_RERUN_FRAME_EVERY-th step
    actors/<actor_id>/action                 the 7 action dimensions, every step
    actors/<actor_id>/reward                 the environment reward, every step
    actors/<actor_id>/policy_version         per episode
    actors/<actor_id>/episode/{return,success,steps}   per episode
    learner/loss/{critic,actor}, learner/q/{data,policy,target}, learner/grad_norm/{critic,actor}
    learner/policy_version                   per broadcast
    learner/eval/<set>/success               per evaluation run
    reward/<task>/curves/{sketch,predicted}  a sketched episode's curves after each training
    reward/<task>/model/<metric>             validation metrics of each model version
    reward/<task>/annotated                  episodes annotated so far
    storage/{episodes_per_s,steps_per_s,mb_per_s,episodes_stored}   once a second

Every row carries the `wall_time` timeline and the process's own sequence timeline (`actor_step`,
`learner_step`, `reward_model_version`, `storage_tick`). Every call is thread-safe.

    telemetry = Telemetry.from_env("actor-0")
    telemetry.actor_message("actor-0", msg)   # for each EpisodeStart / StepBatch / EpisodeEnd
    telemetry.close()                         # flushes what is in flight
"""

from __future__ import annotations

import io
import logging
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from wire.messages import EpisodeEnd, EpisodeStart, Message, StepBatch

log = logging.getLogger(__name__)

APPLICATION_ID = "flywheel"
URL_ENV = "FLYWHEEL_RERUN_URL"
"""rerun+http://127.0.0.1:<port>/proxy: the hub's gRPC endpoint."""
RECORDING_ID_ENV = "FLYWHEEL_RERUN_RECORDING_ID"
"""Shared by every process of a run, so that all of them land in one recording."""
FRAME_EVERY_ENV = "FLYWHEEL_RERUN_FRAME_EVERY"
"""Log camera frames every k-th actor step (default 5: 2 Hz at the 10 Hz control rate)."""
DEFAULT_FRAME_EVERY = 5
JPEG_QUALITY = 75
FLUSH_TIMEOUT_S = 2.0  # a service stopping must not wait long on a hub that has gone
ACTION_NAMES = ("vx", "vy", "vz", "wx", "wy", "wz", "gripper")
CURVE_HEIGHT = 100.0
"""Height of the reward-curve plot in 2D-view units (reward 1 at the top, 0 at the bottom)."""


def actor_path(actor_id: str, *parts: str) -> str:
    return "/".join(("actors", actor_id, *parts))


def reward_path(task: str, *parts: str) -> str:
    return "/".join(("reward", task, *parts))


def encode_jpeg(frame: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (Pillow comes with rerun-sdk)."""
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame)).save(out, format="JPEG", quality=quality)
    return out.getvalue()


class Telemetry:
    """One process's stream into the run's recording; with no recording stream, every method is a no-op."""

    def __init__(self, recording=None, *, frame_every: int = DEFAULT_FRAME_EVERY) -> None:
        if frame_every < 1:
            raise ValueError("frame_every must be >= 1")
        self._rec = recording
        self.frame_every = frame_every
        self._lock = threading.Lock()  # per-actor counters and the storage rate window
        self._actor_steps: dict[str, int] = {}
        self._cameras: dict[str, tuple[str, ...]] = {}
        self._actor_wall: dict[str, float] = {}  # wall time of the actor's last logged step
        self._static_done: set[str] = set()
        self._storage_last: tuple[float, Mapping[str, float]] | None = None
        self._storage_tick = 0

    @classmethod
    def disabled(cls) -> Telemetry:
        return cls(None)

    @classmethod
    def connect(cls, process_name: str, url: str, recording_id: str, *,
                frame_every: int = DEFAULT_FRAME_EVERY) -> Telemetry:
        """Stream to the Rerun gRPC server at `url` into recording `recording_id` of application "flywheel"."""
        import rerun as rr

        if not url.startswith(("rerun+http://", "rerun://", "rerun+https://")):
            raise ValueError(f"{URL_ENV} must be a rerun+http://host:port/proxy URL, got {url!r}")
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        rec.connect_grpc(url)
        log.info("telemetry: %s logs to %s, recording %s", process_name, url, recording_id)
        return cls(rec, frame_every=frame_every)

    @classmethod
    def from_env(cls, process_name: str, env: Mapping[str, str] | None = None) -> Telemetry:
        """Connected when FLYWHEEL_RERUN_URL and FLYWHEEL_RERUN_RECORDING_ID are set, else disabled."""
        env = os.environ if env is None else env
        url, recording_id = env.get(URL_ENV, ""), env.get(RECORDING_ID_ENV, "")
        if not url or not recording_id:
            return cls.disabled()
        return cls.connect(process_name, url, recording_id,
                           frame_every=int(env.get(FRAME_EVERY_ENV, DEFAULT_FRAME_EVERY)))

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    # --- plumbing ---------------------------------------------------------------------------------
    def _indexes(self, timeline: str, sequence: Sequence[int] | np.ndarray, wall_time_s=None):
        """Time columns: `timeline` at `sequence`, and `wall_time` (seconds since the epoch; default now)."""
        import rerun as rr

        seq = np.asarray(sequence, np.int64)
        wall = np.broadcast_to(np.asarray(time.time() if wall_time_s is None else wall_time_s, np.float64), seq.shape)
        return [rr.TimeColumn(timeline, sequence=seq), rr.TimeColumn("wall_time", timestamp=wall)]

    def _scalars(self, path: str, timeline: str, sequence, values, wall_time_s=None) -> None:
        """Rows of one or more scalars (values: (N,) or (N, K)) on `timeline` at `sequence`."""
        import rerun as rr

        self._rec.send_columns(path, indexes=self._indexes(timeline, sequence, wall_time_s),
                               columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

    def _scalar(self, path: str, timeline: str, sequence: int, value: float) -> None:
        self._scalars(path, timeline, [sequence], [float(value)])

    def _at(self, timeline: str, sequence: int, wall_time_s: float | None = None) -> None:
        """Set the time of the next `log` calls on this thread: only `timeline` and `wall_time` (default now)."""
        self._rec.reset_time()
        self._rec.set_time(timeline, sequence=int(sequence))
        self._rec.set_time("wall_time", timestamp=time.time() if wall_time_s is None else float(wall_time_s))

    def _static_once(self, path: str, archetype) -> None:
        if path not in self._static_done:
            self._static_done.add(path)
            self._rec.log(path, archetype, static=True)

    # --- actors -----------------------------------------------------------------------------------
    def actor_message(self, actor_id: str, msg: Message) -> None:
        """Log what an episode message shows: frames, actions, rewards, policy version, outcome."""
        if self._rec is None:
            return
        with self._lock:
            if isinstance(msg, EpisodeStart):
                self._actor_start(actor_id, msg)
            elif isinstance(msg, StepBatch):
                self._actor_steps_batch(actor_id, msg)
            elif isinstance(msg, EpisodeEnd):
                self._actor_end(actor_id, msg)

    def _actor_start(self, actor_id: str, start: EpisodeStart) -> None:
        import rerun as rr

        self._cameras[actor_id] = tuple(s.name for s in start.streams if s.kind == "camera")
        self._actor_wall[actor_id] = start.start_time_ns / 1e9
        step = self._actor_steps.setdefault(actor_id, 0)
        names = list(ACTION_NAMES) if start.action_dim == len(ACTION_NAMES) else [f"a{i}" for i in range(start.action_dim)]
        self._static_once(actor_path(actor_id, "action"), rr.SeriesLines(names=names))
        self._scalar(actor_path(actor_id, "policy_version"), "actor_step", step, start.policy_version)
        self._at("actor_step", step)
        self._rec.log(actor_path(actor_id, "events"), rr.TextLog(
            f"episode {start.episode_id[:8]} {start.task} {start.policy_name} v{start.policy_version} seed {start.seed}"))

    def _actor_steps_batch(self, actor_id: str, batch: StepBatch) -> None:
        import rerun as rr

        first = self._actor_steps.get(actor_id, 0)
        n = len(batch.step_type)
        steps = np.arange(first, first + n)
        self._actor_steps[actor_id] = first + n
        # A batch comes every 10 steps: spread its rows over the wall time since the last one, so
        # plots against wall_time are lines, not stacks of points at the batch's send time.
        now = time.time()
        wall = np.linspace(self._actor_wall.get(actor_id, now), now, n + 1)[1:]
        self._actor_wall[actor_id] = now
        self._scalars(actor_path(actor_id, "reward"), "actor_step", steps, batch.reward, wall)
        self._scalars(actor_path(actor_id, "action"), "actor_step", steps, batch.action, wall)
        for i in np.flatnonzero(steps % self.frame_every == 0):
            self._at("actor_step", steps[i], wall[i])
            for camera in self._cameras.get(actor_id, ()):
                frames = batch.observations.get(camera)
                if frames is not None:
                    self._rec.log(actor_path(actor_id, "camera", camera),
                                  rr.EncodedImage(contents=encode_jpeg(frames[i]), media_type="image/jpeg"))

    def _actor_end(self, actor_id: str, end: EpisodeEnd) -> None:
        step = self._actor_steps.get(actor_id, 0)
        self._scalar(actor_path(actor_id, "episode", "return"), "actor_step", step, end.total_reward)
        self._scalar(actor_path(actor_id, "episode", "success"), "actor_step", step, float(end.env_success))
        self._scalar(actor_path(actor_id, "episode", "steps"), "actor_step", step, end.num_steps)

    # --- learner ----------------------------------------------------------------------------------
    LEARNER_SERIES = {
        "critic_loss": "learner/loss/critic", "actor_loss": "learner/loss/actor",
        "q_mean": "learner/q/data", "q_policy_mean": "learner/q/policy", "target_mean": "learner/q/target",
        "critic_grad_norm": "learner/grad_norm/critic", "actor_grad_norm": "learner/grad_norm/actor",
    }

    def learner_update(self, step: int, metrics: Mapping[str, float]) -> None:
        """One learner update's losses and Q statistics (the dict `D4PGLearner.step` returns)."""
        if self._rec is None:
            return
        for key, path in self.LEARNER_SERIES.items():
            if key in metrics:
                self._scalar(path, "learner_step", step, metrics[key])

    def learner_published(self, step: int, version: int) -> None:
        if self._rec is not None:
            self._scalar("learner/policy_version", "learner_step", step, version)

    def evaluation(self, condition: str, policy_version: int, success_rate: float) -> None:
        """An evaluation set's success rate for one policy version (from `flywheel eval`)."""
        if self._rec is None:
            return
        import rerun as rr

        path = f"learner/eval/{condition}/success"
        self._static_once(path, rr.SeriesPoints(marker_sizes=[4.0]))
        self._scalar(path, "learner_step", policy_version, success_rate)

    # --- reward service -------------------------------------------------------------------------------
    def reward_model(self, task: str, version: int, metrics: Mapping[str, object]) -> None:
        """A new model version's numeric metrics (nested dicts flattened to a/b), on `reward_model_version`."""
        if self._rec is None:
            return
        import rerun as rr

        for key, value in _flat_numbers(metrics):
            path = reward_path(task, "model", key)
            self._static_once(path, rr.SeriesPoints(marker_sizes=[4.0]))  # one point per version, not a line
            self._scalar(path, "reward_model_version", version, value)

    def reward_curves(self, task: str, version: int, episode_id: str, sketch: np.ndarray, predicted: np.ndarray) -> None:
        """A sketched episode's sketch and the model's prediction, drawn as two curves in a 2D plot.

        x = time step, y = reward in [0, 1] scaled to `CURVE_HEIGHT` and flipped (2D views point y down).
        """
        if self._rec is None:
            return
        import rerun as rr

        self._at("reward_model_version", version)
        for name, values, color in (("sketch", sketch, (255, 140, 0)), ("predicted", predicted, (60, 140, 255))):
            v = np.clip(np.asarray(values, np.float64), 0.0, 1.0)
            points = np.column_stack([np.arange(len(v)), CURVE_HEIGHT * (1.0 - v)])
            self._rec.log(reward_path(task, "curves", name), rr.LineStrips2D(
                [points], colors=[color], labels=[f"{name} v{version} {episode_id[:8]}"], radii=[0.6]))
        n = max(len(sketch), len(predicted), 1)
        self._static_once(reward_path(task, "curves", "axes"), rr.LineStrips2D(
            [[[0, 0], [0, CURVE_HEIGHT], [n, CURVE_HEIGHT]]], colors=[(128, 128, 128)], radii=[0.3]))

    def reward_annotated(self, task: str, version: int, total: int) -> None:
        if self._rec is not None:
            self._scalar(reward_path(task, "annotated"), "reward_model_version", version, total)

    # --- storage --------------------------------------------------------------------------------------
    def storage_stats(self, stats: Mapping[str, float]) -> None:
        """Ingest rates since the previous call, from storage's cumulative counters."""
        if self._rec is None:
            return
        now = time.monotonic()
        with self._lock:
            last, self._storage_last = self._storage_last, (now, dict(stats))
            self._storage_tick += 1
            tick = self._storage_tick
        stored = float(stats.get("stored", 0))
        self._scalar("storage/episodes_stored", "storage_tick", tick, stored)
        if last is None or now <= last[0]:
            return
        dt = now - last[0]

        def rate(key: str) -> float:
            return (float(stats.get(key, 0)) - float(last[1].get(key, 0))) / dt

        self._scalar("storage/episodes_per_s", "storage_tick", tick, rate("stored"))
        self._scalar("storage/steps_per_s", "storage_tick", tick, rate("steps_stored"))
        self._scalar("storage/mb_per_s", "storage_tick", tick, rate("bytes_stored") / 1e6)

    # --- lifetime -------------------------------------------------------------------------------------
    def send_blueprint(self, layout) -> None:
        """Send a `rerun.blueprint.Blueprint` (see `blueprint()`) to the recording's viewers and its .rrd."""
        if self._rec is not None:
            self._rec.send_blueprint(layout)

    def flush(self, timeout_s: float = FLUSH_TIMEOUT_S) -> None:
        """Wait (at most `timeout_s`) until what was logged has left this process."""
        if self._rec is None:
            return
        try:
            self._rec.flush(timeout_sec=timeout_s)
        except Exception as e:  # the hub is gone: telemetry must never take a service down
            log.warning("telemetry: flush failed: %s", e)

    def close(self) -> None:
        if self._rec is None:
            return
        self.flush()
        self._rec.disconnect()
        self._rec = None


def _flat_numbers(metrics: Mapping[str, object], prefix: str = "") -> Iterable[tuple[str, float]]:
    """(path, value) of every finite number in nested mappings; strings, lists and booleans are skipped."""
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            yield from _flat_numbers(value, f"{prefix}{key}/")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value):
            yield f"{prefix}{key}", float(value)



def blueprint(actor_ids: Iterable[str] = (), cameras: Iterable[str] = ("front_left", "back_left", "wrist"),
              tasks: Iterable[str] = ("lift_green",)):
    """The run's layout: actors' cameras and signals on top, learner, reward and storage below.

    View contents name paths in full: Rerun's query expressions take a `/**` suffix, not a `*` inside.
    """
    import rerun.blueprint as rrb

    actor_ids, cameras, tasks = list(actor_ids), list(cameras), list(tasks)
    actor_views = [
        rrb.Vertical(
            rrb.Horizontal(*[rrb.Spatial2DView(origin=actor_path(a, "camera", c), name=c) for c in cameras]),
            rrb.TimeSeriesView(contents=[actor_path(a, "reward"), actor_path(a, "episode", "success")],
                               name=f"{a} reward, success"),
            rrb.TimeSeriesView(origin=actor_path(a, "action"), name=f"{a} action"),
            row_shares=[2, 1, 1] if cameras else [1, 1, 1],
            name=a,
        )
        for a in actor_ids
    ] or [rrb.TimeSeriesView(origin="actors", name="actors")]
    learner = rrb.Horizontal(
        rrb.TimeSeriesView(origin="learner/loss", name="learner losses"),
        rrb.TimeSeriesView(origin="learner/q", name="learner Q"),
        rrb.TimeSeriesView(contents=["learner/policy_version", *[actor_path(a, "policy_version") for a in actor_ids]],
                           name="policy versions: learner, actors"),
        rrb.TimeSeriesView(origin="learner/eval", name="evaluation success"),
        name="learner",
    )
    below = rrb.Horizontal(
        *[rrb.Spatial2DView(origin=reward_path(t, "curves"), name=f"{t}: sketch vs predicted") for t in tasks],
        rrb.TimeSeriesView(contents=[reward_path(t, "model", "best_val_loss") for t in tasks],
                           name="reward model: validation loss"),
        rrb.TimeSeriesView(contents=["storage/episodes_stored", *[reward_path(t, "annotated") for t in tasks],
                                     "storage/episodes_per_s", "storage/mb_per_s"],
                           name="episodes stored, annotated; ingest"),
        name="reward and storage",
    )
    return rrb.Blueprint(
        rrb.Vertical(rrb.Grid(*actor_views, name="actors"), learner, below, row_shares=[3, 2, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="wall_time", state="collapsed", play_state="following"),
    )
