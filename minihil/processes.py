"""``python -m minihil.train --processes [--actors N]``: the learner and N actors as OS processes.

The command becomes a supervisor: it starts ``python -m minihil.learner`` and N
``python -m minihil.actor`` on 127.0.0.1 (a free port, a fresh random key in their environment,
never on a command line), watches them, and

* restarts a learner that dies (a crash, a kill -9) from its last checkpoint, buffers included,
  on the same port: the actors reconnect and send again what that checkpoint does not hold;
* restarts an actor that dies, with new random streams (``--life``); the learner goes on meanwhile;
  but an actor the learner refused (a batch it cannot take, exit code ``transport.REFUSED_EXIT``)
  ends the run, saying so: a restarted one would send the same; so does an actor whose person's
  viewer went away (``viewer.VIEWER_GONE_EXIT``): a restarted one would open a window for nobody;
* gives up, saying so, after ``MAX_RESTARTS`` restarts of one process, or when the learner dies
  before its first checkpoint;
* on Ctrl-C, on an error, and when the run is over, ends every child (SIGTERM, then SIGKILL after
  a few seconds); on Linux the children also get SIGTERM if the supervisor itself is killed
  (``PR_SET_PDEATHSIG``), so no orphan keeps running.

The learner writes the run folder (progress lines, metrics, checkpoints, evaluation) exactly as
the one-process command does; the supervisor returns its eval.json.
"""
import ctypes
import dataclasses
import os
import secrets
import signal
import socket
import subprocess
import sys
import time

from minihil import runfolder, transport
from minihil.loop import TrainingStopped
from minihil.settings import PEOPLE, RESUMABLE, TrainConfig
from minihil.viewer import VIEWER_GONE_EXIT, check_display

MAX_RESTARTS = 3     # restarts of one child before the supervisor gives up
STOP_GRACE_S = 5.0   # how long a child may take to exit after SIGTERM


