"""The robot and its two tasks (HIL-SERL Section 3.3 and the appendix tasks "Object Flipping"
and "RAM Insertion"), in one file: the arm as MJCF, the tasks, the cameras and the API.

The arm is a 7-joint, torque-driven chain of primitive geoms (roughly Franka-sized, without the
Franka's link offsets). Physics runs at 1 kHz (timestep 0.001 s); the policy acts at 10 Hz, so
one environment step is 100 controller ticks, all run inside ``minihil.controller`` (in C).

API (Gymnasium-style, no gymnasium)::

    env = minihil.env.make("insert", obs="state" | "pixels", image_size=64)
    obs, info = env.reset(seed=0)       # seed: reseed the env's np.random.Generator; None: continue
    obs, reward, terminated, truncated, info = env.step(action)   # action in [-1, 1]^A
    frame = env.render()                # (240, 320, 3) uint8 side view, for GIFs
    env.close()

Observations (a dict; vectors float32, images uint8 (H, W, 3)):

    tcp_pose     (7,)  end-effector pose relative to the episode's first one, T_b0^-1 T_bt:
                       position (m) in the start frame, quaternion w-x-y-z with w >= 0
    tcp_vel      (6,)  end-effector twist (v m/s, w rad/s) in the current end-effector frame
    q, dq        (7,)  flip only: joint angles (rad) and velocities (rad/s)
    tcp_force    (3,)  insert only: wrist force (N), end-effector axes, zeroed at reset
    tcp_torque   (3,)  insert only: wrist torque (N m), likewise
    object_pose  (9,)  flip, state mode: object position (m) and its x and z axes, in the
                       end-effector frame (continuous, unlike a quaternion near a 180 deg flip)
    target_pose  (7,)  insert, state mode: the seated pose of the tcp (slot bottom centre, tool
                       axes) in the end-effector frame: position (m), quaternion w-x-y-z, w >= 0
    wrist, side        pixel mode: camera images (``cameras=`` picks which; insert also has
                       "wrist2", a second wrist view, like the paper's wrist_1, wrist_2)

Tasks:

- ``flip``: a pan is fixed to the end effector (tcp = pan centre, x forward, z up); a flat
  two-coloured object lies at a random spot (+-3.5 cm). Action (F_x, F_z, tau_y) in the tcp
  frame, scaled to 60 N / 10 N m, sent as a feedforward wrench; a weak spring (100 N/m) pulls the
  pan home between tosses, and outside a +-15 cm safety box outward forces are dropped. Success: the object is upside down relative to the pan (normals within
  ~25 deg of opposite), inside its walls, near its floor and at rest relative to it. Failure: it
  fell off the pan (``info["dropped"]``), which also terminates the episode (reward 0).
- ``insert``: a peg (50 x 10 mm plate) held by the end effector, a slot with 1 mm clearance per
  side and 20 mm deep. Action: a twist (v, w) in the tcp frame, scaled to 0.1 m/s and 0.3 rad/s,
  integrated into the reference of the impedance controller (1000 N/m, reference limited to
  1 cm, so at most ~10 N of spring force) and kept in a safety box around the slot. Start: 3 cm above the slot, offset uniformly by
  +-2 cm in x, y and +-3 deg in yaw (the paper's 4 cm, 6 deg ranges). Success: the peg tip within
  3 mm of the slot bottom, inside the opening.

Rewards are sparse: 1.0 on the step that succeeds (which terminates), else 0.0;
``info["success"]`` is the ground truth at every step; ``truncated`` after ``max_steps`` (100).
``env.expert_state()`` gives privileged quantities to the scripted experts (minihil/human.py).
"""
import minihil  # noqa: F401  (sets MUJOCO_GL=egl before mujoco is imported)

import math

import mujoco
import numpy as np

from minihil import se3
from minihil.controller import Controller, ControllerParams
from minihil.spaces import Box

TASKS = ("flip", "insert", "pick_insert")   # the one-arm tasks; pick_insert: minihil/pick_insert.py (the gripper)
ALL_TASKS = TASKS + ("handover",)           # handover: two arms, minihil/handover.py

