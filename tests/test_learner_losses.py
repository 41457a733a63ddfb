"""Batch-RL losses against numbers worked out by hand from the C51 / D4PG / DPG formulas."""

import math

import pytest
import torch

from learner.d4pg import losses
from learner.d4pg.config import AgentConfig

torch.set_num_threads(1)

ATOMS3 = torch.tensor([-1.0, 0.0, 1.0])  # dz = 1


def _project(probs, reward, discount, atoms=ATOMS3):
    return losses.categorical_projection(
        torch.tensor([probs]), torch.tensor([reward]), torch.tensor([discount]), atoms
    )[0]


def test_projection_shift_and_upper_clip():
    # p = [0.2, 0.3, 0.5] on [-1, 0, 1], r = 1, gamma = 0.5: Tz = 1 + 0.5 z = [0.5, 1.0, 1.5] -> clip [0.5, 1, 1].
    # 0.5 lies halfway between atoms 0 and 1: 0.1 to each; 1.0 and the clipped 1.5 land on atom 1 (0.3 + 0.5).
    # -> [0, 0.1, 0.9]
    out = _project([0.2, 0.3, 0.5], 1.0, 0.5)
    torch.testing.assert_close(out, torch.tensor([0.0, 0.1, 0.9]))


def test_projection_lower_clip():
    # r = -1, gamma = 0.5: Tz = [-1.5, -1.0, -0.5] -> clip [-1, -1, -0.5].
    # atom -1 gets 0.2 + 0.3 + half of 0.5 = 0.75; atom 0 gets the other 0.25. -> [0.75, 0.25, 0]
    out = _project([0.2, 0.3, 0.5], -1.0, 0.5)
    torch.testing.assert_close(out, torch.tensor([0.75, 0.25, 0.0]))


def test_projection_terminal_collapses_to_point_mass_at_reward():
    # discount 0 (terminal): Tz = r for every atom, whatever p is.
    # r = 0 -> all mass on atom 0: [0, 1, 0]; r = 0.25 -> 0.75 on atom 0, 0.25 on atom 1.
    torch.testing.assert_close(_project([0.2, 0.3, 0.5], 0.0, 0.0), torch.tensor([0.0, 1.0, 0.0]))
    torch.testing.assert_close(_project([0.2, 0.3, 0.5], 0.25, 0.0), torch.tensor([0.0, 0.75, 0.25]))
    # r = 5 beyond v_max: clipped to 1 -> [0, 0, 1]
    torch.testing.assert_close(_project([0.2, 0.3, 0.5], 5.0, 0.0), torch.tensor([0.0, 0.0, 1.0]))


def test_projection_identity_and_wider_support():
    # r = 0, gamma = 1 leaves the distribution where it is.
    torch.testing.assert_close(_project([0.2, 0.3, 0.5], 0.0, 1.0), torch.tensor([0.2, 0.3, 0.5]))
    # support [0, 2, 4, 6, 8] (dz = 2), point mass at 2, r = 1, gamma = 1: Tz = 3, halfway 2..4 -> [0, .5, .5, 0, 0]
    atoms = torch.tensor([0.0, 2.0, 4.0, 6.0, 8.0])
    out = _project([0.0, 1.0, 0.0, 0.0, 0.0], 1.0, 1.0, atoms)
    torch.testing.assert_close(out, torch.tensor([0.0, 0.5, 0.5, 0.0, 0.0]))


def test_projection_batch_preserves_mass():
    gen = torch.Generator().manual_seed(0)
    atoms = torch.linspace(-3.0, 7.0, 51)
    probs = torch.softmax(torch.randn(16, 51, generator=gen), dim=-1)
    rewards = torch.randn(16, generator=gen) * 4
    discounts = torch.rand(16, generator=gen)
    out = losses.categorical_projection(probs, rewards, discounts, atoms)
    assert out.shape == (16, 51)
    torch.testing.assert_close(out.sum(-1), torch.ones(16))
    assert (out >= 0).all()


