"""The person's devices without a display: key map -> action, SpaceMouse mapping, the keyboard
human's takeovers, the viewer's undo of its own keys and its end, demo files and their replay."""
import json
import os
import re

import mujoco
import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from minihil import env as E
from minihil import demos, keymap, spacemouse, teleop, train
from minihil import viewer as viewer_lib
from minihil.buffers import ReplayBuffer
from minihil.keymap import KEY


@pytest.mark.parametrize("task", sorted(keymap.LAYOUTS))
def test_every_axis_key_steps_its_own_axis(task):
    axes = keymap.LAYOUTS[task]
    for i, ax in enumerate(axes):
        for key, sign in ((ax.plus, 1.0), (ax.minus, -1.0)):
            state, command = keymap.press(keymap.KeyState.zeros(len(axes)), axes, KEY[key])
            assert command is None
            want = np.zeros(len(axes), np.float32)
            want[i] = sign * (1.0 if ax.kind == "gripper" else keymap.STEP)
            np.testing.assert_array_equal(state.value, want, err_msg=f"{task}: key {key}")
            if ax.kind == "flick":  # a flick axis moves nothing until the flick key
                np.testing.assert_array_equal(keymap.next_action(state, axes)[0], 0.0)
                state, _ = keymap.press(state, axes, KEY["period"])
                first, state = keymap.next_action(state, axes)
                second, state = keymap.next_action(state, axes)
                third, _ = keymap.next_action(state, axes)
                np.testing.assert_array_equal(first, want)
                np.testing.assert_array_equal(second, -want)
                np.testing.assert_array_equal(third, 0.0)
            else:
                np.testing.assert_array_equal(keymap.next_action(state, axes)[0], want)


@pytest.mark.parametrize("task", sorted(keymap.LAYOUTS))
def test_control_keys_and_unknown_keys(task):
    axes = keymap.LAYOUTS[task]
    table = keymap.key_table(axes)
    assert len(table) == 2 * len(axes) + len(keymap.CONTROL_KEYS)  # no key does two things
    moving = keymap.KeyState(np.full(len(axes), 0.5, np.float32))
    for name, command in keymap.CONTROL_KEYS.items():
        state, got = keymap.press(moving, axes, KEY[name])
        assert got == command
        if command == "stop":  # motion stops; a gripper keeps its command
            want = [0.5 if ax.kind == "gripper" else 0.0 for ax in axes]
            np.testing.assert_array_equal(state.value, want)
        elif command != "flick":
            assert state is moving
    state, got = keymap.press(moving, axes, 65)  # 'A': not in the map
    assert got is None and state is moving


def test_taps_accumulate_clip_and_hold():
    axes = keymap.LAYOUTS["insert"]
    up, down = KEY["up"], KEY["down"]
    # two taps before step 0, one opposite tap before step 3, Space before step 5
    actions = keymap.run_keys(axes, {0: [up, up], 3: [down], 5: [KEY["space"]]}, steps=7)
    np.testing.assert_allclose(actions[:, 0], [0.5, 0.5, 0.5, 0.25, 0.25, 0, 0])
    np.testing.assert_array_equal(actions[:, 1:], 0.0)
    full = keymap.run_keys(axes, {0: [up] * 9}, steps=1)  # autorepeat of a held key: full scale
    assert full[0, 0] == 1.0


def test_held_rate_integrates_to_the_commanded_motion():
    """Two taps of Up, held for N steps: the tcp moves +x by about N * dt * 0.5 * 0.1 m/s."""
    env = E.make("insert")
    obs, _ = env.reset(seed=3)
    n = 6
    actions = keymap.run_keys(keymap.LAYOUTS["insert"], {0: [KEY["up"], KEY["up"]]}, steps=n)
    for a in actions:
        obs, *_ = env.step(a)
    commanded = actions[:, 0].sum() * env.dt * 0.1  # m, the integral of the twist (0.1 m/s full scale)
    assert commanded == pytest.approx(0.03)
    moved = obs["tcp_pose"][:3]
    assert moved[0] == pytest.approx(commanded, rel=0.3)
    assert abs(moved[1]) < 0.1 * commanded and abs(moved[2]) < 0.1 * commanded


