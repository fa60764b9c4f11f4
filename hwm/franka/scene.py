"""The simulated Franka table-top (the paper's §4.1 setting, rebuilt in MuJoCo): a Panda on a table
with a graspable cube, a flat goal pad and a drawer, seen by one fixed camera.

The Panda is gymnasium-robotics' kitchen Franka (``franka_assets/``: ``chain.xml`` the kinematic
chain, ``assets.xml`` its meshes and defaults, ``actuator.xml`` its joint position servos); that
folder has no ``franka_panda.xml``, so the scene below includes the three parts around a table of
its own. Edits made on the compiled spec, not on the shipped files:

- the visual meshes are deleted and the collision meshes are drawn instead (the visual meshes cost
  ~13 ms a frame at 64-128 px in software rendering); the fingers' 26 collision capsules and boxes
  stay hidden (group 3: they cost ~11 ms a frame) and their 32-face mesh is drawn; a frame then
  takes ~2 ms (docs/experiments.md, 2026-12-25);
- every arm body is gravity-compensated (``gravcomp=1``), so the servos only track their targets
  and a held pose does not sag; the arm's servos are stiffer and less damped than shipped
  (`SceneParams.arm_kp_scale`, `arm_damping`), so a step's move is done by the step's end.

World frame: the table top is z = 0, the robot's base at the origin, x away from the robot
(toward the camera), y to its left. The drawer slides along −x (toward the robot); its joint is
the opening in metres (0 = closed).
"""
from __future__ import annotations

import glob
import importlib.util
import os
from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass(frozen=True)
class SceneParams:
    cube_half: float = 0.0225  # half the cube's side (a 4.5 cm cube)
    cube_mass: float = 0.1  # kg
    cube_xy: tuple[float, float] = (0.5, 0.15)  # the default start
    pad_xy: tuple[float, float] = (0.5, -0.15)  # the goal pad's default place (visual only)
    pad_half: float = 0.04  # the pad is a 8 × 8 cm square, 2 mm thick
    drawer_xy: tuple[float, float] = (0.55, 0.36)  # centre of the drawer's front face, closed
    drawer_size: tuple[float, float, float] = (0.16, 0.18, 0.07)  # depth (x), width (y), height (z)
    drawer_travel: float = 0.2  # the slide joint's range, metres of opening
    handle_standoff: float = 0.05  # the handle bar's axis in front of the drawer face: room for a half-open finger
    handle_radius: float = 0.008
    camera_pos: tuple[float, float, float] = (0.95, 0.05, 0.62)
    camera_target: tuple[float, float, float] = (0.42, 0.08, 0.02)
    camera_fovy: float = 55.0
    timestep: float = 0.002  # physics step (the shipped assets' value)
    # the arm's servos, stiffer than shipped (kp 870 / 120, damping 100 / 10 on joints 1-4 / 5-7): the
    # shipped ones lagged their ramped targets by 18 mm of end-effector motion per step (median)
    arm_kp_scale: float = 5.0
    arm_damping: tuple[float, float] = (40.0, 4.0)  # joints 1-4, joints 5-7


ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")
EE_SITE = "end_effector"  # between the finger pads, on the hand's axis (chain.xml)
CAMERA = "front"


def franka_assets_dir() -> str:
    """The installed gymnasium-robotics Panda parts (chain, assets, actuators, meshes)."""
    # found, not imported: importing gymnasium_robotics registers every env and prints warnings
    root = importlib.util.find_spec("gymnasium_robotics").submodule_search_locations[0]
    found = glob.glob(os.path.join(root, "envs", "assets", "kitchen_franka", "franka_assets"))
    if not found:
        raise FileNotFoundError(f"no kitchen_franka/franka_assets under {root}")
    return found[0]


