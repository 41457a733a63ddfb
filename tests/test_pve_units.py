"""The pre-trained vision encoder (SAC-PVE): every head's shapes, each loss against numbers worked out
by hand from the thesis's eq. 6.1-6.5, its config, and its files (round trip, hostile or mismatched)."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import pytest
import safetensors.torch
import torch

from learner.pve.config import EncoderConfig, TrainConfig
from learner.pve.losses import (
    auto_encoding_loss,
    class_weights,
    depth_loss,
    pve_losses,
    regression_loss,
    segmentation_loss,
    total_loss,
)
from learner.pve.networks import PveModel, resize_labels, resize_rgb
from learner.pve.training import FORMAT, encoder_from_bytes, encoder_to_bytes, load_encoder, save_encoder
from wire.policy_weights import WeightsError

TINY = EncoderConfig(image_size=16, channels=(4, 8), feature_dim=8, regression_dim=5, regression_hidden=16)


def _model(config: EncoderConfig = TINY, seed: int = 0) -> PveModel:
    torch.manual_seed(seed)
    return PveModel(config).eval()


# ---------------------------------------------------------------------------------------------
# shapes


def test_pve_every_head_has_its_shape():
    model = _model()
    b, k, s = 3, len(TINY.cameras), TINY.image_size
    with torch.no_grad():
        out = model(torch.randint(0, 256, (b, k, 3, s, s), dtype=torch.uint8))
    assert out["features"].shape == (b, k, TINY.feature_dim)
    assert out["segmentation"].shape == (b, k, TINY.num_classes, s, s)
    assert out["depth"].shape == (b, k, s, s)
    assert out["rgb"].shape == (b, k, 3, s, s) and 0 <= float(out["rgb"].min()) and float(out["rgb"].max()) <= 1
    assert out["state"].shape == (b, TINY.regression_dim)


def test_pve_encode_takes_camera_frames_of_any_size_as_training_saw_them():
    model = _model()
    rng = np.random.default_rng(0)
    front = rng.integers(0, 256, (2, 80, 128, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (2, 96, 128, 3), dtype=np.uint8)
    state = model.image_state({"front_left": front, "wrist": wrist})
    assert state.shape == (2, TINY.image_state_dim) == (2, 16)
    # the same numbers as forward's features on the frames resized the way training stores them
    rgb = torch.stack([(resize_rgb(torch.as_tensor(x), 16) * 255).round().to(torch.uint8) for x in (front, wrist)], 1)
    with torch.no_grad():
        assert torch.allclose(state, model(rgb)["features"].flatten(1), atol=1e-6)
    with pytest.raises(ValueError, match="lack the encoder's cameras"):
        model.image_state({"front_left": front})
    with pytest.raises(ValueError, match="uint8"):
        model.encode(front.astype(np.float32))


def test_pve_resizing_keeps_labels_unmixed():
    seg = torch.tensor([[[0, 0, 5, 5], [0, 0, 5, 5], [2, 2, 3, 3], [2, 2, 3, 3]]], dtype=torch.uint8)
    assert resize_labels(seg, 2).tolist() == [[[0, 5], [2, 3]]]
    rgb = torch.zeros((1, 2, 2, 3), dtype=torch.uint8)
    rgb[0, 0, 0] = 255
    assert resize_rgb(rgb, 1)[0, :, 0, 0].tolist() == [0.25, 0.25, 0.25]  # area mean


# ---------------------------------------------------------------------------------------------
# losses, by hand


def test_pve_segmentation_loss_weights_the_object_class_ten_times():
    weights = class_weights(EncoderConfig())
    assert weights.tolist() == [1, 1, 1, 1, 1, 10]
    # 2x2, uniform logits: every pixel's -log p is ln 6; two object pixels weigh 10
    logits = torch.zeros((1, 6, 2, 2))
    target = torch.tensor([[[5, 0], [1, 5]]])
    assert segmentation_loss(logits, target, weights).item() == pytest.approx((10 + 1 + 1 + 10) * math.log(6) / 4)
    # 1x2, two classes (object = 1, weight 10), logits (x, 0): -log p0 = log(1 + e^-x), -log p1 = log(1 + e^x)
    logits = torch.tensor([[[[0.0, math.log(3)]], [[0.0, 0.0]]]])  # (N=1, C=2, H=1, W=2)
    target = torch.tensor([[[1, 0]]])
    expected = (10 * math.log(2) + math.log(1 + 1 / 3)) / 2
    assert segmentation_loss(logits, target, torch.tensor([1.0, 10.0])).item() == pytest.approx(expected)


def test_pve_depth_loss_weights_object_pixels_one_and_the_rest_mu():
    pred = torch.zeros((1, 2, 2))
    target = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    mask = torch.tensor([[[True, False], [False, False]]])
    assert depth_loss(pred, target, mask, 0.1).item() == pytest.approx((1 + 0.1 * (2 + 3 + 4)) / 4)
    assert depth_loss(target, target, mask, 0.1).item() == 0
    # two images: the mean of each one's
    both = depth_loss(torch.zeros((2, 2, 2)), torch.cat([target, target * 2]), torch.cat([mask, mask]), 0.1)
    assert both.item() == pytest.approx(((1 + 0.9) + (2 + 1.8)) / 2 / 4)


def test_pve_auto_encoding_reconstructs_only_the_objects():
    target = torch.zeros((1, 3, 2, 2))
    target[0, :, 0, 0] = torch.tensor([0.5, 0.2, 0.1])
    target[0, :, 0, 1] = torch.tensor([0.0, 0.0, 0.3])
    target[0, :, 1, 1] = 1.0  # not an object: its error does not count
    mask = torch.tensor([[[True, True], [False, False]]])
    loss = auto_encoding_loss(torch.zeros_like(target), target, mask)
    assert loss.item() == pytest.approx((0.25 + 0.04 + 0.01 + 0.09) / 4)


def test_pve_regression_and_total_loss():
    pred = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    target = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    assert regression_loss(pred, target).item() == pytest.approx((5 + 25) / 2)
    config = EncoderConfig(lambda_rgb=2.0, lambda_depth=3.0, lambda_segm=0.5)
    losses = {"regression": torch.tensor(1.0), "auto_encoding": torch.tensor(10.0), "depth": torch.tensor(100.0),
              "segmentation": torch.tensor(1000.0)}
    assert total_loss(losses, config).item() == pytest.approx(1 + 2 * 10 + 3 * 100 + 0.5 * 1000)


def test_pve_losses_of_a_batch_treat_every_camera_image_as_an_image():
    config = dataclasses.replace(TINY, image_size=4, channels=(2,), regression_dim=2)
    b, k, s = 1, 2, 4
    seg = torch.zeros((b, k, s, s), dtype=torch.uint8)
    seg[0, 1, 0, 0] = 5  # one object pixel, in the second camera's image
    rgb = torch.zeros((b, k, 3, s, s), dtype=torch.uint8)
    rgb[0, 1, :, 0, 0] = 255
    batch = {"rgb": rgb, "depth": torch.ones((b, k, s, s)), "segmentation": seg, "state": torch.tensor([[1.0, 1.0]])}
    logits = torch.zeros((b, k, 6, s, s))
    outputs = {"segmentation": logits, "depth": torch.zeros((b, k, s, s)), "rgb": torch.zeros((b, k, 3, s, s)),
               "state": torch.zeros((b, 2))}
    got = pve_losses(outputs, batch, config)
    pixels = b * k * s * s
    assert got["segmentation"].item() == pytest.approx((pixels - 1 + 10) * math.log(6) / pixels)
    assert got["depth"].item() == pytest.approx(((pixels - 1) * 0.1 + 1) / pixels)
    assert got["auto_encoding"].item() == pytest.approx(3 / pixels)
    assert got["regression"].item() == pytest.approx(2)
    assert got["total"].item() == pytest.approx(total_loss(got, config).item())


# ---------------------------------------------------------------------------------------------
# config


def test_pve_configs_round_trip_through_json_and_refuse_bad_values():
    for config in (EncoderConfig(), TINY, TrainConfig(), TrainConfig(steps=5, val_fraction=0.0)):
        assert type(config).from_json_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    bad = [dict(cameras=("front_left", "front_left")), dict(cameras=("top",)), dict(cameras=()),
           dict(image_size=30), dict(channels=(8, 0)), dict(feature_dim=0), dict(lambda_rgb=-1.0),
           dict(depth_mu=1.5), dict(object_class=6), dict(regression_streams=("reward",)), dict(depth_clip_m=0),
           dict(lambda_segm=float("nan")), dict(feature_dim=True)]
    for change in bad:
        with pytest.raises(ValueError):
            EncoderConfig(**change)
    with pytest.raises(ValueError, match="unknown"):
        EncoderConfig.from_json_dict({"feature_dims": 3})
    for change in (dict(steps=0), dict(learning_rate=0), dict(val_fraction=1.0), dict(batch_size=-2)):
        with pytest.raises(ValueError):
            TrainConfig(**change)


# ---------------------------------------------------------------------------------------------
# files


def test_pve_saved_encoder_loads_back_with_identical_features(tmp_path):
    model = _model(seed=3)
    model.fit_state_normalization(np.random.default_rng(0).normal(size=(10, 5)))
    first = save_encoder(model, tmp_path, {"selection": {"sql": "SELECT 1"}})
    second = save_encoder(model, tmp_path, {})
    assert (first.name, second.name) == ("v1", "v2")
    doc = json.loads((first / "encoder.json").read_text())
    assert doc["format"] == FORMAT and doc["version"] == 1 and doc["selection"]["sql"] == "SELECT 1"
    assert EncoderConfig.from_json_dict(doc["config"]) == TINY
    loaded = load_encoder(first)
    frames = torch.as_tensor(np.random.default_rng(1).integers(0, 256, (4, 80, 128, 3), dtype=np.uint8))
    with torch.no_grad():
        assert torch.equal(loaded.encode(frames), model.encode(frames))
        rgb = torch.randint(0, 256, (2, 2, 3, 16, 16), dtype=torch.uint8)
        assert torch.equal(loaded.predict_state(rgb), model.predict_state(rgb))
    assert torch.equal(load_encoder(first / "encoder.safetensors").state_std, model.state_std)


def _with_header(data: bytes, change) -> bytes:
    """`data` with its safetensors header JSON rewritten by `change` (the tensors' bytes untouched)."""
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    change(header)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw + data[8 + n:]


def test_pve_hostile_or_mismatched_encoder_files_are_refused_in_one_line(tmp_path):
    model = _model()
    good = encoder_to_bytes(model)
    assert encoder_from_bytes(good).config == TINY

    def config_change(**fields):
        def change(header):
            config = json.loads(header["__metadata__"]["config"])
            config.update(fields)
            header["__metadata__"]["config"] = json.dumps(config)
        return change

    cases = {
        "pickle": (_pickled(model), "not safetensors"),
        "truncated": (good[:100], "safetensors"),
        "header bomb": (struct.pack("<Q", 1 << 40) + b"{}", "header"),
        "another format": (_with_header(good, lambda h: h["__metadata__"].update(format="flywheel.reward_model.v1")),
                           "not a vision encoder file"),
        "other widths": (_with_header(good, config_change(feature_dim=16)), "rejected"),
        "absurd size": (_with_header(good, config_change(image_size=512, channels=[4096, 4096, 4096])), "over the limit"),
        "invalid config": (_with_header(good, config_change(image_size=15)), "config is not valid"),
        "unknown field": (_with_header(good, config_change(layers=3)), "unknown"),
        "no metadata": (safetensors.torch.save({"x": torch.zeros(2)}), "not a vision encoder file"),
    }
    for name, (data, message) in cases.items():
        with pytest.raises(WeightsError, match=message) as info:
            encoder_from_bytes(data)
        assert "\n" not in str(info.value), name

    nan_state = {k: v.clone() for k, v in model.state_dict().items()}
    nan_state["encoder.project.weight"][0, 0] = float("nan")
    meta = {"format": FORMAT, "config": json.dumps(TINY.to_json_dict())}
    with pytest.raises(WeightsError, match="NaN"):
        encoder_from_bytes(safetensors.torch.save(nan_state, metadata=meta))

    # encoder.json and the weights must describe the same network
    directory = save_encoder(model, tmp_path, {})
    doc = json.loads((directory / "encoder.json").read_text())
    doc["config"]["lambda_rgb"] = 1.0
    (directory / "encoder.json").write_text(json.dumps(doc))
    with pytest.raises(WeightsError, match="differs from its metadata in lambda_rgb"):
        load_encoder(directory)
    (directory / "encoder.json").write_text("[1, 2")
    with pytest.raises(WeightsError, match="not an encoder's metadata"):
        load_encoder(directory)


def _pickled(model: PveModel) -> bytes:
    import io

    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    return buf.getvalue()
