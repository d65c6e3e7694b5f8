# %% [markdown]
# # Tutorial 07: actor and learner as processes (HIL-SERL Section 3.2, Fig. 2)
#
# On the real robot, HIL-SERL runs two programs. The *actor* steps the robot at 10 Hz with a copy
# of the policy (and lets the human take over); the *learner* samples the demo and RL buffers and
# runs RLPD updates. They exchange only two kinds of messages: batches of transitions (actor ->
# learner) and parameter snapshots (learner -> actor). Because of that, the actor never waits for
# a gradient step: rendering, encoding and acting overlap with learning.
#
# This tutorial walks through
#
# 1. one frame on the wire: a message as `.npz` bytes with a type and a sequence number, and a
#    damaged frame being refused (nothing is ever unpickled);
# 2. counting once: acknowledgements, and why an actor keeps a batch until the learner's
#    checkpoint holds it;
# 3. a learner and two actors on this machine (`python -m minihil.learner`,
#    `python -m minihil.actor`), live; one actor is killed with SIGKILL, and the learner goes on;
# 4. what `--utd` means with processes: a cap, and the updates per transition it gave.
#
# The code is in `minihil/transport.py` (the wire), `minihil/roles.py` (the two roles) and
# `minihil/processes.py` (`python -m minihil.train --processes`, which starts and watches both).
# It takes under a minute on a 2-core laptop (29 s, 16 Dec 2026, at load 2); MINIHIL_QUICK=1
# shrinks the run to a few seconds.

# %%
import os
import secrets
import signal
import subprocess
import sys
import threading
import time

import numpy as np

import minihil  # noqa: F401  (headless defaults; import before anything that renders)
from minihil import metrics, runfolder, transport
from minihil.processes import free_port

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)

# %% [markdown]
# ## 1. One frame
#
# A TransitionBatch is a dict of arrays (`minihil/actor.py` lists its entries). `make_frame` adds
# a header (`frame/type`, `frame/protocol`, `frame/seq`, `frame/actor`) and writes it all as an
# uncompressed `.npz`; `read_frame` checks every member's header *before* reading any array, so
# a frame cannot claim more memory than its length, and object arrays are refused.

# %%
message = {"action": np.zeros((3, 6), np.float32), "reward": np.array([0, 0, 1], np.float32),
           "mask": np.array([1, 1, 0], np.float32), "done": np.array([0, 0, 1], bool),
           "intervened": np.array([0, 1, 0], bool)}
