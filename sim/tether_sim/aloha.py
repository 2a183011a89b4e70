"""ALOHA: gym-aloha's bimanual ViperX vx300s scene, task `transfer_cube`.

Native joints are the 14 the real ALOHA commands: per arm six revolute joints and the gripper.
The model has two slide joints per gripper; `right_finger` is a mimic of `left_finger`
(right = -left), exactly as the single gripper motor of the real robot drives both fingers.

Dynamics are retuned for position tracking: the file's joint frictionloss (30-60 N*m) makes the
wrist servos miss a commanded pose by up to 0.6 rad; we keep the kinematics and geometry as in
the file (what the server's Pinocchio loads) and change only friction, gains and gravity
compensation, i.e. model a servo that tracks its setpoint.

Contacts: the file gives the finger pads and the cube `solimp="2 1 0.01"`. MuJoCo clamps an
impedance above 1 to 0.9999, so these contacts are nearly rigid; squeezed by the gripper servo
(~17 N) the cube then stick-slips between the pads and the fingers never settle (the grasp gate
timed out on most ALOHA demonstrations). We give those geoms MuJoCo's default impedance.
"""

from __future__ import annotations

import mujoco
import numpy as np
from tether_schemas import ArmSlot, EndEffectorType

from tether_sim.assets import package_dir
from tether_sim.embodiment import (
    SimCamera, SimJoint, SimScene, Task, body_object, free_joint_qpos, object_pose,
)
from tether_sim.scene import add_box, add_floor, fast_visual, freeze_camera, look_at_quat

MODEL_REL = "assets/bimanual_viperx_transfer_cube.xml"
MODEL_URI = f"pkg://gym_aloha/{MODEL_REL}"
ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# kp (N*m/rad) and kv (N*m*s/rad) per arm joint: ~25 ms time constant, about critically
# damped with the armature below (measured step responses settle within 0.15 s).
GAINS = {"waist": (600, 15), "shoulder": (1200, 30), "elbow": (800, 20),
         "forearm_roll": (150, 3), "wrist_angle": (150, 3), "wrist_rotate": (80, 1.6)}
GRIPPER_GAINS = (800.0, 10.0)   # N/m, N*s/m
# MuJoCo's default solimp (dmin, dmax, width, midpoint, power), for the geoms the file gives
# an out-of-range one (dmin > 1: the finger pads and the cube).
CONTACT_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
HOME_ARM = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0)
# m, wide open (range 0.021 closed .. 0.057), as UR5e's home is. At 0.044 home read 2 mm from
# a hand holding the cube (0.042), so no gate on the opening told waiting from carrying
# (tether_expert.anchor; session 22).
HOME_GRIPPER = 0.057
ARM_LIMITS = (3.0, 10.0, 100.0)        # rad/s, rad/s^2, rad/s^3
GRIPPER_LIMITS = (0.1, 1.0, 10.0)      # m/s, m/s^2, m/s^3 (0.036 m stroke in ~0.4 s)
WRIST_FOVY = 60.0              # deg, vertical
TABLE_Z = 0.0                  # table top
CUBE_HALF = 0.02
TARGET_CENTER = (-0.15, 0.5)
TARGET_HALF = 0.05


class TransferCube(Task):
    """The red cube starts on the right arm's side; success: it rests in the green target
    square on the left arm's side (a hand-over across the table midline)."""

    name = "transfer_cube"

    def reset(self, model, data, rng) -> None:
        q = free_joint_qpos(model, data, "red_box_joint")
        q[:3] = (rng.uniform(0.05, 0.2), rng.uniform(0.4, 0.6), TABLE_Z + CUBE_HALF)
        yaw = rng.uniform(-np.pi, np.pi)
        q[3:] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))

    def instruction(self) -> str:
        return "transfer the red cube to the green square on the left side of the table"

    def success(self, model, data) -> bool:
        p = data.body("box").xpos
        inside = (abs(p[0] - TARGET_CENTER[0]) <= TARGET_HALF
                  and abs(p[1] - TARGET_CENTER[1]) <= TARGET_HALF)
        resting = p[2] <= TABLE_Z + CUBE_HALF + 0.01
        return bool(inside and resting)

    def goal_placement(self, model, data):
        return "red_box_joint", np.array([*TARGET_CENTER, TABLE_Z + CUBE_HALF, 1, 0, 0, 0])

    def objects(self, model, data):
        # The file names the cube body `box`; on the bus it is named by colour like UR5e's.
        return [body_object(data, "box", (CUBE_HALF,) * 3, name="red_cube"),
                object_pose("target_zone", (*TARGET_CENTER, TABLE_Z), (1, 0, 0, 0),
                            (TARGET_HALF, TARGET_HALF, 0.0))]


