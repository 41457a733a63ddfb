"""The batch-RL learner: shapes of every variant, target periodicity, learning on a bandit, checkpoints, weights."""

import pickle
import select
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from learner.d4pg import checkpoint
from learner.d4pg.config import AgentConfig
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.networks import Critic, Policy
from learner.d4pg.weights import policy_spec, policy_to_safetensors
from learner.weights import load_policy_safetensors
from wire.policy_weights import WeightsError

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
TINY = dict(embed_dim=8, torso_dim=16, core_dim=16, resnet_channels=(4,), keypoints=4, num_atoms=11, v_max=10.0)
IMAGE_HW = (12, 16)


def tiny_config(**overrides) -> AgentConfig:
    return AgentConfig(**{**TINY, "n_step": 2, "sequence_length": 5, **overrides})


def random_batch(config: AgentConfig, b: int = 3, t: int = 5, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    obs = {"proprio": torch.randn(b, t, config.proprio_dim, generator=gen)}
    if config.variant == "state":
        obs["privileged"] = torch.randn(b, t, config.privileged_dim, generator=gen)
    else:
        for cam in config.cameras:
            obs[cam] = torch.randint(0, 256, (b, t, *IMAGE_HW, 3), dtype=torch.uint8, generator=gen)
    return {
        "observation": obs,
        "action": torch.rand(b, t, config.action_dim, generator=gen) * 2 - 1,
        "reward": torch.rand(b, t, generator=gen),
        "discount": torch.ones(b, t),
        "mask": torch.ones(b, t),
    }


# --- shapes and recurrence --------------------------------------------------------------------------

VARIANTS = [(v, r) for v in ("state", "pixel") for r in (False, True)]


@pytest.mark.parametrize("variant,recurrent", VARIANTS)
def test_network_shapes_and_learner_step(variant, recurrent):
    for distributional in (True, False):
        config = tiny_config(variant=variant, recurrent=recurrent, distributional=distributional)
        batch = random_batch(config)
        learner = D4PGLearner(config)
        actions = learner.policy(batch["observation"])
        assert actions.shape == (3, 5, 7) and actions.abs().max() <= 1.0
        out = learner.critic(batch["observation"], batch["action"])
        assert out.shape == (3, 5, 11 if distributional else 1)
        metrics = learner.step(batch)
        for key in ("critic_loss", "actor_loss", "q_mean", "critic_grad_norm", "actor_grad_norm"):
            assert torch.isfinite(torch.tensor(metrics[key])), (key, metrics)
        assert metrics["steps"] == 1.0 and learner.steps == 1


def test_relative_state_inputs_match_the_cage_layout_and_hand_values():
    from actors.cage.env import PRIVILEGED_LAYOUT, PROPRIO_LAYOUT, PROPRIO_SIZE, PRIVILEGED_SIZE
    from learner.d4pg.config import OBJECT_POSITIONS, PINCH_POS, WRIST_WRENCH
    from learner.d4pg.networks import state_vector

    assert PINCH_POS == PROPRIO_LAYOUT["pinch_pos"]
    assert (WRIST_WRENCH.start, WRIST_WRENCH.stop) == (PROPRIO_LAYOUT["wrist_force"].start, PROPRIO_LAYOUT["wrist_torque"].stop)
    assert WRIST_WRENCH.stop == PROPRIO_SIZE
    assert OBJECT_POSITIONS == tuple(PRIVILEGED_LAYOUT[f"{o}_pos"] for o in ("red", "green", "blue"))
    proprio, privileged = torch.zeros(PROPRIO_SIZE), torch.zeros(PRIVILEGED_SIZE)
    proprio[0:3] = torch.tensor([0.1, 0.2, 0.3])  # pinch
    proprio[18:24] = 99.0  # wrench: dropped
    privileged[13:16] = torch.tensor([0.5, 0.2, 0.0])  # green
    vec = state_vector(proprio, privileged, "relative")
    config = AgentConfig(state_inputs="relative")
    assert vec.shape == (config.state_dim,) == (87,)
    assert 99.0 not in vec.tolist()
    assert torch.equal(vec[18:78], privileged)
    assert torch.allclose(vec[78:81], torch.tensor([-0.1, -0.2, -0.3]))  # red absent at 0: minus the pinch
    assert torch.allclose(vec[81:84], torch.tensor([0.4, 0.0, -0.3]))  # green - pinch
    assert torch.equal(state_vector(proprio, privileged, "raw"), torch.cat((proprio, privileged)))
    with pytest.raises(ValueError, match="state_inputs"):
        AgentConfig(state_inputs="pixels")
    for recurrent, bc_filter in ((False, "bc_q_filter"), (True, "bc_q_filter"), (True, "bc_return_filter")):
        learner = D4PGLearner(tiny_config(state_inputs="relative", normalise_inputs=True, recurrent=recurrent,
                                          bc_alpha=2.5, cql_alpha=1.0, **{bc_filter: True}))  # every regulariser on
        batch = random_batch(learner.config)
        assert learner.policy.encoder.vector_mean.shape == (87,)
        metrics = learner.step(batch)
        assert all(torch.isfinite(torch.tensor(metrics[k])) for k in ("critic_loss", "actor_loss", "cql_penalty"))
        assert metrics["cql_penalty"] >= 0 and 0 <= metrics["bc_kept"] <= 1


@pytest.mark.parametrize("recurrent", [False, True])
def test_recurrence_reaches_back_and_step_matches_unroll(recurrent):
    config = tiny_config(recurrent=recurrent)
    policy = Policy(config).eval()
    batch = random_batch(config)
    obs = batch["observation"]
    changed = {k: v.clone() for k, v in obs.items()}
    changed["proprio"][:, 0] += 1.0  # only the first step differs
    with torch.no_grad():
        a, b = policy(obs), policy(changed)
        later_differs = not torch.allclose(a[:, 1:], b[:, 1:])
        assert later_differs == recurrent  # only a recurrent policy remembers x_0
        state, stepped = [], []
        for t in range(5):
            action, state = policy.step({k: v[:, t] for k, v in obs.items()}, state)
            stepped.append(action)
        torch.testing.assert_close(torch.stack(stepped, dim=1), a)


@pytest.mark.parametrize("recurrent", [False, True])
def test_critic_eval_actions_use_history_state(recurrent):
    config = tiny_config(recurrent=recurrent)
    critic = Critic(config).eval()
    batch = random_batch(config)
    obs, actions = batch["observation"], batch["action"]
    with torch.no_grad():
        plain = critic(obs, actions)
        torch.testing.assert_close(critic(obs, actions, eval_actions=actions), plain)
        # substituting the action at t = 2 only changes the output at t = 2
        other = actions.clone()
        other[:, 2] = -other[:, 2]
        swapped = critic(obs, actions, eval_actions=other)
        torch.testing.assert_close(swapped[:, [0, 1, 3, 4]], plain[:, [0, 1, 3, 4]])
        assert not torch.allclose(swapped[:, 2], plain[:, 2])


def test_padding_past_episode_end_is_ignored():
    config = tiny_config(recurrent=False)
    batch = random_batch(config)
    batch["mask"][:, 3:] = 0.0
    batch["discount"][:, 2] = 0.0  # terminal after a_2; steps 3, 4 are padding
    garbage = {k: v for k, v in batch.items()}
    garbage["reward"] = batch["reward"].clone()
    garbage["reward"][:, 3:] = 1e6
    garbage["discount"] = batch["discount"].clone()
    garbage["discount"][:, 3:] = 0.5
    m1 = D4PGLearner(config).step(batch)
    m2 = D4PGLearner(config).step(garbage)
    assert m1["critic_loss"] == pytest.approx(m2["critic_loss"], rel=1e-6)
    assert m1["valid_fraction"] == 1.0  # every target terminates before the padding


def test_target_networks_update_every_period():
    config = tiny_config(target_update_period=3, actor_lr=1e-2, critic_lr=1e-2)
    learner = D4PGLearner(config)
    batch = random_batch(config)

    def same(a, b):
        return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))

    initial = {k: v.clone() for k, v in learner.target_critic.state_dict().items()}
    assert same(learner.policy, learner.target_policy) and same(learner.critic, learner.target_critic)
    for step in range(1, 8):
        learner.step(batch)
        synced = same(learner.policy, learner.target_policy) and same(learner.critic, learner.target_critic)
        assert synced == (step % 3 == 0), step
        if step < 3:
            assert all(torch.equal(initial[k], v) for k, v in learner.target_critic.state_dict().items())