def test_n_step_returns_with_terminal_in_the_middle():
    # rewards [1, 2, 3], dm_env discounts [1, 0, 1] (the episode ends after the second action), gamma = 0.5.
    r = torch.tensor([[1.0, 2.0, 3.0]])
    d = torch.tensor([[1.0, 0.0, 1.0]])
    # n = 1: G_t = r_t, bootstrap 0.5 d_t -> [1, 2, 3], [0.5, 0, 0.5]
    g, b = losses.n_step_returns(r, d, 1, 0.5)
    torch.testing.assert_close(g, torch.tensor([[1.0, 2.0, 3.0]]))
    torch.testing.assert_close(b, torch.tensor([[0.5, 0.0, 0.5]]))
    # n = 2: G_0 = 1 + 0.5 * 1 * 2 = 2, bootstrap 0.25 * 1 * 0 = 0
    #        G_1 = 2 + 0.5 * 0 * 3 = 2, bootstrap 0.25 * 0 * 1 = 0
    g, b = losses.n_step_returns(r, d, 2, 0.5)
    torch.testing.assert_close(g, torch.tensor([[2.0, 2.0]]))
    torch.testing.assert_close(b, torch.tensor([[0.0, 0.0]]))
    # n = 3: G_0 = 1 + 0.5 * 2 + 0.25 * 0 * 3 = 2, bootstrap 0
    g, b = losses.n_step_returns(r, d, 3, 0.5)
    torch.testing.assert_close(g, torch.tensor([[2.0]]))
    torch.testing.assert_close(b, torch.tensor([[0.0]]))


def test_n_step_returns_without_terminal():
    # rewards [1, 2, 3], discounts 1, gamma 0.5:
    # n = 2: G_0 = 1 + 0.5 * 2 = 2, G_1 = 2 + 0.5 * 3 = 3.5, bootstrap 0.25 each
    r = torch.tensor([[1.0, 2.0, 3.0]])
    d = torch.ones(1, 3)
    g, b = losses.n_step_returns(r, d, 2, 0.5)
    torch.testing.assert_close(g, torch.tensor([[2.0, 3.5]]))
    torch.testing.assert_close(b, torch.tensor([[0.25, 0.25]]))
    # n = 3: G_0 = 1 + 0.5 * 2 + 0.25 * 3 = 2.75, bootstrap 0.125
    g, b = losses.n_step_returns(r, d, 3, 0.5)
    torch.testing.assert_close(g, torch.tensor([[2.75]]))
    torch.testing.assert_close(b, torch.tensor([[0.125]]))
    with pytest.raises(ValueError):
        losses.n_step_returns(r, d, 4, 0.5)


def test_n_step_target_mask():
    # T = 5, n = 2: three targets (t = 0, 1, 2), bootstrapping from x_2, x_3, x_4. Transitions 0..2 are
    # real, 3 and 4 padding; x_3 is still real data (the LAST observation reached by transition 2).
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0]])
    # Terminal after a_2 (d_2 = 0):
    #   t = 0: transition 1 real -> x_2 exists -> 1;  t = 1: transition 2 real -> x_3 exists -> 1;
    #   t = 2: transition 3 is padding, but the window (d_2, pad) terminates at the real step 2 -> 1.
    terminal = torch.tensor([[1.0, 1.0, 0.0, 1.0, 1.0]])
    torch.testing.assert_close(losses.n_step_target_mask(mask, terminal, 2), torch.tensor([[1.0, 1.0, 1.0]]))
    # Truncation after a_2 (no discount 0): t = 2 would bootstrap from x_4, which does not exist -> 0.
    truncated = torch.ones(1, 5)
    torch.testing.assert_close(losses.n_step_target_mask(mask, truncated, 2), torch.tensor([[1.0, 1.0, 0.0]]))
    # A discount 0 that lies in the padding does not count as a terminal.
    padded_zero = torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0]])
    torch.testing.assert_close(losses.n_step_target_mask(mask, padded_zero, 2), torch.tensor([[1.0, 1.0, 0.0]]))
    # n = 1: target t needs transition t only.
    torch.testing.assert_close(
        losses.n_step_target_mask(mask, truncated, 1), torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    )


