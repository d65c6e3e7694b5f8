"""The discrete gripper action through the loop: buffer, message, routing, checkpoint, resume."""
import json

import numpy as np
import pytest

import minihil.env as E  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from minihil import actor as A
from minihil import dqn, encoders, hil, rlpd, train
from minihil.buffers import ReplayBuffer, sample_symmetric
from minihil.human import make_expert
from minihil.spaces import Box

SPACE = {"x": Box((2,), np.float32, -1, 1)}


def _buffer(extras=dqn.GRASP_COLUMNS):
    return ReplayBuffer(10, SPACE, 3, extras=extras)


def _add(buf, i, ga):
    buf.add({"x": np.full(2, i, np.float32)}, np.zeros(3), 0.0, {"x": np.full(2, i + 1, np.float32)},
            1.0, 0.0, grasp_action=np.int64(ga), gripper_changed=np.bool_(i % 2))


def test_buffer_keeps_the_integer_columns_through_sample_save_and_load(tmp_path):
    buf = _buffer()
    for i in range(6):
        _add(buf, i, i % 3)
    batch = buf.transitions()
    assert batch["grasp_action"].dtype == np.int64 and batch["grasp_action"].tolist() == [0, 1, 2, 0, 1, 2]
    assert batch["gripper_changed"].dtype == bool and batch["gripper_changed"].tolist() == [0, 1, 0, 1, 0, 1]
    buf.save(tmp_path / "b.npz")
    other = _buffer()
    other.load(tmp_path / "b.npz")
    assert other.transitions()["grasp_action"].tolist() == batch["grasp_action"].tolist()
    with pytest.raises(ValueError, match="extras"):
        _buffer(extras=None).load(tmp_path / "b.npz")       # a buffer without the columns refuses it
    with pytest.raises(ValueError, match="extra columns"):
        buf.add({"x": np.zeros(2, np.float32)}, np.zeros(3), 0.0, {"x": np.zeros(2, np.float32)}, 1.0, 0.0)
    with pytest.raises(ValueError, match="integer"):
        buf.add({"x": np.zeros(2, np.float32)}, np.zeros(3), 0.0, {"x": np.zeros(2, np.float32)}, 1.0, 0.0,
                grasp_action=1.5, gripper_changed=False)
    demo = _buffer()
    _add(demo, 0, 2)
    mixed = sample_symmetric(demo, buf, 4, np.random.default_rng(0))
    assert mixed["grasp_action"][:2].tolist() == [2, 2] and mixed["grasp_action"].dtype == np.int64


def test_actor_message_records_the_executed_gripper_action_and_survives_encoding():
    env = E.make("pick_insert")
    keys = train.policy_keys(env.observation_space, "state")
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(8, 8))
    gcfg = dqn.GraspConfig(hidden_dims=(8, 8), epsilon_start=0.5, epsilon_end=0.5)
    policy = dqn.GraspPolicy(rlpd.Policy(encoders.obs_dim(env.observation_space, keys), 6, cfg,
                                         np.random.default_rng(0)), gcfg, np.random.default_rng(0))
    human = hil.ScriptedHuman(make_expert("pick_insert", rng=np.random.default_rng(1)),
                              hil.InterventionSchedule(p_start=1.0, off_course=0.0, max_steps=5))
    rngs = {k: np.random.default_rng(i) for i, k in enumerate(("env", "human", "policy"))}
    act = A.Actor(env, human, policy, train.make_featurize("state", keys), keys, rngs)
    msg = A.decode(A.encode(act.collect(40)))
    assert msg["grasp_action"].dtype == np.int64 and msg["gripper_changed"].dtype == bool
    np.testing.assert_array_equal(msg["grasp_action"], dqn.commands_to_index(msg["action"][:, -1:]))
    assert set(msg["grasp_action"].tolist()) >= {1}
    assert msg["intervened"].any() and (~msg["intervened"]).any()
    # routing: the human's steps reach the demo buffer with the human's gripper action
    bufs = {n: train.make_buffer(100, env.observation_space, keys, 7, train.buffer_extras(env))
            for n in ("demo", "rl")}
    hil.route_batch(A.message_batch(msg), bufs)
    demo = bufs["demo"].transitions()
    np.testing.assert_array_equal(demo["grasp_action"], msg["grasp_action"][msg["intervened"]])
    np.testing.assert_array_equal(bufs["rl"].transitions()["gripper_changed"], msg["gripper_changed"])


TINY = ["--task", "pick_insert", "--obs", "state", "--demos", "1", "--batch-size", "16", "--num-qs", "2",
        "--hidden", "16", "--learning-starts", "50", "--checkpoint-every", "30", "--log-every", "1000",
        "--eval-trials", "1", "--no-gif"]