def test_layout_checks_the_action_size():
    with pytest.raises(ValueError, match="3 axes.*6 entries"):
        keymap.layout("flip", 6)
    with pytest.raises(ValueError, match="no keyboard layout for task 'stack'"):
        keymap.layout("stack", 3)


# ---------------------------------------------------------------------------------------------
# SpaceMouse: device states in pyspacemouse's format (t, x, y, z, roll, pitch, yaw, buttons)

RECORDED = [  # hand-written readings: at rest, pushed forward, twisted, pressed down past the dead zone
    {"t": 0.00, "x": 0.02, "y": -0.05, "z": 0.0, "roll": 0.0, "pitch": 0.01, "yaw": 0.0, "buttons": [0, 0]},
    {"t": 0.01, "x": 0.55, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0, "buttons": [1, 0]},
    {"t": 0.02, "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 1.0, "buttons": [1, 0]},
    {"t": 0.03, "x": 0.0, "y": 0.0, "z": -1.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0, "buttons": [0, 1]},
]


def test_spacemouse_maps_recorded_states():
    axes = keymap.LAYOUTS["insert"]
    got = np.array([spacemouse.device_action(s, axes) for s in RECORDED])
    want = np.zeros((4, 6), np.float32)
    want[1, 0] = 0.5          # x 0.55 -> (0.55 - 0.1) / 0.9
    want[2, 5] = -1.0         # yaw +1 -> w_z -1
    want[3, 2] = 1.0          # z -1 (cap pushed down) -> v_z +1 (tcp z points down)
    np.testing.assert_allclose(got, want, atol=1e-6)
    flip = spacemouse.device_action(RECORDED[3], keymap.LAYOUTS["flip"])
    np.testing.assert_allclose(flip, [0.0, -1.0, 0.0])
    grip = spacemouse.device_action(RECORDED[0], keymap.LAYOUTS["pick_insert"], gripper=1.0)
    assert grip[6] == 1.0 and np.all(grip[:6] == 0.0)
    edges = [spacemouse.button_edges(a["buttons"], b["buttons"]) for a, b in zip(RECORDED, RECORDED[1:])]
    assert edges == [[0], [], [1]]
    # a reading with NaN axes (a driver glitch): those axes rest, the action stays finite
    glitch = dict(RECORDED[1], x=float("nan"), yaw=float("nan"))
    np.testing.assert_array_equal(spacemouse.device_action(glitch, axes), np.zeros(6, np.float32))


class FakeDevice:
    def __init__(self, states):
        self.states = list(states)

    def read(self):
        return self.states.pop(0)


def test_spacemouse_human_takes_over_on_button_0():
    env = E.make("insert")
    env.reset(seed=0)
    human = teleop.SpaceMouseHuman(env, "insert", speed=1000.0, device=FakeDevice(RECORDED))
    human.reset(np.random.default_rng(0))
    out = [human.intervene(env, None, np.zeros(6)) for _ in RECORDED]
    assert out[0] is None                                  # button 0 not pressed yet
    np.testing.assert_allclose(out[1], [0.5, 0, 0, 0, 0, 0], atol=1e-6)   # the press takes over
    np.testing.assert_allclose(out[2], [0, 0, 0, 0, 0, -1.0], atol=1e-6)  # still held: no toggle
    np.testing.assert_allclose(out[3], [0, 0, 1.0, 0, 0, 0], atol=1e-6)


def test_open_device_without_a_device_is_a_clear_error():
    # With the [spacemouse] extra installed (CI installs it) this exercises the real
    # pyspacemouse.open(): no device on this machine, so a ValueError saying what is missing;
    # without the extra, the ValueError says how to install it. Never a bare RuntimeError.
    with pytest.raises(ValueError, match="SpaceMouse|pyspacemouse"):
        spacemouse.open_device()


def test_open_device_reads_through_a_2x_device_object(monkeypatch):
    # pyspacemouse 2.x: open() returns the device, read() is its method (1.x read through the module)
    import sys
    import types
    fake = types.ModuleType("pyspacemouse")
    fake.open = lambda: FakeDevice(RECORDED)
    monkeypatch.setitem(sys.modules, "pyspacemouse", fake)
    device = spacemouse.open_device()
    assert device.read() is RECORDED[0]
    fake.open = lambda: True          # 1.x
    fake.read = lambda: RECORDED[1]
    assert spacemouse.open_device().read() is RECORDED[1]


# ---------------------------------------------------------------------------------------------
# The keyboard human with a stand-in viewer

class FakeViewer:
    """Gives scripted key presses, one list per step."""
    def __init__(self, presses, ended=None):
        self.presses = list(presses)
        self.shown = []
        self.why = ended

    def ended(self):
        return self.why

    def poll(self):
        keys = self.presses.pop(0) if self.presses else []
        return [(0.0, k) for k in keys]

    def show(self, keys_text, status):
        self.shown.append(status[0])

    def sync(self):
        pass

    def close(self):
        pass


def test_keyboard_human_takes_over_and_gives_back():
    env = E.make("insert")
    env.reset(seed=0)
    enter, up = KEY["enter"], KEY["up"]
    viewer = FakeViewer([[up], [enter, up, up], [], [KEY["minus"]], [enter], [], [enter]])
    human = teleop.KeyboardHuman(env, "insert", speed=1000.0, viewer=viewer)
    human.reset(np.random.default_rng(0))
    out = [human.intervene(env, None, np.zeros(6)) for _ in range(6)]
    assert out[0] is None                                   # a tap without control moves nothing
    for a in out[1:4]:                                      # Enter, then two taps: v_x 0.5
        np.testing.assert_array_equal(a, [0.5, 0, 0, 0, 0, 0])
    assert out[4] is None and out[5] is None                # Enter gives back
    assert human.pacer.speed == 4.0                         # '-': the next pace down in SPEEDS
    assert "YOU have control" in viewer.shown[1] and "policy acting" in viewer.shown[4]
    human.end_episode(False)
    human.reset(np.random.default_rng(0))                   # a new episode starts with the policy
    assert not human.control
    a = human.intervene(env, None, np.zeros(6))             # Enter: control, from rest
    np.testing.assert_array_equal(a, np.zeros(6))


def test_viewer_sync_undoes_the_viewers_reset():
    """Backspace in the viewer resets the simulation it shows (mj_resetData on the env's data);
    Viewer.sync puts the env's state back."""
    env = E.make("insert")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([0.5, 0, 0, 0, 0, 0], np.float32))
    qpos = env.data.qpos.copy()

    class Handle:
        def sync(self):
            mujoco.mj_resetData(env.model, env.data)   # what the viewer does on Backspace

        def is_running(self):
            return True

        def close(self):
            pass

    viewer = teleop.Viewer(env, launch=lambda *a, **k: Handle())
    viewer.sync()
    np.testing.assert_array_equal(env.data.qpos, qpos)
    obs, *_ = env.step(np.zeros(6, np.float32))        # and the env carries on from there
    assert obs["tcp_pose"][0] > 0.005


