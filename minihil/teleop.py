"""``python -m minihil.teleop``: a person drives the robot in the MuJoCo viewer (HIL-SERL Section 3.4).

    python -m minihil.teleop --task insert --demos 20 --out demos.npz     # record demonstrations
    python -m minihil.train --task insert --obs state --demos-from demos.npz --human keyboard

In the paper a person records the 20 demonstrations and, during training, takes over the robot
when the policy goes wrong. This module is that person's side:

- ``Viewer``: the MuJoCo viewer in passive mode on the env's own model and data, a queue of key
  presses (the viewer's key callback reports presses only, as GLFW codes; ``minihil.keymap``
  turns them into actions), the key map and a status line drawn over the scene;
- ``record``: the command above. Enter starts recording from a fresh start state, the keys drive
  the robot at 10 steps/s (real time; '-' and '=' give slow motion), an episode ends on success,
  at the time limit, on Enter (kept) or on F9 (discarded). The demos are saved after every kept
  episode (``minihil.demos``: a ``ReplayBuffer`` file with the episodes' seeds and the provenance,
  which ``train --demos-from`` replays in the training env);
- ``KeyboardHuman`` (and ``SpaceMouseHuman``): the ``minihil.hil.Human`` protocol. The viewer
  shows the policy acting; Enter takes over and gives back; while a person has control their
  action is executed and routed as an intervention (demo + RL buffer) by the unchanged loop.
"""
import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)

import atexit
import datetime
import getpass
import os
import queue
import re
import sys
import threading
import time
import typing
from collections import deque
from dataclasses import dataclass

import numpy as np

from minihil import cli, keymap
from minihil.actor import EVAL_SEED_BASE  # start states are drawn below it: training seeds
from minihil.demos import load_demos, save_demos

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)  # the paces '-' and '=' step through (x real time)


def base_env(env):
    """The ``minihil.env.Env`` inside wrappers (each wrapper keeps the wrapped env as ``.env``)."""
    while not hasattr(env, "model") and hasattr(env, "env"):
        env = env.env
    if not (hasattr(env, "model") and hasattr(env, "data")):
        raise ValueError(f"{type(env).__name__} holds no MuJoCo model and data to show")
    return env


# ----------------------------------------------------------------------------------------------
# X errors: a window destroyed under the viewer, or a lost X server, ends it with a message

X_ERROR_NAMES = {3: "BadWindow", 4: "BadPixmap", 8: "BadMatch", 9: "BadDrawable", 13: "BadGC"}
X_LOST_GRACE_S = 3.0  # after a lost X server: how long the env's thread has to stop with its message


class ViewerGone(RuntimeError):
    """The viewer's window or its X server went away; the message says what is kept on disk."""


