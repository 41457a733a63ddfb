"""The learner's side of policy weights: its online policy as safetensors bytes (validated on receipt by
`wire.policy_weights.load_policy_safetensors`)."""

from __future__ import annotations

import json

import safetensors.torch

from learner.learning import D4PGLearner


def policy_to_safetensors(learner: D4PGLearner) -> bytes:
    """The learner's online policy as safetensors bytes, with its policy version and config in the metadata."""
    metadata = {
        "format": "flywheel-policy/1",
        "policy_version": learner.policy_version,
        "config": json.dumps(learner.config.to_json_dict()),
    }
    return safetensors.torch.save(learner.policy_state_dict(), metadata=metadata)
