"""Two arms and the ``handover`` task (HIL-SERL appendix task "Object Handover", Section 3.3's
two-gripper action set): the right arm picks a bar from a basket on the right, hands it to the
left arm in the air, and the left arm places it in a basket on the left.

    env = minihil.env.make("handover", obs="state" | "pixels")
    obs, reward, terminated, truncated, info = env.step(action)     # action (14,) in [-1, 1]

The scene: two copies of the arm of ``minihil/env.py``, each with ``pick_insert``'s parallel
gripper (``minihil/pick_insert.py``: position-controlled fingers with a bounded force), on
mounts 0.6 m apart (left at y = +0.3, right at y = -0.3, both facing +x; "left" and "right" as
seen by the robot). Every MJCF name of an arm carries its prefix (``left_tcp``,
``right_finger_l``, ...). Each arm has its own 1 kHz impedance controller (reference limiting,
as ``insert``); ``controller.ControllerGroup`` runs both laws in one C loop (one ``mj_step1``,
both laws, one ``mj_step2`` per tick).

Action (14,): ``[left twist (6), right twist (6), left gripper, right gripper]``. Each twist is
a body twist (v, w) in that arm's current tcp frame, scaled and integrated into its impedance
reference as ``insert``'s (``Env._apply_insert``: a leash and a safety box per arm), but at twice
insert's linear speed: 0.2 m/s and 0.3 rad/s at action 1 (``TWIST_SCALE``; see there why). Each gripper entry: <= -0.5 opens, >= 0.5 closes, between leaves it
(``minihil.dqn``'s -1 / 0 / +1). The grasp critic's one discrete action of 9 is the product:
``index = 3 * left + right`` with per-gripper 0 open, 1 stay, 2 close (``dqn.index_to_commands(k,
2)`` gives the two entries, first gripper = left most significant); ``action(...)`` builds the
env's action from two twists and that index. ``info["gripper_changed"]`` is True when this step
changed either gripper's state; ``info["gripper_command"]`` the executed index 0..8.

Observations, per arm (``<arm>`` = left or right), each in THAT arm's own frames (ego-centric,
HIL-SERL Section 3.3; appendix table: tcp_pose, tcp_vel, gripper_pos):

    <arm>_tcp_pose     (7,) tcp pose relative to that arm's first tcp pose of the episode
    <arm>_tcp_vel      (6,) tcp twist (v, w) in that arm's current tcp frame
    <arm>_gripper_pos  (1,) opening, 0 closed .. 1 fully open
    state mode:  <arm>_object_pose (9,) the bar in that arm's tcp frame: its centre (m), then its
                                   long (y) and its z axis (continuous, unlike a quaternion,
                                   whose sign flips where w crosses 0: it does at the start)
                 left_basket_pos   (3,) the left basket's centre in the left tcp frame, m
    pixel mode:  left_wrist, right_wrist (each arm's wrist camera), side (fixed)

The task: a 24 x 140 x 24 mm bar lies across the right basket (along y), at a small random
offset (+-1 cm in x, y and +-5 deg in yaw; the paper: "Randomization range: None", human
reset). Right grips the bar's -y end from above, lifts it to the handover point between the
arms, left grips the +y end, right lets go, left lowers it into the left basket and lets go.
Success: the bar lies flat inside the left basket (centre within its walls, resting on its
floor, long axis within 10 deg of horizontal) AND both grippers open and off it. Dropped bars
stay in play (re-grasping is possible: the robustness probe forces both grippers open).
200 steps (paper), gamma 0.97 (paper).
"""
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from minihil import dqn
from minihil import env as E
from minihil import pick_insert as P
from minihil.controller import Controller, ControllerGroup, ControllerParams