# Home postures (rad). Both keep the elbow well bent and the wrist away from its limits, so the
# arm is far from singular there. insert: the flange points straight down over the slot.
# flip: the flange points forward, holding the pan's handle horizontally.
HOME_Q = {
    "insert": np.array([0.0, 0.797, 0.0, 1.787, 0.0, np.pi - 0.797 - 1.787, 0.0]),
    "flip": np.array([0.0, 0.307, 0.0, 2.420, 0.0, np.pi / 2 - 0.307 - 2.420, 0.0]),
}
HOME_Q["pick_insert"] = HOME_Q["insert"]   # the flange points down, as for insert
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
          <site name="ft_site" pos="0 0 0" size="0.005" group="3"/>
          <geom name="gripper" type="box" size="0.04 0.012 0.02" pos="0 0 0.02" rgba="0.2 0.2 0.2 1"
                contype="0" conaffinity="0" mass="0.5"/>
          <geom name="peg" type="box" size="{px} {py} {pz}" pos="0 0 {0.04 + pz}"
                rgba="0.1 0.5 0.1 1" mass="0.05" friction="0.3 0.005 0.0001"/>
          <site name="tcp" pos="0 0 {0.04 + 2 * pz}" size="0.004" group="3"/>
          <camera name="wrist" pos="0.09 0 0.03" xyaxes="0 -1 0 -0.614 0 -0.789" fovy="55"/>
          <!-- a second wrist view from the other side (the paper's RAM task uses two) -->
          <camera name="wrist2" pos="-0.09 0 0.03" xyaxes="0 1 0 0.614 0 -0.789" fovy="55"/>
        """
    if task == "flip":
        h = PAN_HALF
        wall = 'type="box" rgba="0.3 0.3 0.35 1" mass="0.02"'
        # Flange z points forward (world +x); the tcp frame sits at the pan centre with its z axis
        # along the pan normal (world up at home) and its x axis forward.
        return f"""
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
            <site name="tcp" pos="0 0 0" size="0.004" group="3"/>
            <camera name="wrist" pos="-0.2 0 0.12" xyaxes="0 -1 0 0.643 0 0.766" fovy="70"/>
          </body>
        """
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(ALL_TASKS)}")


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
            <!-- the frame the tcp must reach: slot bottom centre, axes as the tcp's at home -->
            <site name="slot_bottom" pos="0 0 {-d}" quat="0 0 1 0" size="0.003" group="3"/>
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
          <camera name="side" pos="0.55 -0.42 0.45" xyaxes="1 0 0 0 0.21 0.978" fovy="50"/>
        """
    raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(ALL_TASKS)}")


def arm_xml(task: str = "insert", parts: dict = None) -> str:
    """The full MJCF of the arm and one task's scene.

    Seven revolute joints j1..j7 (yaw, pitch, roll, pitch, roll, pitch, roll), each driven by a
    motor with gear 1 (ctrl = joint torque in N m). The end-effector site is "tcp"; insert also
    has a force/torque sensor pair ("ft_force", "ft_torque") at the wrist site "ft_site".
    Cameras: "wrist" (on the hand), "side" (fixed) and, for insert, "wrist2" (the hand's other
    side). Shadows, reflections and skybox are off so
    that software rendering stays cheap.
    parts: MJCF pieces of a task defined in its own module (``minihil/pick_insert.py``):
    {"tool", "scene", "actuators", "qpos", "extra"} (tool and scene bodies, extra actuators, the
    extra qpos of the home keyframe, other top-level elements); None for flip and insert.
    """
    if parts is None and task == "pick_insert":   # its pieces live in its own module
        from minihil.pick_insert import parts as pick_parts
        parts = pick_parts()
    if parts is None and task not in ("flip", "insert"):
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(ALL_TASKS)}")
    arm = 'rgba="0.85 0.85 0.88 1" contype="0" conaffinity="0"'
    sensors = """
      <sensor>
        <force name="ft_force" site="ft_site"/>
        <torque name="ft_torque" site="ft_site"/>
      </sensor>""" if task != "flip" else ""
    home = " ".join(f"{v:.6f}" for v in HOME_Q[task])
    qpos0 = home + (f" 0.55 0 {0.345 + PANCAKE_HALF_THICKNESS + 0.001} 1 0 0 0" if task == "flip" else "")
    if parts is not None:
        qpos0 = home + " " + parts["qpos"]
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
                    {parts["tool"] if parts else _tool_xml(task)}
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    {parts["scene"] if parts else _scene_xml(task)}
  </worldbody>
  <actuator>
    {"".join(f'<motor name="m{i}" joint="j{i}"/>' for i in range(1, 8))}{parts["actuators"] if parts else ""}
  </actuator>{parts.get("extra", "") if parts else ""}{sensors}
  <keyframe>
    <key name="home" qpos="{qpos0}"/>
  </keyframe>
