"""The learned reward (HIL-SERL Sections 3.3, 3.5): the classifier learns, saves, loads and refuses bad files."""
import os
import subprocess
import sys

import numpy as np
import pytest

from minihil import classifier, vision
from minihil.spaces import Box


def _backbone(seed=0):
    net = vision.Backbone(np.random.default_rng(seed), channels=(4, 8))
    bb = vision.FrozenBackbone(net, 16, np.ones(8, np.float32))
    feats = bb.features(np.random.default_rng(1).integers(0, 256, (64, 16, 16, 3), dtype=np.uint8))
    bb.code_scale = np.maximum(np.percentile(feats.reshape(-1, 8), 99.9, axis=0), 1e-3).astype(np.float32)
    return bb


def _synthetic(bb, n, rng):
    """Gray noise images; positives carry a bright 6x6 square in the top-left corner."""
    images = rng.integers(60, 120, (n, 16, 16, 3), dtype=np.uint8)
    label = (np.arange(n) % 4 == 0).astype(np.float32)  # 1 in 4 positive, like 200 vs 1000
    images[label > 0, 1:7, 1:7] = 250
    return {"label": label, "images/wrist": images, "codes/wrist": bb.codes(images)}


def test_classifier_learns_a_small_synthetic_problem_quickly():
    bb, rng = _backbone(), np.random.default_rng(0)
    clf = classifier.RewardClassifier(("wrist",), rng, backbone=bb, hidden=32, bottleneck_dim=32)
    train, held = _synthetic(bb, 200, rng), _synthetic(bb, 100, rng)
    before = classifier.confusion(clf, held)["accuracy"]
    losses = classifier.train_classifier(clf, train, steps=150, batch_size=32, lr=3e-3, rng=rng)
    after = classifier.confusion(clf, held)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    assert after["accuracy"] >= 0.95 and after["accuracy"] > before
    assert after["tp"] + after["fp"] + after["tn"] + after["fn"] == 100


def test_probabilities_reward_threshold_and_single_observations():
    bb, rng = _backbone(), np.random.default_rng(0)
    clf = classifier.RewardClassifier(("wrist",), rng, backbone=bb, hidden=16, bottleneck_dim=16, threshold=0.8)
    data = _synthetic(bb, 6, rng)
    batch = {"wrist": data["codes/wrist"], "tcp_pose": np.zeros((6, 7), np.float32)}  # extra keys are ignored
    p = clf.predict_proba(batch)
    assert p.shape == (6,) and np.all((p > 0) & (p < 1))
    np.testing.assert_array_equal(clf.reward(batch), (p >= 0.8).astype(np.float32))
    one = clf.predict_proba({"wrist": data["codes/wrist"][2]})
    assert isinstance(one, float) and abs(one - p[2]) < 1e-6
    # Raw images give the same answer as their codes (up to quantisation).
    np.testing.assert_allclose(clf.predict_proba({"wrist": data["images/wrist"]}), p, atol=0.02)
    with pytest.raises(ValueError, match="threshold"):
        classifier.RewardClassifier(("wrist",), rng, backbone=bb, threshold=1.5)


