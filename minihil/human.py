"""Scripted "humans": hand-written experts for the flip and insert tasks (HIL-SERL Section 3.4).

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

``tests/test_human.py`` checks that the default expert's success over 50 episodes stays in the
band flip 0.55-0.90, insert 0.60-0.95.
"""
import numpy as np

from minihil import env as E

DEFAULT_SKILL = 0.5


def make_expert(task: str, skill: float = DEFAULT_SKILL, rng=None):
    """A scripted expert for one task, with ``.reset()`` and ``.act(env, obs) -> action``.

    task: "flip" or "insert"; skill: in (0, 1], 1 = steady and fast, lower = noisier and slower;
    rng: np.random.Generator for the expert's own mistakes (None: np.random.default_rng(0)).
    """
    if not 0.0 < float(skill) <= 1.0:
        raise ValueError(f"skill must be in (0, 1], got {skill!r}")
    if rng is None:
        rng = np.random.default_rng(0)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be an np.random.Generator, got {type(rng).__name__}")
    experts = {"flip": FlipExpert, "insert": InsertExpert}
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


if __name__ == "__main__":
    import argparse

    from minihil import cli

    parser = argparse.ArgumentParser(description="Measure the scripted experts (state mode).")
    parser.add_argument("--episodes", type=cli.ranged(int, 1), default=50, help="episodes per task, >= 1 (default 50)")
    parser.add_argument("--seed", type=cli.ranged(int, 0), default=0,
                        help="first reset seed and expert seed, >= 0 (default 0)")
    parser.add_argument("--skill", type=cli.ranged(float, 0, 1, low_open=True), nargs="+",
                        default=[DEFAULT_SKILL, 1.0], help="skills to measure, each in (0, 1] (default 0.5 1.0)")
    args = parser.parse_args()
    for task in ("flip", "insert"):
        for skill in args.skill:
            rate, cycle = evaluate(task, args.episodes, skill, args.seed)
            print(f"{task} skill {skill}: success {rate:.2f}, mean cycle time {cycle:.2f} s "
                  f"over {args.episodes} episodes (seed {args.seed})")