class XWatch:
    """Records what Xlib reports about the viewer's X connection, instead of ending the process.

    Xlib's default handlers print "X Error of failed request: ..." and call ``exit(1)`` from inside
    GLFW (in the viewer's thread), so Python never hears of it. Two cases:

    - an X error (``on_error``; the window was destroyed without the window manager's close, e.g.
      ``xdotool windowclose``; GLFW then draws into a window that is gone): recorded, and Xlib goes
      on. The thread that steps the env sees it at its next viewer call (``Viewer.ended``) and stops
      with its message; GLFW's own later errors (up to the window's destruction) are only counted.
    - the connection is lost (``on_io_error``; the X server ended, or ``xkill``): Xlib ends the process
      when the handler returns, and GLFW cannot go on without a connection. So the handler holds the
      viewer's thread while the env's thread stops through its usual error path (``Viewer.ended``
      says so; at exit ``end_if_lost`` skips GLFW's teardown on the dead connection); if that has
      not happened within ``grace`` seconds, it prints the message and ends the process itself.

    ``kept`` (set by the viewer's owner) returns what is safe on disk, for that last message.
    """

    def __init__(self, display: str = "", grace: float = X_LOST_GRACE_S, exit=os._exit):
        self.display, self.grace, self._exit = display, grace, exit
        self.error = None      # (error code, request major, minor) of the first X error
        self.errors = 0        # X errors seen since the viewer opened
        self.lost = False      # the connection to the X server is gone
        self.reported = False  # the env's thread has raised ViewerGone for it
        self.kept = lambda: ""

    def reset(self) -> None:
        """A new viewer window: forget the last one's errors."""
        self.error, self.errors = None, 0

    def on_error(self, code: int, request: int, minor: int) -> int:
        if self.error is None:
            self.error = (int(code), int(request), int(minor))
        self.errors += 1
        return 0  # (Xlib ignores the value)

    def on_io_error(self) -> None:
        self.lost = True
        end = time.monotonic() + self.grace
        while time.monotonic() < end:  # (sleeps release the GIL: the env's thread runs)
            time.sleep(0.05)
        self.end_if_lost()

    def reason(self):
        """What went wrong, in words; None while nothing has."""
        if self.lost:
            return (f"the connection to the X server (DISPLAY={self.display}) was lost: the X server ended, "
                    f"or the viewer's window was killed (xkill, xdotool windowkill)")
        if self.error is not None:
            code, major, minor = self.error
            return (f"the viewer window is gone (X error {X_ERROR_NAMES.get(code, f'code {code}')} on request "
                    f"{major}.{minor}): it was destroyed without the window manager's close (xdotool "
                    f"windowclose, or no window manager running)")
        return None

    def end_if_lost(self) -> None:
        """After a lost connection: end the process now (exit code 1), with the message if the env's
        thread has not given it; GLFW's teardown would wait on the dead connection."""
        if not self.lost:
            return
        if not self.reported:
            kept = self.kept()
            print(f"minihil: {self.reason()}; {kept}" if kept else f"minihil: {self.reason()}",
                  file=sys.stderr, flush=True)
        sys.stdout.flush()
        sys.stderr.flush()
        self._exit(1)


_X = {}  # the installed XWatch and the ctypes callbacks Xlib holds (kept alive for the process)


def watch_x():
    """The process's XWatch, installing its handlers into Xlib on the first call; None where the
    viewer does not run on X (macOS, Wayland only, no display) or there is no libX11."""
    if "watch" in _X:
        return _X["watch"]
    _X["watch"] = None
    if not (sys.platform.startswith("linux") and os.environ.get("DISPLAY")):
        return None
    import ctypes
    try:
        xlib = ctypes.CDLL("libX11.so.6")  # the library GLFW loads: the handlers are its globals
    except OSError:
        return None

    class XErrorEvent(ctypes.Structure):  # Xlib.h
        _fields_ = [("type", ctypes.c_int), ("display", ctypes.c_void_p), ("resourceid", ctypes.c_ulong),
                    ("serial", ctypes.c_ulong), ("error_code", ctypes.c_ubyte),
                    ("request_code", ctypes.c_ubyte), ("minor_code", ctypes.c_ubyte)]

    watch = XWatch(os.environ["DISPLAY"])
    on_error = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(XErrorEvent))(
        lambda _, e: watch.on_error(e.contents.error_code, e.contents.request_code, e.contents.minor_code))
    on_io_error = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p)(lambda _: watch.on_io_error() or 0)
    xlib.XSetErrorHandler.argtypes = [type(on_error)]
    xlib.XSetIOErrorHandler.argtypes = [type(on_io_error)]
    xlib.XSetErrorHandler(on_error)
    xlib.XSetIOErrorHandler(on_io_error)
    _X.update(watch=watch, callbacks=(on_error, on_io_error))
    return watch


# ----------------------------------------------------------------------------------------------
# The viewer

