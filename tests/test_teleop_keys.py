"""The teleop keyboard: bytes to keys, keys to actions, who acted to episode type, and the real tty mode."""

from __future__ import annotations

import os
import termios
import threading

import numpy as np
import pytest

from actors.teleop.control import DEFAULT_SPEED, HumanControl, TeleopPolicy
from actors.teleop.joystick import (
    GAMEPAD, JS_EVENT, JS_EVENT_AXIS, JS_EVENT_BUTTON, JS_EVENT_INIT, SPACEMOUSE, JoystickInput, device_map_for,
)
from actors.teleop.keys import KEYMAP, KeyDecoder, TerminalInput
from actors.runner import type_by_who_acted
from tests import samples
from wire.messages import Actor, EpisodeType


def test_decoder_names_letters_arrows_and_space():
    assert KeyDecoder().feed(b"wA \x1b[A\x1b[D\x1bOB.") == ["w", "a", "space", "up", "left", "down", "."]


def test_decoder_drops_unknown_escape_sequences_whole():
    # Page Up (ESC [ 5 ~), F5 on the Linux console (ESC [ [ E), Alt+x: none may read as "[", "5", "~", "x"...
    assert KeyDecoder().feed(b"\x1b[5~w\x1b[[Es\x1bxd\x1b[1;5Ar") == ["w", "s", "d", "r"]


def test_decoder_keeps_a_sequence_split_across_reads():
    d = KeyDecoder()
    assert d.feed(b"w\x1b") == ["w"]
    assert d.feed(b"[") == []
    assert d.feed(b"Cs") == ["right", "s"]


def test_lone_escape_never_eats_the_next_key():
    d = KeyDecoder()
    assert d.feed(b"\x1b") == []
    assert d.feed(b"w") == ["w"]


def test_control_bytes_and_non_ascii_are_ignored():
    assert KeyDecoder().feed("\x01é\x00w".encode()) == ["w"]


def _gripper(action):
    return action[6]


def test_each_press_is_an_impulse_for_one_step_and_presses_add_up():
    c = HumanControl(can_hand_back=False)
    np.testing.assert_array_equal(c.apply(["w"], False), [DEFAULT_SPEED, 0, 0, 0, 0, 0, -1])
    np.testing.assert_array_equal(c.apply([], False), [0, 0, 0, 0, 0, 0, -1])  # nothing held over
    np.testing.assert_array_equal(c.apply(["w", "w", "w", "s"], False), [1, 0, 0, 0, 0, 0, -1])  # 1.5 - 0.5, clipped
    np.testing.assert_array_equal(c.apply(["d", "r", "o", "k", "j"], False), [0, -0.5, 0.5, 0.5, -0.5, 0.5, -1])
    np.testing.assert_array_equal(c.apply(["up", "left", "f", "u", "i", "l"], False), [0.5, 0.5, -0.5, -0.5, 0.5, -0.5, -1])


def test_gripper_toggles_and_speed_steps_within_limits():
    c = HumanControl(can_hand_back=False)
    assert _gripper(c.apply(["space"], False)) == 1 and _gripper(c.apply([], False)) == 1
    assert _gripper(c.apply(["space"], False)) == -1
    assert c.apply(["]", "w"], False)[0] == 0.75
    assert c.apply(["]", "]", "]", "w"], False)[0] == 1.0 and c.speed == 1.0
    assert c.apply(["[", "[", "[", "[", "[", "w"], False)[0] == 0.25 and c.speed == 0.25


def test_take_over_starts_from_the_cages_gripper_and_stray_keys_do_nothing():
    c = HumanControl(can_hand_back=True)
    assert c.apply(["w", "space", "s"], True) is None and not c.gripper_closed  # the policy drives: ignored
    action = c.apply(["w", "t", "a"], True)  # "w" came before the takeover: ignored
    np.testing.assert_array_equal(action, [0, 0.5, 0, 0, 0, 0, 1])  # holds what the policy held
    assert c.apply(["t"], False) is not None and c.gripper_closed  # already in control: no reset
    assert c.apply(["w", "g"], True) is None and not c.in_control  # handed back within the step
    c.start_episode()
    assert not c.in_control


def test_teleop_cannot_hand_back_and_q_h_are_flags():
    c = HumanControl(can_hand_back=False)
    assert c.apply(["g", "q", "h"], False) is not None
    assert c.in_control and c.quit and c.help


def test_every_named_key_has_a_command():
    assert {"w", "s", "a", "d", "r", "f", "u", "o", "i", "k", "j", "l", "space", "t", "g", "q", "."} <= set(KEYMAP)


