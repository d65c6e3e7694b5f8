"""Issue 16's teaching targets: each assignment graded in under a minute; each tutorial says
something at least every 10 seconds, and its quick mode (MINIHIL_QUICK=1) ends in under a minute.

Grading: ``python -m minihil.assignments check NAME`` for every assignment, one at a time, on the
repository's own code (the solutions: every check passes), timed from outside (wall time of the
whole command, Python start-up and imports included) and as the command reports it.

Tutorials: each ``tutorials/NN_*.py`` run as a student runs it, in a terminal: under a
pseudo-terminal, so that output arrives when the script writes it (line by line, as on a screen)
rather than in the blocks a pipe would buffer. The longest silence is the longest time between
two pieces of output (or from the start to the first, or from the last to the exit). Output goes
to a scratch folder (MINIHIL_TUTORIAL_OUT); DISPLAY is unset, as in CI.

    python benchmarks/bench_teaching.py [--only grading|tutorials] [--quick-only]

Prints one markdown table per part and exits 1 if a target is missed. Timings depend on the
machine's load: print ``uptime`` with them.
"""
import argparse
import os
import pty
import re
import select
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRADE_LIMIT_S = 60.0
SILENCE_LIMIT_S = 10.0
QUICK_LIMIT_S = 60.0


def grade_one(name):
    """-> (wall seconds, the seconds check reports, passed/total as printed)."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "minihil.assignments", "check", name], cwd=ROOT,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    m = re.search(rf"  {re.escape(name)}: (\d+)/(\d+) checks passed in ([\d.]+) s", done.stdout)
    if m is None:
        raise SystemExit(f"check {name} printed no result line (exit code {done.returncode}):\n"
                         f"{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return wall, float(m.group(3)), f"{m.group(1)}/{m.group(2)}"


def run_in_terminal(path, quick, out_dir):
    """Run one tutorial under a pseudo-terminal. -> (exit code, total s, longest silence s, when)."""
    env = dict(os.environ, MINIHIL_TUTORIAL_OUT=out_dir)
    env.pop("DISPLAY", None)
    if quick:
        env["MINIHIL_QUICK"] = "1"
    else:
        env.pop("MINIHIL_QUICK", None)
    leader, follower = pty.openpty()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, path], stdout=follower, stderr=follower, env=env, cwd=out_dir)
    os.close(follower)
    last, longest, at = t0, 0.0, 0.0
    while True:
        ready, _, _ = select.select([leader], [], [], 0.5)
        if ready:
            try:
                data = os.read(leader, 65536)
            except OSError:  # the child closed the terminal
                data = b""
            if not data:
                break
            now = time.perf_counter()
            if now - last > longest:
                longest, at = now - last, now - t0
            last = now
        elif proc.poll() is not None:
            break
    code = proc.wait()
    end = time.perf_counter()
    if end - last > longest:
        longest, at = end - last, end - t0
    os.close(leader)
    return code, end - t0, longest, at


def bench_grading(rows):
    from minihil import graders
    print("| assignment | result | wall s (command) | s (as check reports) |")
    print("|---|---|---|---|")
    ok = True
    for name in graders.ASSIGNMENTS:
        wall, reported, result = grade_one(name)
        ok &= wall < GRADE_LIMIT_S
        print(f"| `{name}` | {result} | {wall:.1f} | {reported:.1f} |", flush=True)
        rows.append(wall)
    print(f"\nall {len(rows)}: {sum(rows):.0f} s; slowest {max(rows):.1f} s (target: each < {GRADE_LIMIT_S:.0f} s): "
          f"{'met' if ok else 'MISSED'}\n")
    return ok


def bench_tutorials(quick_only):
    tutorials = sorted(f for f in os.listdir(os.path.join(ROOT, "tutorials")) if re.match(r"\d\d_.*\.py$", f))
    print("| tutorial | mode | exit | total s | longest silence s (ending at s) |")
    print("|---|---|---|---|---|")
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench_teaching_") as scratch:
        for name in tutorials:
            for quick in ([True] if quick_only else [True, False]):
                code, total, silence, at = run_in_terminal(os.path.join(ROOT, "tutorials", name), quick, scratch)
                ok &= code == 0 and silence <= SILENCE_LIMIT_S and (not quick or total < QUICK_LIMIT_S)
                print(f"| `{name}` | {'quick' if quick else 'full'} | {code} | {total:.1f} | {silence:.1f} ({at:.0f}) |",
                      flush=True)
    print(f"\ntargets: silence <= {SILENCE_LIMIT_S:.0f} s, quick mode < {QUICK_LIMIT_S:.0f} s, exit 0: "
          f"{'met' if ok else 'MISSED'}")
    return ok


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", choices=["grading", "tutorials"], help="one part only (default: both)")
    p.add_argument("--quick-only", action="store_true", help="tutorials in quick mode only")
    args = p.parse_args(argv)
    print(f"bench_teaching, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {os.getloadavg()[0]:.1f}\n")
    ok = True
    if args.only in (None, "grading"):
        ok &= bench_grading([])
    if args.only in (None, "tutorials"):
        ok &= bench_tutorials(args.quick_only)
    print(f"\nload at the end {os.getloadavg()[0]:.1f}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
