"""Small valid messages for the wire tests (each test mutates one thing and expects a rejection)."""

from __future__ import annotations

import hashlib
import json
import uuid

import numpy as np

from wire.messages import (
    Ack,
    AckStatus,
    EndReason,
    EpisodeEnd,
    EpisodeStart,
    EpisodeType,
    Error,
    PolicyWeights,
    RewardAnnotation,
    RewardModelRecord,
    RewardSketch,
    StepBatch,
    StepType,
    StreamSpec,
    TrainingBatch,
)

STREAMS = (
    StreamSpec("front_left", "camera", "uint8", (8, 12, 3)),
    StreamSpec("wrist", "camera", "uint8", (6, 4, 3)),
    StreamSpec("proprio", "proprio", "float32", (5,)),
    StreamSpec("privileged", "privileged", "float64", (2, 3)),
)


def episode_id(seed: int = 0) -> str:
    return uuid.UUID(int=seed + 1).hex


def start(eid: str | None = None, **changes) -> EpisodeStart:
    config = {"objects": [{"colour": "green", "shape": "box"}]}
    values = dict(
        episode_id=eid or episode_id(),
        actor_id="actor-0",
        task="lift_green",
        episode_type=EpisodeType.SCRIPTED,
        policy_name="expert",
        policy_version=0,
        seed=7,
        env_name="cage",
        env_config_hash=hashlib.sha256(json.dumps(config).encode()).hexdigest(),
        env_config_json=json.dumps(config),
        condition="train",
        start_time_ns=1_700_000_000_000_000_000,
        control_period_s=0.1,
        max_steps=20,
        action_dim=7,
        streams=STREAMS,
    )
    values.update(changes)
    return EpisodeStart(**values)


def batch(eid: str | None = None, first_step: int = 0, n: int = 4, last: bool = False, seed: int = 0, **changes) -> StepBatch:
    rng = np.random.default_rng(seed + first_step)
    step_type = np.full(n, StepType.MID, np.uint8)
    if first_step == 0:
        step_type[0] = StepType.FIRST
    if last:
        step_type[-1] = StepType.LAST
    values = dict(
        episode_id=eid or episode_id(),
        batch_index=first_step // max(n, 1),
        first_step=first_step,
        step_type=step_type,
        reward=rng.random(n, dtype=np.float32),
        discount=np.ones(n, np.float32),
        action=rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        acted_by=np.zeros(n, np.uint8),
        progress=rng.random(n, dtype=np.float32),
        env_success=np.zeros(n, np.uint8),
        observations={
            s.name: (rng.integers(0, 256, (n, *s.shape), dtype=np.uint8) if s.dtype == "uint8" else rng.normal(size=(n, *s.shape)).astype(s.dtype))
            for s in STREAMS
        },
    )
    values.update(changes)
    return StepBatch(**values)


def end(eid: str | None = None, **changes) -> EpisodeEnd:
    values = dict(
        episode_id=eid or episode_id(), num_steps=12, num_batches=3, end_reason=EndReason.TIME_LIMIT,
        env_success=True, total_reward=3.5, end_time_ns=1_700_000_002_000_000_000,
    )
    values.update(changes)
    return EpisodeEnd(**values)


def ack(eid: str | None = None, **changes) -> Ack:
    values = dict(episode_id=eid or episode_id(), status=AckStatus.STORED, detail="", stored_time_ns=5)
    values.update(changes)
    return Ack(**values)


def weights(**changes) -> PolicyWeights:
    data = b"\x08\x00\x00\x00\x00\x00\x00\x00{}      "
    values = dict(name="lift_green", version=3, learner_step=1200, sha256=hashlib.sha256(data).hexdigest(), safetensors=data)
    values.update(changes)
    return PolicyWeights(**values)


def error(**changes) -> Error:
    values = dict(code="validation", message="action: contains NaN", field="action", key="flywheel/x/episodes/a/b/end", episode_id=episode_id())
    values.update(changes)
    return Error(**values)


def sketch(**changes) -> RewardSketch:
    values = dict(sketch_id=episode_id(40), episode_id=episode_id(), annotator="ann-1", task="lift_green",
                  values=np.linspace(0, 1, 12, dtype=np.float32), created_time_ns=9)
    values.update(changes)
    return RewardSketch(**values)


def reward_model(**changes) -> RewardModelRecord:
    values = dict(task="lift_green", version=2, num_sketches=300, metrics_json='{"spearman": 0.93}', created_time_ns=3)
    values.update(changes)
    return RewardModelRecord(**values)


def annotation(**changes) -> RewardAnnotation:
    values = dict(episode_id=episode_id(), task="lift_green", version=2, values=np.linspace(-0.5, 2, 12, dtype=np.float32))
    values.update(changes)
    return RewardAnnotation(**values)


TB_SHAPE = (3, 4, 7)  # batch rows, sequence length, action dimension


def training_batch(**changes) -> TrainingBatch:
    """Row 0: steps 0-3 of a long episode; row 1: steps 5-8, mid-episode; row 2: the last 2 steps, then padding."""
    B, L, A = TB_SHAPE
    rng = np.random.default_rng(0)
    step_type = np.full((B, L), StepType.MID, np.uint8)
    step_type[0, 0] = StepType.FIRST
    step_type[2, 1] = StepType.LAST
    mask = np.ones((B, L), np.uint8)
    mask[2, 2:] = 0
    reward = rng.random((B, L), dtype=np.float32) * mask
    discount = np.ones((B, L), np.float32) * mask
    action = rng.uniform(-1, 1, (B, L, A)).astype(np.float32) * mask[..., None]
    action[2, 1] = 0  # nothing is taken from LAST
    step_type[2, 2:] = 0
    values = dict(
        batch_id=7, episode_ids=(episode_id(1), episode_id(2), episode_id(1)),
        start_steps=(0, 5, 11), task_rows=1, reward_source="annotation:lift_green:3",
        step_type=step_type, reward=reward, discount=discount, action=action, mask=mask,
        observations={"proprio": rng.normal(size=(B, L, 5)).astype(np.float32),
                      "front_left": rng.integers(0, 256, (B, L, 8, 12, 3), dtype=np.uint8)},
    )
    values.update(changes)
    return TrainingBatch(**values)


ALL = {"start": start, "batch": batch, "end": end, "ack": ack, "weights": weights, "error": error,
       "sketch": sketch, "reward_model": reward_model, "annotation": annotation, "training_batch": training_batch}
