"""The end-to-end pixel SAC-Demo baseline (Table 6.1's "SAC-Demo (end to end)"): the agent trains its own conv
encoder of the cameras from the critic's loss, the replay holds uint8 frames. Real MuJoCo rendering."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from actors.cage import CageEnv
from deploy import cli
from learner.online.cage import cage_pixels, cage_task, robot_features
from learner.online.checkpoint import read_online_checkpoint, restore_trainer, save_online_checkpoint
from learner.online.config import PIXEL_REPLAY_CAPACITY, method_config
from learner.online.loop import OnlineLoop
from learner.online.main import method_config_from_args
from learner.online.pixels import PixelFrames, PixelLearner, make_buffer, pixel_encoder, pixel_replay_memory
from learner.online.trainer import OnlineTrainer
from learner.pve.networks import resize_rgb
from tests.online_values import goal_and_random_q, state_copy

SMALL = dict(pixels=True, pixel_image_size=16, pixel_channels=(8, 16), pixel_feature_dim=16)
"""A pixel agent small enough for tests: 16 x 16 frames, two convolutions."""
TINY = dict(num_initial_demos=4, hidden_dims=(32, 32), random_interactions=100, pretrain_updates=50, batch_size=32,
            replay_capacity=20_000)
ROBOT_DIM = robot_features.dim  # 18


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_pixel_frames_encoder_and_learner_shapes():
    config = method_config("sac-demo", pixels=True, replay_capacity=1000)  # the defaults: 64 x 64, front_left + wrist
    assert config.pixel_camera_names == ("front_left", "wrist") and config.pixel_image_size == 64
    env = CageEnv("reach", cameras=config.pixel_camera_names)
    try:
        obs, _ = env.reset(seed=3)
    finally:
        env.close()
    frames = PixelFrames.of(config)(obs)
    assert frames.shape == (2, 3, 64, 64) and frames.dtype == np.uint8
    for k, camera in enumerate(config.pixel_camera_names):  # resized as the vision encoder resizes its input
        expected = (resize_rgb(torch.as_tensor(obs[camera])[None], 64) * 255).round().to(torch.uint8)[0].numpy()
        np.testing.assert_array_equal(frames[k], expected)
    encoder = pixel_encoder(config)
    features = encoder(torch.as_tensor(np.stack([frames] * 5)))
    assert features.shape == (5, 2 * 32) and bool((features.abs() < 1).all())
    learner = PixelLearner(config, ROBOT_DIM, 7)
    assert learner.critics[0].net[0].in_features == 2 * 32 + ROBOT_DIM + 7 and learner.obs_mean.shape == (ROBOT_DIM,)
    encoder_params = {id(p) for p in learner.encoder.parameters()}
    assert encoder_params <= {id(p) for g in learner.critic_opt.param_groups for p in g["params"]}
    assert not encoder_params & {id(p) for g in learner.actor_opt.param_groups for p in g["params"]}
    action = learner.act(robot_features(obs), explore=True, frames=frames)
    assert action.shape == (7,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
    with pytest.raises(ValueError, match="acts on its cameras' frames"):
        learner.act(robot_features(obs), explore=False)


def test_pixel_replay_holds_uint8_frames_of_what_the_env_renders_and_memory_is_measured():
    config = method_config("sac-demo", **SMALL, **{**TINY, "num_initial_demos": 1, "random_interactions": 30,
                                                   "pretrain_updates": 2})
    loop = OnlineLoop(config, cage_task("reach", pixels=cage_pixels(config)))
    assert loop.env.cameras == ("front_left", "wrist") and loop.obs_dim == ROBOT_DIM
    loop.run(total_updates=4)
    buf = loop.agent_buffer
    assert buf.frames.dtype == np.uint8 and buf.frames.shape == (20_000, 2, 3, 16, 16) and buf.obs.shape == (20_000, 18)
    n = len(buf)
    assert n > 30 and buf.frames[:n].any() and not buf.frames[n:].any()
    # the first random interaction (seed 900000): its stored frames and proprio are what the env renders for it
    first = int(np.flatnonzero(~buf.is_demo[:n])[0])
    env = CageEnv("reach", cameras=("front_left", "wrist"))
    try:
        obs = env.reset(seed=900_000)[0]
    finally:
        env.close()
    np.testing.assert_array_equal(buf.frames[first], PixelFrames.of(config)(obs))
    np.testing.assert_array_equal(buf.obs[first], robot_features(obs))
    inner = np.flatnonzero(~buf.final[: n - 1])  # s' of a non-final transition is the next transition's s
    np.testing.assert_array_equal(buf.next_frames[inner], buf.frames[inner + 1])
    memory = pixel_replay_memory(buf)
    assert memory["frames_bytes_per_transition"] == 2 * (2 * 3 * 16 * 16) and memory["frame_shape"] == [2, 3, 16, 16]
    assert memory["pixels_bytes_per_transition"] == pytest.approx(buf.nbytes / buf.capacity, abs=0.1)
    # at the defaults (two cameras at 64 x 64, the command's 100k capacity): 2 x 24,576 B of frames + the
    # vectors, the flags and the priority tree of the state agent's replay on 18 values
    default = make_buffer(method_config("sac-demo", pixels=True, replay_capacity=PIXEL_REPLAY_CAPACITY), ROBOT_DIM, 7)
    vectors = 2 * 18 * 4 + 7 * 4 + 4 * 4 + 3 + 8 + 2 * 131_072 * 8 / PIXEL_REPLAY_CAPACITY
    assert pixel_replay_memory(default)["pixels_bytes_per_transition"] == pytest.approx(2 * 24_576 + vectors, abs=0.1)


def _q(loop: OnlineLoop, index: np.ndarray) -> float:
    buf, learner = loop.agent_buffer, loop.learner
    with torch.no_grad():
        obs = torch.cat((learner.encoder(torch.as_tensor(buf.frames[index])), learner._norm(buf.obs[index])), dim=-1)
        action = torch.as_tensor(buf.action[index])
        return float(torch.minimum(*(q(obs, action) for q in learner.critics)).mean())


def test_pixel_sac_demo_critic_learns_values_and_trains_its_own_encoder():
    config = method_config("sac-demo", **SMALL, **TINY)
    loop = OnlineLoop(config, cage_task("reach", pixels=cage_pixels(config)))
    encoder_before, target_before = state_copy(loop.learner.encoder), state_copy(loop.learner.target_encoder)
    (goal_before, random_before), (goal_after, random_after) = goal_and_random_q(loop, _q, updates=300)
    assert abs(goal_before) < 2 and abs(random_before) < 2
    # Measured: Q of the demos' +100 terminal transitions ~0 -> 24, of random steps ~0 -> 8.1
    assert goal_after > 8 and goal_after > random_after + 4, (goal_after, random_after)
    # end to end: every tensor of the encoder moved (unlike SAC-PVE's frozen one), its target followed behind
    encoder_after, target_after = loop.learner.encoder.state_dict(), loop.learner.target_encoder.state_dict()
    assert all(not torch.equal(encoder_before[k], encoder_after[k]) for k in encoder_before)
    assert all(not torch.equal(target_before[k], target_after[k]) for k in target_before)
    assert not all(torch.equal(encoder_after[k], target_after[k]) for k in encoder_after)


def test_pixel_actor_loss_never_reaches_the_encoder():
    """The encoder's gradients after an update are the critic step's alone: the actor (and BC) read its
    features detached."""
    config = method_config("sac-bc", **SMALL, **{**TINY, "num_initial_demos": 2, "random_interactions": 30,
                                                 "pretrain_updates": 0, "replay_capacity": 2000})
    loop = OnlineLoop(config, cage_task("reach", pixels=cage_pixels(config)))
    loop.run(total_updates=0)
    learner, seen = loop.learner, {}
    critic_step = learner.critic_opt.step

    def step_and_record(*args, **kwargs):
        seen["grads"] = [p.grad.clone() for p in learner.encoder.parameters()]
        return critic_step(*args, **kwargs)

    learner.critic_opt.step = step_and_record
    loop.update()
    assert seen["grads"] and all(bool(g.abs().sum() > 0) for g in seen["grads"])  # the critic's loss trains it
    for before, p in zip(seen["grads"], learner.encoder.parameters()):
        assert torch.equal(before, p.grad)  # nothing added after the critic's step


def test_pixel_checkpoint_records_and_restores_the_trained_encoder(tmp_path):
    config = method_config("sac-demo", **SMALL, batch_size=8, hidden_dims=(16, 16), replay_capacity=200)
    assert "pixels" not in method_config("sac-demo").to_json_dict()  # a state config's identity reads as before
    rng = np.random.default_rng(0)
    trained = OnlineTrainer(config, ROBOT_DIM, 7)
    frames = rng.integers(0, 256, (21, 2, 3, 16, 16), dtype=np.uint8)
    trained.add_agent_episode(rng.normal(size=(21, ROBOT_DIM)).astype(np.float32), rng.uniform(-1, 1, (20, 7)).astype(np.float32),
                              np.r_[np.zeros(19), 100.0].astype(np.float32), True, True, frames=frames)
    trained.start_training()
    for _ in range(3):
        trained.update()
    identity = {"online": config.to_json_dict(), "task": "reach"}
    checkpoint = read_online_checkpoint(save_online_checkpoint(tmp_path, trained, identity, {}, run_id="pixels"))
    assert checkpoint.meta["identity"]["online"]["pixels"] is True
    assert checkpoint.meta["identity"]["online"]["pixel_image_size"] == 16
    assert any(k.startswith("encoder/") for k in checkpoint.tensors) and any(k.startswith("target_encoder/") for k in checkpoint.tensors)
    fresh = OnlineTrainer(config, ROBOT_DIM, 7)
    key = next(iter(trained.learner.encoder.state_dict()))
    assert not torch.equal(fresh.learner.encoder.state_dict()[key], trained.learner.encoder.state_dict()[key])
    restore_trainer(fresh, checkpoint)
    for module in ("encoder", "target_encoder", "critics", "actor"):
        a, b = getattr(fresh.learner, module).state_dict(), getattr(trained.learner, module).state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), module


def _run(tmp_path, *args: str) -> int:
    return cli.main(["online", "run", "--task", "reach", "--method", "sac-demo", "--updates", "6", "--hidden", "16,16",
                     "--pretrain-updates", "2", "--set", "num_initial_demos=1", "--set", "random_interactions=20",
                     "--set", "replay_capacity=5000", "--out", str(tmp_path / "runs"), *args])


def test_pixel_online_run_command_records_the_pixel_agent(tmp_path, capsys):
    assert _run(tmp_path, "--pixels", "--pixel-cameras", "wrist", "--set", "pixel_image_size=16",
                "--set", "pixel_channels=[8,16]") == 0
    doc = json.loads((tmp_path / "runs" / "reach__sac-demo-pixels__s0.json").read_text())
    assert doc["config"]["pixels"] is True and doc["config"]["pixel_cameras"] == ["wrist"]
    assert doc["pixels"]["cameras"] == ["wrist"] and doc["pixels"]["features"] == 32 + ROBOT_DIM
    assert doc["pixels"]["replay_memory"]["frame_shape"] == [1, 3, 16, 16] and doc["summary"]["updates"] == 6
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["pixels"]["image_size"] == 16
    args = cli.build_parser().parse_args(["online", "run", "--pixels", "--method", "sac-demo"])
    assert method_config_from_args(args).replay_capacity == PIXEL_REPLAY_CAPACITY  # unless --set says otherwise


@pytest.mark.parametrize("extra, message", [
    (("--pixels", "--encoder", "data/encoders/v1"), "pixels trains its own encoder end to end, encoder reads a frozen one"),
    (("--pixels", "--method", "ddpg-demo"), "DDPG on pixels is not built"),
    (("--pixels", "--method", "sac-stir2"), "SAIL's value network is not built on pixels"),
    (("--pixel-cameras", "wrist"), "pixel_cameras needs pixels"),
    (("--pixels", "--pixel-cameras", "top"), "pixel_cameras must be distinct ones of"),
    (("--pixels", "--set", "replay_capacity=1000000"), "49.2 GB of frames"),
    (("--pixels", "--set", "pixel_image_size=20"), "must be a multiple of 2^3"),
])
def test_pixel_online_run_refuses_bad_settings_in_one_line(tmp_path, capsys, extra, message):
    assert _run(tmp_path, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("flywheel online: bad settings: ") and message in err and "\n" not in err, err
    assert not (tmp_path / "runs").exists()


def test_pixel_agent_is_refused_by_the_distributed_learner(capsys, port):
    rc = cli.main(["online", "serve", "--task", "reach", "--set", "pixels=true", "--namespace", "pix",
                   "--connect", f"tcp/127.0.0.1:{port}"])  # nothing listens there: refused before any connection
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "runs in one process only" in err and "\n" not in err, err