# --- learning on a bandit ---------------------------------------------------------------------------

BEST_ACTION = torch.tensor([0.5, -0.5, 0.3, 0.0, 0.2, -0.2, 0.6])


def bandit_reward(action: torch.Tensor) -> torch.Tensor:
    """r(a) = 1 - mean_i (a_i - a*_i)^2: the one-step episode's analytic Q(x, a); its maximum 1 at a*."""
    return 1.0 - ((action - BEST_ACTION) ** 2).mean(-1)


def bandit_batch(gen: torch.Generator, b: int = 64) -> dict:
    """One-step episodes: x_0, a_0 uniform, r_0 = r(a_0), discount 0 (terminal); step 1 is padding."""
    action = torch.rand(b, 2, 7, generator=gen) * 2 - 1
    return {
        "observation": {"proprio": torch.zeros(b, 2, 24), "privileged": torch.zeros(b, 2, 60)},
        "action": action,
        "reward": torch.stack((bandit_reward(action[:, 0]), torch.zeros(b)), dim=1),
        "discount": torch.zeros(b, 2),
        "mask": torch.tensor([[1.0, 0.0]]).expand(b, 2),
    }


@pytest.mark.parametrize("distributional,recurrent", [(True, False), (False, True)])
def test_bandit_critic_learns_analytic_q_and_actor_moves_to_best_action(distributional, recurrent):
    config = AgentConfig(
        recurrent=recurrent, distributional=distributional, n_step=1, sequence_length=2,
        v_min=-1.5, v_max=1.5, embed_dim=16, torso_dim=32, core_dim=32,
        actor_lr=1e-4, critic_lr=1e-3, target_update_period=10,
    )
    learner = D4PGLearner(config)
    gen = torch.Generator().manual_seed(0)
    probe = bandit_batch(gen, b=256)
    with torch.no_grad():
        start_error = ((learner.policy(probe["observation"])[:, 0] - BEST_ACTION) ** 2).mean()
    learner.run((bandit_batch(gen) for _ in range(300)), num_steps=300)
    with torch.no_grad():
        q = learner._q(learner.critic(probe["observation"], probe["action"]))[:, 0]
        q_error = (q - bandit_reward(probe["action"][:, 0])).abs().mean()
        end_error = ((learner.policy(probe["observation"])[:, 0] - BEST_ACTION) ** 2).mean()
    assert q_error < 0.15, q_error  # rewards span about [-0.5, 1]
    assert end_error < 0.5 * start_error, (start_error, end_error)