class Viewer:
    """The passive MuJoCo viewer on an env's model and data, with a key queue and an overlay.

    The viewer renders in its own thread; ``sync`` (called by the thread that steps the env)
    copies the simulation to it and is the only call that waits on it (for a copy, not a frame).
    The viewer's own keys may write into the env's data (Backspace resets it, a mouse drag
    pushes a body); ``sync`` undoes that, so only the env's actions move the robot.

    The viewer ends when its window is closed, destroyed, or its X server goes (``XWatch``):
    ``ended`` then says why, and ``sync`` and ``show`` no longer touch it (MuJoCo's overlay call
    on a viewer whose window has gone crashes the process). ``kept`` is set by the owner: what
    is safe on disk, in words, for the message of a lost X server.
    """

    def __init__(self, env, launch=None):
        import mujoco
        self._mj = mujoco
        self.base = base_env(env)
        self.keys = queue.SimpleQueue()   # (time.perf_counter() of the press, GLFW code)
        self.x = None  # the XWatch of the real viewer on X
        if launch is None:  # tests pass a stand-in
            if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                # (the viewer's thread would fail to open a window and leave us waiting for it)
                raise ValueError("the MuJoCo viewer needs a display and DISPLAY is not set; without a "
                                 "screen run under Xvfb: Xvfb :99 & then DISPLAY=:99 MUJOCO_GL=glfw ...")
            local = re.fullmatch(r":(\d+)(\.\d+)?", os.environ.get("DISPLAY", ""))
            if local and not os.path.exists(f"/tmp/.X11-unix/X{local.group(1)}"):
                # (GLFW would fail in MuJoCo's C code, which ends the process with no message)
                raise ValueError(f"the MuJoCo viewer needs a display, and no X server runs on "
                                 f"DISPLAY={os.environ['DISPLAY']} (no /tmp/.X11-unix/X{local.group(1)}); "
                                 f"start one (headless: Xvfb {local.group(0)} &) or set DISPLAY to yours")
            import mujoco.viewer
            launch = mujoco.viewer.launch_passive
            self.x = watch_x()
            if self.x is not None:
                self.x.reset()
        before = set(threading.enumerate())
        try:
            self.handle = launch(self.base.model, self.base.data, key_callback=self._on_key,
                                 show_left_ui=False, show_right_ui=False)
        except Exception as e:  # no display, no GLFW: say what is needed
            raise ValueError(f"cannot open the MuJoCo viewer ({type(e).__name__}: {e}); it needs a "
                             f"display (DISPLAY={os.environ.get('DISPLAY')!r}; headless: Xvfb :99 & "
                             f"DISPLAY=:99 MUJOCO_GL=glfw)") from None
        # The viewer's render thread reads the env's model and data until it ends: close() waits
        # for it, and runs at exit too, before the interpreter frees them.
        self._threads = [t for t in threading.enumerate() if t not in before]
        self._closed = False
        atexit.register(self.close)
        if self.x is not None:  # (atexit runs this first: before GLFW's teardown, registered at launch)
            atexit.register(self.x.end_if_lost)
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(self.base.model, self._spec)
        self._before, self._after = np.empty(size), np.empty(size)

    def _on_key(self, key):
        # Runs in the viewer's thread: only a queue put, so a press never waits on the actor.
        self.keys.put((time.perf_counter(), int(key)))

    def poll(self) -> list:
        """The key presses since the last call: ``[(time, GLFW code), ...]``, oldest first."""
        out = []
        while True:
            try:
                out.append(self.keys.get_nowait())
            except queue.Empty:
                return out

    @property
    def kept(self):
        return self.x.kept if self.x is not None else (lambda: "")

    @kept.setter
    def kept(self, describe) -> None:
        if self.x is not None:
            self.x.kept = describe

    def ended(self):
        """Why the viewer can no longer be used (its window closed or destroyed, its X server
        gone), in words; None while it runs."""
        why = self.x.reason() if self.x is not None else None
        if why is None and not self.handle.is_running():
            why = "the viewer window was closed"
        return why

    def failed(self) -> bool:
        """The viewer ended by an X error or a lost X server, not by a close."""
        return self.x is not None and self.x.reason() is not None

    def sync(self) -> None:
        if self.ended():
            return
        m, d, mj = self.base.model, self.base.data, self._mj
        mj.mj_getState(m, d, self._before, self._spec)
        self.handle.sync()
        mj.mj_getState(m, d, self._after, self._spec)
        if not np.array_equal(self._before, self._after):  # the viewer reset or pushed something
            mj.mj_setState(m, d, self._before, self._spec)
            mj.mj_forward(m, d)

    def show(self, keys_text: tuple, status: tuple) -> None:
        """Overlay: the key map top left, the status (two columns) bottom left."""
        if self.ended():
            return
        mj = self._mj
        font = mj.mjtFontScale.mjFONTSCALE_150
        self.handle.set_texts([(font, mj.mjtGridPos.mjGRID_TOPLEFT, *keys_text),
                               (font, mj.mjtGridPos.mjGRID_BOTTOMLEFT, *status)])

    def running(self) -> bool:
        return self.ended() is None

    def close(self) -> None:
        """Close the window and wait (at most 5 s) for the viewer's thread to end (not after a lost
        X server: that thread waits in ``XWatch.on_io_error``, and the process ends at exit)."""
        if self._closed or (self.x is not None and self.x.lost):
            return
        self._closed = True
        self.handle.close()
        for t in self._threads:
            t.join(timeout=5.0)


