"""Gamepads and SpaceMice through the Linux joystick interface (/dev/input/js*): no library needed.

The kernel's joydev driver presents any gamepad (and a SpaceMouse's six axes) as a stream of
`struct js_event { u32 time_ms; s16 value; u8 type; u8 number; }` (linux/joystick.h): type 1 a
button (value 1 pressed, 0 released), type 2 an axis (value -32767 .. 32767), or-ed with 0x80 for
the initial state sent on open. Unlike keys, sticks are continuous: an axis commands a velocity
for as long as it is deflected, in proportion. Buttons act as keys (see `DeviceMap`).

    devices = open_joysticks()             # [] when none is plugged in
    keys = devices[0].read()               # button presses as key names
    devices[0].velocity()                  # (6,) float in [-1, 1], dead zone removed
"""

from __future__ import annotations

import fcntl
import glob
import logging
import os
import struct
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

JS_EVENT = struct.Struct("<IhBB")
JS_EVENT_BUTTON, JS_EVENT_AXIS, JS_EVENT_INIT = 0x01, 0x02, 0x80
AXIS_MAX = 32767.0
DEAD_ZONE = 0.15
"""Deflections below this fraction of the range count as zero (sticks rarely rest at exactly 0)."""


def _jsiocgname(length: int) -> int:
    """JSIOCGNAME(len) = _IOC(_IOC_READ, 'j', 0x13, len)."""
    return (2 << 30) | (length << 16) | (ord("j") << 8) | 0x13


@dataclass(frozen=True)
class DeviceMap:
    """Device axis -> (action index, sign); device button -> the key name it presses."""

    axes: dict[int, tuple[int, float]] = field(default_factory=dict)
    buttons: dict[int, str] = field(default_factory=dict)


# Xbox layout (xpad): axes 0 LX, 1 LY, 2 LT, 3 RX, 4 RY, 5 RT; stick up and left read negative.
GAMEPAD = DeviceMap(
    axes={1: (0, -1.0), 0: (1, -1.0), 4: (2, -1.0), 3: (5, -1.0)},  # left stick x/y, right stick z/yaw
    buttons={0: "space", 2: "t", 3: "g", 4: "[", 5: "]", 1: "h"},  # A gripper, X take over, Y give back
)
# 3Dconnexion SpaceMouse / SpaceNavigator: translation x, y, z then rotation about x, y, z.
SPACEMOUSE = DeviceMap(
    axes={0: (0, 1.0), 1: (1, -1.0), 2: (2, -1.0), 3: (3, 1.0), 4: (4, -1.0), 5: (5, -1.0)},
    buttons={0: "space", 1: "t"},
)


def device_map_for(name: str) -> DeviceMap:
    lowered = name.lower()
    return SPACEMOUSE if any(s in lowered for s in ("3dconnexion", "spacemouse", "spacenavigator")) else GAMEPAD


class JoystickInput:
    """One joystick device, read without blocking; `fd` is any readable descriptor of js_event records."""

    def __init__(self, fd: int, device_map: DeviceMap, name: str = "joystick") -> None:
        self.fd = fd
        self.map = device_map
        self.name = name
        self._axes: dict[int, float] = {}
        self._partial = b""

    def read(self) -> list[str]:
        """Apply every waiting event; the key names of the buttons pressed since the last read."""
        keys: list[str] = []
        while True:
            try:
                data = os.read(self.fd, JS_EVENT.size * 64)
            except BlockingIOError:
                break
            except OSError:  # unplugged
                log.warning("%s: gone", self.name)
                self._axes.clear()
                break
            if not data:
                break
            data = self._partial + data
            whole = len(data) - len(data) % JS_EVENT.size
            self._partial = data[whole:]
            for _, value, kind, number in JS_EVENT.iter_unpack(data[:whole]):
                if kind & JS_EVENT_AXIS:
                    self._axes[number] = value / AXIS_MAX
                elif kind & JS_EVENT_BUTTON and value and not kind & JS_EVENT_INIT and number in self.map.buttons:
                    keys.append(self.map.buttons[number])
        return keys

    def velocity(self) -> np.ndarray:
        """(6,) commanded velocity fractions from the sticks, dead zone removed and rescaled to [-1, 1]."""
        out = np.zeros(6)
        for axis, (index, sign) in self.map.axes.items():
            v = self._axes.get(axis, 0.0)
            if abs(v) > DEAD_ZONE:
                out[index] += sign * np.sign(v) * (abs(v) - DEAD_ZONE) / (1.0 - DEAD_ZONE)
        return np.clip(out, -1.0, 1.0)

    def close(self) -> None:
        os.close(self.fd)


def open_joysticks(pattern: str = "/dev/input/js*") -> list[JoystickInput]:
    """Every joystick device that can be opened, each with the map its name implies."""
    devices = []
    for path in sorted(glob.glob(pattern)):
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as e:
            log.warning("%s: cannot open (%s)", path, e)
            continue
        name = path
        try:
            buf = bytearray(128)
            fcntl.ioctl(fd, _jsiocgname(len(buf)), buf)
            name = buf.split(b"\0", 1)[0].decode(errors="replace") or path
        except OSError:
            pass
        devices.append(JoystickInput(fd, device_map_for(name), name))
    return devices