GOOD_ACTION = torch.tensor([0.6, -0.4, 0.3, 0.5, -0.2, 0.4, 0.6])


def two_behaviour_batch(gen: torch.Generator, b: int = 64) -> dict:
    """One-step episodes from one state: half the rows take GOOD_ACTION (reward 1), half its negation
    (reward 0), each with N(0, 0.05) noise; discount 0 (terminal); step 1 is padding."""
    good = torch.rand(b, generator=gen) < 0.5
    sign = torch.where(good, 1.0, -1.0)[:, None, None]
    action = (sign * GOOD_ACTION + 0.05 * torch.randn(b, 2, 7, generator=gen)).clamp(-1, 1)
    return {
        "observation": {"proprio": torch.zeros(b, 2, 24), "privileged": torch.zeros(b, 2, 60)},
        "action": action,
        "reward": torch.stack((good.float(), torch.zeros(b)), dim=1),
        "discount": torch.zeros(b, 2),
        "mask": torch.tensor([[1.0, 0.0]]).expand(b, 2),
    }


def near_bc_action(make_batch, **bc_flags) -> tuple[torch.Tensor, dict]:
    """A feed-forward learner with bc_alpha 0.01 (near-pure BC) and `bc_flags`, 300 steps on
    make_batch(gen) batches of one state: its action in that state, and the last step's metrics."""
    config = AgentConfig(recurrent=False, n_step=1, sequence_length=2, v_min=-1.5, v_max=1.5, embed_dim=16,
                         torso_dim=32, core_dim=32, actor_lr=1e-3, critic_lr=1e-3, target_update_period=10,
                         bc_alpha=0.01, **bc_flags)
    learner = D4PGLearner(config, seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        metrics = learner.step(make_batch(gen))
    with torch.no_grad():
        return learner.policy(two_behaviour_batch(gen, b=4)["observation"])[0, 0], metrics


@pytest.mark.parametrize("return_filter", [False, True])
def test_return_filter_clones_the_behaviour_that_paid_off(return_filter):
    """Near-pure BC on a 50/50 mixture clones its mean (about 0); with the return filter it clones the
    half whose return beat V'(x) (the rewarded action). bc_kept is the share of rows cloned."""
    action, metrics = near_bc_action(two_behaviour_batch, bc_return_filter=return_filter)
    if return_filter:
        assert (action - GOOD_ACTION).abs().max() < 0.15, action
        assert 0.3 < metrics["bc_kept"] < 0.7  # the rewarded half, about
    else:
        assert action.abs().max() < 0.15, action  # the mixture's mean
        assert "bc_kept" not in metrics
    with pytest.raises(ValueError, match="one of"):
        AgentConfig(bc_alpha=1.0, bc_q_filter=True, bc_return_filter=True)


def test_return_filter_judges_each_step_by_its_n_step_return_against_the_targets_value():
    """n = 2 on 5-step sequences without terminals: the share cloned is, by hand from the target networks,
    mean over t < 3 of 1[r_t + g r_{t+1} + g^2 V'(x_{t+2}) > V'(x_t)]; the last 2 steps are never judged."""
    config = tiny_config(bc_alpha=0.01, bc_return_filter=True, target_update_period=1000, discount=0.9)
    learner = D4PGLearner(config, seed=4)
    batch = random_batch(config, b=16, t=5, seed=5)
    obs = {k: torch.as_tensor(v) for k, v in batch["observation"].items()}
    with torch.no_grad():
        values = learner._q(learner.target_critic.eval()(obs, batch["action"],
                                                          eval_actions=learner.target_policy.eval()(obs)))  # (B, 5)
    r = batch["reward"]
    want = (r[:, :3] + 0.9 * r[:, 1:4] + 0.81 * values[:, 2:] > values[:, :3]).float().mean()
    shifted = (r[:, :3] + 0.9 * r[:, 1:4] + 0.81 * values[:, 1:4] > values[:, :3]).float().mean()
    assert want != shifted  # the check below tells the right bootstrap state from its neighbour
    assert learner.step(batch)["bc_kept"] == pytest.approx(float(want))
    with pytest.raises(ValueError, match="need bc_alpha > 0"):
        AgentConfig(bc_return_filter=True)


def task_and_other_batch(gen: torch.Generator, b: int = 64, task_rows: int = 16) -> dict:
    """One-step rows from one state, ordered as the sampler orders them: the first task_rows rows take
    GOOD_ACTION (the task's subset), the others its negation (rewards as two_behaviour_batch drew them,
    unrelated to the actions: the test is near-pure BC)."""
    batch = two_behaviour_batch(gen, b)
    sign = torch.where(torch.arange(b) < task_rows, 1.0, -1.0)[:, None, None]
    batch["action"] = (sign * GOOD_ACTION + 0.05 * torch.randn(b, 2, 7, generator=gen)).clamp(-1, 1)
    return {**batch, "task_rows": task_rows}


@pytest.mark.parametrize("task_rows_only", [False, True])
def test_bc_task_rows_clones_the_task_subset_only(task_rows_only):
    """Near-pure BC on batches whose task rows (a quarter) act GOOD_ACTION and the rest its negation: all
    rows clone the mixture's weighted mean (-GOOD_ACTION / 2); bc_task_rows clones GOOD_ACTION."""
    action, _ = near_bc_action(task_and_other_batch, bc_task_rows=task_rows_only)
    want = GOOD_ACTION if task_rows_only else -GOOD_ACTION / 2
    assert (action - want).abs().max() < 0.15, action


def test_bc_task_rows_averages_the_clone_term_over_the_task_rows():
    """With a negligible DPG term the first step's actor loss is, by hand, the mean over the unpadded
    task rows of mean_i (pi(x)_i - a_i)^2; a batch without task rows is a clear error."""
    config = tiny_config(bc_alpha=1e-9, bc_task_rows=True)
    learner = D4PGLearner(config, seed=1)
    batch = random_batch(config, b=6, t=5, seed=2)
    batch["mask"][1, 3:] = 0.0  # padding inside the task rows
    batch["task_rows"] = 2
    with torch.no_grad():
        sq = ((learner.policy(batch["observation"]) - batch["action"]) ** 2).mean(-1)  # (B, T)
    want = (sq[:2] * batch["mask"][:2]).sum() / batch["mask"][:2].sum()
    assert learner.step(batch)["actor_loss"] == pytest.approx(float(want), rel=1e-5)
    before = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    for task_rows in (None, 0, 7):
        bad = {**batch, "task_rows": task_rows}
        with pytest.raises(ValueError, match="task rows"):
            learner.step(bad)
    assert learner.steps == 1  # a refused batch updates nothing
    assert all(torch.equal(v, learner.critic.state_dict()[k]) for k, v in before.items())
    with pytest.raises(ValueError, match="needs bc_alpha > 0"):
        AgentConfig(bc_task_rows=True)


def chain_batch(gen: torch.Generator, b: int = 64) -> dict:
    """Two-step episodes: x_0 (reward 0, discount 1), then x_1 (reward r(a_1), terminal); step 2 is padding.

    x_0 and x_1 differ in proprio[0] (0 vs 1), so the critic must tell them apart.
    """
    action = torch.rand(b, 3, 7, generator=gen) * 2 - 1
    proprio = torch.zeros(b, 3, 24)
    proprio[:, 1, 0] = 1.0
    return {
        "observation": {"proprio": proprio, "privileged": torch.zeros(b, 3, 60)},
        "action": action,
        "reward": torch.stack((torch.zeros(b), bandit_reward(action[:, 1]), torch.zeros(b)), dim=1),
        "discount": torch.tensor([[1.0, 0.0, 0.0]]).expand(b, 3),
        "mask": torch.tensor([[1.0, 1.0, 0.0]]).expand(b, 3),
    }


def test_chain_critic_bootstraps_through_target_networks():
    # 1-step targets: Q(x_0, a_0) = 0 + gamma * Q'(x_1, pi'(x_1)) for any a_0, with gamma = 0.5; the value
    # of x_1 only reaches x_0 through the target networks, so a learner that ignored the bootstrap gives 0.
    config = AgentConfig(
        recurrent=False, distributional=True, n_step=1, sequence_length=3, discount=0.5,
        v_min=-1.5, v_max=1.5, embed_dim=16, torso_dim=32, core_dim=32,
        actor_lr=1e-4, critic_lr=1e-3, target_update_period=10,
    )
    learner = D4PGLearner(config)
    gen = torch.Generator().manual_seed(0)
    learner.run((chain_batch(gen) for _ in range(400)))
    probe = chain_batch(gen, b=256)
    with torch.no_grad():
        obs = probe["observation"]
        q0 = learner._q(learner.critic(obs, probe["action"]))[:, 0]  # (256,) at random a_0
        q1 = learner._q(learner.critic(obs, probe["action"], eval_actions=learner.policy(obs)))[:, 1].mean()
    assert q1 > 0.6, q1  # the actor found good actions at x_1 (r(0) = 0.85, max 1)
    assert q0.std() < 0.05, q0.std()  # a_0 does not matter
    assert abs(q0.mean() - 0.5 * q1) < 0.05, (q0.mean(), q1)


# --- checkpoints ------------------------------------------------------------------------------------


def _assert_same_learner(a: D4PGLearner, b: D4PGLearner) -> None:
    for name, module in a.modules().items():
        other = b.modules()[name].state_dict()
        for key, value in module.state_dict().items():
            assert torch.equal(value, other[key]), (name, key)
    for name, opt in a.optimizers().items():
        sa, sb = opt.state_dict()["state"], b.optimizers()[name].state_dict()["state"]
        assert sa.keys() == sb.keys()
        for index in sa:
            for key, value in sa[index].items():
                assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb[index][key])), (name, index, key)


