"""``python -m minihil.teleop``: a person drives the robot in the MuJoCo viewer (HIL-SERL Section 3.4).

    python -m minihil.teleop --task insert --demos 20 --out demos.npz     # record demonstrations
    python -m minihil.train --task insert --obs state --demos-from demos.npz --human keyboard

In the paper a person records the 20 demonstrations and, during training, takes over the robot
when the policy goes wrong. This module is that person's side:

- ``minihil.viewer.Viewer`` (imported here): the MuJoCo viewer in passive mode on the env's own
  model and data, a queue of key presses (GLFW codes; ``minihil.keymap`` turns them into
  actions), the key map and a status line drawn over the scene, and its end (closed, destroyed,
  the X server gone: ``ViewerGone`` with what is kept);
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

import datetime
import getpass
import os
import sys
import time
import typing
from collections import deque
from dataclasses import dataclass

import numpy as np

from minihil import cli, keymap
from minihil.actor import EVAL_SEED_BASE  # start states are drawn below it: training seeds
from minihil.demos import load_demos, save_demos
from minihil.viewer import Viewer, ViewerGone  # noqa: F401  (teleop.Viewer: the name callers use)

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0)  # the paces '-' and '=' step through (x real time)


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
        return (f"{dropped}demos kept in {cfg.out}: {len(kept)}; record more with "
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
