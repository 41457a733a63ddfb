"""Policy weights on the wire: safetensors bytes, validated before anything is loaded. Never pickle.

This module is the format and its checks, without torch: `check_policy_safetensors(data, expected,
max_bytes)` parses the header by hand (size, framing, every name, shape, dtype and byte range) against
`expected`, the names, shapes and safetensors dtype codes ("F32", ...) the receiver's own network has,
so a pickle, a truncated payload or weights of another architecture raise `WeightsError` without being
deserialised. The torch side (building `expected` from a network, then loading the checked bytes) is
`learner.weights`; what each family puts in the metadata is `learner.d4pg.weights` (the D4PG policy)
and `learner.online.networks` (the online actor). docs/PROTOCOL.md describes both payloads.

    check_policy_safetensors(data, {"layer.weight": ((4, 3), "F32")}, max_bytes=64 << 20)
    read_header(data)["__metadata__"]           # the sender's metadata (strings), after the check
"""

from __future__ import annotations

import json
import math

Spec = dict[str, tuple[tuple[int, ...], str]]
"""Tensor name -> (shape, safetensors dtype code)."""

DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1}
"""The safetensors dtype codes a policy may use, with their element sizes."""
_HEADER_BYTES = 8  # little-endian u64 length of the JSON header


class WeightsError(ValueError):
    """Received policy weights are not the safetensors payload the actor expects."""


def _natural(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _some(names: list[str], most: int = 10) -> str:
    """The first `most` names, and how many more (a hostile payload may name thousands)."""
    return str(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def read_header(data: bytes) -> dict:
    if len(data) < _HEADER_BYTES:
        raise WeightsError(f"payload of {len(data)} bytes is too short for a safetensors header")
    length = int.from_bytes(data[:_HEADER_BYTES], "little")
    if length > len(data) - _HEADER_BYTES:
        raise WeightsError(
            f"not safetensors: header length {length} exceeds the payload ({len(data)} bytes); a pickle or torch.save file?"
        )
    raw = data[_HEADER_BYTES : _HEADER_BYTES + length]
    if not raw.lstrip().startswith(b"{"):
        raise WeightsError("not safetensors: the header is not a JSON object (a pickle or torch.save file?)")
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"not safetensors: unreadable header ({exc})") from None
    except RecursionError:
        raise WeightsError("not safetensors: the header is JSON nested too deeply") from None
    if not isinstance(header, dict):
        raise WeightsError("not safetensors: the header is not a JSON object")
    return header


def check_policy_safetensors(data: bytes, expected: Spec, max_bytes: int) -> None:
    """Validate received policy weights: size, names, shapes, dtypes, byte ranges.

    Raises WeightsError naming every mismatch; returns when the payload holds exactly `expected`.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WeightsError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > max_bytes:
        raise WeightsError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    header = read_header(data)
    header.pop("__metadata__", None)
    body = len(data) - _HEADER_BYTES - int.from_bytes(data[:_HEADER_BYTES], "little")

    problems = []
    missing = sorted(set(expected) - set(header))
    unexpected = sorted(set(header) - set(expected))
    if missing:
        problems.append(f"missing tensors {_some(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors {_some(unexpected)}")
    for name in sorted(set(expected) & set(header)):
        shape, dtype = expected[name]
        entry = header[name]
        if not isinstance(entry, dict):
            problems.append(f"{name}: malformed header entry")
            continue
        got_dtype = entry.get("dtype")
        raw_shape = entry.get("shape")
        if not isinstance(raw_shape, list) or not all(_natural(s) for s in raw_shape):
            problems.append(f"{name}: shape {raw_shape!r} is not a list of non-negative integers")
            continue
        got_shape = tuple(raw_shape)
        if got_dtype != dtype:
            problems.append(f"{name}: dtype {entry.get('dtype')} != expected {dtype}")
        if got_shape != tuple(shape):
            problems.append(f"{name}: shape {list(got_shape)} != expected {list(shape)}")
        offsets = entry.get("data_offsets", ())
        if got_dtype == dtype and dtype in DTYPE_BYTES and got_shape == tuple(shape):
            size = math.prod(shape) * DTYPE_BYTES[dtype]
            if not isinstance(offsets, list) or len(offsets) != 2 or not all(_natural(o) for o in offsets) \
                    or not offsets[0] <= offsets[1] <= body or offsets[1] - offsets[0] != size:
                problems.append(f"{name}: byte range {offsets} does not hold {size} bytes inside the payload")
    if problems:
        raise WeightsError("policy weights rejected: " + "; ".join(problems[:10])
                           + (f"; and {len(problems) - 10} more" if len(problems) > 10 else ""))
