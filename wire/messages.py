"""Typed, frozen messages for everything that crosses a process boundary.

Every message validates itself on construction, so an invalid message can be neither sent nor
received: the codec's decode path builds messages through the same constructors.

Time steps follow dm_env. Row t of a `StepBatch` holds time step t — its step type, the reward and
discount received on arriving there, the observation — and the action then taken from it. On a
FIRST row reward is 0 and discount 1; on a LAST row the action is all zeros (nothing was taken).
Discount 0 on LAST marks a true terminal; discount 1 on LAST marks a time-limit or safety cut.
"""

from __future__ import annotations

import enum
import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from wire.errors import WireError

IDENTIFIER_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
EPISODE_ID_RE = re.compile(r"^[0-9a-f]{32}$")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")

# dtypes allowed in observation streams (numpy dtype names; little-endian on the wire).
OBSERVATION_DTYPES = ("uint8", "int32", "int64", "float32", "float64")
STREAM_KINDS = ("camera", "proprio", "privileged", "other", "depth", "segmentation")
"""depth: float32 (H, W) metres; segmentation: uint8 (H, W) class ids (a camera's labels, actors.cage.labels)."""
IMAGE_KINDS = ("camera", "depth", "segmentation")
"""The stream kinds that are images; the others are vectors a state learner can read."""
MAX_STREAMS = 32
MAX_TEXT_CHARS = 4096
MAX_CONFIG_CHARS = 65536
MAX_JSON_DEPTH = 100
"""Nesting levels a JSON field may have: far more than a config needs, well inside SQLite's JSON limit (1000),
and the same on every Python (3.13's parser goes deeper than 3.11's before its RecursionError)."""


class StepType(enum.IntEnum):
    FIRST = 0
    MID = 1
    LAST = 2


class EpisodeType(enum.StrEnum):
    TELEOPERATION = "teleoperation"
    SCRIPTED = "scripted"
    RANDOM_WATCHER = "random_watcher"
    AGENT = "agent"
    INTERVENTION = "intervention"
    EVALUATION = "evaluation"
    IMPORT = "import"  # brought in from a dataset (`flywheel import`)


class EndReason(enum.StrEnum):
    TIME_LIMIT = "time_limit"  # truncation: discount 1 on LAST
    TERMINAL = "terminal"  # true terminal: discount 0 on LAST
    SAFETY = "safety"  # cut short for safety: discount 1 on LAST
    ABORTED = "aborted"  # the actor gave up on the episode; its steps are incomplete


class AckStatus(enum.StrEnum):
    STORED = "stored"  # durable now
    DUPLICATE = "duplicate"  # was already durable; nothing new written
    REJECTED = "rejected"  # will never be stored; `detail` says why


class Actor(enum.IntEnum):
    """Who chose the action of a step."""

    POLICY = 0
    HUMAN = 1


# ---------------------------------------------------------------------------------------------
# field checks shared by the message constructors


