"""Policy weights on the wire: safetensors bytes, validated before anything is loaded. Never pickle.

The learner broadcasts `learner.weights.policy_to_safetensors(learner)`; an actor that receives bytes calls
`load_policy_safetensors(data, expected, max_bytes)` with the names, shapes and dtypes its own `Policy`
has (`policy_spec(config)`). The header is parsed and checked by hand first (size, framing, every name,
shape, dtype and byte range), so a pickle, a truncated payload or weights of another architecture raise
`WeightsError` without being deserialised.

    data = policy_to_safetensors(learner)
    tensors = load_policy_safetensors(data, policy_spec(config), max_bytes=64 << 20)
    policy.load_state_dict(tensors)
"""

from __future__ import annotations

import json
import math

import safetensors.torch
import torch

from wire.agent_config import AgentConfig
from wire.agent_networks import Policy

Spec = dict[str, tuple[tuple[int, ...], torch.dtype]]
"""Tensor name -> (shape, dtype)."""

_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}
_HEADER_BYTES = 8  # little-endian u64 length of the JSON header


class WeightsError(ValueError):
    """Received policy weights are not the safetensors payload the actor expects."""


def policy_spec(config: AgentConfig) -> Spec:
    """Names, shapes and dtypes of the tensors of the `Policy` that `config` builds."""
    return {k: (tuple(v.shape), v.dtype) for k, v in Policy(config).state_dict().items()}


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
    if not isinstance(header, dict):
        raise WeightsError("not safetensors: the header is not a JSON object")
    return header


def load_policy_safetensors(data: bytes, expected: Spec, max_bytes: int) -> dict[str, torch.Tensor]:
    """Validate then load received policy weights: size, names, shapes, dtypes, byte ranges.

    Raises WeightsError naming every mismatch; returns name -> tensor exactly as `expected` describes.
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
        problems.append(f"missing tensors {missing}")
    if unexpected:
        problems.append(f"unexpected tensors {unexpected}")
    for name in sorted(set(expected) & set(header)):
        shape, dtype = expected[name]
        entry = header[name]
        if not isinstance(entry, dict):
            problems.append(f"{name}: malformed header entry")
            continue
        got_dtype = _DTYPES.get(entry.get("dtype"))
        got_shape = tuple(entry.get("shape", ()))
        if got_dtype != dtype:
            problems.append(f"{name}: dtype {entry.get('dtype')} != expected {dtype}")
        if got_shape != tuple(shape):
            problems.append(f"{name}: shape {list(got_shape)} != expected {list(shape)}")
        offsets = entry.get("data_offsets", ())
        if got_dtype is not None and got_dtype == dtype and got_shape == tuple(shape):
            size = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
            if len(offsets) != 2 or not 0 <= offsets[0] <= offsets[1] <= body or offsets[1] - offsets[0] != size:
                problems.append(f"{name}: byte range {offsets} does not hold {size} bytes inside the payload")
    if problems:
        raise WeightsError("policy weights rejected: " + "; ".join(problems))
    try:
        tensors = safetensors.torch.load(data)
    except Exception as exc:  # safetensors' own checks (overlaps, alignment)
        raise WeightsError(f"policy weights rejected by safetensors: {exc}") from None
    return tensors