def test_distributional_critic_loss_is_cross_entropy():
    # softmax(log p) = p = [0.25, 0.25, 0.5].
    logits = torch.log(torch.tensor([[0.25, 0.25, 0.5], [0.25, 0.25, 0.5]]))
    # row 0: target [0, 0, 1] -> -log 0.5 = log 2; row 1: target [0.5, 0.5, 0] -> -log 0.25 = log 4
    target = torch.tensor([[0.0, 0.0, 1.0], [0.5, 0.5, 0.0]])
    loss = losses.distributional_critic_loss(logits, target)
    assert loss.item() == pytest.approx((math.log(2) + math.log(4)) / 2, rel=1e-6)
    masked = losses.distributional_critic_loss(logits, target, torch.tensor([1.0, 0.0]))
    assert masked.item() == pytest.approx(math.log(2), rel=1e-6)
    none = losses.distributional_critic_loss(logits, target, torch.zeros(2))
    assert none.item() == 0.0


def test_scalar_critic_loss_huber_and_mse():
    # q = [0, 0, 3], targets [0.5, -2, 3]: errors [-0.5, 2, 0]
    # huber (delta 1): 0.5 * 0.25 = 0.125, |2| - 0.5 = 1.5, 0 -> mean 1.625 / 3
    # mse (0.5 e^2):   0.125, 2, 0 -> mean 2.125 / 3
    q = torch.tensor([0.0, 0.0, 3.0])
    target = torch.tensor([0.5, -2.0, 3.0])
    assert losses.scalar_critic_loss(q, target).item() == pytest.approx(1.625 / 3)
    assert losses.scalar_critic_loss(q, target, kind="mse").item() == pytest.approx(2.125 / 3)
    assert losses.scalar_critic_loss(q, target, torch.tensor([1.0, 1.0, 0.0])).item() == pytest.approx(0.8125)
    # the target is a constant: no gradient flows into it
    target.requires_grad_(True)
    losses.scalar_critic_loss(q.requires_grad_(True), target).backward()
    assert target.grad is None
    with pytest.raises(ValueError):
        losses.scalar_critic_loss(q, target, kind="l1")


def test_dpg_actor_loss_and_gradient():
    # -mean([1, 2, 3]) = -2; d loss / d q_i = -1/3
    q = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    loss = losses.dpg_actor_loss(q)
    assert loss.item() == pytest.approx(-2.0)
    loss.backward()
    torch.testing.assert_close(q.grad, torch.full((3,), -1.0 / 3))
    assert losses.dpg_actor_loss(torch.tensor([1.0, 5.0]), torch.tensor([1.0, 0.0])).item() == pytest.approx(-1.0)


def test_expected_q():
    # p = [0.25, 0.25, 0.5] on [-1, 0, 1]: -0.25 + 0 + 0.5 = 0.25
    logits = torch.log(torch.tensor([[0.25, 0.25, 0.5]]))
    assert losses.expected_q(logits, ATOMS3).item() == pytest.approx(0.25)
    assert losses.expected_q(torch.zeros(2, 4, 3), ATOMS3).shape == (2, 4)


def test_agent_config_validation():
    config = AgentConfig()
    assert (config.num_atoms, config.discount, config.n_step, config.action_dim) == (51, 0.99, 5, 7)
    assert AgentConfig.from_json_dict(config.to_json_dict()) == config
    for bad in (
        {"variant": "rgb"},
        {"n_step": 0},
        {"sequence_length": 5, "n_step": 5},
        {"v_min": 1.0, "v_max": 1.0},
        {"num_atoms": 1},
        {"discount": 1.5},
        {"critic_lr": 0.0},
        {"critic_loss": "l1"},
        {"variant": "pixel", "cameras": ("top",)},
        {"target_update_period": 0},
    ):
        with pytest.raises(ValueError):
            AgentConfig(**bad)
    with pytest.raises(ValueError):
        AgentConfig.from_json_dict({"bogus": 1})


