"""The person in the loop under a real X server: Xvfb, the MuJoCo viewer, key presses by xdotool.

Skipped (with the reason) when Xvfb or xdotool is missing; ``.ci/run`` installs both. Each test
runs the command in a subprocess with ``DISPLAY`` on a private Xvfb (its display number chosen by
Xvfb itself, ``-displayfd``), waits a bounded time for the viewer window, sends keys, and kills
everything it started.
"""
import contextlib
import json
import os
import re
import select
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

XVFB, XDOTOOL = shutil.which("Xvfb"), shutil.which("xdotool")
pytestmark = pytest.mark.skipif(
    not (XVFB and XDOTOOL), reason="needs Xvfb and xdotool (apt-get install -y xvfb xdotool; .ci/run does it)")
PY = sys.executable
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.contextmanager
def xvfb():
    """A private Xvfb: ``(process, ":N")``; killed at the end whatever happens."""
    read, write = os.pipe()
    proc = subprocess.Popen([XVFB, "-displayfd", str(write), "-screen", "0", "640x480x24", "-nolisten", "tcp"],
                            pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    try:
        text, end = b"", time.time() + 15
        while not text.endswith(b"\n"):  # Xvfb writes the number, then a newline, when it is ready
            if time.time() > end or not select.select([read], [], [], 1)[0] and proc.poll() is not None:
                pytest.fail("Xvfb did not report its display within 15 s")
            text += os.read(read, 32)
        name = ":" + text.decode().strip()
        end = time.time() + 15
        while subprocess.run([XDOTOOL, "getdisplaygeometry"], env=dict(os.environ, DISPLAY=name),
                             capture_output=True, timeout=10).returncode != 0:
            if time.time() > end or proc.poll() is not None:
                pytest.fail(f"Xvfb on {name} does not accept connections")
            time.sleep(0.1)
        yield proc, name
    finally:
        proc.kill()
        proc.wait(timeout=10)
        os.close(read)


@pytest.fixture(scope="module")
def display():
    """The module's Xvfb: ``":N"``."""
    with xvfb() as (_, name):
        yield name


def x_env(display):
    return dict(os.environ, DISPLAY=display, MUJOCO_GL="glfw", PYTHONPATH=ROOT)


def window(display, proc, timeout=30.0):
    """The id of the MuJoCo viewer window, waiting at most ``timeout`` s (fails if the process died)."""
    end = time.time() + timeout
    while time.time() < end:
        if proc.poll() is not None:
            pytest.fail(f"the command exited ({proc.returncode}) before its window opened:\n{proc.communicate()[0]}")
        found = subprocess.run([XDOTOOL, "search", "--name", "MuJoCo"], env=x_env(display),
                               capture_output=True, text=True, timeout=10).stdout.split()
        if found:
            return found[0]
        time.sleep(0.1)
    proc.kill()
    pytest.fail(f"no MuJoCo window within {timeout} s")


def keys(display, win, *names):
    subprocess.run([XDOTOOL, "key", "--window", win, *names], env=x_env(display), check=True,
                   capture_output=True, timeout=10)


def wait_for_line(proc, prefix, timeout=60.0) -> str:
    """The command's output up to its first line starting with ``prefix`` (fails after ``timeout`` s)."""
    seen, end = [], time.time() + timeout
    while not (seen and seen[-1].startswith(prefix)):
        if time.time() > end or proc.poll() is not None:
            pytest.fail(f"no line '{prefix}...' from the command:\n" + "".join(seen) + finish(proc))
        if select.select([proc.stdout], [], [], 1.0)[0]:
            seen.append(proc.stdout.readline())
    return "".join(seen)


def finish(proc, timeout=60.0) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the command did not end within {timeout} s:\n{out}")
    return out


def colours(shot) -> int:
    """Distinct colours in a screenshot (H, W, 3), sampled: 1 for a blank screen, hundreds for a scene."""
    return len(np.unique(shot.reshape(-1, shot.shape[-1])[::7], axis=0))


def start(display, args, cwd):
    return subprocess.Popen([PY, *args], env=x_env(display), cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


PROBE = textwrap.dedent("""
    import json, subprocess, sys, time, numpy as np
    from minihil import env as E, keymap, teleop
    env = E.make("insert"); env.reset(seed=0)
    viewer = teleop.Viewer(env)
    win = None
    while not win:
        win = subprocess.run(["xdotool", "search", "--name", "MuJoCo"], capture_output=True, text=True).stdout.split()
    names = sorted({n for axes in keymap.LAYOUTS.values() for a in axes for n in (a.plus, a.minus)} | set(keymap.CONTROL_KEYS))
    h = viewer.handle
    def look():
        return [list(h.opt.flags), list(h.opt.geomgroup), list(h.opt.sitegroup), int(h.cam.type), env.data.qpos.tolist()]
    def press(*names):  # then give the viewer 0.4 s to act on them, syncing as a training loop does
        subprocess.run(["xdotool", "key", "--window", win[0], *names], check=True)
        end = time.time() + 0.4
        while time.time() < end:
            viewer.sync(); time.sleep(0.02)
    changed = {}
    before = look()
    press(*[keymap.XDOTOOL[n] for n in names])   # every key once: any toggle would show
    got = {k for _, k in viewer.poll()}
    changed["ours"] = look() != before
    before = look()
    press("BackSpace")                          # the viewer's reset key
    changed["BackSpace"] = look() != before
    before = look()
    press("j")                                  # a key the viewer does use (joint display)
    changed["j"] = look() != before
    print(json.dumps({"changed": changed, "received": sorted(got), "wanted": sorted(keymap.KEY[n] for n in names)}))
    viewer.close()
""")


def test_key_map_keys_reach_the_callback_and_leave_the_viewer_alone(display, tmp_path):
    proc = start(display, ["-c", PROBE], tmp_path)
    out = finish(proc, timeout=60)
    assert proc.returncode == 0, out
    result = json.loads(out.strip().splitlines()[-1])
    assert set(result["wanted"]) <= set(result["received"])            # every key reached us
    assert result["changed"].pop("j")                                   # 'j' toggles a flag: the probe sees changes
    assert not result["changed"]["BackSpace"]                          # the viewer's reset is undone
    assert not result["changed"]["ours"]                               # our keys change nothing in the viewer


@pytest.fixture(scope="module")
def recorded(display, tmp_path_factory):
    """One demo recorded by key presses: Enter (start), Up Up (v_x 0.5); 12 steps, time limit."""
    from PIL import ImageGrab
    folder = tmp_path_factory.mktemp("teleop")
    out = folder / "demos.npz"
    proc = start(display, ["-m", "minihil.teleop", "--task", "insert", "--demos", "1", "--max-steps", "12",
                           "--keep-failures", "--speed", "2", "--who", "xdotool", "--out", str(out)], folder)
    win = window(display, proc)
    end = time.time() + 15
    while True:  # the first frames of a new window may be black: wait (bounded) for a drawn one
        shot = np.asarray(ImageGrab.grab(xdisplay=display))
        if colours(shot) > 50 or time.time() > end:
            break
        time.sleep(0.1)
    keys(display, win, "Return", "Up", "Up")
    log = finish(proc)
    assert proc.returncode == 0, log
    return out, shot, log


def test_teleop_records_a_demo_by_keyboard(recorded):
    from minihil import demos
    out, shot, log = recorded
    assert "1 demos in" in log
    episodes, prov = demos.load_demos(str(out), task="insert", action_dim=6)
    assert prov["who"] == "xdotool" and prov["device"] == "keyboard" and prov["max_steps"] == 12
    (ep,) = episodes
    assert len(ep["action"]) == 12
    a = ep["action"]
    assert set(np.round(a[:, 0], 2)) <= {0.0, 0.25, 0.5} and a[-1, 0] == 0.5   # Up, Up: v_x 0.5
    np.testing.assert_array_equal(a[:, 1:], 0.0)
    moved = ep["next_obs"]["tcp_pose"][-1, :3] - ep["obs"]["tcp_pose"][0, :3]
    assert moved[0] > 0.01 and abs(moved[1]) < 0.003            # the robot went the commanded way


def test_viewer_screenshot_is_not_blank(recorded):
    _, shot, _ = recorded
    assert shot.ndim == 3 and shot.shape[0] >= 100
    assert shot.std() > 10 and colours(shot) > 50, (shot.std(), colours(shot))


def test_keyboard_interventions_in_a_training_run(display, recorded, tmp_path):
    """The recorded demo trains (--demos-from) and the person takes over by Enter, drives with Up
    Up, and gives back by Enter: those steps are intervened and in the demo buffer."""
    from minihil import env as E, train
    from minihil.buffers import ReplayBuffer
    demo_file, _, _ = recorded
    run = tmp_path / "run"
    proc = start(display, ["-m", "minihil.train", "--task", "insert", "--obs", "state", "--demos-from", str(demo_file),
                           "--human", "keyboard", "--human-speed", "8", "--steps", "100", "--learning-starts", "1000",
                           "--checkpoint-every", "1", "--num-qs", "2", "--hidden", "16", "--batch-size", "16",
                           "--eval-trials", "1", "--no-gif", "--out", str(run)], tmp_path)
    win = window(display, proc)
    seen = wait_for_line(proc, "demos:")  # the demos are in: the actor starts next
    keys(display, win, "Return", "Up", "Up")
    time.sleep(0.5)
    keys(display, win, "Return")
    log = seen + finish(proc)
    assert proc.returncode == 0, log
    result = json.load(open(run / "eval.json"))
    assert result["demo_transitions"] == 12
    assert 0 < result["intervention_transitions"] < 100, result
    space = E.make("insert").observation_space
    keys_ = train.policy_keys(space, "state")
    demo = ReplayBuffer(1000, {k: space[k] for k in keys_}, 6)
    demo.load(str(run / "checkpoint" / "demo_buffer.npz"))
    taken = demo.transitions()["action"][12:]               # after the recorded demo: the takeover
    assert len(taken) == result["intervention_transitions"]
    assert set(np.round(taken[:, 0], 2)) <= {0.0, 0.25, 0.5} and 0.5 in np.round(taken[:, 0], 2)
    np.testing.assert_array_equal(taken[:, 1:], 0.0)


# ---------------------------------------------------------------------------------------------
# The viewer going away under the person: a message saying what is kept, never Xlib's exit(1)

def test_a_destroyed_window_ends_teleop_with_a_message_and_keeps_the_demos(display, tmp_path):
    """xdotool windowclose destroys the window (no window manager's close): Xlib used to end the
    process with "X Error of failed request: BadDrawable" and exit code 1."""
    from minihil import demos
    out = tmp_path / "demos.npz"
    proc = start(display, ["-m", "minihil.teleop", "--task", "insert", "--demos", "3", "--max-steps", "8",
                           "--keep-failures", "--speed", "8", "--out", str(out)], tmp_path)
    win = window(display, proc)
    keys(display, win, "Return", "Up")
    seen = wait_for_line(proc, "episode kept")  # one demo is on disk
    keys(display, win, "Return")                # recording the next one
    subprocess.run([XDOTOOL, "windowclose", win], env=x_env(display), check=True, capture_output=True, timeout=10)
    log = seen + finish(proc)
    assert proc.returncode == 1, log
    assert "X Error of failed request" not in log
    assert re.search(r"minihil.teleop: the viewer window is gone \(X error \w+ on request [\d.]+\)", log), log
    assert f"demos kept in {out}: 1; record more with python -m minihil.teleop --append" in log
    (ep,), _ = demos.load_demos(str(out), task="insert", action_dim=6)
    assert len(ep["action"]) == 8 and ep["action"][-1, 0] == 0.25


def test_a_lost_x_server_ends_training_with_a_message_and_keeps_the_checkpoint(recorded, tmp_path):
    """The X server dies under a --human keyboard run (Xvfb killed): Xlib's fatal IO error ends
    the process, now with the message and the run folder's checkpoint to continue from."""
    from minihil import runfolder
    demo_file, _, _ = recorded
    run = tmp_path / "run"
    with xvfb() as (server, name):
        proc = start(name, ["-m", "minihil.train", "--task", "insert", "--obs", "state", "--demos-from",
                            str(demo_file), "--human", "keyboard", "--human-speed", "8", "--steps", "2000",
                            "--learning-starts", "5000", "--num-qs", "2", "--hidden", "16", "--batch-size", "16",
                            "--eval-trials", "1", "--no-gif", "--out", str(run)], tmp_path)
        window(name, proc)
        seen = wait_for_line(proc, "demos:")  # the first checkpoint is taken once the demos are in
        while not os.path.exists(run / runfolder.CHECKPOINT / "state.json"):
            if proc.poll() is not None:
                pytest.fail(seen + finish(proc))
            time.sleep(0.1)
        server.kill()
        log = seen + finish(proc)
    assert proc.returncode == 1, log
    assert "XIO:" not in log and "fatal IO error" not in log
    assert f"connection to the X server (DISPLAY={name}) was lost" in log, log
    assert f"{run} keeps its last checkpoint: continue with python -m minihil.train --resume {run}" in log
    state = json.load(open(run / runfolder.CHECKPOINT / "state.json"))
    assert state["counters"]["demo_transitions"] == 12
