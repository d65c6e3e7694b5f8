"""The gripper and the ``pick_insert`` task (HIL-SERL Section 3.3 "Gripper Control" and the
appendix task "USB Connector Grasp-Insertion"): a two-finger gripper on the arm of
``minihil/env.py``, a free part on the table, and a slot.

    env = minihil.env.make("pick_insert", obs="state" | "pixels")
    obs, reward, terminated, truncated, info = env.step(action)     # action (7,) in [-1, 1]

The gripper: two fingers on slide joints across the tool's y axis, each driven by a MuJoCo
position actuator (a stiff spring to the commanded opening) whose force is bounded
(``GRIP_FORCE`` per finger), so a closed gripper squeezes the part with a bounded force and
holds it by friction. Its state is binary, as on the paper's robot: open or closed.

Action: a body twist (v, w) in the tcp frame (6 entries, as ``insert``: through the impedance
controller with reference limiting and a safety box), then one gripper entry: <= -0.5 opens,
>= 0.5 closes, anything between leaves the gripper as it is (``minihil.dqn``'s -1 / 0 / +1).
``info["gripper_changed"]`` says whether this step's command changed the gripper's state (the
grasp critic's penalty is paid only then); ``info["gripper_command"]`` is the index 0/1/2
(open/stay/close) the env executed.

Observations (insert's, plus): ``gripper_pos`` (1,) the opening, 0 closed .. 1 fully open;
state mode: ``part_pose`` (7,) the part's centre and orientation in the tcp frame (m,
quaternion w-x-y-z, w >= 0) and ``target_pose`` (7,) the slot bottom in the tcp frame (as
insert's); pixel mode: ``wrist`` and ``side`` cameras (and ``slot``, a close view of the slot's
mouth from the side, which only the reward classifier sees).

The task: a 30 x 16 x 40 mm part stands on the table at a random pose (+-2 cm in x and y,
+-10 deg in yaw: the paper's table), 10 cm from a slot 15 mm deep with 1.5 mm clearance per
side and a 2 mm 45-deg lead-in chamfer round its top edge (``SLOT_CHAMFER``). Grasp, carry, insert, release. Success: the part's bottom within 3 mm of the slot bottom,
inside the opening, AND the gripper open (and off the part). A poor grasp is a real failure
mode here, and it is recoverable: the fingertips (the tcp) cannot go below the slot block's top,
so a part gripped with less than 15 mm of it below the fingertips stops short of the bottom (the
expert's low grasp leaves 6 mm: 9 mm short). Released there, the part slides home by its own
weight; dropped elsewhere, it is regrasped. 120 steps (paper), gamma 0.98.
"""
import mujoco
import numpy as np

from minihil import env as E

