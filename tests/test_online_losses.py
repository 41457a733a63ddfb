"""STIR2 / SAC / DDPG losses and prioritised replay against hand-computed values (thesis eqs. 5.2-5.4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from learner.online import losses as L
from learner.online.config import METHODS, OnlineConfig, method_config
from learner.online.replay import ReplayBuffer, SumTree, concat_samples, importance_weights
from learner.online.sac import GaussianActor, OnlineLearner

T = torch.tensor


def test_critic_loss_one_step_plus_n_step_with_is_weights():
    q, y1, yn, w = T([1.0, 2.0]), T([0.0, 4.0]), T([1.0, 1.0]), T([1.0, 0.5])
    # L_1 = mean(1 * 1^2, 0.5 * 2^2) = 1.5 ; L_n = mean(1 * 0^2, 0.5 * 1^2) = 0.25 ; lambda_n = 1
    loss, delta = L.critic_loss(q, y1, yn, w, 1.0)
    assert float(loss) == pytest.approx(1.75) and delta.tolist() == [1.0, -2.0]
    assert float(L.critic_loss(q, y1, yn, w, 0.0)[0]) == pytest.approx(1.5)
    assert float(L.critic_loss(q, y1, None, w, 1.0)[0]) == pytest.approx(1.5)


def test_td_target_and_soft_value():
    assert float(L.td_target(T(1.0), T(0.9), T(10.0))) == pytest.approx(10.0)
    # min(3, 2) - 0.2 * 0.5 = 1.9 ; min(1, 5) + 0.2 * 1 = 1.2
    v = L.soft_state_value(T([3.0, 1.0]), T([2.0, 5.0]), T([0.5, -1.0]), 0.2)
    assert v.tolist() == pytest.approx([1.9, 1.2])


def test_sail_reward_eq_5_4():
    # r + 0.9 (max(G, Q') - V): 0 + 0.9 (7 - 6) = 0.9 ; 100 + 0.9 (100 - 95) = 104.5 ; 0 + 0.9 (2 - 4) = -1.8
    r = L.sail_reward(T([0.0, 100.0, 0.0]), T([5.0, 100.0, 0.0]), T([7.0, 90.0, 2.0]), T([6.0, 95.0, 4.0]), 0.9)
    assert r.tolist() == pytest.approx([0.9, 104.5, -1.8])


def test_bc_loss_q_filtered_over_demonstrations():
    pi = T([[0.0, 0.0], [1.0, 1.0], [0.5, 0.0]])
    demo = T([[1.0, 0.0], [0.0, 1.0], [0.5, 1.0]])
    is_demo = T([True, True, False])
    # squared distances 1, 1, 1; the filter keeps demo 0 (Q 2 > 1) and drops demo 1 (0 < 1); row 2 is no demo
    assert float(L.bc_loss(pi, demo, is_demo, T([2.0, 0.0, 5.0]), T([1.0, 1.0, 0.0]))) == pytest.approx(0.5)
    assert float(L.bc_loss(pi, demo, is_demo)) == pytest.approx(1.0)            # no filter: (1 + 1) / 2
    assert float(L.bc_loss(pi, demo, T([False, False, False]))) == 0.0
    pi.requires_grad_(True)
    L.bc_loss(pi, demo, is_demo, T([2.0, 0.0, 5.0]), T([1.0, 1.0, 0.0])).backward()
    # d/dpi of ||pi - a||^2 / 2 demos for the kept row only: (pi - a) = (-1, 0)
    assert pi.grad.tolist() == [[-1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]


def test_bc_loss_summed_over_demonstrations_as_eq_5_3_reads():
    pi = T([[0.0, 0.0], [1.0, 1.0], [0.5, 0.0]])
    demo = T([[1.0, 0.0], [0.0, 3.0], [0.5, 1.0]])
    is_demo = T([True, True, False])
    # squared distances 1 and 5 over the two demonstrations; row 2 is no demo
    assert float(L.bc_loss(pi, demo, is_demo, reduction="sum")) == pytest.approx(6.0)
    assert float(L.bc_loss(pi, demo, is_demo, reduction="mean")) == pytest.approx(3.0)
    assert float(L.bc_loss(pi, demo, is_demo, T([2.0, 0.0, 5.0]), T([1.0, 1.0, 0.0]), reduction="sum")) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="reduction"):
        L.bc_loss(pi, demo, is_demo, reduction="max")


def test_bc_reduction_config_refused_unless_known_and_left_out_of_json_at_its_default():
    assert method_config("sac-stir2").bc_reduction == "mean"
    assert "bc_reduction" not in method_config("sac-stir2").to_json_dict()  # configs before the field read as before
    assert method_config("sac-stir2", bc_reduction="sum").to_json_dict()["bc_reduction"] == "sum"
    with pytest.raises(ValueError, match="bc_reduction"):
        method_config("sac-stir2", bc_reduction="median")


def test_actor_losses():
    # SAC: mean(0.5 * 0 - min(1, 2), 0.5 * 1 - min(3, 2)) = mean(-1, -1.5)
    assert float(L.sac_actor_loss(T([1.0, 3.0]), T([2.0, 2.0]), T([0.0, 1.0]), 0.5)) == pytest.approx(-1.25)
    assert float(L.ddpg_actor_loss(T([1.0, 3.0]))) == pytest.approx(-2.0)


def test_temperature_loss_lowers_alpha_when_entropy_above_target():
    log_alpha = torch.tensor(np.log(2.0), requires_grad=True)
    # log pi = (1, 2), H = -2: -(log 2)(mean(-1, 0)) = 0.5 log 2 ; entropy -1.5 > -2 so alpha must fall
    loss = L.temperature_loss(log_alpha, T([1.0, 2.0]), -2.0)
    assert float(loss.detach()) == pytest.approx(0.5 * np.log(2.0))
    loss.backward()
    assert float(log_alpha.grad) == pytest.approx(0.5)   # positive gradient: descent lowers alpha


def test_value_loss():
    # targets min(2, 3) - 0.5 * 1 = 1.5 and min(1, 0) - 0 = 0 ; mean((1 - 1.5)^2, 0) = 0.125
    assert float(L.value_loss(T([1.0, 0.0]), T([2.0, 1.0]), T([3.0, 0.0]), T([1.0, 0.0]), 0.5)) == pytest.approx(0.125)


def test_l2_penalty_counts_weights_not_biases_and_polyak():
    lin = nn.Linear(2, 2)
    with torch.no_grad():
        lin.weight.copy_(T([[1.0, 2.0], [3.0, 0.0]]))
        lin.bias.fill_(5.0)
    assert float(L.l2_penalty(lin).detach()) == pytest.approx(14.0)
    target = nn.Linear(2, 2)
    with torch.no_grad():
        for p in target.parameters():
            p.zero_()
    L.polyak_update(target, lin, 0.1)
    assert target.weight.flatten().tolist() == pytest.approx([0.1, 0.2, 0.3, 0.0]) and target.bias.tolist() == pytest.approx([0.5, 0.5])


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    actor = GaussianActor(3, 2, (8,))
    obs = torch.randn(4, 3)
    action, log_prob = actor.sample(obs)
    mean, log_std = actor(obs)
    pre = torch.atanh(action.clamp(-0.999999, 0.999999))
    base = torch.distributions.Normal(mean, log_std.exp()).log_prob(pre).sum(-1)
    expected = base - torch.log(1 - action.pow(2) + 1e-12).sum(-1)
    assert torch.allclose(log_prob, expected, atol=1e-3)


# --- prioritised replay ---------------------------------------------------------------------------


def test_sum_tree_prefix_search():
    tree = SumTree(4)
    tree.set(np.arange(4), np.array([1.0, 2.0, 3.0, 4.0]))
    assert tree.total == 10.0
    assert tree.find(np.array([0.5, 1.0, 2.9, 3.0, 5.99, 6.0, 9.99])).tolist() == [0, 1, 1, 2, 2, 3, 3]


def test_importance_weights():
    # P = (.1, .2, .3, .4), N = 4, beta = 1: (N P)^-1 = (2.5, 1.25, .833, .625), / max
    w = importance_weights(np.array([0.1, 0.2, 0.3, 0.4]), 4, 1.0)
    assert w.tolist() == pytest.approx([1.0, 0.5, 1 / 3, 0.25])
    assert importance_weights(np.array([0.1, 0.4]), 4, 0.0).tolist() == [1.0, 1.0]


def test_priorities_delta_squared_plus_eps_and_sampling_frequencies():
    buf = ReplayBuffer(obs_dim=1, action_dim=1, capacity=8, priority_exponent=1.0)
    buf.add_episode(np.zeros((5, 1), np.float32), np.zeros((4, 1), np.float32), np.zeros(4, np.float32), False)
    buf.update_priorities(np.arange(4), np.array([0.0, 1.0, 2.0, 3.0]), priority_eps=1.0)
    assert buf.tree.get(np.arange(4)).tolist() == [1.0, 2.0, 5.0, 10.0]       # delta^2 + eps
    rng = np.random.default_rng(0)
    counts = np.bincount(np.concatenate([buf.sample(50, rng, beta=1.0, n_step=1, bonus_active=False).indices
                                         for _ in range(100)]), minlength=4)
    assert (counts / counts.sum()) == pytest.approx([1 / 18, 2 / 18, 5 / 18, 10 / 18], abs=0.02)
    demo = ReplayBuffer(obs_dim=1, action_dim=1, capacity=8, priority_exponent=1.0)
    demo.add_episode(np.zeros((3, 1), np.float32), np.zeros((2, 1), np.float32), np.zeros(2, np.float32), True, is_demo=True)
    demo.update_priorities(np.arange(2), np.array([1.0, 0.0]), priority_eps=0.5, demo_bonus=2.0)
    assert demo.tree.get(np.arange(2)).tolist() == [3.5, 2.5]                   # + epsilon_D for demonstrations


def test_concat_samples_renormalises_weights_and_ring_overwrite_counts_demos():
    buf = ReplayBuffer(obs_dim=1, action_dim=1, capacity=4)
    buf.add_episode(np.zeros((4, 1), np.float32), np.zeros((3, 1), np.float32), np.zeros(3, np.float32), True, is_demo=True)
    assert buf.demo_transitions == 3
    buf.add_episode(np.zeros((3, 1), np.float32), np.zeros((2, 1), np.float32), np.zeros(2, np.float32), True)
    assert buf.demo_transitions == 2 and len(buf) == 4           # the ring overwrote one demo transition
    a = buf.gather(np.array([0]), np.array([0.5]), n_step=1, bonus_active=False)
    b = buf.gather(np.array([1]), np.array([0.25]), n_step=1, bonus_active=False)
    assert concat_samples([a, b]).weights.tolist() == [1.0, 0.5]


# --- configs and one learner step ------------------------------------------------------------------


def test_method_configs_switch_the_components():
    stir2 = method_config("sac-stir2")
    assert (stir2.r2, stir2.n_step_weight, stir2.bc_weight, stir2.sail_weight, stir2.n_step) == (True, 1.0, 2.0, 0.9, 5)
    demo = method_config("sac-demo")
    assert (demo.r2, demo.n_step_weight, demo.bc_weight, demo.sail_weight) == (False, 0.0, 0.0, 0.0)
    assert method_config("ddpg-bc").demo_buffer == "separate" and method_config("sac-fd").demo_priority_bonus > 0
    assert (demo.batch_size, demo.replay_ratio, demo.env_steps_per_update, demo.random_interactions,
            demo.pretrain_updates, demo.num_initial_demos, demo.demo_fraction) == (64, 32.0, 2.0, 1000, 3000, 200, 0.1)
    assert len(METHODS) == 12
    with pytest.raises(ValueError):
        method_config("sac-nope")
    with pytest.raises(ValueError, match="demo_fraction"):
        OnlineConfig(demo_fraction=1.0)


@pytest.mark.parametrize("method", ["sac-stir2", "ddpg-stir2"])
def test_learner_fits_a_fixed_batch(method):
    # terminal transitions with reward = 10 * a_0: the critic must fit r exactly (no bootstrap)
    config = dataclasses.replace(method_config(method), hidden_dims=(16, 16), critic_lr=1e-2, l2_weight=0.0)
    learner = OnlineLearner(config, obs_dim=3, action_dim=2)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(obs_dim=3, action_dim=2, capacity=256, discount=config.discount)
    for _ in range(32):
        a = rng.uniform(-1, 1, (1, 2)).astype(np.float32)
        buf.add_episode(rng.normal(size=(2, 3)).astype(np.float32), a, 10 * a[:, 0], True, is_demo=bool(rng.random() < 0.5))
    batch = buf.gather(np.arange(32), np.ones(32), n_step=5, bonus_active=False)
    first = learner.update(batch)
    for _ in range(120):
        last = learner.update(batch)
    assert np.abs(last["td_errors"]).mean() < 0.25 * np.abs(first["td_errors"]).mean()
    assert np.isfinite(last["actor_loss"]) and learner.act(batch.obs[0], explore=True).shape == (2,)
