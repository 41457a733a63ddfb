"""A person at the controls: their keys turned into cage actions, and a policy they can take over.

`TeleopPolicy` is an ordinary `Policy` (reset / act) with one more attribute, `acted_by`, that the
episode runner records on every step. Each `act(obs)` first gathers the keys of this control step:

- real time (default): the keys that arrive until this step's tick (ticks every `control_period_s`),
  so a key pressed while step t-1 runs applies at step t — never lost, at most one step late;
- step gate (`step_gate=True`, for tests and slow-motion driving): the keys up to the next "."; the
  process waits for it, so which keys belong to which step is fixed by their order, not by timing.

Then, if the person holds the controls, the action is theirs (`acted_by` HUMAN), otherwise the base
policy's (`acted_by` POLICY). The base policy is asked every step, even while the person drives, so
its own state (an agent's LSTM, an expert's phase) keeps following the episode it will get back.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
import numpy as np

from actors.cage.env import unpack_proprio
from actors.policies.base import Policy
from actors.teleop.joystick import JoystickInput
from actors.teleop.keys import KEYMAP, TerminalInput
from wire.messages import Actor

log = logging.getLogger(__name__)

ACTION_DIM = 7
SPEED_STEP = 0.25
MIN_SPEED, MAX_SPEED = 0.25, 1.0
DEFAULT_SPEED = 0.5
"""Fraction of full speed one key press commands for one step (0.5: 7.5 mm or 0.075 rad)."""


class HumanControl:
    """What the person has asked for: whether they hold the controls, the gripper, the speed.

    `apply(keys)` takes one control step's keys in the order they were pressed. Movement keys count
    only while the person holds the controls (a stray key never moves an agent's robot); "t" takes
    over, "g" hands back (both only with a policy to hand back to: `can_hand_back`).
    """

    def __init__(self, *, can_hand_back: bool, speed: float = DEFAULT_SPEED) -> None:
        self.can_hand_back = can_hand_back
        self.in_control = not can_hand_back
        self.gripper_closed = False
        self.speed = speed
        self.quit = False
        self.help = False  # set when "h" was pressed; the display clears it after showing the help

    def start_episode(self) -> None:
        """A new episode starts with the policy driving (or the person, with no policy) and the gripper open."""
        self.in_control = not self.can_hand_back
        self.gripper_closed = False

    def apply(self, keys: Iterable[str], gripper_closed_now: bool, analog: np.ndarray | None = None) -> np.ndarray | None:
        """The person's action (7,) float32 for this step if they hold the controls after `keys`, else None.

        `gripper_closed_now` is the gripper state the cage reports; taking over starts from it, so
        taking the controls never drops what the policy holds. `analog` (6,): a stick's velocity
        fractions, added to the keys' impulses.
        """
        velocity = np.zeros(6, np.float64)
        for key in keys:
            command = KEYMAP.get(key)
            if command is None:
                continue
            if command.kind == "take_over" and self.can_hand_back and not self.in_control:
                self.in_control, self.gripper_closed = True, gripper_closed_now
                velocity[:] = 0.0
            elif command.kind == "give_back" and self.can_hand_back:
                self.in_control = False
            elif command.kind == "quit":
                self.quit = True
            elif command.kind == "help":
                self.help = True
            elif command.kind == "speed":
                self.speed = float(np.clip(self.speed + command.sign * SPEED_STEP, MIN_SPEED, MAX_SPEED))
            elif not self.in_control:
                continue
            elif command.kind == "axis":
                velocity[command.axis] += command.sign * self.speed
            elif command.kind == "gripper":
                self.gripper_closed = not self.gripper_closed
        if not self.in_control:
            return None
        if analog is not None:
            velocity += analog
        action = np.empty(ACTION_DIM, np.float32)
        action[:6] = np.clip(velocity, -1.0, 1.0)
        action[6] = 1.0 if self.gripper_closed else -1.0
        return action


class TeleopPolicy:
    """The person, or the base policy while they let it drive; see the module docstring."""

    def __init__(
        self,
        base: Policy | None,
        keyboard: TerminalInput,
        stop: threading.Event,
        *,
        control_period_s: float = 0.1,
        step_gate: bool = False,
        status: Callable[[TeleopPolicy], None] | None = None,
        joysticks: Sequence[JoystickInput] = (),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.base = base
        self.control = HumanControl(can_hand_back=base is not None)
        self.keyboard = keyboard
        self.stop = stop
        self.control_period_s = control_period_s
        self.step_gate = step_gate
        self.status = status
        self.joysticks = tuple(joysticks)
        self.clock = clock
        self.acted_by = Actor.HUMAN if base is None else Actor.POLICY
        self.step = 0
        """Time step index of the next (or current) `act` in this episode."""
        self._tick: float | None = None  # clock time at which the current step's keys close
        self._queued: list[str] = []  # step-gate mode: keys read beyond the current step's "."

    @property
    def name(self) -> str:
        return "human" if self.base is None else self.base.name

    @property
    def version(self) -> int:
        return getattr(self.base, "version", 0)

    def reset(self, seed: int) -> None:
        if self.base is not None:
            self.base.reset(seed)
        self.control.start_episode()
        self.acted_by = Actor.HUMAN if self.control.in_control else Actor.POLICY
        self.step = 0
        self._tick = None

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        if self.status is not None:
            self.status(self)
        keys = self._gate_keys() if self.step_gate else self._realtime_keys()
        analog = None
        for device in self.joysticks:  # buttons act after this step's keys; sticks add their deflection
            keys += device.read()
            analog = device.velocity() if analog is None else analog + device.velocity()
        policy_action = None if self.base is None else np.asarray(self.base.act(observation), np.float32)
        gripper_now = bool(unpack_proprio(observation["proprio"])["gripper_command"][0] > 0.5)
        human_action = self.control.apply(keys, gripper_now, analog)
        if self.control.quit or self.keyboard.closed:
            self.stop.set()  # ends the session like Ctrl-C: this episode is kept, marked aborted
        self.step += 1
        if human_action is not None:
            self.acted_by = Actor.HUMAN
            return human_action
        self.acted_by = Actor.POLICY
        return policy_action

    def _realtime_keys(self) -> list[str]:
        """The keys pressed until this step's tick; then the next tick is one control period later."""
        now = self.clock()
        if self._tick is None or now > self._tick + self.control_period_s:
            self._tick = now  # first step, or fell behind (slow step): don't try to catch up
        keys: list[str] = []
        while not self.stop.is_set() and not self.keyboard.closed and (remaining := self._tick - self.clock()) > 0:
            keys += self.keyboard.read(remaining)
        keys += self.keyboard.read(0.0)
        self._tick += self.control_period_s
        return keys

    def _gate_keys(self) -> list[str]:
        """The keys up to (not including) the next "." — waiting for it, but noticing a stop within 0.1 s."""
        while "." not in self._queued and not self.stop.is_set() and not self.keyboard.closed:
            self._queued += self.keyboard.read(0.1)
        if "." in self._queued:
            cut = self._queued.index(".")
            keys, self._queued = self._queued[:cut], self._queued[cut + 1:]
            return keys
        keys, self._queued = self._queued, []
        return keys

    def close(self) -> None:
        if self.base is not None and hasattr(self.base, "close"):
            self.base.close()
        for device in self.joysticks:
            device.close()
