"""The cage's tasks as the online learners see them: state features, sparse rewards, the scripted experts.

What both the in-process loop (`learner.online.loop`, `flywheel online run`) and the distributed learner
(`learner.online.service`, `flywheel online serve`) need to know about the cage lives here: which
entries of the "proprio" and "privileged" streams make each task's feature vector (`task_state_features`:
`state_features`, `slide_features`, `lift_features`, the thesis's 19 + x) or, from pixels, which frozen
encoder reads the cameras before the robot's proprio (`cage_encoder`, `robot_features`: SAC-PVE's input)
or which frames an end-to-end pixel agent learns its own encoder on (`cage_pixels`), lift_green made
sparse (`SparseSuccess`), and SAC-BC's reset to a demonstration's states (`demo_reset_options`).

    task = cage_task("reach")         # an OnlineTask: make_env, features, make_expert, demo_reset_options
    task = cage_task("slide")         # robot state + the block's and the target square's positions
    task = cage_task("reach", cage_encoder(config))   # SAC-PVE: an encoder's features of its cameras + proprio
    task = cage_task("reach", pixels=cage_pixels(config))   # end-to-end pixels: proprio + the cameras' frames
"""

from __future__ import annotations

import dataclasses

import numpy as np

from actors.cage import PRIVILEGED_LAYOUT, PROPRIO_LAYOUT, CageEnv, unpack_proprio
from actors.policies.experts import EXPERTS
from learner.online.config import OnlineConfig
from learner.online.loop import OnlineTask
from learner.online.networks import FrozenEncoder, StateFeatures
from learner.online.pixels import PixelFrames
from learner.online.vision import load_frozen_encoder

SPARSE_LIFT_REWARD = 100.0
"""lift_green made sparse (issue 6, item 4): +100 on the first step the object is lifted, a true terminal."""

_ROBOT = np.r_[tuple(PROPRIO_LAYOUT[k] for k in ("pinch_pos", "pinch_quat", "pinch_euler", "pinch_linvel", "pinch_angvel",
                                                  "finger_width", "gripper_command"))]
"""The robot's pose, velocities and gripper (18): RLBench's proprio has no wrist force/torque, and ours
is heavy-tailed noise from the finger actuators (std 4-45 N, 20-sigma spikes) that the tasks never need."""
_TARGET = np.r_[PRIVILEGED_LAYOUT["target"]]

state_features = StateFeatures(proprio_indices=tuple(_ROBOT), privileged_indices=tuple(_TARGET))
"""Robot state (18) + target / button position (3), float32 (21,): the thesis's 19 + x. A
`learner.online.networks.StateFeatures`, so the online learner's weights carry it and actors apply the same."""

robot_features = StateFeatures(proprio_indices=tuple(_ROBOT))
"""The robot state alone (18): what follows the encoder's image features in SAC-PVE's input (the thesis's
20-wide proprioception; no target, no object: those the cameras must show)."""

slide_features = StateFeatures(proprio_indices=tuple(_ROBOT), privileged_indices=tuple(
    np.r_[PRIVILEGED_LAYOUT["red_pos"], PRIVILEGED_LAYOUT["target"]]))
"""Robot state (18) + the red block's position (3) + the target square's centre (3), float32 (24,): the thesis's
19 + x for its slide block, whose x is "the 3D coordinates of each target object" (the block and the square)."""

lift_features = StateFeatures(proprio_indices=tuple(_ROBOT), privileged_indices=tuple(
    np.r_[tuple(PRIVILEGED_LAYOUT[f"green_{k}"] for k in ("pos", "quat", "linvel"))]))
"""Robot state (18) + the green object's position, orientation and velocity (10), float32 (28,)."""


class SparseSuccess:
    """A cage env whose reward is `reward` on the first step of success, which ends the episode as a true
    terminal, and 0 otherwise: lift_green (1.0 on every lifted step, 200 steps) as a sparse task."""

    def __init__(self, env: CageEnv, reward: float = SPARSE_LIFT_REWARD) -> None:
        self.env, self.reward = env, reward

    def reset(self, **kwargs):
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        if info["success"]:
            return obs, self.reward, True, False, {**info, "episode_success": True}
        return obs, 0.0, terminated, truncated, info

    def __getattr__(self, name):  # config, close, ... of the cage env
        return getattr(self.env, name)


def task_state_features(task: str) -> StateFeatures:
    """The privileged state features of one of the online learner's cage tasks (`learner.online.config.TASKS`)."""
    return {"lift_green": lift_features, "slide": slide_features}.get(task, state_features)


def demo_reset_options(env: CageEnv, observations: list) -> list[dict]:
    """Reset options that start an episode at each state of a demo: the same goal, the gripper where
    the demonstrator's pinch point was (SAC-BC's reset to demonstrations)."""
    config = env.config
    return [{"config": dataclasses.replace(config, gripper_start=tuple(float(v) for v in unpack_proprio(o["proprio"])["pinch_pos"]))}
            for o in observations]


def cage_encoder(config: OnlineConfig) -> FrozenEncoder | None:
    """The frozen encoder `config.encoder` names, reading `config.encoder_cameras` then `robot_features`
    (SAC-PVE's input), or None without one; EncoderRefused (one line) for one that cannot be used."""
    if config.encoder is None:
        return None
    return load_frozen_encoder(config.encoder, config.encoder_cameras, robot_features)


def cage_pixels(config: OnlineConfig) -> PixelFrames | None:
    """The end-to-end pixel agent's frames of `config.pixel_cameras` (`config.pixels`), or None without it."""
    return PixelFrames.of(config) if config.pixels else None


def cage_task(task: str, encoder: FrozenEncoder | None = None, pixels: PixelFrames | None = None) -> OnlineTask:
    """The task on privileged state features; with `encoder` on its features of the cameras it reads (the env
    then renders those cameras) and the robot's proprio; with `pixels` (the end-to-end pixel agent) on the
    robot's proprio, the frames of the cameras stored beside it."""
    if encoder is not None and pixels is not None:
        raise ValueError("a frozen encoder's features or end-to-end pixels, not both")
    cameras = encoder.cameras if encoder is not None else pixels.cameras if pixels is not None else ()
    features = encoder or (robot_features if pixels is not None else task_state_features(task))
    # slide: no reset to a demonstration's states, whose block has moved where a config cannot put it (a
    # config sets the block's start; the gripper would start where the demonstrator pushed it, in the block)
    resets = None if task == "slide" else demo_reset_options
    if task == "lift_green":
        return OnlineTask(make_env=lambda: SparseSuccess(CageEnv(task, cameras=cameras)), features=features,
                          make_expert=lambda seed: EXPERTS[task](seed=seed), demo_reset_options=resets, frames=pixels)
    return OnlineTask(make_env=lambda: CageEnv(task, cameras=cameras), features=features,
                      make_expert=lambda seed: EXPERTS[task](seed=seed), demo_reset_options=resets, frames=pixels)
