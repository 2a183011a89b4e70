"""UR5e: robosuite's UR5e arm with robosuite's Panda parallel gripper, on a table; task
`pick_cube` (red, green and blue cubes; the task names one, it goes into the target bin).

The robot model file the server loads is robosuite's `robot.xml` (arm only, base at the world
origin); the gripper is attached here with prefix `gripper0_`. Its joint is a native joint of
this gateway but not of robot.xml, which is fine: kinematics never needs the finger joint.
The file's torque motors are replaced by position servos (a UR controller tracks joint
positions) with the file's torque limits; gravity is compensated as the real controller does.
"""

from __future__ import annotations

import mujoco
import numpy as np
from tether_schemas import ArmSlot, EndEffectorType

from tether_sim.assets import package_dir
from tether_sim.embodiment import (
    SimCamera, SimJoint, SimScene, Task, body_object, free_joint_qpos, object_pose,
)
from tether_sim.scene import add_box, add_floor, add_lights, fast_visual, look_at_quat

MODEL_REL = "models/assets/robots/ur5e/robot.xml"
MODEL_URI = f"pkg://robosuite/{MODEL_REL}"
GRIPPER_REL = "models/assets/grippers/panda_gripper.xml"
GRIPPER_PREFIX = "gripper0_"
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint")
# kp (N*m/rad), kv (N*m*s/rad), torque limit (N*m, UR's published maxima as in robot.xml).
GAINS = {"shoulder_pan_joint": (4000, 120, 150), "shoulder_lift_joint": (6000, 180, 150),
         "elbow_joint": (4000, 100, 150), "wrist_1_joint": (600, 20, 28),
         "wrist_2_joint": (600, 20, 28), "wrist_3_joint": (400, 14, 28)}
ARMATURE = 0.1                       # kg*m^2, reflected gearbox inertia (keeps servos stable)
GRIPPER_KP = 1000.0                  # N/m; the file's finger damping (100 N*s/m) damps it
HOME_ARM = (0.0, -1.9, 2.1, -1.77, -1.5708, 0.0)   # gripper above the table, pointing down
HOME_GRIPPER = 0.04                  # m per finger, open (0 = closed)
ARM_LIMITS = (3.0, 10.0, 100.0)      # rad/s, rad/s^2, rad/s^3 (UR5e: 180 deg/s max)
GRIPPER_LIMITS = (0.1, 1.0, 10.0)    # m/s, m/s^2, m/s^3
_BLUE, _GREY, _DARK = (0.49, 0.68, 0.8, 1), (0.82, 0.82, 0.82, 1), (0.15, 0.15, 0.15, 1)
COLLISION_RGBA = {"base_col": _DARK, "shoulder_col": _BLUE, "upperarm_col": _GREY,
                  "forearm_col": _GREY, "wrist1_col": _BLUE, "wrist2_col": _BLUE,
                  "wrist3_col": _DARK}
CUBE_HALF = 0.025
COLOURS = {"red": (0.9, 0.1, 0.1, 1), "green": (0.1, 0.8, 0.2, 1), "blue": (0.1, 0.3, 0.9, 1)}
BIN_CENTER = (0.45, 0.35)
BIN_HALF = 0.08
BIN_WALL_HALF_Z = 0.015              # m, half height of the bin walls
SPAWN_X, SPAWN_Y = (0.35, 0.6), (-0.3, 0.15)


class PickCube(Task):
    """Cubes spawn apart in front of the robot; success: the named cube rests in the bin.
    `colour=None` draws the colour from the reset seed."""

    def __init__(self, colour: str | None) -> None:
        self.colour = colour
        self.name = f"pick_{colour}_cube" if colour else "pick_cube"
        self._current = colour or "red"

    def reset(self, model, data, rng) -> None:
        self._current = self.colour or str(rng.choice(sorted(COLOURS)))
        placed: list[np.ndarray] = []
        for c in sorted(COLOURS):
            for _ in range(100):  # rejection sampling: cubes at least 8 cm apart
                xy = np.array([rng.uniform(*SPAWN_X), rng.uniform(*SPAWN_Y)])
                if all(np.linalg.norm(xy - p) >= 0.08 for p in placed):
                    break
            placed.append(xy)
            q = free_joint_qpos(model, data, f"{c}_cube_joint")
            yaw = rng.uniform(-np.pi, np.pi)
            q[:] = (*xy, CUBE_HALF, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))

    def instruction(self) -> str:
        return f"pick up the {self._current} cube and place it in the grey bin"

    def success(self, model, data) -> bool:
        p = data.body(f"{self._current}_cube").xpos
        inside = (abs(p[0] - BIN_CENTER[0]) <= BIN_HALF - CUBE_HALF
                  and abs(p[1] - BIN_CENTER[1]) <= BIN_HALF - CUBE_HALF)
        return bool(inside and p[2] <= CUBE_HALF + 0.015)

    def goal_placement(self, model, data):
        return f"{self._current}_cube_joint", np.array([*BIN_CENTER, CUBE_HALF + 0.002, 1, 0,
                                                        0, 0])

    def objects(self, model, data):
        # Poses are box centres: the bin's box spans its walls, from the table up.
        b = data.body("bin")
        return [*(body_object(data, f"{c}_cube", (CUBE_HALF,) * 3) for c in sorted(COLOURS)),
                object_pose("bin", b.xpos + (0.0, 0.0, BIN_WALL_HALF_Z), b.xquat,
                            (BIN_HALF, BIN_HALF, BIN_WALL_HALF_Z))]