# ---------------------------------------------------------------------------------------------
# The viewer's end: closed, destroyed (an X error), its X server gone (minihil.viewer.XWatch). Under a
# real X server: tests/test_teleop.py.

class EndingHandle:
    """A stand-in viewer handle that counts the calls reaching it; ``running`` False: closed."""
    def __init__(self):
        self.running, self.calls = True, []

    def is_running(self):
        return self.running

    def sync(self):
        self.calls.append("sync")

    def set_texts(self, texts):
        self.calls.append("set_texts")

    def close(self):
        self.calls.append("close")


def test_x_watch_records_the_first_x_error_and_names_it():
    x = viewer_lib.XWatch(":7")
    assert x.reason() is None
    assert x.on_error(9, 130, 3) == 0                   # BadDrawable, MIT-SHM's PutImage
    x.on_error(3, 4, 0)                                 # later errors (GLFW's teardown) only counted
    assert x.error == (9, 130, 3) and x.errors == 2
    assert "window is gone (X error BadDrawable on request 130.3)" in x.reason()
    x.reset()                                           # a new window: the old errors are forgotten
    assert x.reason() is None and x.errors == 0
    x.on_error(200, 1, 0)
    assert "X error code 200 on request 1.0" in x.reason()
    assert x.watches(1234)                              # the viewer is not open yet: any connection
    x.connection = 1234                                 # GLFW's: only its errors are the viewer's
    assert x.watches(1234) and not x.watches(5678)


