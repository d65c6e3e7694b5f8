"""The keyboard as a teleoperation device: key presses -> the env's action, as pure functions.

In HIL-SERL (Section 3.4) a person drives the robot with a SpaceMouse to record the demonstrations
and to correct the policy. minihil also lets a person do it with the keyboard, in the MuJoCo
viewer (``minihil.teleop``). That viewer (``mujoco.viewer.launch_passive``) calls its key
callback with a GLFW key code on every key PRESS; it never reports a release, so "while a key is
held" cannot be known. Holding a key sends repeated presses (the system's autorepeat). So keys are
taps that step a rate, and rates hold:

- an axis key adds ``+step`` (or ``-step``) to its axis, clipped to [-1, 1] (full scale); the
  axis keeps that value, step after step, until another tap changes it. Holding a key ramps its
  axis to full scale through the autorepeat;
- Space sets every motion axis to 0 (the gripper keeps its state: stopping must not drop a part);
- ``flip`` is thrown, not driven: its wrench keys set the wrench ``w`` of a flick, which is sent
  only when the flick key ('.') is tapped: ``+w`` for one step, then ``-w`` for one step (a toss:
  up-and-turn, then stop), then 0 again. A held wrench would just push the pan into its safety box;
- a gripper axis (``pick_insert``) is set, not stepped: the close key sets +1, the open key -1.

Which axes a task has, their names, kinds and keys, is the task's entry in ``LAYOUTS`` (its
action layout); a new task adds an entry. Every key of ``LAYOUTS`` and ``CONTROL_KEYS`` is one the
MuJoCo 4.0 viewer leaves alone (letters and digits 0-5 toggle its visualisation flags, Backspace
resets the simulation; checked under Xvfb by ``tests/test_teleop.py``).
"""
from dataclasses import dataclass

import numpy as np

# GLFW key codes (what the viewer's key callback receives).
KEY = {"space": 32, "period": 46, "6": 54, "7": 55, "8": 56, "9": 57, "minus": 45, "equal": 61,
       "enter": 257, "insert": 260, "delete": 261, "right": 262, "left": 263, "down": 264, "up": 265,
       "page_up": 266, "page_down": 267, "home": 268, "end": 269, "f9": 298, "f10": 299}
KEY_NAME = {code: name for name, code in KEY.items()}
# The names xdotool (X keysyms) gives the same keys, for tests and benchmarks.
XDOTOOL = {"space": "space", "period": "period", "6": "6", "7": "7", "8": "8", "9": "9",
           "minus": "minus", "equal": "equal", "enter": "Return", "insert": "Insert",
           "delete": "Delete", "right": "Right", "left": "Left", "down": "Down", "up": "Up",
           "page_up": "Page_Up", "page_down": "Page_Down", "home": "Home", "end": "End",
           "f9": "F9", "f10": "F10"}

STEP = 0.25
"""what one tap adds to an axis, as a fraction of full scale (4 taps: full speed)"""


@dataclass(frozen=True)
class Axis:
    """One entry of a task's action vector, and the two keys that drive it."""
    name: str
    kind: str       # "rate" (held rate), "flick" (wrench of the next flick) or "gripper" (set +-1)
    scale: str      # what +1 means, for the on-screen help
    plus: str       # key name (KEY) of the + direction (gripper: close)
    minus: str      # key name of the - direction (gripper: open)


_TWIST = (  # insert's action: a twist in the tcp frame (z points down, into the slot)
    Axis("v_x", "rate", "0.1 m/s", "up", "down"),
    Axis("v_y", "rate", "0.1 m/s", "left", "right"),
    Axis("v_z", "rate", "0.1 m/s", "page_down", "page_up"),   # Page Up lifts: tcp z is down
    Axis("w_x", "rate", "0.3 rad/s", "insert", "delete"),
    Axis("w_y", "rate", "0.3 rad/s", "6", "7"),
    Axis("w_z", "rate", "0.3 rad/s", "home", "end"),
)

LAYOUTS = {
    "insert": _TWIST,
    "flip": (  # flip's action: (F_x, F_z, tau_y) in the pan frame, sent as a flick
        Axis("F_x", "flick", "60 N", "up", "down"),
        Axis("F_z", "flick", "60 N", "page_up", "page_down"),
        Axis("tau_y", "flick", "10 N m", "home", "end"),
    ),
    # the gripper task (minihil/pick_insert.py): the twist, then the gripper command
    "pick_insert": _TWIST + (Axis("gripper", "gripper", "+1 close, -1 open", "8", "9"),),
}

CONTROL_KEYS = {
    "space": "stop",      # every motion axis to 0
    "enter": "toggle",    # teleop: start / stop recording; train: take over / give back
    "period": "flick",    # flip: send the flick
    "f9": "discard",      # teleop: drop the episode and start a new one
    "f10": "reset",       # teleop: a new start state (not while recording)
    "minus": "slower",    # slow motion: halve the pace
    "equal": "faster",    # double the pace (up to the speed the command was started with, or 1)
}


