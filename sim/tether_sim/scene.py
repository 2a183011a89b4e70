"""MjSpec building blocks shared by the scenes: floor, lights, tables, cameras, fast visuals."""

from __future__ import annotations

import mujoco
import numpy as np

IMAGE_SIZE = 224


def fast_visual(spec: mujoco.MjSpec, size: int = IMAGE_SIZE) -> None:
    """Settings measured to render 224x224 in 8-19 ms on llvmpipe (shadows cost ~50 ms)."""
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, size)
    spec.visual.global_.offheight = max(spec.visual.global_.offheight, size)


def add_floor(spec: mujoco.MjSpec, z: float = 0.0) -> None:
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, pos=[0, 0, z],
                            size=[3, 3, 0.05], rgba=[0.55, 0.55, 0.5, 1])


def add_lights(spec: mujoco.MjSpec) -> None:
    for pos, d in (([1.0, -1.0, 2.0], [-0.5, 0.5, -1.0]), ([-1.0, 1.0, 2.0], [0.5, -0.5, -1.0])):
        spec.worldbody.add_light(pos=pos, dir=d, diffuse=[0.5, 0.5, 0.5],
                                 specular=[0.2, 0.2, 0.2], castshadow=False,
                                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)


def add_box(body: mujoco.MjsBody, name: str, pos, half, rgba, **kw) -> mujoco.MjsGeom:
    return body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(pos),
                         size=list(half), rgba=list(rgba), **kw)


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """MuJoCo camera quaternion (camera looks along its -z, y up) looking from pos at target.

    `up` is expressed in the same frame as pos/target (the camera's parent body frame).
    """
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(-f, x)
    mat = np.column_stack([x, y, -f])
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


def freeze_camera(cam: mujoco.MjsCamera, target_local, up_local=(0.0, 0.0, 1.0)) -> None:
    """Turn a `targetbody` camera into a fixed one looking at the same point.

    A targetbody camera re-aims every step using the world's up axis, so its pose relative to
    its link changes with the wrist roll; a fixed mount is what LinkMount can describe.
    """
    cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    cam.targetbody = ""
    cam.quat = look_at_quat(cam.pos, target_local, up_local)
