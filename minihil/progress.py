"""Progress lines for the long phases of a run (demos, training, evaluation), with elapsed time and ETA.

A line comes when asked for (``update(..., force=True)``, e.g. every ``--log-every`` steps) and in
any case at least every 10 seconds, so a student never watches a silent terminal. The clock is
read only when the loop calls ``update`` (once per actor message in training, after its updates),
so a line is due once ``EVERY_S`` (8 s) have passed: the 2 s left over cover the gap between two
calls (measured: lines 10.3-13 s apart with a 10 s threshold)::

    eval: 37/100 episodes | elapsed 0:41 | ETA 1:10 | success so far 0.81

``WatchedEnv`` wraps an env to drive a Ticker from its own steps (how the demos and the evaluation
report progress without changing the loops that run them) and draws the rollout GIF's frames
(``metrics.follow_camera``, ``metrics.annotate``).
"""
import sys
import time

EVERY_S = 8.0  # a line is due after this many seconds (so at most ~10 s between lines)


def clock(seconds: float) -> str:
    """``75.2`` -> ``"1:15"``; ``3725`` -> ``"1:02:05"``."""
    seconds = int(round(max(seconds, 0.0)))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Ticker:
    """Prints ``label: done/total unit | elapsed | ETA | extra`` when forced, or when ``EVERY_S``
    seconds have passed at an ``update`` call. The ETA assumes the rate so far
    (counted from ``start``, the amount already done when this process began)."""

    def __init__(self, label: str, total: int, unit: str, start: int = 0, stream=None):
        self.label, self.total, self.unit, self.start = label, int(total), unit, int(start)
        self.t0 = self.last = time.time()
        self.done_n = int(start)
        self.stream = stream

    def eta(self, now: float) -> str:
        rate = (self.done_n - self.start) / max(now - self.t0, 1e-9)
        if rate <= 0:
            return "?"
        return clock((self.total - self.done_n) / rate)

    def update(self, done: int, extra: str = "", force: bool = False) -> bool:
        """Record ``done`` units; print a line if forced or ``EVERY_S`` passed. True if printed."""
        self.done_n = int(done)
        now = time.time()
        if not force and now - self.last < EVERY_S:
            return False
        self.last = now
        line = (f"{self.label}: {self.done_n}/{self.total} {self.unit} | elapsed {clock(now - self.t0)} | "
                f"ETA {self.eta(now)}" + (f" | {extra}" if extra else ""))
        print(line, file=self.stream or sys.stdout, flush=True)
        return True

    def done(self, extra: str = "") -> None:
        """The closing line of the phase."""
        self.update(self.done_n, extra, force=True)


class WatchedEnv:
    """An env whose finished episodes tick ``ticker`` (one unit per episode, or per success with
    ``count="successes"``, as the demos count them); ``render()`` gives the GIF's frame: a camera
    that follows the end effector and the part, with the step and the success so far drawn on it.
    Everything else is the wrapped env's."""

    def __init__(self, env, ticker: Ticker, count: str = "episodes"):
        self.env, self.ticker, self.count = env, ticker, count
        self.episodes = self.successes = self.t = 0
        self.success = False
        self._renderer = None  # the GIF's, made on the first render

    def reset(self, **kw):
        self.t, self.success = 0, False
        return self.env.reset(**kw)

    def step(self, action):
        result = self.env.step(action)
        terminated, truncated, info = result[2], result[3], result[4]
        self.t += 1
        self.success = bool(info.get("success", False)) or self.success
        if terminated or truncated:
            self.episodes += 1
            self.successes += int(bool(info.get("success", False)))
        done = self.successes if self.count == "successes" else self.episodes
        if self.count == "successes":
            other = f"{self.episodes} episodes tried"
        else:
            other = f"success so far {self.successes / self.episodes:.2f}" if self.episodes else ""
        self.ticker.update(done, other)  # (prints only when EVERY_S has passed: a long episode too)
        return result

    def render(self):
        """The GIF's frame (240, 320, 3) uint8, from this wrapper's own renderer of the env's model
        (``env.render`` takes only the MJCF's named cameras)."""
        import mujoco
        from minihil import metrics
        cam = metrics.follow_camera(self.env)
        if isinstance(cam, str):  # no expert_state: the env's fixed side view
            frame = self.env.render(width=320, height=240, camera=cam)
        else:
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.env.model, 240, 320)
            self._renderer.update_scene(self.env.data, camera=cam)
            frame = self._renderer.render()
        return metrics.annotate(frame, f"step {self.t}" + ("  success" if self.success else ""),
                                good=self.success)

    def close(self):
        """Free this wrapper's renderer, then close the env."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()

    def __getattr__(self, name):  # only for attributes not found on the wrapper
        return getattr(self.env, name)
