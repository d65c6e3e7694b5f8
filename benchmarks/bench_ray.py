"""Throughput on Ray: transitions/s at the learner with 1, 2, ... Ray actors, against the
one-process loop on the same settings (minihil/ray_roles.py, minihil/ray_cluster.py; needs pip install -e '.[ray]').

For each N the learner and N actors run on a local Ray instance (one logical CPU each) and the
rate is the budget over the learner's serving time (from its first snapshot to its last batch:
demos, Ray's start-up and the evaluation are left out). The one-process rate is the budget over
the run's training wall time minus the demos' (``loop.learn`` alone is not timed apart), so it
is a slight underestimate. Two settings: ``--updates off`` (no update at all, the actors' rate:
what N actors can feed) and ``on`` (small networks' updates: the learner's share).

    python benchmarks/bench_ray.py [--actors 1 2] [--steps 3000] [--updates off on] [--seed 0] [--send-every 10]
"""
import argparse
import os
import sys
import tempfile
import time

from minihil import ray_cluster, ray_roles, settings, train

TINY = ["--task", "flip", "--obs", "state", "--demos", "2", "--eval-trials", "0", "--no-gif"]
# on: small networks (two 32-wide layers, batches of 32, 0.5 updates per transition), so that the
# learner's updates cost about as much as the actors' steps on this 2-core machine
UPDATES = {"off": ["--learning-starts", "1000000000"], "on": ["--hidden", "32", "--batch-size", "32", "--utd", "0.5"]}


def one_process(argv, out):
    t = time.time()
    summary = train.train(settings.resolve(settings.parse_args(argv + ["--out", out])[0]), argv)
    return summary, time.time() - t


def on_ray(ray, argv, out, n):
    cfg = settings.resolve(settings.parse_args(argv + ["--out", out])[0])
    driver = ray_cluster.Driver(ray, cfg, argv, n, timeout=120.0, restarts=0, log=lambda *a, **k: None)
    try:
        summary = driver.wait()
        _, message = driver.status()
        return summary, float(message["serve_seconds"]), driver.events
    finally:
        driver.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--updates", nargs="+", default=["off", "on"], choices=sorted(UPDATES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--send-every", type=int, default=10, help="transitions per message (train's --send-every)")
    args = p.parse_args()
    ray = ray_roles.import_ray()
    ray.init(address="local", num_cpus=max(args.actors) + 1, include_dashboard=False, log_to_driver=False)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load average {os.getloadavg()[0]:.1f}, "
          f"{os.cpu_count()} cores; flip --obs state, {args.steps} transitions, seed {args.seed}, "
          f"--send-every {args.send_every}")
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.updates:
            argv = TINY + UPDATES[mode] + ["--steps", str(args.steps), "--seed", str(args.seed),
                                           "--send-every", str(args.send_every)]
            summary, _ = one_process(argv, os.path.join(tmp, f"one-{mode}"))
            print(f"updates {mode:3s} | one process      | {args.steps / summary['wall_seconds']:7.1f} transitions/s "
                  f"| {summary['updates']} updates | load {os.getloadavg()[0]:.1f}", flush=True)
            for n in args.actors:
                summary, serve, events = on_ray(ray, argv, os.path.join(tmp, f"ray{n}-{mode}"), n)
                print(f"updates {mode:3s} | Ray, {n} actor(s)  | {args.steps / serve:7.1f} transitions/s "
                      f"| {summary['updates']} updates | load {os.getloadavg()[0]:.1f}"
                      + (f" | {events}" if events else ""), flush=True)
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