def test_checkpoint_round_trip_resume_and_keep(tmp_path):
    config = tiny_config(target_update_period=2)
    learner = D4PGLearner(config)
    batch = random_batch(config)
    assert checkpoint.load_latest_checkpoint(tmp_path) is None
    for _ in range(3):
        learner.step(batch)
    checkpoint.save_checkpoint(tmp_path, learner, keep=2)
    learner.step(batch)
    learner.step(batch)
    checkpoint.save_checkpoint(tmp_path, learner, keep=2)

    resumed = checkpoint.load_latest_checkpoint(tmp_path)
    assert resumed.steps == 5 and resumed.config == config and resumed.run_id == learner.run_id
    assert resumed.lineage == [f"{learner.run_id}@3", f"{learner.run_id}@5"]
    _assert_same_learner(learner, resumed)
    # resuming is exact: the next update gives the same numbers
    assert resumed.step(batch) == learner.step(batch)

    checkpoint.save_checkpoint(tmp_path, learner, keep=2)  # step 6
    checkpoint.save_checkpoint(tmp_path, learner, keep=2)  # step 6 again: replaced, lineage unchanged
    assert [p.name for p in checkpoint.checkpoints(tmp_path)] == ["ckpt-0000000005", "ckpt-0000000006"]
    assert checkpoint.load_latest_checkpoint(tmp_path).lineage == [f"{learner.run_id}@{s}" for s in (3, 5, 6)]
    assert not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.pkl"))


