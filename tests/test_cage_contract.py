"""Contract suite for the cage environments (usable for any gymnasium env via `make_env`)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from actors.cage import CAMERA_SHAPES, GYM_IDS, TASKS, CageEnv, config_hash, eval_configs, sample_config
from actors.cage.configs import EVAL_SET_SIZE, RIGID_SHAPES, UNSEEN_SHAPES

ENV_IDS = sorted(GYM_IDS.values())


def make_env(env_id: str, **kwargs) -> gym.Env:
    kwargs.setdefault("cameras", ())
    return gym.make(env_id, **kwargs)


def _rollout(env: gym.Env, seed: int, steps: int) -> list[dict]:
    obs, _ = env.reset(seed=seed)
    action_rng = np.random.default_rng(123)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(action_rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(obs)
    return out


def _assert_obs_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_spaces_conform(env_id):
    env = make_env(env_id)
    try:
        assert isinstance(env.action_space, gym.spaces.Box)
        assert env.action_space.shape == (7,) and env.action_space.dtype == np.float32
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for key in ("progress", "success", "config_hash", "end_reason", "episode_success"):
            assert key in info
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert all(obs[k].dtype == env.observation_space[k].dtype for k in obs)
            assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
            assert 0.0 <= info["progress"] <= 1.0
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_deterministic_under_seed(env_id):
    first, second = make_env(env_id), make_env(env_id)
    try:
        for a, b in zip(_rollout(first, 7, 5), _rollout(second, 7, 5)):
            _assert_obs_equal(a, b)
    finally:
        first.close()
        second.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_different_seeds_differ(env_id):
    env = make_env(env_id)
    try:
        a, _ = env.reset(seed=1)
        b, _ = env.reset(seed=2)
        assert not np.array_equal(a["privileged"], b["privileged"])
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_episode_ends_at_max_steps(env_id):
    env = make_env(env_id)
    base = env.unwrapped
    try:
        env.reset(seed=0)
        # move away from the start pose upwards and keep still: no task succeeds like this
        action = np.zeros(7, np.float32)
        action[2] = 1.0
        for step in range(1, base.max_steps + 1):
            _, _, terminated, truncated, info = env.step(action)
            assert not terminated
            if step < base.max_steps:
                assert not truncated and info["end_reason"] is None
        assert truncated and info["end_reason"] == "time_limit"
    finally:
        env.close()


def test_camera_images_non_trivial():
    env = CageEnv("lift_green", cameras=tuple(CAMERA_SHAPES))
    try:
        obs, _ = env.reset(seed=0)
        for cam, shape in CAMERA_SHAPES.items():
            assert obs[cam].shape == shape and obs[cam].dtype == np.uint8
            assert obs[cam].std() > 10, cam
        obs2, *_ = env.step(np.array([1, 0, -1, 0, 0, 0, 1], np.float32))
        assert not np.array_equal(obs["wrist"], obs2["wrist"])  # the wrist camera moved
        frame = env.render()
        assert frame.shape == CAMERA_SHAPES["front_left"]
    finally:
        env.close()


def test_reset_options_select_config():
    env = CageEnv("lift_green", cameras=())
    try:
        config = eval_configs("lift_green", "hard")[4]
        _, info = env.reset(options={"eval_set": "hard", "index": 4})
        assert env.config == config and info["config_hash"] == config_hash(config)
        _, info = env.reset(seed=3, options={"config": config})
        assert env.config == config
    finally:
        env.close()


def test_safety_cut_when_object_leaves_basket():
    env = CageEnv("lift_green", cameras=())
    try:
        env.reset(seed=0)
        qadr = env.model.joint("blue_free").qposadr[0]
        env.data.qpos[qadr:qadr + 3] = (0.4, 0.0, 0.0)
        _, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
        assert truncated and not terminated and info["end_reason"] == "safety" and reward == 0.0
    finally:
        env.close()


# --- configurations -------------------------------------------------------------------------------


@pytest.mark.parametrize("task", sorted(TASKS))
def test_eval_sets_fixed_and_sized(task):
    for name in ("normal", "hard", "unseen"):
        configs = eval_configs(task, name)
        assert len(configs) == EVAL_SET_SIZE
        assert [config_hash(c) for c in configs] == [config_hash(c) for c in eval_configs(task, name)]
        assert len({config_hash(c) for c in configs}) == EVAL_SET_SIZE


def test_unseen_shapes_only_in_unseen():
    for task in TASKS:
        for condition in ("train", "normal", "hard"):
            for seed in range(60):
                shapes = {o.shape for o in sample_config(task, seed, condition).objects}
                assert shapes <= set(RIGID_SHAPES), (task, condition, seed, shapes)
        for config in eval_configs(task, "unseen"):
            assert {o.shape for o in config.objects} <= set(UNSEEN_SHAPES)


def test_config_hash_is_canonical():
    config = sample_config("stack_green_on_red", 5)
    assert config_hash(config) == config_hash(sample_config("stack_green_on_red", 5))
    assert len(config_hash(config)) == 64
    moved = dataclasses.replace(config, gripper_start=(0.0, 0.0, 0.12))
    assert config_hash(moved) != config_hash(config)
