"""Labels for free: per-camera depth and segmentation, rendered by MuJoCo alongside each RGB frame.

The thesis's pre-trained vision encoder (chapter 6, SAC-PVE) learns from objectives the simulator labels
at no cost: a segmentation into five classes (floor and walls, table, robot, gripper, objects) and depth.
`CageEnv(labels=True)` adds two streams per camera:

- ``<camera>_depth``: float32 (H, W), metres along the camera's optical axis (z-depth, not the ray's
  length), MuJoCo's depth buffer linearised exactly as `mujoco.Renderer.enable_depth_rendering` does.
  A pixel that sees nothing reads the far clipping distance (`far_clip_m(model)`).
- ``<camera>_segmentation``: uint8 (H, W), an index into `SEGMENTATION_CLASSES`, from MuJoCo's
  segmentation rendering (each scene geom drawn in a flat colour encoding its id, as
  `mujoco.Renderer.enable_segmentation_rendering` does) mapped through `geom_classes(model)`.

Which class each thing of the cage belongs to (the cage has no arm: the wrist flange stands in for it):

| class | the cage's geoms |
|---|---|
| background | nothing drawn (sky) |
| floor_walls | the world plane around the basket (geom `table`) |
| table | the basket: its floor and walls (the surface the objects lie on) |
| robot | the wrist cylinder above the hand |
| gripper | palm and fingers |
| objects | red / green / blue, the cloth, the reach marker, the button, slide's block and target region |
"""

from __future__ import annotations

import mujoco
import numpy as np

SEGMENTATION_CLASSES = ("background", "floor_walls", "table", "robot", "gripper", "objects")
"""Class names, in the order of their uint8 ids."""
BACKGROUND, FLOOR_WALLS, TABLE, ROBOT, GRIPPER, OBJECTS = range(len(SEGMENTATION_CLASSES))

DEPTH_SUFFIX = "_depth"
SEGMENTATION_SUFFIX = "_segmentation"

_ROBOT_GEOMS = ("wrist",)
_GRIPPER_BODIES = ("gripper", "hand", "finger_left", "finger_right")


def depth_stream(camera: str) -> str:
    return camera + DEPTH_SUFFIX


def segmentation_stream(camera: str) -> str:
    return camera + SEGMENTATION_SUFFIX


def geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) uint8: the segmentation class of every geom of a cage model (see the module docstring)."""
    world = 0
    basket = model.body("basket").id
    gripper_bodies = {model.body(name).id for name in _GRIPPER_BODIES}
    out = np.full(model.ngeom, OBJECTS, np.uint8)
    for g in range(model.ngeom):
        name, body = model.geom(g).name, int(model.geom_bodyid[g])
        if body == world and name == "table":
            out[g] = FLOOR_WALLS
        elif body == basket:
            out[g] = TABLE
        elif name in _ROBOT_GEOMS:
            out[g] = ROBOT
        elif body in gripper_bodies:
            out[g] = GRIPPER
    return out


def far_clip_m(model: mujoco.MjModel) -> float:
    """Depth (m) a pixel reads where no geom is drawn: the far clipping plane (vis.map.zfar x stat.extent,
    ~38 m in the cage) as the linearisation of an empty depth buffer gives it."""
    return float(linear_depth(np.zeros(1, np.float32), model)[0])


def linear_depth(buffer: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """Metric z-depth (m, float32) of a perspective camera's depth buffer read with `mjDEPTH_ZEROFAR`
    (MuJoCo's reversed Z); the same arithmetic as `mujoco.Renderer` (float32 planes, float64 maths)."""
    extent = model.stat.extent
    znear, zfar = np.float32(model.vis.map.znear * extent), np.float32(model.vis.map.zfar * extent)
    c_coef = -(zfar + znear) / (zfar - znear)
    d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)  # reversed Z
    d_coef = np.float32(-0.5) * d_coef
    return (d_coef / (buffer.astype(np.float64) + c_coef)).astype(np.float32)


def segment_lut(scene: mujoco.MjvScene, classes_of_geoms: np.ndarray) -> np.ndarray:
    """(ngeom + 1,) uint8 mapping a segmentation render's colour id (scene geom segid + 1; 0 is nothing
    drawn) to a class. Flexes and skins (the cloth) are objects; decorations are background."""
    lut = np.full(scene.ngeom + 1, BACKGROUND, np.uint8)
    for i in range(scene.ngeom):
        g = scene.geoms[i]
        if g.segid < 0:
            continue
        if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
            lut[g.segid + 1] = classes_of_geoms[g.objid]
        elif g.objtype in (mujoco.mjtObj.mjOBJ_FLEX, mujoco.mjtObj.mjOBJ_SKIN):
            lut[g.segid + 1] = OBJECTS
    return lut


def classes_from_ids(id_rgb: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """(H, W) uint8 classes of an (H, W, 3) segmentation render (ids packed as r + 256 g + 65536 b)."""
    ids = id_rgb[..., 0].astype(np.int64) | (id_rgb[..., 1].astype(np.int64) << 8) | (id_rgb[..., 2].astype(np.int64) << 16)
    ids[ids >= len(lut)] = 0  # not a colour any geom was drawn in
    return lut[ids]