</mujoco>
"""


def build_model(task: str = "insert") -> mujoco.MjModel:
    """Compile ``arm_xml(task)``: an ``MjModel`` with nq = 7 (insert) or 7 + 7 (flip)."""
    return mujoco.MjModel.from_xml_string(arm_xml(task))


# ---------------------------------------------------------------------------------------------
# Task settings (SI units). The paper's table values are marked.
# ---------------------------------------------------------------------------------------------
CONTROL_HZ = 10.0          # policy rate (paper: "Environment update frequency 10 HZ")
N_SUBSTEPS = 100           # 1 kHz controller ticks per policy step (paper: 1000 Hz real-time layer)
MAX_STEPS = 100            # paper: "Max episode length 100 environment steps" (both tasks)

# insert: twist action scale, start randomisation (paper: "4 cm in x and y, 6 deg in rz"), success.
INSERT_V_MAX = 0.1                  # m/s at action 1 (1 cm per step)
INSERT_W_MAX = 0.3                  # rad/s at action 1 (1.7 deg per step)
INSERT_START_XY = 0.02              # start tcp uniform in +-2 cm (x, y) around the slot axis
INSERT_START_YAW = np.deg2rad(3.0)  # and +-3 deg about the vertical
INSERT_START_HEIGHT = 0.03          # peg tip this far above the slot opening
INSERT_REF_LEASH = (0.02, 0.2)      # the reference stays within 2 cm / 0.2 rad of the measured pose
INSERT_SEAT_TOL = 0.003             # success: tip within 3 mm of the slot bottom, inside the slot
# Safety box, as on the real robot: the reference stays within +-4 cm (x, y) of the slot axis,
# between 5 mm below the slot bottom and 6 cm above the opening, and within 0.2 rad of pointing
# straight down (so yaw up to ~11 deg).
INSERT_BOX_XY = 0.04
INSERT_BOX_Z = (-SLOT_DEPTH - 0.005, 0.06)
INSERT_BOX_ROT = 0.2

# flip: wrench action scale, object placement, success and failure.
FLIP_F_MAX = 60.0                   # N for |F_x|, |F_z| at action 1
FLIP_TAU_MAX = 10.0                 # N m for |tau_y| at action 1
FLIP_SPOT = 0.035                   # object centre uniform in +-3.5 cm (x, y) on the pan
FLIP_FLIPPED_COS = -0.9             # success: object normal . pan normal below this (> 154 deg)
FLIP_REST_SPEED = 0.15              # success: object speed relative to the pan below this, m/s
FLIP_DROP_HEIGHT = 0.08             # failure: object centre this far below the pan surface
FLIP_BOX = 0.15                     # safety box: outside home +-15 cm, outward forces are dropped


def _quat(R):
    """Quaternion (4,) w-x-y-z with w >= 0 of a rotation matrix (3, 3), by MuJoCo's C code.

    The same value as ``se3.mat_to_quat`` (tests check it) at a tenth of the cost; env.step
    calls it every step, so it matters here (see benchmarks/bench_env.py)."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, R.reshape(9) if R.flags.c_contiguous else np.ascontiguousarray(R).reshape(9))
    if q[0] < 0:
        q *= -1.0
    return q


def _flip_params(q_home):
    """Flip runs the wrench law with a weak spring (soft impedance) that brings the pan back home
    between tosses; the policy's feedforward wrench dominates it (60 N vs at most 5 N)."""
    return ControllerParams(mode="impedance", kp_pos=100.0, kd_pos=15.0, kp_rot=3.0, kd_rot=0.3,
                            delta_pos=0.05, delta_rot=0.3, kp_null=10.0, kd_null=2.0,
                            q_null=q_home)


def _insert_params(q_home):
    """Insert runs the impedance law with reference limiting (the controller's defaults:
    1000 N/m, 1 cm limit, so the spring pushes with at most 10 N)."""
    return ControllerParams(mode="impedance", q_null=q_home)


# ---------------------------------------------------------------------------------------------
# The environment
# ---------------------------------------------------------------------------------------------
def _check_int(name, value, lo, hi):
    """value as an int, TypeError unless it is one (bool refused), ValueError outside lo..hi."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in {lo}..{hi}, got {value}")
    return int(value)


def _check_seed(seed, where):
    """None or an int in 0..2**63-1 (what np.random.default_rng accepts), else TypeError/ValueError."""
    if seed is None:
        return None
    return _check_int(f"{where}: seed", seed, 0, 2**63 - 1)


def _check_cameras(cameras):
    """None or a tuple of distinct camera names (strings); the names are checked against the
    model later. A bare string is refused: cameras="wrist" would read as ("w", "r", ...)."""
    if cameras is None:
        return None
    if isinstance(cameras, (str, bytes)) or not isinstance(cameras, (list, tuple)):
        raise TypeError(f"cameras must be a list or tuple of camera names, got {type(cameras).__name__} "
                        f"{cameras!r}")
    bad = [c for c in cameras if not isinstance(c, str)]
    if bad:
        raise TypeError(f"cameras must be names (str), got {bad!r} in {cameras!r}")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras must be distinct names, got {cameras!r}")
    return tuple(cameras)


class _TaskDefault:
    """The default of ``make(max_steps=...)``: the task's own episode length (``TASK_MAX_STEPS``)."""

    def __repr__(self):
        return "the task's"


TASK_DEFAULT = _TaskDefault()
TASK_MAX_STEPS = {"flip": MAX_STEPS, "insert": MAX_STEPS, "pick_insert": 120, "handover": 200}   # paper tables