def test_pick_insert_run_resumes_exactly_with_the_grasp_critic(tmp_path):
    assert train.main(TINY + ["--steps", "130", "--out", str(tmp_path / "a")]) == 0
    assert train.main(TINY + ["--steps", "120", "--out", str(tmp_path / "b")]) == 0   # an episode end
    assert train.main(["--resume", str(tmp_path / "b"), "--steps", "130"]) == 0
    a, b = tmp_path / "a", tmp_path / "b"
    assert (a / "metrics.csv").read_bytes() == (b / "metrics.csv").read_bytes()
    for name in ("rl_buffer.npz", "demo_buffer.npz", "learner.npz"):
        with np.load(a / "checkpoint" / name) as fa, np.load(b / "checkpoint" / name) as fb:
            keys = [k for k in fa.files if k.startswith(("extra/", "agent/grasp"))]
            assert keys and all(np.array_equal(fa[k], fb[k]) for k in keys), name
    with np.load(a / "checkpoint" / "rl_buffer.npz") as f:
        assert f["extra/grasp_action"].dtype == np.int64 and len(f["extra/grasp_action"]) == 130  # the last checkpoint is at the budget
    config = json.loads((a / "config.json").read_text())
    assert config["grasp"]["discount"] == 0.98 and config["grasp"]["double"] is True
    # the run's policy, loaded elsewhere, includes the grasp critic: 7 entries, gripper in {-1, 0, 1}
    act, cfg = train.load_policy(str(a))
    env = E.make("pick_insert")
    obs, _ = env.reset(seed=0)
    action = act(obs)
    assert action.shape == (7,) and action[-1] in (-1.0, 0.0, 1.0)
    # the robustness probe runs on such a run (smoke; figures are for benchmarks/, README)
    probe = _bench_grasp()
    assert probe.main(["--run", str(a), "--episodes", "1", "--out", str(tmp_path / "p.json")]) == 0
    assert set(json.loads((tmp_path / "p.json").read_text())) >= {"success_undisturbed", "success_disturbed"}


def _bench_grasp():
    import importlib.util
    import pathlib
    path = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_grasp.py"
    spec = importlib.util.spec_from_file_location("bench_grasp", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_probe_forces_the_part_out_and_the_expert_regrasps():
    probe = _bench_grasp()
    env = E.make("pick_insert")
    expert = make_expert("pick_insert", skill=1.0, rng=np.random.default_rng(0))
    act = lambda o: expert.act(env, o)  # noqa: E731
    ok, plain_steps, disturbed = probe.episode(env, act, 5, None, expert.reset)
    assert ok and not disturbed
    ok, steps, disturbed = probe.episode(env, act, 5, np.random.default_rng(0), expert.reset)
    assert disturbed and ok and steps > plain_steps + 3      # it lost the part, regrasped, finished


def test_pick_insert_from_pixels_with_its_classifier_reward(tmp_path):
    """The paper's setup for the gripper task, tiny: wrist + side codes, gripper_pos, the shipped
    classifier (slot + wrist views; the slot view the policy does not see) as the reward, the
    grasp critic on the PixelEncoder's features."""
    out = tmp_path / "pix"
    assert train.main(["--task", "pick_insert", "--demos", "1", "--steps", "40", "--eval-trials", "1",
                       "--batch-size", "8", "--hidden", "16", "--learning-starts", "20", "--no-gif",
                       "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["reward_classifier"]["views"] == ["slot", "wrist"] and "grasp" in config
    assert {"wrist", "side", "gripper_pos"} <= set(config["policy_keys"]) and "slot" not in config["policy_keys"]
    with np.load(out / "checkpoint" / "learner.npz") as f:
        assert any(k.startswith("agent/grasp/") for k in f.files)


def test_classifier_command_runs_for_pick_insert(tmp_path):
    from minihil import classifier
    cfg = classifier.ClassifierConfig(task="pick_insert", positives=6, negatives=20, steps=5, batch_size=8,
                                      out=str(tmp_path / "c.npz"))
    lines = []
    clf, report = classifier.run(cfg, argv=[], log=lines.append)
    assert clf.views == ("slot", "wrist") and (tmp_path / "c.npz").is_file() and "held_out" in report
    assert any("0.3 of the negatives near misses" in line for line in lines)  # pick_insert's default


def test_bad_grasp_flags_are_refused_with_a_clear_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:  # (its range, [-1, 0], is the flag's: argparse refuses it)
        train.main(TINY + ["--grasp-penalty", "0.5", "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2 and "--grasp-penalty" in capsys.readouterr().err
    assert train.main(TINY + ["--grasp-epsilon", "1.5", "--out", str(tmp_path / "y")]) == 1
    assert "--grasp-epsilon" in capsys.readouterr().err


def test_demos_from_a_file_get_the_gripper_columns(tmp_path):
    """A demo file (teleop's format) holds no gripper columns; train derives them from the actions."""
    from minihil import demos
    env = E.make("pick_insert")
    keys = train.policy_keys(env.observation_space, "state")
    (episodes, _) = train.collect_demos(env, make_expert("pick_insert", skill=1.0, rng=np.random.default_rng(0)),
                                        1, np.random.default_rng(3), keys)
    ep = dict(episodes[0], seed=int(np.random.default_rng(3).integers(0, A.EVAL_SEED_BASE)), success=True)
    demos.save_demos(str(tmp_path / "d.npz"), [ep], {"task": "pick_insert", "seed": 0, "who": "test",
                     "date_utc": "-", "action_dim": 7, "device": "script"},
                     {k: env.observation_space[k] for k in keys})
    out = tmp_path / "run"
    assert train.main(TINY + ["--steps", "30", "--demos-from", str(tmp_path / "d.npz"), "--out", str(out)]) == 0
    with np.load(out / "checkpoint" / "demo_buffer.npz") as f:
        np.testing.assert_array_equal(f["extra/grasp_action"][:len(ep["action"])], ep["grasp_action"])
        np.testing.assert_array_equal(f["extra/gripper_changed"][:len(ep["action"])], ep["gripper_changed"])
