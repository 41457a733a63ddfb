"""R2 reward relabelling (thesis ch. 4) against numbers worked out by hand from eqs. 4.2 and 4.3."""

from __future__ import annotations

import numpy as np
import pytest

from learner.online.r2 import (
    R2Schedule,
    episode_bonuses,
    max_bonus,
    relabel_mask,
    rolling_success,
    safety_factor,
    sampled_rewards,
    scheduled_bonus,
)
from learner.online.replay import ReplayBuffer


def test_max_bonus_is_the_bound_of_eq_4_2():
    # undiscounted: b L <= R gives b = 100 / 10
    assert max_bonus(100.0, 1.0, 10) == pytest.approx(10.0)
    # gamma 0.5, L 2: b (1 + 0.5) <= 100 * 0.25  ->  b = 25 / 1.5
    assert max_bonus(100.0, 0.5, 2) == pytest.approx(16.666667)
    # gamma 0.99, L 10: 100 * 0.99^10 / sum_{i<10} 0.99^i = 90.4382 / 9.56179 = 9.45829
    b = max_bonus(100.0, 0.99, 10)
    assert b == pytest.approx(9.45829, abs=1e-4)
    geometric = sum(0.99**i for i in range(10))
    assert b * geometric == pytest.approx(100.0 * 0.99**10)        # tight: the largest allowed
    assert (b + 1e-3) * geometric > 100.0 * 0.99**10             # any larger b breaks the bound
    with pytest.raises(ValueError):
        max_bonus(100.0, 0.99, 0)


def test_relabel_mask_marks_the_last_L_non_final_transitions():
    # 6 transitions, final = 5 (carries R); L = 3 relabels 2, 3, 4
    assert relabel_mask(6, 3).tolist() == [False, False, True, True, True, False]
    # shorter than L + 1: every non-final transition, never the final one
    assert relabel_mask(3, 10).tolist() == [True, True, False]
    assert relabel_mask(1, 10).tolist() == [False]
    assert relabel_mask(12, 10).sum() == 10 and not relabel_mask(12, 10)[[0, 11]].any()


def test_episode_bonuses_only_for_successes():
    assert episode_bonuses(6, True, 5.0, 3).tolist() == [0, 0, 5, 5, 5, 0]
    assert episode_bonuses(6, False, 5.0, 3).tolist() == [0] * 6
    assert episode_bonuses(6, True, 0.0, 3).tolist() == [0] * 6


def test_scheduled_decay_eq_4_3():
    assert scheduled_bonus(8.0, 0.0) == 8.0
    assert scheduled_bonus(8.0, 0.25) == pytest.approx(6.0)
    assert scheduled_bonus(8.0, 1.0) == 0.0


def test_rolling_success_window():
    assert rolling_success([], 100) == 0.0
    assert rolling_success([True, False, True, True], 2) == 1.0
    assert rolling_success([True] * 50 + [False] * 100, 100) == 0.0


def test_safety_factor_is_linear_to_zero():
    assert safety_factor(None, 4) == 1.0
    assert [safety_factor(k, 4) for k in range(6)] == [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]


def test_schedule_scheduled_then_safety_decay():
    s = R2Schedule(initial_bonus=10.0, patience_updates=3, decay_updates=2)
    # no success yet: the patience clock has not started, full bonus
    assert s.update(0, 0.0) == 10.0
    assert s.update(1, 0.2) == pytest.approx(8.0)    # new best 0.2 at update 1; b (1 - 0.2)
    assert s.update(2, 0.2) == pytest.approx(8.0)
    assert s.update(3, 0.1) == pytest.approx(9.0)    # success fell: bonus rises again (scheduled)
    assert s.update(4, 0.2) == pytest.approx(8.0)    # 3 updates since the best: the safety decay starts
    assert s.decay_start == 4
    assert s.update(5, 0.2) == pytest.approx(4.0)    # factor 0.5
    assert s.update(6, 0.2) == 0.0 and not s.active
    assert s.update(7, 0.5) == 0.0 and not s.active  # once erased, never back


def test_schedule_without_scheduled_decay_and_patience_reset_by_improvement():
    s = R2Schedule(initial_bonus=10.0, patience_updates=3, decay_updates=2, scheduled=False)
    for k, rate in enumerate([0.1, 0.1, 0.2, 0.2, 0.3, 0.3, 0.3]):
        assert s.update(k, rate) == 10.0     # improvement every 2 updates keeps the bonus
    assert s.decay_start is None
    assert s.update(7, 0.3) == 10.0 and s.decay_start == 7


def test_bonus_decayed_to_zero_ignores_non_final_rewards():
    env = np.array([0.0, 0.0, 100.0], np.float32)
    bonus = np.array([5.0, 5.0, 0.0], np.float32)
    assert sampled_rewards(env, bonus, True).tolist() == [5.0, 5.0, 100.0]
    assert sampled_rewards(env, bonus, False).tolist() == [0.0, 0.0, 100.0]