PICK_MAX_STEPS = E.TASK_MAX_STEPS["pick_insert"]   # paper: "Max episode length 120 environment steps"
PART_HALF = (0.015, 0.008, 0.02)     # m: 30 mm long (x), 16 mm wide (y, gripped), 40 mm tall
PART_POS = (0.5, -0.05)              # nominal part centre on the table (x, y), m
SLOT_XY = (0.5, 0.05)                # slot centre, m (10 cm from the part)
SLOT_TOP = 0.03                      # height of the slot block's top face, m
SLOT_DEPTH = 0.015                   # m
SLOT_CLEARANCE = 0.0015              # m per side
# The lead-in chamfer, as on a real USB receptacle. Why: the clearance (1.5 mm per side) is 0.15
# of one full-scale action step (1 cm at 10 Hz), and the trained seed-0 policy's mean action
# brought the part to the hole 2.2-2.8 mm off its axis and stalled there, its bottom on the wall's
# top edge (7 of 20 evaluation failures, all this way). A 2 mm chamfer funnels a part up to 3.5 mm
# off into the 1.5 mm clearance while it is pressed down; the clearance itself is unchanged.
# Measured (2026-12-16 07:00 UTC, the seed-0 policy trained without it, 40 unseen seeds):
# success 0.65 without the chamfer, 0.975 with it, 0.85 with it but the part's friction (1.0).
SLOT_CHAMFER = 0.002                 # m: 45-deg lead-in at the hole's top edge (0: plain walls)
# The slot block's friction, used for every contact with it (priority 1; MuJoCo would otherwise
# take the larger, the part's 1.0): a 45-deg chamfer cannot slide a part in at friction >= 1.
SLOT_FRICTION = 0.5
PART_START_XY = 0.02                 # +-2 cm (paper: "2 cm in x and y")
PART_START_YAW = np.deg2rad(10.0)    # +-10 deg (paper: "10 deg in rz")
START_HEIGHT = 0.07                  # tcp (fingertips) above the table at the start, m
FINGER_HALF = (0.01, 0.004, 0.015)   # m: finger pad size (x, thickness y, length z)
FINGER_TRAVEL = 0.03                 # m per finger: the opening goes 0 .. 60 mm
GRIP_FORCE = 10.0                    # N per finger at most (the actuator's force range)
GRIP_KP = 3000.0                     # N/m of the fingers' position servo (saturates at GRIP_FORCE)
IMPRATIO = 100.0                     # friction-to-normal impedance ratio (see build_model)
SEAT_TOL = 0.003                     # success: part bottom within 3 mm of the slot bottom
# Safety box of the tcp reference: over the table between the part's range and the slot.
BOX_LO = (0.45, -0.09, 0.004)
BOX_HI = (0.55, 0.09, 0.12)


def tool_xml():
    """The hand: ft sensor site, palm, two fingers on slide joints, the tcp between the fingertips,
    and the wrist camera. Finger joints: 0 = closed (pads touching), FINGER_TRAVEL = open."""
    fx, fy, fz = FINGER_HALF
    pad = (f'type="box" size="{fx} {fy} {fz}" mass="0.02" rgba="0.25 0.25 0.28 1" condim="4" '
           f'friction="1.0 0.02 0.0002" solref="0.002 1"')
    z = 0.07 - fz   # pad centres: fingertips at z = 0.07 below the flange
    return f"""
          <site name="ft_site" pos="0 0 0" size="0.005" group="3"/>
          <geom name="palm" type="box" size="0.03 0.04 0.015" pos="0 0 0.02" rgba="0.2 0.2 0.2 1"
                contype="0" conaffinity="0" mass="0.4"/>
          <body name="finger_l" pos="0 0 0">
            <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" damping="20" armature="0.05"/>
            <geom name="pad_l" {pad} pos="0 {fy} {z}"/>
          </body>
          <body name="finger_r" pos="0 0 0">
            <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" damping="20" armature="0.05"/>
            <geom name="pad_r" {pad} pos="0 {-fy} {z}"/>
          </body>
          <site name="tcp" pos="0 0 0.07" size="0.004" group="3"/>
          <camera name="wrist" pos="0.1 0 0.0" xyaxes="0 -1 0 -0.5 0 -0.866" fovy="60"/>
        """


