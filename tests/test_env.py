"""The environment's contract (spaces, seeding, termination, bad input) and its physics."""
import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import mujoco
import numpy as np
import pytest

from minihil import se3


@pytest.fixture(scope="module", params=E.TASKS)
def env(request):
    e = E.make(request.param)
    yield e
    e.close()


def rollout(env, seed, n, action_seed=0):
    """Observations of n random steps after reset(seed)."""
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    seq = [obs]
    for _ in range(n):
        obs, *_ = env.step(0.3 * env.action_space.sample(rng))
        seq.append(obs)
    return seq


def assert_same(seq_a, seq_b):
    for a, b in zip(seq_a, seq_b):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# -- API contract ------------------------------------------------------------------------------
def test_unknown_task_lists_known_ones():
    with pytest.raises(ValueError, match="flip, insert"):
        E.make("stack")
    with pytest.raises(ValueError, match="obs"):
        E.make("flip", obs="depth")


def test_spaces_shapes_and_dtypes(env):
    obs, info = env.reset(seed=0)
    assert set(obs) == set(env.observation_space)
    for k, space in env.observation_space.items():
        assert obs[k].dtype == np.float32 and obs[k].shape == space.shape, k
        assert space.contains(obs[k]), k
    assert info == {"success": False} or (set(info) >= {"success"} and not info["success"])
    assert env.action_space.shape == {"flip": (3,), "insert": (6,), "pick_insert": (7,)}[env.task]
    assert env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert env.dt == pytest.approx(0.1)
    extra = "object_pose" if env.task == "flip" else "target_pose"
    assert extra in obs and "wrist" not in obs   # state mode: privileged pose, no images
    out = env.step(np.zeros(env.action_space.shape))
    assert len(out) == 5 and isinstance(out[1], float) and isinstance(out[2], bool)
    assert isinstance(out[3], bool) and isinstance(out[4]["success"], bool)


@pytest.mark.parametrize("task", E.TASKS)
def test_pixel_observations(task):
    env = E.make(task, obs="pixels", image_size=32)
    obs, _ = env.reset(seed=1)
    for cam in ("wrist", "side"):
        img = obs[cam]
        assert img.dtype == np.uint8 and img.shape == (32, 32, 3)
        assert img.std() > 5, f"{cam} image is blank"
        assert env.observation_space[cam].contains(img)
    assert "object_pose" not in obs and "target_pose" not in obs   # policies see pixels
    obs2, *_ = env.step(np.zeros(env.action_space.shape))
    assert obs2["wrist"] is not obs["wrist"]                        # fresh arrays every step
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    env.close()
    # one camera only
    env = E.make(task, obs="pixels", image_size=16, cameras=("wrist",))
    assert set(env.reset(seed=0)[0]) >= {"wrist"} and "side" not in env.observation_space
    env.close()
    with pytest.raises(ValueError, match="cameras.*wrist"):
        E.make(task, obs="pixels", cameras=("top",))
    if task == "insert":   # the paper's two wrist views
        env = E.make(task, obs="pixels", image_size=16, cameras=("wrist", "wrist2"))
        obs, _ = env.reset(seed=0)
        assert not np.array_equal(obs["wrist"], obs["wrist2"])
        env.close()


def test_state_mode_renders_nothing():
    env = E.make("insert")
    assert env._renderer is None


def test_ego_centric_pose_starts_at_identity(env):
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(obs["tcp_pose"], [0, 0, 0, 1, 0, 0, 0], atol=1e-6)


# -- seeding -----------------------------------------------------------------------------------
def test_same_seed_same_observations(env):
    assert_same(rollout(env, seed=7, n=5), rollout(env, seed=7, n=5))


def test_seed_changes_the_start_and_reset_continues_the_generator(env):
    key = {"flip": "object_pose", "insert": "target_pose", "pick_insert": "part_pose"}[env.task]
    a = env.reset(seed=1)[0][key]
    b = env.reset(seed=2)[0][key]
    assert not np.allclose(a, b)
    env.reset(seed=5)
    c1 = env.reset()[0][key]                 # continues the env's own generator
    env.reset(seed=5)
    c2 = env.reset()[0][key]
    np.testing.assert_array_equal(c1, c2)
    assert not np.allclose(c1, env.reset(seed=5)[0][key])


