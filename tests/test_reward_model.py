"""Reward networks, the by-episode split, safetensors round trips, metrics, and a tiny end-to-end training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from reward_service.metrics import average_ranks, evaluate, pair_accuracy, precision_recall, spearman
from reward_service.networks import RewardModelConfig, build_reward_model, predict_rewards
from learner.encoders import SpatialSoftmax
from reward_service.oracle import oracle_sketch
from reward_service.training import (
    RewardExample,
    TrainConfig,
    as_example,
    load_reward_model,
    reward_model_from_bytes,
    reward_model_to_bytes,
    save_reward_model,
    split_by_episode,
    train_reward_model,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


TINY_STATE = RewardModelConfig(variant="state", embed_dim=32, hidden=(64, 64))
TINY_PIXEL = RewardModelConfig(variant="pixel", cameras=("front_left", "wrist"), embed_dim=16, hidden=(32,),
                               resnet_channels=(4, 8), keypoints=8)


def state_obs(b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"proprio": torch.randn(b, 24, generator=g), "privileged": torch.randn(b, 60, generator=g)}


def pixel_obs(b: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    # small images: the encoder is resolution-agnostic (the cage's are 80x128 and 96x128)
    return {"front_left": torch.randint(0, 256, (b, 20, 32, 3), generator=g, dtype=torch.uint8),
            "wrist": torch.randint(0, 256, (b, 24, 32, 3), generator=g, dtype=torch.uint8),
            "proprio": torch.randn(b, 24, generator=g)}


# --- config and networks -------------------------------------------------------------------


def test_config_validates_and_round_trips_json():
    with pytest.raises(ValueError):
        RewardModelConfig(variant="video")
    with pytest.raises(ValueError):
        RewardModelConfig(variant="pixel", cameras=("front_left", "ceiling"))
    with pytest.raises(ValueError):
        RewardModelConfig(variant="pixel", cameras=())
    with pytest.raises(ValueError):
        RewardModelConfig(hidden=(0,))
    for config in (TINY_STATE, TINY_PIXEL, RewardModelConfig()):
        assert RewardModelConfig.from_json_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    assert TINY_STATE.input_keys == ("proprio", "privileged")
    assert TINY_PIXEL.input_keys == ("front_left", "wrist", "proprio")
    assert RewardModelConfig(variant="pixel").keypoints == 64 and RewardModelConfig().logit_noise == 0.1


@pytest.mark.parametrize("config, make_obs", [(TINY_STATE, state_obs), (TINY_PIXEL, pixel_obs)])
def test_forward_shape_and_range(config, make_obs):
    model = build_reward_model(config)
    for mode in (model.train, model.eval):
        mode()
        r = model(make_obs(5))
        assert r.shape == (5,) and r.dtype == torch.float32
        assert ((r > 0) & (r < 1)).all()


def test_full_size_pixel_network_on_cage_images():
    config = RewardModelConfig(variant="pixel", cameras=("front_left", "back_left", "wrist"))
    model = build_reward_model(config).eval()
    obs = {"front_left": torch.zeros(2, 80, 128, 3, dtype=torch.uint8),
           "back_left": torch.zeros(2, 80, 128, 3, dtype=torch.uint8),
           "wrist": torch.zeros(2, 96, 128, 3, dtype=torch.uint8), "proprio": torch.zeros(2, 24)}
    assert model(obs).shape == (2,)
    assert model.encoders["wrist"].keypoint_logits.out_channels == 64
    # proprio: linear -> layer norm -> tanh
    assert [type(m).__name__ for m in model.embed] == ["Linear", "LayerNorm", "Tanh"]


def test_feature_selection_reads_only_the_chosen_entries():
    config = RewardModelConfig(variant="state", proprio_features=(0, 1), privileged_features=(5,), hidden=(8,))
    assert config.vector_dim == 3
    model = build_reward_model(config).eval()
    obs = state_obs(4)
    before = model(obs)
    obs["proprio"][:, 2:] += 100.0  # entries the model does not read
    obs["privileged"][:, :5] -= 100.0
    assert torch.equal(model(obs), before)
    obs["privileged"][:, 5] += 1.0
    assert not torch.equal(model(obs), before)
    with pytest.raises(ValueError):
        RewardModelConfig(proprio_features=(24,))
    with pytest.raises(ValueError):
        RewardModelConfig(privileged_features=(3, 3))


def test_spatial_softmax_finds_the_peak_and_adds_noise_only_in_training():
    logits = torch.zeros(1, 2, 5, 9)
    logits[0, 0, 0, 8] = 50.0  # channel 0 peaks at the top right: x = +1, y = -1
    logits[0, 1, 2, 4] = 50.0  # channel 1 at the centre: x = y = 0
    layer = SpatialSoftmax(noise=0.1).eval()
    out = layer(logits)
    assert out.shape == (1, 4)
    np.testing.assert_allclose(out.numpy(), [[1.0, -1.0, 0.0, 0.0]], atol=1e-6)
    flat = torch.randn(3, 4, 6, 7)
    np.testing.assert_array_equal(layer(flat).numpy(), layer(flat).numpy())  # eval: deterministic
    layer.train()
    a, b = layer(flat), layer(flat)
    assert not torch.equal(a, b)  # train: fresh U[-0.1, 0.1] noise on every call
    # the noise is bounded: shifting logits by at most 0.1 moves keypoints only a little
    assert (a - layer.eval()(flat)).abs().max() < 0.2


def test_pixel_model_noise_only_in_train_mode():
    model = build_reward_model(TINY_PIXEL)
    obs = pixel_obs(4)
    model.eval()
    assert torch.equal(model(obs), model(obs))
    model.train()
    assert not torch.equal(model(obs), model(obs))
    quiet = build_reward_model(RewardModelConfig(**{**TINY_PIXEL.to_json_dict(), "logit_noise": 0.0})).train()
    assert torch.equal(quiet(obs), quiet(obs))


# --- data, split, weights --------------------------------------------------------------------


def synthetic_episode(i: int, t: int = 40) -> dict:
    """Progress rises fast after a random onset; privileged[:, 0:2] encode it, the rest are distractors."""
    rng = np.random.default_rng(1000 + i)
    onset, peak = rng.uniform(0.1, 0.6), rng.uniform(0.6, 1.3)
    x = np.linspace(0, 1, t)
    # a slow rise before the onset keeps progress free of ties; about half the episodes succeed
    progress = np.clip(0.1 * x + peak * np.maximum(x - onset, 0) / (1 - onset), 0, 1).astype(np.float32)
    success = progress >= 0.95
    # a few noisy distractors; the other slots are zero, like the cage's absent-object slots
    privileged = np.zeros((t, 60), np.float32)
    privileged[:, 0] = progress + 0.005 * rng.standard_normal(t)
    privileged[:, 1] = np.sin(3 * progress)
    privileged[:, 2:8] = rng.standard_normal((t, 6))
    proprio = np.zeros((t, 24), np.float32)
    proprio[:, :4] = rng.standard_normal((t, 4))
    obs = {"proprio": proprio, "privileged": privileged}
    return {"id": f"{i:032x}", "observations": obs, "progress": progress, "env_success": success.astype(np.uint8)}


def sketched(episodes, annotators=("oracle-0", "oracle-1")) -> list[RewardExample]:
    return [RewardExample(ep["id"], ep["observations"],
                          oracle_sketch(ep["progress"], ep["id"], a, ep["env_success"]), a)
            for ep in episodes for a in annotators]


def test_split_is_by_episode_and_deterministic():
    ids = [f"{i:032x}" for i in range(20)]
    train, val = split_by_episode(ids * 3, 0.1, seed=5)  # three sketches per episode
    assert len(val) == 2 and len(train) == 18 and not set(train) & set(val)
    assert set(train) | set(val) == set(ids)
    assert (train, val) == split_by_episode(list(reversed(ids)), 0.1, seed=5)  # order of input is irrelevant
    assert val != split_by_episode(ids, 0.1, seed=6)[1]
    assert split_by_episode(ids[:3], 0.1)[1] != []  # at least one validation episode
    # the trainer keeps every sketch of a validation episode out of training
    examples = sketched([synthetic_episode(i, 10) for i in range(10)], ("a", "b", "c"))
    _, report = train_reward_model(examples, TINY_STATE, steps=2, seed=3, train_config=TrainConfig(eval_every=1))
    assert report.val_examples == 3 * len(report.val_episode_ids) and len(report.val_episode_ids) == 1
    assert not set(report.train_episode_ids) & set(report.val_episode_ids)


def test_as_example_groups_bare_arrays_by_content():
    ep = synthetic_episode(0, 10)
    a = as_example((ep["observations"], np.full(10, 0.5, np.float32)))
    b = as_example((dict(ep["observations"]), np.full(10, 0.2, np.float32)))
    assert a.episode_id == b.episode_id
    with pytest.raises(ValueError):
        as_example((ep["observations"], np.full(9, 0.5, np.float32)))  # length mismatch


@pytest.mark.parametrize("config, make_obs", [(TINY_STATE, state_obs), (TINY_PIXEL, pixel_obs)])
def test_save_load_round_trip(tmp_path, config, make_obs):
    model = build_reward_model(config)
    model.normalize.mean.fill_(0.3)  # buffers travel with the weights
    obs = make_obs(3)
    expected = model.eval()(obs)
    save_reward_model(model, tmp_path / "m")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["config.json", "weights.safetensors"]
    loaded = load_reward_model(tmp_path / "m")
    assert loaded.config == config and not loaded.training
    assert torch.equal(loaded(obs), expected)
    data = (tmp_path / "m" / "weights.safetensors").read_bytes()
    assert not data.startswith(b"\x80")  # not a pickle
    with pytest.raises(ValueError):
        reward_model_from_bytes(data, RewardModelConfig(variant="state", hidden=(8,)))  # config mismatch
    with pytest.raises(ValueError):
        reward_model_from_bytes(b"\x00" * 16)


def test_weights_with_wrong_shapes_are_refused():
    small = reward_model_to_bytes(build_reward_model(RewardModelConfig(variant="state", hidden=(8,))))
    # splice a different config into the header: same names, other shapes
    n = int.from_bytes(small[:8], "little")
    header = json.loads(small[8 : 8 + n])
    header["__metadata__"]["config"] = json.dumps(RewardModelConfig(variant="state", hidden=(9,)).to_json_dict())
    new_header = json.dumps(header).encode()
    forged = len(new_header).to_bytes(8, "little") + new_header + small[8 + n :]
    with pytest.raises(ValueError, match="stored"):
        reward_model_from_bytes(forged)


# --- metrics ---------------------------------------------------------------------------------


def test_spearman_and_precision_recall_by_hand():
    # ranks of b = [10, 20, 40, 30] are [1, 2, 4, 3]; d = [0, 0, -1, 1];
    # rho = 1 - 6 * sum(d^2) / (n (n^2 - 1)) = 1 - 6 * 2 / (4 * 15) = 0.8
    assert spearman(np.array([1, 2, 3, 4]), np.array([10, 20, 40, 30])) == pytest.approx(0.8)
    np.testing.assert_array_equal(average_ranks(np.array([5, 1, 5, 3])), [3.5, 1, 3.5, 2])  # tie shares (3+4)/2
    # with ties: a ranks [1, 2.5, 2.5, 4], b ranks [1, 2, 3, 4]; centred a (-1.5, 0, 0, 1.5), b (-1.5, -.5, .5, 1.5)
    # cov = 2.25 + 0 + 0 + 2.25 = 4.5; |a| = sqrt(4.5), |b| = sqrt(5); rho = 4.5 / sqrt(22.5) = 0.9487
    assert spearman(np.array([1, 2, 2, 3]), np.array([1, 2, 3, 4])) == pytest.approx(4.5 / np.sqrt(22.5))
    assert np.isnan(spearman(np.ones(4), np.arange(4)))
    # predicted [1, 1, 0, 1, 0], actual [1, 0, 0, 1, 1]: tp = 2; precision 2/3, recall 2/3
    p, r = precision_recall(np.array([1, 1, 0, 1, 0]), np.array([1, 0, 0, 1, 1]))
    assert (p, r) == (pytest.approx(2 / 3), pytest.approx(2 / 3))
    assert np.isnan(precision_recall(np.zeros(3), np.ones(3))[0])
    # pair accuracy, progress [0, 0.5, 0.3], gap 0.1: clear pairs (t -> q) are 0->1, 0->2, 2->1
    progress = np.array([0.0, 0.5, 0.3])
    assert pair_accuracy(np.array([0.1, 0.3, 0.2]), progress) == 1.0  # all three ordered
    assert pair_accuracy(np.array([0.1, 0.2, 0.3]), progress) == pytest.approx(2 / 3)  # 2->1 reversed
    assert pair_accuracy(np.array([0.1, 0.2, 0.2]), progress) == pytest.approx(2.5 / 3)  # 2->1 tied: 1/2
    assert np.isnan(pair_accuracy(np.zeros(3), np.array([0.0, 0.05, 0.1])))


# --- end to end ------------------------------------------------------------------------------


def test_tiny_training_lowers_the_loss_and_raises_spearman():
    episodes = [synthetic_episode(i) for i in range(30)]
    train_eps, test_eps = episodes[:24], episodes[24:]
    before = evaluate(build_reward_model(TINY_STATE), test_eps)
    model, report = train_reward_model(sketched(train_eps), TINY_STATE, steps=300, seed=0,
                                       train_config=TrainConfig(episodes_per_batch=8, eval_every=50))
    after = evaluate(model, test_eps)
    first_train, last_train = report.train_loss[0][1], report.train_loss[-1][1]
    assert last_train < 0.5 * first_train, report.train_loss
    assert report.val_loss[-1][1] < report.val_loss[0][1] or report.best_step > 50, report.val_loss
    # the hinges leave frames sketched within mu_s of each other unordered, so noisy distractors cap rho below 1
    assert after.spearman_mean > 0.75 and after.spearman_mean > before.spearman_mean + 0.3, (before, after)
    assert after.success_recall > 0.8 and after.success_precision > 0.8, after
    assert np.isfinite(report.best_val_loss) and report.wall_time_s > 0
    r = predict_rewards(model, test_eps[0]["observations"])
    assert r.shape == (40,) and not model.training


# --- the experiment script -------------------------------------------------------------------


def test_episodes_figure_draws_each_episodes_curves_with_labelled_axes():
    from reward_service.plots import EpisodeCurves, episodes_figure

    t = np.linspace(0.0, 1.0, 11)
    success = (t > 0.8).astype(np.float64)
    episodes = [EpisodeCurves(f"expert {i}", t, t * 0.9, t * 0.8, success) for i in range(3)]
    fig = episodes_figure(episodes, "lift_green, state reward model")
    assert len(fig.axes) == 3 and fig.get_suptitle() == "lift_green, state reward model"
    for ax, ep in zip(fig.axes, episodes):
        assert ax.get_title() == ep.title and "env step" in ax.get_xlabel() and "reward" in ax.get_ylabel()
        # progress, sketch, prediction, then the tau_s and tau_r1 lines
        assert len(ax.lines) == 5 and [line.get_ydata()[0] for line in ax.lines[3:]] == [0.85, 0.9]
        np.testing.assert_array_equal(ax.lines[2].get_ydata(), ep.predicted)
        assert len(ax.collections) == 1  # the env-success shading
    legend = [t.get_text() for t in fig.axes[-1].get_legend().get_texts()]
    assert legend == ["true progress", "oracle sketch", "predicted reward", "env success", "tau_s 0.85", "tau_r1 0.9"]


def test_margins_figure_from_the_committed_study(tmp_path):
    from PIL import Image

    from reward_service.plots import main, margins_figure

    study = json.loads(open("docs/results/reward_margins_counterfactual_store.json").read())
    fig = margins_figure(study["runs"], train_steps=4000)
    assert len(fig.axes) == 4  # 2 tasks x (pair accuracy, Spearman)
    lift_pairs = fig.axes[0]
    assert [t.get_text() for t in lift_pairs.get_xticklabels()] == ["0.2:0.1", "0.05:0.02", "0.02:0.01"]
    assert lift_pairs.get_xlabel() == "margins mu_s:mu_r" and "pair accuracy" in lift_pairs.get_ylabel()
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["scripted episodes (mean)",
                                                                  "random_watcher episodes (mean)"]
    # REWARD.md's table: lift_green scripted pair accuracy 0.894 (paper margins), 0.970 (0.02:0.01), means of 3 seeds
    scripted_bars = lift_pairs.containers[0]
    assert [round(b.get_height(), 3) for b in scripted_bars] == [0.894, 0.970, 0.970]
    assert "3 seeds" in fig.get_suptitle()
    out = tmp_path / "margins.png"
    assert main(["margins", "docs/results/reward_margins_counterfactual_store.json", "--out", str(out)]) == 0
    with Image.open(out) as png:  # 10 x 6.4 inches at 120 dpi
        assert png.format == "PNG" and png.size == (1200, 768)


def test_experiment_smoke(tmp_path):
    from reward_service.experiment import main

    assert main(["--episodes", "3", "--test-episodes", "2", "--steps", "20", "--eval-every", "10",
                 "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["episodes"]["train"] == 3 and summary["training"]["steps"] == 20
    assert set(summary["metrics"]) == {"test", "validation_split", "oracle_sketches_as_rewards_test"}
    from PIL import Image

    with Image.open(tmp_path / "plot.png") as png:  # 2 test episodes: 2 x 3.2 x 3 inches at 120 dpi
        assert png.format == "PNG" and png.size == (768, 360)
    assert load_reward_model(tmp_path / "model").config.variant == "state"
