"""Smoke runs of ``python -m minihil.train`` with tiny budgets: files, determinism, resume, NaN.

Every run here is a few hundred env steps with a tiny network; learning itself is measured by
benchmarks/bench_learn.py, not here.
"""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from minihil import rlpd, train
from minihil.metrics import EPISODE_COLUMNS, read_csv

TINY = ["--task", "insert", "--obs", "state", "--demos", "2", "--batch-size", "16", "--num-qs", "2",
        "--hidden", "16", "--learning-starts", "50", "--checkpoint-every", "100", "--log-every", "100",
        "--itv-p-start", "0.5", "--itv-off-course", "0.0"]


def run(out, *extra, seed=0, steps=200, eval_trials=2, gif=False):
    argv = TINY + ["--seed", str(seed), "--steps", str(steps), "--eval-trials", str(eval_trials),
                   "--out", str(out), "--gif" if gif else "--no-gif", *extra]
    return train.main(argv)


def resume(out, *extra):
    return train.main(["--resume", str(out), *extra])


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke") / "run"
    assert run(out, gif=True) == 0
    return out


def test_help_lists_every_setting_with_its_default():
    result = subprocess.run([sys.executable, "-m", "minihil.train", "--help"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    docs = train.field_docs(train.TrainConfig)
    for field in train.dataclasses.fields(train.TrainConfig):
        assert field.name in docs, f"TrainConfig.{field.name} has no docstring"
        assert "--" + field.name.replace("_", "-") in result.stdout
    assert "(default: 100)" in result.stdout  # eval_trials


def test_paper_defaults_per_task():
    flip = train.resolve(train.TrainConfig(task="flip", preset="paper"))
    insert = train.resolve(train.TrainConfig(task="insert", preset="paper"))
    assert (flip.steps, flip.human, flip.demos) == (25_000, "none", 20)
    assert (insert.steps, insert.human, insert.demos) == (32_000, "scripted", 20)
    # the paper's system: cameras and the learned reward; 2 critics (official code) from pixels
    assert (flip.obs, flip.reward, flip.num_qs, flip.utd) == ("pixels", "classifier", 2, 0.5)
    state = train.resolve(train.TrainConfig(task="flip", obs="state", preset="paper"))
    assert (state.reward, state.num_qs, state.utd) == ("env", None, 1.0)  # None: RLPDConfig's 10
    assert train.agent_config(state).num_qs == rlpd.RLPDConfig().num_qs
    with pytest.raises(ValueError, match="known tasks"):
        train.resolve(train.TrainConfig(task="juggle"))


def test_laptop_preset_is_the_default_and_given_flags_win():
    state = train.resolve(train.TrainConfig(task="insert", obs="state"))
    assert (state.preset, state.steps, state.num_qs, state.utd, state.human) == ("laptop", 6_000, 2, 0.5, "scripted")
    pixels = train.resolve(train.TrainConfig(task="insert"))
    assert (pixels.steps, pixels.num_qs, pixels.utd, pixels.reward) == (10_000, 2, 0.5, "classifier")
    given = train.resolve(train.TrainConfig(task="flip", obs="state", steps=123, num_qs=5, utd=2.0))
    assert (given.steps, given.num_qs, given.utd) == (123, 5, 2.0)
    with pytest.raises(ValueError, match="--preset"):
        train.resolve(train.TrainConfig(preset="fast"))


def test_laptop_handover_from_state_takes_ten_critics_at_one_update_per_transition():
    """settings.LAPTOP_TASK_DEFAULTS: handover from state, and only from state, gets RLPD's ensemble."""
    state = train.resolve(train.TrainConfig(task="handover", obs="state"))
    assert (state.steps, state.num_qs, state.utd) == (43_000, 10, 1.0)
    pixels = train.resolve(train.TrainConfig(task="handover"))
    assert (pixels.steps, pixels.num_qs, pixels.utd) == (43_000, 2, 0.5)
    given = train.resolve(train.TrainConfig(task="handover", obs="state", num_qs=2, utd=0.5))
    assert (given.num_qs, given.utd) == (2, 0.5)
    other = train.resolve(train.TrainConfig(task="pick_insert", obs="state"))
    assert (other.num_qs, other.utd) == (2, 0.5)


def test_num_min_qs_reaches_the_agent_and_is_checked():
    cfg = train.resolve(train.TrainConfig(task="flip", obs="state", num_qs=4, num_min_qs=4))
    assert train.agent_config(cfg).num_min_qs == 4
    assert train.agent_config(train.resolve(train.TrainConfig(obs="state"))).num_min_qs == rlpd.RLPDConfig().num_min_qs
    with pytest.raises(ValueError, match="--num-min-qs 3 is more than the 2 critics"):
        train.resolve(train.TrainConfig(obs="state", num_min_qs=3))


def test_a_run_made_before_presets_resumes_with_the_papers_values(tmp_path):
    """An older config.json has no 'preset' and num_qs None: it meant RLPD's 10 critics, not 2."""
    from minihil import runfolder, settings
    cfg = train.resolve(train.TrainConfig(task="flip", obs="state", preset="paper", out=str(tmp_path)))
    saved = {k: v for k, v in train.dataclasses.asdict(cfg).items() if k not in ("preset", "num_min_qs")}
    saved.update(num_qs=None, utd=None, steps=None)
    runfolder.write_json(str(tmp_path / runfolder.CONFIG), {"train": saved, "command": "old"})
    again = settings.load_run_config(str(tmp_path))
    assert (again.preset, again.num_qs, again.steps, again.utd) == ("paper", None, 25_000, 1.0)


def test_smoke_run_writes_every_file(smoke):
    for name in ("config.json", "metrics.csv", "learning_curves.png", "eval.json", "rollout.gif", "policy.npz"):
        assert (smoke / name).is_file(), name
    for name in ("learner.npz", "actor.npz", "demo_buffer.npz", "rl_buffer.npz", "state.json"):
        assert (smoke / "checkpoint" / name).is_file(), name

    config = json.loads((smoke / "config.json").read_text())
    assert config["command"].startswith("python -m minihil.train") and "--steps 200" in config["command"]
    assert config["train"]["steps"] == 200 and config["train"]["human"] == "scripted"
    assert config["agent"]["num_qs"] == 2 and config["agent"]["discount"] == 0.97

    rows = read_csv(smoke / "metrics.csv")
    assert rows and list(rows[0]) == EPISODE_COLUMNS
    assert [r["episode"] for r in rows] == list(range(1, len(rows) + 1))
    for r in rows:
        assert r["episode/success"] in (0, 1) and 0 <= r["episode/intervention_rate"] <= 1
        assert (r["episode/cycle_time_s"] is None) == (r["episode/success"] == 0)

    ev = json.loads((smoke / "eval.json").read_text())
    for key in ("success_rate", "eval_trials", "mean_cycle_time_s", "env_transitions",
                "demo_transitions", "wall_seconds"):
        assert key in ev, key
    assert ev["eval_trials"] == 2 and 0 <= ev["success_rate"] <= 1
    assert ev["env_transitions"] == 200 and ev["demo_transitions"] > 0 and ev["wall_seconds"] > 0
    gif = Image.open(smoke / "rollout.gif")
    assert gif.n_frames > 1 and gif.size == (320, 240)
    first = np.asarray(gif.convert("RGB"))
    assert first[:12].mean() < 80 and (first[:12] > 200).any()  # the step number on a dark band
    assert Image.open(smoke / "learning_curves.png").size[0] > 100


def test_interventions_reach_the_demo_buffer_in_the_real_loop(smoke):
    """Routing end to end: demo buffer = demos + interventions, RL buffer = every online step."""
    state = json.loads((smoke / "checkpoint" / "state.json").read_text())["counters"]
    with np.load(smoke / "checkpoint" / "demo_buffer.npz", allow_pickle=False) as f:
        demo = len(f["action"])
    with np.load(smoke / "checkpoint" / "rl_buffer.npz", allow_pickle=False) as f:
        rl = len(f["action"])
    assert state["intervention_transitions"] > 0
    assert demo == state["demo_transitions"] + state["intervention_transitions"]
    assert rl == state["env_transitions"]


def test_same_seed_twice_gives_identical_metrics(smoke, tmp_path):
    assert run(tmp_path / "again", gif=True) == 0
    assert (tmp_path / "again" / "metrics.csv").read_bytes() == (smoke / "metrics.csv").read_bytes()
    a = json.loads((smoke / "eval.json").read_text())
    b = json.loads((tmp_path / "again" / "eval.json").read_text())
    assert a["success_rate"] == b["success_rate"] and a["updates"] == b["updates"]


def checkpoint_counters(out):
    return json.loads((out / "checkpoint" / "state.json").read_text())["counters"]


def test_resume_continues_exactly_where_it_stopped(smoke, tmp_path):
    out = tmp_path / "resumed"
    assert run(out, "--checkpoint-every", "30", steps=100) == 0
    first = checkpoint_counters(out)
    assert 0 < first["env_transitions"] <= 100  # checkpoints are taken at episode ends
    assert resume(out, "--steps", "200") == 0
    # Stopping at 100 and continuing to 200 gives the same episodes as one run to 200.
    assert (out / "metrics.csv").read_bytes() == (smoke / "metrics.csv").read_bytes()
    rows = read_csv(out / "metrics.csv")
    last = checkpoint_counters(out)
    assert last["env_transitions"] == rows[last["episodes"] - 1]["step"] > first["env_transitions"]
    config = json.loads((out / "config.json").read_text())
    assert config["resumed"][0]["steps"] == 200 and "--resume" in config["resumed"][0]["command"]


def test_resume_refuses_to_change_the_algorithm_settings(smoke, capsys):
    assert resume(smoke, "--num-qs", "4") == 1
    assert "only" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    update = rlpd.RLPDAgent.update
    calls = {"n": 0}

    def poisoned(self, batch):
        calls["n"] += 1
        if calls["n"] > 80:  # after 80 good updates, a reward so large that the loss overflows
            batch = dict(batch, reward=np.full_like(batch["reward"], 3e38))
        return update(self, batch)

    monkeypatch.setattr(rlpd.RLPDAgent, "update", poisoned)
    out = tmp_path / "nan"
    assert run(out, "--checkpoint-every", "30", steps=300) == 1
    err = capsys.readouterr().err
    assert "not finite" in err and "last good checkpoint" in err
    stopped_at = int(err.split("training stopped at step ")[1].split(":")[0])
    # The checkpoint is the last one before the failure, from before update 81; it loads and resumes.
    state = checkpoint_counters(out)
    assert 0 < state["env_transitions"] < stopped_at and state["updates"] <= 80
    assert not (out / "eval.json").exists()
    monkeypatch.setattr(rlpd.RLPDAgent, "update", update)
    assert resume(out, "--steps", "200") == 0
    assert json.loads((out / "eval.json").read_text())["env_transitions"] == 200


def test_bad_settings_are_refused_with_a_clear_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # argparse's usage error, naming the flag and its range
        train.main(["--task", "insert", "--steps", "-5", "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "--steps: must be >= 0, got -5" in capsys.readouterr().err
    assert train.main(["--resume", str(tmp_path / "nowhere")]) == 1
    assert "config.json" in capsys.readouterr().err
    assert train.main(["--task", "flip", "--obs", "state", "--reward", "classifier",
                       "--out", str(tmp_path / "p")]) == 1
    assert "--obs pixels" in capsys.readouterr().err  # the classifier reads camera images
    assert train.main(["--task", "flip", "--obs", "state", "--augment", "pixels", "--out", str(tmp_path / "a")]) == 1
    assert "needs --obs pixels" in capsys.readouterr().err  # nothing to crop in a state vector
    assert not (tmp_path / "p").exists() and not (tmp_path / "a").exists()


def test_resume_refuses_a_run_whose_reward_classifier_changed(tmp_path, monkeypatch, capsys):
    from minihil import reward
    out = tmp_path / "px"
    tiny = ["--task", "flip", "--demos", "1", "--eval-trials", "1", "--batch-size", "8", "--hidden", "16",
            "--learning-starts", "10", "--checkpoint-every", "10", "--log-every", "20", "--no-gif"]
    assert train.main(tiny + ["--steps", "20", "--out", str(out)]) == 0
    recorded = json.loads((out / "config.json").read_text())["reward_classifier"]
    assert recorded["views"] == ["wrist"] and len(recorded["fingerprint"]) == 16
    monkeypatch.setattr(reward, "fingerprint", lambda clf: "another-one")
    assert train.main(["--resume", str(out), "--steps", "30"]) == 1
    assert "reward classifier" in capsys.readouterr().err
    assert json.loads((out / "eval.json").read_text())["env_transitions"] == 20  # nothing changed
    assert (out / "policy.npz").is_file()


def test_bc_baseline_uses_the_same_demos_and_the_same_eval_format(smoke, tmp_path):
    out = tmp_path / "bc"
    assert train.main(["--task", "insert", "--obs", "state", "--algo", "bc", "--demos", "2", "--bc-steps", "20",
                       "--hidden", "16", "--batch-size", "16", "--eval-trials", "2", "--no-gif",
                       "--out", str(out)]) == 0
    bc, rl = (json.loads((d / "eval.json").read_text()) for d in (out, smoke))
    assert sorted(bc) == sorted(rl) and bc["algo"] == "bc" and bc["env_transitions"] == 0
    assert bc["demo_transitions"] == rl["demo_transitions"]  # same seed: the same demonstrations
    assert (out / "bc_policy.npz").is_file() and (out / "config.json").is_file()


def test_bc_from_pixels_trains_the_image_encoder_and_evaluates_like_rl(tmp_path):
    from minihil import bc, vision
    out = tmp_path / "bcpx"
    assert train.main(["--task", "flip", "--algo", "bc", "--demos", "1", "--bc-steps", "10", "--hidden", "16",
                       "--batch-size", "8", "--eval-trials", "1", "--no-gif", "--out", str(out)]) == 0
    ev = json.loads((out / "eval.json").read_text())
    assert ev["algo"] == "bc" and ev["obs"] == "pixels" and ev["eval_trials"] == 1
    env = train.make_env(train.load_run_config(str(out)), evaluation=True)
    with pytest.raises(ValueError, match="encoder"):  # a pixel policy needs its encoder rebuilt
        bc.BCPolicy.load(out / "bc_policy.npz")
    policy = bc.BCPolicy.load(out / "bc_policy.npz", encoder=vision.PixelEncoder(env.observation_space, np.random.default_rng(9)))
    obs, _ = env.reset(seed=0)
    a = policy.act({k: np.asarray(v)[None] for k, v in obs.items()})
    assert a.shape == (1,) + env.action_space.shape and np.all(np.abs(a) <= 1)
    env.close()


def test_pixel_run_trains_from_camera_codes_with_the_classifier_reward(tmp_path):
    """The default system end to end, tiny: flip from the wrist and side cameras (stored as uint8
    backbone codes), the shipped reward classifier as the training reward, ground-truth eval."""
    out = tmp_path / "pixels"
    assert train.main(["--task", "flip", "--demos", "1", "--steps", "40", "--eval-trials", "2",
                       "--batch-size", "8", "--hidden", "16", "--learning-starts", "20",
                       "--checkpoint-every", "20", "--log-every", "20", "--out", str(out)]) == 0
    for name in ("config.json", "metrics.csv", "learning_curves.png", "eval.json", "rollout.gif"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["obs"] == "pixels" and config["train"]["reward"] == "classifier"
    assert config["agent"]["num_qs"] == 2
    assert {"side", "wrist"} <= set(config["policy_keys"])
    with np.load(out / "checkpoint" / "rl_buffer.npz", allow_pickle=False) as f:
        codes = [f[k] for k in f.files if k.startswith("frames/") and f[k].ndim == 4]
        learner = np.load(out / "checkpoint" / "learner.npz", allow_pickle=False)
        assert any(k.startswith("agent/encoder/") for k in learner.files)  # the trained encoder
    assert len(codes) == 2 and all(c.dtype == np.uint8 and c.shape[1:] == (32, 16, 16) for c in codes)
    ev = json.loads((out / "eval.json").read_text())
    assert ev["obs"] == "pixels" and ev["eval_trials"] == 2 and ev["env_transitions"] == 40
    assert ev["updates"] > 0


def test_load_policy_gives_the_policy_the_evaluation_measured(tmp_path, monkeypatch):
    from minihil import env as env_lib
    captured = {}
    real_eval = train.run_eval
    monkeypatch.setattr(train, "run_eval", lambda cfg, act, *a: captured.setdefault("act", act) and real_eval(cfg, act, *a))
    assert run(tmp_path / "r", steps=120, eval_trials=1) == 0
    act, _ = train.load_policy(str(tmp_path / "r"))
    env = env_lib.make("insert", obs="state")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        assert np.allclose(act(obs), captured["act"](obs), atol=1e-6)


def test_load_policy_acts_like_the_checkpointed_policy(smoke, tmp_path):
    from minihil import env as env_lib
    act, cfg = train.load_policy(str(smoke))
    assert cfg.task == "insert" and cfg.obs == "state"
    env = env_lib.make("insert", obs="state")
    obs, _ = env.reset(seed=0)
    a = act(obs)
    assert a.shape == env.action_space.shape and np.all(np.abs(a) <= 1.0)
    assert np.array_equal(a, act(obs))  # without an rng: the mean, the same every time
    sampled = [act(obs, np.random.default_rng(s)) for s in range(2)]
    assert not np.array_equal(sampled[0], sampled[1])
    with pytest.raises(ValueError, match="not a minihil run folder"):
        train.load_policy(str(tmp_path))
    # Without the final policy.npz (a run still training) it is the checkpoint's policy.
    older = tmp_path / "older"
    shutil.copytree(smoke, older)
    (older / "policy.npz").unlink()
    older_act, _ = train.load_policy(str(older))
    assert older_act(obs).shape == a.shape
    for name in ("policy.npz", "checkpoint/actor.npz"):  # truncated files: a clear error naming them
        broken = tmp_path / ("broken_" + name.replace("/", "_"))
        shutil.copytree(older if "checkpoint" in name else smoke, broken)
        data = (broken / name).read_bytes()
        (broken / name).write_bytes(data[: len(data) // 2])
        with pytest.raises(ValueError, match=os.path.basename(name) + ": not a readable"):
            train.load_policy(str(broken))
    # weights saved as whole numbers (a damaged or hand-made file) would be truncated silently
    whole = tmp_path / "whole"
    shutil.copytree(smoke, whole)
    with np.load(whole / "policy.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    name = next(k for k in arrays if k.endswith(".W"))
    arrays[name] = arrays[name].astype(np.int32)
    np.savez(whole / "policy.npz", **arrays)
    with pytest.raises(ValueError, match=r"are not floating-point numbers"):
        train.load_policy(str(whole))


def test_pixel_crop_option_keeps_images_in_the_buffers_and_crops_them(tmp_path, monkeypatch):
    """--augment pixels: the paper's crop on the images themselves (the buffers hold the images
    and the backbone runs on every batch); --augment none: no crop at all."""
    from minihil import vision
    crops, code_crops = [], []
    real_crop, real_code_crop = vision.random_crop, vision.random_crop_codes
    monkeypatch.setattr(vision, "random_crop", lambda x, pad, rng: crops.append(x.shape) or real_crop(x, pad, rng))
    monkeypatch.setattr(vision, "random_crop_codes",
                        lambda x, cells, rng, *scale: code_crops.append(x.shape) or real_code_crop(x, cells, rng, *scale))
    tiny = ["--task", "flip", "--demos", "1", "--steps", "30", "--eval-trials", "1", "--batch-size", "8",
            "--hidden", "16", "--learning-starts", "20", "--checkpoint-every", "30", "--log-every", "30", "--no-gif"]
    assert train.main(tiny + ["--augment", "pixels", "--out", str(tmp_path / "px")]) == 0
    with np.load(tmp_path / "px" / "checkpoint" / "rl_buffer.npz", allow_pickle=False) as f:
        images = [f[k] for k in f.files if k.startswith("frames/") and f[k].dtype == np.uint8]
    assert len(images) == 2 and all(x.shape[1:] == (64, 64, 3) for x in images)
    assert crops and all(shape[1:] == (64, 64, 3) for shape in crops) and not code_crops
    calls = len(crops)
    assert train.main(tiny + ["--augment", "none", "--out", str(tmp_path / "none")]) == 0
    assert len(crops) == calls and not code_crops  # no crop of either kind
    assert train.main(tiny + ["--out", str(tmp_path / "codes")]) == 0
    assert len(crops) == calls and code_crops  # the default: the feature-map shift


def test_imports_run_one_way_nothing_imports_the_train_command():
    """The train command sits on top: no module of minihil imports it (but experiments.py, the layer
    above it, which runs it), not even inside a function
    (``classifier --hard-policy`` reads a run through ``minihil.wiring``), so there is no cycle
    train -> reward -> classifier -> train."""
    import ast
    folder = os.path.dirname(train.__file__)
    importers = []
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".py") or name in ("train.py", "experiments.py"):  # (experiments runs the command: above it)
            continue
        tree = ast.parse(open(os.path.join(folder, name)).read())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import) and any(a.name == "minihil.train" for a in node.names):
                importers.append(name)
            elif isinstance(node, ast.ImportFrom) and (node.module == "minihil.train" or (
                    node.module == "minihil" and any(a.name == "train" for a in node.names))):
                importers.append(name)
    assert not importers, f"these modules import the train command: {importers}"