def test_bc_regularised_actor_loss_by_hand():
    from learner.d4pg.losses import bc_regularised_actor_loss

    q = torch.tensor([2.0, -4.0], requires_grad=True)
    pi = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    a = torch.tensor([[0.0, 0.0], [0.0, 2.0]])
    # scale = 1.5 / mean|q| = 1.5 / 3 = 0.5; -0.5 * mean q (-1) = 0.5; bc = mean(0.5, 2.0) = 1.25
    loss = bc_regularised_actor_loss(q, pi, a, alpha=1.5)
    assert loss.item() == pytest.approx(1.75)
    loss.backward()
    assert q.grad.tolist() == pytest.approx([-0.25, -0.25])  # the scale is detached: -0.5 / 2 each
    # masked to row 0: scale 1.5 / 2 = 0.75, -0.75 * 2 = -1.5, bc 0.5
    assert bc_regularised_actor_loss(q.detach(), pi, a, 1.5, torch.tensor([1.0, 0.0])).item() == pytest.approx(-1.0)
    # Q filter: the data's action beats the policy's only in row 1 (5 > -4): bc = mean(0 * 0.5, 1 * 2.0) = 1.0
    weights = losses.q_filter_weights(torch.tensor([1.0, 5.0]), q.detach())
    assert weights.tolist() == [0.0, 1.0]
    assert bc_regularised_actor_loss(q.detach(), pi, a, 1.5, bc_weights=weights).item() == pytest.approx(0.5 + 1.0)


def test_return_filter_weights_by_hand():
    # advantage = return + bootstrap * V(x_{t+n}) - V(x_t):
    # row 0: 1.0 + 0.9 * 2.0 - 2.7 = 0.1 -> kept; row 1: 1.0 + 0.9 * 2.0 - 2.9 = -0.1 -> dropped;
    # row 2: a terminal inside the window (bootstrap 0): 0.5 - 0.4 = 0.1 -> kept, whatever V(x_{t+n});
    # row 3: exactly V(x_t) -> dropped (strictly better only)
    returns = torch.tensor([[1.0, 1.0, 0.5, 1.0]], requires_grad=True)
    bootstrap = torch.tensor([[0.9, 0.9, 0.0, 0.5]])
    value_next = torch.tensor([[2.0, 2.0, 100.0, 2.0]])
    value_now = torch.tensor([[2.7, 2.9, 0.4, 2.0]])
    weights = losses.return_filter_weights(returns, bootstrap, value_next, value_now)
    assert weights.tolist() == [[1.0, 0.0, 1.0, 0.0]] and not weights.requires_grad


def test_conservative_penalty_by_hand_and_its_gradient():
    # row 0: logsumexp(1, 2, 3) = 3 + log(1 + e^-1 + e^-2) = 3 + log(1.50321) = 3.40761 -> 0.40761
    # row 1: the data's action far above the others: logsumexp ~ q_data -> ~0 (masked out below anyway)
    q_other = torch.tensor([[1.0, 2.0], [-50.0, -60.0]], requires_grad=True)
    q_data = torch.tensor([3.0, 10.0], requires_grad=True)
    both = losses.conservative_penalty(q_other, q_data)
    assert both.item() == pytest.approx((0.40761 + 0.0) / 2, abs=1e-4)
    only_first = losses.conservative_penalty(q_other, q_data, mask=torch.tensor([1.0, 0.0]))
    assert only_first.item() == pytest.approx(0.40761, abs=1e-4)
    only_first.backward()
    # d/dq_j = softmax_j - [j is data]: the other actions are pushed down, the data's action up
    assert (q_other.grad[0] > 0).all() and q_data.grad[0] < 0 and q_data.grad[1] == 0
    assert q_other.grad[0].sum() + q_data.grad[0] == pytest.approx(0.0, abs=1e-6)
    # temperature 2: 2 * logsumexp(0.5, 1, 1.5) - 3 = 2 * (1.5 + log(1 + e^-0.5 + e^-1)) - 3 = 2 log(1.97441) = 1.36054
    assert losses.conservative_penalty(q_other.detach()[:1], q_data.detach()[:1], 2.0).item() == pytest.approx(1.36054, abs=1e-4)


