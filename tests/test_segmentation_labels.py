"""Labels for free (issue 17, item 1): per-camera depth and segmentation rendered by MuJoCo, recorded in
episodes only when asked for."""

from __future__ import annotations

import dataclasses
import math
import threading
import types

import mujoco
import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from actors.cage import CAMERA_SHAPES, CageEnv, eval_configs, sample_config
from actors.cage.labels import (
    BACKGROUND,
    FLOOR_WALLS,
    GRIPPER,
    OBJECTS,
    ROBOT,
    SEGMENTATION_CLASSES,
    TABLE,
    far_clip_m,
    geom_classes,
)
from actors.config import ActorConfig
from actors.episodes import run_episodes
from actors.policies import make_policy
from actors.runner import run_episode
from actors.service import ActorService
from actors.sinks import McapDirectorySink
from storage_service.client import NesReader
from tests.inprocess import running_storage
from wire.bus import BusConfig
from wire.episode_file import concat_batches, read_episode_file, write_episode_file
from wire.errors import WireError
from wire.messages import EpisodeEnd, EpisodeStart, StepBatch, StreamSpec

CAMERAS = ("front_left", "back_left", "wrist")


def _camera_geometry(env: CageEnv, camera: str):
    """World position, rotation (columns: camera x, y, z; it looks along -z) and focal length in pixels."""
    cid = env.model.camera(camera).id
    height = CAMERA_SHAPES[camera][0]
    focal = (height / 2) / math.tan(math.radians(float(env.model.cam_fovy[cid])) / 2)
    return env.data.cam_xpos[cid].copy(), env.data.cam_xmat[cid].reshape(3, 3).copy(), focal


def _pixel_of(env: CageEnv, camera: str, point) -> tuple[int, int]:
    """(row, column), row 0 at the top, of a world point in the camera's image."""
    pos, rot, focal = _camera_geometry(env, camera)
    x, y, z = rot.T @ (np.asarray(point, float) - pos)
    height, width, _ = CAMERA_SHAPES[camera]
    return int(height / 2 - focal * y / -z), int(width / 2 + focal * x / -z)


def _button_in_corner_env(**kwargs) -> tuple[CageEnv, dict]:
    """push_button with its button moved into a corner: the basket's middle is bare floor."""
    env = CageEnv("push_button", labels=True, **kwargs)
    config = dataclasses.replace(sample_config("push_button", 0, "normal"), target=(0.12, -0.12, 0.026))
    obs, _ = env.reset(options={"config": config})
    return env, obs


def test_segmentation_and_depth_streams_have_their_declared_spaces():
    env = CageEnv("lift_green", labels=True)
    try:
        obs, _ = env.reset(seed=1)
        assert env.observation_space.contains(obs)
        for cam in CAMERAS:
            h, w, _ = CAMERA_SHAPES[cam]
            depth, seg = obs[f"{cam}_depth"], obs[f"{cam}_segmentation"]
            assert depth.dtype == np.float32 and depth.shape == (h, w) and np.all(np.isfinite(depth)) and depth.min() > 0
            assert seg.dtype == np.uint8 and seg.shape == (h, w) and seg.max() < len(SEGMENTATION_CLASSES)
    finally:
        env.close()