def test_save_load_roundtrip_and_clear_errors(tmp_path):
    bb, rng = _backbone(), np.random.default_rng(0)
    clf = classifier.RewardClassifier(("wrist",), rng, backbone=bb, hidden=16, bottleneck_dim=16, threshold=0.7)
    path = tmp_path / "clf.npz"
    classifier.save_classifier(path, clf)
    again = classifier.load_classifier(path, backbone=bb)
    obs = {"wrist": _synthetic(bb, 4, rng)["codes/wrist"]}
    np.testing.assert_allclose(again.predict_proba(obs), clf.predict_proba(obs), rtol=1e-6)
    assert again.threshold == 0.7 and again.views == ("wrist",)
    with pytest.raises(ValueError, match="another backbone"):
        classifier.load_classifier(path, backbone=_backbone(seed=5))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable"):
        classifier.load_classifier(bad, backbone=bb)
    with pytest.raises(ValueError, match="not found"):
        classifier.load_classifier(tmp_path / "none.npz", backbone=bb)


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
def test_classifier_command_smoke(tmp_path):
    out = tmp_path / "clf.npz"
    cmd = [sys.executable, "-m", "minihil.classifier", "--task", "insert", "--positives", "4",
           "--negatives", "30", "--steps", "5", "--hard-examples", "--hard-episodes", "1",
           "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "held-out accuracy" in result.stdout
    clf = classifier.load_classifier(out)
    assert clf.meta["task"] == "insert" and "held_out" in clf.meta["report"]


def test_classifier_reward_env_ends_the_episode_on_its_own_reward():
    bb, rng = _backbone(), np.random.default_rng(0)
    clf = classifier.RewardClassifier(("wrist",), rng, backbone=bb, hidden=16, bottleneck_dim=16)
    data = _synthetic(bb, 8, rng)
    clf.predict_proba = lambda obs: 0.9 if obs["wrist"].max() > 200 else 0.1  # a stand-in decision

    class FakeEnv:
        max_steps = 3
        observation_space = {"wrist": Box((16, 16, 3), np.uint8, 0, 255)}

        def __init__(self):
            self.frames = []

        def reset(self, seed=None):
            return {"wrist": self.frames[0]}, {"success": False}

        def step(self, action):
            f = self.frames.pop(0)
            return {"wrist": f}, 1.0, True, False, {"success": True}  # the env thinks: success

    env = FakeEnv()
    env.frames = [data["images/wrist"][1], data["images/wrist"][2], data["images/wrist"][0]]  # neg, neg, pos
    wrapped = classifier.ClassifierRewardEnv(env, clf)
    wrapped.reset()
    _, r, term, trunc, info = wrapped.step(None)
    assert (r, term, trunc) == (0.0, False, False), "the env's own success must not end the episode"
    assert info["success"] and info["env_reward"] == 1.0 and info["classifier_p"] == 0.1
    _, r, term, trunc, _ = wrapped.step(None)
    assert (r, term, trunc) == (0.0, False, False)
    _, r, term, trunc, _ = wrapped.step(None)
    assert (r, term, trunc) == (1.0, True, False)
    env.frames = [data["images/wrist"][1]] * 4
    wrapped.reset()
    for _ in range(3):
        _, r, term, trunc, _ = wrapped.step(None)
    assert (r, term, trunc) == (0.0, False, True), "max_steps truncates"


def test_reward_module_is_layer_one_and_classifier_re_exports_it():
    from minihil import reward
    for name in ("RewardClassifier", "ClassifierRewardEnv", "save_classifier", "load_classifier",
                 "make_pixel_env", "load_or_train", "default_path", "DEFAULT_VIEWS", "DEFAULT_THRESHOLD"):
        assert getattr(classifier, name) is getattr(reward, name), name
    code = "import sys, minihil.reward; assert 'minihil.classifier' not in sys.modules, 'reward imports the command'"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


def test_load_or_train_trains_through_the_command_only_when_nothing_loads(monkeypatch):
    from minihil import reward
    sentinel, calls, lines = object(), [], []
    monkeypatch.setattr(reward, "load_classifier", lambda task: sentinel)
    monkeypatch.setattr(classifier, "train_default", lambda task, log, **kw: calls.append((task, kw)) or "trained")
    assert reward.load_or_train("flip", log=lines.append) is sentinel and not calls

    def missing(task):
        raise ValueError("reward classifier x.npz: not found")

    monkeypatch.setattr(reward, "load_classifier", missing)
    assert reward.load_or_train("insert", log=lines.append, steps=3) == "trained"
    assert calls == [("insert", {"steps": 3})] and "training one now" in lines[-1]


def test_wander_actions_are_smooth_bounded_and_follow_the_seed():
    a = classifier.wander_actions(6, 2000, np.random.default_rng(3))
    assert a.shape == (2000, 6) and np.abs(a).max() <= 1.0
    assert np.array_equal(a, classifier.wander_actions(6, 2000, np.random.default_rng(3)))
    assert 0.4 < a.std() < 0.8  # moves the arm around, not a jitter in place
    lag1 = np.mean([np.corrcoef(a[:-1, i], a[1:, i])[0, 1] for i in range(6)])
    assert lag1 > 0.7  # smooth: each action is mostly the one before


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
def test_collect_takes_the_asked_share_of_negatives_from_wandering():
    bb = vision.load_backbone()
    data = classifier.collect("insert", ("wrist",), 4, 40, np.random.default_rng(0), bb, wander=0.25)
    wander = data["source"] == classifier.SOURCE["wander"]
    assert int(np.sum(data["label"] > 0.5)) == 4 and int(np.sum(data["label"] < 0.5)) == 40
    assert int(np.sum(wander & (data["label"] < 0.5))) == 10
    assert data["codes/wrist"].shape == (44,) + bb.code_shape
    # the episodes of the two kinds are different episodes
    assert not set(data["episode"][wander]) & set(data["episode"][~wander])


def test_hard_policy_frames_the_classifier_gets_wrong_are_added_and_fixed(tmp_path, monkeypatch):
    """Reward hacking in miniature: the policy's states look like successes (the bright square)
    but carry a second bright mark and are not. The first classifier calls them successes; the frames from
    the policy's rollouts are added as hard examples and the retrained classifier rejects them."""
    bb, rng = _backbone(), np.random.default_rng(0)

    def synthetic(n, seed, hacked=False):
        d = _synthetic(bb, n, np.random.default_rng(seed))
        d["episode"] = np.arange(n) // 10 + (1000 if hacked else 0)
        d["source"] = np.zeros(n, np.int8)
        if hacked:  # every frame has the success square and a second mark, and none is a success
            d["images/wrist"][:, 1:7, 1:7] = 250
            d["images/wrist"][:, 9:15, 9:15] = 250
            d["codes/wrist"] = bb.codes(d["images/wrist"])
            d["label"][:] = 0.0
            d["source"][:] = classifier.SOURCE["policy"]
        return d

    calls = []
    monkeypatch.setattr(vision, "load_backbone", lambda *a, **k: bb)
    monkeypatch.setattr(classifier, "collect", lambda *a, **k: synthetic(300, 1))
    monkeypatch.setattr(classifier, "check_policy_run", lambda run_dir, task=None: None)  # no real run here
    monkeypatch.setattr(classifier, "policy_frames",
                        lambda run_dir, views, episodes, *a, **k: calls.append((run_dir, episodes)) or synthetic(60, 2, True))
    cfg = classifier.ClassifierConfig(task="insert", views="wrist", steps=150, batch_size=32, lr=3e-3, hidden=32,
                                      hard_policy="runs/x,runs/y", hard_policy_episodes=6, out=str(tmp_path / "c.npz"))
    clf, report = classifier.run(cfg, argv=[], log=lambda *a: None)
    assert calls == [("runs/x", 6), ("runs/y", 6)]  # comma-separated runs: each one a source
    for source in ("policy", "policy2"):
        assert report[f"{source}_before"]["fp"] >= 30  # the hack worked on the first classifier
        assert report[f"{source}_after"]["fp"] <= 3
    assert report["hard_examples"] == sum(report[f"{s}_before"]["fp"] + report[f"{s}_before"]["fn"]
                                          for s in ("policy", "policy2"))
    assert report["held_out"]["accuracy"] >= 0.95  # and it still knows a real success


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
@pytest.mark.parametrize("augment", ["codes", "pixels"])
def test_policy_frames_roll_out_a_real_pixel_run(tmp_path, augment):
    """A tiny insert run from pixels (its buffers hold codes, or images with --augment pixels);
    its policy's rollouts come back in collect's format, with both wrist views, and merge with it."""
    from minihil import train
    run = tmp_path / "run"
    assert train.main(["--task", "insert", "--demos", "1", "--steps", "20", "--eval-trials", "1",
                       "--batch-size", "8", "--hidden", "16", "--learning-starts", "10", "--human", "none",
                       "--checkpoint-every", "20", "--log-every", "20", "--no-gif", "--augment", augment,
                       "--out", str(run)]) == 0
    bb = vision.load_backbone()
    views = ("wrist", "wrist2")  # wrist2: a camera the policy never saw
    data = classifier.policy_frames(str(run), views, 1, np.random.default_rng(0), bb, task="insert")
    n = len(data["label"])
    assert n == 100 or data["label"][-1] == 1.0  # insert ends at the time limit or on success only
    assert set(np.unique(data["source"])) == {classifier.SOURCE["policy"]}
    for v in views:
        assert np.array_equal(data[f"codes/{v}"], bb.codes(data[f"images/{v}"]))  # codes are of these frames
    expert = classifier.collect("insert", views, 2, 5, np.random.default_rng(0), bb)
    assert set(data) == set(expert)
    merged = classifier.merge(expert, data)
    assert all(len(a) == len(expert["label"]) + n for a in merged.values())
    assert all(merged[k].dtype == expert[k].dtype for k in expert)


def test_hard_policy_refuses_wrong_runs_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setattr(classifier, "collect", lambda *a, **k: pytest.fail("collected before checking"))
    state_run = tmp_path / "state_run"
    state_run.mkdir()
    (state_run / "config.json").write_text('{"train": {"task": "insert", "obs": "state"}}')
    bad = {str(tmp_path): "not a minihil run folder", str(state_run): "trained with --obs pixels"}
    for run_dir, message in bad.items():
        with pytest.raises(ValueError, match=message):
            classifier.run(classifier.ClassifierConfig(task="insert", hard_policy=run_dir), argv=[])
    (state_run / "config.json").write_text('{"train": {"task": "flip", "obs": "pixels"}}')
    with pytest.raises(ValueError, match="a flip run, not insert"):
        classifier.run(classifier.ClassifierConfig(task="insert", hard_policy=str(state_run)), argv=[])
    with pytest.raises(ValueError, match="a flip run, not insert"):  # every run of a list is checked first
        classifier.run(classifier.ClassifierConfig(task="insert", hard_policy=f",{state_run}"), argv=[])
    (state_run / "config.json").write_text('{"train": {"task": "insert", "obs": "pixels"}}')
    with pytest.raises(ValueError, match="neither policy.npz nor checkpoint/actor.npz"):  # no policy: before the work
        classifier.run(classifier.ClassifierConfig(task="insert", hard_policy=str(state_run)), argv=[])


def test_hard_policy_lists_are_stripped_and_refuse_repeats_and_empty_names(tmp_path):
    (tmp_path / "a").mkdir()
    assert classifier.hard_policy_runs(f" {tmp_path}/a , b,") == [f"{tmp_path}/a", "b"]
    assert classifier.hard_policy_runs("") == []
    with pytest.raises(ValueError, match="names no run folder"):
        classifier.hard_policy_runs(",, ")
    for twice in (f"{tmp_path}/a,{tmp_path}/a/", f"{tmp_path}/a,{tmp_path}/a/../a"):
        with pytest.raises(ValueError, match="twice"):
            classifier.hard_policy_runs(twice)
    with pytest.raises(ValueError, match=r"wander.*in \[0, 1\]"):
        classifier.run(classifier.ClassifierConfig(task="insert", wander=1.5), argv=[])


def test_classifier_reward_env_hides_the_cameras_only_the_classifier_sees():
    """Insert's classifier reads wrist and wrist2; the policy sees wrist and side: wrist2 is read
    for the reward and removed from what the policy (and its buffers) get."""
    seen = []

    class Clf:
        threshold = 0.75

        def predict_proba(self, obs):
            seen.append(sorted(obs))
            return 0.9 if obs["wrist2"].max() > 0 else 0.1

    img = Box((4, 4, 3), np.uint8, 0, 255)

    class FakeEnv:
        max_steps = 5
        observation_space = {"wrist": img, "side": img, "wrist2": img, "tcp_pose": Box((7,), np.float32, -1, 1)}

        def reset(self, seed=None):
            return {k: np.zeros(b.shape, b.dtype) for k, b in self.observation_space.items()}, {"success": False}

        def step(self, action):
            obs, _ = self.reset()
            obs["wrist2"][:] = 1
            return obs, 0.0, False, False, {"success": True}

    wrapped = classifier.ClassifierRewardEnv(FakeEnv(), Clf(), hide=("wrist2",))
    assert sorted(wrapped.observation_space) == ["side", "tcp_pose", "wrist"]
    obs, _ = wrapped.reset()
    assert "wrist2" not in obs
    obs, r, term, _, _ = wrapped.step(None)
    assert "wrist2" not in obs and (r, term) == (1.0, True) and "wrist2" in seen[-1]
    with pytest.raises(ValueError, match="not in the observation space"):
        classifier.ClassifierRewardEnv(FakeEnv(), Clf(), hide=("wrist3",))


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
def test_insert_pixel_env_gives_the_policy_its_cameras_and_the_classifier_both_wrist_views():
    env = classifier.make_pixel_env("insert")
    assert env.clf.views == ("wrist", "wrist2")
    obs, _ = env.reset(seed=0)
    assert {"wrist", "side"} <= set(obs) and "wrist2" not in obs
    assert set(env.observation_space) == set(obs)
    obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert "wrist2" not in obs and 0.0 <= info["classifier_p"] <= 1.0
    env.close()


def test_demo_collection_says_when_the_classifier_ends_the_expert_s_episodes_early():
    """A classifier that fires before the simulator's success (found on handover: the bar set in the
    basket, still gripped) makes every demo fail; the error must say that, not blame the expert."""
    from minihil import loop
    from minihil.spaces import Box as B

    class EarlyRewardEnv:  # reward 1 and terminated at step 2, while the ground truth is no success
        max_steps = 5
        action_space = B((1,), np.float32, -1, 1)

        def reset(self, seed=None):
            self.t = 0
            return {"x": np.zeros(1, np.float32)}, {}

        def step(self, action):
            self.t += 1
            return {"x": np.zeros(1, np.float32)}, float(self.t == 2), self.t == 2, False, {"success": False}

    class Expert:
        def reset(self):
            pass

        def act(self, env, obs):
            return np.zeros(1)

    with pytest.raises(loop.TrainingStopped, match="reward classifier ended 4 of them before"):
        loop.collect_demos(EarlyRewardEnv(), Expert(), 1, np.random.default_rng(0), ["x"], max_attempts=4)
    EarlyRewardEnv.step = lambda self, a: ({"x": np.zeros(1, np.float32)}, 0.0, False, True, {"success": False})
    with pytest.raises(loop.TrainingStopped) as err:  # a plain failure: no word of the classifier
        loop.collect_demos(EarlyRewardEnv(), Expert(), 1, np.random.default_rng(0), ["x"], max_attempts=2)
    assert "classifier" not in str(err.value)


def test_near_miss_episodes_record_the_part_let_go_near_the_slot_from_the_drop_on():
    """pick_insert's near misses (the states four pixel runs found): each episode records only
    the frames from the drop on (a few small moves, the gripper opened, the part settling), ends
    with the gripper open and the part near the slot, and is mostly not a success."""
    from minihil import env as envs
    from minihil import human
    env = envs.make("pick_insert", obs="pixels", image_size=16, cameras=("slot",))
    expert = human.make_expert("pick_insert", rng=np.random.default_rng(1))
    rng, ends = np.random.default_rng(5), []
    for ep in range(4):
        got = []
        classifier.near_miss_episode(env, expert, rng, lambda obs, info, k: got.append((obs, info, k)), ep)
        s = env.expert_state()
        assert 1 <= len(got) <= 3 + 1 + 12  # wiggle moves, the opening, the settling: no carry frames
        assert all(k == ep for _, _, k in got) and got[0][0]["slot"].shape == (16, 16, 3)
        assert not s["closed"]
        assert np.hypot(*s["part_in_slot"][:2]) < 0.05
        ends.append(bool(got[-1][1]["success"]))
    env.close()
    assert sum(ends) <= 2  # mostly failures: the negatives they are for


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
def test_collect_takes_the_asked_share_of_negatives_from_near_misses_and_refuses_other_tasks():
    bb = vision.load_backbone()
    data = classifier.collect("pick_insert", ("slot",), 2, 20, np.random.default_rng(0), bb, wander=0.0,
                              near_misses=0.25, max_episodes=20)
    near = data["source"] == classifier.SOURCE["near_miss"]
    assert int(np.sum(near & (data["label"] < 0.5))) == 5 and int(np.sum(data["label"] < 0.5)) == 20
    assert not set(data["episode"][near]) & set(data["episode"][~near])
    # with a small episode budget the near misses must not use up the wandering's (they did once:
    # the hard-example search of the shipped file's command found no wandering frames)
    both = classifier.collect("pick_insert", ("slot",), 1, 20, np.random.default_rng(0), bb, wander=0.25,
                              near_misses=0.25, max_episodes=1)
    assert int(np.sum(both["source"] == classifier.SOURCE["wander"])) == 5
    assert int(np.sum(both["source"] == classifier.SOURCE["near_miss"])) == 5
    with pytest.raises(ValueError, match="only pick_insert"):
        classifier.collect("flip", ("wrist",), 2, 20, np.random.default_rng(0), bb, near_misses=0.2)
    with pytest.raises(ValueError, match="together at most 1"):
        classifier.collect("pick_insert", ("slot",), 2, 20, np.random.default_rng(0), bb, wander=0.8,
                           near_misses=0.3)


@pytest.mark.skipif(not os.path.exists(vision.DEFAULT_WEIGHTS), reason="shipped backbone weights missing")
def test_pick_insert_pixel_env_renders_the_slot_view_for_the_classifier_only():
    env = classifier.make_pixel_env("pick_insert")
    assert env.clf.views == ("slot", "wrist")
    obs, _ = env.reset(seed=0)
    assert {"wrist", "side"} <= set(obs) and "slot" not in obs and set(env.observation_space) == set(obs)
    obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert "slot" not in obs and 0.0 <= info["classifier_p"] <= 1.0
    env.close()
    from minihil import env as envs
    raw = envs.make("pick_insert", obs="pixels", cameras=("slot",))
    first = raw.reset(seed=0)[0]["slot"]
    assert first.std() > 10  # the block and the table, not a blank frame
    raw.close()
