"""The robot and its two tasks (HIL-SERL Section 3.3 and the appendix tasks "Object Flipping"
and "RAM Insertion"), in one file: the arm as MJCF, the tasks, the cameras and the API.

The arm is a 7-joint, torque-driven chain of primitive geoms (roughly Franka-sized, without the
Franka's link offsets). Physics runs at 1 kHz (timestep 0.001 s); the policy acts at 10 Hz, so
one environment step is 100 controller ticks, all run inside ``minihil.controller``.
"""
import minihil  # noqa: F401  (sets MUJOCO_GL=egl before mujoco is imported)

import mujoco
import numpy as np

TASKS = ("flip", "insert")

# Home postures (rad). Both keep the elbow well bent and the wrist away from its limits, so the
# arm is far from singular there. insert: the flange points straight down over the slot.
# flip: the flange points forward, holding the pan's handle horizontally.
HOME_Q = {
    "insert": np.array([0.0, 0.797, 0.0, 1.787, 0.0, np.pi - 0.797 - 1.787, 0.0]),
    "flip": np.array([0.0, 0.307, 0.0, 2.420, 0.0, np.pi / 2 - 0.307 - 2.420, 0.0]),
}
N_ARM = 7

# Insert geometry (m). The peg is a thin plate ("RAM stick"); the slot leaves 1 mm per side.
PEG_HALF = (0.025, 0.005, 0.02)     # half sizes x (length), y (thickness), z (height)
SLOT_CLEARANCE = 0.001              # per side
SLOT_DEPTH = 0.02
SLOT_POS = (0.5, 0.0, 0.05)         # centre of the slot's opening (top of the slot block)

# Flip geometry (m): a square pan in front of the flange, the object a thin two-coloured disc.
PAN_HALF = 0.09                     # half width of the pan floor
PAN_HANDLE = 0.18                   # flange to pan centre
PANCAKE_RADIUS = 0.045
PANCAKE_HALF_THICKNESS = 0.006


def _tool_xml(task):
    """The bodies fixed to the flange for one task: MJCF string."""
    if task == "insert":
        px, py, pz = PEG_HALF
        return f"""
          <site name="ft_site" pos="0 0 0" size="0.005" rgba="1 0 0 0"/>
          <geom name="gripper" type="box" size="0.04 0.012 0.02" pos="0 0 0.02" rgba="0.2 0.2 0.2 1"
                contype="0" conaffinity="0" mass="0.5"/>
          <geom name="peg" type="box" size="{px} {py} {pz}" pos="0 0 {0.04 + pz}"
                rgba="0.1 0.5 0.1 1" mass="0.05" friction="0.3 0.005 0.0001"/>
          <site name="tcp" pos="0 0 {0.04 + 2 * pz}" size="0.004" rgba="1 1 0 1"/>
          <camera name="wrist" pos="0.07 0 0" xyaxes="0 -1 0 -0.864 0 -0.504" fovy="60"/>
        """
    if task == "flip":
        h = PAN_HALF
        wall = f'type="box" rgba="0.3 0.3 0.35 1" mass="0.02"'
        # Flange z points forward (world +x); the tcp frame sits at the pan centre with its z axis
        # along the pan normal (world up at home) and its x axis forward.
        return f"""
          <site name="ft_site" pos="0 0 0" size="0.005" rgba="1 0 0 0"/>
          <geom name="handle" type="capsule" fromto="0 0 0 0 0 {PAN_HANDLE - h}" size="0.012"
                rgba="0.2 0.2 0.2 1" mass="0.2" contype="0" conaffinity="0"/>
          <!-- pan frame: x = flange z (forward), z = pan normal (world up at home) -->
          <body name="pan" pos="0 0 {PAN_HANDLE}" xyaxes="0 0 1 0 1 0">
            <geom name="pan_floor" type="box" size="{h} {h} 0.004" pos="0 0 -0.004"
                  rgba="0.25 0.25 0.3 1" mass="0.3" friction="0.8 0.005 0.0001"/>
            <geom name="wall_px" {wall} size="0.004 {h} 0.015" pos="{h} 0 0.011"/>
            <geom name="wall_nx" {wall} size="0.004 {h} 0.015" pos="{-h} 0 0.011"/>
            <geom name="wall_py" {wall} size="{h} 0.004 0.015" pos="0 {h} 0.011"/>
            <geom name="wall_ny" {wall} size="{h} 0.004 0.015" pos="0 {-h} 0.011"/>
            <site name="tcp" pos="0 0 0" size="0.004" rgba="1 1 0 1"/>
            <camera name="wrist" pos="-0.2 0 0.12" xyaxes="0 -1 0 0.643 0 0.766" fovy="70"/>
          </body>
        """
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")