def scene_xml():
    """The part (a free body) and the slot block with its hole; the side camera, and the slot
    camera for the reward classifier (15 cm from the slot on +y, level with its top: a part seated
    stands 25 mm above the block, one let go on it 40 mm, about 1.5 mm a pixel at 64x64; the policy
    does not see it).

    Each of the four walls is a lower box (full thickness, up to SLOT_CHAMFER below the top), an
    upper box set back by SLOT_CHAMFER, and a box turned 45 deg whose face is the lead-in chamfer
    between them (SLOT_CHAMFER = 0 leaves plain walls)."""
    px, py, pz = PART_HALF
    sx, sy = SLOT_XY
    gx, gy = px + SLOT_CLEARANCE, py + SLOT_CLEARANCE   # half gaps of the hole
    wt, d, c = 0.012, SLOT_DEPTH, SLOT_CHAMFER
    block = f'type="box" rgba="0.15 0.3 0.6 1" friction="{SLOT_FRICTION} 0.005 0.0001" priority="1"'
    base_h = (SLOT_TOP - d) / 2
    walls = []
    for axis, g, other in (("x", gx, gy), ("y", gy, gx)):
        for sign, name in ((1, "p"), (-1, "n")):
            # the wall's extent along the other axis: the x walls span the whole block, the y walls
            # fit between the x walls (their upper part reaches into the x walls' set-back)
            span = other + wt if axis == "x" else other
            span_up = other + wt if axis == "x" else other + c
            def geom(part, half_n, half_span, n_centre, z_centre, half_z, quat=""):
                size = (half_n, half_span, half_z) if axis == "x" else (half_span, half_n, half_z)
                pos = (sign * n_centre, 0, z_centre) if axis == "x" else (0, sign * n_centre, z_centre)
                q = f' quat="{quat}"' if quat else ""
                walls.append(f'<geom name="slot_{name}{axis}{part}" {block} size="{size[0]} {size[1]} {size[2]}" '
                             f'pos="{pos[0]} {pos[1]} {pos[2]}"{q}/>')
            if c <= 0:
                geom("", wt / 2, span, g + wt / 2, -d / 2, d / 2)
                continue
            geom("", wt / 2, span, g + wt / 2, -(d + c) / 2, (d - c) / 2)              # below the chamfer
            geom("_top", (wt - c) / 2, span_up, g + c + (wt - c) / 2, -c / 2, c / 2)  # set back
            # A square bar turned 45 deg about the wall's length, centred c out and c down from the
            # hole's top edge: its upper inner face runs from (g, -c) to (g + c, 0), the chamfer.
            h, t = c / np.sqrt(2), np.pi / 8
            rot = (f"{np.cos(t)} 0 {sign * np.sin(t)} 0" if axis == "x" else f"{np.cos(t)} {-sign * np.sin(t)} 0 0")
            geom("_chamfer", h, span_up, g + c, -c, h, rot)
    walls = "\n            ".join(walls)
    return f"""
          <body name="part" pos="{PART_POS[0]} {PART_POS[1]} {pz}">
            <freejoint name="part"/>
            <geom name="part" type="box" size="{px} {py} {pz}" mass="0.02" rgba="0.9 0.55 0.1 1"
                  condim="4" friction="1.0 0.02 0.0002"/>
            <site name="part_bottom" pos="0 0 {-pz}" size="0.002" group="3"/>
          </body>
          <body name="slot" pos="{sx} {sy} {SLOT_TOP}">
            <geom name="slot_base" {block} size="{gx + wt} {gy + wt} {base_h}" pos="0 0 {-d - base_h}"/>
            {walls}
            <site name="slot_bottom" pos="0 0 {-d}" quat="0 0 1 0" size="0.003" group="3"/>
          </body>
          <camera name="side" pos="0.78 0.0 0.22" xyaxes="0 1 0 -0.55 0 0.835" fovy="45"/>
          <camera name="slot" pos="{sx} {sy + 0.15} 0.045" xyaxes="-1 0 0 0 -0.05 0.9987" fovy="30"/>
        """


def parts():
    """The MJCF pieces ``env.arm_xml`` assembles for this task."""
    fingers = "".join(f'<position name="grip_{s}" joint="finger_{s}" kp="{GRIP_KP}" ctrlrange="0 {FINGER_TRAVEL}" '
                      f'forcerange="{-GRIP_FORCE} {GRIP_FORCE}"/>' for s in ("l", "r"))
    qpos = f"{FINGER_TRAVEL} {FINGER_TRAVEL} {PART_POS[0]} {PART_POS[1]} {PART_HALF[2]} 1 0 0 0"
    # The fingers are coupled, as in a parallel gripper's linkage: both move by the same amount.
    coupling = '<equality><joint joint1="finger_l" joint2="finger_r" solref="0.002 1"/></equality>'
    return {"tool": tool_xml(), "scene": scene_xml(), "actuators": fingers, "qpos": qpos,
            "extra": coupling}