def _look_at_xyaxes(pos, target) -> str:
    """MuJoCo's camera `xyaxes` for a camera at `pos` looking at `target`, image up ≈ world z."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def _objects_xml(p: SceneParams) -> str:
    """Table, cube, pad, drawer cabinet and drawer (bodies and geoms inside <worldbody>)."""
    depth, width, height = p.drawer_size
    fx, fy = p.drawer_xy
    h = p.cube_half
    bar = p.handle_standoff
    return f"""
    <geom name="table" type="box" pos="0.45 0 -0.025" size="0.6 0.75 0.025" rgba="0.82 0.8 0.76 1"/>
    <geom name="pad" type="box" pos="{p.pad_xy[0]} {p.pad_xy[1]} 0.001" size="{p.pad_half} {p.pad_half} 0.001"
          rgba="0.2 0.75 0.3 1" contype="0" conaffinity="0"/>
    <body name="cube" pos="{p.cube_xy[0]} {p.cube_xy[1]} {h}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{h} {h} {h}" mass="{p.cube_mass}" rgba="0.85 0.12 0.1 1"
            friction="1 0.01 0.001" condim="4"/>
    </body>
    <body name="cabinet" pos="{fx + depth / 2} {fy} 0">
      <geom name="cabinet" type="box" pos="0.005 0 {height / 2 + 0.005}" size="{depth / 2 + 0.005} {width / 2 + 0.01} {height / 2 + 0.005}"
            rgba="0.55 0.4 0.28 1" contype="2" conaffinity="1"/>
      <body name="drawer">
        <joint name="drawer" type="slide" axis="-1 0 0" range="0 {p.drawer_travel}" damping="10" frictionloss="0.5"
               armature="0.05"/>
        <geom name="drawer" type="box" pos="0 0 {height / 2 + 0.002}" size="{depth / 2} {width / 2} {height / 2}"
              rgba="0.75 0.58 0.38 1" contype="4" conaffinity="1" mass="0.5"/>
        <geom name="handle_post_l" type="box" pos="{-depth / 2 - bar / 2} {width / 4} {height * 0.6}"
              size="{bar / 2} 0.006 0.006" rgba="0.2 0.2 0.22 1" mass="0.02" contype="4" conaffinity="1"/>
        <geom name="handle_post_r" type="box" pos="{-depth / 2 - bar / 2} {-width / 4} {height * 0.6}"
              size="{bar / 2} 0.006 0.006" rgba="0.2 0.2 0.22 1" mass="0.02" contype="4" conaffinity="1"/>
        <geom name="handle" type="capsule" fromto="{-depth / 2 - bar} {width / 4 + 0.006} {height * 0.6} {-depth / 2 - bar} {-width / 4 - 0.006} {height * 0.6}"
              size="{p.handle_radius}" rgba="0.2 0.2 0.22 1" mass="0.02" friction="1 0.01 0.001" contype="4" conaffinity="1"/>
      </body>
    </body>"""


def scene_xml(p: SceneParams) -> str:
    a = franka_assets_dir()
    return f"""<mujoco model="franka_table">
  <include file="{a}/assets.xml"/>
  <compiler angle="radian" meshdir="{a}/meshes" autolimits="true"/>
  <option timestep="{p.timestep}" integrator="implicitfast"/>
  <visual><global offwidth="256" offheight="256"/><quality shadowsize="0"/></visual>
  <worldbody>
    <light pos="0.6 0.3 1.6" dir="-0.2 -0.1 -1" diffuse="0.7 0.7 0.7" directional="true"/>
    <light pos="1.5 -0.5 1.2" dir="-1 0.3 -0.8" diffuse="0.35 0.35 0.35" directional="true"/>
    <camera name="{CAMERA}" pos="{' '.join(map(str, p.camera_pos))}" fovy="{p.camera_fovy}"
            xyaxes="{_look_at_xyaxes(p.camera_pos, p.camera_target)}"/>
    <body name="robot" pos="0 0 0">
      <include file="{a}/chain.xml"/>
    </body>
    {_objects_xml(p)}
  </worldbody>
  <include file="{a}/actuator.xml"/>
</mujoco>"""


def build_model(p: SceneParams = SceneParams()) -> mujoco.MjModel:
    """Compile the scene: visual meshes out, collision geoms drawn, the arm gravity-compensated."""
    spec = mujoco.MjSpec.from_string(scene_xml(p))
    for geom in [g for g in spec.geoms if g.classname.name == "panda_viz" and g.meshname != "finger_viz"]:
        spec.delete(geom)
    for mesh in [m for m in spec.meshes if m.name.endswith("_viz") and m.name != "finger_viz"]:
        spec.delete(mesh)  # unused now; loading them costs compile time
    for g in spec.geoms:
        if g.classname.name == "panda_col":
            g.group, g.rgba = 0, (0.93, 0.93, 0.95, 1.0)  # drawn (the shipped collision group, 3, is hidden)
        elif g.meshname == "finger_viz":
            g.rgba = (0.25, 0.25, 0.28, 1.0)  # the finger's collision-mesh shape, drawn in place of
            # its 13 collision primitives (capsules cost 10 ms a frame in software rendering, measured)
    for body in spec.bodies:
        if body.name.startswith("panda0_"):
            body.gravcomp = 1.0
    for i, name in enumerate(ARM_JOINTS):
        spec.joint(name).damping = p.arm_damping[0 if i < 4 else 1]
        servo = spec.actuator(name.removeprefix("robot:"))
        servo.gainprm[0] *= p.arm_kp_scale
        servo.biasprm[1] *= p.arm_kp_scale
    return spec.compile()


def handle_position(p: SceneParams, opening: float) -> np.ndarray:
    """The handle bar's centre (world xyz) with the drawer open by `opening` metres."""
    depth, _, height = p.drawer_size
    return np.array([p.drawer_xy[0] - p.handle_standoff - opening, p.drawer_xy[1], 0.6 * height])
