"""Section 5's analysis (minihil/analysis.py): Eq. (4) on hand-made critics, the heatmap counts, the
workspace coordinates against the simulator, and a smoke run of the command."""
import json

import numpy as np
import pytest

from minihil import analysis as A
from minihil import env as E
from minihil import runfolder
from minihil import train as T


def test_eq4_variance_of_a_linear_critic_is_c_squared_over_3_times_the_weights_squared():
    # Q(s, a) = s . u + a . w: noise eps ~ U[-c, c]^A gives Var = (c^2 / 3) * sum(w^2), whatever s.
    w, u = np.array([1.0, -2.0, 0.5]), np.array([3.0, 1.0])
    q_fn = lambda o, a: o @ u + a @ w  # noqa: E731
    obs = np.array([[0.0, 0.0], [1.0, -4.0]], np.float32)
    action = np.zeros((2, 3), np.float32)  # away from the bounds: no clipping
    var, mean = A.q_variance(q_fn, obs, action, np.random.default_rng(0), c=0.2, samples=40_000)
    expected = 0.2 ** 2 / 3 * np.sum(w ** 2)
    np.testing.assert_allclose(var, expected, rtol=0.03)
    np.testing.assert_allclose(mean, obs @ u, atol=0.01)
    # The paper's 100 samples: an estimate of the same variance, not exact.
    var100, _ = A.q_variance(q_fn, obs, action, np.random.default_rng(1))
    assert np.all(np.abs(var100 / expected - 1) < 0.5)


def test_eq4_is_zero_where_q_ignores_the_action_and_grows_with_the_noise():
    obs, action = np.random.default_rng(0).normal(size=(5, 4)), np.zeros((5, 2))
    var, _ = A.q_variance(lambda o, a: o.sum(axis=1), obs, action, np.random.default_rng(0))
    assert np.all(var == 0)
    q_fn = lambda o, a: -np.sum(a ** 2, axis=1)  # noqa: E731  (a peak at a = 0)
    small = A.q_variance(q_fn, obs, action, np.random.default_rng(0), c=0.1)[0]
    large = A.q_variance(q_fn, obs, action, np.random.default_rng(0), c=0.4)[0]
    assert np.all(large > 10 * small)


def test_eq4_clips_the_noisy_action_to_the_action_space():
    seen = []

    def q_fn(o, a):
        seen.append(a)
        return a[:, 0]
    A.q_variance(q_fn, np.zeros((3, 1)), np.array([[1.0], [-1.0], [0.0]]), np.random.default_rng(0))
    a = np.concatenate(seen)
    assert a.min() >= -1.0 and a.max() <= 1.0 and a.max() == 1.0


def test_eq4_noise_goes_on_the_twist_only_when_the_gripper_is_an_action_entry():
    # Q depends on the last (gripper) entry only: no variance when the noise spares it, c^2/3 when not.
    q_fn = lambda o, a: a[:, -1]  # noqa: E731
    obs, action = np.zeros((3, 2)), np.zeros((3, 7))
    spared = A.q_variance(q_fn, obs, action, np.random.default_rng(0), noise_dims=6)[0]
    assert np.all(spared == 0)
    hit = A.q_variance(q_fn, obs, action, np.random.default_rng(0), samples=20_000)[0]
    np.testing.assert_allclose(hit, 0.2 ** 2 / 3, rtol=0.05)
    with pytest.raises(ValueError, match="noise_dims"):
        A.q_variance(q_fn, obs, action, np.random.default_rng(0), noise_dims=8)


def test_heatmap_counts_sum_to_the_visited_states_and_rows_run_top_down():
    coords = np.array([[0.1, 0.9], [0.1, 0.95], [0.95, 0.05], [5.0, -3.0]])  # the last one outside
    counts = A.heatmap_counts(coords, ((0, 1), (0, 1)), bins=10)
    assert counts.sum() == len(coords)
    assert counts[0, 1] == 2          # y 0.9 -> the top row
    assert counts[9, 9] == 2          # (0.95, 0.05) and the outside point in the bottom right cell
    assert A.concentration(counts) == 0.5    # two cells visited, equally: the busier tenth (one cell) has half
    assert A.concentration(A.heatmap_counts(coords[:1], ((0, 1), (0, 1)))) == 1.0
    even = np.ones((10, 10), np.int64)
    assert A.concentration(even) == pytest.approx(0.1)


def test_insert_workspace_is_the_tcp_relative_to_the_slot_bottom():
    env = E.make("insert", obs="state")
    rows, truth = [], []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(4):
            obs, *_ = env.step(np.array([0.5, -0.3, -0.6, 0.1, 0.0, 0.3], np.float32))
        st = env.expert_state()
        rows.append(obs["target_pose"])
        truth.append(100.0 * (st["tcp_pos"] - st["slot_bottom"])[1:3])
    env.close()
    coords, labels = A.workspace("insert", {"target_pose": np.stack(rows)})
    np.testing.assert_allclose(coords, np.stack(truth), atol=1e-3)  # cm
    assert "cm" in labels[0] and "cm" in labels[1]