def build_model():
    """The compiled model. Friction is made "harder" than the other tasks' (impratio 100 with the
    elliptic cones): with impratio 1 MuJoCo's soft friction let a pinched part creep down in the
    fingers by about 0.1 mm/s at rest, with 10 by 10 um/s, with 100 by about 1 um/s
    (measured; tests/test_pick_insert.py checks the part at rest)."""
    m = mujoco.MjModel.from_xml_string(E.arm_xml("pick_insert", parts=parts()))
    m.opt.impratio = IMPRATIO
    return m


class PickInsertEnv(E.Env):
    """``insert``'s arm, impedance control and twist action, with the gripper and the free part.
    Built by ``minihil.env.make("pick_insert", ...)``."""

    n_grippers = 1

    def __init__(self, task="pick_insert", **kwargs):
        super().__init__(task, **kwargs)
        m = self.model
        self.action_space = E.Box((7,), np.float32, -1.0, 1.0)   # twist (6) + gripper command (1)
        self._part = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "part")
        self._part_qpos = m.jnt_qposadr[m.body_jntadr[self._part]]
        self._part_bottom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "part_bottom")
        self._fingers_qpos = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")]
                              for s in ("l", "r")]
        self._grip_ctrl = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"grip_{s}") for s in ("l", "r")]
        self._pads = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("pad_l", "pad_r")}
        self._part_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "part")
        self._box_lo, self._box_hi = np.array(BOX_LO), np.array(BOX_HI)
        self.closed = False
        self._changed, self._command = False, 1
        self.observation_space = self._make_observation_space()

    def _build_model(self, task):
        return build_model()

    def _make_observation_space(self):
        space = super()._make_observation_space()
        space["gripper_pos"] = E.Box((1,), np.float32, 0.0, 1.0)
        if self.obs_mode == "state":
            space["part_pose"] = E.Box((7,), np.float32, -np.inf, np.inf)
        return space

    # -- the gripper ---------------------------------------------------------------------------
    def set_gripper(self, closed):
        """Command the fingers: closed (target opening 0, squeezing with at most GRIP_FORCE) or open."""
        self.closed = bool(closed)
        for c in self._grip_ctrl:
            self.data.ctrl[c] = 0.0 if self.closed else FINGER_TRAVEL

    def gripper_opening(self):
        """Distance between the pads, m (0 .. 2 * FINGER_TRAVEL)."""
        return float(sum(self.data.qpos[a] for a in self._fingers_qpos))

    def part_contacts(self):
        """Which pads touch the part now: a set of pad geom ids (both: the part is pinched)."""
        d, touching = self.data, set()
        for i in range(d.ncon):
            g1, g2 = d.contact[i].geom1, d.contact[i].geom2
            if self._part_geom in (g1, g2):
                other = g2 if g1 == self._part_geom else g1
                if other in self._pads:
                    touching.add(other)
        return touching

    # -- reset, step ---------------------------------------------------------------------------
    def _reset_insert(self):
        """Scripted reset: the part standing at a random pose (+-2 cm x, y; +-10 deg yaw), the
        gripper open, the tcp START_HEIGHT above the nominal part position, pointing down."""
        m, d = self.model, self.data
        dx, dy = self._rng.uniform(-PART_START_XY, PART_START_XY, size=2)
        yaw = self._rng.uniform(-PART_START_YAW, PART_START_YAW)
        down = np.diag([-1.0, 1.0, -1.0])
        q = self._solve_ik(np.array([PART_POS[0], PART_POS[1], START_HEIGHT]), down)
        d.qpos[:E.N_ARM] = q
        a = self._part_qpos
        d.qpos[a:a + 3] = [PART_POS[0] + dx, PART_POS[1] + dy, PART_HALF[2] + 1e-4]
        d.qpos[a + 3:a + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        for f in self._fingers_qpos:
            d.qpos[f] = FINGER_TRAVEL
        d.qvel[:] = 0.0
        self.set_gripper(False)
        self._changed, self._command = False, 1
        mujoco.mj_kinematics(m, d)
        self._ref_pos, R_ref = self.tcp_pose_world()
        self._ref_quat = E._quat(R_ref)
        self.controller.set_impedance_target(self._ref_pos, self._ref_quat)
        self.controller.set_wrench(np.zeros(6))
        self.controller.run(50)   # the part settles on the table, the wrist sensor reads the hand

    def _apply_insert(self, a):
        """Twist (a[:6], as insert) into the impedance reference; a[6] commands the gripper."""
        super()._apply_insert(a[:6])
        g = float(a[6])
        self._command = 0 if g <= -0.5 else (2 if g >= 0.5 else 1)    # dqn.commands_to_index
        was = self.closed
        if self._command != 1:
            self.set_gripper(self._command == 2)
        self._changed = self.closed != was   # a "close" on a closed gripper changes nothing

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["gripper_changed"] = bool(self._changed)
        info["gripper_command"] = int(self._command)
        return obs, reward, terminated, truncated, info

    def reset(self, seed=None):
        obs, info = super().reset(seed)
        info["gripper_changed"], info["gripper_command"] = False, 1
        return obs, info

    # -- observations, success -------------------------------------------------------------------
    def _observe(self):
        obs = super()._observe()
        obs["gripper_pos"] = np.array([self.gripper_opening() / (2 * FINGER_TRAVEL)], np.float32)
        if self.obs_mode == "state":
            p, R = self._tcp_pos, self._tcp_R
            part_pose = np.empty(7, np.float32)
            part_pose[:3] = R.T @ (self.data.xpos[self._part] - p)
            part_pose[3:] = E._quat(R.T @ self.data.xmat[self._part].reshape(3, 3))
            obs["part_pose"] = part_pose
        return obs

    def part_in_slot(self):
        """Part bottom centre relative to the slot bottom centre, world axes: (3,) m."""
        return self.data.site_xpos[self._part_bottom] - self.data.site_xpos[self._slot_bottom]

    def _success(self, rel=None):
        """Fully inserted (bottom within SEAT_TOL of the slot bottom, inside the opening) AND the
        gripper open and off the part."""
        e = self.part_in_slot()
        inserted = (e[2] < SEAT_TOL and abs(e[0]) < SLOT_CLEARANCE + 0.001 and abs(e[1]) < SLOT_CLEARANCE + 0.001)
        released = (not self.closed and self.gripper_opening() > 2 * PART_HALF[1] + 0.004
                    and not self.part_contacts())
        return bool(inserted and released)

    def expert_state(self):
        """insert's privileged state plus the part: its pose in the tcp frame, its bottom relative
        to the slot bottom, which pads touch it, the gripper."""
        s = super().expert_state()
        p, R = s["tcp_pos"], s["tcp_R"]
        part_R = self.data.xmat[self._part].reshape(3, 3)
        s.update(part_in_tcp=R.T @ (self.data.xpos[self._part] - p), part_R_in_tcp=R.T @ part_R,
                 part_pos=self.data.xpos[self._part].copy(), part_R=part_R.copy(),
                 part_in_slot=self.part_in_slot(), pads_touching=len(self.part_contacts()),
                 closed=self.closed, opening=self.gripper_opening())
        return s


def part_yaw(R):
    """Yaw (rad) of a part's x axis about world z, folded to (-pi/2, pi/2] (the part is symmetric)."""
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return float((yaw + np.pi / 2) % np.pi - np.pi / 2)
