"""Hostile input on the data path (review of 16 Dec 2026, findings 2, 4, 6, 13, 14, 15, 23): what the
buffers, demo files and run folders refuse, and what a failure leaves behind.

The probes are the review's (/tmp/review2: tamper.py edits a checkpoint's array, mkdemo*.py write
demo files with actions of 50 or on evaluation seeds), remade here with tiny runs.
"""
import json
import os
import shutil

import numpy as np
import pytest

import minihil  # noqa: F401  (MUJOCO_GL before mujoco)
from minihil import dqn, runfolder, train
from minihil import env as E
from minihil.actor import EVAL_SEED_BASE
from minihil.buffers import ReplayBuffer
from minihil.spaces import Box
from test_runfolder import hashes  # noqa: E402  ({path: sha256} of a folder)

SPACE = {"x": Box((2,), np.float32, -np.inf, np.inf)}




def tamper(path, key, edit):
    """tamper.py: replace array ``key`` of the .npz at ``path`` by ``edit(copy)``."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays[key] = edit(arrays[key].copy())
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def grasp_buffer(n=6):
    """A pick_insert-like buffer (A = 7, one gripper) with n consistent rows."""
    from minihil.wiring import grasp_rule
    buf = ReplayBuffer(20, SPACE, 7, extras=dqn.GRASP_COLUMNS, extras_rule=grasp_rule(1))
    for t in range(n):
        a = np.zeros(7, np.float32)
        a[-1] = dqn.GRIPPER_COMMANDS[t % 3]
        buf.add({"x": np.full(2, t, np.float32)}, a, 0.0, {"x": np.full(2, t + 1, np.float32)}, 1.0, 0.0,
                grasp_action=np.int64(t % 3), gripper_changed=False)
    return buf


# ---------------------------------------------------------------- finding 2: the grasp columns

def test_a_grasp_action_out_of_range_or_disagreeing_with_the_gripper_entry_is_refused(tmp_path):
    buf = grasp_buffer()
    close = np.zeros(7, np.float32)
    close[-1] = 1.0  # the gripper entry says "close": index 2
    row = ({"x": np.zeros(2, np.float32)}, close, 0.0, {"x": np.ones(2, np.float32)}, 1.0, 0.0)
    for bad, match in ((np.int64(7), r"grasp_action of row 0 is 7, expected 0\.\.2"),
                       (np.int64(-1), r"expected 0\.\.2"),
                       (np.int64(0), r"the gripper action 2 .*must agree"),
                       (np.uint64(2 ** 64 - 1), r"outside its column's int64 range")):
        with pytest.raises(ValueError, match=match):
            buf.add(*row, grasp_action=bad, gripper_changed=False)
    batch = dict(obs={"x": np.zeros((3, 2), np.float32)}, action=np.stack([close] * 3), reward=np.zeros(3),
                 next_obs={"x": np.ones((3, 2), np.float32)}, mask=np.ones(3), done=np.zeros(3),
                 gripper_changed=np.zeros(3, bool))
    with pytest.raises(ValueError, match="row 1 is 7"):  # the learner's check of a peer's batch (check_batch)
        buf.add_batch(**batch, grasp_action=np.array([2, 7, 2]))
    with pytest.raises(ValueError, match="must agree"):
        buf.add_batch(**batch, grasp_action=np.array([2, 2, 1]))
    assert len(buf) == 6
    buf.add_batch(**batch, grasp_action=np.array([2, 2, 2]))
    assert len(buf) == 9
    # A checkpoint's buffer with grasp_action 7 (tamper.py), or one that disagrees with its action.
    path = str(tmp_path / "rl_buffer.npz")
    buf.save(path)
    for edit, match in ((lambda g: np.full_like(g, 7), "grasp_action of row 0 is 7"),
                        (lambda g: (g + 1) % 3, "grasp_action of row 0 is 1, .*must agree")):
        bad = str(tmp_path / "bad.npz")
        shutil.copy(path, bad)
        tamper(bad, "extra/grasp_action", edit)
        other = grasp_buffer(2)
        with pytest.raises(ValueError, match=f"bad.npz: {match}"):
            other.load(bad)
        assert len(other) == 2  # unchanged


# ---------------------------------------------------------------- finding 4c: load = add's ranges

@pytest.mark.parametrize("key, edit, match", [
    ("mask", lambda a: np.where(np.arange(len(a)) == 3, 0.5, a), r"mask of row 3 is 0\.5, expected 0 or 1"),
    ("done", lambda a: np.full_like(a, 2.0), r"done of row 0 is 2,"),
    ("action", lambda a: a + 5.0, r"action of row 0 .*expected entries in \[-1, 1\]"),
    ("reward", lambda a: np.full_like(a, 1e30), r"reward of row 0 is 1e\+30"),
])
def test_load_refuses_what_add_refuses(tmp_path, key, edit, match):
    buf = ReplayBuffer(10, SPACE, 2)
    for t in range(5):
        buf.add({"x": np.full(2, t, np.float32)}, np.zeros(2), 1.0, {"x": np.full(2, t + 1, np.float32)}, 1.0, 0.0)
    path = str(tmp_path / "b.npz")
    buf.save(path)
    tamper(path, key, edit)
    other = ReplayBuffer(10, SPACE, 2)
    with pytest.raises(ValueError, match=match):
        other.load(path)
    assert len(other) == 0


def test_add_refuses_an_action_outside_the_action_space_and_an_absurd_reward():
    buf = ReplayBuffer(10, SPACE, 2)
    obs = {"x": np.zeros(2, np.float32)}
    with pytest.raises(ValueError, match=r"outside \[-1, 1\]"):
        buf.add(obs, [0.0, 50.0], 0.0, obs, 1.0, 0.0)
    with pytest.raises(ValueError, match="reward is 1e\\+30"):
        buf.add(obs, [0.0, 1.0], 1e30, obs, 1.0, 0.0)
    buf.add(obs, [-1.0, 1.0], 1.0, obs, 1.0, 0.0)  # the bounds themselves are fine
    assert len(buf) == 1


# ---------------------------------------------------------------- findings 4a, 13: demo files

def demo_file(path, seed=5, steps=4):
    """A demo file of one flip episode of zero actions from ``seed`` (as teleop writes it)."""
    from minihil import demos
    env = E.make("flip", obs="state")
    obs, _ = env.reset(seed=seed)
    o, o2 = [], []
    for _ in range(steps):
        o.append(obs)
        obs = env.step(np.zeros(3, np.float32))[0]
        o2.append(obs)
    keys = sorted(env.observation_space)
    ep = {"seed": seed, "success": False, "obs": {k: np.stack([x[k] for x in o]) for k in keys},
          "next_obs": {k: np.stack([x[k] for x in o2]) for k in keys}, "action": np.zeros((steps, 3), np.float32),
          "reward": np.zeros(steps, np.float32), "mask": np.ones(steps, np.float32),
          "done": (np.arange(steps) == steps - 1).astype(np.float32)}
    demos.save_demos(str(path), [ep], {"task": "flip", "seed": 0, "who": "test", "date_utc": "-",
                                       "action_dim": 3, "device": "script"}, env.observation_space)
    env.close()
    return str(path)


def test_a_demo_file_with_actions_outside_the_range_or_on_evaluation_seeds_is_refused(tmp_path):
    from minihil import demos
    good = demo_file(tmp_path / "good.npz")
    assert len(demos.load_demos(good, task="flip")[0]) == 1
    big = str(tmp_path / "big.npz")  # mkdemo.py big_actions: entries of +-50 (the env would clip them)
    shutil.copy(good, big)
    tamper(big, "action", lambda a: np.where(np.arange(a.size).reshape(a.shape) % 2, 50.0, a).astype(np.float32))
    with pytest.raises(ValueError, match=r"demo file .*big\.npz.*action of row 0 .*\[-1, 1\]"):
        demos.load_demos(big, task="flip")
    env = E.make("flip", obs="state")
    with pytest.raises(ValueError, match=r"big\.npz"):  # what train --demos-from replays
        demos.replay_demos(env, big, ["tcp_pose"], "flip")
    env.close()
    evil = str(tmp_path / "evalseeds.npz")  # mkdemo_eval.py: recorded on the evaluation's seeds
    shutil.copy(good, evil)
    tamper(evil, "episode_seed", lambda s: s * 0 + EVAL_SEED_BASE)
    with pytest.raises(ValueError, match=rf"evalseeds\.npz: episode 0 starts from seed {EVAL_SEED_BASE}, one of the evaluation"):
        demos.load_demos(evil, task="flip")


# ---------------------------------------------------------------- finding 6: --overwrite removes all

def test_clear_run_removes_visited_states_and_the_analysis_folder(tmp_path):
    from minihil import hgdagger
    assert hgdagger.VISITED in runfolder.RUN_FILES and "analysis" in runfolder.RUN_FILES
    (tmp_path / runfolder.CONFIG).write_text("{}")
    (tmp_path / hgdagger.VISITED).write_bytes(b"old states")
    (tmp_path / "analysis").mkdir()
    (tmp_path / "analysis" / "analysis.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("mine")
    assert set(runfolder.holds_run(tmp_path)) == {runfolder.CONFIG, hgdagger.VISITED, "analysis"}
    runfolder.clear_run(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["notes.txt"]


# ---------------------------------------------------------------- findings 14, 15, 23: run folders

FLIP = ["--task", "flip", "--obs", "state", "--demos", "1", "--batch-size", "8", "--num-qs", "2", "--hidden", "16",
        "--learning-starts", "10", "--checkpoint-every", "20", "--eval-trials", "0", "--no-gif"]


def test_a_run_that_fails_before_its_first_checkpoint_leaves_no_run_folder(tmp_path, capsys):
    """--buffer-capacity below the demos is refused (not silently cut to 3 transitions); the failure,
    after config.json was written, leaves nothing, so the command can simply be given again."""
    out = tmp_path / "run"
    assert train.main(FLIP + ["--steps", "20", "--buffer-capacity", "3", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--buffer-capacity 3: the demos hold" in err and "Traceback" not in err
    assert not out.exists() or runfolder.holds_run(out) == []
    assert train.main(FLIP + ["--steps", "20", "--out", str(out)]) == 0  # not "already holds a run"
    assert (out / "checkpoint").is_dir()


def test_the_refusals_name_a_next_step_the_command_has(tmp_path, capsys):
    """hgdagger and --algo bc have no --resume: their refusals say --overwrite."""
    half = tmp_path / "half"  # a folder with a config.json and no checkpoint
    half.mkdir()
    (half / runfolder.CONFIG).write_text("{}")
    for resumable in (True, False):
        with pytest.raises(ValueError, match="no checkpoint to continue from.*--overwrite") as e:
            runfolder.check_new_folder(str(half), False, resumable=resumable)
        assert "--resume" not in str(e.value)
    (half / runfolder.CHECKPOINT).mkdir()
    with pytest.raises(ValueError, match=f"--resume {half}"):
        runfolder.check_new_folder(str(half), False)
    with pytest.raises(ValueError, match="trains in one go") as e:
        runfolder.check_new_folder(str(half), False, resumable=False)
    assert "--resume" not in str(e.value)
    bc = tmp_path / "bc"
    cmd = ["--task", "flip", "--obs", "state", "--algo", "bc", "--demos", "1", "--bc-steps", "5", "--hidden", "16",
           "--eval-trials", "0", "--out", str(bc)]
    assert train.main(cmd) == 0
    capsys.readouterr()
    assert train.main(["--resume", str(bc)]) == 1
    assert "start it again with its command" in capsys.readouterr().err
    assert train.main(cmd) == 1
    err = capsys.readouterr().err
    assert "--overwrite" in err and "--resume" not in err


# ---------------------------------------------------------------- finding 2: a resume loses nothing

PICK = ["--task", "pick_insert", "--obs", "state", "--demos", "1", "--batch-size", "8", "--num-qs", "2",
        "--hidden", "16", "--learning-starts", "20", "--checkpoint-every", "30", "--log-every", "1000",
        "--eval-trials", "1", "--no-gif"]


@pytest.fixture(scope="module")
def finished_pick(tmp_path_factory):
    out = tmp_path_factory.mktemp("pick") / "run"
    assert train.main(PICK + ["--steps", "40", "--out", str(out)]) == 0
    assert (out / runfolder.POLICY).is_file()
    return out


def test_a_resume_from_a_checkpoint_with_bad_grasp_actions_is_refused_and_changes_nothing(finished_pick, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(finished_pick, out)
    tamper(out / "checkpoint" / "rl_buffer.npz", "extra/grasp_action", lambda g: np.full_like(g, 7))
    before = hashes(out)
    assert train.main(["--resume", str(out), "--steps", "60"]) == 1
    err = capsys.readouterr().err
    assert "rl_buffer.npz: grasp_action of row 0 is 7" in err and "Traceback" not in err
    assert hashes(out) == before


def test_a_resume_that_fails_before_its_first_checkpoint_keeps_the_finished_run(finished_pick, tmp_path, capsys,
                                                                               monkeypatch):
    """The review's probe died at the first update after policy.npz was deleted and config.json
    rewritten; any failure of the resumed training before it saves a checkpoint leaves both."""
    from minihil import learner, rlpd
    out = tmp_path / "run"
    shutil.copytree(finished_pick, out)
    keep = {name: (out / name).read_bytes() for name in (runfolder.POLICY, runfolder.CONFIG, runfolder.EVAL)}

    def poisoned(self, n):
        raise rlpd.NonFiniteLossError("critic loss is [inf] (test)")
    monkeypatch.setattr(learner.Learner, "update", poisoned)
    assert train.main(["--resume", str(out), "--steps", "80"]) == 1
    assert "inf" in capsys.readouterr().err
    assert {name: (out / name).read_bytes() for name in keep} == keep
    monkeypatch.undo()  # and a resume that does train on replaces them (policy.npz: the new final one)
    assert train.main(["--resume", str(out), "--steps", "80"]) == 0
    config = json.loads((out / runfolder.CONFIG).read_text())
    assert [r["steps"] for r in config["resumed"]] == [80]
    assert (out / runfolder.POLICY).read_bytes() != keep[runfolder.POLICY]