def _scene_xml(task):
    """The world around the arm for one task: MJCF string."""
    if task == "insert":
        sx, sy, sz = SLOT_POS
        gx = PEG_HALF[0] + SLOT_CLEARANCE     # half gap along x
        gy = PEG_HALF[1] + SLOT_CLEARANCE     # half gap along y
        wt = 0.01                             # wall thickness
        d = SLOT_DEPTH
        block = 'type="box" rgba="0.15 0.3 0.6 1" friction="0.3 0.005 0.0001"'
        return f"""
          <body name="slot" pos="{sx} {sy} {sz}">
            <geom name="slot_base" {block} size="{gx + wt} {gy + wt} {(sz - d) / 2}"
                  pos="0 0 {-d - (sz - d) / 2}"/>
            <geom name="slot_px" {block} size="{wt / 2} {gy + wt} {d / 2}" pos="{gx + wt / 2} 0 {-d / 2}"/>
            <geom name="slot_nx" {block} size="{wt / 2} {gy + wt} {d / 2}" pos="{-gx - wt / 2} 0 {-d / 2}"/>
            <geom name="slot_py" {block} size="{gx} {wt / 2} {d / 2}" pos="0 {gy + wt / 2} {-d / 2}"/>
            <geom name="slot_ny" {block} size="{gx} {wt / 2} {d / 2}" pos="0 {-gy - wt / 2} {-d / 2}"/>
            <site name="slot_bottom" pos="0 0 {-d}" size="0.003" rgba="1 0 1 1"/>
          </body>
          <camera name="side" pos="0.5 -0.35 0.15" xyaxes="1 0 0 0 0.275 0.962" fovy="45"/>
        """
    if task == "flip":
        r, t = PANCAKE_RADIUS, PANCAKE_HALF_THICKNESS
        return f"""
          <body name="pancake" pos="0.55 0 0.36">
            <freejoint name="pancake"/>
            <geom name="pancake_top" type="cylinder" size="{r} {t / 2}" pos="0 0 {t / 2}"
                  rgba="0.95 0.75 0.2 1" mass="0.03" friction="0.6 0.005 0.0001"/>
            <geom name="pancake_bottom" type="cylinder" size="{r} {t / 2}" pos="0 0 {-t / 2}"
                  rgba="0.5 0.25 0.1 1" mass="0.03" friction="0.6 0.005 0.0001"/>
          </body>
          <camera name="side" pos="0.55 -0.6 0.45" xyaxes="1 0 0 0 0.164 0.986" fovy="50"/>
        """
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")


def arm_xml(task: str = "insert") -> str:
    """The full MJCF of the arm and one task's scene.

    Seven revolute joints j1..j7 (yaw, pitch, roll, pitch, roll, pitch, roll), each driven by a
    motor with gear 1 (ctrl = joint torque in N m). The end-effector site is "tcp"; insert also
    has a force/torque sensor pair ("ft_force", "ft_torque") at the wrist site "ft_site".
    Cameras: "wrist" (on the hand) and "side" (fixed). Shadows, reflections and skybox are off so
    that software rendering stays cheap.
    """
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    arm = 'rgba="0.85 0.85 0.88 1" contype="0" conaffinity="0"'
    sensors = """
      <sensor>
        <force name="ft_force" site="ft_site"/>
        <torque name="ft_torque" site="ft_site"/>
      </sensor>""" if task == "insert" else ""
    home = " ".join(f"{v:.6f}" for v in HOME_Q[task])
    qpos0 = home + (f" 0.55 0 {0.345 + PANCAKE_HALF_THICKNESS + 0.001} 1 0 0 0" if task == "flip" else "")
    return f"""
<mujoco model="minihil_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="1"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <rgba haze="0 0 0 0"/>
  </visual>
  <default>
    <joint damping="2.0" armature="0.1"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-150 150"/>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light name="sun" directional="true" castshadow="false" pos="0 0 3" dir="0 0 -1"
           diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.05" rgba="0.55 0.5 0.45 1"/>
    <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 0.05" {arm}/>
    <body name="link1" pos="0 0 0.1">
      <joint name="j1" axis="0 0 1" range="-2.8 2.8"/>
      <geom type="cylinder" size="0.06 0.09" pos="0 0 0.09" mass="3.0" {arm}/>
      <body name="link2" pos="0 0 0.23">
        <joint name="j2" axis="0 1 0" range="-1.7 1.7"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.055" mass="3.0" {arm}/>
        <body name="link3" pos="0 0 0.2">
          <joint name="j3" axis="0 0 1" range="-2.8 2.8"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.05" mass="2.5" {arm}/>
          <body name="link4" pos="0 0 0.2">
            <joint name="j4" axis="0 1 0" range="0.1 2.9"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.045" mass="2.0" {arm}/>
            <body name="link5" pos="0 0 0.2">
              <joint name="j5" axis="0 0 1" range="-2.8 2.8"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.18" size="0.04" mass="1.5" {arm}/>
              <body name="link6" pos="0 0 0.2">
                <joint name="j6" axis="0 1 0" range="-2.5 2.5"/>
                <geom type="capsule" fromto="0 0 0 0 0 0.06" size="0.035" mass="1.0" {arm}/>
                <body name="link7" pos="0 0 0.07">
                  <joint name="j7" axis="0 0 1" range="-2.8 2.8"/>
                  <geom type="cylinder" size="0.04 0.01" pos="0 0 0.01" mass="0.4" {arm}/>
                  <body name="hand" pos="0 0 0.02">
                    {_tool_xml(task)}
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    {_scene_xml(task)}
  </worldbody>
  <actuator>
    {"".join(f'<motor name="m{i}" joint="j{i}"/>' for i in range(1, 8))}
  </actuator>{sensors}
  <keyframe>
    <key name="home" qpos="{qpos0}"/>
  </keyframe>
</mujoco>
"""


def build_model(task: str = "insert") -> mujoco.MjModel:
    """Compile ``arm_xml(task)``: an ``MjModel`` with nq = 7 (insert) or 7 + 7 (flip)."""
    return mujoco.MjModel.from_xml_string(arm_xml(task))