def _scene_dressing(spec: mujoco.MjSpec) -> None:
    add_floor(spec, z=-0.75)
    add_lights(spec)
    table = spec.worldbody.add_body(name="table", pos=[0.35, 0.0, 0.0])
    # Top surface at z = 0 (the robot base's plane), from x = -0.2 to 0.9.
    add_box(table, "table_top", (0, 0, -0.025), (0.55, 0.6, 0.025), (0.6, 0.45, 0.3, 1))
    for sx in (-1, 1):
        for sy in (-1, 1):
            add_box(table, f"table_leg_{sx}_{sy}", (0.5 * sx, 0.55 * sy, -0.4),
                    (0.03, 0.03, 0.35), (0.3, 0.25, 0.2, 1))
    bin_body = spec.worldbody.add_body(name="bin", pos=[*BIN_CENTER, 0.0])
    add_box(bin_body, "bin_floor", (0, 0, 0.001), (BIN_HALF, BIN_HALF, 0.001),
            (0.5, 0.5, 0.5, 1), contype=0, conaffinity=0)
    for i, (dx, dy, hx, hy) in enumerate(((1, 0, 0.005, BIN_HALF), (-1, 0, 0.005, BIN_HALF),
                                          (0, 1, BIN_HALF, 0.005), (0, -1, BIN_HALF, 0.005))):
        add_box(bin_body, f"bin_wall_{i}", (dx * BIN_HALF, dy * BIN_HALF, BIN_WALL_HALF_Z),
                (hx, hy, BIN_WALL_HALF_Z), (0.4, 0.4, 0.4, 1))
    for c, rgba in COLOURS.items():
        b = spec.worldbody.add_body(name=f"{c}_cube", pos=[0.5, 0.0, CUBE_HALF])
        b.add_freejoint(name=f"{c}_cube_joint")
        add_box(b, f"{c}_cube", (0, 0, 0), (CUBE_HALF,) * 3, rgba, mass=0.05,
                friction=[1.0, 0.005, 0.0001], condim=4)
    front = spec.worldbody.add_camera(name="front", pos=[1.3, 0.0, 0.75], fovy=60)
    front.quat = look_at_quat(front.pos, (0.3, 0.0, 0.12))


def build() -> SimScene:
    assets = package_dir("robosuite")
    spec = mujoco.MjSpec.from_file(str(assets / MODEL_REL))
    fast_visual(spec)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for a in list(spec.actuators):
        spec.delete(a)

    gripper = mujoco.MjSpec.from_file(str(assets / GRIPPER_REL))
    for a in list(gripper.actuators):
        gripper.delete(a)
    hand = spec.body("right_hand")
    hand.add_frame().attach_body(gripper.body("right_gripper"), GRIPPER_PREFIX, "")
    # The fingers close along the hand's y axis; the camera sits beside the hand on +x (out
    # of the fingers' plane) and looks past the fingertips, scene at the top of the image.
    wrist = hand.add_camera(name="wrist", pos=[0.08, 0.0, 0.03], fovy=70)
    wrist.quat = look_at_quat(wrist.pos, (0.0, 0.0, 0.2), up=(0.0, 0.0, 1.0))
    _scene_dressing(spec)

    for body in spec.body("base").find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.gravcomp = 1.0
    for geom in spec.body("base").find_all(mujoco.mjtObj.mjOBJ_GEOM):
        if geom.type != mujoco.mjtGeom.mjGEOM_MESH or geom.name.startswith(GRIPPER_PREFIX):
            continue
        if geom.group == 1:
            # The arm's visual meshes have 130k faces (12 ms/frame on llvmpipe); its collision
            # meshes (8k faces, drawn in UR colours) keep two cameras inside the 33 ms budget.
            # Group 4 is not drawn; physics ignores groups.
            geom.group = 4
        elif geom.name in COLLISION_RGBA:
            geom.rgba = COLLISION_RGBA[geom.name]
    joints: list[SimJoint] = []
    for jn in ARM_JOINTS:
        kp, kv, tmax = GAINS[jn]
        spec.joint(jn).armature = ARMATURE
        act = spec.add_actuator(name=f"{jn}_servo", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.forcelimited, act.forcerange = True, (-tmax, tmax)
        joints.append(SimJoint(jn, *ARM_LIMITS))
    for fn in ("finger_joint1", "finger_joint2"):
        j = spec.joint(GRIPPER_PREFIX + fn)
        act = spec.add_actuator(name=f"{GRIPPER_PREFIX}{fn}_servo", target=j.name,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=GRIPPER_KP)
        act.ctrllimited, act.ctrlrange = True, j.range
        act.forcelimited, act.forcerange = True, (-20.0, 20.0)
    finger = GRIPPER_PREFIX + "finger_joint1"
    joints.append(SimJoint(finger, *GRIPPER_LIMITS,
                           mimic=((GRIPPER_PREFIX + "finger_joint2", -1.0),)))
    model = spec.compile()
    arm = ArmSlot(arm_index=0, ee_type=EndEffectorType.END_EFFECTOR_TYPE_SINGLE_ARM,
                  arm_joints=list(ARM_JOINTS), gripper_joint=finger, ee_frame="right_hand",
                  reference_camera="front")
    tasks = {t.name: t for t in (PickCube(None), *(PickCube(c) for c in sorted(COLOURS)))}
    return SimScene(
        model=model, platform="robot_ur5e", model_uri=MODEL_URI, joints=tuple(joints),
        arms=(arm,),
        cameras=(SimCamera("front", view_direction="opposite side"),
                 SimCamera("wrist", link="right_hand", view_direction="arm side")),
        home=np.array([*HOME_ARM, HOME_GRIPPER]), tasks=tasks, default_task="pick_cube")
