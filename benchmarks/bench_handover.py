"""Robustness probe for the two-arm task (after the paper's Fig. "Robustness", panel B: the
handover policy retrying after its grippers are forced open): success with and without both
grippers forced open once, after the handover began.

    python benchmarks/bench_handover.py --run runs/<a handover training run>    # its final policy
    python benchmarks/bench_handover.py --expert                                 # the scripted expert
    python benchmarks/bench_handover.py --run RUN --episodes 100 --out probe.json

Each episode is played twice on the same start (evaluation seeds, never used in training): once
undisturbed, once disturbed. "The handover began" is the first step at which the left gripper
pinches the bar (closed, both pads on it): the scripted expert closes it while the right still
holds the bar, a learnt policy may swap the two grippers within one step (seen on seed 0 of
`--num-qs 10 --utd 1`: at no step boundary did both hold the bar, so a probe that waited for both
disturbed 1 episode of 100). 1-3 steps later (random, the probe's own generator,
``--seed``) both grippers are forced open (``HandoverEnv.set_gripper(side, False)``), once per
episode: the bar falls between the arms. Success is the simulator's (bar flat in the left
basket, both grippers open). ``regrasped``: disturbed episodes in which some gripper pinched the
bar again afterwards. The policy acts deterministically (``train.load_policy``). Prints and
saves (``--out``, JSON): ``success_undisturbed``, ``success_disturbed`` (fractions),
``disturbed_episodes`` (the handover began at all), ``regrasped`` (count), ``mean_cycle_time_s``
(undisturbed successes), the command, date and load.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import minihil.env as E  # noqa: E402  (sets MUJOCO_GL before mujoco)
from minihil.actor import EVAL_SEED_BASE  # noqa: E402


def _pinched(s, side):
    return s[side]["closed"] and s[side]["pads"] == 2


def handover_began(s):
    """The receiving (left) hand has the bar, whether or not the right still holds it."""
    return _pinched(s, "left")


def episode(env, act, seed, disturb_rng=None, reset_expert=None):
    """One episode; with ``disturb_rng`` both grippers are forced open 1-3 steps after the left
    first pinches the bar. Returns (success, steps, disturbed, regrasped)."""
    obs, _ = env.reset(seed=int(seed))
    if reset_expert is not None:
        reset_expert()
    at, disturbed, regrasped = None, False, False
    for t in range(env.max_steps):
        if disturb_rng is not None:
            s = env.expert_state()
            if not disturbed:
                if at is None and handover_began(s):
                    at = t + int(disturb_rng.integers(1, 4))
                if at is not None and t >= at:
                    for side in ("left", "right"):
                        env.set_gripper(side, False)   # forced open: the bar falls
                    disturbed = True
            elif not regrasped and t > at + 2:
                regrasped = _pinched(s, "left") or _pinched(s, "right")
        obs, _, terminated, truncated, info = env.step(act(obs))
        if terminated or truncated:
            return bool(info["success"]), t + 1, disturbed, regrasped
    return False, env.max_steps, disturbed, regrasped


def probe(env, act, episodes, seed=0, reset_expert=None):
    """The probe's figures (dict), over ``episodes`` evaluation seeds."""
    rng = np.random.default_rng(seed)
    plain, hit, lengths, n_disturbed, n_regrasped = [], [], [], 0, 0
    for i in range(episodes):
        ok, steps, _, _ = episode(env, act, EVAL_SEED_BASE + i, reset_expert=reset_expert)
        plain.append(ok)
        if ok:
            lengths.append(steps)
        ok2, _, disturbed, regrasped = episode(env, act, EVAL_SEED_BASE + i, rng, reset_expert=reset_expert)
        hit.append(ok2)
        n_disturbed += int(disturbed)
        n_regrasped += int(regrasped)
    return {"episodes": episodes, "success_undisturbed": float(np.mean(plain)),
            "success_disturbed": float(np.mean(hit)), "disturbed_episodes": n_disturbed,
            "regrasped": n_regrasped,
            "mean_cycle_time_s": float(np.mean(lengths) * env.dt) if lengths else None}


def main(argv=None):
    from bench_grasp import probe_command  # (the same command line as pick_insert's probe)
    return probe_command(argv, "handover", "benchmarks/bench_handover.py", probe, __doc__)


if __name__ == "__main__":
    sys.exit(main())