ARMS = ("left", "right")            # action, observation and grasp-index order (left first)
N_GRIPPERS = 2
MAX_STEPS = E.TASK_MAX_STEPS["handover"]   # paper: "Max episode length 200 environment steps"
MOUNT_Y = {"left": 0.3, "right": -0.3}     # arm bases (x = 0), m
BAR_HALF = (0.012, 0.07, 0.012)     # m: 24 mm (x), 140 mm long (y), 24 mm tall
GRIP_OFFSET = 0.045                 # m: each arm grips this far from the bar's centre along it
BASKET = {"left": (0.5, 0.22), "right": (0.5, -0.22)}   # basket centres (x, y) on the floor, m
BASKET_INNER = (0.065, 0.11)        # inner half sizes (x, y), m: room for open fingers across x
BASKET_WALL = (0.005, 0.015)        # wall half thickness and half height, m
HANDOVER_POS = (0.5, 0.0, 0.14)     # where the expert hands over: bar centre, m
START_TCP = {"left": (0.5, 0.10, 0.16), "right": (0.5, -0.22 - GRIP_OFFSET, 0.10)}   # m
START_XY, START_YAW = 0.01, np.deg2rad(5.0)   # bar start randomisation (+-)
# The action's twist over insert's (0.1 m/s, 0.3 rad/s at action 1), per (v, w) entry. insert's
# 1 cm per step is for millimetre work; here the hands travel some 70 cm between them, which at
# 1 cm per step took the expert ~107 of the 200 steps, so that the success reward reached the
# first steps discounted by 0.97^107 = 0.04 (paper's gamma), below the critics' errors (measured:
# seed 0 evaluated 0.00 with its deterministic policy stuck before the first grasp, README).
# At 2 cm per step the expert takes about 60 steps.
TWIST_SCALE = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])
V_MAX = E.INSERT_V_MAX * TWIST_SCALE[0]        # m/s at action 1
# ... which the arm can follow only with a longer reference limit than the controller's default
# 1 cm (free motion settles near kp * delta / kd: measured 0.11 m/s with 1 cm, whatever the
# action asked for); 2 cm doubles that, and the push in contact to at most 20 N.
DELTA_POS = 0.02                                # m, ControllerParams.delta_pos of both arms
FLAT_SIN = math.sin(np.deg2rad(10.0))          # success: long axis within 10 deg of horizontal
# Safety boxes of each arm's tcp reference (x, y, z), m; they overlap around the handover point.
BOX = {"left": ((0.40, -0.07, 0.004), (0.60, 0.35, 0.26)),
       "right": ((0.40, -0.35, 0.004), (0.60, 0.07, 0.26))}


def _yaw90_down():
    """Quaternion of the tool pointing down with its x axis along world -y (its pinch axis, the
    tool y, along world -x: across a bar that lies along y)."""
    q = np.empty(4)
    mujoco.mju_mulQuat(q, np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]),
                       np.array([0.0, 0.0, 1.0, 0.0]))
    return q if q[0] >= 0 else -q


# ============================================ the scene =========================================

def _prefixed(element, prefix):
    """Prefix every name in an MJCF subtree (in place)."""
    for el in element.iter():
        if "name" in el.attrib:
            el.set("name", prefix + el.get("name"))
    return element


def scene_xml():
    """The bar (free body), the two baskets and the side camera: MJCF string."""
    bx, by, bz = BAR_HALF
    ix, iy = BASKET_INNER
    t, h = BASKET_WALL
    baskets = ""
    for side, (x, y) in BASKET.items():
        wall = f'type="box" rgba="{"0.2 0.45 0.7" if side == "left" else "0.6 0.4 0.2"} 1"'
        baskets += f"""
          <body name="{side}_basket" pos="{x} {y} 0">
            <geom name="{side}_basket_px" {wall} size="{t} {iy + 2 * t} {h}" pos="{ix + t} 0 {h}"/>
            <geom name="{side}_basket_nx" {wall} size="{t} {iy + 2 * t} {h}" pos="{-ix - t} 0 {h}"/>
            <geom name="{side}_basket_py" {wall} size="{ix} {t} {h}" pos="0 {iy + t} {h}"/>
            <geom name="{side}_basket_ny" {wall} size="{ix} {t} {h}" pos="0 {-iy - t} {h}"/>
            <site name="{side}_basket" pos="0 0 0" size="0.004" group="3"/>
          </body>"""
    x, y = BASKET["right"]
    return f"""
          <body name="bar" pos="{x} {y} {bz}">
            <freejoint name="bar"/>
            <geom name="bar" type="box" size="{bx} {by} {bz}" mass="0.05" rgba="0.9 0.55 0.1 1"
                  condim="4" friction="1.0 0.02 0.0002"/>
          </body>{baskets}
          <camera name="side" pos="1.2 0 0.45" xyaxes="0 1 0 -0.427 0 0.905" fovy="55"/>
        """