def build() -> SimScene:
    path = package_dir("gym_aloha") / MODEL_REL
    spec = mujoco.MjSpec.from_file(str(path))
    fast_visual(spec)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # stiff servos at 2 ms
    add_floor(spec, z=-0.75)
    table = spec.body("table")
    for sx in (-1, 1):
        for sy in (-1, 1):
            add_box(table, f"table_leg_{sx}_{sy}", (0.57 * sx, 0.34 * sy, -0.39),
                    (0.02, 0.02, 0.36), (0.25, 0.25, 0.25, 1))
    add_box(spec.worldbody, "target_zone", (*TARGET_CENTER, TABLE_Z + 0.0005),
            (TARGET_HALF, TARGET_HALF, 0.0005), (0.1, 0.7, 0.2, 1), contype=0, conaffinity=0)

    top = spec.camera("top")
    top.mode = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
    top.targetbody = ""
    # The file aims `top` at the table body's origin; up = +y keeps the image upright.
    top.quat = look_at_quat(top.pos, (0.0, 0.6, 0.0), up=(0.0, 1.0, 0.0))
    for side in ("left", "right"):
        # Aim as the file does (at camera_focus), but rigidly in the gripper_link frame.
        cam = spec.camera(f"{side}_wrist")
        freeze_camera(cam, target_local=(0.15, 0.0, 0.01))
        # The file's 20 deg sees only the gripper; ALOHA's wrist cameras are wide-angle.
        cam.fovy = WRIST_FOVY

    for g in spec.geoms:
        if g.solimp[0] > 1.0:
            g.solimp = CONTACT_SOLIMP

    for a in list(spec.actuators):
        spec.delete(a)
    joints: list[SimJoint] = []
    arms: list[ArmSlot] = []
    for index, side in enumerate(("left", "right")):
        p = f"vx300s_{side}/"
        for body in spec.body(f"vx300s_{side}").find_all(mujoco.mjtObj.mjOBJ_BODY):
            body.gravcomp = 1.0
        for jn in ARM_JOINTS:
            j = spec.joint(p + jn)
            j.frictionloss, j.armature = 0.05, 0.02
            kp, kv = GAINS[jn]
            act = spec.add_actuator(name=f"{p}{jn}_servo", target=p + jn,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=kp, kv=kv)
            act.ctrllimited, act.ctrlrange = True, j.range
            joints.append(SimJoint(p + jn, *ARM_LIMITS))
        for fn in ("left_finger", "right_finger"):
            j = spec.joint(p + fn)
            j.frictionloss, j.armature = 0.01, 0.01
            act = spec.add_actuator(name=f"{p}{fn}_servo", target=p + fn,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=GRIPPER_GAINS[0], kv=GRIPPER_GAINS[1])
            act.ctrllimited, act.ctrlrange = True, j.range
            act.forcelimited, act.forcerange = True, (-20.0, 20.0)
        joints.append(SimJoint(p + "left_finger", *GRIPPER_LIMITS,
                               mimic=((p + "right_finger", -1.0),)))
        arms.append(ArmSlot(
            arm_index=index,
            ee_type=(EndEffectorType.END_EFFECTOR_TYPE_DUAL_ARM_LEFT if side == "left"
                     else EndEffectorType.END_EFFECTOR_TYPE_DUAL_ARM_RIGHT),
            arm_joints=[p + jn for jn in ARM_JOINTS], gripper_joint=p + "left_finger",
            ee_frame=p + "gripper_link", reference_camera="top"))
    for k in list(spec.keys):
        spec.delete(k)   # the file's keyframe no longer matches our actuator list
    model = spec.compile()
    home = np.array([*HOME_ARM, HOME_GRIPPER] * 2)
    return SimScene(
        model=model, platform="robot_aloha", model_uri=MODEL_URI, joints=tuple(joints),
        arms=tuple(arms),
        cameras=(SimCamera("top", view_direction="opposite side"),
                 SimCamera("left_wrist", link="vx300s_left/gripper_link",
                           view_direction="arm side"),
                 SimCamera("right_wrist", link="vx300s_right/gripper_link",
                           view_direction="arm side")),
        home=home, tasks={"transfer_cube": TransferCube()}, default_task="transfer_cube")
