"""Two arms and the handover task: both controllers in one C loop against the NumPy reference,
each arm's observations in its own frame, the 9-action index, the expert, a train smoke run, bad
actions."""
import numpy as np
import pytest

import minihil.env as E  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from minihil import controller as C
from minihil import dqn, handover as H, human, se3, train

import mujoco


@pytest.fixture(scope="module")
def env():
    return E.make("handover")


def _two_arm_group(backend):
    """The handover model, both arms pulled 2 cm / 0.1 rad away from where they are, as a group."""
    m = H.build_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetData(m, d)
    d.qpos[:7] = d.qpos[9:16] = E.HOME_Q["insert"]
    d.qpos[9] += 0.3                                   # the right arm turned: the arms differ
    b = m.jnt_qposadr[m.body_jntadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "bar")]]
    d.qpos[b:b + 3] = (0.5, 0.6, 0.3)                  # the bar out of the way, falling
    d.qpos[b + 3] = 1.0
    mujoco.mj_forward(m, d)
    arms = [C.Controller(m, d, f"{side}_tcp", 7, backend=backend, first_dof=9 * k, first_actuator=7 * k)
            for k, side in enumerate(H.ARMS)]
    for k, c in enumerate(arms):
        pos, quat = c.site_pose()
        c.set_impedance_target(pos + [0.02, -0.01 * (k + 1), 0.015], se3.quat_multiply(
            se3.rotvec_to_quat(np.array([0.0, 0.1, 0.05 * k])), quat))
    return m, d, arms, C.ControllerGroup(arms)


def test_both_arms_in_one_c_loop_match_the_numpy_reference():
    runs = {}
    for backend in ("c", "numpy"):
        m, d, arms, group = _two_arm_group(backend)
        group.run(60)
        runs[backend] = (d.qpos.copy(), d.time, [a.last_torque() for a in arms], d.ctrl[:14].copy())
    (q_c, t_c, tau_c, u_c), (q_n, t_n, tau_n, u_n) = runs["c"], runs["numpy"]
    assert t_c == pytest.approx(0.06) and t_n == pytest.approx(0.06)   # 60 ticks for BOTH arms, once
    np.testing.assert_allclose(q_c, q_n, atol=1e-9)
    for a, b in zip(tau_c, tau_n):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(u_c[7:], tau_c[1])        # each arm writes its own actuators
    assert np.abs(q_c[:7] - E.HOME_Q["insert"]).max() > 1e-3          # both arms moved
    assert np.abs(q_c[9:16] - (E.HOME_Q["insert"] + [0.3, 0, 0, 0, 0, 0, 0])).max() > 1e-3


def test_one_loop_is_not_two_sequential_runs():
    """One tick steps both arms; running one arm's 30 ticks then the other's is other physics."""
    _, d1, arms1, group = _two_arm_group("c")
    group.run(30)
    _, d2, arms2, _ = _two_arm_group("c")
    arms2[0].run(30)
    arms2[1].run(30)
    assert d2.time == pytest.approx(0.06) and d1.time == pytest.approx(0.03)
    assert np.abs(d1.qpos[:7] - d2.qpos[:7]).max() > 1e-6


def test_group_refuses_overlapping_arms_and_offsets_are_checked():
    m, d, arms, _ = _two_arm_group("c")
    with pytest.raises(ValueError, match="share a dof"):
        C.ControllerGroup([arms[0], C.Controller(m, d, "left_tcp", 7)])
    with pytest.raises(ValueError, match="actuator 7 must be a torque motor"):
        C.Controller(m, d, "right_tcp", 7, first_dof=0, first_actuator=7)     # right's motors, left's joints
    with pytest.raises(ValueError, match="first_dof"):
        C.Controller(m, d, "right_tcp", 7, first_dof=20, first_actuator=7)


def test_each_arm_observes_in_its_own_start_frame(env):
    obs, _ = env.reset(seed=3)
    for side in H.ARMS:
        np.testing.assert_allclose(obs[f"{side}_tcp_pose"], [0, 0, 0, 1, 0, 0, 0], atol=1e-6)
    p0 = {a.side: (a.p0.copy(), a.R0.copy()) for a in env.arms}
    act = np.zeros(14, np.float32)
    act[0] = 1.0                                        # the left arm moves along its own tcp x
    for _ in range(5):
        obs, *_ = env.step(act)
    s = env.expert_state()
    for side in H.ARMS:
        p, R = s[side]["tcp_pos"], s[side]["tcp_R"]
        T0 = se3.pose_to_matrix(p0[side][0], se3.mat_to_quat(p0[side][1]))
        T = se3.pose_to_matrix(p, se3.mat_to_quat(R))
        rel = se3.relative_transform(T0, T)
        np.testing.assert_allclose(obs[f"{side}_tcp_pose"][:3], rel[:3, 3], atol=1e-5)
        np.testing.assert_allclose(obs[f"{side}_object_pose"][:3], R.T @ (s["bar_pos"] - p), atol=1e-5)
        np.testing.assert_allclose(obs[f"{side}_object_pose"][3:6], R.T @ s["bar_R"][:, 1], atol=1e-5)
    assert obs["left_tcp_pose"][0] > 0.02                # ~5 steps at 1 cm, along its own x
    assert np.abs(obs["left_tcp_pose"][1:3]).max() < 0.01
    assert np.abs(obs["right_tcp_pose"][:3]).max() < 0.002   # the right arm held still
    # the two start frames differ (the arms stand apart), so the same world point reads differently
    assert np.abs(obs["left_object_pose"][:3] - obs["right_object_pose"][:3]).max() > 0.1