_KILLED_SAVE = textwrap.dedent(
    """
    import sys, torch
    torch.set_num_threads(1)
    from learner import checkpoint as files
    from learner.d4pg import checkpoint
    learner = checkpoint.load_latest_checkpoint(sys.argv[1])
    learner.steps += 1

    def stuck_publish(tmp, final):
        print("publishing", flush=True)
        sys.stdin.readline()  # blocks until the parent kills us

    files._publish = stuck_publish
    checkpoint.save_checkpoint(sys.argv[1], learner)
    """
)


@pytest.mark.slow  # starts an OS process (about 2 s)
def test_sigkill_during_save_leaves_previous_checkpoint_loadable(tmp_path):
    config = tiny_config()
    learner = D4PGLearner(config)
    learner.step(random_batch(config))
    checkpoint.save_checkpoint(tmp_path, learner)
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILLED_SAVE, str(tmp_path)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 15.0)
        assert ready, "the child never reached the publish step"
        assert proc.stdout.readline().strip() == "publishing"
        proc.kill()  # SIGKILL with both files written to the temp directory, not yet renamed
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert list(tmp_path.glob(".tmp-ckpt-*")), "the killed save left no temp directory to clean"
    resumed = checkpoint.load_latest_checkpoint(tmp_path)
    assert resumed is not None and resumed.steps == 1 and resumed.lineage == [learner.policy_version]
    assert not list(tmp_path.glob(".tmp-ckpt-*"))


