"""The SpaceMouse, the paper's device (HIL-SERL Section 3.4): device state -> action, a pure function.

Optional: ``pip install -e '.[spacemouse]'`` installs ``pyspacemouse`` (raw HID through hidapi;
on Linux the hidraw device must be readable by the user). the device's ``read()`` returns a state
with ``x, y, z, roll, pitch, yaw`` in [-1, 1] and ``buttons`` (0/1 per button). Here:

- the 6 axes map to the action entries of the task's layout (``minihil.keymap.LAYOUTS``) by
  ``DEVICE_AXIS``, after a dead zone (a resting hand never drifts the robot); the device is
  analog, so flip's wrench is sent directly, not as a keyboard flick;
- button 0 takes over / gives back control (as Enter on the keyboard), button 1 toggles the
  gripper where the task has one; both act on the press (the 0 -> 1 edge).

The mapping is tested on hand-written device states in pyspacemouse's format
(``tests/test_teleop.py``); the device itself is not, since this machine has none.
"""
import numpy as np

# action entry name -> (device axis, sign). The tcp frame of insert points z down, the device's
# z up: pushing the cap down moves the tool down.
DEVICE_AXIS = {"v_x": ("x", 1.0), "v_y": ("y", 1.0), "v_z": ("z", -1.0),
               "w_x": ("roll", 1.0), "w_y": ("pitch", 1.0), "w_z": ("yaw", -1.0),
               "F_x": ("x", 1.0), "F_z": ("z", 1.0), "tau_y": ("pitch", 1.0)}
DEADZONE = 0.1
"""device deflection (of 1) read as 0"""


def deadzone(u, dz: float = DEADZONE):
    """Dead zone with rescaling: 0 inside ``|u| <= dz``, then linear up to 1 at ``|u| = 1``.
    ``u``: array of any shape in [-1, 1] -> same shape."""
    u = np.clip(np.asarray(u, np.float64), -1.0, 1.0)
    return np.sign(u) * np.maximum(np.abs(u) - dz, 0.0) / (1.0 - dz)


def device_action(state, axes, gripper: float = 0.0, dz: float = DEADZONE) -> np.ndarray:
    """One device reading -> the action (A,) float32 of a layout (a tuple of ``keymap.Axis``).

    ``state``: anything with attributes (or keys) x, y, z, roll, pitch, yaw; ``gripper``: the
    gripper command to send on a gripper axis (+1 closed, -1 open; see ``button_edges``).
    """
    def read(name):
        return float(state[name] if isinstance(state, dict) else getattr(state, name))
    action = np.zeros(len(axes), np.float32)
    for i, ax in enumerate(axes):
        if ax.kind == "gripper":
            action[i] = gripper
        else:
            source, sign = DEVICE_AXIS[ax.name]
            action[i] = sign * deadzone(read(source), dz)
    return action


def button_edges(before, now) -> list:
    """Indices of the buttons pressed since the last reading (0 -> 1), from two button lists."""
    before = list(before) + [0] * max(0, len(now) - len(before))
    return [i for i, (a, b) in enumerate(zip(before, now)) if b and not a]


def open_device():
    """The first SpaceMouse found, as an object with ``.read()``; ValueError when it cannot be used.

    pyspacemouse 2.x returns a device object from ``open()``; 1.x returned a flag and read through
    the module (``pyspacemouse.read()``). Both work here. Without a device (or without the system's
    hidapi library, which pyspacemouse loads at open) pyspacemouse raises RuntimeError; that
    becomes a ValueError saying what is missing.
    """
    try:
        import pyspacemouse
    except ImportError:
        raise ValueError("--human spacemouse needs pyspacemouse: pip install -e '.[spacemouse]'") from None
    try:
        device = pyspacemouse.open()
    except (RuntimeError, OSError) as e:
        raise ValueError(f"no SpaceMouse could be opened ({e}); is it plugged in, is the hidapi "
                         f"library installed (Debian: libhidapi-hidraw0) and is the hidraw device "
                         f"readable by this user?") from None
    if not device:
        raise ValueError("no SpaceMouse found by pyspacemouse (is it plugged in, and is the hidraw "
                         "device readable by this user?)")
    return device if hasattr(device, "read") else pyspacemouse