def handover_xml():
    """The full MJCF: the one-arm model of ``env.arm_xml`` with pick_insert's hand, its arm chain
    copied twice under prefixed mounts, this task's scene, and per arm 7 motors then (after both
    arms) the finger servos and the finger coupling."""
    one = {"tool": P.tool_xml(), "scene": scene_xml(), "actuators": "", "qpos": "", "extra": ""}
    root = ET.fromstring(E.arm_xml("pick_insert", parts=one))
    root.set("model", "minihil_handover")
    world = root.find("worldbody")
    chain, base = world.find("body[@name='link1']"), world.find("geom[@name='base']")
    at = list(world).index(base)
    world.remove(chain)
    world.remove(base)
    for k, side in enumerate(ARMS):   # arms first: their joints are qpos/dof 0..8 and 9..17
        mount = ET.Element("body", name=f"{side}_mount", pos=f"0 {MOUNT_Y[side]} 0")
        mount.append(_prefixed(ET.fromstring(ET.tostring(base)), f"{side}_"))
        mount.append(_prefixed(ET.fromstring(ET.tostring(chain)), f"{side}_"))
        world.insert(at + k, mount)
    for tag in ("actuator", "sensor", "keyframe", "equality"):
        for el in root.findall(tag):
            root.remove(el)
    act = ET.SubElement(root, "actuator")
    for side in ARMS:
        for i in range(1, 8):
            ET.SubElement(act, "motor", name=f"{side}_m{i}", joint=f"{side}_j{i}")
    for side in ARMS:
        for f in ("l", "r"):
            ET.SubElement(act, "position", name=f"{side}_grip_{f}", joint=f"{side}_finger_{f}",
                          kp=str(P.GRIP_KP), ctrlrange=f"0 {P.FINGER_TRAVEL}",
                          forcerange=f"{-P.GRIP_FORCE} {P.GRIP_FORCE}")
    eq = ET.SubElement(root, "equality")
    for side in ARMS:   # a parallel gripper's linkage: both fingers move together
        ET.SubElement(eq, "joint", joint1=f"{side}_finger_l", joint2=f"{side}_finger_r", solref="0.002 1")
    return ET.tostring(root, encoding="unicode")


def build_model():
    """The compiled two-arm model (nq = 2 x (7 + 2) + 7), with pick_insert's hard friction."""
    m = mujoco.MjModel.from_xml_string(handover_xml())
    m.opt.impratio = P.IMPRATIO
    return m


def action(twist_left, twist_right, grasp_index):
    """The env's (14,) float32 action from two normalised twists (6,) and the grasp critic's joint
    index in 0..8 (``index = 3 * left + right``; per gripper 0 open, 1 stay, 2 close).
    ValueError naming the argument for a wrong shape, a NaN or an index outside 0..8."""
    parts = []
    for name, tw in (("twist_left", twist_left), ("twist_right", twist_right)):
        tw = np.asarray(tw, np.float64)
        if tw.shape != (6,) or not np.all(np.isfinite(tw)):
            raise ValueError(f"handover.action: {name} must be 6 finite numbers, got {tw!r}")
        parts.append(tw)
    if isinstance(grasp_index, (bool, np.bool_)) or not isinstance(grasp_index, (int, np.integer)):
        raise ValueError(f"handover.action: grasp_index must be an int in 0..8, got {grasp_index!r}")
    if not 0 <= grasp_index < dqn.n_actions(N_GRIPPERS):
        raise ValueError(f"handover.action: grasp_index must be in 0..8 (3 * left + right), got {grasp_index}")
    parts.append(dqn.index_to_commands(int(grasp_index), N_GRIPPERS))
    return np.concatenate(parts).astype(np.float32)


# ============================================ the env ===========================================