def test_x_watch_on_a_lost_x_server_ends_the_process_with_what_is_kept(capsys):
    codes = []
    x = viewer_lib.XWatch(":7", grace=0.0, exit=codes.append)
    x.end_if_lost()                                     # nothing lost: nothing happens
    assert codes == [] and capsys.readouterr().err == ""
    x.kept = lambda: "demos kept in d.npz: 3"
    x.on_io_error()                                     # (Xlib would exit after it returned)
    assert x.lost and codes == [1]
    err = capsys.readouterr().err
    assert "connection to the X server (DISPLAY=:7) was lost" in err and "demos kept in d.npz: 3" in err
    x.reported = True                                   # the env's thread gave the message already
    x.end_if_lost()
    assert codes == [1, 1] and capsys.readouterr().err == ""


def test_x_handlers_are_only_installed_on_x(monkeypatch):
    monkeypatch.setattr(viewer_lib, "_X", {})
    monkeypatch.delenv("DISPLAY", raising=False)        # EGL headless, Wayland only
    assert viewer_lib.watch_x() is None
    monkeypatch.setattr(viewer_lib, "_X", {})
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(viewer_lib.sys, "platform", "darwin")
    assert viewer_lib.watch_x() is None


def test_an_ended_viewer_is_left_alone_and_says_why():
    env = E.make("insert")
    env.reset(seed=0)
    handle = EndingHandle()
    viewer = teleop.Viewer(env, launch=lambda *a, **k: handle)
    viewer.x = viewer_lib.XWatch(":7")
    viewer.sync()
    viewer.show(("k", "m"), ("s", ""))
    assert handle.calls == ["sync", "set_texts"] and viewer.running() and not viewer.failed()
    viewer.x.on_error(9, 130, 3)                        # the window was destroyed under it
    viewer.sync()
    viewer.show(("k", "m"), ("s", ""))                  # (MuJoCo's set_texts would crash now)
    assert handle.calls == ["sync", "set_texts"]
    assert "BadDrawable" in viewer.ended() and viewer.failed() and not viewer.running()
    viewer.x.reset()
    handle.running = False                              # the window manager's close
    assert viewer.ended() == "the viewer window was closed" and not viewer.failed()
    viewer.x.lost = True
    viewer.close()                                      # its thread waits in Xlib: not joined
    assert "close" not in handle.calls


def test_keyboard_human_stops_the_run_when_its_viewer_ends(tmp_path):
    from minihil.runfolder import CHECKPOINT
    env = E.make("insert")
    env.reset(seed=0)
    run_dir = str(tmp_path / "run")
    viewer = FakeViewer([[], []])
    human = teleop.KeyboardHuman(env, "insert", speed=1000.0, viewer=viewer, run_dir=run_dir)
    human.reset(np.random.default_rng(0))
    assert human.intervene(env, None, np.zeros(6)) is None
    viewer.why = "the viewer window was closed"
    with pytest.raises(teleop.ViewerGone, match="window was closed; .* stops here .at step 1 of episode 1.. "
                                                 "no checkpoint had been taken yet.*run the same command again"):
        human.intervene(env, None, np.zeros(6))
    os.makedirs(os.path.join(run_dir, CHECKPOINT))
    with pytest.raises(teleop.ViewerGone, match=f"{re.escape(run_dir)} keeps its last checkpoint: continue with "
                                                 f"python -m minihil.train --resume {re.escape(run_dir)}"):
        human.intervene(env, None, np.zeros(6))