def test_segmentation_and_depth_are_mujoco_renderers_own():
    """The rig's two-pass render gives exactly what mujoco.Renderer's depth and segmentation modes give
    (its (object id, type) pairs mapped through the geom classes), and the same RGB as without labels."""
    env = CageEnv("lift_green", labels=True)
    plain = CageEnv("lift_green")
    try:
        obs, _ = env.reset(seed=2)
        plain_obs, _ = plain.reset(seed=2)
        classes = geom_classes(env.model)
        for cam in CAMERAS:
            np.testing.assert_array_equal(obs[cam], plain_obs[cam])
            h, w, _ = CAMERA_SHAPES[cam]
            renderer = mujoco.Renderer(env.model, h, w)
            try:
                renderer.update_scene(env.data, cam)
                renderer.enable_depth_rendering()
                np.testing.assert_array_equal(obs[f"{cam}_depth"], renderer.render())
                renderer.enable_segmentation_rendering()
                ids = renderer.render()  # (h, w, 2): object id, object type; -1 for nothing
            finally:
                renderer.close()
            expected = np.full((h, w), BACKGROUND, np.uint8)
            geoms = ids[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
            expected[geoms] = classes[ids[..., 0][geoms]]
            np.testing.assert_array_equal(obs[f"{cam}_segmentation"], expected)
    finally:
        env.close()
        plain.close()


def test_segmentation_and_depth_agree_with_the_camera_to_table_distance():
    """Each camera's central ray meets the bare basket floor (z = 0): the depth there is the z-depth of that
    point, the class is the table, and pixels that see nothing read the far clipping distance."""
    env, obs = _button_in_corner_env()
    try:
        for cam in CAMERAS:
            pos, rot, _ = _camera_geometry(env, cam)
            forward = -rot[:, 2]
            expected = -pos[2] / forward[2]  # along the optical axis down to the floor
            h, w, _ = CAMERA_SHAPES[cam]
            centre = (slice(h // 2 - 1, h // 2 + 1), slice(w // 2 - 1, w // 2 + 1))  # the 2 x 2 around the axis
            assert abs(float(obs[f"{cam}_depth"][centre].mean()) - expected) < 0.003, cam
            assert np.all(obs[f"{cam}_segmentation"][centre] == TABLE), cam
        sky = obs["front_left_segmentation"] == BACKGROUND
        assert sky.any() and np.allclose(obs["front_left_depth"][sky], far_clip_m(env.model))
    finally:
        env.close()


def test_segmentation_classes_appear_where_expected():
    """Objects' pixels where their centres project, the gripper's fingers in the wrist camera, the wrist
    flange (robot) and the floor around the basket in the basket cameras, and the button as an object."""
    env = CageEnv("lift_green", labels=True)
    try:
        config = eval_configs("lift_green", "normal")[0]
        obs, _ = env.reset(options={"config": config})
        for name in ("red", "green", "blue"):
            top = env.data.body(name).xpos + [0, 0, 0.5 * config.object(name).size[-1]]  # above the centre
            row, col = _pixel_of(env, "front_left", top)
            assert obs["front_left_segmentation"][row, col] == OBJECTS, name
        for cam in ("front_left", "back_left"):
            seg = obs[f"{cam}_segmentation"]
            assert {FLOOR_WALLS, TABLE, ROBOT, GRIPPER, OBJECTS} <= set(np.unique(seg).tolist()), cam
        wrist = obs["wrist_segmentation"]
        assert (wrist == GRIPPER).mean() > 0.05  # the open fingers hang into its view
        assert ROBOT not in wrist  # the flange is behind the camera
    finally:
        env.close()
    env, obs = _button_in_corner_env(cameras=("front_left",))
    try:
        row, col = _pixel_of(env, "front_left", (0.12, -0.12, 0.026))
        assert obs["front_left_segmentation"][row, col] == OBJECTS
    finally:
        env.close()


def _labelled_episode():
    env = CageEnv("reach", cameras=("front_left", "wrist"), labels=True)
    try:
        messages = list(run_episode(env, make_policy("expert", "reach", 0), actor_id="a0", seed=3))
    finally:
        env.close()
    start, end = messages[0], messages[-1]
    assert isinstance(start, EpisodeStart) and isinstance(end, EpisodeEnd)
    return start, [m for m in messages if isinstance(m, StepBatch)], end


def test_segmentation_and_depth_episode_round_trips_through_the_episode_file(tmp_path):
    start, batches, end = _labelled_episode()
    kinds = {s.name: (s.kind, s.dtype, s.shape) for s in start.streams}
    assert kinds["front_left_depth"] == ("depth", "float32", (80, 128))
    assert kinds["wrist_segmentation"] == ("segmentation", "uint8", (96, 128))
    path = write_episode_file(tmp_path / "ep.mcap", start, batches, end)
    data = read_episode_file(path)
    assert data.start == start and data.end == end and data.steps == concat_batches(batches)
    with open(path, "rb") as f:  # the stock reader sees Foxglove images with depth and mono encodings
        reader = make_reader(f)
        encodings = {}
        for schema, channel, message in reader.iter_messages(topics=["/camera/wrist_depth", "/camera/wrist_segmentation"]):
            assert schema.name == "foxglove.RawImage"
            encodings[channel.topic] = RawImage.FromString(message.data).encoding
    assert encodings == {"/camera/wrist_depth": "32FC1", "/camera/wrist_segmentation": "mono8"}


def test_segmentation_flag_of_run_episodes_records_labels_and_stays_off_by_default(tmp_path):
    sink = McapDirectorySink(tmp_path / "on")
    run_episodes("reach", "expert", 1, cameras=("wrist",), sink=sink, labels=True)
    steps = read_episode_file(sink.written[0]).steps
    assert {"wrist", "wrist_depth", "wrist_segmentation"} <= set(steps.observations)
    assert (steps.observations["wrist_segmentation"] == GRIPPER).any()

    memory = _KeepingSink()
    run_episodes("reach", "expert", 1, cameras=("wrist",), sink=memory)
    start = memory.messages[0]
    assert {s.kind for s in start.streams} == {"camera", "proprio", "privileged"}
    assert set(CageEnv("reach").observation_space.spaces) == {*CAMERAS, "proprio", "privileged"}


class _KeepingSink:
    """Keeps the starts (run_episodes empties a MemorySink after each episode)."""

    def __init__(self) -> None:
        self.messages: list = []

    def send(self, msg) -> None:
        if isinstance(msg, EpisodeStart):
            self.messages.append(msg)

    def close(self) -> None:
        pass


def test_segmentation_flag_on_the_command_lines_and_the_actor_config():
    from deploy.cli import build_parser

    parser = build_parser()
    assert not parser.parse_args(["run-episodes"]).labels and parser.parse_args(["run-episodes", "--labels"]).labels
    assert not parser.parse_args(["actor"]).labels and parser.parse_args(["actor", "--labels"]).labels
    bus = BusConfig.loopback(7447)
    assert ActorConfig(bus=bus).labels is False
    env = ActorService.make_env(types.SimpleNamespace(config=ActorConfig(bus=bus, cameras=("wrist",), labels=True)))
    try:
        assert set(env.observation_space.spaces) == {"wrist", "wrist_depth", "wrist_segmentation", "proprio", "privileged"}
    finally:
        env.close()


def test_segmentation_stream_kinds_are_validated():
    StreamSpec("d", "depth", "float32", (4, 6))
    StreamSpec("s", "segmentation", "uint8", (4, 6))
    with pytest.raises(WireError, match="depth stream"):
        StreamSpec("d", "depth", "uint8", (4, 6))
    with pytest.raises(WireError, match="segmentation stream"):
        StreamSpec("s", "segmentation", "uint8", (4, 6, 1))


def test_segmentation_and_depth_reach_nes_from_a_labelled_actor(tmp_path, port):
    with running_storage(tmp_path / "nes", port, "labels") as running:
        actor = ActorService(ActorConfig(bus=running.client_bus, actor_id="a0", task="reach", policy="expert",
                                         episodes=1, cameras=("wrist",), labels=True,
                                         spool_dir=tmp_path / "spool", drain_timeout_s=30), running.session)
        try:
            assert actor.run(threading.Event()) == 0
        finally:
            actor.close()
        with NesReader(running.config.data_dir) as nes:
            (stored,) = list(nes.episodes("SELECT episode_id FROM episodes"))
            steps = stored.data().steps
    depth, seg = steps.observations["wrist_depth"], steps.observations["wrist_segmentation"]
    assert depth.dtype == np.float32 and depth.shape == (steps.num_steps, 96, 128) and 0.01 < depth.min() < 0.5
    assert seg.dtype == np.uint8 and (seg == GRIPPER).any()
