"""The run folder never loses anything: kills and resumes, damaged files, foreign folders, bad flags.

Tiny --obs state runs of flip with the scripted human (a dozen episodes, interventions in most):
the budget of 150 steps ends in the middle of an episode, so the final checkpoint is mid-episode.
"""
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from minihil import actor as actor_lib
from minihil import metrics, runfolder, train

TINY = ["--task", "flip", "--obs", "state", "--human", "scripted", "--demos", "1", "--batch-size", "16", "--num-qs", "2",
        "--hidden", "16", "--learning-starts", "40", "--checkpoint-every", "40", "--log-every", "30",
        "--itv-p-start", "0.5", "--itv-off-course", "0.0", "--eval-trials", "1", "--no-gif"]
STEPS = 150


def run(out, steps=STEPS, *extra):
    return train.main(TINY + ["--steps", str(steps), "--out", str(out), *extra])


def resume(out, *extra):
    return train.main(["--resume", str(out), *extra])


def hashes(folder) -> dict:
    """{relative path: sha256} of every file under ``folder``."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, folder)] = hashlib.sha256(f.read()).hexdigest()
    return out


def eval_without_wall(folder):
    ev = json.loads((folder / "eval.json").read_text())
    ev.pop("wall_seconds")
    return ev


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run of STEPS steps (its budget cuts an episode)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    assert run(out) == 0
    return out


class Killed(BaseException):
    """Stands for a kill: not an Exception, so nothing in train catches it."""


def test_the_budget_end_is_checkpointed_even_mid_episode(reference):
    state = json.loads((reference / "checkpoint" / "state.json").read_text())
    c = state["counters"]
    assert c["env_transitions"] == STEPS and c["episode_cut"] is True
    assert state["evaluation"]["eval_trials"] == 1  # marked after the evaluation
    rows = metrics.read_csv(reference / "metrics.csv")
    assert len(rows) == c["episodes"] >= 5 and rows[-1]["step"] < STEPS
    assert c["intervention_transitions"] > 0
    learner = runfolder.read_rows(reference / "learner.csv", metrics.LEARNER_COLUMNS)
    assert [r["step"] for r in learner][-1] == STEPS and learner[-1]["updates"] == c["updates"]


def test_resuming_a_finished_run_changes_nothing(reference, tmp_path, capsys):
    out = tmp_path / "done"
    shutil.copytree(reference, out)
    before = hashes(out)
    assert resume(out) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert hashes(out) == before


@pytest.mark.parametrize("where", ["collect", "checkpoint-rename", "evaluation"])
def test_a_run_killed_anywhere_resumes_to_the_same_result(reference, tmp_path, monkeypatch, where):
    """Killed mid-training (between checkpoints), between the two renames of a checkpoint, or
    after the final checkpoint during the evaluation: --resume gives the uninterrupted files."""
    calls = {"n": 0}
    if where == "collect":
        real = actor_lib.Actor.collect

        def collect(self, n):
            calls["n"] += 1
            if calls["n"] == 9:  # step ~90: after the checkpoint at ~40-100, before the end
                raise Killed()
            return real(self, n)
        monkeypatch.setattr(actor_lib.Actor, "collect", collect)
    elif where == "checkpoint-rename":
        real_replace = os.replace

        def replace(src, dst):
            if str(dst).endswith("checkpoint.old"):
                calls["n"] += 1
                if calls["n"] == 2:  # the second checkpoint after checkpoint 0: old moved away, new not yet in place
                    real_replace(src, dst)
                    raise Killed()
            return real_replace(src, dst)
        monkeypatch.setattr(runfolder.os, "replace", replace)
    else:
        monkeypatch.setattr(train, "run_eval", lambda *a: (_ for _ in ()).throw(Killed()))
    out = tmp_path / "killed"
    with pytest.raises(Killed):
        run(out)
    monkeypatch.undo()
    if where == "checkpoint-rename":
        assert not (out / "checkpoint").exists() and (out / "checkpoint.old").is_dir()
    assert resume(out) == 0
    for name in ("metrics.csv", "learner.csv"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert eval_without_wall(out) == eval_without_wall(reference)
    assert not (out / "checkpoint.tmp").exists()


def test_a_kill_9_at_a_random_point_resumes_to_the_same_result(reference, tmp_path):
    """A real SIGKILL of ``python -m minihil.train`` once its first checkpoint after step 0 exists."""
    out = tmp_path / "kill9"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-m", "minihil.train", *TINY, "--steps", str(STEPS), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    state = out / "checkpoint" / "state.json"
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        try:
            if json.loads(state.read_text())["counters"]["env_transitions"] > 0:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert resume(out) == 0
    for name in ("metrics.csv", "learner.csv"):
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert eval_without_wall(out) == eval_without_wall(reference)


def test_a_torn_last_metrics_line_is_dropped_with_a_warning(reference, tmp_path):
    out = tmp_path / "torn"
    assert run(out, 120, "--eval-trials", "0") == 0  # the final checkpoint at 120
    with open(out / "metrics.csv", "a") as f:
        f.write("99,130,1,0.")  # as a kill while appending a row leaves it
    with pytest.warns(UserWarning, match="metrics.csv: its last line"):
        assert resume(out, "--steps", str(STEPS), "--eval-trials", "1") == 0
    assert metrics.read_csv(out / "metrics.csv") == metrics.read_csv(reference / "metrics.csv")


def damage(folder, name, how):
    path = folder / name
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        path.write_bytes(b"\x00\xffnot a run file" * 10)
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "delete":
        path.unlink()
    else:
        how(path)


def edit_json(change):
    def edit(path):
        obj = json.loads(path.read_text())
        change(obj)
        path.write_text(json.dumps(obj))
    return edit


def swap_rl_buffer(path):
    shutil.copy(path.parent / "demo_buffer.npz", path)


def cut_metrics(path):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-1]))


def bad_middle_line(path):
    lines = path.read_text().splitlines(keepends=True)
    lines[1] = "1,abc,1,,0,0,,0\n"
    path.write_text("".join(lines))


DAMAGES = [
    ("config.json", "truncate"), ("config.json", "garbage"), ("config.json", "delete"),
    ("config.json", edit_json(lambda c: c.update(train=5))),
    ("config.json", edit_json(lambda c: c["train"].update(utd=float("nan")))),
    ("config.json", edit_json(lambda c: c["train"].update(hidden="wide"))),
    ("config.json", edit_json(lambda c: c["train"].update(colour="red"))),
    ("checkpoint/state.json", "truncate"), ("checkpoint/state.json", "empty"),
    ("checkpoint/state.json", edit_json(lambda s: s.pop("rng_states"))),
    ("checkpoint/state.json", edit_json(lambda s: s["rng_states"]["env"]["state"].update(state=-1))),
    ("checkpoint/state.json", edit_json(lambda s: s["rng_states"]["policy"].update(bit_generator="MT0"))),
    ("checkpoint/state.json", edit_json(lambda s: s["rng_states"]["sample"]["state"].update(inc=2 ** 200))),
    ("checkpoint/state.json", edit_json(lambda s: s["counters"].update(episodes=-1))),
    ("checkpoint/state.json", edit_json(lambda s: s["counters"].update(env_transitions=s["counters"]["env_transitions"] + 7))),
    ("checkpoint/state.json", edit_json(lambda s: s["counters"].update(updates=3))),
    ("checkpoint/learner.npz", "truncate"), ("checkpoint/learner.npz", "garbage"), ("checkpoint/learner.npz", "delete"),
    ("checkpoint/actor.npz", "truncate"), ("checkpoint/actor.npz", "empty"),
    ("checkpoint/demo_buffer.npz", "truncate"), ("checkpoint/rl_buffer.npz", "truncate"),
    ("checkpoint/rl_buffer.npz", "garbage"), ("checkpoint/rl_buffer.npz", swap_rl_buffer),
    ("metrics.csv", "delete"), ("metrics.csv", "empty"), ("metrics.csv", cut_metrics),
    ("metrics.csv", bad_middle_line), ("learner.csv", bad_middle_line), ("learner.csv", cut_metrics),
    ("learner.csv", "delete"), ("config.json", edit_json(lambda c: c.update(reward_classifier=-1))),
]


def test_a_damaged_run_folder_is_refused_by_name_and_left_as_it_was(reference, tmp_path, capsys):
    """Each damage of each file: the resume (to more steps) fails with a message naming the file,
    and no file of the folder changed (policy.npz, config.json and metrics.csv included)."""
    changed, failures = [], []
    for i, (name, how) in enumerate(DAMAGES):
        out = tmp_path / f"d{i}"
        shutil.copytree(reference, out)
        damage(out, name, how)
        before = hashes(out)
        code = resume(out, "--steps", "200")
        err = capsys.readouterr().err
        if code != 1 or os.path.basename(name) not in err or "Traceback" in err:
            failures.append((name, getattr(how, "__name__", how), code, err[-300:]))
        if hashes(out) != before:
            changed.append((name, getattr(how, "__name__", how)))
    assert not failures, failures
    assert not changed, changed
    assert len(DAMAGES) >= 30


def test_out_into_another_run_is_refused_unless_overwrite(reference, tmp_path, capsys):
    out = tmp_path / "other"
    shutil.copytree(reference, out)
    before = hashes(out)
    assert run(out) == 1
    assert "already holds a run" in capsys.readouterr().err and hashes(out) == before
    (out / "notes.txt").write_text("mine")
    assert run(out, 100, "--overwrite") == 0
    assert (out / "notes.txt").read_text() == "mine"  # only the run's own files are replaced
    assert json.loads((out / "checkpoint" / "state.json").read_text())["counters"]["env_transitions"] == 100
    assert run(tmp_path / "other" / "notes.txt") == 1
    assert "is a file" in capsys.readouterr().err
    before = hashes(out)  # a new run inside a run's folder (its checkpoint/ is replaced at each checkpoint)
    for inside in (out / "checkpoint", out / "checkpoint" / "new", out / "sub"):
        assert run(inside) == 1
        assert f"is inside the run folder {out}" in capsys.readouterr().err
    assert hashes(out) == before and not (out / "sub").exists()


def test_a_run_folder_in_use_by_another_train_is_refused(reference, tmp_path, capsys):
    out = tmp_path / "busy"
    shutil.copytree(reference, out)
    before = hashes(out)
    with runfolder.exclusive(str(out)):  # stands for a train process still writing the folder
        assert resume(out, "--steps", "300") == 1
        assert "in use by another minihil.train" in capsys.readouterr().err
        assert run(tmp_path / "busy", 100, "--overwrite") == 1
        assert "in use by another minihil.train" in capsys.readouterr().err
    assert hashes(out) == before
    fresh = tmp_path / "fresh"
    with runfolder.exclusive(str(fresh)):
        assert run(fresh) == 1
    assert not fresh.exists()  # made for the lock, removed again while empty


def test_resume_refuses_fewer_steps_than_done(reference, tmp_path, capsys):
    out = tmp_path / "fewer"
    shutil.copytree(reference, out)
    before = hashes(out)
    assert resume(out, "--steps", "100") == 1
    assert f"already at step {STEPS}" in capsys.readouterr().err and hashes(out) == before


def test_eval_trials_0_skips_the_evaluation_and_a_resume_evaluates_later(reference, tmp_path, capsys):
    out = tmp_path / "noeval"
    assert run(out, STEPS, "--eval-trials", "0") == 0
    assert "eval: skipped" in capsys.readouterr().out and not (out / "eval.json").exists()
    assert resume(out, "--eval-trials", "1") == 0  # no training: the final checkpoint is the end
    assert eval_without_wall(out) == eval_without_wall(reference)
    assert (out / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_eval_json_holds_every_trial_and_the_spread(reference):
    ev = json.loads((reference / "eval.json").read_text())
    assert ev["eval_seeds"] == [actor_lib.EVAL_SEED_BASE] and ev["human"] == "none"
    (trial,) = ev["trials"]
    assert trial["seed"] == actor_lib.EVAL_SEED_BASE and trial["intervened_steps"] == 0
    assert (trial["cycle_time_s"] is None) == (not trial["success"])
    lo, hi = ev["success_rate_ci95"]
    assert 0 <= lo <= ev["success_rate"] <= hi <= 1


def test_eval_summary_spread_by_hand():
    s = metrics.eval_summary([5, 6, 7, 8], np.array([1, 0, 1, 1], bool), np.array([20, 100, 30, 40]), 0.1)
    assert s["success_rate"] == 0.75 and s["success_rate_stderr"] == pytest.approx((0.75 * 0.25 / 4) ** 0.5)
    assert s["mean_cycle_time_s"] == pytest.approx(3.0) and s["cycle_time_s_std"] == pytest.approx(np.std([2, 3, 4]))
    assert (s["cycle_time_s_min"], s["cycle_time_s_max"]) == pytest.approx((2.0, 4.0))
    assert [t["success"] for t in s["trials"]] == [True, False, True, True]
    lo, hi = s["success_rate_ci95"]  # Wilson interval of 3/4 (z = 1.96), worked out by hand
    assert lo == pytest.approx(0.3006, abs=1e-3) and hi == pytest.approx(0.9544, abs=1e-3)
    assert metrics.wilson_interval(0, 10)[0] == 0 and metrics.wilson_interval(0, 10)[1] > 0


BAD_FLAGS = [
    ("--itv-p-start", "2", "in [0, 1]"), ("--learning-starts", "-1", ">= 0"),
    ("--checkpoint-every", "-1", ">= 1"), ("--eval-trials", "-1", "in [0, 100000]"), ("--log-every", "0", ">= 1"),
    ("--utd", "inf", "finite"), ("--utd", "nan", "finite"), ("--utd", "0", "in (0, 100]"), ("--hidden", "0", "in [1, 8192]"),
    ("--itv-off-course", "nan", "finite"), ("--expert-skill", "0", "(0, 1]"), ("--num-qs", "1", "in [2, 100]"),
    ("--seed", "-3", ">= 0"), ("--demos", "-1", "in [0, 10000]"), ("--batch-size", "1", "[2, 65536]"),
    ("--send-every", "0", ">= 1"), ("--steps", "1.5", "invalid int"), ("--steps", "ten", "invalid int"),
    ("--buffer-capacity", "0", ">= 1"), ("--bc-steps", "0", ">= 1"), ("--itv-max-steps", "0", ">= 1"),
]


@pytest.mark.parametrize("flag,value,expected", BAD_FLAGS)
def test_every_nonsense_flag_is_refused_naming_it(flag, value, expected, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--out", str(tmp_path / "x"), flag, value])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"argument {flag}:" in err and expected in err
    assert not (tmp_path / "x").exists()


def test_ranges_are_shown_in_help_and_checked_for_configs_built_in_python(capsys):
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "in [0, 1]" in out and "in (0, 100]" in out and ">= 1" in out
    with pytest.raises(ValueError, match="--utd must be a finite number"):
        train.resolve(train.TrainConfig(utd=float("nan")))
    with pytest.raises(ValueError, match="--hidden must be a whole number"):
        train.resolve(train.TrainConfig(hidden=2.5))
    assert train.parse_args(["--steps", "1e4"])[0].steps == 10_000  # a whole number written as a float


def test_absurd_budgets_are_refused_before_allocating(tmp_path, capsys):
    from minihil.spaces import Box
    assert train.main(TINY + ["--steps", "1e11", "--out", str(tmp_path / "huge")]) == 1
    err = capsys.readouterr().err
    assert "GiB" in err and "--steps" in err and not (tmp_path / "huge").exists()
    image = {"img": Box((64, 64, 3), np.uint8, 0, 255)}  # 12 KiB a frame
    with pytest.raises(ValueError, match="would need 28.7 GiB"):
        train.check_memory(10 ** 6, image, 7, limit=2 ** 30)
    train.check_memory(10 ** 3, image, 7, limit=2 ** 30)  # 30 MiB: fits


def test_bc_without_demos_is_refused_before_anything_runs(tmp_path, capsys):
    # (it used to fail after the run folder was made, with numpy's "need at least one array to concatenate")
    assert train.main(["--task", "insert", "--obs", "state", "--algo", "bc", "--demos", "0",
                       "--out", str(tmp_path / "bc")]) == 1
    assert "--algo bc learns from the demos alone; it needs --demos >= 1" in capsys.readouterr().err
    assert not (tmp_path / "bc").exists()
