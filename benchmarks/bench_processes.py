"""Actor and learner as processes (issue 11): actor throughput with N actors, and the side by side.

    python benchmarks/bench_processes.py throughput              # N = 1, 2, 4 actors, insert from state
    python benchmarks/bench_processes.py side-by-side            # flip from pixels, train's default budget
    python benchmarks/bench_processes.py side-by-side --steps 3000 --eval-trials 20   # a small budget

throughput: ``python -m minihil.learner`` and N ``python -m minihil.actor`` on 127.0.0.1 (insert,
state observations, 2 critics). First with no updates (``--learning-starts`` above the budget), so
the transitions/s at the learner are what the actors deliver; then at ``--utd 0.5``, where the
learner's updates set the pace: its updates/s, and the transitions/s that pace allows. Rates are
measured between the first and the last checkpoint the learner writes (demos and start-up left out).

side-by-side: ``python -m minihil.train --task flip`` (the default: pixels, the classifier reward)
in one process, then the same with ``--processes``, one after the other, same seed: wall time,
success over the evaluation trials, updates per transition. Target (issue 11): the processes run
at <= 0.6x the one-process wall time, with success >= 0.95 over 100 trials, at the same budget as
the one-process loop of the default command: ``--steps`` defaults to the budget that
``python -m minihil.train --task flip`` resolves to (``settings.resolve``: under the default
``--preset laptop``, ``settings.LAPTOP_STEPS``' pixel budget for flip).

Every result is printed and appended, with the command, the UTC time and the load average, to
``--out`` (a JSON-lines file). Run it on a quiet machine: the figures are wall times.
"""
import argparse
import datetime
import json
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from minihil import runfolder, settings  # noqa: E402
from minihil.processes import end, free_port  # noqa: E402

STATE = ["--task", "insert", "--obs", "state", "--num-qs", "2", "--demos", "5", "--eval-trials", "0", "--no-gif"]


def load() -> float:
    return os.getloadavg()[0]


def record(out: str, entry: dict) -> None:
    entry = {"date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S"), **entry}
    print(json.dumps(entry), flush=True)
    with open(out, "a") as f:
        f.write(json.dumps(entry) + "\n")


def counters(run_dir: str) -> dict:
    try:
        return runfolder.read_json(os.path.join(runfolder.checkpoint_path(run_dir), runfolder.STATE))["counters"]
    except (ValueError, OSError):
        return {}


def throughput(n_actors: int, steps: int, utd: float, learning_starts: int, folder: str) -> dict:
    """Transitions/s and updates/s at the learner between its first and last checkpoint."""
    run_dir, port = os.path.join(folder, f"n{n_actors}-utd{utd}-starts{learning_starts}"), free_port()
    env = dict(os.environ, MINIHIL_AUTHKEY=secrets.token_hex(32), OPENBLAS_NUM_THREADS="1")
    flags = STATE + ["--steps", str(steps), "--utd", str(utd), "--learning-starts", str(learning_starts),
                     "--checkpoint-every", str(steps // 5), "--log-every", str(steps // 5)]
    learner = subprocess.Popen([sys.executable, "-m", "minihil.learner", "--listen", f"127.0.0.1:{port}",
                                "--run", run_dir, *flags], env=env, stdout=subprocess.DEVNULL)
    actors = [subprocess.Popen([sys.executable, "-m", "minihil.actor", "--learner", f"127.0.0.1:{port}",
                                "--id", f"actor-{i}", "--index", str(i)], env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL) for i in range(n_actors)]
    first = last = None
    try:
        while learner.poll() is None:
            c = counters(run_dir)
            if c.get("env_transitions", 0) > 0:
                point = (time.time(), c["env_transitions"], c["updates"])
                first = first if first is not None and first[1] > 0 else point
                if last is None or point[1] > last[1]:
                    last = point
            time.sleep(0.05)
    finally:
        end([learner, *actors])
    if learner.returncode != 0 or first is None or last is None or last[1] <= first[1]:
        raise RuntimeError(f"the learner exited with {learner.returncode}; no rate measured ({run_dir})")
    dt = last[0] - first[0]
    return {"actors": n_actors, "utd": utd, "transitions_per_s": (last[1] - first[1]) / dt,
            "updates_per_s": (last[2] - first[2]) / dt, "updates_per_transition": last[2] / last[1]}


def train_default_steps(task: str = "flip") -> int:
    """The transitions ``python -m minihil.train --task TASK`` runs when ``--steps`` is not given."""
    return settings.resolve(settings.TrainConfig(task=task, out="unused")).steps


def side_by_side(args, folder: str) -> list:
    results = []
    for mode in ("one-process", "processes"):
        run_dir = os.path.join(folder, mode)
        command = [sys.executable, "-m", "minihil.train", "--task", "flip", "--seed", str(args.seed),
                   "--steps", str(args.steps), "--eval-trials", str(args.eval_trials), "--no-gif", "--out", run_dir]
        command += ["--processes", "--actors", str(args.actors)] if mode == "processes" else []
        before = load()
        start = time.time()
        subprocess.run(command, check=True)
        summary = runfolder.read_json(os.path.join(run_dir, runfolder.EVAL), "eval.json")
        results.append({"mode": mode, "command": " ".join(command[1:]), "wall_s": time.time() - start,
                        "train_wall_s": summary["wall_seconds"], "success": summary["success_rate"],
                        "eval_trials": summary["eval_trials"], "transitions": summary["env_transitions"],
                        "updates_per_transition": summary["updates"] / max(1, summary["env_transitions"]),
                        "load_before": before, "load_after": load()})
    results.append({"mode": "ratio", "wall": results[1]["wall_s"] / results[0]["wall_s"],
                    "train_wall": results[1]["train_wall_s"] / results[0]["train_wall_s"]})
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=("throughput", "side-by-side"))
    parser.add_argument("--steps", type=int, default=None,
                        help=f"throughput: 3000; side-by-side: train's default for flip ({train_default_steps()})")
    parser.add_argument("--actors", type=int, default=1, help="side-by-side: actor processes")
    parser.add_argument("--eval-trials", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="bench_processes.jsonl", help="JSON lines appended here")
    parser.add_argument("--keep", action="store_true", help="keep the run folders")
    parser.add_argument("--only-updates", action="store_true", help="throughput: only the pass with updates")
    args = parser.parse_args(argv)
    folder = tempfile.mkdtemp(prefix="bench_processes-")
    try:
        if args.what == "throughput":
            steps = args.steps or 3000
            passes = ((0.5, 10 * steps), (0.5, 100)) if not args.only_updates else ((0.5, 100),)
            for utd, starts in passes:
                for n in (1, 2, 4):
                    before = load()
                    r = throughput(n, steps, utd, starts, folder)
                    record(args.out, {"bench": "throughput", "updates": starts < steps, "steps": steps, **r,
                                      "load_before": before, "load_after": load()})
        else:
            args.steps = args.steps or train_default_steps()
            for r in side_by_side(args, folder):
                record(args.out, {"bench": "side-by-side", "steps": args.steps, "seed": args.seed, **r})
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