frame = transport.make_frame("batch", 7, message, actor="actor-0")
kind, seq, actor, back = transport.read_frame(frame)
print(f"{len(frame)} bytes -> type {kind!r}, seq {seq}, from {actor!r}, entries {sorted(back)}")
assert (kind, seq, actor) == ("batch", 7, "actor-0") and back["reward"].tobytes() == message["reward"].tobytes()
for damage, data in (("cut in half", frame[: len(frame) // 2]), ("not a frame", b"hello learner")):
    try:
        transport.read_frame(data)
    except transport.FrameError as e:
        print(f"{damage}: refused ({str(e)[:70]}...)")

# %% [markdown]
# ## 2. Counting once
#
# Batches of an actor are numbered 1, 2, 3, ... The learner counts batch `seq` only when it is the
# next one; a resend (after a lost acknowledgement) is acknowledged again but not counted. The
# learner *acknowledges* a batch when it has taken it into its buffers, and later says which
# batches are *saved* (in its checkpoint). An actor keeps every batch until it is saved: if the
# learner is killed, it restarts from its checkpoint, whose `state.json` records the last batch of
# each actor it holds, and the welcome frame tells each reconnecting actor where to resume, so the
# lost batches are sent again and none is counted twice.
#
# Question: why is "acknowledged" not enough to forget a batch? (What does a kill -9 of the
# learner lose?)

# %% [markdown]
# ## 3. A learner and two actors
#
# The learner gets the run's settings (the same flags as `python -m minihil.train`); the actors
# get them from the learner's welcome, so they only need its address. The key (HMAC challenge of
# `multiprocessing.connection`) goes through the environment, never the command line. We print
# the learner's progress lines as they come, kill actor-1 once a third of the budget is in, and
# watch the learner go on with actor-0 ("actors 1" in its lines).

# %%
steps = 200 if QUICK else 3000
port = free_port()
env = dict(os.environ, MINIHIL_AUTHKEY=secrets.token_hex(32), OPENBLAS_NUM_THREADS="1")
run_dir = os.path.join(OUT, f"processes-{time.strftime('%Y%m%d-%H%M%S')}")
settings = ["--task", "insert", "--obs", "state", "--num-qs", "2", "--utd", "0.5", "--steps", str(steps),
            "--demos", "2" if QUICK else "20", "--hidden", "32" if QUICK else "256",
            "--batch-size", "32" if QUICK else "256", "--learning-starts", "50" if QUICK else "100",
            "--log-every", "50" if QUICK else "500", "--checkpoint-every", "100" if QUICK else "1000",
            "--eval-trials", "1" if QUICK else "20", "--no-gif"]
learner = subprocess.Popen([sys.executable, "-m", "minihil.learner", "--listen", f"127.0.0.1:{port}",
                            "--run", run_dir, *settings], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
actors = [subprocess.Popen([sys.executable, "-m", "minihil.actor", "--learner", f"127.0.0.1:{port}",
                            "--id", f"actor-{i}", "--index", str(i)], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(2)]
lines = []


def echo():  # the learner's output, live
    for line in learner.stdout:
        lines.append(line.rstrip())
        if not line.startswith("minihil.transport"):
            print("  learner |", line.rstrip(), flush=True)


reader = threading.Thread(target=echo, daemon=True)
reader.start()
killed_at = None
try:
    deadline = time.time() + (240 if QUICK else 3600)
    while learner.poll() is None and time.time() < deadline:
        state = os.path.join(runfolder.checkpoint_path(run_dir), runfolder.STATE)
        at = runfolder.read_json(state)["counters"]["env_transitions"] if os.path.exists(state) else 0
        if killed_at is None and at >= steps // 3:
            actors[1].send_signal(signal.SIGKILL)  # no goodbye: the learner only sees silence
            killed_at = at
            print(f"  >>> killed actor-1 with SIGKILL at step {at}", flush=True)
        time.sleep(0.2)
finally:
    for p in [learner, *actors]:
        if p.poll() is None:
            p.terminate()
    for p in [learner, *actors]:
        p.wait(10)
    reader.join(5)
assert learner.returncode == 0, "\n".join(lines[-20:])
assert killed_at is not None and actors[1].returncode == -signal.SIGKILL
print(f"the learner finished its {steps} transitions after actor-1 died at step {killed_at}; "
      f"actor-0 exited with code {actors[0].returncode}")

# %% [markdown]
# Expected: progress lines with "actors 2", the kill, then lines with "actors 1" until the budget,
# and the learner's evaluation. actor-0 exits by itself (code 0): the learner's last frame to it
# is a *stop*.
#
# ## 4. Updates per transition
#
# With processes, `--utd` is a cap: the learner makes at most `utd` updates per transition it has
# taken in, and it takes a new batch in only once those updates are made, so the run keeps the
# ratio of the one-process loop while the actors step their envs at the same time. `learner.csv`
# records the ratio it reached in each interval (`updates_per_transition`).

# %%
rows = runfolder.read_rows(os.path.join(run_dir, runfolder.LEARNER), metrics.LEARNER_COLUMNS)
print("step   updates  updates/transition")
for r in rows:
    print(f"{int(r['step']):5d}  {int(r['updates']):7d}  {r['updates_per_transition']:.2f}")
assert rows[-1]["step"] == steps and rows[-1]["updates"] <= 0.5 * steps  # never more than the cap

# %% [markdown]
# Expected output: updates/transition about 0.4 in the first interval (the learner waits for
# `--learning-starts` transitions before its first update), then 0.50 in every later one, which
# is the cap `--utd 0.5` (seed 0, 16 Dec 2026: 0.39, then 0.50 five times; 1,448 updates for
# 3,000 transitions).

# %% [markdown]
# Questions for the reader:
#
# 1. Start the two roles by hand in two terminals, the actor first: what does it print while no
#    learner listens, and what happens when the learner comes up?
# 2. Kill the learner (`kill -9`) in the middle of a run and start it again with the same
#    `--listen` and `--run`: where does it resume, and what do the actors do meanwhile?
# 3. Run `python -m minihil.train ... --processes --actor-lead 100000`: the actors never wait.
#    What happens to `updates_per_transition`, and to the policy version the actors act with?
