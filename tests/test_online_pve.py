"""SAC-PVE in one process: the online learner on a frozen pre-trained vision encoder's features of the cage's
cameras plus the robot's proprio (thesis ch. 6), real MuJoCo rendering, an encoder saved by the real save path."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import safetensors.torch
import torch

from actors.cage import CageEnv
from deploy import cli
from learner.online.cage import cage_encoder, cage_task, robot_features, state_features
from learner.online.config import method_config
from learner.online.loop import OnlineLoop
from learner.online.networks import FrozenEncoder, PixelFeatures
from learner.online.vision import EncoderRefused, load_frozen_encoder, replay_memory
from learner.pve.config import EncoderConfig
from learner.pve.networks import PveModel
from learner.pve.training import WEIGHTS_FILE, save_encoder
from tests.online_values import goal_and_random_q, state_copy

TINY_ENCODER = EncoderConfig(image_size=16, channels=(4, 8), feature_dim=8, regression_dim=5, regression_hidden=16)
TINY = dict(num_initial_demos=4, hidden_dims=(32, 32), random_interactions=100, pretrain_updates=50, batch_size=32,
            replay_capacity=20_000)
ROBOT_DIM = robot_features.dim  # 18


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    """A randomly initialised tiny encoder (front_left, wrist), written by `save_encoder` as training does."""
    torch.manual_seed(0)
    return save_encoder(PveModel(TINY_ENCODER).eval(), tmp_path_factory.mktemp("encoders"), {"note": "random init"})


def test_pve_features_are_the_frozen_encoders_of_the_cameras_then_the_robots_proprio(encoder_dir):
    encoder = cage_encoder(method_config("sac-demo", encoder=str(encoder_dir)))
    assert encoder.cameras == ("front_left", "wrist") and encoder.dim == 2 * 8 + ROBOT_DIM == 34
    assert not encoder.encoder.training and not any(p.requires_grad for p in encoder.encoder.parameters())
    assert encoder.spec.encoder_sha256 == hashlib.sha256((encoder_dir / WEIGHTS_FILE).read_bytes()).hexdigest()
    env = CageEnv("reach", cameras=encoder.cameras)
    frames = [env.reset(seed=3)[0]] + [env.step(env.action_space.sample())[0] for _ in range(3)]
    one = encoder(frames[1])
    assert one.shape == (34,) and one.dtype == np.float32
    torch.manual_seed(0)
    model = PveModel(TINY_ENCODER).eval()  # the same weights as the saved one
    with torch.no_grad():
        front = model.encode(frames[1]["front_left"][None])[0].numpy()
        wrist = model.encode(frames[1]["wrist"][None])[0].numpy()
    np.testing.assert_allclose(one[:8], front, atol=1e-6)
    np.testing.assert_allclose(one[8:16], wrist, atol=1e-6)
    np.testing.assert_array_equal(one[16:], robot_features(frames[1]))
    assert not np.allclose(encoder(frames[0])[:16], one[:16])  # the pictures moved, so did their features
    # a whole episode at once (the distributed learner's stored episodes) is each step's features
    episode = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    np.testing.assert_allclose(encoder(episode), np.stack([encoder(f) for f in frames]), atol=1e-5)
    wrist_only = load_frozen_encoder(encoder_dir, ("wrist",), robot_features)
    assert wrist_only.dim == 8 + ROBOT_DIM
    np.testing.assert_allclose(wrist_only(frames[1]), np.r_[one[8:16], one[16:]], atol=1e-6)
    assert PixelFeatures.from_json_dict(json.loads(json.dumps(encoder.to_json_dict()))) == encoder.spec


def test_pve_replay_holds_the_features_of_the_rendered_cameras_and_memory_is_measured(encoder_dir):
    config = method_config("sac-demo", encoder=str(encoder_dir), **{**TINY, "num_initial_demos": 1,
                                                                       "random_interactions": 30, "pretrain_updates": 2})
    encoder = cage_encoder(config)
    loop = OnlineLoop(config, cage_task("reach", encoder))
    assert loop.env.cameras == ("front_left", "wrist")
    loop.run(total_updates=4)
    buf = loop.agent_buffer
    assert buf.obs.shape == (20_000, 34) and buf.obs.dtype == np.float32 and len(buf) > 30
    # the first random interaction (seed 900000): its stored features are the encoder's of what the env renders
    first = int(np.flatnonzero(~buf.is_demo[: len(buf)])[0])
    env = CageEnv("reach", cameras=encoder.cameras)
    np.testing.assert_allclose(buf.obs[first], encoder(env.reset(seed=900_000)[0]), atol=1e-5)
    memory = replay_memory(buf, env.reset(seed=0)[0], encoder)
    frames = 80 * 128 * 3 + 96 * 128 * 3  # front_left + wrist, uint8
    assert memory["feature_row_bytes"] == 34 * 4 and memory["frames_row_bytes"] == frames + ROBOT_DIM * 4
    assert memory["observations_per_transition"] == 2
    assert memory["frames_bytes_per_transition"] - memory["features_bytes_per_transition"] == pytest.approx(
        2 * (frames + ROBOT_DIM * 4 - 34 * 4), abs=0.2)


def _q(loop: OnlineLoop, index: np.ndarray) -> float:
    buf, learner = loop.agent_buffer, loop.learner
    with torch.no_grad():
        obs, action = learner._norm(buf.obs[index]), torch.as_tensor(buf.action[index])
        return float(torch.minimum(*(q(obs, action) for q in learner.critics)).mean())


def test_pve_sac_demo_learns_values_on_frozen_features_and_leaves_the_encoder_untouched(encoder_dir):
    config = method_config("sac-demo", encoder=str(encoder_dir), **TINY)
    encoder = cage_encoder(config)
    before = state_copy(encoder.encoder)
    loop = OnlineLoop(config, cage_task("reach", encoder))
    (goal_before, random_before), (goal_after, random_after) = goal_and_random_q(loop, _q, updates=300)
    # Measured: Q of the demos' +100 terminal transitions ~0 -> 18, of random steps ~0 -> 6.4
    assert abs(goal_before) < 2 and abs(random_before) < 2
    assert goal_after > 8 and goal_after > random_after + 4, (goal_after, random_after)
    after = encoder.encoder.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # frozen: the agent's updates never reach it


def _run(tmp_path, *args: str) -> int:
    return cli.main(["online", "run", "--task", "reach", "--method", "sac-demo", "--updates", "8", "--hidden", "16,16",
                     "--pretrain-updates", "2", "--set", "num_initial_demos=1", "--set", "random_interactions=20",
                     "--set", "replay_capacity=5000", "--out", str(tmp_path / "runs"), *args])


def test_pve_online_run_command_records_the_encoder_and_the_replay_memory(encoder_dir, tmp_path, capsys):
    assert _run(tmp_path, "--encoder", str(encoder_dir), "--encoder-cameras", "wrist") == 0
    doc = json.loads((tmp_path / "runs" / "reach__sac-demo-pve__s0.json").read_text())
    sha256 = hashlib.sha256((encoder_dir / WEIGHTS_FILE).read_bytes()).hexdigest()
    assert doc["config"]["encoder"] == str(encoder_dir) and doc["config"]["encoder_cameras"] == ["wrist"]
    assert doc["encoder"]["sha256"] == sha256 and doc["encoder"]["cameras"] == ["wrist"]
    assert doc["encoder"]["features"] == 8 + ROBOT_DIM and doc["summary"]["updates"] == 8
    memory = doc["encoder"]["replay_memory"]
    assert memory["frames_row_bytes"] == 96 * 128 * 3 + ROBOT_DIM * 4 and memory["feature_row_bytes"] == 26 * 4
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["encoder"]["sha256"] == sha256


def _hostile_files(directory, encoder_dir) -> dict[str, str]:
    """Encoder files that must be refused, by name: a pickle, another format, NaN weights."""
    pickled = directory / "pickled.safetensors"
    pickled.write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    policy = directory / "policy.safetensors"
    safetensors.torch.save_file({"w": torch.zeros(2)}, str(policy), metadata={"format": "flywheel-online-actor/1"})
    tensors = safetensors.torch.load_file(str(encoder_dir / WEIGHTS_FILE))
    with open(encoder_dir / WEIGHTS_FILE, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    tensors["encoder.project.weight"][0, 0] = float("nan")
    nan = directory / "nan.safetensors"
    safetensors.torch.save_file(tensors, str(nan), metadata=header["__metadata__"])
    return {"pickle": str(pickled), "policy": str(policy), "nan": str(nan), "missing": str(directory / "nowhere")}


@pytest.mark.parametrize("which, extra, message", [
    ("missing", (), "No such file"),
    ("pickle", (), "not safetensors"),
    ("policy", (), "not a vision encoder file"),
    ("nan", (), "NaN"),
    ("good", ("--encoder-cameras", "back_left"), "was trained on front_left, wrist, not on back_left"),
    ("good", ("--encoder-cameras", "top"), "bad settings: encoder_cameras must be distinct ones of"),
    (None, ("--encoder-cameras", "wrist"), "bad settings: encoder_cameras needs an encoder"),
])
def test_pve_online_run_refuses_an_unusable_encoder_in_one_line(encoder_dir, tmp_path, capsys, which, extra, message):
    files = {**_hostile_files(tmp_path, encoder_dir), "good": str(encoder_dir)}
    args = ("--encoder", files[which]) if which else ()
    assert _run(tmp_path, *args, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flywheel online: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_pve_loader_refuses_before_building_and_pixel_features_refuse_privilegedstate_copy(encoder_dir):
    with pytest.raises(EncoderRefused, match="not on back_left"):
        load_frozen_encoder(encoder_dir, ("front_left", "back_left"), robot_features)
    spec = load_frozen_encoder(encoder_dir, (), robot_features).spec
    with pytest.raises(ValueError, match="proprio only"):
        PixelFeatures(spec.encoder, spec.cameras, state_features, spec.encoder_sha256)
    with pytest.raises(ValueError, match="sha256"):
        PixelFeatures(spec.encoder, spec.cameras, robot_features, "abc")
    assert isinstance(load_frozen_encoder(encoder_dir / WEIGHTS_FILE, ("wrist",), robot_features), FrozenEncoder)
