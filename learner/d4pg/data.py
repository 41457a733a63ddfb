"""From the wire's TrainingBatch (dm_env rows) to the learner's transition-aligned batch.

A TrainingBatch row t is dm_env's time step t — observation x_t, the reward r_t and discount d_t
received on arriving at x_t — plus the action a_t then taken. The learner wants, at index t, the
reward and discount that follow a_t: r_{t+1} and d_{t+1}. So rewards and discounts shift left by
one, and index t is real only if step t + 1 is (a LAST row took no action, so it starts no
transition; it still serves, through the previous index, as the terminal or bootstrap state).
"""

from __future__ import annotations

import numpy as np

from learner.d4pg.config import unit_actions
from wire.messages import TrainingBatch


def to_learner_batch(batch: TrainingBatch, action_low=(), action_high=()) -> dict:
    """observation (B, L, ...), action (B, L, A), reward/discount/mask (B, L), aligned to actions. With
    the env's action bounds (A,) each, actions are scaled from them into [-1, 1] (`unit_actions`)."""
    shift = lambda a: np.concatenate([a[:, 1:], np.zeros_like(a[:, :1])], axis=1)  # noqa: E731
    mask = shift(batch.mask).astype(np.float32)
    return {
        # copies: the wire's arrays are read-only views of the received bytes, which torch will not wrap
        "observation": {k: np.array(v) for k, v in batch.observations.items()},
        "action": np.array(unit_actions(batch.action, action_low, action_high)),
        "reward": shift(batch.reward) * mask,
        "discount": shift(batch.discount) * mask + (1 - mask),  # padding never terminates
        "mask": mask,
        "task_rows": batch.task_rows,  # rows 0 .. task_rows - 1 came from the task's subset
    }
