"""A person in the loop, measured: keyboard latency and viewer frames/s while training runs.

Runs ``python -m minihil.train --human keyboard`` in this process, on the X display in DISPLAY
(or on a private Xvfb when DISPLAY is unset), and while it trains:

- latency: a sender thread takes over (Enter) and then taps Up or Down every ``--gap`` s through
  xdotool, noting ``time.perf_counter()`` just before each send. ``KeyboardHuman.key_log`` notes
  when each press reached the viewer's key callback and when the env step that uses it began.
  Latency = that step's start - the send (xdotool's own start-up included). Target: at most one
  control step, 100 ms (the next step is at most 100 ms away at real time).
  ``callback_to_step_ms`` is minihil's own share (key callback -> the step that uses the key);
  ``callback_delay_ms`` is xdotool's and the X server's (send -> callback).
- frames/s: an XDamage counter (ctypes on libX11 and libXdamage, no extra package) counts the
  frames the viewer's window presents to the X server (at most one per 2 ms poll), over the
  seconds between the takeover and the end of training. Target: at least 30.

    python benchmarks/bench_teleop.py [--steps 300] [--presses 30] [--gap 0.33] [--seed 0]

The figures, the command, the UTC time and the load average are printed and saved as JSON.
"""
import os
import shutil
import subprocess
import sys
import tempfile

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as train.py, before numpy
    os.environ.setdefault(_var, "1")

if not os.environ.get("DISPLAY"):  # before minihil picks MUJOCO_GL: start our own X server
    if not (shutil.which("Xvfb") and shutil.which("xdotool")):
        sys.exit("bench_teleop needs a display, or Xvfb and xdotool (apt-get install -y xvfb xdotool)")
    _read, _write = os.pipe()
    _XVFB = subprocess.Popen(["Xvfb", "-displayfd", str(_write), "-screen", "0", "640x480x24", "-nolisten", "tcp"],
                             pass_fds=(_write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(_write)
    import atexit
    atexit.register(_XVFB.kill)  # also when the benchmark fails
    _text = b""
    while not _text.endswith(b"\n"):
        _text += os.read(_read, 32)
    os.environ["DISPLAY"] = ":" + _text.decode().strip()
os.environ.setdefault("MUJOCO_GL", "glfw")

import ctypes  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from minihil import cli, train, wiring  # noqa: E402


@dataclasses.dataclass
class Settings:
    steps: int = 300
    """online env steps of the training run (insert, state, the default RLPD agent, utd 1)"""
    presses: int = 30
    """axis key taps whose latency is measured"""
    gap: float = 0.33
    """seconds between taps (not a multiple of the 0.1 s control step, so taps land all over a step)"""
    learning_starts: int = 100
    """online steps before the first update (more than --steps: no updates, the floor of the machine)"""
    num_qs: int = 10
    """critics (10: RLPD's default with state; 2: the official HIL-SERL code's)"""
    seed: int = 0
    """training seed"""
    out: str = "bench_teleop.json"
    """where the figures go (JSON)"""


class DamageCounter(threading.Thread):
    """Counts the frames an X window presents (XDamage events, re-armed after each)."""

    def __init__(self, window: int):
        super().__init__(daemon=True)
        x11, xd = ctypes.CDLL("libX11.so.6"), ctypes.CDLL("libXdamage.so.1")
        x11.XOpenDisplay.restype = ctypes.c_void_p
        x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
        for f in (x11.XPending, x11.XFlush):
            f.argtypes = [ctypes.c_void_p]
        x11.XNextEvent.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        xd.XDamageQueryExtension.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        xd.XDamageCreate.restype = ctypes.c_ulong
        xd.XDamageCreate.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int]
        xd.XDamageSubtract.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
        # The window goes away when training ends; an X error would then end the process.
        handler_type = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)
        self._handler = handler_type(lambda display, error: 0)
        x11.XSetErrorHandler(self._handler)
        self.x11, self.xd = x11, xd
        self.dpy = x11.XOpenDisplay(os.environ["DISPLAY"].encode())
        base, err = ctypes.c_int(), ctypes.c_int()
        if not xd.XDamageQueryExtension(self.dpy, ctypes.byref(base), ctypes.byref(err)):
            raise RuntimeError("the X server has no DAMAGE extension")
        self.notify = base.value  # XDamageNotify is event 0 of the extension
        self.damage = xd.XDamageCreate(self.dpy, window, 3)  # XDamageReportNonEmpty
        self.times, self.stop = [], False

    def run(self):
        event = ctypes.create_string_buffer(192)  # an XEvent (a union of 24 longs)
        while not self.stop:
            seen = False
            while self.x11.XPending(self.dpy):
                self.x11.XNextEvent(self.dpy, event)
                seen |= ctypes.c_int.from_buffer(event).value == self.notify
            if seen:
                self.times.append(time.perf_counter())
                self.xd.XDamageSubtract(self.dpy, self.damage, 0, 0)
                self.x11.XFlush(self.dpy)
            time.sleep(0.002)

    def close(self):
        """Stops counting and closes the X connection, before the X server goes away (Xlib would
        otherwise end the process with exit code 1 when the benchmark kills its Xvfb)."""
        self.stop = True
        self.join(timeout=1.0)
        self.x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
        self.x11.XCloseDisplay(self.dpy)


