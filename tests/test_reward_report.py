"""`flywheel reward-metrics`: a stored reward model scored on the store's unsketched episodes by type, with
the steps-before-success Spearman worked by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deploy.cli import build_parser
from reward_service import report
from reward_service.metrics import metrics_from_predictions, steps_before_success
from reward_service.oracle import oracle_sketch
from reward_service.training import RewardExample, save_reward_model, train_reward_model
from reward_service.networks import RewardModelConfig
from storage_service.client import NesReader
from tests.inprocess import running_storage


def test_steps_before_success_count_up_to_the_first_success():
    assert steps_before_success(np.array([0, 0, 1, 1, 0])) == 3
    assert steps_before_success(np.zeros(4)) == 4


def test_spearman_before_success_ignores_the_plateau_after_it():
    progress = np.r_[np.linspace(0, 1, 10), np.ones(10)]
    success = np.r_[np.zeros(9), np.ones(11)]
    reward = np.r_[np.linspace(0, 1, 10), np.random.default_rng(0).uniform(0.5, 1.0, 10)]  # noise on the plateau
    m = metrics_from_predictions([reward], [progress], [success])
    assert m.spearman_before_success_mean == pytest.approx(1.0) and m.spearman_before_success_episodes == 1
    assert m.spearman_mean < 0.99  # the whole episode's ordering is spoilt by the plateau's noise


def test_a_stored_model_is_scored_on_the_unsketched_episodes_by_type(tmp_path, port, capsys):
    with running_storage(tmp_path / "nes", port, "report") as storage:
        storage.deliver("e0", 3, task="lift_green")
        storage.deliver("w0", 2, task="lift_green", policy="random_watcher")
        with NesReader(storage.config.data_dir) as nes:
            stored = list(nes.episodes("SELECT episode_id FROM episodes ORDER BY actor_id, start_time_ns"))
            examples = []
            for episode in stored[:2]:  # two of the expert's episodes are sketched: the rest is held out
                steps = episode.data().steps
                sketch = oracle_sketch(steps.progress, episode.row.episode_id, 0, steps.env_success)
                storage.metadata.add_sketch(episode.row.episode_id, "oracle-0", "lift_green", sketch)
                examples.append(RewardExample(episode.row.episode_id, steps.observations, sketch))
            model, _ = train_reward_model(examples, RewardModelConfig(variant="state", embed_dim=16, hidden=(32,)), 30)
            save_reward_model(model, tmp_path / "models" / "lift_green" / "v1")
            storage.metadata.add_reward_model("lift_green", 1, 2, {})
            result = report.held_out_report(nes, tmp_path / "models", "lift_green")
        args = build_parser().parse_args(["reward-metrics", "--data-dir", str(storage.config.data_dir), "--model-dir",
                                          str(tmp_path / "models"), "--task", "lift_green", "--json"])
        assert report.main(args) == 0
    assert result["version"] == 1 and set(result["by_type"]) == {"scripted", "random_watcher"}
    assert result["by_type"]["scripted"]["episodes"] == 1 and result["by_type"]["random_watcher"]["episodes"] == 2
    assert result["all"]["episodes"] == 3 and set(result["met"]["all"]) == set(report.TARGETS)
    assert 0.0 <= result["all"]["pair_accuracy_mean"] <= 1.0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["by_type"].keys() == result["by_type"].keys()


def test_no_model_is_one_line_and_exit_2(tmp_path, capsys):
    args = build_parser().parse_args(["reward-metrics", "--data-dir", str(tmp_path), "--task", "lift_green"])
    assert report.main(args) == 2
    assert "no reward model" in capsys.readouterr().err


def test_the_margins_experiment_trains_one_model_per_pair_and_scores_each_held_out(tmp_path, port, capsys):
    from reward_service import experiment_margins

    with running_storage(tmp_path / "nes", port, "margins") as storage:
        storage.deliver("e0", 3, task="lift_green")
        storage.deliver("w0", 1, task="lift_green", policy="random_watcher")
        with NesReader(storage.config.data_dir) as nes:
            for episode in list(nes.episodes("SELECT episode_id FROM episodes ORDER BY actor_id, start_time_ns"))[:2]:
                steps = episode.data().steps
                for annotator in (0, 1):
                    storage.metadata.add_sketch(episode.row.episode_id, f"oracle-{annotator}", "lift_green",
                                                oracle_sketch(steps.progress, episode.row.episode_id, annotator,
                                                              steps.env_success))
            assert len(experiment_margins.sketched_examples(nes, "lift_green", ("proprio", "privileged"))) == 4
        assert experiment_margins.main(["--data-dir", str(storage.config.data_dir), "--task", "lift_green",
                                        "--margins", "0.2:0.1,0.02:0.01", "--steps", "20",
                                        "--out", str(tmp_path / "margins")]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [(r["mu_s"], r["mu_r"], r["sketches"]) for r in result["reports"]] == [(0.2, 0.1, 4), (0.02, 0.01, 4)]
    for r in result["reports"]:  # the unsketched expert episode and the watcher's, by type
        assert {k: m["episodes"] for k, m in r["by_type"].items()} == {"scripted": 1, "random_watcher": 1}
    assert (tmp_path / "margins" / "mu_s0.02-mu_r0.01" / "lift_green" / "v1" / "weights.safetensors").exists()
    with pytest.raises(SystemExit):
        experiment_margins.main(["--data-dir", "x", "--task", "t", "--out", "o", "--margins", "0.2"])
