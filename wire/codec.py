"""Binary codec: a fixed 20-byte prefix, a JSON header, then raw little-endian array buffers.

    offset  size  field
    0       4     magic b"FLYW"
    4       1     codec version (CODEC_VERSION)
    5       1     message kind (Kind)
    6       2     flags, u16 LE, must be 0
    8       4     header_len, u32 LE: bytes of the UTF-8 JSON header
    12      8     total_len, u64 LE: bytes of the whole message, prefix included
    20      ...   JSON header {"fields": {...}, "buffers": [{"name", "dtype", "shape", "offset", "nbytes"}]}
    ...           zero padding to the next multiple of 8: the data section starts there
    ...           buffers, each at data_start + offset, offsets multiples of 8, in header order

Decoding validates everything — prefix, sizes, JSON, field names and types, buffer bounds, dtypes,
shapes, value ranges — and raises `WireError` naming the field; it never evaluates or unpickles
anything. docs/PROTOCOL.md is the normative description.
"""

from __future__ import annotations

import enum
import json
import math
import struct
from dataclasses import MISSING as _MISSING
from dataclasses import fields

import numpy as np

from wire.errors import WireError
from wire.messages import (
    Ack,
    EpisodeEnd,
    EpisodeStart,
    Error,
    Message,
    PolicyWeights,
    RewardAnnotation,
    RewardModelRecord,
    RewardSketch,
    StepBatch,
    StreamSpec,
    TrainingBatch,
)

MAGIC = b"FLYW"
CODEC_VERSION = 1
PREFIX = struct.Struct("<4sBBHIQ")
ALIGN = 8
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_HEADER_BYTES = 256 * 1024


class Kind(enum.IntEnum):
    EPISODE_START = 1
    STEP_BATCH = 2
    EPISODE_END = 3
    ACK = 4
    POLICY_WEIGHTS = 5
    ERROR = 6
    REWARD_SKETCH = 7
    REWARD_MODEL = 8
    REWARD_ANNOTATION = 9
    TRAINING_BATCH = 10


KIND_OF = {
    EpisodeStart: Kind.EPISODE_START,
    StepBatch: Kind.STEP_BATCH,
    EpisodeEnd: Kind.EPISODE_END,
    Ack: Kind.ACK,
    PolicyWeights: Kind.POLICY_WEIGHTS,
    Error: Kind.ERROR,
    RewardSketch: Kind.REWARD_SKETCH,
    RewardModelRecord: Kind.REWARD_MODEL,
    RewardAnnotation: Kind.REWARD_ANNOTATION,
    TrainingBatch: Kind.TRAINING_BATCH,
}
TYPE_OF = {kind: cls for cls, kind in KIND_OF.items()}

# The array fields of each kind, in wire order. Observations follow as "obs/<name>".
STEP_ARRAYS = ("step_type", "reward", "discount", "action", "acted_by", "progress", "env_success")
TRAINING_ARRAYS = ("step_type", "reward", "discount", "action", "mask")
OBS_PREFIX = "obs/"


def _pad(n: int) -> int:
    return (-n) % ALIGN


def scalar_fields(msg: Message) -> dict:
    out = {}
    for f in fields(msg):
        value = getattr(msg, f.name)
        if isinstance(value, (np.ndarray, bytes)) or f.name == "observations":
            continue  # carried as buffers
        if isinstance(value, enum.Enum):
            value = value.value
        elif f.name == "streams":
            value = [{"name": s.name, "kind": s.kind, "dtype": s.dtype, "shape": list(s.shape)} for s in value]
        out[f.name] = value
    return out


def _buffers(msg: Message) -> list[tuple[str, np.ndarray]]:
    if isinstance(msg, StepBatch):
        arrays = [(name, getattr(msg, name)) for name in STEP_ARRAYS]
        return arrays + [(OBS_PREFIX + name, arr) for name, arr in msg.observations.items()]
    if isinstance(msg, TrainingBatch):
        arrays = [(name, getattr(msg, name)) for name in TRAINING_ARRAYS]
        return arrays + [(OBS_PREFIX + name, arr) for name, arr in msg.observations.items()]
    if isinstance(msg, PolicyWeights):
        return [("safetensors", np.frombuffer(msg.safetensors, dtype=np.uint8))]
    if isinstance(msg, (RewardSketch, RewardAnnotation)):
        return [("values", msg.values)]
    return []


