"""Robustness probe for the gripper task (after the paper's Fig. "Robustness", panels G-H: the USB
connector forced out of the gripper): success with and without a forced release.

    python benchmarks/bench_grasp.py --run runs/<a pick_insert training run>    # its final policy
    python benchmarks/bench_grasp.py --expert                                    # the scripted expert
    python benchmarks/bench_grasp.py --run RUN --episodes 100 --out probe.json

Each episode is played twice on the same start (evaluation seeds, never used in training): once
undisturbed, once with the disturbance -- at a random step 1-10 steps after the part is first
pinched by both fingers, the gripper is forced open (``PickInsertEnv.set_gripper(False)``: the
part drops), once per episode. Success is the simulator's (part seated AND gripper open). The
policy acts deterministically (``train.load_policy``: the mean twist and the grasp critic's
argmax); the expert is the default-skill scripted one. Prints and saves (``--out``, JSON):
``success_undisturbed``, ``success_disturbed`` (fractions), ``disturbed_episodes`` (episodes in
which the disturbance happened: the part was grasped at all), ``mean_cycle_time_s`` of the
successes (undisturbed), and the command, date and load.
"""
import argparse
import datetime
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import minihil.env as E  # noqa: E402  (sets MUJOCO_GL before mujoco)
from minihil.actor import EVAL_SEED_BASE  # noqa: E402


def episode(env, act, seed, disturb_rng=None, reset_expert=None):
    """One episode; with ``disturb_rng`` the gripper is forced open once, 1-10 steps after the
    first pinch. Returns (success, steps, disturbed)."""
    obs, _ = env.reset(seed=int(seed))
    if reset_expert is not None:
        reset_expert()
    at, disturbed = None, False
    for t in range(env.max_steps):
        if disturb_rng is not None and not disturbed:
            if at is None and env.expert_state()["pads_touching"] == 2:
                at = t + int(disturb_rng.integers(1, 11))
            if at is not None and t >= at:
                env.set_gripper(False)   # forced out of the gripper: the part drops
                disturbed = True
        obs, _, terminated, truncated, info = env.step(act(obs))
        if terminated or truncated:
            return bool(info["success"]), t + 1, disturbed
    return False, env.max_steps, disturbed


def probe(env, act, episodes, seed=0, reset_expert=None):
    """The probe's figures (dict), over ``episodes`` evaluation seeds."""
    rng = np.random.default_rng(seed)
    plain, hit, lengths, n_disturbed = [], [], [], 0
    for i in range(episodes):
        ok, steps, _ = episode(env, act, EVAL_SEED_BASE + i, reset_expert=reset_expert)
        plain.append(ok)
        if ok:
            lengths.append(steps)
        ok2, _, disturbed = episode(env, act, EVAL_SEED_BASE + i, rng, reset_expert=reset_expert)
        hit.append(ok2)
        n_disturbed += int(disturbed)
    return {"episodes": episodes, "success_undisturbed": float(np.mean(plain)),
            "success_disturbed": float(np.mean(hit)), "disturbed_episodes": n_disturbed,
            "mean_cycle_time_s": float(np.mean(lengths) * env.dt) if lengths else None}


def probe_command(argv, task: str, script: str, probe_fn, doc: str) -> int:
    """The command line of a robustness probe (this file's for pick_insert, bench_handover.py's for
    handover): a run folder's policy or the scripted expert, ``probe_fn`` over N episodes, JSON out."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", help=f"a {task} training run folder (minihil.train --out)")
    who.add_argument("--expert", action="store_true", help="probe the scripted expert instead")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="seed of the disturbance times (and the expert)")
    parser.add_argument("--out", default="", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    reset_expert = None
    if args.expert:
        from minihil import human
        env = E.make(task)
        expert = human.make_expert(task, rng=np.random.default_rng(args.seed))
        act, reset_expert = (lambda obs: expert.act(env, obs)), expert.reset
        who_ = "scripted expert (default skill)"
    else:
        from minihil import train
        try:
            act, cfg = train.load_policy(args.run)
        except ValueError as e:  # (not a run folder, or one whose files cannot be read)
            parser.error(f"--run: {e}")
        if cfg.task != task:
            parser.error(f"--run {args.run} is a {cfg.task} run; the probe needs {task}")
        env = train.make_env(cfg, evaluation=True)
        who_ = f"policy of {args.run}"
    result = probe_fn(env, act, args.episodes, args.seed, reset_expert)
    result.update(who=who_, command=" ".join(["python", script, *(argv or sys.argv[1:])]),
                  date_utc=f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}",
                  load_average=os.getloadavg()[0])
    print(json.dumps(result, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


def main(argv=None):
    return probe_command(argv, "pick_insert", "benchmarks/bench_grasp.py", probe, __doc__)


if __name__ == "__main__":
    sys.exit(main())