class Pacer:
    """Holds a loop to at most one step per ``dt / speed`` seconds; when the loop is slower it never
    waits (a slow training step is not made slower)."""

    def __init__(self, dt: float, speed: float = 1.0):
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.dt, self.speed, self._next = float(dt), float(speed), None

    def wait(self) -> None:
        now = time.perf_counter()
        if self._next is not None and self._next > now:
            time.sleep(self._next - now)
            now = self._next
        self._next = now + self.dt / self.speed

    def change(self, command: str, top: float) -> None:
        """'slower': the next pace down in SPEEDS; 'faster': the next up, at most ``top``."""
        lower = [s for s in SPEEDS if s < self.speed]
        higher = [s for s in SPEEDS if self.speed < s <= top]
        if command == "slower" and lower:
            self.speed = lower[-1]
        elif command == "faster" and higher:
            self.speed = higher[0]


# ----------------------------------------------------------------------------------------------
# Humans at a device (the minihil.hil.Human protocol)

def run_kept(run_dir, cleared: bool) -> str:
    """What a training run stopped now keeps, and how to go on. ``cleared``: the run stops through
    its error path, which removes a run folder that has no checkpoint yet (so the same command
    works again); else (the process ends at once) that folder stays."""
    if run_dir is None:
        return "the run folder keeps its last checkpoint; continue with python -m minihil.train --resume <run folder>"
    from minihil.runfolder import CHECKPOINT
    if os.path.exists(os.path.join(run_dir, CHECKPOINT)):
        return (f"{run_dir} keeps its last checkpoint: continue with python -m minihil.train --resume "
                f"{run_dir} (the viewer opens again)")
    if cleared:
        return f"no checkpoint had been taken yet, so nothing of the run is kept: run the same command again"
    return f"no checkpoint had been taken yet: remove {run_dir}, then run the same command again"


def stop_if_gone(viewer, when: str, run_dir) -> None:
    """ViewerGone when the viewer has ended: a run with a person stops (see KeyboardHuman)."""
    why = viewer.ended()
    if why is None:
        return
    if getattr(viewer, "x", None) is not None:
        viewer.x.reported = True  # (a lost X server: this message is the one given)
    raise ViewerGone(f"{why}; a run with a person at the viewer stops here{f' ({when})' if when else ''}. "
                     f"{run_kept(run_dir, cleared=True)}")