def make(task: str, obs: str = "state", image_size: int = 64, cameras=None, backend: str = "c",
         max_steps: int = TASK_DEFAULT, seed=None) -> "Env":
    """Build an environment.

    Bad arguments raise before anything is built: TypeError for a wrong type (a non-str task,
    a float image_size, a bool seed, cameras that are not a list of names), ValueError for a
    wrong value (an unknown task, obs mode or camera, image_size outside 8..480, max_steps < 1, a
    negative seed). Not thread-safe: one Env (its MjData, renderers and generator) belongs to one
    thread at a time.

    task: "flip" or "insert".
    obs: "state" (vectors only, with the object's / target's pose relative to the end effector)
        or "pixels" (vectors without it, plus uint8 (image_size, image_size, 3) images).
    image_size: side of the square camera images, pixels (the paper crops to 128).
    cameras: camera names for pixel observations; default ("wrist", "side").
    backend: controller backend, "c" (fast) or "numpy" (reference).
    max_steps: episode length before truncation; default the task's (``TASK_MAX_STEPS``, the
        paper's: 100; pick_insert 120).
    seed: seeds the env's own np.random.Generator (reset(seed) reseeds it).
    """
    if max_steps is TASK_DEFAULT:
        max_steps = TASK_MAX_STEPS.get(task, MAX_STEPS) if isinstance(task, str) else MAX_STEPS
    if task == "pick_insert":   # the gripper task lives in its own module (it imports this one)
        from minihil.pick_insert import PickInsertEnv
        return PickInsertEnv(task, obs=obs, image_size=image_size, cameras=cameras, backend=backend,
                             max_steps=max_steps, seed=seed)
    if task == "handover":      # the two-arm task lives in its own module (it imports this one)
        from minihil.handover import HandoverEnv
        return HandoverEnv(obs=obs, image_size=image_size, cameras=cameras, backend=backend,
                           max_steps=max_steps, seed=seed)
    return Env(task, obs=obs, image_size=image_size, cameras=cameras, backend=backend,
               max_steps=max_steps, seed=seed)