def free_port(host: str = transport.DEFAULT_HOST) -> int:
    """A port no one listens on now (the learner binds it again with SO_REUSEADDR, and keeps it
    across its restarts, so that the actors find it again)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def flags(cfg: TrainConfig, names) -> list:
    """``--name value`` for the given settings of ``cfg`` (bools as --name / --no-name; None left out)."""
    out = []
    for name in names:
        value, flag = getattr(cfg, name), "--" + name.replace("_", "-")
        if isinstance(value, bool):
            out.append(flag if value else "--no-" + name.replace("_", "-"))
        elif value is not None:
            out += [flag, str(value)]
    return out


def learner_flags(cfg: TrainConfig, new: bool) -> list:
    """The settings the learner is started with: all that differ from the defaults for a new run,
    only those ``--resume`` may change to continue one (its restarts, or ``train --resume``)."""
    if new:
        default = TrainConfig()
        names = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("out", "resume")
                 and getattr(cfg, f.name) != getattr(default, f.name)]
    else:
        names = sorted(RESUMABLE - {"resume"})
    return flags(cfg, names)


def _die_with_parent():  # (runs in the child, before exec)
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: Ctrl-C and the supervisor's finally still end the children


def spawn(args: list, env: dict) -> subprocess.Popen:
    """``python -m <args>`` as a child; its output goes where ours goes."""
    return subprocess.Popen([sys.executable, "-m", *args], env=env,
                            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)


def describe(code: int) -> str:
    if code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"exit code {code}"


def end(children, grace: float = STOP_GRACE_S) -> None:
    """SIGTERM to every child still running, SIGKILL to those still there after ``grace`` s."""
    alive = [p for p in children if p.poll() is None]
    for p in alive:
        p.terminate()
    deadline = time.monotonic() + grace
    for p in alive:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def has_checkpoint(run_dir: str) -> bool:
    return os.path.isdir(runfolder.checkpoint_path(run_dir))


def supervise(cfg: TrainConfig, poll_s: float = 0.2) -> dict:
    """Run the resolved ``cfg`` as a learner and ``cfg.actors`` actor processes; returns eval.json's
    dict (the checkpoint's counters with ``eval_trials`` 0). TrainingStopped when a child cannot go on."""
    run_dir = cfg.resume or cfg.out
    if cfg.human in PEOPLE:  # the actors open a viewer each: say now if none can (not per restart)
        check_display()
    address = f"{transport.DEFAULT_HOST}:{free_port()}"
    env = dict(os.environ, **{transport.AUTHKEY_ENV: secrets.token_hex(32)})  # the children's key
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")  # one BLAS thread each: the processes share the cores
    new = not os.path.isfile(os.path.join(run_dir, runfolder.CONFIG)) or cfg.overwrite

    def learner_args(first: bool) -> list:
        return ["minihil.learner", "--listen", address, "--run", run_dir] + learner_flags(cfg, new and first)

    def actor_args(i: int, life: int) -> list:
        return ["minihil.actor", "--learner", address, "--id", f"actor-{i}", "--index", str(i), "--life", str(life)]

    print(f"train: --processes: a learner and {cfg.actors} actor(s) on {address}", flush=True)
    # the learner's BLAS threads: the cores its actors leave idle (--learner-threads)
    learner_env = dict(env, **{var: str(cfg.learner_threads) for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")})
    learner = spawn(learner_args(True), learner_env)
    actors = {i: spawn(actor_args(i, 0), env) for i in range(cfg.actors)}
    lives, learner_restarts = {i: 0 for i in actors}, 0
    try:
        while True:
            code = learner.poll()
            if code == 0:
                break
            if code is not None:
                if learner_restarts >= MAX_RESTARTS or not has_checkpoint(run_dir) or code == 1:
                    why = ("it stopped with a message (above)" if code == 1 else
                           f"{learner_restarts} restarts already" if learner_restarts >= MAX_RESTARTS else
                           "it had written no checkpoint yet")
                    raise TrainingStopped(f"the learner process ended with {describe(code)}; not restarted: {why}. "
                                          f"Its output is above; {run_dir} keeps its last checkpoint, if any "
                                          f"(continue with --resume {run_dir})")
                learner_restarts += 1
                print(f"train: the learner process ended with {describe(code)}; restarting it from its checkpoint "
                    f"({learner_restarts}/{MAX_RESTARTS}); the actors reconnect", flush=True)
                learner = spawn(learner_args(False), learner_env)
            for i, p in actors.items():
                code = p.poll()
                if code is None or code == 0:  # (0: the learner ended the run for it)
                    continue
                if code == transport.REFUSED_EXIT:  # its restart would send the learner the same again
                    raise TrainingStopped(f"actor-{i} ended with exit code {code}: the learner refused it (its "
                                          f"last lines above say why); not restarted. {run_dir} keeps its last "
                                          f"checkpoint, if any (continue with --resume {run_dir})")
                if code == VIEWER_GONE_EXIT:  # a person's viewer went away: the run needs that person
                    raise TrainingStopped(f"actor-{i}'s viewer was closed (its last lines above say how); not "
                                          f"restarted. {run_dir} keeps its last checkpoint, if any (continue "
                                          f"with --resume {run_dir})")
                if lives[i] >= MAX_RESTARTS:
                    if all(q.poll() is not None for q in actors.values()):
                        raise TrainingStopped(f"every actor process has died (actor-{i}: {describe(code)}, "
                                              f"{MAX_RESTARTS} restarts); the learner has no one to learn from")
                    continue
                lives[i] += 1
                print(f"train: actor-{i} ended with {describe(code)}; restarting it ({lives[i]}/{MAX_RESTARTS}); "
                    f"the learner goes on with the others", flush=True)
                actors[i] = spawn(actor_args(i, lives[i]), env)
            time.sleep(poll_s)
    except KeyboardInterrupt:
        raise TrainingStopped(f"interrupted; {run_dir} keeps its last checkpoint (continue with --resume {run_dir})") from None
    finally:
        deadline = time.monotonic() + STOP_GRACE_S  # actors told to stop exit by themselves
        while any(p.poll() is None for p in actors.values()) and time.monotonic() < deadline and learner.poll() == 0:
            time.sleep(0.05)
        end([learner, *actors.values()])
    if cfg.eval_trials:
        return runfolder.read_json(os.path.join(run_dir, runfolder.EVAL), "eval.json")
    return runfolder.read_json(os.path.join(runfolder.checkpoint_path(run_dir), runfolder.STATE))["counters"]
