"""The in-process online loop on the real cage with a tiny budget: what goes into the buffers and when."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from learner.online.loop import OnlineLoop
from learner.online.config import method_config
from learner.online.cage import cage_task
from learner.online.r2 import max_bonus, relabel_mask

TINY = dict(hidden_dims=(16, 16), random_interactions=100, pretrain_updates=5, batch_size=16, replay_capacity=20_000)


def _episodes(buffer):
    ids = buffer.episode[: len(buffer)]
    for episode in np.unique(ids):
        yield np.flatnonzero(ids == episode)


def test_r2_loop_relabels_demos_and_successes_and_keeps_the_demo_share():
    loop = OnlineLoop(method_config("sac-r2", num_initial_demos=4, demo_fraction=0.5, **TINY), cage_task("reach"))
    summary = loop.run(total_updates=60)
    assert summary.updates == 60 and summary.history and summary.demo_episodes > 4  # more demos joined
    buf, b = loop.agent_buffer, max_bonus(100.0, 0.99, 10)
    assert buf.demo_transitions >= len(buf) - buf.demo_transitions  # demo_fraction 0.5: at least as many as the agent's
    seen_demo = seen_failure = False
    for idx in _episodes(buf):
        bonus, final_reward = buf.bonus[idx], buf.env_reward[idx[-1]]
        succeeded = buf.terminal[idx[-1]] and final_reward == 100.0
        if buf.is_demo[idx[0]]:
            seen_demo = True
            assert succeeded  # failed expert episodes are dropped, not stored as demonstrations
        if succeeded:
            mask = relabel_mask(len(idx), 10)
            assert np.all(bonus[~mask] == 0) and np.all(bonus[mask] > 0) and np.all(bonus[mask] <= b + 1e-4)
            if buf.is_demo[idx[0]] and idx[0] == 0:
                assert bonus[mask] == pytest.approx(b)  # the first demo: zeta = 0, the full bonus
        else:
            seen_failure = True
            assert np.all(bonus == 0)
    assert seen_demo and seen_failure
    assert [h.updates for h in summary.history] == sorted(h.updates for h in summary.history)


def test_records_carry_the_q_filter_pass_rate_sail_correction_and_over_estimation():
    loop = OnlineLoop(method_config("sac-stir2", num_initial_demos=3, **TINY), cage_task("reach"))
    seen = []
    original = loop.learner.q_values
    loop.learner.q_values = lambda f, a: seen.append((f.copy(), a.copy())) or original(f, a)
    summary = loop.run(total_updates=80)
    after = [h for h in summary.history if h.updates > 0]
    assert after and all(h.q_target is not None and h.sail_correction is not None for h in after)
    passes = [h.bc_filter_pass for h in after if h.bc_filter_pass is not None]
    assert passes and all(0.0 <= p <= 1.0 for p in passes)
    # every recorded episode's Q is the critic's on its own steps (T states, T actions), G_t its env rewards
    assert len(seen) == len(after)
    for (feats, actions), h in zip(seen, after):
        assert len(feats) == len(actions) == h.steps and h.q_episode is not None
        g = 100.0 * 0.99 ** np.arange(h.steps)[::-1] if h.success else np.zeros(h.steps)
        assert h.return_episode == pytest.approx(float(g.mean()), rel=1e-5)
        if not h.success:
            assert h.return_episode_relabelled == h.return_episode == 0.0
        else:  # R2's bonus on the last L non-final steps at most b each: more than the env's return, not more than b / step
            assert h.return_episode < h.return_episode_relabelled <= h.return_episode + max_bonus(100.0, 0.99, 10) * 100
    # without BC's filter there is no pass rate; without SAIL no correction
    demo = OnlineLoop(method_config("sac-demo", num_initial_demos=3, **TINY), cage_task("reach")).run(total_updates=30)
    assert all(h.bc_filter_pass is None and h.sail_correction is None for h in demo.history)
    assert any(h.q_episode is not None for h in demo.history)


def test_no_demonstrations_experiment_never_adds_any():
    loop = OnlineLoop(method_config("sac-r2", num_initial_demos=0, **TINY), cage_task("reach"))
    summary = loop.run(total_updates=30)
    assert summary.demo_episodes == 0 and loop.agent_buffer.demo_transitions == 0


def test_separate_demo_buffer_fixed_share_and_resets_to_demo_states():
    loop = OnlineLoop(method_config("ddpg-bc", num_initial_demos=3, demo_fraction=0.25, reset_to_demo_fraction=0.5,
                                    **TINY), cage_task("push_button"))
    loop.run(total_updates=20)
    assert loop.demo_buffer is not loop.agent_buffer and loop.agent_buffer.demo_transitions == 0
    assert loop.demo_starts and all(o["config"].task == "push_button" for o in loop.demo_starts)
    parts = loop.sample_batch()
    assert [len(s.indices) for _, s in parts] == [12, 4]             # round(16 * 0.25) from the demos
    assert not parts[0][1].is_demo.any() and parts[1][1].is_demo.all()


def test_report_reads_steps_to_90_and_curves():
    from learner.experiments.online import curve_on_grid, first_reaching, summarise

    hist = [{"episode": i, "updates": 100 * i, "env_steps": 10 * i, "success": i >= 2, "success_rate": r}
            for i, r in enumerate([0.0, 0.5, 0.9, 0.95])]
    assert first_reaching(hist, 0.9, min_episodes=1)["updates"] == 200
    assert first_reaching(hist, 0.9, min_episodes=4)["updates"] == 300   # too few episodes before
    assert first_reaching(hist, 0.99, min_episodes=1) is None
    assert curve_on_grid(hist, np.array([-1.0, 0.0, 150.0, 1000.0])).tolist()[1:] == [0.0, 0.5, 0.95]
    run = {"task": "reach", "method": "sac-r2", "seed": 0, "summary": {"history": hist, "updates": 400, "env_steps": 40,
           "wall_s": 1.0, "demo_episodes": 2, "updates_per_s": 400.0}}
    entry = summarise([run, {**run, "seed": 1}], min_episodes=1)["reach"]["sac-r2"]
    assert entry["seeds_reaching_90"] == 2 and entry["updates_to_90_mean"] == 200 and entry["final_success_rate_mean"] == 0.95


def test_report_merges_an_earlier_results_json(tmp_path):
    from learner.experiments.online import merge_results, plot_task, results_json, summarise

    def run(method, seed, rates):
        hist = [{"episode": i, "updates": 100 * i, "env_steps": 10 * i, "success": r > 0.5, "success_rate": r}
                for i, r in enumerate(rates)]
        return {"task": "reach", "method": method, "seed": seed, "summary": {"history": hist, "updates": 100 * len(rates),
                "env_steps": 10 * len(rates), "wall_s": 1.0, "demo_episodes": 2, "updates_per_s": 100.0}}

    new = summarise([run("sac-fd", 0, [0.0, 0.9]), run("sac-r2", 1, [0.0, 0.2])], min_episodes=1)
    assert new["reach"]["sac-fd"]["seeds"][0]["curve"] == [[0, 0.0], [100, 0.9]]
    earlier = summarise([run("sac-r2", 0, [0.0, 0.4]), run("sac-r2", 1, [0.0, 1.0])], min_episodes=1)
    for entry in earlier["reach"].values():   # an earlier results.json without curves (as docs/online_results.json)
        for s in entry["seeds"]:
            del s["curve"]
    skipped = merge_results(new, earlier)
    assert skipped == [("reach", "sac-r2", 1)]                       # the run in --out wins
    r2 = new["reach"]["sac-r2"]
    assert sorted(s["seed"] for s in r2["seeds"]) == [0, 1]
    assert r2["final_success_rate_mean"] == pytest.approx(0.3)        # (0.2 + 0.4) / 2, re-aggregated
    assert new["reach"]["sac-fd"]["seeds_reaching_90"] == 1
    text = results_json(new)
    assert json.loads(text) == new and '"curve": [[0,0.0],[100,0.9]]' in text
    missing = plot_task(tmp_path / "c.png", "reach", new["reach"])
    assert missing == [("sac-r2", 0)]
    with Image.open(tmp_path / "c.png") as png:  # 7 x 4 inches at 120 dpi
        assert png.format == "PNG" and png.size == (840, 480)
    assert plot_task(tmp_path / "none.png", "reach", {"sac-r2": earlier["reach"]["sac-r2"]})
    assert not (tmp_path / "none.png").exists()


def test_online_curves_figure_one_line_per_method_and_the_threshold():
    from learner.experiments.plots import online_curves_figure

    grid = np.linspace(0, 12000, 5)
    means = {"sac-fd": (np.array([0, 0.2, 0.5, 0.9, 1.0]), 3), "sac-r2-nodemo": (np.zeros(5), 1)}
    fig = online_curves_figure("reach", grid, means, threshold=0.9)
    (ax,) = fig.axes
    assert ax.get_xlabel() == "learner updates" and "rolling 100 episodes" in ax.get_ylabel()
    assert ax.get_title() == "reach: mean over seeds" and ax.get_xlim() == (0.0, 12000.0)
    assert len(ax.lines) == 3  # two methods and the 90% line
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "SAC-fD (3 seeds)", "SAC-R2, no demonstrations (1 seed)", "90% success"]
    assert [t for t in ax.get_xticks() if 0 <= t <= 12000] == [0, 5000, 10000]


def test_table_records_round_trip_and_the_table_is_made_from_them_alone(tmp_path):
    from learner.experiments.online import (generated_tables, markdown_table, per_run_table, records_json,
                                            results_from_records, summarise, table_records)

    def run(task, method, seed, rates):
        hist = [{"episode": i, "updates": 100 * i, "env_steps": 10 * i, "success": r > 0.5, "success_rate": r}
                for i, r in enumerate(rates)]
        return {"task": task, "method": method, "seed": seed, "summary": {"history": hist, "updates": 100 * len(rates),
                "env_steps": 10 * len(rates), "wall_s": 2.0, "demo_episodes": 3, "updates_per_s": 50.0}, "cpu_s": 1.5}

    results = summarise([run("reach", "sac-fd", 1, [0.0, 0.95]), run("reach", "sac-fd", 0, [0.0, 0.5]),
                         run("push_button", "sac-stir2", 0, [0.1, 0.2])], min_episodes=1)
    records = table_records(results)
    assert [(r["task"], r["method"], r["seed"]) for r in records] == [
        ("push_button", "sac-stir2", 0), ("reach", "sac-fd", 0), ("reach", "sac-fd", 1)]
    assert records[2]["final"] == 0.95 and records[2]["updates_to_90"] == 100 and records[1]["updates_to_90"] is None
    assert {"task", "method", "seed", "updates", "env_steps", "final", "best", "updates_to_90"} <= set(records[0])
    back = json.loads(records_json(records))
    assert back == records
    again = results_from_records(back)
    assert generated_tables(back) == markdown_table(results) + "\n\n" + per_run_table(results) + "\n"
    assert again["reach"]["sac-fd"]["final_success_rate_mean"] == pytest.approx(0.725)


def test_online_table_cli_prints_the_tables_and_refuses_what_is_not_records(tmp_path, capsys):
    from learner.experiments.online import generated_tables
    from deploy.cli import main as flywheel

    good = tmp_path / "t.json"
    records = [{"task": "reach", "method": "sac-fd", "seed": 0, "updates": 200, "env_steps": 20, "final": 0.9,
                "best": 0.9, "updates_to_90": 100, "episodes": 2, "successes": 1, "demo_episodes": 3, "wall_s": 2.0,
                "cpu_s": 1.0, "partial": False, "curve": [[0, 0.0], [100, 0.9]]}]
    good.write_text(json.dumps(records))
    assert flywheel(["online", "table", str(good)]) == 0
    assert capsys.readouterr().out == generated_tables(records)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"reach": {}}))
    assert flywheel(["online", "table", str(bad)]) != 0
    assert "expected a list of run records" in capsys.readouterr().err
    assert flywheel(["online", "table", str(tmp_path / "none.json")]) != 0


def test_time_limit_terminal_ends_every_agent_episode_in_a_terminal():
    def last_steps_terminal(**extra):
        loop = OnlineLoop(method_config("sac-demo", num_initial_demos=2, **TINY, **extra), cage_task("reach"))
        loop.run(total_updates=20)
        buf = loop.agent_buffer
        agent = [idx for idx in _episodes(buf) if not buf.is_demo[idx[0]]]
        assert agent
        return [bool(buf.terminal[idx[-1]]) for idx in agent], [bool(buf.terminal[idx[:-1]].any()) for idx in agent]

    ends, inner = last_steps_terminal(time_limit_terminal=True)
    assert all(ends) and not any(inner)
    ends, _ = last_steps_terminal()  # the default bootstraps at the time limit: random episodes of reach rarely end in success
    assert not all(ends)