# -- termination, truncation -------------------------------------------------------------------
@pytest.mark.parametrize("task", E.TASKS)
def test_truncation_at_max_steps(task):
    env = E.make(task, max_steps=3)
    env.reset(seed=0)
    for t in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        assert reward == 0.0 and not terminated and not info["success"]
        assert truncated == (t == 2)


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="reset"):
        E.make("flip").step(np.zeros(3))


# -- bad input ---------------------------------------------------------------------------------
def test_bad_actions_raise_and_leave_the_state_alone(env):
    env.reset(seed=0)
    env.step(np.zeros(env.action_space.shape))
    qpos, t, time = env.data.qpos.copy(), env._t, env.data.time
    n = env.action_space.shape[0]
    for bad in (np.zeros(n + 1), np.zeros((1, n)), np.full(n, np.nan), np.r_[np.inf, np.zeros(n - 1)]):
        with pytest.raises(ValueError):
            env.step(bad)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    assert env._t == t and env.data.time == time
    env.step(np.zeros(n))                    # still usable


def test_out_of_range_actions_are_clipped(env):
    n = env.action_space.shape[0]
    a = rollout_const(env, 7.0 * np.ones(n))
    b = rollout_const(env, np.ones(n))
    assert_same(a, b)


def rollout_const(env, action, n=2):
    seq = [env.reset(seed=4)[0]]
    for _ in range(n):
        seq.append(env.step(action)[0])
    return seq


# -- physics of the tasks ----------------------------------------------------------------------
def test_insert_start_randomisation_matches_the_paper_table():
    env = E.make("insert")
    offsets, yaws = [], []
    for seed in range(30):
        env.reset(seed=seed)
        s = env.expert_state()
        offsets.append(s["tcp_pos"][:2] - np.array(E.SLOT_POS[:2]))
        R = s["slot_R_in_tcp"]
        yaws.append(np.arctan2(R[1, 0], R[0, 0]))
        assert s["tcp_pos"][2] - E.SLOT_POS[2] == pytest.approx(E.INSERT_START_HEIGHT, abs=2e-3)
    offsets, yaws = np.array(offsets), np.degrees(yaws)
    assert np.all(np.abs(offsets) <= 0.0205) and np.all(np.abs(yaws) <= 3.05)
    assert offsets.std(axis=0).min() > 0.008 and yaws.std() > 1.0     # really spread out


def test_insert_twist_moves_along_the_tcp_frame():
    env = E.make("insert")
    env.reset(seed=0)
    p0, R0 = env.tcp_pose_world()
    for _ in range(3):
        obs, *_ = env.step(np.array([1.0, 0, 0, 0, 0, 0]))   # +x of the tcp frame
    p1, _ = env.tcp_pose_world()
    moved = R0.T @ (p1 - p0)                                 # in the start tcp frame
    assert 0.015 < moved[0] < 0.035 and np.all(np.abs(moved[1:]) < 0.003)
    assert obs["tcp_pose"][0] == pytest.approx(moved[0], abs=1e-5)
    obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 1.0]))       # yaw about the peg axis
    assert obs["tcp_vel"][5] > 0.05                          # w_z in the current tcp frame
    # relative pose: position, then the quaternion w-x-y-z with w >= 0
    assert obs["tcp_pose"][3] > 0.99 and obs["tcp_pose"][6] > 0.0


def test_insert_contact_force_stays_bounded():
    """Pressing a misaligned peg into the top of the slot block: the reference limit keeps the
    force near kp * delta (10 N with the default gains), and nothing passes through."""
    env = E.make("insert")
    env.reset(seed=0)
    e = env.expert_state()["slot_bottom_in_tcp"]
    # move over the wall beside the opening (1.5 cm off along the peg's thin side), then press
    for _ in range(10):
        err = e[:2] + np.array([0.0, 0.015])
        a = np.r_[np.clip(err / 0.01, -1, 1), 0, 0, 0, 0]
        env.step(a)
        e = env.expert_state()["slot_bottom_in_tcp"]
    forces = []
    for _ in range(15):
        obs, *_ = env.step(np.array([0, 0, 1.0, 0, 0, 0]))   # full speed down (tcp z is down)
        forces.append(np.linalg.norm(obs["tcp_force"]))
    tip_above_top = env.tcp_pose_world()[0][2] - E.SLOT_POS[2]
    assert tip_above_top > -0.001                           # resting on the wall, not inside it
    assert 3.0 < forces[-1] < 20.0, forces                  # pushing, but bounded
    assert not env._success()


