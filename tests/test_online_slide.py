"""slide as an online task (issue 17): the state features the thesis's 19 + x gives it (robot state + the block's
and the target square's positions), demonstrations from the slide expert, and short runs on state and, SAC-PVE,
on a frozen encoder's features of the rendered cameras. Real MuJoCo."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from actors.cage import CageEnv, unpack_privileged, unpack_proprio
from actors.policies import EXPERTS
from deploy import cli
from learner.online.cage import cage_task, robot_features, slide_features, state_features, task_state_features
from learner.online.config import TASKS, method_config
from learner.online.loop import OnlineLoop
from learner.pve.config import EncoderConfig
from learner.pve.networks import PveModel
from learner.pve.training import save_encoder

TINY = dict(num_initial_demos=2, hidden_dims=(16, 16), random_interactions=40, pretrain_updates=4, batch_size=16,
            replay_capacity=5_000)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def test_slide_online_features_are_the_robot_state_the_blocks_and_the_targets_positions():
    assert "slide" in TASKS and task_state_features("slide") is slide_features and slide_features.dim == 18 + 3 + 3
    assert task_state_features("reach") is state_features
    env = CageEnv("slide", cameras=())
    try:
        obs, _ = env.reset(seed=4)
        expert = EXPERTS["slide"](seed=4)
        expert.reset(4)
        first = slide_features(obs)
        priv, prop = unpack_privileged(obs["privileged"]), unpack_proprio(obs["proprio"])
        assert first.shape == (24,) and first.dtype == np.float32
        np.testing.assert_array_equal(first[:18], robot_features(obs))
        np.testing.assert_array_equal(first[:3], prop["pinch_pos"])
        np.testing.assert_array_equal(first[18:21], priv["red_pos"])
        np.testing.assert_array_equal(first[21:], priv["target"])
        assert np.linalg.norm(first[18:20] - first[21:23]) > 0.09  # the configs start the block 10-18 cm away
        for _ in range(60):  # the expert pushes the block: its entries move, the target's do not
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        last = slide_features(obs)
        np.testing.assert_array_equal(last[18:21], unpack_privileged(obs["privileged"])["red_pos"])
        assert np.linalg.norm(last[18:20] - first[18:20]) > 0.05 and np.array_equal(last[21:], first[21:])
    finally:
        env.close()


def test_slide_online_loop_learns_from_the_slide_experts_demonstrations():
    loop = OnlineLoop(method_config("sac-r2", **TINY), cage_task("slide"))
    assert loop.task.demo_reset_options is None  # a demo's pushed block cannot be restarted from a config
    summary = loop.run(total_updates=30)
    buf = loop.agent_buffer
    assert summary.updates == 30 and summary.demo_episodes >= 2 and summary.history
    assert buf.obs.shape[1] == 24
    demo_finals = np.flatnonzero(buf.is_demo[: len(buf)] & buf.final[: len(buf)])
    assert len(demo_finals) == summary.demo_episodes
    assert np.all(buf.terminal[demo_finals]) and np.all(buf.env_reward[demo_finals] == 100.0)  # every demo slid home
    # the stored next observation of a demo's last step has the block inside the 6 x 6 cm square
    block, target = buf.next_obs[demo_finals, 18:20], buf.next_obs[demo_finals, 21:23]
    assert np.all(np.abs(block - target) <= 0.03 + 1e-6)


def _run(tmp_path, *args: str) -> int:
    return cli.main(["online", "run", "--task", "slide", "--method", "sac-demo", "--updates", "6", "--hidden", "16,16",
                     "--pretrain-updates", "2", "--set", "num_initial_demos=1", "--set", "random_interactions=20",
                     "--set", "replay_capacity=5000", "--out", str(tmp_path / "runs"), *args])


def test_slide_online_run_command_on_state(tmp_path, capsys):
    assert _run(tmp_path) == 0
    doc = json.loads((tmp_path / "runs" / "slide__sac-demo__s0.json").read_text())
    assert doc["task"] == "slide" and doc["summary"]["updates"] == 6 and doc["summary"]["demo_episodes"] == 1
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["updates"] == 6


def test_slide_online_run_command_with_a_frozen_encoder_pve(tmp_path, capsys):
    torch.manual_seed(0)
    tiny = EncoderConfig(image_size=16, channels=(4, 8), feature_dim=8, regression_dim=5, regression_hidden=16)
    encoder_dir = save_encoder(PveModel(tiny).eval(), tmp_path / "encoders", {"note": "random init"})
    assert _run(tmp_path, "--encoder", str(encoder_dir), "--encoder-cameras", "front_left") == 0
    doc = json.loads((tmp_path / "runs" / "slide__sac-demo-pve__s0.json").read_text())
    assert doc["encoder"]["cameras"] == ["front_left"] and doc["encoder"]["features"] == 8 + 18
    assert doc["summary"]["updates"] == 6 and doc["summary"]["demo_episodes"] == 1


@pytest.mark.parametrize("task, message", [
    ("slide", "No such file"),  # slide is one of serve's tasks: the missing encoder is what is refused
    ("lift_green", "the distributed online learner runs the cage's reach, push_button, slide"),
])
def test_slide_is_one_of_the_distributed_learners_tasks(tmp_path, capsys, port, task, message):
    rc = cli.main(["online", "serve", "--task", task, "--encoder", str(tmp_path / "nowhere"), "--namespace", "slide",
                   "--connect", f"tcp/127.0.0.1:{port}"])  # nothing listens there: refused before any connection
    err = capsys.readouterr().err.strip()
    assert rc == 2 and message in err and "\n" not in err, err
