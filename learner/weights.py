"""The torch side of the policy weights format (`wire.policy_weights`), shared by both learner families and
by the actors that run their policies.

`state_spec(module)` is what a receiver expects: the names, shapes and dtype codes of its own network's
tensors. `load_policy_safetensors(data, expected, max_bytes)` runs the wire's checks on the bytes, only
then deserialises them into tensors, and refuses NaN or infinite values. Never pickle.

    tensors = load_policy_safetensors(data, state_spec(policy), max_bytes=64 << 20)
    policy.load_state_dict(tensors, strict=True)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import safetensors.torch
import torch
from torch import nn

from wire.policy_weights import DTYPE_BYTES, Spec, WeightsError, check_policy_safetensors

DTYPE_CODES = {
    torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16",
    torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8", torch.uint8: "U8",
    torch.bool: "BOOL",
}
"""torch dtype -> safetensors dtype code (`wire.policy_weights.DTYPE_BYTES`)."""


def state_spec(module: nn.Module) -> Spec:
    """Names, shapes and dtype codes of `module`'s state dict: what its weights must look like on the wire."""
    return {k: (tuple(v.shape), DTYPE_CODES[v.dtype]) for k, v in module.state_dict().items()}


@contextmanager
def sender_config(config: object) -> Iterator[None]:
    """Build from a peer's config: whatever it breaks (a width that is not an integer, a layer torch refuses)
    is a WeightsError, never another exception that would stop the receiver."""
    try:
        yield
    except WeightsError:
        raise
    except Exception as exc:
        raise WeightsError(f"weights' config cannot be built ({type(exc).__name__}: {exc})"[:500]) from None


def check_spec_size(spec: Spec, max_bytes: int) -> Spec:
    """`spec` if its tensors fit in `max_bytes`, else WeightsError: a sender's config can ask for any size,
    so receivers build the spec on torch's meta device and check it before building the real network."""
    size = sum(math.prod(shape) * DTYPE_BYTES[dtype] for shape, dtype in spec.values())
    if size > max_bytes:
        raise WeightsError(f"the config's network needs {size} bytes of tensors, over the limit of {max_bytes}")
    return spec


def load_policy_safetensors(data: bytes, expected: Spec, max_bytes: int) -> dict[str, torch.Tensor]:
    """Validate (`wire.policy_weights.check_policy_safetensors`), then load received policy weights.

    Raises WeightsError naming every mismatch; returns name -> tensor exactly as `expected` describes.
    """
    check_policy_safetensors(data, expected, max_bytes)
    try:
        tensors = safetensors.torch.load(bytes(data))
    except Exception as exc:  # safetensors' own checks (overlaps, alignment)
        raise WeightsError(f"policy weights rejected by safetensors: {exc}") from None
    bad = sorted(k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if bad:  # a network with NaN or infinite weights acts with NaN: refused like any other bad payload
        raise WeightsError(f"policy weights rejected: non-finite values in {bad}")
    return tensors
