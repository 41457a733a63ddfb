"""The human intervention actor: an `ActorService` whose policy is a person at the keyboard.

Episodes take the normal actor path (spool before publish, resent until storage acknowledges).
What differs is the episode type. In teleop mode it is known before the first step
(`teleoperation`) and every step streams as it happens. In intervene mode it depends on what the
person does: `intervention` if they acted on any step, otherwise the base policy's own type
(`agent`, `scripted`, ...). The type travels in EpisodeStart, the first message, so an intervene
episode is held in memory until it ends and then handed to the spool and the bus whole. A stop
(Ctrl-C, SIGTERM, "q") mid-episode hands on what is held at once, and the spool seals it as
`aborted`, as for any actor; only a crash (SIGKILL) loses the episode in progress.

    with TerminalInput(sys.stdin) as keyboard, open_session(config.actor.bus) as session:
        service = TeleopService(config, session, keyboard, stop, sys.stdout)
        service.run()
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import TextIO

import numpy as np
import zenoh

from actors.runner import type_by_who_acted
from actors.service import ActorService
from actors.teleop.config import TeleopConfig
from actors.teleop.control import TeleopPolicy
from actors.teleop.display import StatusLine, WatchedEnv, open_camera_view
from actors.teleop.joystick import open_joysticks
from actors.teleop.keys import HELP, TerminalInput
from wire.messages import Actor, EpisodeEnd, EpisodeStart, Message, StepBatch

class _LoopStop:
    """The stop the actor loop sees: the session's stop, held back while an episode's messages are handed on."""

    def __init__(self, stop: threading.Event) -> None:
        self._stop = stop
        self.deferred = False

    def is_set(self) -> bool:
        return self._stop.is_set() and not self.deferred


class TeleopService(ActorService):
    def __init__(self, config: TeleopConfig, session: zenoh.Session, keyboard: TerminalInput,
                 stop: threading.Event, out: TextIO) -> None:
        self.teleop = config
        self.keyboard = keyboard
        self.stop = stop
        self.out = out
        self._loop_stop = _LoopStop(stop)
        super().__init__(config.actor, session)

    def make_env(self) -> WatchedEnv:
        return WatchedEnv(super().make_env(), open_camera_view(self.teleop.viewer, self.config.actor_id))

    def make_policy(self) -> TeleopPolicy:
        base = None if self.teleop.mode == "teleop" else super().make_policy()
        env: WatchedEnv = self._env
        self.status_line = StatusLine(self.out, env, in_place=self.keyboard.is_tty and not self.teleop.step_gate)
        joysticks = open_joysticks() if self.teleop.joysticks else []
        for device in joysticks:
            self.status_line.message(f"joystick: {device.name}")
        return TeleopPolicy(base, self.keyboard, self.stop, control_period_s=env.unwrapped.control_period_s,
                            step_gate=self.teleop.step_gate, status=self.status_line, joysticks=joysticks)

    def episode_messages(self, seed: int, options: dict | None) -> Iterator[Message]:
        messages = super().episode_messages(seed, options)
        if self.teleop.mode == "teleop":
            for msg in messages:
                self._summarise(msg)
                yield msg
            return
        held: list[Message] = []
        for msg in messages:
            held.append(msg)
            if isinstance(msg, EpisodeEnd) or self.stop.is_set():
                break
        if not held:
            return
        held[0] = type_by_who_acted(held[0], [m for m in held if isinstance(m, StepBatch)])
        for i, msg in enumerate(held):
            self._loop_stop.deferred = i < len(held) - 1  # the loop takes every held message before it sees a stop
            self._summarise(msg)
            yield msg

    def _summarise(self, msg: Message) -> None:
        """The episode's own lines in the terminal: its start, and its end with how many steps the person drove."""
        if isinstance(msg, EpisodeStart):
            self._episode, self._human_steps = msg, 0
        elif isinstance(msg, StepBatch):
            self._human_steps += int(np.count_nonzero(msg.acted_by == Actor.HUMAN))
        elif isinstance(msg, EpisodeEnd):
            self.status_line.message(
                f"episode {msg.episode_id} ended ({msg.end_reason}): {msg.num_steps} steps, {self._human_steps} by the "
                f"person, type {self._episode.episode_type}, success {msg.env_success}, reward {msg.total_reward:.2f}")

    def run(self) -> int:
        """Run the configured episodes until they are done or the stop given at construction is set
        (signals, "q", the end of the input). Returns the episodes left unacknowledged."""
        self.status_line.message(HELP)
        return super().run(self._loop_stop)
