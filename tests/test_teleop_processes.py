"""`flywheel teleop` as a real process on a pseudo-terminal, with a real storage process on loopback.

The test is the person: it reads the status line the process prints for each step ("step 20 | ..."),
answers with that step's keys, and then checks in NES what was recorded. With `--step-gate` the
process waits for "." before each step, so keys land on exactly the step the test chose: the
takeover window is pinned to the step. The SIGTERM test runs in real time (10 Hz) instead.
"""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import subprocess
import termios
import time
from pathlib import Path

import numpy as np
import pytest

from actors.cage import CageEnv
from actors.cage.env import unpack_proprio
from actors.policies import make_policy
from actors.runner import run_episode
from storage_service.client import NesReader
from deploy.rerun_hub import rerun_binary, rerun_env, start_hub
from tests.cluster import FLYWHEEL, ROOT, Cluster, wait_for
from wire.episode_file import concat_batches
from wire.messages import Actor, StepBatch

pytestmark = pytest.mark.slow

PROMPT = re.compile(rb"step (\d+) \||episode ([0-9a-f]{32}) ended[^\r\n]*")


class PtyTeleop:
    """A `flywheel teleop` process whose stdin and stdout are a pseudo-terminal we hold the other end of."""

    def __init__(self, c: Cluster, *args: str, actor_id: str = "h0", env: dict | None = None) -> None:
        self.master, self.slave = os.openpty()
        self.tty_before = termios.tcgetattr(self.slave)
        self.log_path = c.tmp / f"{actor_id}.log"
        self.proc = subprocess.Popen(
            [*FLYWHEEL, "--log-level", "INFO", "teleop", *args, "--actor-id", actor_id, "--namespace", c.namespace,
             "--connect", c.endpoint, "--spool-dir", str(c.tmp / "spool")],
            cwd=ROOT, stdin=self.slave, stdout=self.slave, stderr=open(self.log_path, "ab"), start_new_session=True,
            env={**os.environ, "MUJOCO_GL": "egl", **(env or {})})
        self.output = b""
        self._seen = 0  # self.output[:_seen] has been matched already

    def expect(self, pattern: re.Pattern, timeout_s: float) -> re.Match:
        """The next match of `pattern` in what the process prints, waiting up to `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            m = pattern.search(self.output, self._seen)
            if m:
                self._seen = m.end()
                return m
            remaining = deadline - time.monotonic()
            if remaining <= 0 or (self.proc.poll() is not None and not self._read(0.0)):
                raise AssertionError(f"no {pattern.pattern!r} from teleop (exit {self.proc.poll()}); printed:\n"
                                     f"{self.output[-1500:].decode(errors='replace')}\nlog:\n{self.log()[-2000:]}")
            self._read(min(remaining, 0.5))

    def _read(self, timeout_s: float) -> bool:
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if ready:
            self.output += os.read(self.master, 65536)
        return bool(ready)

    def type(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def drive(self, keys_at: dict[tuple[int, int], str], episodes: int, timeout_s: float = 45) -> list[str]:
        """Answer each step's prompt with keys_at[(episode, step)] and "."; return the episodes' end lines."""
        ends: list[str] = []
        while len(ends) < episodes:
            m = self.expect(PROMPT, timeout_s)
            if m.group(1) is not None:
                self.type(keys_at.get((len(ends), int(m.group(1))), "") + ".")
            else:
                ends.append(m.group(0).decode())
        return ends

    def wait(self, timeout_s: float = 30) -> int:
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"teleop did not exit; log:\n{self.log()[-2000:]}") from None
        self._read(0.2)
        return rc

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        os.close(self.master)
        os.close(self.slave)


def stored(c: Cluster, actor_id: str):
    with NesReader(c.data_dir) as nes:
        sql = "SELECT episode_id FROM episodes WHERE actor_id = ? ORDER BY start_time_ns"
        return [(e.row, e.data()) for e in nes.episodes(sql, [actor_id])]


def reference_steps(task: str, policy: str, seed: int, episode_seed: int) -> StepBatch:
    """The same episode run here, in-process, by the policy alone (the cage is deterministic)."""
    env = CageEnv(task=task, cameras=())
    try:
        messages = list(run_episode(env, make_policy(policy, task, seed), actor_id="ref", seed=episode_seed))
    finally:
        env.close()
    return concat_batches(m for m in messages if isinstance(m, StepBatch))


@pytest.fixture
def cluster(tmp_path):
    c = Cluster(tmp_path)
    c.storage()
    wait_for(lambda: c.storage_status(timeout_s=1.0), 30, "storage to answer its status query")
    yield c
    c.stop_all()


def test_intervention_window_is_recorded_exactly_and_typed_intervention(cluster):
    c = cluster
    p = PtyTeleop(c, "intervene", "--policy", "random_watcher", "--task", "lift_green", "--episodes", "2", "--seed", "5",
                  "--cameras", "none", "--step-gate", "--viewer", "none")
    try:
        keys = {(0, 10): "w",  # the policy drives: ignored
                (0, 20): "t", (0, 21): "w", (0, 22): "w", (0, 25): "ww", (0, 26): "s", (0, 27): " ", (0, 30): "t",
                (0, 40): "g", (0, 41): "w",
                (1, 5): "w s"}  # episode 1: nobody takes over
        ends = p.drive(keys, episodes=2)
        assert p.wait() == 0, p.log()[-2000:]
        assert termios.tcgetattr(p.slave) == p.tty_before, "terminal not restored"
    finally:
        p.close()
    assert "201 steps, 20 by the person, type intervention" in ends[0], ends
    assert "201 steps, 0 by the person, type random_watcher" in ends[1], ends
    (row0, ep0), (row1, ep1) = stored(c, "h0")
    assert (row0.episode_type, row1.episode_type) == ("intervention", "random_watcher")
    assert ep0.start.episode_type == "intervention" and ep0.start.policy_name == "random_watcher"  # the file agrees
    assert row0.complete and row1.complete and row0.num_steps == row1.num_steps == 201

    expected = np.zeros(201, np.uint8)
    expected[20:40] = Actor.HUMAN  # "t" sent with step 20's keys, "g" with step 40's
    np.testing.assert_array_equal(ep0.steps.acted_by, expected)
    np.testing.assert_array_equal(ep1.steps.acted_by, np.zeros(201, np.uint8))

    a = ep0.steps.action
    closed = a[20, 6]  # taking over keeps the gripper as the policy left it
    assert closed == (1.0 if unpack_proprio(ep0.steps.observations["proprio"][20])["gripper_command"][0] > 0.5 else -1.0)
    np.testing.assert_array_equal(a[20], [0, 0, 0, 0, 0, 0, closed])
    np.testing.assert_array_equal(a[21], [0.5, 0, 0, 0, 0, 0, closed])
    np.testing.assert_array_equal(a[23], [0, 0, 0, 0, 0, 0, closed])  # an impulse lasts one step
    np.testing.assert_array_equal(a[25], [1.0, 0, 0, 0, 0, 0, closed])
    np.testing.assert_array_equal(a[26], [-0.5, 0, 0, 0, 0, 0, closed])
    np.testing.assert_array_equal(a[27:40, 6], -closed)  # space toggled it

    # Where the policy drove, it is exactly the policy alone: keys then change nothing.
    ref0 = reference_steps("lift_green", "random_watcher", 5, 5)
    np.testing.assert_array_equal(a[:20], ref0.action[:20])
    ref1 = reference_steps("lift_green", "random_watcher", 5, 6)
    np.testing.assert_array_equal(ep1.steps.action, ref1.action)
    np.testing.assert_array_equal(ep1.steps.reward, ref1.reward)


def rrd_rows(rrd: Path, entity: str) -> int:
    """Rows logged at `entity` in a `.rrd`, as `rerun rrd print` lists its chunks."""
    listing = subprocess.run([rerun_binary(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60,
                             env=rerun_env(rrd.parent / "rerun_config")).stdout
    return sum(int(m.group(1)) for m in re.finditer(rf"with (\d+) rows \([^)]*\) - {re.escape(entity)} - ", listing))


def test_teleop_episodes_are_demonstrations_driven_by_the_keys(cluster):
    c = cluster
    hub = start_hub(c.tmp / "rerun")  # no display here: the cameras go to the run's Rerun recording, every step
    p = PtyTeleop(c, "--task", "reach", "--episodes", "1", "--seed", "3", "--cameras", "front_left", "--step-gate",
                  env=hub.env)
    try:
        p.expect(re.compile(rb"keys: w/s"), 30)  # the help line comes first
        keys = {(0, 0): "h", (0, 3): "w", (0, 4): "r", (0, 5): "ww", (0, 6): "\x1b[A", (0, 7): " ", (0, 8): "]w",
                (0, 9): "t", (0, 10): "g", (0, 11): "W"}
        p.drive(keys, episodes=1)
        assert p.wait() == 0, p.log()[-2000:]
        assert termios.tcgetattr(p.slave) == p.tty_before, "terminal not restored"
    finally:
        p.close()
        rrd = hub.stop()
    assert b"step 1 | reward" in p.output and p.output.count(b"keys: w/s") == 2  # start, and after "h"
    [(row, ep)] = stored(c, "h0")
    assert row.episode_type == "teleoperation" and row.policy_name == "human" and row.complete
    n = row.num_steps
    np.testing.assert_array_equal(ep.steps.acted_by, np.ones(n, np.uint8))
    assert ep.steps.observations["front_left"].shape == (n, 80, 128, 3)
    a = ep.steps.action
    gripper = np.where(np.arange(n) >= 7, 1.0, -1.0)
    gripper[-1] = 0.0  # LAST: no action
    np.testing.assert_array_equal(a[:, 6], gripper)
    moves = {3: (0, 0.5), 4: (2, 0.5), 5: (0, 1.0), 6: (0, 0.5), 8: (0, 0.75), 11: (0, 0.75)}
    expected = np.zeros((n, 6), np.float32)
    for step, (axis, value) in moves.items():
        expected[step, axis] = value
    np.testing.assert_array_equal(a[:, :6], expected)
    assert rrd_rows(rrd, "/actors/h0/teleop/front_left") == n  # the reset frame and every step's


def test_real_time_ctrl_z_and_sigterm_restore_the_terminal_and_keep_the_episode(cluster):
    c = cluster
    p = PtyTeleop(c, "--task", "lift_green", "--episodes", "1", "--cameras", "none", "--viewer", "none")
    try:
        p.expect(re.compile(rb"step 5 \|"), 30)
        began = time.monotonic()
        p.type("w")  # one press, between two ticks: applies at exactly one step
        p.expect(re.compile(rb"step 15 \|"), 10)
        assert time.monotonic() - began > 0.5, "not paced at 10 Hz"
        p.proc.send_signal(signal.SIGTSTP)  # Ctrl-Z: the shell gets its terminal back while stopped...
        wait_for(lambda: termios.tcgetattr(p.slave) == p.tty_before, 10, "the terminal restored on Ctrl-Z")
        p.proc.send_signal(signal.SIGCONT)  # ...and `fg` resumes driving
        wait_for(lambda: not termios.tcgetattr(p.slave)[3] & termios.ICANON, 10, "cbreak mode again after fg")
        p.expect(re.compile(rb"step 18 \|"), 10)
        p.proc.send_signal(signal.SIGTERM)
        assert p.wait(15) == 0, p.log()[-2000:]
        assert termios.tcgetattr(p.slave) == p.tty_before, "terminal not restored after SIGTERM"
    finally:
        p.close()
    rows = wait_for(lambda: c.rows("SELECT episode_id, complete, end_reason, num_steps FROM episodes"), 10,
                    "the stopped episode in NES")
    [(_, complete, end_reason, num_steps)] = rows
    assert not complete and end_reason == "aborted" and 18 <= num_steps < 201
    [(row, ep)] = stored(c, "h0")
    assert row.episode_type == "teleoperation"
    np.testing.assert_array_equal(ep.steps.acted_by, np.ones(num_steps, np.uint8))
    pressed = np.flatnonzero(ep.steps.action[:, 0])
    assert len(pressed) == 1 and 5 <= pressed[0] <= 16, pressed  # not lost, not repeated
    assert ep.steps.action[pressed[0], 0] == 0.5


def test_quit_mid_intervention_hands_on_the_held_steps_as_an_aborted_intervention(cluster):
    c = cluster
    p = PtyTeleop(c, "intervene", "--policy", "expert", "--task", "lift_green", "--episodes", "3", "--cameras", "none",
                  "--step-gate", "--viewer", "none")
    try:
        for step in range(9):
            p.expect(re.compile(rf"step {step} \|".encode()), 30)
            p.type({3: "t", 8: "q"}.get(step, "") + ".")  # take over at step 3, quit at step 8
        assert p.wait() == 0, p.log()[-2000:]
        assert termios.tcgetattr(p.slave) == p.tty_before, "terminal not restored"
    finally:
        p.close()
    assert b"1 acknowledged, 0 left in spool" in p.output, p.output[-500:]
    [(row, ep)] = stored(c, "h0")
    assert row.episode_type == "intervention" and not row.complete and row.end_reason == "aborted"
    # steps 0-8 were chosen (step 8's keys held the "q"); the episode ended there, nothing more was run
    np.testing.assert_array_equal(ep.steps.acted_by, [0, 0, 0, 1, 1, 1, 1, 1, 1])


@pytest.fixture
def x_display():
    """A private X display (Xvfb, no TCP listener) for the viewer window; skipped where Xvfb is not installed."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    r, w = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-nolisten", "tcp", "-screen", "0", "1280x800x24"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    try:
        ready, _, _ = select.select([r], [], [], 20)
        assert ready, "Xvfb did not start"
        yield ":" + os.read(r, 64).decode().strip()
    finally:
        os.close(r)
        xvfb.terminate()
        xvfb.wait(timeout=10)


def test_with_a_display_mujocos_viewer_opens_for_each_episode(cluster, x_display):
    c = cluster
    p = PtyTeleop(c, "--task", "reach", "--episodes", "2", "--cameras", "front_left,wrist", "--step-gate",
                  env={"DISPLAY": x_display})
    try:
        ends = p.drive({(0, 2): "w", (1, 2): "s"}, episodes=2)
        assert p.wait() == 0, p.log()[-2000:]
        assert termios.tcgetattr(p.slave) == p.tty_before, "terminal not restored"
    finally:
        p.close()
    assert p.log().count(f"viewer: MuJoCo window open on display {x_display}") == 2, p.log()[-2000:]
    rows = stored(c, "h0")
    assert [r.episode_type for r, _ in rows] == ["teleoperation", "teleoperation"] and len(ends) == 2
    assert [ep.steps.action[2, 0] for _, ep in rows] == [0.5, -0.5]