def check_json_text(name: str, value: object, max_chars: int = MAX_CONFIG_CHARS) -> object:
    """`value` as text of at most `max_chars` that parses as strict JSON; returns the parsed value. JSON
    nested too deeply for the parser, and NaN / Infinity, are refused like any other bad JSON (a sender
    must not crash the receiver, nor leave a row SQL's JSON functions choke on)."""
    check_text(name, value, max_chars)
    try:
        parsed = json.loads(value, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise WireError(name, f"is not valid JSON: {e.msg}") from None
    except RecursionError:
        raise WireError(name, "is JSON nested too deeply") from None
    except ValueError as e:  # NaN, Infinity: Python's parser takes them, SQL's JSON functions do not
        raise WireError(name, str(e)) from None
    if _json_depth(parsed) > MAX_JSON_DEPTH:
        raise WireError(name, f"is JSON nested more than {MAX_JSON_DEPTH} levels deep")
    return parsed


def _json_depth(value: object) -> int:
    """Levels of a parsed JSON value (a scalar is 1, `{"a": 1}` is 2), level by level, without recursion."""
    depth, level = 0, [value]
    while level:
        depth += 1
        level = [child for v in level if isinstance(v, (dict, list)) for child in (v.values() if isinstance(v, dict) else v)]
    return depth


def _refuse_constant(name: str) -> object:
    raise ValueError(f"is not valid JSON: {name} is not a JSON value")


def check_identifier(name: str, value: object) -> str:
    if not isinstance(value, str) or not IDENTIFIER_RE.match(value):
        raise WireError(name, f"must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}")
    return value


def check_episode_id(name: str, value: object) -> str:
    if not isinstance(value, str) or not EPISODE_ID_RE.match(value):
        raise WireError(name, f"must be 32 lowercase hex characters, got {value!r}")
    return value


def check_int(name: str, value: object, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise WireError(name, f"must be an integer, got {type(value).__name__}")
    if not lo <= int(value) <= hi:
        raise WireError(name, f"must be in [{lo}, {hi}], got {value}")
    return int(value)


def check_float(name: str, value: object, lo: float = -np.inf, hi: float = np.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise WireError(name, f"must be a number, got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v) or not lo <= v <= hi:
        raise WireError(name, f"must be finite and in [{lo}, {hi}], got {value}")
    return v


def check_bool(name: str, value: object) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise WireError(name, f"must be a boolean, got {type(value).__name__}")
    return bool(value)


def check_text(name: str, value: object, max_chars: int = MAX_TEXT_CHARS) -> str:
    if not isinstance(value, str):
        raise WireError(name, f"must be a string, got {type(value).__name__}")
    if len(value) > max_chars:
        raise WireError(name, f"longer than {max_chars} characters")
    return value


def check_enum(name: str, value: object, enum_type: type[enum.Enum]):
    try:
        return enum_type(value)
    except ValueError:
        allowed = ", ".join(str(m.value) for m in enum_type)
        raise WireError(name, f"must be one of {allowed}; got {value!r}") from None


def check_shape(name: str, value: object, max_ndim: int = 4) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or len(value) > max_ndim:
        raise WireError(name, f"must be a list of at most {max_ndim} dimensions, got {value!r}")
    return tuple(check_int(f"{name}[{i}]", d, 1, 2**20) for i, d in enumerate(value))


def frozen_array(
    name: str,
    value: object,
    dtype: str,
    ndim: int,
    *,
    finite: bool = True,
) -> np.ndarray:
    """A read-only C-contiguous array of exactly `dtype` and `ndim`, or a WireError naming `name`.

    Accepts any array-like of exactly that dtype (no silent casts: a float64 action is a bug).
    """
    if not isinstance(value, np.ndarray):
        raise WireError(name, f"must be a numpy array, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype):
        raise WireError(name, f"dtype must be {dtype}, got {value.dtype}")
    if value.ndim != ndim:
        raise WireError(name, f"must have {ndim} dimensions, got shape {value.shape}")
    if finite and value.dtype.kind == "f" and not np.isfinite(value).all():
        raise WireError(name, "contains NaN or infinity")
    if value.flags.writeable or not value.flags.c_contiguous:
        value = np.ascontiguousarray(value).copy()
        value.flags.writeable = False
    return value


def frozen_observations(observations: object, lead: tuple[int, ...]) -> Mapping[str, np.ndarray]:
    """Read-only {stream name: array} whose arrays all start with the dimensions `lead`."""
    if not isinstance(observations, Mapping) or not 1 <= len(observations) <= MAX_STREAMS:
        raise WireError("observations", f"must map 1 to {MAX_STREAMS} stream names to arrays")
    out = {}
    for name, value in observations.items():
        check_identifier("observations", name)
        if not isinstance(value, np.ndarray) or value.dtype.name not in OBSERVATION_DTYPES:
            raise WireError(f"observations.{name}", f"must be an array of one of {OBSERVATION_DTYPES}")
        arr = frozen_array(f"observations.{name}", value, value.dtype.name, max(value.ndim, len(lead)))
        if arr.shape[: len(lead)] != lead:
            raise WireError(f"observations.{name}", f"has leading dimensions {arr.shape[:len(lead)]}, expected {lead}")
        out[name] = arr
    return MappingProxyType(out)


# ---------------------------------------------------------------------------------------------
# messages


@dataclass(frozen=True)
class StreamSpec:
    """One observation stream: its name, what it is, and the shape of one step's value."""

    name: str
    kind: str
    dtype: str
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        check_identifier("stream.name", self.name)
        if self.kind not in STREAM_KINDS:
            raise WireError(f"stream.{self.name}.kind", f"must be one of {STREAM_KINDS}, got {self.kind!r}")
        if self.dtype not in OBSERVATION_DTYPES:
            raise WireError(f"stream.{self.name}.dtype", f"must be one of {OBSERVATION_DTYPES}, got {self.dtype!r}")
        object.__setattr__(self, "shape", check_shape(f"stream.{self.name}.shape", self.shape))
        if self.kind == "camera" and (self.dtype != "uint8" or len(self.shape) != 3 or self.shape[2] != 3):
            raise WireError(f"stream.{self.name}", "a camera stream must be uint8 (H, W, 3)")
        if self.kind == "depth" and (self.dtype != "float32" or len(self.shape) != 2):
            raise WireError(f"stream.{self.name}", "a depth stream must be float32 (H, W)")
        if self.kind == "segmentation" and (self.dtype != "uint8" or len(self.shape) != 2):
            raise WireError(f"stream.{self.name}", "a segmentation stream must be uint8 (H, W)")


@dataclass(frozen=True)
class EpisodeStart:
    """Everything known about an episode before its first step."""

    episode_id: str
    actor_id: str
    task: str
    episode_type: EpisodeType
    policy_name: str
    policy_version: int
    seed: int
    env_name: str
    env_config_hash: str
    env_config_json: str  # the full initial-condition config, canonical JSON
    condition: str  # "train", or the evaluation set: "normal", "hard", "unseen"
    start_time_ns: int
    control_period_s: float
    max_steps: int
    action_dim: int
    streams: tuple[StreamSpec, ...]
    policy_config_json: str = "{}"
    """The acting policy's settings as a canonical JSON object (noise, mistakes, who may take over), so that
    SQL can slice episodes by how they were made; "{}" when the policy has none to record."""
    action_low: tuple[float, ...] = ()
    """The lowest value of each action dimension (the env's action space), `action_dim` finite numbers; ()
    in episodes recorded before the bounds were carried, which all act in [-1, 1] (the cage's)."""
    action_high: tuple[float, ...] = ()
    """The highest value of each action dimension, as `action_low`; each at least its `action_low`."""

    def __post_init__(self) -> None:
        check_episode_id("episode_id", self.episode_id)
        check_identifier("actor_id", self.actor_id)
        check_identifier("task", self.task)
        object.__setattr__(self, "episode_type", check_enum("episode_type", self.episode_type, EpisodeType))
        check_identifier("policy_name", self.policy_name)
        check_int("policy_version", self.policy_version)
        check_int("seed", self.seed, 0, 2**63 - 1)
        check_identifier("env_name", self.env_name)
        if not isinstance(self.env_config_hash, str) or not SHA256_RE.match(self.env_config_hash):
            raise WireError("env_config_hash", "must be 64 lowercase hex characters (sha256)")
        check_json_text("env_config_json", self.env_config_json)
        if not isinstance(check_json_text("policy_config_json", self.policy_config_json), dict):
            raise WireError("policy_config_json", "must be a JSON object")
        check_identifier("condition", self.condition)
        check_int("start_time_ns", self.start_time_ns)
        check_float("control_period_s", self.control_period_s, 1e-6, 3600.0)
        check_int("max_steps", self.max_steps, 1, 1_000_000)
        check_int("action_dim", self.action_dim, 1, 256)
        if not isinstance(self.streams, (tuple, list)):
            raise WireError("streams", "must be a list of stream specs")
        streams = tuple(self.streams)
        if not 1 <= len(streams) <= MAX_STREAMS:
            raise WireError("streams", f"must hold 1 to {MAX_STREAMS} streams, got {len(streams)}")
        for s in streams:
            if not isinstance(s, StreamSpec):
                raise WireError("streams", f"entries must be StreamSpec, got {type(s).__name__}")
        names = [s.name for s in streams]
        if len(set(names)) != len(names):
            raise WireError("streams", f"duplicate stream names in {names}")
        object.__setattr__(self, "streams", streams)
        for name in ("action_low", "action_high"):
            bounds = getattr(self, name)
            if not isinstance(bounds, (tuple, list)) or len(bounds) not in (0, self.action_dim):
                raise WireError(name, f"must be a list of action_dim ({self.action_dim}) numbers or empty")
            object.__setattr__(self, name, tuple(check_float(f"{name}[{i}]", v) for i, v in enumerate(bounds)))
        if len(self.action_low) != len(self.action_high):
            raise WireError("action_high", "must be given together with action_low")
        if any(lo > hi for lo, hi in zip(self.action_low, self.action_high)):
            raise WireError("action_high", "each bound must be at least its action_low")

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 (action_dim,) lowest and highest action values; [-1, 1] where the episode records none."""
        if not self.action_low:
            return -np.ones(self.action_dim, np.float32), np.ones(self.action_dim, np.float32)
        return np.array(self.action_low, np.float32), np.array(self.action_high, np.float32)

    def stream(self, name: str) -> StreamSpec:
        for s in self.streams:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def cameras(self) -> tuple[StreamSpec, ...]:
        return tuple(s for s in self.streams if s.kind == "camera")


@dataclass(frozen=True, eq=False)
class StepBatch:
    """Consecutive time steps `first_step .. first_step + T - 1` of one episode.

    Shapes (T = number of steps in the batch, A = action dimension):
      step_type (T,) uint8, reward (T,) float32, discount (T,) float32 in [0, 1],
      action (T, A) float32, acted_by (T,) uint8 (`Actor`), progress (T,) float32 (the task's
      progress measure in [0, 1], NaN where the environment has none), env_success (T,) uint8,
      observations[name] (T, *stream.shape) of the stream's dtype.
    """

    episode_id: str
    batch_index: int
    first_step: int
    step_type: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    action: np.ndarray
    acted_by: np.ndarray
    progress: np.ndarray
    env_success: np.ndarray
    observations: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_episode_id("episode_id", self.episode_id)
        check_int("batch_index", self.batch_index, 0, 1_000_000)
        check_int("first_step", self.first_step, 0, 1_000_000)
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        put("step_type", frozen_array("step_type", self.step_type, "uint8", 1))
        n = len(self.step_type)
        if n == 0:
            raise WireError("step_type", "a batch holds at least one step")
        put("reward", frozen_array("reward", self.reward, "float32", 1))
        put("discount", frozen_array("discount", self.discount, "float32", 1))
        put("action", frozen_array("action", self.action, "float32", 2))
        put("acted_by", frozen_array("acted_by", self.acted_by, "uint8", 1))
        put("progress", frozen_array("progress", self.progress, "float32", 1, finite=False))
        put("env_success", frozen_array("env_success", self.env_success, "uint8", 1))
        for name in ("reward", "discount", "action", "acted_by", "progress", "env_success"):
            if len(getattr(self, name)) != n:
                raise WireError(name, f"has {len(getattr(self, name))} steps, step_type has {n}")
        if self.step_type.max() > StepType.LAST:
            raise WireError("step_type", "values must be 0 (FIRST), 1 (MID) or 2 (LAST)")
        first_rows = np.flatnonzero(self.step_type == StepType.FIRST)
        expected_first = [0] if self.first_step == 0 else []
        if first_rows.tolist() != expected_first:
            raise WireError("step_type", "FIRST must be exactly the episode's step 0")
        last_rows = np.flatnonzero(self.step_type == StepType.LAST)
        if len(last_rows) > 1 or (len(last_rows) == 1 and last_rows[0] != n - 1):
            raise WireError("step_type", "LAST may only be the batch's final row")
        if ((self.discount < 0) | (self.discount > 1)).any():
            raise WireError("discount", "values must lie in [0, 1]")
        if self.acted_by.max() > max(Actor):
            raise WireError("acted_by", "values must be 0 (policy) or 1 (human)")
        if self.env_success.max() > 1:
            raise WireError("env_success", "values must be 0 or 1")
        finite_progress = self.progress[np.isfinite(self.progress)]
        if np.isinf(self.progress).any() or ((finite_progress < 0) | (finite_progress > 1)).any():
            raise WireError("progress", "values must lie in [0, 1] or be NaN")
        put("observations", frozen_observations(self.observations, (n,)))

    @property
    def num_steps(self) -> int:
        return len(self.step_type)

    @property
    def is_last(self) -> bool:
        return bool(self.step_type[-1] == StepType.LAST)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StepBatch):
            return NotImplemented
        arrays = ("step_type", "reward", "discount", "action", "acted_by", "progress", "env_success")
        same_arrays = all(_same_array(getattr(self, a), getattr(other, a)) for a in arrays)
        return (
            (self.episode_id, self.batch_index, self.first_step) == (other.episode_id, other.batch_index, other.first_step)
            and same_arrays
            and self.observations.keys() == other.observations.keys()
            and all(_same_array(v, other.observations[k]) for k, v in self.observations.items())
        )

    __hash__ = None  # type: ignore[assignment]


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    # Bit-for-bit: dtype, shape and bytes (NaN progress compares equal to NaN).
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def check_batch_matches_start(start: EpisodeStart, batch: StepBatch) -> None:
    """Raise WireError unless `batch` belongs to `start`'s episode and fits its declared streams."""
    if batch.episode_id != start.episode_id:
        raise WireError("episode_id", f"batch of {batch.episode_id} does not belong to episode {start.episode_id}")
    if batch.action.shape[1] != start.action_dim:
        raise WireError("action", f"has dimension {batch.action.shape[1]}, episode declares {start.action_dim}")
    if batch.first_step + batch.num_steps > start.max_steps + 1:
        raise WireError("first_step", f"steps run past max_steps {start.max_steps} (+1 for the FIRST step)")
    declared = {s.name: s for s in start.streams}
    if set(batch.observations) != set(declared):
        raise WireError("observations", f"streams {sorted(batch.observations)} differ from declared {sorted(declared)}")
    for name, arr in batch.observations.items():
        spec = declared[name]
        if arr.dtype.name != spec.dtype or arr.shape[1:] != spec.shape:
            raise WireError(
                f"observations.{name}",
                f"is {arr.dtype}{list(arr.shape[1:])} per step, declared {spec.dtype}{list(spec.shape)}",
            )


@dataclass(frozen=True)
class EpisodeEnd:
    """Sent after the last batch: how many steps and batches the episode has, and how it ended."""

    episode_id: str
    num_steps: int  # time steps including FIRST and LAST
    num_batches: int
    end_reason: EndReason
    env_success: bool  # the task's success predicate held at some step
    total_reward: float
    end_time_ns: int

    def __post_init__(self) -> None:
        check_episode_id("episode_id", self.episode_id)
        check_int("num_steps", self.num_steps, 0, 1_000_001)
        check_int("num_batches", self.num_batches, 0, 1_000_000)
        object.__setattr__(self, "end_reason", check_enum("end_reason", self.end_reason, EndReason))
        check_bool("env_success", self.env_success)
        check_float("total_reward", self.total_reward)
        check_int("end_time_ns", self.end_time_ns)


@dataclass(frozen=True)
class Ack:
    """Storage's answer for one episode. Sent only once the episode is durable (or never will be)."""

    episode_id: str
    status: AckStatus
    detail: str = ""
    stored_time_ns: int = 0

    def __post_init__(self) -> None:
        check_episode_id("episode_id", self.episode_id)
        object.__setattr__(self, "status", check_enum("status", self.status, AckStatus))
        check_text("detail", self.detail)
        check_int("stored_time_ns", self.stored_time_ns)


@dataclass(frozen=True)
class PolicyWeights:
    """One version of a policy's parameters, as a safetensors file's bytes."""

    name: str
    version: int
    learner_step: int
    sha256: str  # of `safetensors`
    safetensors: bytes
    created_time_ns: int = 0

    def __post_init__(self) -> None:
        check_identifier("name", self.name)
        check_int("version", self.version)
        check_int("learner_step", self.learner_step)
        if not isinstance(self.safetensors, (bytes, bytearray, memoryview)) or len(self.safetensors) < 8:
            raise WireError("safetensors", "must be the bytes of a safetensors file")
        object.__setattr__(self, "safetensors", bytes(self.safetensors))
        if not isinstance(self.sha256, str) or not SHA256_RE.match(self.sha256):
            raise WireError("sha256", "must be 64 lowercase hex characters")
        if hashlib.sha256(self.safetensors).hexdigest() != self.sha256:
            raise WireError("sha256", "does not match the safetensors bytes")
        check_int("created_time_ns", self.created_time_ns)

    @classmethod
    def from_bytes(cls, name: str, version: int, learner_step: int, data: bytes, created_time_ns: int = 0):
        return cls(name, version, learner_step, hashlib.sha256(data).hexdigest(), data, created_time_ns)


@dataclass(frozen=True)
class Error:
    """A reply or report that something was refused: which message, which field, why."""

    code: str  # any identifier; storage sends "validation" for every refused message (docs/PROTOCOL.md, Error)
    message: str
    field: str = ""
    key: str = ""
    episode_id: str = ""

    def __post_init__(self) -> None:
        check_identifier("code", self.code)
        check_text("message", self.message)
        check_text("field", self.field, 256)
        check_text("key", self.key, 1024)
        if self.episode_id:
            check_episode_id("episode_id", self.episode_id)


def _check_step_values(name: str, values: object, *, unit_interval: bool) -> np.ndarray:
    arr = frozen_array(name, values, "float32", 1)
    if not 1 <= len(arr) <= 1_000_001:
        raise WireError(name, f"must hold 1 to 1000001 per-step values, got {len(arr)}")
    if unit_interval and ((arr < 0) | (arr > 1)).any():
        raise WireError(name, "values must lie in [0, 1]")
    return arr


@dataclass(frozen=True, eq=False)
class RewardSketch:
    """One person's sketch of how close each step of an episode is to success, in [0, 1]."""

    sketch_id: str  # 32 hex, chosen by the submitter: resubmitting the same sketch stores it once
    episode_id: str
    annotator: str
    task: str
    values: np.ndarray  # (T,) float32, T = the episode's time steps
    created_time_ns: int = 0

    def __post_init__(self) -> None:
        check_episode_id("sketch_id", self.sketch_id)
        check_episode_id("episode_id", self.episode_id)
        check_identifier("annotator", self.annotator)
        check_identifier("task", self.task)
        object.__setattr__(self, "values", _check_step_values("values", self.values, unit_interval=True))
        check_int("created_time_ns", self.created_time_ns)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RewardSketch):
            return NotImplemented
        same = (self.sketch_id, self.episode_id, self.annotator, self.task, self.created_time_ns) == (
            other.sketch_id, other.episode_id, other.annotator, other.task, other.created_time_ns)
        return same and _same_array(self.values, other.values)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class RewardModelRecord:
    """A trained reward model version for a task, with its validation metrics."""

    task: str
    version: int
    num_sketches: int
    metrics_json: str  # JSON object of validation metrics
    created_time_ns: int = 0

    def __post_init__(self) -> None:
        check_identifier("task", self.task)
        check_int("version", self.version, 1)
        check_int("num_sketches", self.num_sketches)
        check_text("metrics_json", self.metrics_json, MAX_CONFIG_CHARS)
        try:
            metrics = json.loads(self.metrics_json)
        except json.JSONDecodeError as e:
            raise WireError("metrics_json", f"is not valid JSON: {e.msg}") from None
        if not isinstance(metrics, dict):
            raise WireError("metrics_json", "must be a JSON object")
        check_int("created_time_ns", self.created_time_ns)


@dataclass(frozen=True, eq=False)
class RewardAnnotation:
    """A reward model version's predicted reward for every step of one episode."""

    episode_id: str
    task: str
    version: int
    values: np.ndarray  # (T,) float32, finite
    created_time_ns: int = 0

    def __post_init__(self) -> None:
        check_episode_id("episode_id", self.episode_id)
        check_identifier("task", self.task)
        check_int("version", self.version, 1)
        object.__setattr__(self, "values", _check_step_values("values", self.values, unit_interval=False))
        check_int("created_time_ns", self.created_time_ns)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RewardAnnotation):
            return NotImplemented
        same = (self.episode_id, self.task, self.version, self.created_time_ns) == (
            other.episode_id, other.task, other.version, other.created_time_ns)
        return same and _same_array(self.values, other.values)

    __hash__ = None  # type: ignore[assignment]




MAX_BATCH_ROWS = 4096
MAX_SEQUENCE_LENGTH = 10_000


@dataclass(frozen=True, eq=False)
class TrainingBatch:
    """B sequences of L consecutive time steps each, sampled from NES for a learner (docs/BATCHES.md).

    Row i holds steps `start_steps[i] .. start_steps[i] + L - 1` of episode `episode_ids[i]`; rows
    `0 .. task_rows - 1` were drawn from the target task's subset, the rest from all of NES. Steps
    past the episode's end are padding: mask 0 and every array zero there. Shapes (A = action
    dimension): step_type (B, L) uint8, reward (B, L) float32, discount (B, L) float32 in [0, 1],
    action (B, L, A) float32, mask (B, L) uint8 (1 = a real step), observations[name] (B, L, *shape).
    A real row's steps follow StepBatch's rules: FIRST only as episode step 0, LAST only as the
    final real step, and a row is padded only after a LAST.
    """

    batch_id: int
    episode_ids: tuple[str, ...]
    start_steps: tuple[int, ...]
    task_rows: int
    reward_source: str
    step_type: np.ndarray
    reward: np.ndarray
    discount: np.ndarray
    action: np.ndarray
    mask: np.ndarray
    observations: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        check_int("batch_id", self.batch_id)
        if not isinstance(self.episode_ids, (tuple, list)) or not 1 <= len(self.episode_ids) <= MAX_BATCH_ROWS:
            raise WireError("episode_ids", f"must be a list of 1 to {MAX_BATCH_ROWS} episode ids")
        put("episode_ids", tuple(check_episode_id(f"episode_ids[{i}]", e) for i, e in enumerate(self.episode_ids)))
        b = len(self.episode_ids)
        if not isinstance(self.start_steps, (tuple, list)) or len(self.start_steps) != b:
            raise WireError("start_steps", f"must be a list of {b} step indices, one per episode id")
        put("start_steps", tuple(check_int(f"start_steps[{i}]", s, 0, 1_000_000) for i, s in enumerate(self.start_steps)))
        check_int("task_rows", self.task_rows, 0, b)
        check_text("reward_source", self.reward_source, 256)
        put("step_type", frozen_array("step_type", self.step_type, "uint8", 2))
        if self.step_type.shape[0] != b or not 1 <= self.step_type.shape[1] <= MAX_SEQUENCE_LENGTH:
            raise WireError("step_type", f"shape {self.step_type.shape} is not ({b}, L) with 1 <= L <= {MAX_SEQUENCE_LENGTH}")
        rows = self.step_type.shape
        put("reward", frozen_array("reward", self.reward, "float32", 2))
        put("discount", frozen_array("discount", self.discount, "float32", 2))
        put("mask", frozen_array("mask", self.mask, "uint8", 2))
        put("action", frozen_array("action", self.action, "float32", 3))
        for name in ("reward", "discount", "mask", "action"):
            if getattr(self, name).shape[:2] != rows:
                raise WireError(name, f"has shape {getattr(self, name).shape}, step_type has {rows}")
        if not 1 <= self.action.shape[2] <= 256:
            raise WireError("action", f"dimension must be in [1, 256], got {self.action.shape[2]}")
        if ((self.discount < 0) | (self.discount > 1)).any():
            raise WireError("discount", "values must lie in [0, 1]")
        if self.step_type.max() > StepType.LAST:
            raise WireError("step_type", "values must be 0 (FIRST), 1 (MID) or 2 (LAST)")
        _check_sequence_mask(self.mask, self.step_type, np.asarray(self.start_steps))
        pad = self.mask == 0
        if self.step_type[pad].any() or self.reward[pad].any() or self.discount[pad].any() or self.action[pad].any():
            raise WireError("mask", "padded steps (mask 0) must hold zeros")
        put("observations", frozen_observations(self.observations, tuple(rows)))

    @property
    def batch_size(self) -> int:
        return self.step_type.shape[0]

    @property
    def sequence_length(self) -> int:
        return self.step_type.shape[1]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TrainingBatch):
            return NotImplemented
        scalars = ("batch_id", "episode_ids", "start_steps", "task_rows", "reward_source")
        arrays = ("step_type", "reward", "discount", "action", "mask")
        return (
            all(getattr(self, s) == getattr(other, s) for s in scalars)
            and all(_same_array(getattr(self, a), getattr(other, a)) for a in arrays)
            and self.observations.keys() == other.observations.keys()
            and all(_same_array(v, other.observations[k]) for k, v in self.observations.items())
        )

    __hash__ = None  # type: ignore[assignment]


def _check_sequence_mask(mask: np.ndarray, step_type: np.ndarray, start_steps: np.ndarray) -> None:
    """Each row: 1 to L real steps then padding; FIRST exactly at episode step 0; LAST only last, padding only after it."""
    if mask.max() > 1:
        raise WireError("mask", "values must be 0 or 1")
    real = mask.astype(bool)
    n_real = real.sum(axis=1)
    if (n_real == 0).any() or (real != (np.arange(mask.shape[1]) < n_real[:, None])).any():
        raise WireError("mask", "each row must be 1 to L real steps (1) followed only by padding (0)")
    first = (step_type == StepType.FIRST) & real
    expected_first = np.zeros_like(first)
    expected_first[:, 0] = start_steps == 0
    if (first != expected_first).any():
        raise WireError("step_type", "FIRST must be exactly the episode's step 0")
    last = (step_type == StepType.LAST) & real
    final = np.zeros_like(last)
    final[np.arange(len(n_real)), n_real - 1] = True
    if (last & ~final).any() or ((n_real < mask.shape[1]) & ~last[np.arange(len(n_real)), n_real - 1]).any():
        raise WireError("step_type", "LAST may only be a row's final real step, and only rows ending in LAST are padded")


Message = (
    EpisodeStart | StepBatch | EpisodeEnd | Ack | PolicyWeights | Error | RewardSketch | RewardModelRecord | RewardAnnotation
    | TrainingBatch
)