def test_pacer_speed_steps():
    pacer = teleop.Pacer(0.1, 1.0)
    pacer.change("faster", top=1.0)
    assert pacer.speed == 1.0                 # never above the start speed (or 1)
    pacer.change("slower", top=1.0)
    pacer.change("slower", top=1.0)
    assert pacer.speed == 0.25
    pacer.change("faster", top=1.0)
    assert pacer.speed == 0.5
    with pytest.raises(ValueError, match="speed must be > 0"):
        teleop.Pacer(0.1, 0.0)


# ---------------------------------------------------------------------------------------------
# Demo files

def keyboard_episodes(task, seeds, steps):
    """Episodes driven by scripted taps (as a person at the keyboard would), for demo files."""
    env = E.make(task)
    axes = keymap.LAYOUTS[task]
    key = KEY[axes[0].plus]
    episodes = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        rows = []
        for a in keymap.run_keys(axes, {0: [key, key]}, steps=steps):
            next_obs, r, term, trunc, info = env.step(a)
            rows.append((obs, a, r, next_obs, 0.0 if term else 1.0, float(term or trunc)))
            obs = next_obs
        o, a, r, o2, m, d = zip(*rows)
        episodes.append({"seed": seed, "success": bool(info["success"]), "action": np.stack(a),
                         "reward": np.array(r, np.float32), "mask": np.array(m, np.float32),
                         "done": np.array(d, np.float32),
                         "obs": {k: np.stack([x[k] for x in o]) for k in o[0]},
                         "next_obs": {k: np.stack([x[k] for x in o2]) for k in o2[0]}})
    return env, episodes


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    env, episodes = keyboard_episodes("insert", [11, 12], steps=8)
    path = str(tmp_path_factory.mktemp("demos") / "demos.npz")
    prov = {"task": "insert", "seed": 0, "who": "test", "date_utc": "2026-12-16T00:00:00Z",
            "action_dim": 6, "device": "keyboard"}
    demos.save_demos(path, episodes, prov, env.observation_space)
    return path, episodes


def test_demo_file_round_trip_and_replay(demo_file):
    path, episodes = demo_file
    loaded, prov = demos.load_demos(path, task="insert", action_dim=6)
    assert prov["who"] == "test" and prov["episodes"] == 2 and prov["transitions"] == 16
    assert prov["format"] == demos.DEMO_FORMAT and prov["version"] == demos.DEMO_VERSION
    for a, b in zip(loaded, episodes):
        assert a["seed"] == b["seed"]
        np.testing.assert_array_equal(a["action"], b["action"])
        np.testing.assert_array_equal(a["obs"]["tcp_pose"], b["obs"]["tcp_pose"])
    # it is a ReplayBuffer file too
    buf = ReplayBuffer(16, E.make("insert").observation_space, 6)
    buf.load(path)
    assert len(buf) == 16
    # replay in the training env: same observations, done on the recording's last step
    env = E.make("insert")
    keys = train.policy_keys(env.observation_space, "state")
    replayed, _ = demos.replay_demos(env, path, keys, "insert")
    for a, b in zip(replayed, episodes):
        np.testing.assert_allclose(a["next_obs"]["tcp_pose"], b["next_obs"]["tcp_pose"], atol=1e-6)
        np.testing.assert_array_equal(a["done"], [0] * 7 + [1])
        np.testing.assert_array_equal(a["mask"], 1.0)