def encode(msg: Message) -> bytes:
    """The wire bytes of `msg` (already validated by its constructor)."""
    kind = KIND_OF.get(type(msg))
    if kind is None:
        raise WireError("message", f"cannot encode {type(msg).__name__}")
    descriptors, offset = [], 0
    arrays = _buffers(msg)
    for name, arr in arrays:
        descriptors.append(
            {"name": name, "dtype": arr.dtype.newbyteorder("<").str, "shape": list(arr.shape), "offset": offset, "nbytes": arr.nbytes}
        )
        offset += arr.nbytes + _pad(arr.nbytes)
    header = json.dumps({"fields": scalar_fields(msg), "buffers": descriptors}, separators=(",", ":")).encode()
    data_start = PREFIX.size + len(header) + _pad(PREFIX.size + len(header))
    total = data_start + offset
    out = bytearray(total)
    PREFIX.pack_into(out, 0, MAGIC, CODEC_VERSION, int(kind), 0, len(header), total)
    out[PREFIX.size : PREFIX.size + len(header)] = header
    for d, (_, arr) in zip(descriptors, arrays):
        start = data_start + d["offset"]
        out[start : start + arr.nbytes] = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).tobytes()
    return bytes(out)


def peek_kind(buf: bytes | bytearray | memoryview) -> Kind:
    """The message kind, after checking only the prefix (for routing before a full decode)."""
    return _read_prefix(memoryview(buf), DEFAULT_MAX_MESSAGE_BYTES)[0]


def _read_prefix(view: memoryview, max_bytes: int) -> tuple[Kind, int]:
    if len(view) > max_bytes:
        raise WireError("message", f"size {len(view)} bytes exceeds the cap of {max_bytes} bytes")
    if len(view) < PREFIX.size:
        raise WireError("header", f"truncated: {len(view)} bytes, the prefix alone is {PREFIX.size}")
    magic, version, kind, flags, header_len, total = PREFIX.unpack_from(view, 0)
    if magic != MAGIC:
        raise WireError("header.magic", f"not a flywheel message (magic {bytes(magic)!r})")
    if version != CODEC_VERSION:
        raise WireError("header.version", f"unknown codec version {version}; this peer speaks {CODEC_VERSION}")
    if kind not in TYPE_OF:
        raise WireError("header.kind", f"unknown message kind {kind}")
    if flags != 0:
        raise WireError("header.flags", f"must be 0, got {flags}")
    if total != len(view):
        raise WireError("header.total_len", f"says {total} bytes but {len(view)} arrived (truncated or padded)")
    if header_len > MAX_HEADER_BYTES or PREFIX.size + header_len > len(view):
        raise WireError("header.header_len", f"{header_len} bytes does not fit the message")
    return Kind(kind), header_len


