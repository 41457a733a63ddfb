"""The pixel reward model on SAC-PVE's pre-trained encoder (issue 17, item 3): the frozen encoder reads every camera
instead of the per-camera ResNet + keypoints, a small head trains on its features and the proprio, the encoder's
sha256 travels with the model, and the reward service annotates with exactly that encoder. Real MuJoCo frames."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from deploy import cli
from learner.pve.config import EncoderConfig
from learner.pve.networks import PveModel
from learner.pve.training import WEIGHTS_FILE, file_sha256, save_encoder
from reward_service.config import RewardServiceConfig
from reward_service.metrics import spearman
from reward_service.main import sketch_with_oracle
from reward_service.networks import IMAGE_FEATURES, RewardModelConfig, build_reward_model, encode_frames, predict_rewards
from reward_service.service import RewardService
from reward_service.training import (
    RewardExample,
    TrainConfig,
    TrainReport,
    load_reward_model,
    save_reward_model,
    train_reward_model,
)
from reward_service.vision import EncoderRefused, with_pretrained_encoder
from tests.inprocess import running_storage
from wire.keys import Keys
from wire.nes import NesClient
from tests.pve_fixtures import TINY_ENCODER, cage_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

TINY_PIXEL = RewardModelConfig(variant="pixel", embed_dim=16, hidden=(32,))


def _encoder(directory, seed: int = 0, config: EncoderConfig = TINY_ENCODER):
    torch.manual_seed(seed)
    return save_encoder(PveModel(config).eval(), directory, {"note": "random init"})


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    return _encoder(tmp_path_factory.mktemp("encoders"))


@pytest.fixture(scope="module")
def frames() -> dict[str, np.ndarray]:
    return cage_frames()


def test_reward_pve_model_reads_the_frozen_encoders_features(encoder_dir, frames):
    config, weights = with_pretrained_encoder(TINY_PIXEL, encoder_dir)
    assert config.image_encoder == TINY_ENCODER and config.image_encoder_sha256 == file_sha256(encoder_dir / WEIGHTS_FILE)
    model = build_reward_model(config)
    model.image_encoder.load_state_dict(weights.state_dict())
    assert not model.encoders and not any(p.requires_grad for p in model.image_encoder.parameters())
    assert model.head[0].in_features == 2 * 8 + 16  # both cameras' 8 features, then the proprio embedding
    obs = {k: torch.as_tensor(v) for k, v in frames.items()}
    with torch.no_grad():
        features = model.image_features(obs)  # (6, 16): front_left's, then wrist's
        assert features.shape == (6, 16)
        torch.testing.assert_close(features[:, :8], weights.encode(frames["front_left"]))
        torch.testing.assert_close(features[:, 8:], weights.encode(frames["wrist"]))
        model.train()
        assert not model.image_encoder.training  # frozen: eval mode even while the head trains
        reward = model(obs)
        assert reward.shape == (6,) and ((reward > 0) & (reward < 1)).all()
        encoded = encode_frames(model, frames)  # features stand in for the frames, computed once
        assert set(encoded) == {IMAGE_FEATURES, "proprio"} and encoded[IMAGE_FEATURES].shape == (6, 16)
        np.testing.assert_allclose(predict_rewards(model, encoded), predict_rewards(model, frames), atol=1e-6)
    # the config names its encoder in JSON; one without reads exactly as before
    d = json.loads(json.dumps(config.to_json_dict()))
    assert d["image_encoder"]["feature_dim"] == 8 and RewardModelConfig.from_json_dict(d) == config
    assert not {"image_encoder", "image_encoder_sha256"} & set(RewardModelConfig(variant="pixel").to_json_dict())


def _brightness_episodes(n: int, t: int = 24, seed: int = 3) -> list[RewardExample]:
    """Sketches that rise with the front camera's brightness; the wrist camera and the proprio are noise.
    Every episode has its own onset, so its sketch is not a function of the step index alone."""
    rng = np.random.default_rng(seed)
    examples = []
    for i in range(n):
        onset = rng.uniform(0.1, 0.5)
        sketch = np.clip((np.linspace(0, 1, t) - onset) / (1 - onset), 0, 1).astype(np.float32)
        front = np.broadcast_to((30 + 200 * sketch)[:, None, None, None], (t, 20, 32, 3)).astype(np.uint8)
        obs = {"front_left": front, "wrist": rng.integers(0, 256, (t, 24, 32, 3), dtype=np.uint8),
               "proprio": rng.standard_normal((t, 24)).astype(np.float32)}
        examples += [RewardExample(f"{i:032x}", obs, sketch, "a"), RewardExample(f"{i:032x}", obs, sketch * 0.9, "b")]
    return examples


def test_reward_pve_head_trains_on_a_tiny_set_and_the_encoder_stays_frozen(encoder_dir, tmp_path):
    config, weights = with_pretrained_encoder(TINY_PIXEL, encoder_dir)
    before = {k: v.clone() for k, v in weights.state_dict().items()}
    model, report = train_reward_model(_brightness_episodes(8), config, steps=150, seed=0,
                                       train_config=TrainConfig(episodes_per_batch=4, frames_per_episode=8, eval_every=50),
                                       image_encoder=weights)
    first, last = report.train_loss[0][1], report.train_loss[-1][1]
    assert last < 0.5 * first, report.train_loss
    # what it learnt is in the encoder's features, not in the noise: measured 0.80-0.88, about 0 with them zeroed
    for unseen in _brightness_episodes(3, seed=99)[::2]:
        assert spearman(predict_rewards(model, unseen.observations), unseen.sketch) > 0.7
    assert all(torch.equal(before[k], v) for k, v in model.image_encoder.state_dict().items())  # frozen throughout
    assert report.encode_s is not None and report.to_json_dict()["encode_s"] >= 0
    assert "encode_s" not in TrainReport(1, [], [], 0, 0).to_json_dict()  # models without an encoder report as before
    # saved and loaded, the model carries the encoder's weights and name: it predicts the same rewards
    loaded = load_reward_model(save_reward_model(model, tmp_path / "m"))
    assert loaded.config.image_encoder_sha256 == config.image_encoder_sha256
    assert json.loads((tmp_path / "m" / "config.json").read_text())["image_encoder_sha256"] == config.image_encoder_sha256
    episode = _brightness_episodes(1)[0].observations
    np.testing.assert_array_equal(predict_rewards(loaded, episode), predict_rewards(model, episode))


def test_reward_pve_refuses_an_encoder_it_cannot_use_in_one_line(encoder_dir, tmp_path, capsys):
    hostile = tmp_path / "hostile"
    hostile.mkdir()
    import pickle

    (hostile / WEIGHTS_FILE).write_bytes(pickle.dumps({"encoder.project.weight": [1.0]}))
    wrist_only = _encoder(tmp_path / "wrist", config=dataclasses.replace(TINY_ENCODER, cameras=("wrist",)))
    a_reward_model = save_reward_model(build_reward_model(TINY_PIXEL), tmp_path / "reward") / "weights.safetensors"
    for config, path, message in (
        (TINY_PIXEL, hostile, "not safetensors"),
        (TINY_PIXEL, a_reward_model, "not a vision encoder file"),
        (TINY_PIXEL, tmp_path / "nowhere", "No such file"),
        (TINY_PIXEL, wrist_only, "was trained on wrist, not on front_left"),
        (RewardModelConfig(variant="state"), encoder_dir, "the state reward model reads no cameras"),
    ):
        with pytest.raises(EncoderRefused, match=message) as e:
            with_pretrained_encoder(config, path)
        assert "\n" not in str(e.value)
    good, weights = with_pretrained_encoder(TINY_PIXEL, encoder_dir)
    for changes, message in (({"variant": "state"}, "the pixel variant's"),
                             ({"image_encoder_sha256": "abc"}, "64 lowercase hex"),
                             ({"image_encoder": None}, "names an image_encoder")):
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(good, **changes)
    examples = _brightness_episodes(2)
    with pytest.raises(ValueError, match="needs its weights"):
        train_reward_model(examples, good, steps=1)
    with pytest.raises(ValueError, match="the config reads no pre-trained image encoder"):
        train_reward_model(examples, TINY_PIXEL, steps=1, image_encoder=weights)
    # the command refuses in one line, before it opens the bus (no storage runs here)
    for args, message in ((["--variant", "pixel", "--encoder", str(hostile)], "not safetensors"),
                          (["--variant", "pixel", "--encoder", str(wrist_only)], "not on front_left"),
                          (["--encoder", str(encoder_dir)], "bad settings: an encoder reads cameras")):
        assert cli.main(["reward", "--model-dir", str(tmp_path / "models"), *args]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and "\n" not in err, err


def test_reward_service_trains_and_annotates_with_the_frozen_encoder(encoder_dir, tmp_path, port):
    """Storage in this process, a real actor's reach episodes with cameras, oracle sketches, then the service:
    v1 on the encoder, every episode annotated with it; a service on another encoder trains v2 at once."""
    with running_storage(tmp_path / "nes", port, "rpve") as running:
        running.deliver("a0", 3, cameras=("front_left", "wrist"))
        nes = NesClient(running.session, Keys("rpve"))
        assert sketch_with_oracle(nes, "reach", annotators=2, limit=10) == 6
        config = RewardServiceConfig(bus=running.client_bus, tasks=("reach",), model_dir=tmp_path / "models",
                                     variant="pixel", encoder=encoder_dir, min_sketches=4, train_steps=20,
                                     annotate_batch=10, seed=0)
        service = RewardService(config, running.session)
        try:
            assert service.step() and service.stats["models_trained"] == 1
        finally:
            service.close()
        sha = file_sha256(encoder_dir / WEIGHTS_FILE)
        (metrics,) = nes.query("SELECT metrics_json FROM reward_models WHERE task = 'reach' AND version = 1").rows[0]
        assert json.loads(metrics)["encoder_sha256"] == sha and json.loads(metrics)["encode_s"] >= 0
        model = load_reward_model(tmp_path / "models" / "reach" / "v1")
        assert model.config.image_encoder_sha256 == sha
        _, weights = with_pretrained_encoder(TINY_PIXEL, encoder_dir)
        assert all(torch.equal(a, b) for a, b in zip(model.image_encoder.state_dict().values(), weights.state_dict().values()))
        rows = nes.query("SELECT episode_id, version, step_values FROM reward_annotations WHERE task = 'reach'").rows
        assert len(rows) == 3 and {r[1] for r in rows} == {1}
        for episode_id, _, blob in rows:  # each annotation is the stored model's reward through that encoder
            steps = nes.fetch_episode(episode_id).steps
            stored = np.frombuffer(bytes.fromhex(blob) if isinstance(blob, str) else bytes(blob), "<f4")
            np.testing.assert_allclose(stored, predict_rewards(model, steps.observations), atol=1e-6)
        named = nes.query("SELECT a.episode_id, json_extract(m.metrics_json, '$.encoder_sha256') FROM reward_annotations a "
                          "JOIN reward_models m ON m.task = a.task AND m.version = a.version").rows  # as REWARD.md asks
        assert sorted(named) == sorted((r[0], sha) for r in rows)

        other = _encoder(tmp_path / "other", seed=1)
        service = RewardService(dataclasses.replace(config, encoder=other), running.session)
        try:
            assert service.needs_training("reach")  # no new sketch: the newest model read another encoder
            service.step()
        finally:
            service.close()
        (metrics,) = nes.query("SELECT metrics_json FROM reward_models WHERE task = 'reach' AND version = 2").rows[0]
        assert json.loads(metrics)["encoder_sha256"] == file_sha256(other / WEIGHTS_FILE) != sha