# --- weights on the wire ----------------------------------------------------------------------------


def test_policy_weights_round_trip_into_a_policy():
    config = tiny_config()
    learner = D4PGLearner(config)
    learner.step(random_batch(config))
    data = policy_to_safetensors(learner)
    tensors = load_policy_safetensors(data, policy_spec(config), max_bytes=len(data))
    actor_policy = Policy(config).eval()
    actor_policy.load_state_dict(tensors)
    obs = random_batch(config)["observation"]
    with torch.no_grad():
        torch.testing.assert_close(actor_policy(obs), learner.policy.eval()(obs))


def test_policy_weights_validation_rejects_bad_payloads():
    import safetensors.torch

    config = tiny_config()
    learner = D4PGLearner(config)
    spec = policy_spec(config)
    good = learner.policy_state_dict()
    limit = 1 << 24
    first = sorted(good)[0]

    def rejected(data, match, max_bytes=limit):
        with pytest.raises(WeightsError, match=match):
            load_policy_safetensors(data, spec, max_bytes)

    rejected(pickle.dumps(good), "not safetensors")
    rejected(pickle.dumps({"a": [1, 2, 3]}, protocol=2), "not safetensors")
    wrong_shape = policy_to_safetensors(D4PGLearner(tiny_config(core_dim=8)))
    rejected(wrong_shape, "shape")
    rejected(safetensors.torch.save({**good, first: good[first].double()}), "dtype")
    rejected(safetensors.torch.save({k: v for k, v in good.items() if k != first}), f"missing tensors \\['{first}'\\]")
    rejected(safetensors.torch.save({**good, "extra": torch.zeros(2)}), "unexpected tensors")
    data = policy_to_safetensors(learner)
    rejected(data, "exceeds the limit", max_bytes=len(data) - 1)
    rejected(data[: len(data) - 4], "byte range")
    rejected(b"abc", "too short")