def xdotool(*args) -> str:
    return subprocess.run(["xdotool", *args], capture_output=True, text=True, timeout=10).stdout


def sender(s: Settings, log: dict, humans: list):
    """Takes over, then taps; notes the send times and starts the frame counter."""
    while not (found := xdotool("search", "--name", "MuJoCo").split()):
        time.sleep(0.05)
    win = found[0]
    log["counter"] = DamageCounter(int(win))
    log["counter"].start()
    # The window opens before the demos are collected; a key sent then waits for the online phase
    # (it measured about 1 s of "latency" for the first presses). Start once the actor steps.
    deadline = time.perf_counter() + 120.0
    while not (humans and humans[0].last_step is not None) and time.perf_counter() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)
    log["sent"].append(time.perf_counter())
    xdotool("key", "--window", win, "Return")
    log["takeover"] = time.perf_counter()
    for i in range(s.presses):
        time.sleep(s.gap)
        log["sent"].append(time.perf_counter())
        xdotool("key", "--window", win, "Up" if i % 2 == 0 else "Down")


def main(argv=None):
    s = cli.parse_dataclass(Settings, argv, prog="python benchmarks/bench_teleop.py",
                            description=__doc__.split("\n")[0])
    run_dir = tempfile.mkdtemp(prefix="bench_teleop-")
    cfg = train.TrainConfig(task="insert", obs="state", human="keyboard", steps=s.steps, seed=s.seed,
                            learning_starts=s.learning_starts, num_qs=s.num_qs, eval_trials=1, gif=False, out=os.path.join(run_dir, "run"))
    log = {"sent": []}
    humans = []
    make_human = wiring.make_human

    def keep(cfg_, rngs, env=None):  # the run's KeyboardHuman, to read its key_log afterwards
        humans.append(make_human(cfg_, rngs, env))
        return humans[-1]

    wiring.make_human = keep  # (build_run finds make_human in minihil.wiring)
    thread = threading.Thread(target=sender, args=(s, log, humans), daemon=True)
    thread.start()
    t0 = time.perf_counter()
    summary = train.train(cfg, argv=[])
    t_end = time.perf_counter()
    thread.join(timeout=5)
    counter = log["counter"]
    counter.close()
    key_log = humans[0].key_log
    n = min(len(key_log), len(log["sent"]))
    sent = np.array(log["sent"][:n])
    callback = np.array([k[0] for k in key_log[:n]])
    applied = np.array([k[1] for k in key_log[:n]])
    latency_ms = (applied - sent) * 1e3
    frames = np.array(counter.times)
    t_last = humans[0].last_step  # the actor's last step: the end of the online phase
    window = frames[(frames >= log["takeover"]) & (frames <= t_last)]
    fps = len(window) / max(t_last - log["takeover"], 1e-9)
    result = {
        "command": " ".join(["python", "benchmarks/bench_teleop.py"] + (sys.argv[1:] if argv is None else argv)),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "load_average": os.getloadavg(), "display": os.environ["DISPLAY"], "settings": dataclasses.asdict(s),
        "presses_sent": len(log["sent"]), "presses_seen": len(key_log),
        "latency_ms": {"median": float(np.median(latency_ms)), "p90": float(np.percentile(latency_ms, 90)),
                       "max": float(latency_ms.max()), "within_100ms": float(np.mean(latency_ms <= 100.0))},
        "callback_delay_ms": {"median": float(np.median((callback - sent) * 1e3)),
                              "max": float(((callback - sent) * 1e3).max())},
        # minihil's own share: from the viewer's key callback to the start of the step that uses
        # the key. At most one control step (100 ms at real time) means the key acts in the very
        # next step; the rest of latency_ms is xdotool's start-up and the X server, which a
        # physical keyboard does not have.
        "callback_to_step_ms": {"median": float(np.median((applied - callback) * 1e3)),
                                "max": float(((applied - callback) * 1e3).max()),
                                "within_one_step": float(np.mean((applied - callback) <= 0.1))},
        "per_press_ms": {"send_to_step": [round(float(x), 1) for x in latency_ms],
                         "callback_to_step": [round(float(x), 1) for x in (applied - callback) * 1e3]},
        "viewer_fps_while_training": fps,
        "train_seconds": t_end - t0, "online_seconds_after_takeover": t_last - log["takeover"],
        "intervention_transitions": summary["intervention_transitions"], "updates": summary["updates"],
    }
    with open(s.out, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps(result, indent=2))
    shutil.rmtree(run_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    code = main()
    if "_XVFB" in globals():
        # Xlib ends a process whose X server dies under an open connection (GLFW's, which the
        # viewer never closes) with exit code 1, so this process leaves first and a detached
        # child stops its Xvfb a second later.
        sys.stdout.flush()
        sys.stderr.flush()
        subprocess.Popen(["sh", "-c", f"sleep 1; kill {_XVFB.pid}"], start_new_session=True)
        os._exit(code)
    sys.exit(code)