def test_cql_alpha_lowers_q_of_actions_the_data_never_took():
    from learner.d4pg.learning import D4PGLearner

    torch.manual_seed(0)
    base = dict(recurrent=False, embed_dim=8, torso_dim=32, core_dim=32, num_atoms=21, v_max=20.0, n_step=1,
                sequence_length=2, critic_lr=1e-3, actor_lr=1e-4)
    b = 64
    batch = {"observation": {"proprio": torch.zeros(b, 2, 24), "privileged": torch.zeros(b, 2, 60)},
             "action": torch.full((b, 2, 7), 0.5), "reward": torch.full((b, 2), 0.5),
             "discount": torch.zeros(b, 2), "mask": torch.ones(b, 2)}  # one state, one action, reward 0.5, terminal
    gaps = {}
    for alpha in (0.0, 5.0):
        learner = D4PGLearner(AgentConfig(cql_alpha=alpha, **base), seed=1)
        for _ in range(300):
            metrics = learner.step(batch)
        with torch.no_grad():
            obs = batch["observation"]
            q_data = learner._q(learner.critic(obs, batch["action"]))[:, 0].mean()
            q_off = learner._q(learner.critic(obs, batch["action"], eval_actions=-batch["action"]))[:, 0].mean()
        gaps[alpha] = float(q_data - q_off)
        assert ("cql_penalty" in metrics) == (alpha > 0)
    assert gaps[5.0] > gaps[0.0] + 1.0, gaps


def test_dqda_clipped_q_keeps_the_value_and_clips_the_action_gradient_by_hand():
    # Q(a) = 3 a_0 + a_1^2, so dQ/da = (3, 2 a_1). Rows a = (2, -0.1) and (-0.5, 1):
    # Q = (6.01, -0.5); dQ/da = (3, -0.2) and (3, 2), clipped to [-1, 1]: (1, -0.2) and (1, 1).
    actions = torch.tensor([[2.0, -0.1], [-0.5, 1.0]], requires_grad=True)
    weight = torch.tensor(3.0, requires_grad=True)  # stands in for a critic parameter
    q = weight * actions[:, 0] + actions[:, 1] ** 2
    out = losses.dqda_clipped_q(q, actions, clip=1.0)
    torch.testing.assert_close(out, torch.tensor([6.01, -0.5]))
    out.sum().backward()
    torch.testing.assert_close(actions.grad, torch.tensor([[1.0, -0.2], [1.0, 1.0]]))
    assert weight.grad is None  # nothing reaches the critic's parameters
    # with a clip beyond every slope it is plain Q's gradient
    actions = torch.tensor([[2.0, -0.1]], requires_grad=True)
    losses.dqda_clipped_q(3 * actions[:, 0] + actions[:, 1] ** 2, actions, clip=10.0).sum().backward()
    torch.testing.assert_close(actions.grad, torch.tensor([[3.0, -0.2]]))


def test_stabiliser_settings_are_off_by_default_and_checked():
    config = AgentConfig()
    assert (config.dqda_clip, config.layer_norm_torso, config.policy_head_init_scale) == (0.0, False, 0.0)
    assert (config.actor_lr, config.critic_lr) == (1e-4, 1e-4)  # Acme's D4PG learning rate already
    # a config saved before these fields existed loads with them off
    old = {k: v for k, v in config.to_json_dict().items()
           if k not in ("dqda_clip", "layer_norm_torso", "policy_head_init_scale")}
    assert AgentConfig.from_json_dict(old) == config
    on = AgentConfig(dqda_clip=1.0, layer_norm_torso=True, policy_head_init_scale=1e-3)
    assert AgentConfig.from_json_dict(on.to_json_dict()) == on
    for bad in (dict(dqda_clip=-1.0), dict(dqda_clip=math.inf), dict(dqda_clip=math.nan), dict(dqda_clip="1"),
                dict(policy_head_init_scale=-1e-3), dict(policy_head_init_scale=math.inf),
                dict(layer_norm_torso="yes"), dict(layer_norm_torso=1)):
        with pytest.raises(ValueError):
            AgentConfig(**bad)