class KeyboardHuman:
    """A person at the keyboard in the MuJoCo viewer: Enter takes over and gives back control.

    ``intervene`` is called once per env step by the actor. It paces the loop to real time (times
    ``speed``; '-' and '=' change it: slow motion), reads the key presses queued since the last
    step, and returns the keys' action while the person has control, else None. The viewer never
    blocks the actor: key presses wait in a queue, and ``sync`` only copies the state. Each
    episode starts with the policy in control (a forgotten takeover does not last a whole run).

    When the viewer ends (its window closed or destroyed, its X server gone), the next
    ``intervene`` raises ViewerGone: a run with a person needs that person, so the run stops with
    a message saying what ``run_dir`` keeps (the last checkpoint) and how to continue.

    ``key_log`` lists ``(press time, time the step using it began, GLFW code)`` for the latency
    benchmark.
    """

    def __init__(self, env, task: str, speed: float = 1.0, viewer=None, run_dir=None):
        self.axes = keymap.layout(task, env.action_space.shape[0])
        self.viewer = viewer if viewer is not None else Viewer(env)
        self.run_dir = run_dir
        self.viewer.kept = lambda: run_kept(run_dir, cleared=False)
        self.pacer = Pacer(env.dt, speed)
        self.top_speed = max(1.0, float(speed))
        self.help = keymap.help_text(self.axes, "train")
        self.state = keymap.KeyState.zeros(len(self.axes))
        self.control = False
        self.outcomes = deque(maxlen=20)
        self.episode, self.step, self.intervened = 0, 0, 0
        self.key_log = []
        self.last_step = None  # time.perf_counter() when the last step began

    def reset(self, rng):
        self.state = keymap.KeyState.zeros(len(self.axes))
        self.control = False
        self.episode += 1
        self.step = self.intervened = 0

    def intervene(self, env, obs, policy_action):
        self.pacer.wait()
        stop_if_gone(self.viewer, f"at step {self.step} of episode {self.episode}", self.run_dir)
        presses = self.viewer.poll()
        for _, key in presses:
            self.state, command = keymap.press(self.state, self.axes, key)
            if command == "toggle":
                self.control = not self.control
                self.state = keymap.KeyState.zeros(len(self.axes))  # a takeover starts at rest
            elif command in ("slower", "faster"):
                self.pacer.change(command, self.top_speed)
        action = None
        if self.control:
            action, self.state = keymap.next_action(self.state, self.axes)
            self.intervened += 1
        self.step += 1
        who = "YOU have control (Enter: give back)" if self.control else "policy acting (Enter: take over)"
        rate = f"{np.mean(self.outcomes):.2f}" if self.outcomes else "-"
        self.viewer.show(self.help, (
            f"{who}\nepisode {self.episode}, step {self.step}\nyour steps {self.intervened}\n"
            f"success(20) {rate}\nspeed {self.pacer.speed:g}x", ""))
        self.viewer.sync()
        now = self.last_step = time.perf_counter()
        self.key_log.extend((t, now, key) for t, key in presses)
        return action

    def end_episode(self, success):
        self.outcomes.append(bool(success))
        self.control = False

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass

    def close(self):
        self.viewer.close()


class SpaceMouseHuman:
    """The paper's device: button 0 takes over and gives back, button 1 toggles the gripper, the
    six axes drive the action (``minihil.spacemouse.device_action``). ``device`` is anything with
    ``read() -> state`` (pyspacemouse's module by default); ``viewer`` shows the scene (optional)."""

    def __init__(self, env, task: str, speed: float = 1.0, device=None, viewer=None, run_dir=None):
        from minihil import spacemouse
        self._sm = spacemouse
        self.axes = keymap.layout(task, env.action_space.shape[0])
        self.device = device if device is not None else spacemouse.open_device()
        self.viewer, self.run_dir = viewer, run_dir
        if viewer is not None:
            viewer.kept = lambda: run_kept(run_dir, cleared=False)
        self.pacer = Pacer(env.dt, speed)
        self.control, self.gripper, self._buttons = False, -1.0, []

    def reset(self, rng):
        self.control = False

    def intervene(self, env, obs, policy_action):
        self.pacer.wait()
        state = self.device.read()
        buttons = list(getattr(state, "buttons", state["buttons"] if isinstance(state, dict) else []))
        for b in self._sm.button_edges(self._buttons, buttons):
            if b == 0:
                self.control = not self.control
            elif b == 1:
                self.gripper = -self.gripper
        self._buttons = buttons
        if self.viewer is not None:
            stop_if_gone(self.viewer, "", self.run_dir)
            self.viewer.sync()
        if not self.control:
            return None
        return self._sm.device_action(state, self.axes, gripper=self.gripper)

    def end_episode(self, success):
        self.control = False

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass

    def close(self):
        if self.viewer is not None:
            self.viewer.close()