def test_episode_type_follows_who_acted():
    policy_only = samples.batch()
    one_human_step = samples.batch(first_step=4, acted_by=np.array([0, 0, 1, 0], np.uint8))
    start = samples.start()  # scripted
    assert type_by_who_acted(start, [policy_only]) is start
    assert type_by_who_acted(start, [policy_only, one_human_step]).episode_type == EpisodeType.INTERVENTION
    assert type_by_who_acted(start, [policy_only, one_human_step]).episode_id == start.episode_id
    teleop = samples.start(episode_type=EpisodeType.TELEOPERATION)
    assert type_by_who_acted(teleop, [one_human_step]).episode_type == EpisodeType.TELEOPERATION


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    yield master, slave
    os.close(master)
    os.close(slave)


def test_terminal_input_sets_cbreak_and_restores_even_after_an_exception(pty_pair):
    master, slave = pty_pair
    before = termios.tcgetattr(slave)
    with pytest.raises(RuntimeError):
        with TerminalInput(slave) as keyboard:
            inside = termios.tcgetattr(slave)
            assert not inside[3] & termios.ICANON and not inside[3] & termios.ECHO
            assert inside[3] & termios.ISIG  # Ctrl-C still interrupts
            os.write(master, b"w\x1b[B ")
            assert keyboard.read(5.0) == ["w", "down", "space"]  # no Enter needed
            assert keyboard.read(0.0) == []
            raise RuntimeError("boom")
    assert termios.tcgetattr(slave) == before


def test_step_gate_binds_keys_to_steps_by_order(pty_pair):
    master, slave = pty_pair
    obs = {"proprio": np.zeros(24, np.float32)}
    with TerminalInput(slave) as keyboard:
        policy = TeleopPolicy(None, keyboard, threading.Event(), step_gate=True)
        policy.reset(0)
        os.write(master, b"w.ww..s")  # step 0: w; step 1: w w; step 2: nothing; step 3: s (then ".")
        assert policy.act(obs)[0] == 0.5 and policy.acted_by == Actor.HUMAN
        assert policy.act(obs)[0] == 1.0
        assert policy.act(obs)[0] == 0.0
        os.write(master, b".")
        assert policy.act(obs)[0] == -0.5
        assert policy.step == 4


def _js(kind: int, number: int, value: int) -> bytes:
    return JS_EVENT.pack(0, value, kind, number)


def test_joystick_events_from_a_descriptor_drive_axes_and_buttons():
    r, w = os.pipe()
    os.set_blocking(r, False)
    pad = JoystickInput(r, GAMEPAD, "pad")
    try:
        assert pad.read() == [] and not pad.velocity().any()
        # initial state (ignored as presses), left stick pushed fully up, right stick half right, A pressed and released
        os.write(w, _js(JS_EVENT_BUTTON | JS_EVENT_INIT, 0, 1) + _js(JS_EVENT_AXIS, 1, -32767)
                 + _js(JS_EVENT_AXIS, 3, 16384) + _js(JS_EVENT_BUTTON, 0, 1) + _js(JS_EVENT_BUTTON, 0, 0)
                 + _js(JS_EVENT_AXIS, 0, 1000)[:5])  # and half an event: kept for the next read
        assert pad.read() == ["space"]
        v = pad.velocity()
        assert v[0] == pytest.approx(1.0) and v[5] == pytest.approx(-(16384 / 32767 - 0.15) / 0.85) and v[1] == 0
        os.write(w, _js(JS_EVENT_AXIS, 0, 1000)[5:] + _js(JS_EVENT_BUTTON, 2, 1))
        assert pad.read() == ["t"] and pad.velocity()[1] == 0  # 1000/32767 is inside the dead zone
        c = HumanControl(can_hand_back=True)
        assert c.apply(["t"], False, pad.velocity())[0] == pytest.approx(1.0)  # sticks drive once in control
    finally:
        pad.close()
        os.close(w)


def test_spacemouse_is_recognised_by_name():
    assert device_map_for("3Dconnexion SpaceMouse Compact") is SPACEMOUSE
    assert device_map_for("Microsoft X-Box 360 pad") is GAMEPAD


def test_cli_modes_and_their_policies():
    from actors.teleop.main import config_from_args
    from deploy.cli import build_parser

    parse = lambda *argv: config_from_args(build_parser().parse_args(["teleop", *argv]))  # noqa: E731
    teleop = parse()
    assert teleop.mode == "teleop" and teleop.actor.policy == "human" and teleop.actor.episode_type == "teleoperation"
    assert teleop.actor.batch_steps == 1  # a person's steps stream as they happen
    intervene = parse("intervene", "--policy", "agent:lift_green", "--mode", "client")  # --mode is the bus's
    assert intervene.mode == "intervene" and intervene.actor.policy == "agent:lift_green"
    assert intervene.actor.episode_type is None and intervene.actor.bus.mode == "client"
    with pytest.raises(SystemExit, match="needs --policy"):
        parse("intervene")
    with pytest.raises(SystemExit, match="intervene mode"):
        parse("--policy", "expert")