def layout(task: str, action_dim: int) -> tuple:
    """The action layout of ``task`` (a tuple of ``Axis``, one per action entry).

    Raises ValueError when the task has no layout or its layout does not fit ``action_dim``.
    """
    if task not in LAYOUTS:
        raise ValueError(f"no keyboard layout for task {task!r}; known: {', '.join(LAYOUTS)} "
                         f"(add an entry to minihil.keymap.LAYOUTS)")
    axes = LAYOUTS[task]
    if len(axes) != int(action_dim):
        raise ValueError(f"the keyboard layout of {task!r} has {len(axes)} axes, but the env's "
                         f"action has {action_dim} entries")
    return axes


def key_table(axes) -> dict:
    """``{GLFW code: (command, axis index or None, sign)}`` for a layout and the control keys."""
    table = {}
    for i, ax in enumerate(axes):
        table[KEY[ax.plus]] = ("axis", i, +1)
        table[KEY[ax.minus]] = ("axis", i, -1)
    for name, command in CONTROL_KEYS.items():
        if KEY[name] in table:
            raise ValueError(f"key {name} is both an axis key and the {command!r} key")
        table[KEY[name]] = (command, None, 0)
    return table


@dataclass
class KeyState:
    """What the keys have set so far: ``value`` (A,) in [-1, 1] per axis (a rate axis' rate, a flick
    axis' wrench, the gripper's command) and ``flick``, the steps of a flick still to send (2, 1, 0)."""
    value: np.ndarray
    flick: int = 0

    @classmethod
    def zeros(cls, action_dim: int) -> "KeyState":
        return cls(np.zeros(int(action_dim), np.float32))


def press(state: KeyState, axes, key: int, step: float = STEP) -> tuple:
    """One key press -> ``(new KeyState, command or None)``; ``state`` is not changed.

    Axis keys and Space change the state and return None (Space returns "stop"); the flick key
    arms a flick on a layout with flick axes; the other control keys return their command name
    ("toggle", "discard", "reset", "slower", "faster") for the caller to act on; unknown keys
    return ``(state, None)`` unchanged.
    """
    entry = key_table(axes).get(int(key))
    if entry is None:
        return state, None
    command, i, sign = entry
    value, flick = state.value.copy(), state.flick
    if command == "axis":
        if axes[i].kind == "gripper":
            value[i] = float(sign)
        else:
            value[i] = np.clip(value[i] + sign * step, -1.0, 1.0)
        return KeyState(value, flick), None
    if command == "stop":
        for j, ax in enumerate(axes):
            if ax.kind != "gripper":
                value[j] = 0.0
        return KeyState(value, 0), "stop"
    if command == "flick":
        if any(ax.kind == "flick" for ax in axes):
            flick = 2
        return KeyState(value, flick), "flick"
    return state, command


def next_action(state: KeyState, axes) -> tuple:
    """The action of the next env step and the state after it: ``(action (A,) float32, KeyState)``.

    Rate axes send their rate; flick axes send ``+w`` on the first step of a flick, ``-w`` on the
    second and 0 otherwise; the gripper sends its command.
    """
    action = np.zeros(len(axes), np.float32)
    for i, ax in enumerate(axes):
        if ax.kind == "flick":
            action[i] = state.value[i] if state.flick == 2 else -state.value[i] if state.flick == 1 else 0.0
        else:
            action[i] = state.value[i]
    return action, KeyState(state.value.copy(), max(0, state.flick - 1))


def run_keys(axes, events, steps: int, step: float = STEP) -> np.ndarray:
    """Replay taps through ``press`` and ``next_action``: ``events`` is ``{step index: [keys]}``
    (keys pressed before that step). Returns the actions (steps, A) -- what the env would get."""
    state, out = KeyState.zeros(len(axes)), []
    for t in range(int(steps)):
        for key in events.get(t, ()):
            state, _ = press(state, axes, key, step)
        action, state = next_action(state, axes)
        out.append(action)
    return np.array(out, np.float32).reshape(int(steps), len(axes))


def help_text(axes, mode: str) -> tuple:
    """The key map as the viewer's two overlay columns ``(keys, meaning)``; ``mode`` is "teleop"
    or "train" (what Enter does)."""
    def pretty(name):
        return {"page_up": "PgUp", "page_down": "PgDn", "insert": "Ins", "delete": "Del"}.get(
            name, name.replace("_", " ").capitalize())
    keys, meaning = [], []
    for ax in axes:
        keys.append(f"{pretty(ax.plus)} / {pretty(ax.minus)}")
        if ax.kind == "gripper":
            meaning.append(f"{ax.name}: close / open")
        else:
            what = "flick wrench" if ax.kind == "flick" else "rate"
            meaning.append(f"{ax.name} {what} +/- {STEP:g} (1 = {ax.scale})")
    rows = [("Space", "stop: all motion axes to 0")]
    if any(ax.kind == "flick" for ax in axes):
        rows.append((".", "flick: +w one step, then -w"))
    rows.append(("Enter", "start / stop recording" if mode == "teleop" else "take over / give back"))
    if mode == "teleop":
        rows += [("F9", "discard the episode"), ("F10", "new start state")]
    rows.append(("- / =", "slower / faster"))
    for k, m in rows:
        keys.append(k)
        meaning.append(m)
    return "\n".join(keys), "\n".join(meaning)