def test_flip_wrench_accelerates_the_pan_as_commanded():
    env = E.make("flip")
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.0, 0.3, 0.0]))     # F_z up in the tcp frame
    assert obs["tcp_vel"][2] > 0.1 and obs["tcp_pose"][2] > 0.005
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.3, 0.0, 0.0]))     # F_x forward
    assert obs["tcp_vel"][0] > 0.1 and obs["tcp_pose"][0] > 0.005


def test_flip_good_toss_succeeds_bad_toss_drops():
    env = E.make("flip")
    env.reset(seed=0)
    rewards = []
    for a in [(0, 0.7, -0.5), (0, -0.7, 0.5)] + [(0, 0, 0)] * 10:
        obs, r, terminated, truncated, info = env.step(np.array(a))
        rewards.append(r)
        if terminated:
            break
    assert info["success"] and terminated and not info["dropped"]
    assert rewards[-1] == 1.0 and sum(rewards) == 1.0          # reward only on the success step
    assert obs["object_pose"][8] < -0.9                        # object z axis points down
    env.reset(seed=0)
    for a in [(0, 1.0, -1.0), (0, -1.0, 1.0)] + [(0, 0, 0)] * 10:
        obs, r, terminated, truncated, info = env.step(np.array(a))
        if terminated:
            break
    assert terminated and info["dropped"] and not info["success"] and r == 0.0


def test_insert_seated_peg_is_success():
    env = E.make("insert")
    env.reset(seed=0)
    bottom = env.data.site_xpos[env._slot_bottom].copy()
    _, R = env.tcp_pose_world()
    R_down = np.diag([-1.0, 1.0, -1.0])
    for height, expected in ((0.001, True), (0.006, False)):
        env.data.qpos[:7] = env._solve_ik(bottom + [0, 0, height], R_down)
        mujoco.mj_forward(env.model, env.data)
        assert env._success() == expected, height


@pytest.mark.parametrize("task,limit", [("flip", 0.2), ("insert", 0.0)])
def test_random_actions_rarely_succeed(task, limit):
    env = E.make(task)
    rng = np.random.default_rng(0)
    wins = 0
    for ep in range(10):
        env.reset(seed=ep)
        for _ in range(100 if task == "flip" else 30):
            _, _, terminated, truncated, info = env.step(env.action_space.sample(rng))
            if terminated or truncated:
                break
        wins += info["success"]
    assert wins / 10 <= limit


def test_numpy_backend_matches_c():
    a = rollout(E.make("insert", backend="numpy"), seed=2, n=2)
    b = rollout(E.make("insert", backend="c"), seed=2, n=2)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x["tcp_pose"], y["tcp_pose"], atol=1e-6)


