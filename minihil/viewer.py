"""The MuJoCo viewer a person watches and drives the robot in (``minihil.teleop``), and its end.

- ``Viewer``: the passive MuJoCo viewer on an env's own model and data, a queue of key presses
  (the viewer's key callback reports presses only, as GLFW codes; ``minihil.keymap`` turns them
  into actions), the key map and a status line drawn over the scene;
- ``XWatch``: what Xlib reports about the viewer's X connection (a window destroyed under it,
  the X server gone), recorded instead of Xlib's ``exit(1)``, so that its owner can stop with a
  message saying what is kept (``ViewerGone``).
"""
import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)

import atexit
import os
import queue
import re
import sys
import threading
import time

import numpy as np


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


VIEWER_GONE_EXIT = 4  # exit code of an actor process whose person's viewer went away (not restarted)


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
        self.connection = None  # GLFW's Display* (an int) once the viewer is open: errors of others pass on
        self.error = None      # (error code, request major, minor) of the first X error
        self.errors = 0        # X errors seen since the viewer opened
        self.lost = False      # the connection to the X server is gone
        self.reported = False  # the env's thread has raised ViewerGone for it
        self.kept = lambda: ""

    def watches(self, display) -> bool:
        """``display`` (a Display*) is the viewer's connection, or the viewer is not open yet."""
        return self.connection is None or display == self.connection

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
        time.sleep(self.grace)  # (releases the GIL: the env's thread runs, and may end the process first)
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
            spec = getattr(sys.modules.get("__main__"), "__spec__", None)  # python -m minihil.train: its name
            kept = self.kept()
            print(f"{getattr(spec, 'name', None) or 'minihil'}: {self.reason()}" + (f"; {kept}" if kept else ""),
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

    error_t = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(XErrorEvent))
    io_error_t = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p)
    watch, previous = XWatch(os.environ["DISPLAY"]), {}

    def on_error(display, event):  # (another X connection of this process, a benchmark's: Xlib's usual way)
        if not watch.watches(display):
            return previous["error"](display, event) if previous["error"] else 0
        e = event.contents
        return watch.on_error(e.error_code, e.request_code, e.minor_code)

    def on_io_error(display):
        if not watch.watches(display) and previous["io"]:
            return previous["io"](display)
        watch.on_io_error()
        return 0

    callbacks = error_t(on_error), io_error_t(on_io_error)
    xlib.XSetErrorHandler.argtypes, xlib.XSetErrorHandler.restype = [error_t], ctypes.c_void_p
    xlib.XSetIOErrorHandler.argtypes, xlib.XSetIOErrorHandler.restype = [io_error_t], ctypes.c_void_p
    before = xlib.XSetErrorHandler(callbacks[0]), xlib.XSetIOErrorHandler(callbacks[1])
    previous.update(error=before[0] and error_t(before[0]), io=before[1] and io_error_t(before[1]))
    _X.update(watch=watch, callbacks=callbacks)
    return watch


def glfw_connection():
    """GLFW's X connection (its Display*, an int), or None when GLFW does not run on X11."""
    import glfw
    if not hasattr(glfw, "get_x11_display") or (hasattr(glfw, "get_platform") and
                                                glfw.get_platform() != glfw.PLATFORM_X11):
        return None
    return glfw.get_x11_display() or None


def check_display() -> None:
    """ValueError, saying what to do, when the viewer could not open a window here (Linux with no
    DISPLAY, or a local DISPLAY with no X server behind it); checked before any work."""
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
            check_display()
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
            self.x.connection = glfw_connection()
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