# --- Acme's D4PG stabilisers (AgentConfig.dqda_clip, layer_norm_torso, policy_head_init_scale) ----------


def test_policy_head_init_scale_starts_near_zero_actions():
    config = tiny_config(recurrent=False, policy_head_init_scale=1e-3)
    policy = D4PGLearner(config, seed=0).policy
    assert policy.head.weight.abs().max() <= 1e-3 and (policy.head.bias == 0).all()
    assert policy.head.weight.abs().max() > 1e-4  # drawn from U(-s, s), not zero
    obs = random_batch(config)["observation"]
    with torch.no_grad():
        core = policy.core(policy.torso(policy.encoder(obs)))  # (B, T, core_dim), the head's input
        actions = policy(obs)
    # |tanh(W x)| <= |W x| <= s * sum_j |x_j|: within 1e-3 of 0 for these 16-wide core outputs
    assert (actions.abs() <= 1e-3 * core.abs().sum(-1, keepdim=True) + 1e-7).all()
    assert actions.abs().max() < 1e-3
    default = D4PGLearner(tiny_config(recurrent=False), seed=0).policy
    assert default.head.weight.abs().max() > 1e-2  # off by default: PyTorch's initialisation


def _policy_output_grads(learner: D4PGLearner) -> list[torch.Tensor]:
    """The gradients that reach the online policy's actions (B, T, A), in order; the last is the actor loss's."""
    grads: list[torch.Tensor] = []

    def record(module, inputs, output):
        if output.requires_grad:
            output.register_hook(lambda g: grads.append(g.detach().clone()))

    learner.policy.register_forward_hook(record)
    return grads


def test_dqda_clip_bounds_the_gradient_reaching_the_policy():
    batch = random_batch(tiny_config(), b=4, t=6)
    n_real = float(batch["mask"].sum())
    clip = 1e-4
    clipped = D4PGLearner(tiny_config(recurrent=False, dqda_clip=clip), seed=0)
    plain = D4PGLearner(tiny_config(recurrent=False), seed=0)
    grads_clipped, grads_plain = _policy_output_grads(clipped), _policy_output_grads(plain)
    m_clipped, m_plain = clipped.step(batch), plain.step(batch)
    # -mean Q's gradient at a_i is -dQ_i/da_i / n: clipped, at most clip / n in every element
    assert grads_clipped[-1].abs().max() <= clip / n_real * (1 + 1e-5)
    assert grads_plain[-1].abs().max() > 10 * clip / n_real  # without the clip the critic's slopes are steeper
    # the loss's value and every metric but the policy's gradient norm are those of the plain learner
    for key in m_plain:
        if key != "actor_grad_norm":
            assert m_clipped[key] == pytest.approx(m_plain[key], rel=1e-5, abs=1e-7), key
    assert m_clipped["actor_grad_norm"] < m_plain["actor_grad_norm"]