@pytest.mark.parametrize("k", range(9))
def test_the_nine_actions_map_to_the_two_grippers_as_documented(env, k):
    left, right = k // 3, k % 3                           # index = 3 * left + right; 0 open 1 stay 2 close
    a = H.action(np.zeros(6), np.zeros(6), k)
    assert a.shape == (14,) and a[12] == (-1.0, 0.0, 1.0)[left] and a[13] == (-1.0, 0.0, 1.0)[right]
    assert dqn.commands_to_index(a[12:]) == k
    env.reset(seed=0)
    env.set_gripper("right", True)                        # right starts closed, left open
    _, _, _, _, info = env.step(a)
    assert info["gripper_command"] == k
    assert env.left.closed == (left == 2)                 # open stays open unless "close"
    assert env.right.closed == (right != 0)               # closed stays closed unless "open"
    assert info["gripper_changed"] == (left == 2 or right == 0)


def test_bad_actions_give_clear_errors(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"handover action must have shape \(14,\)"):
        env.step(np.zeros(13))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.r_[np.zeros(13), np.nan])
    with pytest.raises(TypeError, match="real numbers"):
        env.step(np.array(["a"] * 14))
    with pytest.raises(ValueError, match=r"grasp_index must be in 0..8"):
        H.action(np.zeros(6), np.zeros(6), 9)
    with pytest.raises(ValueError, match=r"grasp_index must be an int"):
        H.action(np.zeros(6), np.zeros(6), 2.0)
    with pytest.raises(ValueError, match="twist_right must be 6 finite"):
        H.action(np.zeros(6), np.full(6, np.nan), 4)
    with pytest.raises(ValueError, match=r"grasp action index must be an integer in 0..8"):
        dqn.index_to_commands(-1, 2)


def test_expert_succeeds_and_never_lets_the_bar_fly(env):
    """The documented rate (README: 1.00 over 100 episodes at the default skill) on 4 seeds; and
    while the bar is in the air (bottom > 3 cm up), some gripper always pinches it."""
    expert = human.make_expert("handover", rng=np.random.default_rng(0))
    wins, airborne_unheld, handovers = 0, 0, 0
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        both = False
        for _ in range(env.max_steps):
            obs, _, terminated, truncated, info = env.step(expert.act(env, obs))
            s = env.expert_state()
            pinched = [s[k]["closed"] and s[k]["pads"] == 2 for k in H.ARMS]
            both |= all(pinched)
            if s["bar_pos"][2] - H.BAR_HALF[2] > 0.03 and not any(pinched):
                airborne_unheld += 1
            if terminated or truncated:
                break
        wins += info["success"]
        handovers += both
    assert wins >= 3 and handovers == 4 and airborne_unheld == 0


def test_train_handover_from_state_smoke(tmp_path):
    argv = ["--task", "handover", "--obs", "state", "--demos", "1", "--steps", "60", "--batch-size", "16",
            "--num-qs", "2", "--hidden", "16", "--learning-starts", "30", "--eval-trials", "1", "--no-gif",
            "--out", str(tmp_path / "run")]
    assert train.main(argv) == 0
    act, cfg = train.load_policy(str(tmp_path / "run"))
    assert cfg.task == "handover"
    env = E.make("handover")
    a = act(env.reset(seed=0)[0])
    assert a.shape == (14,) and set(a[12:].tolist()) <= {-1.0, 0.0, 1.0}   # the grasp critic's 9
    import json
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["grasp"]["n_grippers"] == 2 and config["grasp"]["discount"] == 0.97


def test_the_shipped_classifier_fires_at_the_release_not_before():
    """The shipped handover classifier must not call "success" while the left gripper still holds the
    bar in the basket (a side-only classifier did, in every episode, and no demo could be collected):
    along the expert's episodes its first reward comes on the step of the simulator's first success."""
    from minihil import reward
    env = reward.make_pixel_env("handover", reward="classifier", log=lambda *a: None)
    expert = human.make_expert("handover", rng=np.random.default_rng(0))
    for seed in (100, 101):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        for t in range(1, env.max_steps + 1):
            obs, r, terminated, truncated, info = env.step(np.clip(expert.act(env, obs), -1, 1))
            if r > 0 or info["success"] or terminated or truncated:
                break
        assert (r, info["success"]) == (1.0, True), \
            f"seed {seed}: at step {t} classifier reward {r}, simulator success {info['success']}"
