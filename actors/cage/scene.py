"""MJCF generation for the cage: basket, floating two-finger gripper, objects, cloth, cameras.

`build_mjcf(config)` returns the model as an XML string; `build_model(config)` compiles it.

Frames: world z is up; the basket floor's top is z = 0 and its inner area is centred on the origin.
The gripper's body frame has its origin at the pinch point (midway between the finger pads at the
fingertip level + 12 mm) and points its fingers along -z when its orientation is the identity, which is
the default downward pose. The fingers slide along the gripper's local x axis. Camera "front_left"
looks from +x/+y, "back_left" from -x/+y.
"""

from __future__ import annotations

import math

import mujoco

from actors.cage.configs import BASKET_HALF_M, ClothConfig, ObjectConfig, SceneConfig

TIMESTEP_S = 0.002
FINGER_OPEN_M = 0.05
"""Each finger's travel; fully open leaves a 10 cm gap between the pads."""
FINGERTIP_BELOW_PINCH_M = 0.012
WALL_HEIGHT_M = 0.05
WALL_THICKNESS_M = 0.01

CAMERA_SHAPES = {"front_left": (80, 128, 3), "back_left": (80, 128, 3), "wrist": (96, 128, 3)}
"""Image shape (height, width, channels) of each camera."""


def _f(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _rgba(rgb: tuple[float, float, float]) -> str:
    return _f(*rgb, 1.0)


def _look_at(name: str, pos: tuple[float, float, float], target: tuple[float, float, float], fovy: float) -> str:
    """A fixed camera at `pos` looking at `target` with the image's up towards world +z."""
    forward = [t - p for t, p in zip(target, pos)]
    norm = math.sqrt(sum(f * f for f in forward))
    forward = [f / norm for f in forward]
    right = [forward[1], -forward[0], 0.0]  # forward x world-up
    rnorm = math.hypot(right[0], right[1])
    right = [r / rnorm for r in right]
    up = [  # right x forward
        right[1] * forward[2] - right[2] * forward[1],
        right[2] * forward[0] - right[0] * forward[2],
        right[0] * forward[1] - right[1] * forward[0],
    ]
    return f'<camera name="{name}" pos="{_f(*pos)}" xyaxes="{_f(*right, *up)}" fovy="{fovy:g}"/>'


def _basket_xml() -> str:
    h, t, wh = BASKET_HALF_M, WALL_THICKNESS_M, WALL_HEIGHT_M
    walls = []
    for name, pos, size in (
        ("wall_px", (h + t, 0, wh / 2), (t, h + 2 * t, wh / 2)),
        ("wall_nx", (-h - t, 0, wh / 2), (t, h + 2 * t, wh / 2)),
        ("wall_py", (0, h + t, wh / 2), (h, t, wh / 2)),
        ("wall_ny", (0, -h - t, wh / 2), (h, t, wh / 2)),
    ):
        walls.append(f'<geom name="{name}" type="box" pos="{_f(*pos)}" size="{_f(*size)}" material="basket"/>')
    return (
        '<body name="basket" pos="0 0 0">\n'
        f'  <geom name="basket_floor" type="box" pos="0 0 -0.01" size="{_f(h + 2 * t, h + 2 * t, 0.01)}" material="basket_floor"/>\n'
        + "\n".join("  " + w for w in walls)
        + "\n</body>"
    )


def _gripper_xml(start: tuple[float, float, float]) -> str:
    tip = FINGERTIP_BELOW_PINCH_M
    finger_half_z = 0.037
    finger_z = -tip + finger_half_z
    finger = (
        'type="box" size="0.005 0.011 {hz}" pos="{x} 0 {z}" class="finger"'
    )
    left = finger.format(hz=finger_half_z, x=0.005, z=_f(finger_z))
    right = finger.format(hz=finger_half_z, x=-0.005, z=_f(finger_z))
    return f"""
<body name="gripper_mocap" mocap="true" pos="{_f(*start)}"/>
<body name="gripper" pos="{_f(*start)}" gravcomp="1">
  <freejoint name="gripper_free"/>
  <inertial pos="0 0 0.12" mass="0.2" diaginertia="0.0005 0.0005 0.0005"/>
  <geom name="wrist" type="cylinder" pos="0 0 0.115" size="0.018 0.03" material="gripper"/>
  <body name="hand" pos="0 0 0" gravcomp="1">
    <site name="pinch" pos="0 0 0" size="0.004" rgba="1 1 0 0" group="4"/>
    <site name="ft" pos="0 0 0.085" size="0.005" group="4"/>
    <geom name="palm" type="box" pos="0 0 0.074" size="0.062 0.02 0.011" material="gripper" mass="0.3"/>
    <camera name="wrist" pos="0 -0.04 0.07" xyaxes="1 0 0 0 0.94 0.34" fovy="100"/>
    <body name="finger_left" gravcomp="1">
      <joint name="finger_left" type="slide" axis="1 0 0" range="0 {FINGER_OPEN_M}" class="finger"/>
      <geom name="finger_left" {left}/>
    </body>
    <body name="finger_right" gravcomp="1">
      <joint name="finger_right" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN_M}" class="finger"/>
      <geom name="finger_right" {right}/>
    </body>
  </body>
</body>"""


def _object_geoms(obj: ObjectConfig) -> list[str]:
    """Geoms of one object in its body frame (origin at its centre, resting on the floor)."""
    s = obj.size
    common = f'rgba="{_rgba(obj.rgb)}" density="{obj.density:g}" class="object"'
    if obj.shape == "box":
        return [f'<geom type="box" size="{_f(*s)}" {common}/>']
    if obj.shape == "cylinder":
        return [f'<geom type="cylinder" size="{_f(*s)}" {common}/>']
    if obj.shape == "sphere":
        # rolling friction stops a touched sphere from rolling across the basket
        return [f'<geom type="sphere" size="{_f(*s)}" condim="6" friction="1 0.01 0.002" {common}/>']
    if obj.shape == "capsule":
        return [f'<geom type="capsule" size="{_f(*s)}" euler="0 90 0" {common}/>']
    if obj.shape == "l_block":
        arm, w, hz = s
        return [
            f'<geom type="box" size="{_f(arm, w, hz)}" pos="{_f(0, -arm + w, 0)}" {common}/>',
            f'<geom type="box" size="{_f(w, arm - w, hz)}" pos="{_f(-arm + w, w, 0)}" {common}/>',
        ]
    if obj.shape == "t_block":
        bar, w, hz = s
        return [
            f'<geom type="box" size="{_f(bar, w, hz)}" pos="{_f(0, bar - w, 0)}" {common}/>',
            f'<geom type="box" size="{_f(w, bar - w, hz)}" pos="{_f(0, -w, 0)}" {common}/>',
        ]
    if obj.shape == "dumbbell":
        end, bar, half = s
        return [
            f'<geom type="sphere" size="{_f(end)}" pos="{_f(half, 0, 0)}" condim="6" friction="1 0.01 0.002" {common}/>',
            f'<geom type="sphere" size="{_f(end)}" pos="{_f(-half, 0, 0)}" condim="6" friction="1 0.01 0.002" {common}/>',
            f'<geom type="capsule" size="{_f(bar, half)}" euler="0 90 0" {common}/>',
        ]
    raise ValueError(obj.shape)  # pragma: no cover - ObjectConfig validates shapes


def _object_xml(obj: ObjectConfig) -> str:
    from actors.cage.configs import rest_height

    z = rest_height(obj) + 0.001
    geoms = "\n  ".join(_object_geoms(obj))
    return (
        f'<body name="{obj.name}" pos="{_f(obj.x, obj.y, z)}" euler="0 0 {math.degrees(obj.yaw):.6g}">\n'
        f'  <freejoint name="{obj.name}_free"/>\n  {geoms}\n</body>'
    )


def _cloth_xml(cloth: ClothConfig) -> str:
    n, s = cloth.count, cloth.spacing_m
    return f"""
<flexcomp name="cloth" type="grid" count="{n} {n} 1" spacing="{_f(s, s, s)}" pos="{_f(cloth.x, cloth.y, 0.006)}"
    euler="0 0 {math.degrees(cloth.yaw):.6g}" dim="2" radius="0.004" mass="0.04" rgba="{_rgba(cloth.rgb)}">
  <edge equality="true" damping="0.002"/>
  <contact condim="3" friction="1.2" solref="0.004 1" selfcollide="none"/>
</flexcomp>"""


BUTTON_TRAVEL_M = 0.01
"""push_button: how far the cap slides down before it meets the floor (joint range)."""
BUTTON_CAP_RADIUS_M = 0.02


def _button_xml(target: tuple[float, float, float]) -> str:
    """A static housing on the floor and a spring-loaded cap on a vertical slide joint (push_button).

    The cap's top is at `target` at rest; the joint's qpos is minus the press depth. The cap is a
    child of the housing, so MuJoCo filters their contact; its bottom meets the floor at full travel."""
    from actors.cage.configs import BUTTON_HOUSING_RADIUS_M

    x, y, top = target
    housing_half = 0.005
    cap_half = (top - 2 * housing_half) / 2
    return f"""
<body name="button" pos="{_f(x, y, 0)}">
  <geom name="button_housing" type="cylinder" pos="0 0 {_f(housing_half)}" size="{_f(BUTTON_HOUSING_RADIUS_M, housing_half)}" rgba="0.25 0.25 0.28 1"/>
  <body name="button_cap" pos="0 0 {_f(2 * housing_half + cap_half)}" gravcomp="1">
    <joint name="button_cap" type="slide" axis="0 0 1" range="{_f(-BUTTON_TRAVEL_M)} 0" stiffness="300" damping="3" armature="0.001"/>
    <geom name="button_cap" type="cylinder" size="{_f(BUTTON_CAP_RADIUS_M, cap_half)}" rgba="0.85 0.1 0.1 1" mass="0.02"/>
  </body>
</body>"""


def _slide_target_xml(target: tuple[float, float, float]) -> str:
    """slide: the green target square, 1 mm thick on the floor, visual only (never collides)."""
    from actors.cage.tasks import SLIDE_TARGET_HALF_M

    h = SLIDE_TARGET_HALF_M
    return (
        f'<body name="target" pos="{_f(target[0], target[1], 0)}">'
        f'<geom name="target" type="box" pos="0 0 0.0005" size="{_f(h, h, 0.0005)}" rgba="0.15 0.7 0.18 1" '
        'contype="0" conaffinity="0" mass="0"/></body>'
    )


def build_mjcf(config: SceneConfig) -> str:
    """The MJCF (XML) text of the scene described by `config`."""
    objects = "\n".join(_object_xml(o) for o in config.objects)
    button_exclude = '\n    <exclude body1="basket" body2="button_cap"/>' if config.task == "push_button" else ""
    cloth = _cloth_xml(config.cloth) if config.cloth is not None else ""
    target = ""
    if config.task == "push_button":
        target = _button_xml(config.target)
    elif config.task == "slide":
        target = _slide_target_xml(config.target)
    elif config.target is not None:
        # visual only: contype/conaffinity 0 so it never collides with the gripper or objects
        target = (
            f'<body name="target" pos="{_f(*config.target)}">'
            '<geom name="target" type="sphere" size="0.012" rgba="1 0.85 0.1 0.8" contype="0" conaffinity="0" mass="0"/>'
            "</body>"
        )
    return f"""<mujoco model="flywheel_cage_{config.task}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0"/>
    <global offwidth="256" offheight="256"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="table" type="2d" builtin="checker" rgb1="0.55 0.5 0.45" rgb2="0.5 0.45 0.4" width="64" height="64"/>
    <material name="table" texture="table" texrepeat="8 8"/>
    <texture name="basket_floor" type="2d" builtin="checker" rgb1="0.82 0.82 0.8" rgb2="0.76 0.76 0.74" width="32" height="32"/>
    <material name="basket_floor" texture="basket_floor" texrepeat="4 4"/>
    <material name="basket" rgba="0.45 0.45 0.5 1"/>
    <material name="gripper" rgba="0.2 0.2 0.22 1"/>
  </asset>
  <default>
    <geom friction="1 0.005 0.0001" solref="0.005 1"/>
    <default class="object">
      <geom condim="4" friction="1 0.01 0.001" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="finger">
      <joint damping="8" armature="0.01"/>
      <geom condim="4" friction="1.6 0.02 0.002" solimp="0.95 0.99 0.001" material="gripper" mass="0.05"/>
      <position kp="600" ctrlrange="0 {FINGER_OPEN_M}" forcerange="-14 14"/>
    </default>
  </default>
  <worldbody>
    <light name="sun" pos="0.3 -0.3 1.2" dir="-0.2 0.2 -1" directional="true" diffuse="0.6 0.6 0.6"/>
    <geom name="table" type="plane" pos="0 0 -0.02" size="1 1 0.05" material="table"/>
    {_look_at("front_left", (0.34, 0.30, 0.32), (0.0, 0.0, 0.045), 50)}
    {_look_at("back_left", (-0.34, 0.30, 0.32), (0.0, 0.0, 0.045), 50)}
    {_basket_xml()}
    {_gripper_xml(config.gripper_start)}
    {objects}
    {cloth}
    {target}
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>{button_exclude}
  </contact>
  <equality>
    <weld name="gripper_weld" body1="gripper_mocap" body2="gripper" solref="0.01 1"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" class="finger"/>
    <position name="finger_right" joint="finger_right" class="finger"/>
  </actuator>
  <sensor>
    <framepos name="pinch_pos" objtype="site" objname="pinch"/>
    <framequat name="pinch_quat" objtype="site" objname="pinch"/>
    <framelinvel name="pinch_linvel" objtype="site" objname="pinch"/>
    <frameangvel name="pinch_angvel" objtype="site" objname="pinch"/>
    <force name="wrist_force" site="ft"/>
    <torque name="wrist_torque" site="ft"/>
  </sensor>
</mujoco>
"""


def build_model(config: SceneConfig) -> mujoco.MjModel:
    """Compile the scene of `config`."""
    return mujoco.MjModel.from_xml_string(build_mjcf(config))
