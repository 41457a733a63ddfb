"""The D4PG policy's weights on the wire, both sides in one place: the learner writes its online policy as
safetensors bytes (`policy_to_safetensors`), an `agent:` actor validates and loads them
(`policy_from_safetensors`). The metadata holds `format` ("flywheel-policy/1"), `policy_version` and the
`AgentConfig` as JSON (`config`); the receiver rebuilds the `Policy` that config describes and checks the
payload against exactly its tensors (`wire.policy_weights`) before anything is deserialised.

    data = policy_to_safetensors(learner)                   # learner
    policy = policy_from_safetensors(data, 64 << 20)        # actor: validated, or WeightsError
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import safetensors.torch
import torch

from learner.d4pg.config import AgentConfig
from learner.d4pg.networks import Policy
from learner.weights import check_spec_size, load_policy_safetensors, sender_config, state_spec
from wire.policy_weights import Spec, WeightsError, read_header

if TYPE_CHECKING:  # the actor side needs only the networks, not the learner
    from learner.d4pg.learning import D4PGLearner

FORMAT = "flywheel-policy/1"


def policy_spec(config: AgentConfig) -> Spec:
    """Names, shapes and dtype codes of the tensors of the `Policy` that `config` builds. Built on torch's
    meta device: no memory is allocated, so a sender's config of absurd widths costs nothing to read."""
    with torch.device("meta"):
        return state_spec(Policy(config))



def policy_to_safetensors(learner: D4PGLearner) -> bytes:
    """The learner's online policy as safetensors bytes, with its policy version and config in the metadata."""
    metadata = {
        "format": FORMAT,
        "policy_version": learner.policy_version,
        "config": json.dumps(learner.config.to_json_dict()),
    }
    return safetensors.torch.save(learner.policy_state_dict(), metadata=metadata)


def policy_from_safetensors(data: bytes, max_bytes: int) -> Policy:
    """Validate received weights and build the policy they describe (in eval mode); raises WeightsError."""
    metadata = read_header(data).get("__metadata__") or {}
    try:
        config = AgentConfig.from_json_dict(json.loads(metadata["config"]))
    except (KeyError, TypeError, ValueError, RecursionError) as e:
        raise WeightsError(f"weights carry no valid agent config: {e}") from None
    with sender_config(config):
        spec = check_spec_size(policy_spec(config), max_bytes)  # before the real network is built
        tensors = load_policy_safetensors(data, spec, max_bytes)
        policy = Policy(config)
        policy.load_state_dict(tensors, strict=True)
    return policy.eval()
