"""TrainingBatch rows (dm_env) become transition-aligned learner batches."""

from __future__ import annotations

import numpy as np

from learner.d4pg.data import to_learner_batch
from tests import samples


def test_rewards_and_discounts_follow_the_action():
    # samples.training_batch: row 0 = episode steps 0-3 (FIRST at 0), row 2 = the last 2 steps then padding
    tb = samples.training_batch()
    out = to_learner_batch(tb)
    # index t carries r_{t+1}, d_{t+1}: the reward received after a_t
    np.testing.assert_array_equal(out["reward"][0, :3], tb.reward[0, 1:])
    np.testing.assert_array_equal(out["discount"][1, :3], tb.discount[1, 1:])
    # row 2: step 0 -> 1 (LAST) is the only transition; LAST took no action, so index 1 is not real
    assert out["mask"][2].tolist() == [1, 0, 0, 0]
    assert out["reward"][2, 0] == tb.reward[2, 1] and out["reward"][2, 1:].tolist() == [0, 0, 0]
    assert out["discount"][2, 1:].tolist() == [1, 1, 1]  # padding never reads as a terminal
    # the last column of every row has no following step inside the window
    assert out["mask"][:, -1].tolist() == [0, 0, 0]
    assert out["action"].flags.writeable and out["observation"]["proprio"].flags.writeable
    np.testing.assert_array_equal(out["observation"]["front_left"], tb.observations["front_left"])
    assert out["task_rows"] == tb.task_rows  # which rows bc_task_rows clones