def test_bad_demo_files_name_the_file(demo_file, tmp_path):
    path, episodes = demo_file
    with pytest.raises(ValueError, match=f"demo file {path} holds demos of task 'insert', expected 'flip'"):
        demos.load_demos(path, task="flip")
    with pytest.raises(ValueError, match="actions of size 6, the env's action has 3"):
        demos.load_demos(path, action_dim=3)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(open(path, "rb").read()[:500])
    with pytest.raises(ValueError, match=f"demo file {cut}: not a readable .npz file"):
        demos.load_demos(str(cut))
    plain = tmp_path / "plain.npz"   # a replay buffer file without the demo provenance
    ReplayBuffer(4, E.make("insert").observation_space, 6).save(str(plain))
    with pytest.raises(ValueError, match=f"demo file {plain} is not a minihil demo file"):
        demos.load_demos(str(plain))
    with pytest.raises(ValueError, match="does not exist"):
        demos.load_demos(str(tmp_path / "none.npz"))
    # a file whose seeds were changed no longer replays into the recorded episodes
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["episode_seed"] = arrays["episode_seed"] + 1
    moved = tmp_path / "moved.npz"
    np.savez(moved, **arrays)
    env = E.make("insert")
    with pytest.raises(ValueError, match=f"demo file {moved}: replaying episode 0 .* does not reproduce"):
        demos.replay_demos(env, str(moved), ["tcp_pose"], "insert")
    meta = json.loads(str(arrays["meta"][0]))
    meta["demos"]["transitions"] = 99
    arrays["meta"] = np.array([json.dumps(meta)])
    np.savez(tmp_path / "lying.npz", **arrays)
    with pytest.raises(ValueError, match="damaged|do not match"):
        demos.load_demos(str(tmp_path / "lying.npz"))