class Env:
    """A Gymnasium-style robot environment without gymnasium (see ``make``).

    Not thread-safe: its MjData, renderers, controller and generator belong to one thread at a
    time (the controller refuses a second concurrent ``run``; nothing else is guarded)."""

    dt = 1.0 / CONTROL_HZ

    def __init__(self, task, obs="state", image_size=64, cameras=None, backend="c",
                 max_steps=MAX_STEPS, seed=None):
        if not isinstance(task, str):
            raise TypeError(f"task must be a str, one of {', '.join(ALL_TASKS)}; got {type(task).__name__}")
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(ALL_TASKS)}")
        if not isinstance(obs, str) or obs not in ("state", "pixels"):
            raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
        # 480: the offscreen buffer's height in the MJCF (<global offheight>)
        image_size = _check_int("image_size (pixels)", image_size, 8, 480)
        max_steps = _check_int("max_steps", max_steps, 1, 10**9)
        cameras = _check_cameras(cameras)
        seed = _check_seed(seed, "make")
        if not isinstance(backend, str):
            raise TypeError(f"backend must be 'c' or 'numpy', got {type(backend).__name__}")
        self.task, self.obs_mode, self.max_steps = task, obs, max_steps
        self.image_size = image_size
        self._closed = False
        self.model = self._build_model(task)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.q_home = HOME_Q[task].copy()
        mujoco.mj_resetDataKeyframe(m, self.data, 0)
        params = _flip_params(self.q_home) if task == "flip" else _insert_params(self.q_home)
        self.controller = Controller(m, self.data, "tcp", N_ARM, params, backend=backend)
        self._site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        # Views into data (they follow every mj_forward; never written here): the hot path of
        # step() reads the tcp pose through them instead of copying it several times per step.
        self._tcp_pos = self.data.site_xpos[self._site]               # (3,) m, world
        self._tcp_R = self.data.site_xmat[self._site].reshape(3, 3)   # (3, 3), world
        self._rng = np.random.default_rng(seed)
        self._vel6 = np.zeros(6)
        self._vel6_world = np.zeros(6)
        self._t = None                       # step counter; None until the first reset
        self._p0, self._R0 = np.zeros(3), np.eye(3)
        if task == "flip":
            self._obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pancake")
            self._obj_qpos = m.jnt_qposadr[m.body_jntadr[self._obj]]
            self._obj_dof = m.jnt_dofadr[m.body_jntadr[self._obj]]
            self.action_space = Box((3,), np.float32, -1.0, 1.0)
        else:
            self._slot_bottom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "slot_bottom")
            self._ft = (m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")],
                        m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")])
            self._ft_bias = np.zeros(6)
            # The force and torque sensors are declared together, so their 6 values are adjacent.
            assert self._ft[1] == self._ft[0] + 3
            self._ref_pos, self._ref_quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
            self._box_lo = np.array(SLOT_POS) + [-INSERT_BOX_XY, -INSERT_BOX_XY, INSERT_BOX_Z[0]]
            self._box_hi = np.array(SLOT_POS) + [INSERT_BOX_XY, INSERT_BOX_XY, INSERT_BOX_Z[1]]
            self._down = np.array([0.0, 0.0, 1.0, 0.0])      # tool pointing down: R = diag(-1, 1, -1)
            self._down_inv = np.array([0.0, 0.0, -1.0, 0.0])
            # scratch for _apply_insert (MuJoCo's mju_* functions write into given arrays)
            self._buf3, self._buf3b = np.empty(3), np.empty(3)
            self._buf4a, self._buf4b, self._buf9 = np.empty(4), np.empty(4), np.empty(9)
            self.action_space = Box((6,), np.float32, -1.0, 1.0)
        # Cameras: one renderer, reused for every camera and step; none at all in state mode.
        self.cameras = cameras if cameras is not None else ("wrist", "side")
        self._renderer, self._cam_ids, self._gif_renderer = None, (), None
        if obs == "pixels":
            # (every name is a str here: _check_cameras; a None reaching mj_name2id crashes MuJoCo)
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras]
            if not self.cameras or min(ids) < 0:
                raise ValueError(f"cameras must be a non-empty subset of {self._camera_names()}, "
                                 f"got {cameras!r}")
            self._cam_ids = tuple(ids)
            self._renderer = mujoco.Renderer(m, self.image_size, self.image_size)
        self.observation_space = self._make_observation_space()

    def _build_model(self, task):
        """The compiled MJCF (a subclass with its own scene overrides this)."""
        return build_model(task)

    # -- spaces --------------------------------------------------------------------------------
    def _make_observation_space(self):
        vec = lambda n: Box((n,), np.float32, -np.inf, np.inf)  # noqa: E731
        space = {"tcp_pose": vec(7), "tcp_vel": vec(6)}
        if self.task == "flip":
            space.update(q=vec(N_ARM), dq=vec(N_ARM))
            if self.obs_mode == "state":
                space["object_pose"] = vec(9)
        else:
            space.update(tcp_force=vec(3), tcp_torque=vec(3))
            if self.obs_mode == "state":
                space["target_pose"] = vec(7)
        if self.obs_mode == "pixels":
            for c in self.cameras:
                space[c] = Box((self.image_size, self.image_size, 3), np.uint8, 0, 255)
        return space

    # -- frames --------------------------------------------------------------------------------
    def tcp_pose_world(self):
        """(pos (3,), R (3, 3)) of the tcp site in the world (base) frame, copies."""
        return self.data.site_xpos[self._site].copy(), self.data.site_xmat[self._site].reshape(3, 3).copy()

    def _in_tcp_frame(self, pos, R):
        """Pose of a world-frame (pos, R) seen from the current tcp frame: (pos (3,), quat (4,))."""
        p, Rt = self.tcp_pose_world()
        return Rt.T @ (pos - p), _quat(Rt.T @ R)

    # -- API -----------------------------------------------------------------------------------
    def reset(self, seed=None):
        """Start an episode: (obs, info). ``seed`` reseeds the env's generator; None continues it."""
        if self._closed:
            raise RuntimeError(self._closed_message())
        seed = _check_seed(seed, "reset")
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, 0)
        if self.task == "flip":
            self._reset_flip()
        else:
            self._reset_insert()
        mujoco.mj_forward(m, d)
        self._p0, self._R0 = self.tcp_pose_world()   # T_{b0}: the episode's first tcp frame
        if self.task == "insert":
            self._ft_bias = self._raw_ft()           # zero the F/T sensor, as on a real robot
        self._t = 0
        info = {"success": self._success()}
        if self.task == "flip":
            info["dropped"] = False
        return self._observe(), info

    def step(self, action):
        """Apply one action for 0.1 s: (obs, reward, terminated, truncated, info).

        reward is 1.0 on the step that succeeds, else 0.0. terminated: success, or (flip only)
        the object fell off the pan (info["dropped"]); both are true terminal states (a learner's
        mask is 0). truncated: max_steps reached without terminating (a time limit: bootstrap).
        A bad action raises before anything changes: TypeError unless it holds real numbers
        (float or int; bool, complex, str and object arrays are refused), ValueError for a shape
        other than ``action_space.shape`` or a NaN/inf. Finite actions outside [-1, 1] are clipped.
        The checks are driven by ``action_space``, so every task gets them.
        """
        a = self._checked_action(action)
        if self.task == "flip":
            self._apply_flip(a)
        else:
            self._apply_insert(a)
        self.controller.run(N_SUBSTEPS)
        mujoco.mj_forward(self.model, self.data)  # derived quantities for the state after the step
        self._t += 1
        if self.task == "flip":
            rel = self._flip_relative()           # once per step, shared by both checks
            success, dropped = self._success(rel), self._dropped(rel)
        else:
            success, dropped = self._success(), False
        truncated = self._t >= self.max_steps and not (success or dropped)   # time limit only
        info = {"success": success}
        if self.task == "flip":
            info["dropped"] = dropped
        return self._observe(), float(success), bool(success or dropped), bool(truncated), info

    def _checked_action(self, action):
        """The action as a float64 copy clipped to [-1, 1], or TypeError/ValueError (see step);
        RuntimeError before reset or after close."""
        if self._t is None:
            raise RuntimeError(self._closed_message() if self._closed else "call reset() before step()")
        a = action if isinstance(action, np.ndarray) else np.asarray(action)
        if a.dtype.kind not in "fiu":
            raise TypeError(f"{self.task} action must be real numbers (float or int), got dtype "
                            f"{a.dtype} ({type(action).__name__})")
        if a.shape != self.action_space.shape:
            raise ValueError(f"{self.task} action must have shape {self.action_space.shape}, "
                             f"got {a.shape}")
        a = a.astype(np.float64)   # a copy: the caller's array is never changed
        if not np.isfinite(a).all():
            raise ValueError(f"{self.task} action must be finite, got {a}")
        return a.clip(-1.0, 1.0)

    def render(self, width=320, height=240, camera="side"):
        """An RGB frame (height, width, 3) uint8 of the scene, for GIFs (not a policy input).
        width in 1..640, height in 1..480 (the MJCF's offscreen buffer), camera a camera name."""
        if self._closed:
            raise RuntimeError(self._closed_message())
        width = _check_int("render: width", width, 1, 640)
        height = _check_int("render: height", height, 1, 480)
        if not isinstance(camera, str) or mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"render: camera must be one of {self._camera_names()}, got {camera!r}")
        if self._gif_renderer is None or self._gif_renderer.width != width or self._gif_renderer.height != height:
            if self._gif_renderer is not None:
                self._gif_renderer.close()
            self._gif_renderer = mujoco.Renderer(self.model, height, width)
        self._gif_renderer.update_scene(self.data, camera=camera)
        return self._gif_renderer.render()

    def close(self):
        """Free the renderers. Afterwards reset, step and render raise RuntimeError (rather than
        return observations without their images); closing again does nothing."""
        for r in (self._renderer, self._gif_renderer):
            if r is not None:
                r.close()
        self._renderer = self._gif_renderer = None
        self._closed, self._t = True, None

    def _closed_message(self):
        return f"this {self.task} env is closed; make a new one with minihil.env.make({self.task!r}, ...)"

    def _camera_names(self):
        m = self.model
        return tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam))

    def expert_state(self):
        """Privileged ground truth for scripted experts only (policies never see it): a dict."""
        if self._closed:
            raise RuntimeError(self._closed_message())
        p, R = self.tcp_pose_world()
        if self.task == "flip":
            obj_p, obj_R = self._obj_world()
            rel_p, rel_q = self._in_tcp_frame(obj_p, obj_R)
            return {"object_pos": rel_p, "object_quat": rel_q,
                    "object_normal_cos": float(obj_R[:, 2] @ R[:, 2]),
                    "object_vel": self.data.qvel[self._obj_dof:self._obj_dof + 3].copy(),
                    "tcp_pos": p, "tcp_R": R, "tcp_pos_rel": self._R0.T @ (p - self._p0),
                    "t": self._t}
        bottom = self.data.site_xpos[self._slot_bottom].copy()
        R_slot = self.data.site_xmat[self._slot_bottom].reshape(3, 3)
        return {"slot_bottom_in_tcp": R.T @ (bottom - p), "slot_R_in_tcp": R.T @ R_slot,
                "slot_bottom": bottom, "tcp_pos": p, "tcp_R": R,
                "t": self._t}

    # -- observations ----------------------------------------------------------------------------
    def _observe(self):
        m, d = self.model, self.data
        p, R = self._tcp_pos, self._tcp_R        # views, read only
        # Ego-centric pose T_{b0}^{-1} T_{bt} (HIL-SERL appendix), written out for speed; it equals
        # se3.relative_transform(T_b0, T_bt) (tests/test_env.py checks).
        # Each entry is a fresh float32 array (the caller may keep it); assigning float64 into
        # it rounds exactly like .astype(np.float32).
        tcp_pose = np.empty(7, np.float32)
        tcp_pose[:3] = self._R0.T @ (p - self._p0)
        tcp_pose[3:] = _quat(self._R0.T @ R)
        # MuJoCo gives (angular, linear) in the site frame; we use (v, w) like the twists.
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._site, self._vel6, 1)
        tcp_vel = np.empty(6, np.float32)
        tcp_vel[:3], tcp_vel[3:] = self._vel6[3:], self._vel6[:3]
        obs = {"tcp_pose": tcp_pose, "tcp_vel": tcp_vel}
        if self.task == "flip":
            obs["q"] = d.qpos[:N_ARM].astype(np.float32)
            obs["dq"] = d.qvel[:N_ARM].astype(np.float32)
            if self.obs_mode == "state":
                # Position, then the object's x and z axes, all in the tcp frame: a continuous
                # rotation representation (a quaternion's sign jumps near the 180 deg of a flip).
                obj_p, obj_R = d.xpos[self._obj], d.xmat[self._obj].reshape(3, 3)   # views
                obj_R = R.T @ obj_R
                object_pose = np.empty(9, np.float32)
                object_pose[:3] = R.T @ (obj_p - p)
                object_pose[3:6], object_pose[6:] = obj_R[:, 0], obj_R[:, 2]
                obs["object_pose"] = object_pose
        else:
            f = self._ft[0]
            ft = (d.sensordata[f:f + 6] - self._ft_bias).astype(np.float32)   # force, torque
            obs["tcp_force"], obs["tcp_torque"] = ft[:3], ft[3:]
            if self.obs_mode == "state":
                b = self._slot_bottom
                target_pose = np.empty(7, np.float32)
                target_pose[:3] = R.T @ (d.site_xpos[b] - p)
                target_pose[3:] = _quat(R.T @ d.site_xmat[b].reshape(3, 3))
                obs["target_pose"] = target_pose
        for name, cam in zip(self.cameras if self._renderer else (), self._cam_ids):
            self._renderer.update_scene(d, camera=cam)
            obs[name] = self._renderer.render()
        return obs

    # -- flip ----------------------------------------------------------------------------------
    def _obj_world(self):
        return self.data.xpos[self._obj].copy(), self.data.xmat[self._obj].reshape(3, 3).copy()

    def _reset_flip(self):
        """Scripted reset: arm at home (no randomisation, as in the paper), the object lying on
        the pan at a random spot, then 0.3 s for both to settle."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        p, R = self.tcp_pose_world()
        spot = self._rng.uniform(-FLIP_SPOT, FLIP_SPOT, size=2)
        a = self._obj_qpos
        d.qpos[a:a + 3] = p + R @ np.array([spot[0], spot[1], PANCAKE_HALF_THICKNESS + 5e-4])
        d.qpos[a + 3:a + 7] = se3.mat_to_quat(R)
        d.qvel[:] = 0.0
        self.controller.set_impedance_target(p, se3.mat_to_quat(R))   # the weak spring's anchor
        self.controller.set_wrench(np.zeros(6))
        self.controller.run(3 * N_SUBSTEPS)

    def _apply_flip(self, a):
        """Action (F_x, F_z, tau_y) in the tcp frame, normalised -> world-frame feedforward wrench."""
        p, R = self._tcp_pos, self._tcp_R        # views, read only
        f_b = np.array([a[0] * FLIP_F_MAX, 0.0, a[1] * FLIP_F_MAX])   # N, tcp frame
        tau_b = np.array([0.0, a[2] * FLIP_TAU_MAX, 0.0])              # N m, tcp frame
        f = R @ f_b                                                     # N, world frame
        # Safety box: outside it, a force that would push the pan further out is dropped.
        out = p - self._p0
        f[(out > FLIP_BOX) & (f > 0) | (out < -FLIP_BOX) & (f < 0)] = 0.0
        # The action was validated in step(), so skip the setter's re-validation.
        self.controller.set_wrench_unchecked(np.concatenate([f, R @ tau_b]))

    def _flip_relative(self):
        """Object position in the tcp frame (3,), cos(normal angle), relative speed m/s."""
        d = self.data
        p, R = self._tcp_pos, self._tcp_R                                  # views, read only
        obj_p, obj_R = d.xpos[self._obj], d.xmat[self._obj].reshape(3, 3)  # views, read only
        vel = self._vel6_world   # (angular, linear), world frame
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._site, vel, 0)
        dv = d.qvel[self._obj_dof:self._obj_dof + 3] - vel[3:]            # m/s
        # sqrt(dv . dv) is np.linalg.norm(dv) (same rounding) without its overhead on 3 numbers
        return R.T @ (obj_p - p), float(obj_R[:, 2] @ R[:, 2]), math.sqrt(dv @ dv)

    def _dropped(self, rel=None):
        """rel: a _flip_relative() result for the current state, or None to compute it."""
        rel_p, _, _ = self._flip_relative() if rel is None else rel
        return bool(rel_p[2] < -FLIP_DROP_HEIGHT)

    # -- insert --------------------------------------------------------------------------------
    def _solve_ik(self, pos, R, iters=100):
        """Damped least-squares IK for the tcp from the home posture: joint angles (7,)."""
        m, d = self.model, self.data
        q = self.q_home.copy()
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            d.qpos[:N_ARM] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p, Rt = self.tcp_pose_world()
            e = np.concatenate([pos - p, se3.mat_to_rotvec(R @ Rt.T)])    # (6,)
            if np.linalg.norm(e) < 1e-7:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
            J = np.concatenate([jacp[:, :N_ARM], jacr[:, :N_ARM]])        # (6, 7)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
        return q

    def _reset_insert(self):
        """Scripted reset: the peg above the slot, offset uniformly by +-2 cm in x, y and +-3 deg
        in yaw (paper: 4 cm, 6 deg ranges), placed there by IK and held by the impedance law."""
        m, d = self.model, self.data
        dx, dy = self._rng.uniform(-INSERT_START_XY, INSERT_START_XY, size=2)
        yaw = self._rng.uniform(-INSERT_START_YAW, INSERT_START_YAW)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([-1.0, 1.0, -1.0])
        pos = np.array(SLOT_POS) + np.array([dx, dy, INSERT_START_HEIGHT])
        q = self._solve_ik(pos, R)
        d.qpos[:N_ARM] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        self._ref_pos, R_ref = self.tcp_pose_world()
        self._ref_quat = _quat(R_ref)
        self.controller.set_impedance_target(self._ref_pos, self._ref_quat)
        self.controller.set_wrench(np.zeros(6))
        self.controller.run(20)   # 20 ms so that the wrist sensor reads the held peg's weight

    def _apply_insert(self, a):
        """Action = body twist V_b = (v, w) in the current tcp frame, normalised. It moves the
        impedance reference for dt with the same rigid motion: in the base frame that motion is
        V_s = [Ad_T] V_b (HIL-SERL appendix; se3.adjoint), i.e. w_s = R w, v_s = R v + p x w_s.
        The reference point moves with that twist's velocity field, v_s + w_s x p_ref =
        R v + w_s x (p_ref - p), and the reference frame turns by w_s dt. That is
        exp([V_s] dt) T_ref exactly in rotation and to first order in position (under 0.2 mm per
        step at full speed); tests/test_env.py checks it against se3."""
        p, R = self._tcp_pos, self._tcp_R                           # views, read only
        v_b, w_b = a[:3] * INSERT_V_MAX, a[3:] * INSERT_W_MAX      # m/s, rad/s, tcp frame
        w_s, w_x_r = R @ w_b, self._buf3b                          # rad/s, base frame
        mujoco.mju_cross(w_x_r, w_s, self._ref_pos - p)
        ref_pos = self._ref_pos + (R @ v_b + w_x_r) * self.dt
        # exp(w_s dt) * q_ref == q_ref * exp(R_ref^T w_s dt); MuJoCo integrates the local form.
        R_ref = self._buf9
        mujoco.mju_quat2Mat(R_ref, self._ref_quat)
        ref_quat = self._ref_quat.copy()
        mujoco.mju_quatIntegrate(ref_quat, R_ref.reshape(3, 3).T @ w_s, self.dt)
        # Anti-windup: a reference pushed into a wall stops a leash's length from the tcp, so
        # the policy need not undo seconds of pushing (the controller's own limit bounds force).
        lin, ang = INSERT_REF_LEASH
        ref_pos = p + np.minimum(np.maximum(ref_pos - p, -lin), lin)
        q, q_inv, q_err, e = _quat(R), self._buf4a, self._buf4b, self._buf3
        mujoco.mju_negQuat(q_inv, q)
        mujoco.mju_mulQuat(q_err, ref_quat, q_inv)          # reference relative to the tcp, base axes
        mujoco.mju_quat2Vel(e, q_err, 1.0)                   # as a rotation vector, rad
        n = math.sqrt(e @ e)
        if n > ang:
            mujoco.mju_axisAngle2Quat(q_err, e / n, ang)
            mujoco.mju_mulQuat(ref_quat, q_err, q)
        # Safety box around the slot (position, and tilt/yaw from pointing straight down).
        self._ref_pos = np.minimum(np.maximum(ref_pos, self._box_lo), self._box_hi)
        mujoco.mju_mulQuat(q_err, ref_quat, self._down_inv)  # reference relative to "down"
        mujoco.mju_quat2Vel(e, q_err, 1.0)
        n = math.sqrt(e @ e)
        if n > INSERT_BOX_ROT:
            mujoco.mju_axisAngle2Quat(q_err, e / n, INSERT_BOX_ROT)
            mujoco.mju_mulQuat(ref_quat, q_err, self._down)
        if ref_quat[0] < 0:
            ref_quat *= -1.0
        self._ref_quat = ref_quat
        # ref_pos/ref_quat are finite (step() validated the action), so skip the setter's checks.
        self.controller.set_impedance_target_unchecked(self._ref_pos, self._ref_quat)

    def _raw_ft(self):
        """Wrist force (N) and torque (N m) in the tcp frame's axes, (6,)."""
        f, t = self._ft
        return np.concatenate([self.data.sensordata[f:f + 3], self.data.sensordata[t:t + 3]])

    def _insert_tip_in_slot(self):
        """Peg tip (the tcp) relative to the slot bottom centre, slot axes = world axes: (3,)."""
        return self.data.site_xpos[self._site] - self.data.site_xpos[self._slot_bottom]

    # -- success ---------------------------------------------------------------------------------
    def _success(self, rel=None):
        """Ground truth. flip: the object turned over (normals opposite within ~25 deg), inside
        the pan's walls, near its floor and at rest relative to it. insert: the peg tip within
        3 mm of the slot bottom and inside the slot opening. rel: flip only, a _flip_relative()
        result for the current state (None: compute it)."""
        if self.task == "flip":
            rel, cos, speed = self._flip_relative() if rel is None else rel
            return bool(cos < FLIP_FLIPPED_COS and abs(rel[0]) < PAN_HALF and abs(rel[1]) < PAN_HALF
                        and -0.005 < rel[2] < 0.03 and speed < FLIP_REST_SPEED)
        e = self._insert_tip_in_slot()
        return bool(e[2] < INSERT_SEAT_TOL and abs(e[0]) < PEG_HALF[0] + SLOT_CLEARANCE
                    and abs(e[1]) < PEG_HALF[1] + SLOT_CLEARANCE)