class _Arm:
    """One arm's handles and its impedance reference. ``apply_twist`` IS ``Env._apply_insert``
    (the same body-twist law, leash and safety box), run on this arm's attributes."""

    apply_twist = E.Env._apply_insert
    dt = E.Env.dt

    def __init__(self, model, data, side, first_dof, first_actuator, backend):
        m = model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, f"{side}_{n}")  # noqa: E731
        self.side = side
        self.site = name(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.first_dof = first_dof
        self._tcp_pos = data.site_xpos[self.site]                  # views (world frame)
        self._tcp_R = data.site_xmat[self.site].reshape(3, 3)
        self.controller = Controller(m, data, f"{side}_tcp", E.N_ARM, ControllerParams(),
                                     backend=backend, first_dof=first_dof, first_actuator=first_actuator)
        self.fingers_qpos = [m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{f}")] for f in ("l", "r")]
        self.grip_ctrl = [name(mujoco.mjtObj.mjOBJ_ACTUATOR, f"grip_{f}") for f in ("l", "r")]
        self.pads = {name(mujoco.mjtObj.mjOBJ_GEOM, f"pad_{f}") for f in ("l", "r")}
        lo, hi = BOX[side]
        self._box_lo, self._box_hi = np.array(lo), np.array(hi)
        self._down = _yaw90_down()
        self._down_inv = self._down * np.array([1.0, -1.0, -1.0, -1.0])
        self._buf3, self._buf3b = np.empty(3), np.empty(3)
        self._buf4a, self._buf4b, self._buf9 = np.empty(4), np.empty(4), np.empty(9)
        self._ref_pos, self._ref_quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
        self.p0, self.R0 = np.zeros(3), np.eye(3)                   # the episode's first tcp frame
        self.vel6 = np.zeros(6)
        self.closed, self.changed = False, False


class HandoverEnv(E.Env):
    """Two arms, two grippers, one bar (see the module docstring). Built by
    ``minihil.env.make("handover", ...)``; the API, checks and errors are ``Env``'s."""

    n_grippers = N_GRIPPERS

    def __init__(self, obs="state", image_size=64, cameras=None, backend="c", max_steps=MAX_STEPS, seed=None):
        if not isinstance(obs, str) or obs not in ("state", "pixels"):
            raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
        image_size = E._check_int("image_size (pixels)", image_size, 8, 480)
        max_steps = E._check_int("max_steps", max_steps, 1, 10**9)
        cameras = E._check_cameras(cameras)
        seed = E._check_seed(seed, "make")
        if not isinstance(backend, str) or backend not in ("c", "numpy"):
            raise ValueError(f"backend must be 'c' or 'numpy', got {backend!r}")
        self.task, self.obs_mode, self.max_steps, self.image_size = "handover", obs, max_steps, image_size
        self._closed, self._t = False, None
        self.model = m = build_model()
        self.data = mujoco.MjData(m)
        self._rng = np.random.default_rng(seed)
        n_arm_and_hand = E.N_ARM + 2                 # 7 arm joints, then the 2 fingers
        self.arms = [_Arm(m, self.data, side, k * n_arm_and_hand, k * E.N_ARM, backend)
                     for k, side in enumerate(ARMS)]
        self.left, self.right = self.arms
        self.controllers = ControllerGroup([a.controller for a in self.arms])   # one C loop, both arms
        self._bar = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")
        self._bar_qpos = m.jnt_qposadr[m.body_jntadr[self._bar]]
        self._bar_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "bar")
        self._basket = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "left_basket")
        self._command = 4                            # the index of (stay, stay)
        self.action_space = E.Box((6 * len(ARMS) + N_GRIPPERS,), np.float32, -1.0, 1.0)
        self.cameras = cameras if cameras is not None else ("left_wrist", "right_wrist", "side")
        self._renderer, self._cam_ids, self._gif_renderer = None, (), None
        if obs == "pixels":
            ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras]
            if not self.cameras or min(ids) < 0:
                raise ValueError(f"cameras must be a non-empty subset of {self._camera_names()}, got {cameras!r}")
            self._cam_ids = tuple(ids)
            self._renderer = mujoco.Renderer(m, image_size, image_size)
        self.observation_space = self._make_observation_space()

    def _make_observation_space(self):
        vec = lambda n: E.Box((n,), np.float32, -np.inf, np.inf)  # noqa: E731
        space = {}
        for side in ARMS:
            space.update({f"{side}_tcp_pose": vec(7), f"{side}_tcp_vel": vec(6),
                          f"{side}_gripper_pos": E.Box((1,), np.float32, 0.0, 1.0)})
            if self.obs_mode == "state":
                space[f"{side}_object_pose"] = vec(9)
        if self.obs_mode == "state":
            space["left_basket_pos"] = vec(3)
        else:
            for c in self.cameras:
                space[c] = E.Box((self.image_size, self.image_size, 3), np.uint8, 0, 255)
        return space

    # -- grippers ------------------------------------------------------------------------------
    def set_gripper(self, side, closed):
        """Command one arm's fingers ("left" or "right"): closed (squeezing with at most
        GRIP_FORCE per finger) or open."""
        arm = self.arms[ARMS.index(side)]
        arm.closed = bool(closed)
        for c in arm.grip_ctrl:
            self.data.ctrl[c] = 0.0 if arm.closed else P.FINGER_TRAVEL

    def gripper_opening(self, side):
        """Distance between one arm's pads, m (0 .. 2 * FINGER_TRAVEL)."""
        arm = self.arms[ARMS.index(side)]
        return float(sum(self.data.qpos[a] for a in arm.fingers_qpos))

    def pads_on_bar(self, side):
        """How many of one arm's pads touch the bar now (2: pinched)."""
        pads, d, n = self.arms[ARMS.index(side)].pads, self.data, set()
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom1, d.contact[i].geom2
            if self._bar_geom in (g1, g2):
                other = g2 if g1 == self._bar_geom else g1
                if other in pads:
                    n.add(other)
        return len(n)

    # -- reset, step ---------------------------------------------------------------------------
    def _solve_ik(self, arm, pos, R, iters=100):
        """Damped least-squares IK of one arm's tcp from the home posture: joint angles (7,)."""
        m, d, a = self.model, self.data, arm.first_dof
        q = E.HOME_Q["insert"].copy()
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(iters):
            d.qpos[a:a + E.N_ARM] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            p, Rt = d.site_xpos[arm.site], d.site_xmat[arm.site].reshape(3, 3)
            e = np.concatenate([pos - p, E.se3.mat_to_rotvec(R @ Rt.T)])    # (6,)
            if np.linalg.norm(e) < 1e-7:
                break
            mujoco.mj_jacSite(m, d, jacp, jacr, arm.site)
            J = np.concatenate([jacp[:, a:a + E.N_ARM], jacr[:, a:a + E.N_ARM]])   # (6, 7)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
        return q

    def reset(self, seed=None):
        """Both arms at their start poses (fixed), grippers open, the bar in the right basket at
        a small random offset; then 50 ms for everything to settle. (obs, info)."""
        if self._closed:
            raise RuntimeError(self._closed_message())
        seed = E._check_seed(seed, "reset")
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        down = np.empty(9)
        mujoco.mju_quat2Mat(down, _yaw90_down())
        for arm in self.arms:
            q = self._solve_ik(arm, np.array(START_TCP[arm.side]), down.reshape(3, 3))
            d.qpos[arm.first_dof:arm.first_dof + E.N_ARM] = q
            for f in arm.fingers_qpos:
                d.qpos[f] = P.FINGER_TRAVEL
            self.set_gripper(arm.side, False)
            arm.controller.set_params(ControllerParams(q_null=q, delta_pos=DELTA_POS))
        dx, dy = self._rng.uniform(-START_XY, START_XY, size=2)
        yaw = self._rng.uniform(-START_YAW, START_YAW)
        b, (x, y) = self._bar_qpos, BASKET["right"]
        d.qpos[b:b + 3] = [x + dx, y + dy, BAR_HALF[2] + 1e-4]
        d.qpos[b + 3:b + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        for arm in self.arms:
            arm._ref_pos = arm._tcp_pos.copy()
            arm._ref_quat = E._quat(arm._tcp_R)
            arm.controller.set_impedance_target(arm._ref_pos, arm._ref_quat)
            arm.controller.set_wrench(np.zeros(6))
            arm.changed = False
        self._command = 4
        self.controllers.run(50)
        mujoco.mj_forward(m, d)
        for arm in self.arms:   # T_{b0} of each arm: its own first tcp frame
            arm.p0, arm.R0 = arm._tcp_pos.copy(), arm._tcp_R.copy()
        self._t = 0
        return self._observe(), {"success": self._success(), "gripper_changed": False,
                                 "gripper_command": self._command}

    def step(self, action):
        """Apply (left twist, right twist, left gripper, right gripper) for 0.1 s: (obs, reward,
        terminated, truncated, info). Checks and errors as ``Env.step`` (shape (14,), real,
        finite; clipped to [-1, 1]). reward 1.0 on the step that succeeds (terminates)."""
        a = self._checked_action(action)
        per = [0 if g <= -dqn.COMMAND_THRESHOLD else (2 if g >= dqn.COMMAND_THRESHOLD else 1) for g in a[12:]]
        for k, arm in enumerate(self.arms):
            arm.apply_twist(a[6 * k:6 * k + 6] * TWIST_SCALE)
            was = arm.closed
            if per[k] != 1:
                self.set_gripper(arm.side, per[k] == 2)
            arm.changed = arm.closed != was      # a "close" on a closed gripper changes nothing
        self._command = 3 * per[0] + per[1]       # dqn.gripper_actions_to_index(per), left first
        self.controllers.run(E.N_SUBSTEPS)
        # The observations need the final state's poses and velocities only: positions, then
        # velocities (no collision, no constraint solve: mj_forward would redo the whole last
        # tick's physics, 1 % of a step). d.contact stays as the last tick's mj_step1 found it,
        # 1 ms earlier (pads_on_bar: the success test's and the expert's contacts).
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        self._t += 1
        success = self._success()
        truncated = self._t >= self.max_steps and not success
        info = {"success": success, "gripper_changed": any(arm.changed for arm in self.arms),
                "gripper_command": self._command}
        return self._observe(), float(success), bool(success), bool(truncated), info

    # -- observations, success -------------------------------------------------------------------
    def _observe(self):
        m, d = self.model, self.data
        obs = {}
        bar_p, bar_R = d.xpos[self._bar], d.xmat[self._bar].reshape(3, 3)
        for arm in self.arms:
            p, R, s = arm._tcp_pos, arm._tcp_R, arm.side
            pose = np.empty(7, np.float32)               # T_{b0}^-1 T_{bt}, this arm's own frames
            pose[:3] = arm.R0.T @ (p - arm.p0)
            pose[3:] = E._quat(arm.R0.T @ R)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, arm.site, arm.vel6, 1)
            vel = np.empty(6, np.float32)
            vel[:3], vel[3:] = arm.vel6[3:], arm.vel6[:3]
            obs[f"{s}_tcp_pose"], obs[f"{s}_tcp_vel"] = pose, vel
            obs[f"{s}_gripper_pos"] = np.array([self.gripper_opening(s) / (2 * P.FINGER_TRAVEL)], np.float32)
            if self.obs_mode == "state":
                rel, bar_in_tcp = np.empty(9, np.float32), R.T @ bar_R
                rel[:3] = R.T @ (bar_p - p)
                rel[3:6], rel[6:] = bar_in_tcp[:, 1], bar_in_tcp[:, 2]
                obs[f"{s}_object_pose"] = rel
        if self.obs_mode == "state":
            obs["left_basket_pos"] = (self.left._tcp_R.T @ (d.site_xpos[self._basket] - self.left._tcp_pos)).astype(np.float32)
        for name, cam in zip(self.cameras if self._renderer else (), self._cam_ids):
            self._renderer.update_scene(d, camera=cam)
            obs[name] = self._renderer.render()
        return obs

    def bar_in_basket(self):
        """The bar's centre relative to the left basket's centre (floor level), world axes: (3,) m."""
        return self.data.xpos[self._bar] - self.data.site_xpos[self._basket]

    def _success(self, rel=None):
        """The bar lies flat in the left basket (centre inside the walls, on the floor, long axis
        within 10 deg of horizontal) AND both grippers are open and off it."""
        e = self.bar_in_basket()
        long_axis = self.data.xmat[self._bar].reshape(3, 3)[:, 1]
        placed = (abs(e[0]) < BASKET_INNER[0] and abs(e[1]) < BASKET_INNER[1]
                  and e[2] < BAR_HALF[2] + 0.004 and abs(long_axis[2]) < FLAT_SIN)
        if not placed:            # (the contact scan below is the costly part: only when placed)
            return False
        return all(not arm.closed and self.gripper_opening(arm.side) > 2 * BAR_HALF[0] + 0.004
                   and self.pads_on_bar(arm.side) == 0 for arm in self.arms)

    def expert_state(self):
        """Privileged state for the scripted expert only: per arm its tcp pose (world), gripper,
        pads on the bar; the bar's pose; the basket."""
        if self._closed:
            raise RuntimeError(self._closed_message())
        d = self.data
        s = {"bar_pos": d.xpos[self._bar].copy(), "bar_R": d.xmat[self._bar].reshape(3, 3).copy(),
             "basket": d.site_xpos[self._basket].copy(), "bar_in_basket": self.bar_in_basket(), "t": self._t}
        for arm in self.arms:
            s[arm.side] = {"tcp_pos": arm._tcp_pos.copy(), "tcp_R": arm._tcp_R.copy(), "closed": arm.closed,
                           "opening": self.gripper_opening(arm.side), "pads": self.pads_on_bar(arm.side),
                           "tcp_pos_rel": arm.R0.T @ (arm._tcp_pos - arm.p0)}
        return s
