"""Scripted "humans": hand-written experts for the flip, insert, pick_insert and handover tasks (HIL-SERL Section 3.4).

In the paper a person gives 20-30 demonstrations and then corrects the policy now and then. Here a
feedback controller on privileged simulator state (``env.expert_state()``, which policies never
see) plays that person. Like a person it is imperfect, and its ``skill`` in (0, 1] says how much:

- it reacts late and moves slower than the robot could (RL can beat its cycle time);
- it misjudges: each episode it sees the target with a small bias (insert) or throws with
  noisy strength (flip), so it sometimes fails (RL can beat its success rate).

Measured with ``python -m minihil.human --episodes 100`` (state mode, reset seeds 0-99, expert
rng default_rng(0); December 2026)::

    task    skill  success  mean cycle time (successes)
    flip    0.5    0.67     1.24 s
    flip    1.0    1.00     0.88 s
    insert  0.5    0.79     4.06 s
    insert  1.0    1.00     0.96 s
    pick_insert 0.5 1.00    4.17 s   (2026-12-16; a quarter of its first grasps are too low and
    pick_insert 1.0 1.00    2.96 s    are recovered by releasing over the slot; the same
                                      figures with the slot's chamfer, 07:01 UTC)
    handover 0.5   1.00     6.38 s  (2026-12-16 10:24 UTC, at handover's 0.2 m/s; a quarter of
    handover 1.0   1.00     5.81 s   its first handover grasps are too high and taken again)

``tests/test_human.py`` checks that the default expert's success over 50 episodes stays in the
band flip 0.55-0.90, insert 0.60-0.95, pick_insert 0.75-1.00; ``tests/test_handover.py`` that the
handover expert succeeds in at least 3 of 4 seeded episodes, never leaving the bar free in the air.
"""
import numpy as np

from minihil import env as E

DEFAULT_SKILL = 0.5


def make_expert(task: str, skill: float = DEFAULT_SKILL, rng=None):
    """A scripted expert for one task, with ``.reset()`` and ``.act(env, obs) -> action``.

    task: "flip", "insert", "pick_insert" or "handover"; skill: in (0, 1], 1 = steady and fast, lower = noisier and slower;
    rng: np.random.Generator for the expert's own mistakes (None: np.random.default_rng(0)).
    """
    if not 0.0 < float(skill) <= 1.0:
        raise ValueError(f"skill must be in (0, 1], got {skill!r}")
    if rng is None:
        rng = np.random.default_rng(0)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be an np.random.Generator, got {type(rng).__name__}")
    experts = {"flip": FlipExpert, "insert": InsertExpert, "pick_insert": PickInsertExpert,
               "handover": HandoverExpert}
    if task not in experts:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(experts)}")
    return experts[task](float(skill), rng)


