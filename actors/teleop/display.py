"""What the person sees: a status line in the terminal, and the cameras (a MuJoCo window or Rerun).

`WatchedEnv` wraps the cage: it remembers the last reward and gripper state for the status line and
shows every frame to a `CameraView`. Views: `ViewerWindow` (MuJoCo's passive viewer, when there is
a display) or `RerunCameras` (every step's camera frames into the run's Rerun recording).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Protocol, TextIO

import gymnasium as gym
import numpy as np

from actors.cage.env import unpack_proprio
from actors.teleop.keys import HELP

log = logging.getLogger(__name__)

CLOSE_TIMEOUT_S = 5.0


class CameraView(Protocol):
    def show(self, env: gym.Env, observation: dict[str, np.ndarray], step: int) -> None:
        """Show time step `step` (0 after a reset); `env.unwrapped` is the CageEnv (model, data)."""

    def close(self) -> None: ...


class WatchedEnv(gym.Wrapper):
    """The cage with the person watching: last reward, total, gripper; each frame to `view`."""

    def __init__(self, env: gym.Env, view: CameraView | None = None) -> None:
        super().__init__(env)
        self.view = view
        self.step_index = 0
        self.last_reward = 0.0
        self.total_reward = 0.0
        self.gripper_closed = False

    def _watch(self, obs) -> None:
        if isinstance(obs, dict) and "proprio" in obs:
            self.gripper_closed = bool(unpack_proprio(obs["proprio"])["gripper_command"][0] > 0.5)
        if self.view is not None:
            self.view.show(self.env, obs, self.step_index)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.step_index, self.last_reward, self.total_reward = 0, 0.0, 0.0
        self._watch(obs)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_index += 1
        self.last_reward = float(reward)
        self.total_reward += self.last_reward
        self._watch(obs)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        if self.view is not None:
            self.view.close()
        self.env.close()


class StatusLine:
    """One line per control step: `step 20 | reward 0.00 (total 0.00) | human | gripper open | speed 0.50`.

    On a terminal in real time the line is rewritten in place; in step-gate mode (or to a pipe)
    each step gets its own line, which is what a test reads.
    """

    def __init__(self, out: TextIO, env: WatchedEnv, *, in_place: bool) -> None:
        self.out = out
        self.env = env
        self.in_place = in_place

    def __call__(self, policy) -> None:
        control = policy.control
        if control.help:
            self.message(HELP)
            control.help = False
        who = "human" if control.in_control else f"policy {policy.name}"
        gripper = "closed" if (control.gripper_closed if control.in_control else self.env.gripper_closed) else "open"
        text = (f"step {policy.step} | reward {self.env.last_reward:.2f} (total {self.env.total_reward:.2f}) | "
                f"{who} | gripper {gripper} | speed {control.speed:.2f}")
        self.out.write(f"\r{text}\x1b[K" if self.in_place else text + "\n")
        self.out.flush()

    def message(self, text: str) -> None:
        """A line of its own (help, an episode's summary), never overwritten by the next status."""
        self.out.write(("\r\x1b[K" if self.in_place else "") + text + "\n")
        self.out.flush()


class ViewerWindow:
    """MuJoCo's passive viewer on the cage's model, looking at the basket; in the window, MuJoCo's own
    `[` / `]` cycle through the cage's cameras (front_left, back_left, wrist) and Esc frees the view.

    The cage rebuilds its model on every reset (the objects change), so the window is reopened
    for each episode's model. (Handle.set_images overlays were tried: mujoco 4.0.1 draws them under
    the scene, so they stay hidden.)
    """

    def __init__(self) -> None:
        import glfw
        import mujoco.viewer  # needs a display (GLFW); imported only when one is there

        # The viewer's thread exits the whole process when GLFW cannot start: find out here first.
        if not glfw.init():
            raise RuntimeError(f"GLFW cannot open display {os.environ.get('DISPLAY')!r}")
        glfw.terminate()
        self._launch = mujoco.viewer.launch_passive
        self._handle = None
        self._model = None
        self._failed = False

    def show(self, env: gym.Env, observation, step: int) -> None:
        cage = env.unwrapped
        if cage.model is not self._model and not self._failed:
            self.close()
            try:
                self._handle = self._launch(cage.model, cage.data, show_left_ui=False, show_right_ui=False)
            except Exception as e:  # GLFW cannot open a window on this display: drive blind rather than stop
                log.warning("cannot open MuJoCo's viewer on display %s: %s", os.environ.get("DISPLAY"), e)
                self._failed = True
                return
            self._model = cage.model
            with self._handle.lock():  # look at the basket from the front-left, as the front_left camera does
                self._handle.cam.lookat[:] = (0.0, 0.0, 0.05)
                self._handle.cam.distance, self._handle.cam.azimuth, self._handle.cam.elevation = 0.75, 225.0, -35.0
            log.info("viewer: MuJoCo window open on display %s", os.environ.get("DISPLAY"))
        if self._handle is None or not self._handle.is_running():
            return  # the person closed the window: keep driving from the terminal
        self._handle.sync()

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            # The viewer's (daemon) thread owns GLFW: let it finish tearing down before another window
            # opens or the process exits (exiting under it segfaults). launch_passive does not hand the
            # thread out; it runs mujoco.viewer._launch_internal, which names it.
            for thread in threading.enumerate():
                if "_launch_internal" in thread.name:
                    thread.join(CLOSE_TIMEOUT_S)
        self._handle, self._model = None, None


def open_camera_view(viewer: str, actor_id: str) -> CameraView | None:
    """The view `viewer` asks for ("auto": a window when $DISPLAY is set, else Rerun), or None."""
    if viewer in ("auto", "window") and os.environ.get("DISPLAY"):
        try:
            return ViewerWindow()
        except Exception as e:  # no GLFW, no working GL on this display
            log.warning("cannot open MuJoCo's viewer (%s); falling back to Rerun", e)
    if viewer in ("auto", "rerun"):
        return rerun_camera_view(actor_id)
    return None


class RerunCameras:
    """Every step's camera frames, live, into the run's Rerun recording (the hub `flywheel up` runs).

    Logged at `actors/<actor_id>/teleop/<camera>` on the `teleop_step` timeline (the episode's
    step) and `wall_time`. The actor's usual telemetry (wire/telemetry.py) logs frames from the
    episode messages at a lower rate; an intervene episode's messages are held until it ends, so the
    person's live view must come from the cage itself, every step.
    """

    def __init__(self, actor_id: str, url: str, recording_id: str) -> None:
        import rerun as rr

        from wire import telemetry

        self._rr = rr
        self._encode = telemetry.encode_jpeg
        self._path = lambda camera: telemetry.actor_path(actor_id, "teleop", camera)
        self._rec = rr.RecordingStream(telemetry.APPLICATION_ID, recording_id=recording_id)
        self._rec.connect_grpc(url)

    def show(self, env: gym.Env, observation, step: int) -> None:
        self._rec.set_time("teleop_step", sequence=step)
        self._rec.set_time("wall_time", timestamp=time.time())
        for name, image in observation.items():
            if image.ndim == 3 and image.dtype == np.uint8:
                self._rec.log(self._path(name), self._rr.EncodedImage(contents=self._encode(image), media_type="image/jpeg"))

    def close(self) -> None:
        self._rec.flush(timeout_sec=2.0)
        self._rec.disconnect()


def rerun_camera_view(actor_id: str, env: dict | None = None) -> CameraView | None:
    """The cameras into the run's Rerun recording when one is running (FLYWHEEL_RERUN_URL and
    FLYWHEEL_RERUN_RECORDING_ID set, as `flywheel up` does for its processes), else None."""
    from wire.telemetry import RECORDING_ID_ENV, URL_ENV

    env = os.environ if env is None else env
    url, recording_id = env.get(URL_ENV, ""), env.get(RECORDING_ID_ENV, "")
    if not url or not recording_id:
        log.warning("no display and no Rerun recording (%s unset): the cameras are not shown; "
                    "run with a display, or point %s and %s at a run's Rerun hub", URL_ENV, URL_ENV, RECORDING_ID_ENV)
        return None
    return RerunCameras(actor_id, url, recording_id)
