"""Hostile input to the tools around training (review 2, findings 5, 7, 9, 16, 17, 18, 20, 22, 23):
minihil.plot's groups, minihil.analysis's refusals, load_policy's observation check, learner.csv's
grasp columns, the grasp flags' ranges and where they apply, the probes' --run, minihil.human's name."""
import csv
import dataclasses
import importlib.util
import json
import math
import os
import pathlib
import shutil
import sys

import numpy as np
import pytest

from minihil import analysis, dqn, human, metrics, plot, runfolder, settings
from minihil import env as E
from minihil import train as T
from minihil import wiring as W

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def write_run(folder, hgdagger=False, resumed=None, **train):
    """A run folder holding only config.json (what minihil.plot groups by): minihil.train's, or
    with ``hgdagger`` minihil.hgdagger's."""
    os.makedirs(folder, exist_ok=True)
    config = {"train": dataclasses.asdict(T.TrainConfig(out=str(folder), **train)), "command": f"python -m x {folder}"}
    if hgdagger:
        config["algo"] = "hgdagger"
        config["hgdagger"] = {"reference": f"{folder}-ref", "out": str(folder), "retrain_every": 10}
        config["reference"] = {"run": f"{folder}-ref", "episodes": 7 + train.get("seed", 0)}
    if resumed:
        config["resumed"] = resumed
    (pathlib.Path(folder) / "config.json").write_text(json.dumps(config))
    return str(folder)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An insert run of 0 online steps, and a pick_insert run with a grasp critic and updates."""
    root = tmp_path_factory.mktemp("tools")
    T.train(T.TrainConfig(task="insert", obs="state", steps=0, demos=1, hidden=8, batch_size=4, num_qs=2,
                          eval_trials=0, gif=False, out=str(root / "s0")))
    T.train(T.TrainConfig(task="pick_insert", obs="state", steps=30, demos=1, hidden=8, batch_size=4, num_qs=2,
                          learning_starts=0, log_every=10, checkpoint_every=30, eval_trials=0, gif=False,
                          out=str(root / "pi")))
    return {"s0": str(root / "s0"), "pi": str(root / "pi")}


# ---------------------------------------------------------------------------- minihil.plot (5)

def test_plot_groups_runs_by_all_their_settings_but_the_seed(tmp_path):
    a0 = write_run(tmp_path / "a0", task="pick_insert", seed=0)  # (steps: the default; a1 and a2 end at 6000)
    a1 = write_run(tmp_path / "a1", task="pick_insert", seed=1, steps=4000, resumed=[{"steps": 6000}])
    a2 = write_run(tmp_path / "a2", task="pick_insert", seed=2, steps=6000)
    b0 = write_run(tmp_path / "b0", task="pick_insert", seed=0, grasp_critic=False)
    groups = plot.group_runs([a0, a1, a2, b0])
    assert sorted(map(sorted, groups.values())) == [[a0], [a1, a2], [b0]]
    assert all(label.startswith("HIL-SERL (") for label in groups)
    assert [k for k, v in groups.items() if v == [b0]][0].startswith("HIL-SERL (grasp_critic=False")
    h = write_run(tmp_path / "h0", task="handover", seed=0)
    labels = list(plot.group_runs([a0, h]))
    assert any("task=pick_insert" in k for k in labels) and any("task=handover" in k for k in labels)
    # HG-DAgger seeds: their references (folder, episodes matched) differ, their settings do not
    g = [write_run(tmp_path / f"g{s}", hgdagger=True, task="insert", seed=s) for s in (0, 1)]
    assert plot.group_runs(g) == {"HG-DAgger": g}


def test_plot_finds_the_cells_of_an_experiments_table(tmp_path):
    # ``python -m minihil.plot OUT/*/seed*``: each RLPD or BC cell's seeds are one group, of its label
    from minihil import experiments as X
    table = X.resolve(X.TableConfig(task="insert", out=str(tmp_path)))
    dirs = []
    for cell in ("hilserl", "no_itv", "no_demo_no_itv", "bc"):
        for seed in (0, 1, 2):
            cfg = settings.resolve(X.cell_train_config(table, cell, seed))
            dirs.append(write_run(cfg.out, **{k: v for k, v in dataclasses.asdict(cfg).items() if k != "out"}))
    groups = plot.group_runs(dirs)
    assert set(groups) == {"BC (200 demos)", "HIL-SERL", "HIL-SERL no demo no itv", "HIL-SERL no itv"}
    assert all(len(v) == 3 for v in groups.values())


def test_plot_refuses_a_folder_given_twice_and_two_runs_of_one_seed(tmp_path, capsys):
    a = write_run(tmp_path / "a", task="insert", seed=0)
    with pytest.raises(ValueError, match="given twice"):
        plot.group_runs([a, a + os.sep])
    out = tmp_path / "c.png"
    assert plot.main([a, str(tmp_path / "." / "a"), "--out", str(out)]) == 1
    assert "given twice" in capsys.readouterr().err and not out.exists()
    copy = write_run(tmp_path / "copy", task="insert", seed=0)
    with pytest.raises(ValueError, match="same seed 0"):
        plot.group_runs([a, copy])


# ---------------------------------------------------------------------------- minihil.analysis (7, 20)

def test_analysis_refuses_a_run_without_online_transitions(runs, tmp_path, capsys):
    out = tmp_path / "a"
    assert analysis.main([runs["s0"], "--out", str(out)]) == 1
    assert "no online transitions yet" in capsys.readouterr().err and not out.exists()


def test_analysis_refuses_an_hgdagger_run_that_visited_nothing(runs, tmp_path, capsys):
    hg = write_run(tmp_path / "hg", hgdagger=True, task="pick_insert", obs="state")
    np.savez(os.path.join(hg, "visited.npz"), step=np.zeros(0, np.int64), **{"obs/target_pose": np.zeros((0, 7))})
    out = tmp_path / "a"
    assert analysis.main([runs["pi"], "--compare", hg, "--out", str(out)]) == 1
    assert "visited no states" in capsys.readouterr().err and not out.exists()


def test_analysis_refuses_an_out_in_the_checkpoint_and_a_wrong_compare(runs, tmp_path, capsys):
    run = runs["s0"]
    before = sorted(os.listdir(os.path.join(run, "checkpoint")))
    for out in ("checkpoint", os.path.join("checkpoint", "figs")):
        assert analysis.main([run, "--out", os.path.join(run, out)]) == 1
        assert "inside the checkpoint/ folder" in capsys.readouterr().err
    assert sorted(os.listdir(os.path.join(run, "checkpoint"))) == before
    cfg = settings.load_run_config(run)
    with pytest.raises(ValueError, match="the analysed run itself"):
        analysis.check_compare(run, run + os.sep, cfg)
    rlpd = write_run(tmp_path / "rl", task="insert", obs="state")
    with pytest.raises(ValueError, match="not an HG-DAgger run"):
        analysis.check_compare(run, rlpd, cfg)
    flip = write_run(tmp_path / "fl", hgdagger=True, task="flip", obs="state")
    with pytest.raises(ValueError, match="--task flip .* the same task"):
        analysis.check_compare(run, flip, cfg)
    os.makedirs(tmp_path / "empty")
    assert analysis.main([run, "--compare", str(tmp_path / "empty"), "--out", str(tmp_path / "x")]) == 1
    assert "--compare: " in capsys.readouterr().err and not (tmp_path / "x").exists()
    analysis.check_compare(run, write_run(tmp_path / "ok", hgdagger=True, task="insert", obs="state"), cfg)


# ---------------------------------------------------------------------------- load_policy's act (16)

def test_load_policy_checks_the_observation(runs):
    act, cfg = T.load_policy(runs["s0"])
    obs, _ = E.make("insert", obs="state").reset(seed=0)
    good = act(obs)
    assert good.shape == (6,) and np.isfinite(good).all()
    key = sorted(obs)[0]
    with pytest.raises(ValueError, match=f"lacks \\['{key}'\\]"):
        act({k: v for k, v in obs.items() if k != key})
    with pytest.raises(TypeError, match="must be a dict"):
        act(np.zeros(34, np.float32))
    with pytest.raises(ValueError, match=f"obs\\['{key}'\\] has shape \\(99,\\)"):
        act({**obs, key: np.zeros(99, np.float32)})
    with pytest.raises(ValueError, match="NaN or inf"):
        act({**obs, key: np.full_like(obs[key], np.nan)})
    with pytest.raises(TypeError, match="real numbers"):
        act({**obs, key: np.array(["a"] * len(obs[key]))})
    with pytest.raises(TypeError, match="rng must be None"):
        act(obs, 5)
    with pytest.raises(ValueError, match="lacks"):  # another task's observation
        act(E.make("flip", obs="state").reset(seed=0)[0])
    assert np.array_equal(act(obs), good)  # (the mean action: the same again)
    assert act(obs, np.random.default_rng(0)).shape == (6,)


# ---------------------------------------------------------------------------- learner.csv (17)

def header(path):
    with open(path, newline="") as f:
        return next(csv.reader(f))


def test_learner_csv_has_the_grasp_critics_columns_and_reads_old_folders(runs, tmp_path):
    path = os.path.join(runs["pi"], "learner.csv")
    assert header(path) == metrics.LEARNER_COLUMNS + ["loss/grasp", "grasp/q_mean"]
    rows = runfolder.read_rows(path, metrics.learner_columns(True))
    assert len(rows) == 3 and all(math.isfinite(r["loss/grasp"]) and r["grasp/q_mean"] is not None for r in rows)
    # a run without a grasp critic keeps the plain header
    cfg = settings.resolve(T.TrainConfig(task="pick_insert", obs="state", grasp_critic=False, steps=10, hidden=8,
                                         out=str(tmp_path / "ng")))
    assert W.build_run(cfg, 0.0).learner_log.columns == metrics.LEARNER_COLUMNS
    # a grasp run written before the columns existed: resumed, it keeps its header and its rows
    old = tmp_path / "old"
    shutil.copytree(runs["pi"], old)
    short = [{k: v for k, v in r.items() if k in metrics.LEARNER_COLUMNS} for r in rows]
    metrics.write_csv(old / "learner.csv", metrics.LEARNER_COLUMNS, short)
    assert T.main(["--resume", str(old), "--steps", "40"]) == 0
    assert header(old / "learner.csv") == metrics.LEARNER_COLUMNS
    again = runfolder.read_rows(old / "learner.csv", metrics.LEARNER_COLUMNS)
    assert again[:3] == short and again[-1]["step"] == 40


# ---------------------------------------------------------------------------- grasp settings (9, 18)

@pytest.mark.parametrize("value", ["-1e308", "-1.5", "0.1", "nan"])
def test_grasp_penalty_is_limited_to_minus_one_to_zero(value, capsys):
    with pytest.raises(SystemExit):
        settings.parse_args(["--task", "pick_insert", "--grasp-penalty", value])
    assert "--grasp-penalty" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--grasp-penalty"):  # (a config built in code, or a saved one)
        settings.resolve(T.TrainConfig(task="pick_insert", grasp_penalty=float(value)))


def test_grasp_penalty_in_range_passes():
    cfg, given = settings.parse_args(["--task", "pick_insert", "--grasp-penalty", "-1"])
    assert cfg.grasp_penalty == -1.0 and given == {"task", "grasp_penalty"}
    settings.check_flags_apply(cfg, given)


@pytest.mark.parametrize("bad", [dict(penalty=float("nan")), dict(penalty=-np.inf), dict(lr=float("nan")),
                                 dict(lr=-1e-3), dict(lr=0.0), dict(tau=5.0), dict(tau=0.0), dict(hidden_dims=(0,)),
                                 dict(hidden_dims=())])
def test_grasp_config_refuses_bad_numbers(bad):
    with pytest.raises(ValueError, match=f"GraspConfig: {next(iter(bad))}"):
        dqn.GraspConfig(**bad)


@pytest.mark.parametrize("flags, message", [
    (["--task", "flip", "--grasp-penalty", "-0.1"], "--grasp-penalty: --task flip has no gripper"),
    (["--task", "insert", "--grasp-epsilon", "0.1"], "--grasp-epsilon: --task insert has no gripper"),
    (["--task", "insert", "--no-grasp-critic"], "--no-grasp-critic: --task insert has no gripper"),
    (["--task", "pick_insert", "--algo", "bc", "--grasp-penalty", "-0.1"], "--algo bc learns no grasp critic"),
    (["--task", "handover", "--no-grasp-critic", "--grasp-epsilon", "0.1"], "--no-grasp-critic turns off"),
])
def test_grasp_flags_are_refused_where_they_mean_nothing(flags, message, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(T, "train", lambda *a, **k: pytest.fail("the flags were accepted: training started"))
    out = tmp_path / "run"
    assert T.main(flags + ["--obs", "state", "--out", str(out)]) == 1
    assert message in capsys.readouterr().err and not out.exists()


def test_the_learner_role_refuses_them_too(tmp_path, capsys, monkeypatch):
    from minihil import roles
    monkeypatch.setattr(roles, "run_training", lambda *a, **k: pytest.fail("the flags were accepted: training started"))
    run = tmp_path / "run"
    assert roles.learner_main(["--run", str(run), "--task", "insert", "--no-grasp-critic"]) == 1
    assert "--no-grasp-critic: --task insert has no gripper" in capsys.readouterr().err and not run.exists()


def test_grasp_flags_where_they_apply_pass():
    for flags in (["--task", "pick_insert", "--no-grasp-critic"], ["--task", "handover", "--grasp-epsilon", "0.1"],
                  ["--task", "flip", "--algo", "bc"]):
        settings.check_flags_apply(*settings.parse_args(flags))


# ---------------------------------------------------------------------------- the probes, minihil.human (22, 23)

def bench(name, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))  # (bench_handover imports bench_grasp)
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["bench_grasp", "bench_handover"])
def test_the_probes_refuse_a_folder_that_is_not_a_run(name, tmp_path, monkeypatch, capsys):
    probe = bench(name, monkeypatch)
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "config.json").write_text("{}")
    for folder, what in ((tmp_path, "no config.json there"), (tmp_path / "foreign", "no 'train' settings")):
        with pytest.raises(SystemExit) as exit_:
            probe.main(["--run", str(folder), "--episodes", "1"])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and "--run: " in err and what in err and "Traceback" not in err
    sys.modules.pop("bench_grasp", None)


class SwapEnv:
    """A stand-in for HandoverEnv whose 'policy' swaps the grippers within one step (right holds the
    bar on steps 2-4, left from step 5 on, never both at a step boundary), as a learnt policy did."""
    max_steps, dt = 12, 0.1

    def reset(self, seed=None):
        self.t, self.forced = 0, []
        return {}, {}

    def expert_state(self):
        left, right = self.t >= 5 and not self.forced, 2 <= self.t <= 4
        return {"left": {"closed": left, "pads": 2 * left}, "right": {"closed": right, "pads": 2 * right}}

    def set_gripper(self, side, closed):
        self.forced.append((self.t, side, closed))

    def step(self, action):
        self.t += 1
        done = self.t == 10
        return {}, 0.0, done, False, {"success": done and not self.forced}


def test_the_handover_probe_disturbs_a_policy_that_swaps_the_grippers_in_one_step(monkeypatch):
    probe = bench("bench_handover", monkeypatch)
    env = SwapEnv()
    ok, steps, disturbed, _ = probe.episode(env, lambda obs: None, 0)
    assert (ok, steps, disturbed, env.forced) == (True, 10, False, [])
    ok, _, disturbed, _ = probe.episode(env, lambda obs: None, 0, np.random.default_rng(0))
    assert disturbed and not ok
    (t, _, _), *_ = env.forced
    assert 6 <= t <= 8 and {(side, closed) for _, side, closed in env.forced} == {("left", False), ("right", False)}
    sys.modules.pop("bench_grasp", None)


def test_human_names_itself_as_the_command(capsys):
    with pytest.raises(SystemExit):
        human.main(["--episodes", "0"])
    assert "python -m minihil.human: error: argument --episodes" in capsys.readouterr().err