def test_train_demos_from_smoke(demo_file, tmp_path):
    path, _ = demo_file
    out = tmp_path / "run"
    argv = ["--task", "insert", "--obs", "state", "--demos-from", path, "--steps", "30",
            "--learning-starts", "10", "--batch-size", "16", "--num-qs", "2", "--hidden", "16",
            "--human", "none", "--eval-trials", "1", "--no-gif", "--out", str(out)]
    assert train.main(argv) == 0
    result = json.load(open(out / "eval.json"))
    assert result["demo_transitions"] == 16 and result["updates"] > 0
    keys = train.policy_keys(E.make("insert").observation_space, "state")
    demo = ReplayBuffer(100, {k: E.make("insert").observation_space[k] for k in keys}, 6)
    demo.load(os.path.join(out, "checkpoint", "demo_buffer.npz"))
    np.testing.assert_array_equal(demo.transitions()["action"], np.concatenate([e["action"] for e in demo_file[1]]))
    # another task's demos: a clear error, nothing trained
    bad = ["--task", "flip", "--obs", "state", "--demos-from", path, "--steps", "10", "--out", str(tmp_path / "b")]
    assert train.main(bad) == 1
    assert train.main(["--task", "insert", "--obs", "state", "--demos-from", str(tmp_path / "no.npz"),
                       "--out", str(tmp_path / "c")]) == 1
    # a damaged demo file is refused before the run folder is written (it used to leave a
    # config.json there, so that the same command, with a good file, needed --overwrite)
    damaged = tmp_path / "damaged.npz"
    raw = bytearray(open(path, "rb").read())
    raw[len(raw) // 2] ^= 0xFF
    damaged.write_bytes(bytes(raw))
    assert train.main(["--task", "insert", "--obs", "state", "--demos-from", str(damaged), "--steps", "10",
                       "--out", str(tmp_path / "d")]) == 1
    assert train.main(["--task", "insert", "--obs", "state", "--algo", "bc", "--demos-from", str(damaged),
                       "--out", str(tmp_path / "e")]) == 1
    assert not any((tmp_path / d).exists() for d in "bde")


# ---------------------------------------------------------------------------------------------
# The learner beside a person: updates in a thread

class StubAgent:
    rows_per_update = 2

    def __init__(self, bad_at=None):
        self.n, self.bad_at = 0, bad_at

    def update(self, batch):
        self.n += 1
        return {"loss/critic": float("nan") if self.n == self.bad_at else 1.0 * self.n}

    def actor_params(self):
        return {"w": np.full(2, float(self.n))}

    def state_dict(self):
        return {"n": np.array(self.n)}


def stub_learner(bad_at=None):
    from minihil.buffers import sample_symmetric
    from minihil.learner import Learner
    space = {"x": E.Box((2,), np.float32, -1, 1)}
    demo, rl = ReplayBuffer(10, space, 1), ReplayBuffer(10, space, 1)
    for b in (demo, rl):
        b.add({"x": np.zeros(2)}, [0.0], 0.0, {"x": np.zeros(2)}, 1.0, 0.0)
    return Learner(StubAgent(bad_at), demo, rl, lambda o: o["x"], sample_symmetric, np.random.default_rng(0))


def test_background_learner_runs_every_owed_update():
    from minihil.learner import BackgroundLearner
    bg = BackgroundLearner(stub_learner())
    bg.update(3)
    bg.update(2)
    learner = bg.stop()
    assert learner.updates == 5 and learner.agent.n == 5
    assert bg.snapshot()["actor/w"][0] == 5.0          # the snapshot after the last update


def test_background_learner_raises_a_non_finite_loss():
    from minihil.learner import BackgroundLearner
    from minihil.rlpd import NonFiniteLossError
    bg = BackgroundLearner(stub_learner(bad_at=2))
    bg.update(4)
    with pytest.raises(NonFiniteLossError, match="update 2"):
        bg.stop()


def test_viewer_without_a_display_says_what_to_do(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match="needs a display and DISPLAY is not set.*Xvfb"):
        teleop.Viewer(E.make("insert"))
    # a DISPLAY where no X server runs: MuJoCo's GLFW would end the process with no message
    monkeypatch.setenv("DISPLAY", ":12345")
    with pytest.raises(ValueError, match="no X server runs on DISPLAY=:12345 .*Xvfb :12345"):
        teleop.Viewer(E.make("insert"))


def test_damaged_demo_provenance_and_episode_arrays_are_refused_by_name(demo_file, tmp_path):
    path, _ = demo_file
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"][0]))

    def damaged(name, **change):
        out = tmp_path / f"{name}.npz"
        np.savez(out, **dict(arrays, **change))
        return str(out)

    def with_prov(name, **prov):
        m = dict(meta, demos=dict(meta["demos"], **prov))
        return damaged(name, meta=np.array([json.dumps(m)]))

    cases = [  # (file, what the message says); before the check: MemoryError, TypeError, bare ValueError
        (damaged("no_json", meta=np.array(["{"])), "cannot be read .its 'meta' entry is not one JSON text"),
        (damaged("empty_meta", meta=np.array([], "U1")), "cannot be read"),
        (with_prov("huge", transitions=10 ** 12), "provenance says 1000000000000 transitions"),
        (with_prov("none", transitions=None), "provenance says None transitions"),
        (with_prov("episodes", episodes=7), "provenance says 7 episodes"),
        (damaged("text_seeds", episode_seed=np.array(["a", "b"])), "array 'episode_seed' is <U1"),
        (damaged("negative_seed", episode_seed=np.array([-5, 3])), "episode seeds must be in 0..2\\^63-1"),
        (damaged("int_success", episode_success=np.array([2, 0])), "array 'episode_success' is int64"),
    ]
    for bad, message in cases:
        with pytest.raises(ValueError, match=f"demo file {re.escape(bad)}:? .*{message}"):
            demos.load_demos(bad, task="insert", action_dim=6)


def test_teleop_refuses_an_out_folder_it_cannot_write_before_the_viewer_opens(monkeypatch, tmp_path, capsys):
    # (it used to open the viewer and fail with a traceback on saving the person's first demo)
    monkeypatch.setenv("DISPLAY", ":12345")   # no such display: the viewer must not be reached
    out = tmp_path / "no_such_folder" / "demos.npz"
    assert teleop.main(["--task", "insert", "--demos", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"--out {out}: its folder {out.parent} does not exist" in err
