"""learner/experiments/d4pg.py: ablation subsets on a real store of cage episodes, the eval policy, tables, curves, a smoke run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from learner.experiments import d4pg as experiment
from learner.experiments.d4pg import RunSettings, agent_config_for, sampler_config_for, subset_filters, summarise_runs
from learner.d4pg.learning import D4PGLearner
from learner.d4pg.config import AgentConfig

torch.set_num_threads(1)

TINY_AGENT = dict(embed_dim=8, torso_dim=16, core_dim=16, num_atoms=11)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """A real NES directory: cage episodes (state only) of two tasks and two policies, written as storage does."""
    from actors.cage import CageEnv
    from actors.policies import make_policy
    from actors.runner import run_episode
    from storage_service.metadata import EpisodeRow, open_metadata
    from storage_service.service import episode_path
    from wire.episode_file import write_episode_file
    from wire.messages import EpisodeEnd, EpisodeStart

    data_dir = tmp_path_factory.mktemp("nes")
    plan = [("lift_green", "expert"), ("lift_green", "random_watcher"), ("reach", "expert")]
    with open_metadata(None, data_dir) as metadata:
        for seed, (task, policy_name) in enumerate(plan):
            env = CageEnv(task=task, cameras=())
            try:
                msgs = list(run_episode(env, make_policy(policy_name, task, seed), actor_id="test", seed=seed))
            finally:
                env.close()
            start, end = msgs[0], msgs[-1]
            assert isinstance(start, EpisodeStart) and isinstance(end, EpisodeEnd)
            path = episode_path(data_dir / "episodes", start.episode_id)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_episode_file(path, start, msgs[1:-1], end)
            metadata.record_episode(EpisodeRow.from_messages(
                start, end, file_path=str(path.relative_to(data_dir)), file_bytes=path.stat().st_size,
                complete=True, stored_time_ns=1))
        types = dict(metadata.query("SELECT episode_id, task || '/' || episode_type FROM episodes").rows)
    return data_dir, types


@pytest.mark.parametrize("ablation, allowed_all, allowed_task", [
    ("full", {"lift_green/scripted", "lift_green/random_watcher", "reach/scripted"},
     {"lift_green/scripted", "lift_green/random_watcher"}),
    ({"all_filter": "complete AND episode_type = 'scripted'", "task_filter": "complete AND task = 'reach'"},
     {"lift_green/scripted", "reach/scripted"}, {"reach/scripted"}),  # SQL overrides of the subsets
    ("scalar_critic", {"lift_green/scripted", "lift_green/random_watcher", "reach/scripted"},
     {"lift_green/scripted", "lift_green/random_watcher"}),
    ("task_only", {"lift_green/scripted"}, {"lift_green/scripted"}),
    ("no_random_watcher", {"lift_green/scripted", "reach/scripted"}, {"lift_green/scripted"}),
])
def test_each_ablation_samples_exactly_its_subsets(store, ablation, allowed_all, allowed_task):
    from storage_service.metadata import open_metadata
    from storage_service.sampler import FixedRatioSampler

    data_dir, types = store
    overrides = ablation if isinstance(ablation, dict) else {"ablation": ablation}
    settings = RunSettings(**overrides, reward_source="env", batch_size=64, sequence_length=6, seed=1)
    with open_metadata(None, data_dir) as metadata:
        sampler = FixedRatioSampler(metadata, data_dir, sampler_config_for(settings))
        seen_all, seen_task = set(), set()
        for _ in range(4):
            batch = sampler.sample()
            seen_task |= {types[e] for e in batch.episode_ids[:batch.task_rows]}
            seen_all |= {types[e] for e in batch.episode_ids[batch.task_rows:]}
    assert batch.task_rows == 16  # 25% of 64
    assert seen_task == allowed_task
    assert seen_all == allowed_all  # every allowed kind drawn in 4 x 48 rows, and nothing else


def test_subset_filters_reject_unknown_ablation():
    with pytest.raises(ValueError):
        subset_filters("no_such", "lift_green")
    with pytest.raises(ValueError):
        RunSettings(ablation="no_such")


def test_agent_config_changes_only_the_critic_for_the_scalar_ablation():
    full = agent_config_for(RunSettings(ablation="full", n_step=3, v_max=50.0))
    scalar = agent_config_for(RunSettings(ablation="scalar_critic", n_step=3, v_max=50.0))
    assert full.distributional and not scalar.distributional
    assert {k: v for k, v in full.to_json_dict().items() if k != "distributional"} == \
        {k: v for k, v in scalar.to_json_dict().items() if k != "distributional"}
    assert (full.n_step, full.v_max, full.variant, full.recurrent) == (3, 50.0, "state", False)
    assert RunSettings(task="stack_green_on_red").rewards == "annotation:stack_green_on_red:latest"


def test_eval_policy_acts_like_the_learners_policy():
    learner = D4PGLearner(AgentConfig(recurrent=True, **TINY_AGENT), seed=3)
    agent = experiment.eval_policy(learner)
    rng = np.random.default_rng(0)
    obs = [{"proprio": rng.normal(size=24).astype(np.float32), "privileged": rng.normal(size=60).astype(np.float32)}
           for _ in range(3)]
    agent.reset(0)
    got = np.stack([agent.act(o) for o in obs])
    with torch.no_grad():
        want = learner.policy.eval()({k: torch.from_numpy(np.stack([o[k] for o in obs]))[None] for k in obs[0]})[0]
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)  # recurrent: each step carries the state on
    agent.reset(2)
    first = agent.act(obs[0])
    np.testing.assert_allclose(first, got[0], atol=1e-5)  # reset gave a zero state again


def _run(task, ablation, seed, normal, hard, unseen, steps=100, train_s=60.0):
    return {"settings": {"task": task, "ablation": ablation, "seed": seed, "steps": steps},
            "final": {"normal": {"success": normal}, "hard": {"success": hard}, "unseen": {"success": unseen}},
            "timings_s": {"train": train_s}}


def test_summarise_runs_averages_seeds_in_table_order():
    runs = [_run("lift_green", "scalar_critic", 0, 0.3, 0.2, 0.1),
            _run("lift_green", "full", 1, 0.7, 0.5, 0.2, train_s=120.0),
            _run("lift_green", "full", 0, 0.9, 0.6, 0.4, train_s=60.0),  # gets peak progress below
            _run("lift_green", "task_only", 0, 0.0, 0.0, 0.1)]
    runs[2]["final"]["normal"]["peak_progress"] = [0.2, 0.4, 0.9]
    rows = summarise_runs(runs)
    assert [r["ablation"] for r in rows] == ["full", "task_only", "scalar_critic"]
    full = rows[0]
    assert full["seeds"] == [0, 1]
    assert full["normal"] == pytest.approx(0.8) and full["hard"] == pytest.approx(0.55)
    assert full["unseen"] == pytest.approx(0.3)
    assert full["normal_each"] == [0.9, 0.7]  # by seed
    assert full["train_s"] == pytest.approx(90.0)
    table = experiment.table_markdown(rows)
    assert ("| lift_green | full | 80% (90%, 70%) | 55% (60%, 50%) | 30% (40%, 20%) | 0.50 / - / - | 0, 1 | 100 "
            "| 1.5 min |") in table  # peak progress: episodes 0.2, 0.4 and 0.9 of seed 0's normal set
    assert "| lift_green | scalar_critic | 30% | 20% | 10% | - / - / - | 0 | 100 | 1.0 min |" in table


def test_mean_metrics():
    assert experiment.mean_metrics([]) == {}
    assert experiment.mean_metrics([{"q_mean": 1.0, "steps": 1.0}, {"q_mean": 3.0, "steps": 2.0}]) == {"q_mean": 2.0}


def test_d4pg_curves_figure_labels_its_axes_and_draws_each_runs_series():
    from learner.experiments.plots import d4pg_curves_figure

    curve = [{"step": 0, "normal": 0.0},  # the untrained point: no learner metrics, so no Q
             {"step": 50, "normal": 0.4, "q_mean": 30.0, "q_policy_mean": 20.0},
             {"step": 100, "normal": 1.0, "q_mean": 100.0, "q_policy_mean": 50.0}]
    fig = d4pg_curves_figure([curve, curve[:2], []], ["full s0", "task_only s0", "empty"], max_step=100,
                             v_max=100.0, title="D4PG offline, lift_green")
    success, q = fig.axes
    assert success.get_xlabel() == "learner updates" and "success rate" in success.get_ylabel()
    assert q.get_xlabel() == "learner updates" and "Q" in q.get_ylabel() and q.get_ylim() == (0.0, 100.0)
    assert fig.get_suptitle() == "D4PG offline, lift_green"
    # two runs with points, then the 0.8 and 0.5 reference lines; Q: data and policy of each run
    assert len(success.lines) == 4 and [line.get_ydata()[0] for line in success.lines[2:]] == [0.8, 0.5]
    assert len(q.lines) == 4
    assert [t.get_text() for t in success.get_legend().get_texts()] == ["full s0", "task_only s0"]
    np.testing.assert_array_equal(success.lines[0].get_xdata(), [0, 50, 100])
    np.testing.assert_array_equal(q.lines[0].get_xdata(), [50, 100])  # Q from the first trained point on
    np.testing.assert_array_equal(q.lines[1].get_ydata(), [20.0, 50.0])
    assert success.get_xlim() == (0.0, 100.0)


def test_train_smoke_writes_metrics_curve_and_checkpoint(store, tmp_path):
    data_dir, _ = store
    settings = RunSettings(ablation="full", reward_source="env", steps=2, batch_size=4, sequence_length=4, n_step=2,
                           seed=0)
    summary = experiment.train(settings, data_dir, tmp_path / "run", eval_every=1, eval_conditions=1)
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["final"].keys() == {"normal", "hard", "unseen"}
    assert all(v["episodes"] == 1 for v in saved["final"].values())
    assert [p["step"] for p in saved["curve"]] == [0, 1, 2]
    assert {"critic_loss", "q_mean", "q_policy_mean"} <= set(saved["curve"][1])
    assert saved["settings"]["ablation"] == "full" and summary["sampler_config"]["all_filter"] == "complete"
    assert saved["store"]["sampler_stats"]["batches"] == 2
    with Image.open(tmp_path / "run" / "curve.png") as png:  # 11 x 4 inches at 120 dpi
        assert png.format == "PNG" and png.size == (1320, 480)
    assert (tmp_path / "run" / "checkpoint").is_dir()
    assert experiment.main(["table", str(tmp_path / "run")]) == 0
    # the policy file runs where any policy runs, and names its config (the BC weight included)
    from actors.policies.agent import AgentPolicy

    agent = AgentPolicy.from_file(str(tmp_path / "run" / "policy.safetensors"))
    assert agent.version == 2 and agent.settings()["config"]["bc_alpha"] == 0.0
    assert agent.settings()["config"]["torso_dim"] == settings.torso_dim


def test_held_actions_are_zero_in_training_and_on_actors():
    config = AgentConfig(recurrent=False, held_actions=(3, 4), **TINY_AGENT)
    assert AgentConfig.from_json_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    learner = D4PGLearner(config, seed=0)
    gen = torch.Generator().manual_seed(0)
    obs = {"proprio": torch.randn(2, 3, 24, generator=gen) * 5, "privileged": torch.randn(2, 3, 60, generator=gen) * 5}
    actions = learner.policy(obs)
    assert (actions[..., [3, 4]] == 0).all() and (actions[..., [0, 1, 2, 5, 6]] != 0).all()
    agent = experiment.eval_policy(learner)  # safetensors bytes -> checks -> Policy, as an agent actor loads it
    agent.reset(0)
    a = agent.act({k: v[0, 0].numpy() for k, v in obs.items()})
    assert a[3] == 0 and a[4] == 0
    np.testing.assert_allclose(a, actions[0, 0].detach().numpy(), atol=1e-5)
    assert "keep" not in learner.policy_state_dict()  # the mask follows from the config, not the weights
    for bad in ((7,), (-1,), (3, 3), (True,)):
        with pytest.raises(ValueError):
            AgentConfig(held_actions=bad)


def test_exploration_noise_is_gaussian_seeded_per_episode_and_spares_held_actions():
    learner = D4PGLearner(AgentConfig(recurrent=False, held_actions=(3, 4), **TINY_AGENT), seed=0)
    plain, noisy = experiment.eval_policy(learner), experiment.eval_policy(learner, exploration_noise=0.3)
    rng = np.random.default_rng(1)
    obs = [{"proprio": rng.normal(size=24).astype(np.float32), "privileged": rng.normal(size=60).astype(np.float32)}
           for _ in range(400)]

    def episode(agent, seed):
        agent.reset(seed)
        return np.stack([agent.act(o) for o in obs])

    base, a, b = episode(plain, 5), episode(noisy, 5), episode(noisy, 6)
    np.testing.assert_array_equal(a, episode(noisy, 5))  # the episode's seed fixes its noise
    assert not np.array_equal(a, b)
    assert (a[:, [3, 4]] == 0).all()  # held actions stay held
    assert a.min() >= -1 and a.max() <= 1
    inside = np.abs(base[:, [0, 1, 2, 5, 6]]) < 0.3  # the clip needs > 2.3 sigma of noise here: about 1% of steps
    noise = (a - base)[:, [0, 1, 2, 5, 6]][inside]
    assert noise.size > 500 and abs(noise.mean()) < 0.05 and abs(noise.std() - 0.3) < 0.03
    np.testing.assert_array_equal(episode(experiment.eval_policy(learner, exploration_noise=0.0), 5), base)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError):
            experiment.eval_policy(learner, exploration_noise=bad)


def test_input_statistics_by_hand():
    obs = {"proprio": np.zeros((1, 3, 24), np.float32), "privileged": np.zeros((1, 3, 60), np.float32)}
    obs["proprio"][0, :, 0] = [1.0, 3.0, 100.0]  # the third step is padding: ignored
    obs["privileged"][0, :, 5] = [2.0, 2.0, 2.0]  # constant: std 1
    mean, std = experiment.input_statistics([{"observation": obs, "mask": np.array([[1.0, 1.0, 0.0]])}])
    assert mean.shape == std.shape == (84,)
    assert mean[0] == 2.0 and std[0] == 1.0  # values 1, 3: mean 2, std 1
    assert mean[24 + 5] == 2.0 and std[24 + 5] == 1.0 and std[1] == 1.0


def test_relative_input_statistics_and_action_gaps():
    obs = {"proprio": np.zeros((1, 3, 24), np.float32), "privileged": np.zeros((1, 3, 60), np.float32)}
    obs["proprio"][0, :, 0] = [1.0, 3.0, 100.0]  # pinch x; the third step is padding
    obs["privileged"][0, :, 13] = [2.0, 2.0, 2.0]  # green x
    batch = {"observation": obs, "mask": np.array([[1.0, 1.0, 0.0]]), "action": np.zeros((1, 3, 7), np.float32)}
    mean, std = experiment.input_statistics([batch], "relative")
    assert mean.shape == (87,)
    assert mean[18 + 60 + 3] == 0.0 and std[18 + 60 + 3] == 1.0  # green - pinch: 1, -1 -> mean 0, std 1
    learner = D4PGLearner(AgentConfig(recurrent=False, state_inputs="relative", **TINY_AGENT), seed=0)
    gaps = experiment.action_gaps(learner, [batch], uniform=3)
    assert gaps["steps"] == 2 and set(gaps) >= {"q_data", "gap_uniform", "gap_policy", "gap_policy_positive"}
    assert 0.0 <= gaps["gap_uniform_positive"] <= 1.0


def test_input_normalisation_reaches_actors():
    config = AgentConfig(recurrent=False, normalise_inputs=True, **TINY_AGENT)
    learner = D4PGLearner(config, seed=0)
    gen = torch.Generator().manual_seed(1)
    mean, std = torch.randn(84, generator=gen), torch.rand(84, generator=gen) + 0.5
    obs = {"proprio": torch.randn(1, 1, 24, generator=gen), "privileged": torch.randn(1, 1, 60, generator=gen)}
    before = learner.policy(obs)
    learner.set_input_normalisation(mean, std)
    after = learner.policy(obs)
    assert not torch.allclose(before, after)
    # the same network fed standardised inputs with identity statistics gives the same action
    learner.set_input_normalisation(torch.zeros(84), torch.ones(84))
    standard = {"proprio": (obs["proprio"] - mean[:24]) / std[:24], "privileged": (obs["privileged"] - mean[24:]) / std[24:]}
    torch.testing.assert_close(learner.policy(standard), after)
    learner.set_input_normalisation(mean, std)
    agent = experiment.eval_policy(learner)  # the statistics travel in the weights
    agent.reset(0)
    np.testing.assert_allclose(agent.act({k: v[0, 0].numpy() for k, v in obs.items()}), after[0, 0].detach().numpy(),
                               atol=1e-5)
    with pytest.raises(ValueError):
        D4PGLearner(AgentConfig(recurrent=False, **TINY_AGENT)).set_input_normalisation(mean, std)


def test_learner_command_line_reaches_the_offline_switches():
    from deploy.cli import build_parser
    from learner.d4pg.main import agent_config

    args = build_parser().parse_args(["learner", "--state-inputs", "relative", "--bc-alpha", "2.5", "--bc-q-filter",
                                      "--cql-alpha", "5"])
    config = agent_config(args)
    assert (config.state_inputs, config.bc_alpha, config.bc_q_filter, config.cql_alpha) == ("relative", 2.5, True, 5.0)
    defaults = agent_config(build_parser().parse_args(["learner"]))
    assert (defaults.state_inputs, defaults.bc_alpha, defaults.bc_q_filter, defaults.cql_alpha) == ("raw", 0.0, False, 0.0)
    with pytest.raises(ValueError, match="cql_alpha"):
        agent_config(build_parser().parse_args(["learner", "--cql-alpha", "-1"]))


def test_learner_command_line_reaches_the_stabilisers_and_refuses_bad_values(capsys):
    from deploy.cli import build_parser
    from learner.d4pg.main import agent_config, main

    args = build_parser().parse_args(["learner", "--dqda-clip", "1", "--layer-norm-torso",
                                      "--policy-head-init-scale", "1e-3"])
    config = agent_config(args)
    assert (config.dqda_clip, config.layer_norm_torso, config.policy_head_init_scale) == (1.0, True, 1e-3)
    defaults = agent_config(build_parser().parse_args(["learner"]))
    assert (defaults.dqda_clip, defaults.layer_norm_torso, defaults.policy_head_init_scale) == (0.0, False, 0.0)
    for flag, value in (("--dqda-clip", "-1"), ("--dqda-clip", "nan"), ("--policy-head-init-scale", "-0.1"),
                        ("--policy-head-init-scale", "inf")):
        assert main(build_parser().parse_args(["learner", flag, value])) == 2  # before any bus or store
        err = capsys.readouterr().err
        assert err.startswith("flywheel learner: bad settings: ") and err.count("\n") == 1, err
        assert flag[2:].replace("-", "_") in err


def test_experiment_flags_reach_the_stabilisers():
    args = experiment.parse_args(["train", "--data-dir", "d", "--out", "o", "--dqda-clip", "0.5", "--layer-norm-torso",
                                  "--policy-head-init-scale", "1e-3"])
    settings = RunSettings(**{f: getattr(args, f) for f in ("dqda_clip", "layer_norm_torso", "policy_head_init_scale")})
    config = agent_config_for(settings)
    assert (config.dqda_clip, config.layer_norm_torso, config.policy_head_init_scale) == (0.5, True, 1e-3)
    plain = agent_config_for(RunSettings())
    assert (plain.dqda_clip, plain.layer_norm_torso, plain.policy_head_init_scale) == (0.0, False, 0.0)