# ----------------------------------------------------------------------------------------------
# The command: record demonstrations

@dataclass
class TeleopConfig:
    """Settings of ``python -m minihil.teleop``."""
    task: str = "insert"
    """task to demonstrate: insert or flip"""
    demos: int = cli.field(20, low=1, high=10_000)
    """episodes to keep; the command ends when it has them, or when the viewer window is closed"""
    out: str = "demos.npz"
    """demo file to write (after every kept episode)"""
    append: bool = False
    """add to the demos already in --out (same task) instead of refusing to overwrite it"""
    seed: int = cli.field(0, low=0)
    """seed of the start states (each episode's reset seed is drawn from it)"""
    who: str = ""
    """who records, saved with the demos; default the login name"""
    max_steps: typing.Optional[int] = cli.field(None, low=1)
    """episode time limit in env steps; default the task's (100, i.e. 10 s)"""
    keep_failures: bool = False
    """also keep episodes that reach the time limit without success (default: dropped)"""
    speed: float = cli.field(1.0, low=0, low_open=True, high=100)
    """pace as a multiple of real time (1: 10 steps/s); '-' and '=' change it while running"""


def _provenance(cfg, env) -> dict:
    import mujoco
    return {"task": cfg.task, "seed": cfg.seed, "who": cfg.who or getpass.getuser(),
            "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "action_dim": int(env.action_space.shape[0]), "device": "keyboard",
            "max_steps": env.max_steps, "mujoco": mujoco.__version__,
            "command": " ".join(["python", "-m", "minihil.teleop"] + sys.argv[1:])}