def test_relative_pose_uses_se3():
    env = E.make("insert")
    env.reset(seed=9)
    p0, R0 = env.tcp_pose_world()
    obs, *_ = env.step(np.array([0.5, -0.5, 0.3, 0, 0, 0.5]))
    p, R = env.tcp_pose_world()
    T = se3.relative_transform(se3.pose_to_matrix(p0, se3.mat_to_quat(R0)),
                               se3.pose_to_matrix(p, se3.mat_to_quat(R)))
    np.testing.assert_allclose(obs["tcp_pose"][:3], T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(se3.quat_to_mat(obs["tcp_pose"][3:]), T[:3, :3], atol=1e-5)


def test_two_envs_with_one_seed_agree_pixels_included():
    a = rollout(E.make("flip", obs="pixels", image_size=16), seed=11, n=3)
    b = rollout(E.make("flip", obs="pixels", image_size=16), seed=11, n=3)
    assert_same(a, b)


def test_fast_quaternion_matches_se3():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = se3.rotvec_to_mat(rng.uniform(-3, 3, 3))
        np.testing.assert_allclose(E._quat(R), se3.mat_to_quat(R), atol=1e-9)


def test_insert_reference_update_is_the_adjoint_motion():
    """One step's reference update equals exp([Ad_T V_b] dt) T_ref: exactly in rotation, to first
    order in position (the second-order term is below 0.2 mm per step at full speed)."""
    env = E.make("insert")
    env.reset(seed=6)
    p, R = env.tcp_pose_world()
    T = se3.pose_to_matrix(p, se3.mat_to_quat(R))
    T_ref = se3.pose_to_matrix(env._ref_pos, env._ref_quat)
    a = np.array([0.8, -0.5, 0.3, -0.2, 0.6, 0.9])
    V_b = np.r_[a[:3] * E.INSERT_V_MAX, a[3:] * E.INSERT_W_MAX]
    expected = se3.twist_exp(se3.adjoint(T) @ V_b, env.dt) @ T_ref
    env._apply_insert(a)
    np.testing.assert_allclose(env._ref_pos, expected[:3, 3], atol=2e-4)
    np.testing.assert_allclose(se3.quat_to_mat(env._ref_quat), expected[:3, :3], atol=1e-9)


@pytest.mark.parametrize("task", E.TASKS)
def test_arm_model_is_as_documented(task):
    m = E.build_model(task)
    assert m.opt.timestep == 0.001 and m.vis.quality.shadowsize == 0
    assert m.nu == (9 if task == "pick_insert" else 7)   # pick_insert: + two finger servos
    for i in range(7):
        assert m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE and m.actuator_gear[i, 0] == 1.0
        assert m.actuator_trnid[i, 0] == i and m.dof_damping[i] > 0 and m.dof_armature[i] > 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp") >= 0
    for cam in ("wrist", "side"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0
    has_ft = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force") >= 0
    assert has_ft == (task in ("insert", "pick_insert"))
    # the home posture is well conditioned: no small singular value of the tcp Jacobian
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp"))
    assert np.linalg.svd(np.vstack([jacp, jacr])[:, :7], compute_uv=False).min() > 0.1


def test_box_space():
    from minihil.spaces import Box

    box = Box((2, 3), np.float32, -1.0, np.array([1.0, 2.0, 3.0]))
    rng = np.random.default_rng(0)
    x = box.sample(rng)
    assert x.shape == (2, 3) and x.dtype == np.float32 and box.contains(x)
    np.testing.assert_array_equal(x, Box((2, 3), np.float32, -1.0, [1.0, 2.0, 3.0]).sample(np.random.default_rng(0)))
    assert not box.contains(np.full((2, 3), 2.5, np.float32))      # above high[0]
    assert not box.contains(np.zeros((3, 2), np.float32))           # wrong shape
    img = Box((4, 4, 3), np.uint8, 0, 255)
    assert img.contains(img.sample(rng)) and not img.contains(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="Generator"):
        box.sample(np.random.RandomState(0))
    with pytest.raises(ValueError, match="low"):
        Box((2,), np.float32, 1.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        Box((2,), np.float32, -np.inf, np.inf).sample(rng)


def test_observations_are_fresh_arrays(env):
    """step() reads the pose through views of MjData; what it returns must not alias them."""
    obs, _ = env.reset(seed=5)
    kept = {k: v.copy() for k, v in obs.items()}
    for _ in range(3):
        env.step(env.action_space.sample(np.random.default_rng(1)))
    for k in kept:
        np.testing.assert_array_equal(obs[k], kept[k], err_msg=k)


def test_flip_success_and_drop_checks_agree_with_a_fresh_computation():
    """step() computes the object's relative state once and shares it; recomputing must agree."""
    env = E.make("flip")
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(30):
        _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, size=3))
        assert info["success"] == env._success() and info["dropped"] == env._dropped()
        assert reward == float(info["success"])
        if terminated:
            env.reset()
