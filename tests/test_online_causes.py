"""The online cause study's driver (learner/experiments/online_causes.py): each variant's command line is the
config it names, a finished run is not run again, and a run's record is computed from its episodes."""

from __future__ import annotations

import json

import pytest

from learner.experiments import online_causes as causes
from learner.experiments.online import parse_args
from learner.online.main import method_config_from_args
from learner.online.r2 import max_bonus


@pytest.mark.parametrize("variant", sorted(causes.VARIANTS))
def test_each_variant_runs_the_config_it_names(variant, tmp_path):
    _, method, overrides = causes.VARIANTS[variant]
    cmd = causes.command(tmp_path, variant, 2, 12000, "push_button")
    args = parse_args(cmd[cmd.index("run"):])
    config = method_config_from_args(args)
    assert (args.task, args.method, args.seed, args.updates, args.out) == ("push_button", method, 2, 12000,
                                                                             str(tmp_path / variant))
    assert config.hidden_dims == (128, 128)
    for key, value in overrides.items():
        assert getattr(config, key) == value
    base = method_config_from_args(parse_args(["run", "--method", method, "--hidden", "128,128"]))
    assert {k for k in config.to_json_dict() if config.to_json_dict()[k] != base.to_json_dict().get(k)} == set(overrides) | {"seed"}


def test_sacr2_bonus_is_r_over_n_minus_1_and_above_the_bound_at_l10():
    assert causes.SACR2_BONUS == pytest.approx(100.0 / 4.7, abs=0.01)
    assert causes.SACR2_BONUS > max_bonus(100.0, 0.99, 10) and causes.SACR2_BONUS < max_bonus(100.0, 0.99, 3)


def _doc(history, seed=0, **config):
    base = {"r2": True, "r2_bonus": None, "success_reward": 100.0, "discount": 0.99, "r2_relabel_steps": 10}
    return {"task": "reach", "seed": seed, "partial": False, "config": {**base, **config}, "wall_s": 3.0, "cpu_s": 2.0,
            "compute": {"load_average": [1.0, 1.0, 1.0]},
            "summary": {"history": history, "updates": 5000, "env_steps": 900, "demo_transitions": 57, "demo_episodes": 10}}


def test_a_runs_record_from_its_episodes():
    hist = [{"episode": 0, "updates": 0, "steps": 50, "success": False, "success_rate": 0.0},  # pre-training: left out
            {"episode": 1, "updates": 3000, "steps": 6, "success": True, "success_rate": 0.01, "q_episode": 90.0,
             "return_episode": 97.0, "bc_filter_pass": 0.5, "sail_correction": -10.0, "q_target": 80.0},
            {"episode": 2, "updates": 3100, "steps": 50, "success": False, "success_rate": 0.01, "q_episode": 40.0,
             "return_episode": 0.0, "bc_filter_pass": 0.1, "sail_correction": -20.0, "q_target": 60.0}]
    r = causes.record("r2-L5", _doc(hist, r2_relabel_steps=5), min_episodes=1)
    assert (r["variant"], r["method"], r["overrides"], r["r2_window"]) == ("r2-L5", "sac-stir2", {"r2_relabel_steps": 5}, 5)
    assert r["r2_bonus"] == pytest.approx(max_bonus(100.0, 0.99, 5))
    assert r["over_estimation"] == pytest.approx(((90 - 97) + (40 - 0)) / 2) and r["q_failed_episodes"] == 40.0
    assert r["over_estimation_relabelled"] is None  # runs before the field: none
    assert r["bc_filter_pass"] == pytest.approx(0.3) and r["sail_correction"] == pytest.approx(-15.0)
    assert r["q_target"] == pytest.approx(70.0) and r["success_steps_last_100"] == 6 and r["demo_steps_mean"] == 5.7
    assert r["final"] == 0.01 and r["best"] == 0.01 and r["updates_to_90"] is None
    no_r2 = causes.record("sac-demo", _doc(hist, r2=False), min_episodes=1)
    assert no_r2["r2_window"] is None and no_r2["r2_bonus"] is None


def test_finished_runs_are_skipped_and_partial_ones_rerun(tmp_path):
    path = causes.run_file(tmp_path, "bc-sum", 1)
    path.parent.mkdir(parents=True)
    assert not causes.done(path)
    path.write_text(json.dumps({"partial": True}))
    assert not causes.done(path)
    path.write_text(json.dumps({"partial": False}))
    assert causes.done(path)
    path.write_text("{not json")
    assert not causes.done(path)
    with pytest.raises(SystemExit, match="unknown variant"):
        causes.main(["run", "--out", str(tmp_path), "--only", "nope"])


def _generated_block(doc: str, source: str) -> str:
    """The text between docs/ONLINE.md's marker naming `source` and the end marker after it."""
    start = doc.index(f"<!-- generated from {source}")
    body = doc[doc.index("-->", start) + 3:]
    return body[:body.index("<!-- end of generated table -->")].strip("\n")


def test_docs_tables_are_the_committed_records_tables():
    from pathlib import Path

    from learner.experiments.online import generated_tables

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "ONLINE.md").read_text()
    causes_records = json.loads((root / "docs" / "results" / "online_causes_reach.json").read_text())
    assert _generated_block(doc, "docs/results/online_causes_reach.json") == causes.table(causes_records)
    table_records = json.loads((root / "docs" / "results" / "table_5_1.json").read_text())
    assert _generated_block(doc, "docs/results/table_5_1.json") == generated_tables(table_records).strip("\n")
    assert {"task", "method", "seed", "updates", "env_steps", "final", "best", "updates_to_90"} <= set(table_records[0])