def record(cfg: TeleopConfig) -> int:
    """Run the recording session; returns the number of episodes in ``cfg.out``."""
    from minihil import env as env_lib
    if cfg.demos < 1:
        raise ValueError(f"--demos must be >= 1, got {cfg.demos}")
    if os.path.exists(cfg.out) and not cfg.append:
        raise ValueError(f"--out {cfg.out} exists; choose another file, or add to it with --append")
    folder = os.path.dirname(os.path.abspath(cfg.out))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):  # now, not after the person's first demo
        raise ValueError(f"--out {cfg.out}: its folder {folder} {'cannot be written' if os.path.isdir(folder) else 'does not exist'}")
    env = env_lib.make(cfg.task, obs="state", **({} if cfg.max_steps is None else {"max_steps": cfg.max_steps}))
    axes = keymap.layout(cfg.task, env.action_space.shape[0])
    kept = load_demos(cfg.out, task=cfg.task)[0] if cfg.append and os.path.exists(cfg.out) else []
    target = len(kept) + cfg.demos
    viewer = Viewer(env)
    help_cols = keymap.help_text(axes, "teleop")
    rng = np.random.default_rng(cfg.seed)
    pacer, top = Pacer(env.dt, cfg.speed), max(1.0, cfg.speed)
    prov = _provenance(cfg, env)
    state, recording, steps, note = keymap.KeyState.zeros(len(axes)), False, [], "Enter: start recording"

    def new_start():
        seed = int(rng.integers(0, EVAL_SEED_BASE))
        return seed, env.reset(seed=seed)[0]

    def finish(keep: bool, success: bool, why: str) -> str:
        if keep:
            o, a, r, o2, m, d = zip(*steps)
            kept.append({"seed": seed, "success": success, "action": np.stack(a), "reward": np.array(r, np.float32),
                         "obs": {k: np.stack([x[k] for x in o]) for k in o[0]},
                         "next_obs": {k: np.stack([x[k] for x in o2]) for k in o2[0]},
                         "mask": np.array(m, np.float32), "done": np.array(d, np.float32)})
            save_demos(cfg.out, kept, prov, env.observation_space)
            print(f"episode kept ({why}, {len(steps)} steps); {len(kept)}/{target} in {cfg.out}", flush=True)
            return f"{why}: kept ({len(kept)}/{target})"
        print(f"episode dropped ({why}, {len(steps)} steps)", flush=True)
        return f"{why}: dropped"

    def on_disk() -> str:  # (also the message of a lost X server, from the viewer's thread)
        dropped = f"the episode being recorded ({len(steps)} steps) is dropped; " if recording else ""
        return (f"{dropped}{len(kept)} demonstrations are in {cfg.out}; record more with "
                f"python -m minihil.teleop --append --out {cfg.out} ...")

    viewer.kept = on_disk
    seed, obs = new_start()
    print("\n".join(f"{k:>12}  {m}" for k, m in zip(*(c.split("\n") for c in help_cols))), flush=True)
    while len(kept) < target and viewer.running():
        pacer.wait()
        for _, key in viewer.poll():
            state, command = keymap.press(state, axes, key)
            restart = False
            if command == "toggle" and not recording:
                recording, steps, state, note = True, [], keymap.KeyState.zeros(len(axes)), "recording"
            elif command == "toggle" or (command == "discard" and recording):
                keep = command == "toggle" and bool(steps)
                note = finish(keep, keep and bool(info["success"]), "stopped" if keep else "discarded")
                recording, restart = False, True
            elif command in ("discard", "reset"):
                note, restart = "new start state", True
            elif command in ("slower", "faster"):
                pacer.change(command, top)
            if restart:
                seed, obs = new_start()
                state = keymap.KeyState.zeros(len(axes))
        if recording:
            action, state = keymap.next_action(state, axes)
            next_obs, reward, terminated, truncated, info = env.step(action)
            steps.append((obs, action, reward, next_obs, 0.0 if terminated else 1.0, float(terminated or truncated)))
            obs = next_obs
            if terminated or truncated:
                ok = bool(info["success"])
                note = finish(ok or cfg.keep_failures, ok, "success" if ok else "time limit")
                recording = False
                seed, obs = new_start()
                state = keymap.KeyState.zeros(len(axes))
        value = " ".join(f"{ax.name} {v:+.2f}" for ax, v in zip(axes, state.value))
        viewer.show(help_cols, (f"{'RECORDING' if recording else 'not recording'}: {note}\n"
                                f"step {len(steps) if recording else 0}/{env.max_steps}\n"
                                f"demos {len(kept)}/{target}\n{value}\nspeed {pacer.speed:g}x", ""))
        viewer.sync()
    why = viewer.ended()
    if why is not None:  # the window closed (the usual way to stop early), or worse
        if viewer.failed():
            viewer.x.reported = True
            viewer.close()
            raise ViewerGone(f"{why}; {on_disk()}")
        print(f"{why}; {on_disk()}", flush=True)
    viewer.close()
    return len(kept)


def main(argv=None) -> int:
    from minihil import env as env_lib
    tasks = tuple(t for t in env_lib.TASKS if t in keymap.LAYOUTS)
    cfg = cli.parse_dataclass(TeleopConfig, argv, prog="python -m minihil.teleop",
                              description=__doc__.split("\n")[0], choices={"task": tasks})

    def body():  # (a full disk while saving: the demos kept so far are in --out)
        print(f"{record(cfg)} demos in {cfg.out}", flush=True)
    return cli.run_command("minihil.teleop", body, errors=(ValueError, ViewerGone))


if __name__ == "__main__":
    sys.exit(main())