def run_episode(env, expert, seed=None, max_steps=None):
    """Run one episode with the expert in control.

    -> list of (obs, action, reward, terminated, truncated, info), one per step; ``obs`` is the
    observation the action was chosen from (the next one is the following tuple's obs).
    """
    obs, _ = env.reset(seed=seed)
    expert.reset()
    steps = []
    for _ in range(max_steps or env.max_steps):
        action = expert.act(env, obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        steps.append((obs, action, reward, terminated, truncated, info))
        obs = next_obs
        if terminated or truncated:
            break
    return steps


def fold_half_turn(yaw):
    """A yaw error (rad) into [-pi/2, pi/2): for a part or bar that looks the same turned 180 deg."""
    return (yaw + np.pi / 2) % np.pi - np.pi / 2


class FlipExpert:
    """Toss the object up while turning the pan, stop the pan so the object flies, catch it.

    A toss is two steps of (F_x, F_z, tau_y) = (0, +fz, -tau) then (0, -fz, +tau); between
    (fz, tau) about (0.6-0.8, 0.4-0.6) a toss flips the object, weaker ones leave it unflipped
    (the expert tries again) and stronger ones throw it out of the pan. The expert waits for the
    object to rest, hesitates a few steps like a person, and throws with per-toss noise whose
    size shrinks with skill. At the default skill (0.5) it succeeds in about 2 of 3 episodes,
    failing by throwing the object out of the pan.
    """

    NOMINAL = (0.7, 0.5)   # (fz, tau) at the middle of the band that flips

    def __init__(self, skill, rng):
        self.skill, self.rng = skill, rng
        self.noise = 0.25 * (1.0 - skill) + 0.03      # std of fz and tau, normalised units
        self.reset()

    def reset(self):
        self._plan = []          # remaining actions of the toss in progress
        self._wait = None        # steps left to hesitate before the next toss

    def act(self, env, obs):
        s = env.expert_state()
        if self._plan:
            return np.asarray(self._plan.pop(0), np.float32)
        x, z = s["object_pos"][0], s["object_pos"][2]
        still = np.linalg.norm(s["object_vel"]) < 0.05
        flat_on_floor = abs(s["object_normal_cos"]) > 0.97 and abs(z) < 0.015
        if not still or (flat_on_floor and s["object_normal_cos"] < 0):
            self._wait = None    # in flight, or flipped: hold the pan still
            return np.zeros(3, np.float32)
        if not flat_on_floor:
            # Stuck on edge or leaning on a wall: a short jolt lets it fall flat.
            self._plan = [(0.0, -0.5, 0.0)]
            return np.array([-0.3 * np.sign(x), 0.5, 0.3 * np.sign(x)], np.float32)
        if self._wait is None:   # a person takes a moment before each throw
            self._wait = int(self.rng.integers(2, 4 + int(8 * (1.0 - self.skill))))
        if self._wait > 0:
            self._wait -= 1
            return np.zeros(3, np.float32)
        fz, tau = np.clip(np.array(self.NOMINAL) + self.noise * self.rng.standard_normal(2), 0.0, 1.0)
        self._plan = [(0.0, -fz, tau)]
        self._wait = None
        return np.array([0.0, fz, -tau], np.float32)


class InsertExpert:
    """Servo the peg over the slot on privileged state, then press it down; lift and retry when stuck.

    Each episode the expert sees the slot with a small position bias (as a person misjudges by a
    millimetre) and moves at a fraction of the robot's top speed. Off course (low but not
    aligned, or jammed) it lifts the peg above the slot and starts over, re-judging the slot, so
    it can take over from any state a policy leaves it in. At the default skill (0.5) it succeeds
    in about 4 of 5 episodes and fails by running out of time on a misjudged slot.
    """

    def __init__(self, skill, rng):
        self.skill, self.rng = skill, rng
        self.bias_std = 0.003 * (1.0 - skill) + 0.0003   # m, per-episode misjudgement of the slot
        self.speed = 0.35 + 0.5 * skill                    # fraction of the top speed it uses
        self.noise = 0.15 * (1.0 - skill)                  # action noise, normalised units
        self.reset()

    def reset(self):
        self._bias = self.rng.normal(0.0, self.bias_std, size=2)
        self._lifting = False
        self._stuck = 0
        self._last_depth = None

    def act(self, env, obs):
        s = env.expert_state()
        e = s["slot_bottom_in_tcp"].copy()            # slot bottom in the tcp frame (z: down)
        e[:2] += self._bias
        R = s["slot_R_in_tcp"]
        yaw = np.arctan2(R[1, 0], R[0, 0])            # slot's yaw about the tcp z axis
        height = e[2] - E.SLOT_DEPTH                  # tip height above the slot opening, m
        lateral = np.linalg.norm(e[:2])
        aligned = lateral < 0.0007 and abs(yaw) < np.deg2rad(0.8)
        # Stuck: pressing down near the opening without getting deeper.
        pressing = self._last_depth is not None and height < 0.002 and e[2] > E.INSERT_SEAT_TOL
        if pressing and e[2] > self._last_depth - 2e-4:
            self._stuck += 1
        else:
            self._stuck = 0
        self._last_depth = e[2]
        if self._stuck >= 4 or (height < 0.001 and not aligned and lateral > 0.002):
            self._lifting = True
            self._bias = self.rng.normal(0.0, self.bias_std, size=2)   # look again
        if self._lifting and height > 0.008:
            self._lifting = False
        v_max, w_max = E.INSERT_V_MAX * env.dt, E.INSERT_W_MAX * env.dt   # per step, m and rad
        a = np.zeros(6)
        a[:2] = 0.8 * e[:2] / v_max                      # servo x, y (tcp frame)
        a[5] = 0.8 * yaw / w_max                         # servo yaw about the peg axis
        if self._lifting:
            a[2] = -0.6                                  # up (tcp z points down)
        elif aligned or height < 0.0:
            a[2] = 0.8 * (e[2] + 0.004) / v_max          # press down a little past the bottom
        else:
            a[2] = 0.8 * (height - 0.003) / v_max        # hover 3 mm above the opening
        a = np.clip(a, -1, 1)
        a *= self.speed
        a += self.noise * self.rng.standard_normal(6) * (np.abs(a) > 0)
        return np.clip(a, -1, 1).astype(np.float32)


class PickInsertExpert:
    """Grasp the part, carry it over the slot, insert it, release: decided afresh every step
    from privileged state, so it takes over from any state a policy leaves it in.

    What it does depends only on where things are: part seated -> open and lift; part pinched by
    both pads -> carry it over the slot, align, press in; gripper closed on nothing -> open;
    gripper open -> hover over the part, align the fingers with it, descend, close. Stuck while
    pressing in (the fingertips on the slot block after a low grasp, or a misalignment) -> open
    and regrasp higher. Imperfect like a person: moves at a fraction of top speed with noise,
    misjudges the part's position by a millimetre or so, and with probability ``p_bad`` grips
    the part too low (its first grasp of an episode), which stops it short in the slot until it
    releases and regrasps.
    """

    GOOD_DEPTH = 0.016   # grip point this far below the part's top, m (fingers reach 15 mm down)
    BAD_DEPTH = 0.034    # too low: the fingertips reach the slot block before the part is seated

    def __init__(self, skill, rng):
        self.skill, self.rng = skill, rng
        self.speed = 0.35 + 0.5 * skill                    # fraction of the top speed it uses
        self.noise = 0.15 * (1.0 - skill)                  # action noise, normalised units
        self.bias_std = 0.002 * (1.0 - skill) + 0.0003     # m, misjudgement of the part's position
        self.p_bad = 0.5 * (1.0 - skill)                   # chance that the first grasp is too low
        self.reset()

    def reset(self):
        self._bias = self.rng.normal(0.0, self.bias_std, size=2)
        self._depth = self.BAD_DEPTH if self.rng.random() < self.p_bad else self.GOOD_DEPTH
        self._wait = 0          # steps to hold still while the fingers move
        self._stuck = 0
        self._last = None       # part bottom height above the slot bottom at the last step

    def act(self, env, obs):
        from minihil import pick_insert as P
        s = env.expert_state()
        p, R = s["tcp_pos"], s["tcp_R"]
        part, part_R = s["part_pos"], s["part_R"]
        e_slot = s["part_in_slot"]                           # part bottom - slot bottom, world, m
        bottom = part - part_R[:, 2] * P.PART_HALF[2]        # part bottom centre, world
        yaw = lambda M: np.arctan2(M[1, 0], M[0, 0])         # noqa: E731  x axis about the tcp z
        in_slot_xy = abs(e_slot[0]) < 0.002 and abs(e_slot[1]) < 0.002
        seated = e_slot[2] < P.SEAT_TOL - 0.0007 and in_slot_xy
        pinched = s["closed"] and s["pads_touching"] == 2
        grip = 0.0                                           # stay
        rot = 0.0
        if self._wait > 0:                                   # the fingers are still moving
            self._wait -= 1
            return self._finish(np.zeros(3), 0.0, 0.0, R)
        if seated:
            if s["closed"]:
                grip, self._wait = -1.0, 2                   # release
            target = p + np.array([0.0, 0.0, 0.01])          # and back off upwards
        elif pinched:
            depth = e_slot[2]
            above = P.SLOT_TOP - P.SLOT_DEPTH + 0.008        # carry height of the part's bottom
            slot_bottom = s["slot_bottom"]
            lateral = np.linalg.norm(e_slot[:2])
            rot = fold_half_turn(yaw(s["slot_R_in_tcp"]) - yaw(s["part_R_in_tcp"]))   # part -> slot yaw
            if lateral < 0.0012 and abs(rot) < np.deg2rad(1.5) or (in_slot_xy and depth < P.SLOT_DEPTH):
                goal_bottom = slot_bottom + np.array([0.0, 0.0, -0.003])           # press in
                stalled = self._last is not None and depth > self._last - 2e-4
                self._stuck = self._stuck + 1 if stalled and depth < P.SLOT_DEPTH + 0.004 else 0
            else:
                goal_bottom = np.array([slot_bottom[0], slot_bottom[1], above + P.SLOT_DEPTH])
                self._stuck = 0
            self._last = depth
            if self._stuck >= 4:                             # stopped short: release, regrasp higher
                self._stuck, self._last, self._depth = 0, None, self.GOOD_DEPTH
                self._wait = 2
                return self._finish(np.zeros(3), 0.0, -1.0, R)
            target = p + (goal_bottom - bottom)
            target[2] = max(target[2], p[2] - 0.01) if depth > P.SLOT_DEPTH + 0.004 else target[2]
        elif s["closed"]:                                    # closed on nothing, or lost the part
            grip, self._wait = -1.0, 2
            target = p + np.array([0.0, 0.0, 0.01])
        else:                                                # open: go and grasp the part
            self._last, self._stuck = None, 0
            top = part[2] + P.PART_HALF[2]
            grasp = np.array([part[0] + self._bias[0], part[1] + self._bias[1], top - self._depth])
            rot = fold_half_turn(yaw(s["part_R_in_tcp"]))        # fingers across the part's width
            lateral = np.linalg.norm(grasp[:2] - p[:2])
            if lateral > 0.003 or abs(rot) > np.deg2rad(3.0):
                grasp[2] = max(grasp[2] + 0.03, p[2] if lateral > 0.01 else 0.0)  # hover above first
            elif abs(grasp[2] - p[2]) < 0.002:
                grip, self._wait = 1.0, 3                    # at the grip point: close
            target = grasp
        return self._finish(R.T @ (target - p), rot, grip, R)

    def _finish(self, e_tcp, rot, grip, R):
        """Servo a tcp-frame displacement (m) and a yaw error (rad) into a normalised action."""
        v_max, w_max = E.INSERT_V_MAX * 0.1, E.INSERT_W_MAX * 0.1   # per step, m and rad
        a = np.zeros(7)
        a[:3] = 0.8 * np.asarray(e_tcp) / v_max
        a[5] = 0.8 * rot / w_max
        a[:6] = np.clip(a[:6], -1, 1) * self.speed
        a[:6] += self.noise * self.rng.standard_normal(6) * (np.abs(a[:6]) > 0)
        a[6] = grip
        return np.clip(a, -1, 1).astype(np.float32)


class HandoverExpert:
    """Two arms, decided afresh every step from privileged state (so it takes over from any state
    a policy leaves): right picks the bar's -y end, carries it to the handover point; left grips
    the +y end there; only once left PINCHES it (closed, both pads on the bar) does right open --
    the bar is never free in the air; left lowers it into its basket and opens; both back off.
    A bar dropped anywhere is picked up again by the arm whose side it lies on. A gripper closed
    on nothing opens again.

    Imperfect like a person: each arm moves at a fraction of top speed with noise, misjudges grip
    points by a millimetre or so, and with probability ``p_high`` left's first handover grasp is
    too high (its pads close above the bar: it opens, and grips again lower).
    """

    HOVER = 0.03          # m above a grip point before descending
    GRIP_BELOW = 0.008    # m: the fingertips (tcp) this far below the bar's centre when gripping
    RELEASE = 0.004       # m: left opens when the bar's bottom is this close to the basket floor
    YAW_REACH = 0.18      # rad: the tool turns at most this far from its nominal yaw (box: 0.2)
    ALIGNED = 0.006       # m: over the grip point this close, it descends (3 mm made the left arm
                          # bob up and down over a bar held by the other arm at handover's speed)

    def __init__(self, skill, rng):
        self.skill, self.rng = skill, rng
        self.speed = 0.5 + 0.5 * skill
        self.noise = 0.15 * (1.0 - skill)
        self.bias_std = 0.002 * (1.0 - skill) + 0.0003
        self.p_high = 0.5 * (1.0 - skill)
        self.reset()

    def reset(self):
        self._bias = {side: self.rng.normal(0.0, self.bias_std, size=3) for side in ("left", "right")}
        self._high = 0.02 if self.rng.random() < self.p_high else 0.0   # left's first grasp too high
        self._wait = {"left": 0, "right": 0}

    def act(self, env, obs):
        from minihil import handover as H
        s = env.expert_state()
        bar, bar_R = s["bar_pos"], s["bar_R"]
        axis = bar_R[:, 1] * np.sign(bar_R[1, 1] or 1.0)      # the long axis, pointing to +y
        ends = {"right": bar - H.GRIP_OFFSET * axis, "left": bar + H.GRIP_OFFSET * axis}
        pinch = {k: s[k]["closed"] and s[k]["pads"] == 2 for k in ("left", "right")}
        e = s["bar_in_basket"]
        placed = abs(e[0]) < H.BASKET_INNER[0] and abs(e[1]) < H.BASKET_INNER[1] and e[2] < H.BAR_HALF[2] + 0.006
        plan = {}
        if placed and not (pinch["left"] or pinch["right"]) or placed and e[2] < H.BAR_HALF[2] + 0.003:
            for k in ("left", "right"):                      # in the basket: let go, back off up
                plan[k] = self._away(s, k, grip=-1.0 if s[k]["closed"] else 0.0)
        elif pinch["left"] and pinch["right"]:               # handing over
            if s["left"]["tcp_pos"][2] < bar[2]:             # left's fingertips below the centre: secure
                plan["left"] = self._hold(s, "left")
                plan["right"] = self._hold(s, "right", grip=-1.0)   # only now does right let go
            else:                                            # left caught only the top edge: again
                plan["left"] = self._hold(s, "left", grip=-1.0)
                plan["right"] = self._hold(s, "right")
        elif pinch["left"]:                                  # left carries it to its basket
            goal = s["basket"] + np.array([0.0, 0.0, H.BAR_HALF[2]])
            off = goal - bar
            if np.linalg.norm(off[:2]) > 0.01:
                off[2] = max(off[2], 0.08 - bar[2])          # carry high, then lower
            grip = -1.0 if np.linalg.norm(off[:2]) < 0.01 and bar[2] - goal[2] < self.RELEASE else 0.0
            plan["left"] = self._servo(s, "left", s["left"]["tcp_pos"] + off, self._yaw_err(s, "left", axis), grip)
            plan["right"] = self._away(s, "right", grip=-1.0 if s["right"]["closed"] else 0.0)
        elif pinch["right"]:                                 # right carries it to the handover point
            goal = np.array(H.HANDOVER_POS)
            off = goal - bar
            if np.linalg.norm(off[:2]) > 0.02 and bar[2] < 0.06:
                off[:2] = 0.0                                # lift out of the basket first
            plan["right"] = self._servo(s, "right", s["right"]["tcp_pos"] + off, self._yaw_err(s, "right", axis), 0.0)
            if np.linalg.norm(goal - bar) < 0.015:           # there: left comes and grips
                plan["left"] = self._grasp(s, "left", ends["left"] + [0.0, 0.0, self._high], axis)
            elif s["left"]["closed"]:
                plan["left"] = self._hold(s, "left", grip=-1.0)
            else:                                            # waits 4 cm above where it will grip
                wait = goal + [0.0, H.GRIP_OFFSET, 0.04 - self.GRIP_BELOW]
                plan["left"] = self._servo(s, "left", wait, self._yaw_err(s, "left", axis), 0.0)
        else:                                                # nobody holds it: pick it up
            who = "right" if bar[1] < 0.03 else "left"
            other = "left" if who == "right" else "right"
            plan[who] = self._grasp(s, who, ends[who], axis)
            plan[other] = self._away(s, other, grip=-1.0 if s[other]["closed"] else 0.0)
        a = np.zeros(14, np.float32)
        for k, side in enumerate(("left", "right")):
            twist, grip = plan[side]
            if self._wait[side] > 0:                         # the fingers are still moving
                self._wait[side] -= 1
                twist, grip = np.zeros(6), 0.0
            elif grip != 0.0:
                self._wait[side] = 2
                if side == "left" and grip > 0:
                    self._high = 0.0                         # a second try grips at the right height
            a[6 * k:6 * k + 6], a[12 + k] = twist, grip
        return a

    # -- the pieces ------------------------------------------------------------------------------
    def _yaw_err(self, s, side, axis):
        """Yaw (rad, about the tcp z) that turns the tool's x axis onto the bar's long axis, as
        far as the safety box lets the tool turn (YAW_REACH from its nominal yaw; a bar lying
        further round is gripped as square as it can be: closing pads turn it the rest)."""
        R = s[side]["tcp_R"]
        v = R.T @ axis
        rot = fold_half_turn(np.arctan2(v[1], v[0]))
        now = fold_half_turn(np.arctan2(R[1, 0], R[0, 0]) + np.pi / 2)   # nominal: tool x along -y
        return float(np.clip(now - rot, -self.YAW_REACH, self.YAW_REACH) - now) * -1.0

    def _grasp(self, s, side, point, axis):
        """Hover over ``point`` (a grip point on the bar, world), align, descend, close."""
        from minihil import handover as H
        p = s[side]["tcp_pos"]
        if s[side]["closed"]:                                # closed on nothing: open first
            return self._hold(s, side, grip=-1.0)
        target = point + self._bias[side] * [1.0, 1.0, 0.0] + [0.0, 0.0, -self.GRIP_BELOW]
        rot = self._yaw_err(s, side, axis)
        lateral = np.linalg.norm(target[:2] - p[:2])
        grip = 0.0
        if lateral > self.ALIGNED or abs(rot) > np.deg2rad(3.0):
            target = target.copy()
            target[2] = max(target[2] + self.HOVER, p[2] if lateral > 0.01 else 0.0)
        elif abs(target[2] - p[2]) < 0.002:
            grip = 1.0
        del H
        return self._servo(s, side, target, rot, grip)

    def _hold(self, s, side, grip=0.0):
        return np.zeros(6), grip

    def _away(self, s, side, grip=0.0):
        """Back to a stand-by pose above its own side (first straight up when low)."""
        from minihil import handover as H
        p = s[side]["tcp_pos"]
        x, y, z = H.START_TCP[side]
        target = np.array([x, 0.12 if side == "left" else -0.16, 0.16])
        if p[2] < 0.08:
            target[:2] = p[:2]
        return self._servo(s, side, target, 0.0, grip)

    def _servo(self, s, side, target, rot, grip):
        """A world-frame goal of the tcp and a yaw error -> (normalised twist (6,), grip)."""
        from minihil import handover as H
        R = s[side]["tcp_R"]
        v_max, w_max = H.V_MAX * 0.1, E.INSERT_W_MAX * 0.1   # per step, m and rad
        a = np.zeros(6)
        a[:3] = 0.8 * (R.T @ (np.asarray(target) - s[side]["tcp_pos"])) / v_max
        a[5] = 0.8 * rot / w_max
        a = np.clip(a, -1, 1) * self.speed
        # the noise of a person's hand, in metres per step as with insert's scale (H.TWIST_SCALE)
        a += self.noise * self.rng.standard_normal(6) * (np.abs(a) > 0) / H.TWIST_SCALE
        return np.clip(a, -1, 1), grip


def evaluate(task, episodes=50, skill=DEFAULT_SKILL, seed=0):
    """Success rate and mean cycle time (s, successful episodes) of the expert from state.

    Episode i starts from env.reset(seed=seed + i); the expert's rng is default_rng(seed).
    """
    env = E.make(task)
    expert = make_expert(task, skill=skill, rng=np.random.default_rng(seed))
    wins, times = [], []
    for i in range(episodes):
        episode = run_episode(env, expert, seed=seed + i)
        wins.append(episode[-1][5]["success"])
        if wins[-1]:
            times.append(len(episode) * env.dt)
    return float(np.mean(wins)), float(np.mean(times)) if times else float("nan")


def main(argv=None) -> int:
    """``python -m minihil.human``: the scripted experts' success and cycle time (state mode)."""
    import argparse

    from minihil import cli

    parser = argparse.ArgumentParser(prog="python -m minihil.human",
                                     description="Measure the scripted experts (state mode).")
    parser.add_argument("--episodes", type=cli.ranged(int, 1), default=50, help="episodes per task, >= 1 (default 50)")
    parser.add_argument("--seed", type=cli.ranged(int, 0), default=0,
                        help="first reset seed and expert seed, >= 0 (default 0)")
    parser.add_argument("--skill", type=cli.ranged(float, 0, 1, low_open=True), nargs="+",
                        default=[DEFAULT_SKILL, 1.0], help="skills to measure, each in (0, 1] (default 0.5 1.0)")
    parser.add_argument("--tasks", nargs="+", default=list(E.ALL_TASKS), choices=list(E.ALL_TASKS),
                        help="tasks to measure (default: all)")
    args = parser.parse_args(argv)
    for task in args.tasks:
        for skill in args.skill:
            rate, cycle = evaluate(task, args.episodes, skill, args.seed)
            print(f"{task} skill {skill}: success {rate:.2f}, mean cycle time {cycle:.2f} s "
                  f"over {args.episodes} episodes (seed {args.seed})")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