def test_stage_ends_pick_kept_checkpoints_near_the_fractions():
    assert A.stage_ends([0, 100, 200, 300, 400, 500, 600], 600, 3) == [200, 400, 600]
    assert A.stage_ends([], 90, 3) == [30, 60, 90]
    assert A.stage_ends([0, 100, 150], 150, 3) == [100, 150]  # fewer checkpoints, fewer stages


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("analysis") / "run"
    T.train(T.TrainConfig(task="insert", obs="state", steps=300, demos=2, hidden=16, batch_size=16, num_qs=2,
                          utd=0.5, eval_trials=0, gif=False, out=str(out), keep_checkpoints=True,
                          checkpoint_every=50, learning_starts=50))
    return out


def test_kept_checkpoints_and_the_visited_states_come_from_the_run(run):
    kept = runfolder.kept_checkpoints(str(run))
    assert kept[0][0] == 0 and kept[-1][0] == 300 and len(kept) >= 4
    visited = A.visited_states(str(run))
    assert visited["step"].tolist() == list(range(1, 301))
    assert set(visited["obs"]) >= {"target_pose", "tcp_pose"}


def test_the_command_writes_the_three_figures_and_their_numbers(run, tmp_path):
    out = tmp_path / "a"
    assert A.main([str(run), "--out", str(out), "--states", "20", "--points", "3", "--tries", "2"]) == 0
    for name in ("funnel.png", "critical_states.png", "policy_std.png"):
        assert (out / name).stat().st_size > 5000, name
    result = json.loads((out / "analysis.json").read_text())
    stages = result["funnel"]["runs"]["HIL-SERL"]
    assert [s["steps"] for s in stages][-1][1] == 300
    assert sum(s["states"] for s in stages) == 300
    for s in stages:  # every visited state of the stage is in its heatmap
        assert np.sum(s["counts"]) == s["states"]
    crit = result["critical_states"]["checkpoints"]
    assert len(crit) == 3 and all(c["states"] == 20 and c["var_mean"] >= 0 for c in crit)
    assert result["policy_std"]["episodes"] and all(e["std_mean"] > 0 for e in result["policy_std"]["episodes"])


def test_a_run_that_is_not_a_state_hilserl_run_is_refused(tmp_path):
    assert A.main([str(tmp_path)]) == 1
    with pytest.raises(ValueError, match="workspaces of insert, pick_insert and flip"):
        A.workspace("handover", {})
    with pytest.raises(ValueError, match="pick_insert needs target_pose"):
        A.workspace("pick_insert", {})


@pytest.mark.parametrize("grasp_critic", [True, False])
def test_the_command_on_a_pick_insert_run(tmp_path, grasp_critic):
    # The gripper task: the twist's critics (the grasp critic's argmax for the gripper, or the
    # gripper as RLPD's 7th entry, spared by the noise), the slot's workspace, the twist's std.
    # The run without a grasp critic keeps no checkpoints: Eq. 4 on its final critics only.
    run = tmp_path / "run"
    T.train(T.TrainConfig(task="pick_insert", obs="state", steps=240, demos=1, hidden=16, batch_size=16, num_qs=2,
                          utd=0.25, eval_trials=0, gif=False, out=str(run), keep_checkpoints=grasp_critic,
                          checkpoint_every=120, learning_starts=40, grasp_critic=grasp_critic))  # (episodes of 120 steps)
    out = tmp_path / "a"
    assert A.main([str(run), "--out", str(out), "--states", "10", "--points", "2", "--tries", "1"]) == 0
    result = json.loads((out / "analysis.json").read_text())
    assert sum(s["states"] for s in result["funnel"]["runs"]["HIL-SERL"]) == 240
    crit = result["critical_states"]["checkpoints"]
    assert len(crit) == 2 and crit[1]["step"] == 240 and crit[1]["states"] == 10 and crit[1]["var_mean"] >= 0
    assert (crit[0] is not None) == grasp_critic
    assert result["funnel"]["axes"][0].startswith("tcp y - slot y")
    motion, _, _, noise_dims = A.load_agent(str(run), A.critics_at(str(run))[240])
    assert noise_dims == 6 and motion.act_dim == (6 if grasp_critic else 7)
    ep = A.policy_std(str(run), episodes=1, tries=1)[0]
    assert ep["std"].shape[1] == 6 and ep["gripper"].shape == (len(ep["std"]), 1)
    if grasp_critic:  # the argmax, as -1 / 0 / +1 (without it: RLPD's continuous entry)
        assert set(np.unique(ep["gripper"])) <= {-1.0, 0.0, 1.0}