@pytest.mark.parametrize("recurrent", [False, True])
def test_dqda_clip_beyond_every_slope_changes_nothing(recurrent):
    batch = random_batch(tiny_config())
    wide = D4PGLearner(tiny_config(recurrent=recurrent, dqda_clip=1e6, bc_alpha=1.0), seed=0)
    plain = D4PGLearner(tiny_config(recurrent=recurrent, bc_alpha=1.0), seed=0)
    for _ in range(3):
        m_wide, m_plain = wide.step(batch), plain.step(batch)
        assert m_wide == pytest.approx(m_plain, rel=1e-5, abs=1e-7)
    for a, b in zip(wide.policy.parameters(), plain.policy.parameters()):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("recurrent", [False, True])
def test_layer_norm_torso_has_layer_norms_and_round_trips_a_checkpoint(tmp_path, recurrent):
    config = tiny_config(recurrent=recurrent, layer_norm_torso=True)
    learner = D4PGLearner(config, seed=0)
    for net in (learner.policy, learner.critic):
        assert [type(m) for m in net.torso] == [torch.nn.Linear, torch.nn.LayerNorm, torch.nn.Tanh]
    assert [type(m) for m in D4PGLearner(tiny_config(), seed=0).policy.torso] == [torch.nn.Linear, torch.nn.ReLU]
    batch = random_batch(config)
    learner.step(batch)
    assert not torch.equal(learner.policy.torso[1].weight, torch.ones(config.torso_dim))  # trained
    checkpoint.save_checkpoint(tmp_path, learner)
    resumed = checkpoint.load_latest_checkpoint(tmp_path)
    assert resumed.config == config
    _assert_same_learner(learner, resumed)
    assert resumed.step(batch) == learner.step(batch)


def test_an_agent_actor_loads_a_policy_built_with_the_stabilisers():
    from actors.policies.agent import AgentPolicy
    from wire.messages import PolicyWeights

    config = tiny_config(recurrent=True, dqda_clip=0.5, layer_norm_torso=True, policy_head_init_scale=1e-3)
    learner = D4PGLearner(config, seed=0)
    learner.step(random_batch(config))
    data = policy_to_safetensors(learner)
    agent = AgentPolicy.from_weights(PolicyWeights.from_bytes("stabilised", 1, 1, data))
    assert agent._net.config == config  # the config travels in the weights' metadata
    obs = random_batch(config, b=1, t=3)["observation"]
    agent.reset(0)
    got = torch.stack([torch.as_tensor(agent.act({k: v[0, t].numpy() for k, v in obs.items()})) for t in range(3)])
    with torch.no_grad():
        want = learner.policy.eval()(obs)[0]
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # a payload without the torso's layer norm does not pass as this config's policy
    plain = D4PGLearner(tiny_config(recurrent=True), seed=0)
    with pytest.raises(WeightsError):
        load_policy_safetensors(policy_to_safetensors(plain), policy_spec(config), max_bytes=len(data) * 2)


def test_the_benchmarks_bare_update_moves_the_online_networks_only():
    from learner.d4pg.bench import _bare_inputs, _bare_update, _thread_counts

    config = tiny_config(recurrent=False)
    nets = D4PGLearner(config, seed=0)
    before = {name: {k: v.clone() for k, v in net.state_dict().items()} for name, net in nets.modules().items()}
    obs, action, width = _bare_inputs(random_batch(config, b=2, t=5), config.n_step)
    assert width == 5 - config.n_step
    _bare_update(nets, obs, action, width)
    for name, net in nets.modules().items():
        changed = any(not torch.equal(before[name][k], v) for k, v in net.state_dict().items())
        assert changed == (name in ("policy", "critic")), name
    assert _thread_counts()[0] == 1 and _thread_counts() == list(range(1, len(_thread_counts()) + 1))


def test_the_benchmark_takes_more_threads_only_when_clearly_faster():
    from learner.d4pg.bench import _best_count

    assert _best_count({1: 10.0, 2: 12.0}) == 1  # a tie in a quiet moment is not worth the risk
    assert _best_count({1: 10.0, 2: 15.0}) == 2
    assert _best_count({1: 10.0, 2: 13.0, 3: 20.0, 4: 21.0}) == 3
    assert _best_count({2: 5.0}) == 2