def _read_buffers(view: memoryview, data_start: int, descriptors: object) -> dict[str, np.ndarray]:
    if not isinstance(descriptors, list):
        raise WireError("header.buffers", "must be a list")
    out: dict[str, np.ndarray] = {}
    end_of_previous = 0
    data_len = len(view) - data_start
    for i, d in enumerate(descriptors):
        where = f"header.buffers[{i}]"
        if not isinstance(d, dict) or set(d) != {"name", "dtype", "shape", "offset", "nbytes"}:
            raise WireError(where, "must have exactly name, dtype, shape, offset, nbytes")
        name = d["name"]
        if not isinstance(name, str) or name in out:
            raise WireError(where, f"bad or repeated buffer name {name!r}")
        try:
            if not isinstance(d["dtype"], str):
                raise TypeError
            dtype = np.dtype(d["dtype"])
        except (TypeError, ValueError):
            raise WireError(name, f"unknown dtype {d['dtype']!r}") from None
        if dtype.kind not in "uif" or dtype.byteorder == ">":
            raise WireError(name, f"dtype {d['dtype']!r} is not a little-endian number type")
        shape, offset, nbytes = d["shape"], d["offset"], d["nbytes"]
        if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
            raise WireError(name, f"bad shape {shape!r}")
        for label, v in (("offset", offset), ("nbytes", nbytes)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise WireError(name, f"bad {label} {v!r}")
        if nbytes != math.prod(shape) * dtype.itemsize:
            raise WireError(name, f"nbytes {nbytes} does not match shape {shape} of {dtype}")
        if offset % ALIGN or offset < end_of_previous or offset + nbytes > data_len:
            raise WireError(name, f"buffer [{offset}, {offset + nbytes}) lies outside the data section or overlaps")
        end_of_previous = offset + nbytes
        out[name] = np.frombuffer(view, dtype=dtype, count=nbytes // dtype.itemsize, offset=data_start + offset).reshape(shape)
    if data_len != end_of_previous + _pad(end_of_previous):
        raise WireError("message", f"{data_len - end_of_previous} unexplained trailing bytes")
    return out


def decode(buf: bytes | bytearray | memoryview, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Message:
    """Parse and validate one message; raise WireError naming the first field that is wrong.

    Arrays of the result are read-only views of `buf` (no copy); keep `buf` alive and unchanged.
    """
    view = memoryview(buf).cast("B")
    kind, header_len = _read_prefix(view, max_bytes)
    try:
        header = json.loads(bytes(view[PREFIX.size : PREFIX.size + header_len]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WireError("header", f"is not UTF-8 JSON: {e}") from None
    except RecursionError:  # nesting deeper than the parser's stack: hostile, never fatal
        raise WireError("header", "is JSON nested too deeply") from None
    if not isinstance(header, dict) or set(header) != {"fields", "buffers"} or not isinstance(header["fields"], dict):
        raise WireError("header", "must be an object with exactly 'fields' and 'buffers'")
    data_start = PREFIX.size + header_len + _pad(PREFIX.size + header_len)
    if data_start > len(view):
        raise WireError("header.header_len", "data section starts past the end of the message")
    buffers = _read_buffers(view, data_start, header["buffers"])
    cls = TYPE_OF[kind]
    values = dict(header["fields"])
    if kind in (Kind.STEP_BATCH, Kind.TRAINING_BATCH):
        expected = set(STEP_ARRAYS if kind == Kind.STEP_BATCH else TRAINING_ARRAYS)
        missing = expected - set(buffers)
        if missing:
            raise WireError(sorted(missing)[0], "array missing from the message")
        obs = {}
        for name, arr in buffers.items():
            if name in expected:
                values[name] = arr
            elif name.startswith(OBS_PREFIX):
                obs[name[len(OBS_PREFIX) :]] = arr
            else:
                raise WireError(name, f"unknown array in a {cls.__name__}")
        values["observations"] = obs
    elif kind == Kind.POLICY_WEIGHTS:
        if set(buffers) != {"safetensors"} or buffers["safetensors"].dtype != np.uint8:
            raise WireError("safetensors", "must be the only buffer, of uint8")
        values["safetensors"] = buffers["safetensors"].tobytes()
    elif kind in (Kind.REWARD_SKETCH, Kind.REWARD_ANNOTATION):
        if set(buffers) != {"values"}:
            raise WireError("values", "must be the only buffer")
        values["values"] = buffers["values"]
    elif buffers:
        raise WireError(next(iter(buffers)), f"a {cls.__name__} carries no arrays")
    if kind == Kind.EPISODE_START and isinstance(values.get("streams"), list):
        values["streams"] = [_stream_from_json(i, s) for i, s in enumerate(values["streams"])]
    names = {f.name for f in fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise WireError(sorted(unknown)[0], f"unknown field of {cls.__name__}")
    missing = {f.name for f in fields(cls) if f.default is _MISSING and f.default_factory is _MISSING} - set(values)
    if missing:
        raise WireError(sorted(missing)[0], f"required field of {cls.__name__} is missing")
    try:
        return cls(**values)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:  # a field of a type no check foresaw
        raise WireError(cls.__name__, f"malformed field: {e}") from None


def _stream_from_json(i: int, s: object) -> StreamSpec:
    if not isinstance(s, dict) or set(s) != {"name", "kind", "dtype", "shape"}:
        raise WireError(f"streams[{i}]", "must have exactly name, kind, dtype, shape")
    return StreamSpec(**s)