def test_buffer_relabelled_episode_n_step_and_return():
    gamma, b = 0.9, 5.0
    buf = ReplayBuffer(obs_dim=1, action_dim=1, capacity=16, discount=gamma)
    obs = np.arange(5, dtype=np.float32).reshape(5, 1)         # s_0 .. s_4
    rewards = np.array([0, 0, 0, 100], np.float32)               # success at the 4th transition
    buf.add_episode(obs, np.zeros((4, 1), np.float32), rewards, True, episode_bonuses(4, True, b, 2))
    s = buf.gather(np.array([0, 1, 3]), np.ones(3), n_step=5, bonus_active=True)
    assert s.reward.tolist() == [0.0, 5.0, 100.0]
    # from t = 1: 5 + 0.9 * 5 + 0.81 * 100 = 90.5; the window stops at the final transition (m = 3)
    assert s.n_reward[1] == pytest.approx(90.5)
    assert s.n_discount[1] == 0.0 and s.n_obs[1, 0] == 4.0       # terminal: no bootstrap
    assert s.n_reward[0] == pytest.approx(0.9 * 5 + 0.81 * 5 + 0.729 * 100)
    # return to go G_1 = 5 + 0.9 * 5 + 0.81 * 100
    assert s.return_to_go[1] == pytest.approx(90.5)
    assert s.discount.tolist() == [pytest.approx(0.9), pytest.approx(0.9), 0.0]
    off = buf.gather(np.array([1]), np.ones(1), n_step=5, bonus_active=False)
    assert off.reward[0] == 0.0 and off.n_reward[0] == pytest.approx(81.0) and off.return_to_go[0] == pytest.approx(81.0)


def test_buffer_n_step_truncated_episode_bootstraps():
    gamma = 0.5
    buf = ReplayBuffer(obs_dim=1, action_dim=1, capacity=16, discount=gamma)
    buf.add_episode(np.arange(4, dtype=np.float32).reshape(4, 1), np.zeros((3, 1), np.float32),
                    np.array([1, 2, 4], np.float32), False)
    buf.add_episode(np.full((3, 1), 9, np.float32), np.zeros((2, 1), np.float32), np.array([8, 8], np.float32), False)
    s = buf.gather(np.array([0, 1, 2]), np.ones(3), n_step=2, bonus_active=True)
    assert s.n_reward.tolist() == [1 + 0.5 * 2, 2 + 0.5 * 4, 4.0]   # never crosses into the next episode
    assert s.n_discount.tolist() == [0.25, 0.25, 0.5]                # time-limit cut: bootstrap gamma^m
    assert s.n_obs[:, 0].tolist() == [2.0, 3.0, 3.0]


# --- zeta over a part-filled window (issue 18) --------------------------------------------------


def test_zeta_counts_the_missing_episodes_as_not_yet_seen():
    # zeta is the fraction of successes in the last-100-episodes window (thesis Sec. 4.3.3, eq. 4.3):
    # the divisor is the window, so one early chance success is 1 / 100, not 1 / 1
    assert rolling_success([True], 100) == pytest.approx(0.01)
    assert rolling_success([True, True, False], 10) == pytest.approx(0.2)
    assert rolling_success([False] * 3, 10) == 0.0
    # a full window is unchanged: 3 of the last 4
    assert rolling_success([False, False, True, False, True, True], 4) == pytest.approx(0.75)


def test_zeta_safety_patience_starts_once_the_window_is_full():
    s = R2Schedule(initial_bonus=10.0, patience_updates=3, decay_updates=2)
    # window filling: the scheduled decay follows zeta (b (1 - 0.1) = 9), but no best is taken yet
    for k in range(10):
        assert s.update(k, 0.1, window_full=False) == pytest.approx(9.0)
    assert s.best_at is None and s.decay_start is None
    assert s.update(10, 0.1, window_full=True) == pytest.approx(9.0) and s.best_at == 10  # the clock starts here
    assert s.update(12, 0.1, window_full=True) == pytest.approx(9.0) and s.decay_start is None
    assert s.update(13, 0.1, window_full=True) == pytest.approx(9.0) and s.decay_start == 13  # 3 updates later
    assert s.update(14, 0.1, window_full=True) == pytest.approx(4.5)                          # factor 0.5


def test_zeta_one_early_success_neither_zeroes_the_bonus_nor_starts_the_safety_clock():
    from learner.online.config import method_config
    from learner.online.trainer import OnlineTrainer

    config = method_config("sac-r2", hidden_dims=(8,), batch_size=4, replay_capacity=64, success_window=4,
                           r2_safety_patience=5, r2_safety_decay_updates=2)
    trainer = OnlineTrainer(config, obs_dim=2, action_dim=1)
    obs, actions = np.zeros((4, 2), np.float32), np.zeros((3, 1), np.float32)
    trainer.add_demo_episode(obs, actions, np.array([0, 0, 100], np.float32), True, True)
    trainer.add_agent_episode(obs, actions, np.array([0, 0, 100], np.float32), True, True)
    b = max_bonus(100.0, 0.99, 10)                                  # 9.45829
    # one success, the window of 4 not full: zeta = 1 / 4 (it was 1 / 1 = 1, which made b_k = 0 at once,
    # a best nothing could beat, and the safety decay certain `patience` updates later)
    assert trainer.record_episode(3, True, 0.0).success_rate == pytest.approx(0.25)
    for _ in range(20):
        trainer.update()
        assert trainer.schedule.bonus == pytest.approx(0.75 * b)     # 7.09372 on every update
    assert trainer.schedule.best_at is None and trainer.schedule.decay_start is None
    for _ in range(3):                                               # the window fills: 1 of 4
        trainer.record_episode(3, False, 0.0)
    trainer.update()                                                 # update 20: the first full window, the best
    assert trainer.schedule.best_at == 20 and trainer.schedule.bonus == pytest.approx(0.75 * b)
    for _ in range(5):
        trainer.update()                                             # updates 21..25: decay starts at 25
    assert trainer.schedule.decay_start == 25
    trainer.update()
    assert trainer.schedule.bonus == pytest.approx(0.75 * b * 0.5)   # update 26: safety factor 1 - 1/2
