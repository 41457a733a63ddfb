"""The terminal keyboard: bytes from a tty decoded into named keys, and what each key does.

A terminal gives key presses, never releases: a held key arrives as a stream of repeated presses
(the terminal's auto-repeat, typically ~30/s after a ~0.5 s delay). So each press is an impulse:
it adds `speed` to its axis for the next control step only (presses within one step add up, clipped
to [-1, 1]); holding a key keeps the axis moving for as long as the repeats arrive.

    decoder = KeyDecoder()
    decoder.feed(b"w\\x1b[A ")   # -> ["w", "up", "space"]
    KEYMAP["w"]                   # -> Command("axis", axis=0, sign=+1)
"""

from __future__ import annotations

import os
import select
import signal
import sys
import termios
import tty
from dataclasses import dataclass
from typing import TextIO

# CSI sequences of the keys we name (xterm and the Linux console agree on these).
_CSI_KEYS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}
_NAMED_BYTES = {b" ": "space", b"\t": "tab", b"\r": "enter", b"\n": "enter", b"\x7f": "backspace"}
ESC = 0x1B


class KeyDecoder:
    """Turns the bytes a terminal sends into key names; keeps an escape sequence split across reads.

    Printable ASCII is its own name, lowercased ("W" -> "w": Shift or Caps Lock must not change
    what a key does). Arrow keys are "up", "down", "left", "right"; other escape sequences are
    consumed whole and dropped (so `ESC [ 5 ~` never reads as "[", "5", "~").
    """

    def __init__(self) -> None:
        self._pending = b""

    def feed(self, data: bytes) -> list[str]:
        if self._pending == b"\x1b" and data[:1] not in (b"[", b"O"):
            self._pending = b""  # a lone Esc press, not the start of a sequence: never eat the next key
        buf = self._pending + data
        self._pending = b""
        keys: list[str] = []
        i = 0
        while i < len(buf):
            if buf[i] == ESC:
                end = _escape_end(buf, i)
                if end is None:  # incomplete: wait for the rest
                    self._pending = buf[i:]
                    break
                if buf[i + 1:i + 2] in (b"[", b"O") and end - i == 3 and buf[end - 1:end] in _CSI_KEYS:
                    keys.append(_CSI_KEYS[buf[end - 1:end]])
                i = end
                continue
            byte = buf[i:i + 1]
            if byte in _NAMED_BYTES:
                keys.append(_NAMED_BYTES[byte])
            elif 0x21 <= buf[i] <= 0x7E:
                keys.append(byte.decode("ascii").lower())
            i += 1  # other control bytes and non-ASCII are ignored
        return keys

    def flush(self) -> list[str]:
        """Drop a dangling escape prefix (a lone Esc press); returns nothing it could name."""
        self._pending = b""
        return []


def _escape_end(buf: bytes, i: int) -> int | None:
    """Index just past the escape sequence starting at buf[i] (ESC), or None if it is incomplete."""
    if i + 1 >= len(buf):
        return None
    kind = buf[i + 1:i + 2]
    if kind in (b"[", b"O"):  # CSI / SS3: parameters then one final byte in 0x40..0x7E
        j = i + 2
        while j < len(buf):
            if 0x40 <= buf[j] <= 0x7E and not (kind == b"[" and j == i + 2 and buf[j] == ord("[")):
                return j + 1
            j += 1
        return None
    return i + 2  # ESC + one byte (Alt+key): consumed, not named


@dataclass(frozen=True)
class Command:
    """What a key does. kind: "axis" (action index `axis` += sign * speed for this step), "gripper"
    (toggle), "speed" (sign * SPEED_STEP), "take_over", "give_back", "help", "quit", "advance"
    (ends one step's keys in step-gate mode)."""

    kind: str
    axis: int = -1
    sign: int = 0


KEYMAP: dict[str, Command] = {
    "w": Command("axis", 0, +1), "s": Command("axis", 0, -1),  # x, world frame (m/s)
    "up": Command("axis", 0, +1), "down": Command("axis", 0, -1),
    "a": Command("axis", 1, +1), "d": Command("axis", 1, -1),  # y
    "left": Command("axis", 1, +1), "right": Command("axis", 1, -1),
    "r": Command("axis", 2, +1), "f": Command("axis", 2, -1),  # z: up, down
    "o": Command("axis", 3, +1), "u": Command("axis", 3, -1),  # roll rate
    "i": Command("axis", 4, +1), "k": Command("axis", 4, -1),  # pitch rate
    "j": Command("axis", 5, +1), "l": Command("axis", 5, -1),  # yaw rate
    "space": Command("gripper"),
    "]": Command("speed", sign=+1), "[": Command("speed", sign=-1),
    "t": Command("take_over"), "g": Command("give_back"),
    "h": Command("help"), "?": Command("help"),
    "q": Command("quit"),
    ".": Command("advance"),
}

HELP = ("keys: w/s x+/-  a/d y+/-  r/f up/down  u/o roll  i/k pitch  j/l yaw  space gripper  "
        "[/] speed  t take over  g give back  h help  q quit")


class TerminalInput:
    """The terminal's keys without waiting for Enter: cbreak mode (no echo, no line editing; Ctrl-C
    still raises SIGINT) while open, the saved settings restored on close — also after an
    exception, since it is a context manager. A non-tty (a pipe) is read as it is.

        with TerminalInput(sys.stdin) as keyboard:
            keys = keyboard.read(timeout_s=0.1)
    """

    def __init__(self, stream: TextIO | int = sys.stdin) -> None:
        self._fd = stream if isinstance(stream, int) else stream.fileno()
        self._saved: list | None = None
        self._decoder = KeyDecoder()
        self.closed = False
        """True once the input ended (EOF, or the terminal went away)."""

    @property
    def is_tty(self) -> bool:
        return os.isatty(self._fd)

    def __enter__(self) -> TerminalInput:
        if self.is_tty:
            self._saved = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd, termios.TCSANOW)
        return self

    def __exit__(self, *exc) -> None:
        self.restore()

    def suspend_with_terminal(self) -> None:
        """Handle Ctrl-Z (SIGTSTP): give the shell its terminal back while stopped, cbreak again on resume."""
        if not self.is_tty:
            return

        def on_tstp(signum, frame):
            self.restore()
            os.kill(os.getpid(), signal.SIGSTOP)  # stops here until SIGCONT (`fg`)
            self.__enter__()

        signal.signal(signal.SIGTSTP, on_tstp)

    def restore(self) -> None:
        """Put the terminal back as it was (idempotent)."""
        if self._saved is not None:
            try:
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            except termios.error:
                pass  # the terminal is gone; nothing to restore
            self._saved = None

    def read(self, timeout_s: float) -> list[str]:
        """The keys that arrive within `timeout_s` (0: only those already waiting); [] on timeout."""
        if self.closed:
            return []
        ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
        if not ready:
            return []
        try:
            data = os.read(self._fd, 4096)
        except OSError:  # EIO: the terminal hung up
            data = b""
        if not data:
            self.closed = True
            return self._decoder.flush()
        return self._decoder.feed(data)
