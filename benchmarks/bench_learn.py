"""Learning benchmarks from state observations: HIL-SERL (RLPD + humans) against BC on the same demos.

    python benchmarks/bench_learn.py                    # flip and insert, RLPD and BC, seed 0
    python benchmarks/bench_learn.py --runs flip-rlpd --seed 1
    python benchmarks/bench_learn.py --runs insert-rlpd -- --utd 0.5 --num-qs 2   # extra train flags
    python benchmarks/bench_learn.py --runs pick_insert-rlpd pick_insert-nograsp -- --utd 0.5 --num-qs 2

Each run is ``python -m minihil.train --task T --obs state --algo A --seed S`` with the paper's
defaults (20 demos; flip without interventions, insert with the scripted human; budgets of 25,000
and 32,000 transitions) and 100 evaluation trials judged by the simulator's ground truth.

Targets (issue 4): flip >= 0.95 within 25,000 transitions and 10 minutes of wall time; insert
>= 0.95 within 32,000 transitions; both well above BC. The last lines print one figure per run, in this format (the
numbers here are placeholders, not a measurement; README.md has the measured figures):

    flip rlpd seed 0: success S over 100 trials | N transitions | 20 demos (D transitions) | wall W s | cycle C s
"""
import argparse
import datetime
import json
import os
import subprocess
import sys
import time

RUNS = {"flip-rlpd": ("flip", "rlpd"), "insert-rlpd": ("insert", "rlpd"),
        "flip-bc": ("flip", "bc"), "insert-bc": ("insert", "bc"),
        # issue 9: the gripper task with the grasp critic, without it (the ablation), and BC
        "pick_insert-rlpd": ("pick_insert", "rlpd"), "pick_insert-nograsp": ("pick_insert", "rlpd"),
        "pick_insert-bc": ("pick_insert", "bc")}
RUN_FLAGS = {"pick_insert-nograsp": ["--no-grasp-critic"]}
TARGETS = {"flip": (0.95, 25_000, 600.0), "insert": (0.95, 32_000, None), "pick_insert": (0.95, 50_000, None)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", nargs="+", default=["flip-rlpd", "insert-rlpd", "flip-bc", "insert-bc"],
                        choices=list(RUNS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench_learn", help="parent folder of the run folders")
    parser.add_argument("extra", nargs="*", help="flags passed to every train command (after --)")
    args = parser.parse_args()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    results = []
    for name in args.runs:
        task, algo = RUNS[name]
        out = os.path.join(args.out, f"{name}-seed{args.seed}-{stamp}")
        cmd = [sys.executable, "-m", "minihil.train", "--task", task, "--obs", "state", "--algo", algo,
               "--seed", str(args.seed), "--out", out, *RUN_FLAGS.get(name, []), *args.extra]
        print("$", " ".join(cmd[1:]), flush=True)
        code = subprocess.call(cmd)
        if code != 0:
            print(f"{name}: the train command failed with exit code {code}", flush=True)
            continue
        with open(os.path.join(out, "eval.json")) as f:
            results.append((name, task, algo, json.load(f)))

    print(f"\nbench_learn, seed {args.seed}, {datetime.datetime.utcnow():%Y-%m-%d %H:%M} UTC, "
          f"extra flags: {' '.join(args.extra) or 'none'}")
    for name, task, algo, ev in results:
        cycle = "n/a" if ev["mean_cycle_time_s"] is None else f"{ev['mean_cycle_time_s']:.2f} s"
        label = f"{task} {algo}" + "".join(" " + f for f in RUN_FLAGS.get(name, []))
        line = (f"{label} seed {args.seed}: success {ev['success_rate']:.2f} over "
                f"{ev['eval_trials']} trials | {ev['env_transitions']} transitions "
                f"({ev['intervention_transitions']} intervened) | {ev['demo_transitions']} demo "
                f"transitions | wall {ev['wall_seconds']:.0f} s | cycle {cycle}")
        if algo == "rlpd":
            rate, budget, wall = TARGETS[task]
            met = (ev["success_rate"] >= rate and ev["env_transitions"] <= budget
                   and (wall is None or ev["wall_seconds"] <= wall))
            line += f" | target {'met' if met else 'NOT met'}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
