"""The gripper and the pick_insert task (HIL-SERL "USB Connector Grasp-Insertion")."""
import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import numpy as np
import pytest

from minihil import human
from minihil import pick_insert as P


@pytest.fixture(scope="module")
def env():
    return E.make("pick_insert")


def _grasp(env, seed):
    """Run the (skilled) expert until the part is pinched and its bottom 4 cm above the table."""
    obs, _ = env.reset(seed=seed)
    expert = human.make_expert("pick_insert", skill=1.0, rng=np.random.default_rng(0))
    for _ in range(60):
        obs, *_ = env.step(expert.act(env, obs))
        s = env.expert_state()
        if s["pads_touching"] == 2:
            for _ in range(10):   # lift straight up, gripper told to close
                obs, *_ = env.step(np.r_[0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0])
            if s["pads_touching"] == 2 and env.expert_state()["part_pos"][2] - P.PART_HALF[2] > 0.04:
                return obs
    raise AssertionError("the expert did not grasp and lift the part")


def test_spaces_defaults_and_bad_actions(env):
    assert env.max_steps == 120 and env.action_space.shape == (7,)
    obs, info = env.reset(seed=0)
    assert obs["gripper_pos"].shape == (1,) and obs["gripper_pos"][0] == pytest.approx(1.0)
    assert set(obs) == set(env.observation_space) >= {"part_pose", "target_pose", "tcp_force", "gripper_pos"}
    assert info["gripper_changed"] is False
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))          # the gripper entry is missing
    pixels = E.make("pick_insert", obs="pixels", image_size=32)
    o, _ = pixels.reset(seed=0)
    assert "part_pose" not in o and o["wrist"].shape == (32, 32, 3) and o["side"].shape == (32, 32, 3)
    pixels.close()


def test_start_is_randomised_within_the_papers_range(env):
    xy, yaw = [], []
    for seed in range(20):
        env.reset(seed=seed)
        s = env.expert_state()
        xy.append(s["part_pos"][:2] - np.array(P.PART_POS))
        yaw.append(P.part_yaw(s["part_R"]))
    xy, yaw = np.array(xy), np.array(yaw)
    assert np.all(np.abs(xy) <= P.PART_START_XY + 1e-3) and np.abs(xy).max() > 0.01
    assert np.all(np.abs(yaw) <= P.PART_START_YAW + 1e-3) and np.abs(yaw).max() > np.deg2rad(5)
    env.reset(seed=3)
    a = env.expert_state()["part_pos"]
    env.reset(seed=3)
    np.testing.assert_array_equal(a, env.expert_state()["part_pos"])


def test_gripper_changed_only_on_real_toggles(env):
    env.reset(seed=0)
    twist = np.zeros(6)
    flags = []
    for g in (1.0, 1.0, 0.0, 0.3, -1.0, -0.7, 0.0, 0.9):
        _, _, _, _, info = env.step(np.r_[twist, g])
        flags.append(info["gripper_changed"])
    #        close  close  stay   stay   open  open   stay   close
    assert flags == [True, False, False, False, True, False, False, True]


def test_a_grasped_part_holds_through_50_steps_of_arm_motion(env):
    _grasp(env, seed=4)
    s0 = env.expert_state()
    rel0, Rrel0 = s0["part_in_tcp"].copy(), s0["part_R_in_tcp"].copy()
    rng = np.random.default_rng(0)
    for t in range(50):   # told to close on the part while the arm moves around in the air
        twist = np.r_[0.6 * np.sin(0.3 * t + np.arange(3)), 0.3 * rng.uniform(-1, 1, 3)]
        twist[2] = -0.3 * np.sin(0.2 * t)       # up and back down (tcp z points down), never to the table
        env.step(np.r_[twist, 1.0])
        s = env.expert_state()
        assert s["pads_touching"] == 2, f"the part slipped out at step {t}"
    drift = np.linalg.norm(s["part_in_tcp"] - rel0)
    angle = np.degrees(np.arccos(np.clip((np.trace(Rrel0.T @ s["part_R_in_tcp"]) - 1) / 2, -1, 1)))
    assert drift < 0.002 and angle < 3.0, (drift, angle)
    # at rest it neither slips nor jitters: once the arm has stopped (1 s), 2 s more move the
    # part in the hand by under 20 micrometres (measured ~2; impratio 1 gave ~200)
    for _ in range(10):
        env.step(np.r_[np.zeros(6), 0.0])
    before = env.expert_state()["part_in_tcp"].copy()
    for _ in range(20):
        env.step(np.r_[np.zeros(6), 0.0])
    assert np.linalg.norm(env.expert_state()["part_in_tcp"] - before) < 2e-5


def test_success_needs_the_part_seated_and_the_gripper_open(env):
    env.reset(seed=0)
    a = env._part_qpos
    bottom = env.data.site_xpos[env._slot_bottom]
    env.data.qpos[a:a + 3] = bottom + np.array([0.0, 0.0, P.PART_HALF[2]])   # seated by hand
    env.data.qpos[a + 3:a + 7] = [1, 0, 0, 0]
    import mujoco
    mujoco.mj_forward(env.model, env.data)
    assert env._success()                 # open gripper, part seated
    env.set_gripper(True)                 # closed (even on air): not a success
    assert not env._success()


def test_poor_grasp_stops_short_and_is_recovered():
    """Gripped too low, the fingertips reach the slot block before the part is seated; the
    expert releases it (and regrasps if needed) and still succeeds."""
    env = E.make("pick_insert")
    expert = human.make_expert("pick_insert", skill=1.0, rng=np.random.default_rng(0))
    obs, _ = env.reset(seed=1)
    expert.reset()
    expert._depth = expert.BAD_DEPTH
    stopped_short, toggles = False, 0
    for _ in range(env.max_steps):
        obs, r, term, trunc, info = env.step(expert.act(env, obs))
        s = env.expert_state()
        toggles += info["gripper_changed"]
        if s["pads_touching"] == 2 and abs(s["part_in_slot"][0]) < 0.002 and s["part_in_slot"][2] < 0.012:
            stopped_short |= s["part_in_slot"][2] > 0.006
        if term or trunc:
            break
    assert stopped_short and info["success"] and toggles >= 2


def _press_off_axis(env, offset_y):
    """Grasp, hold the part's bottom 4 mm above the hole, turned to the slot's yaw and
    ``offset_y`` off its axis, then press straight down with no sideways command (what the
    stalled policy did). -> the part bottom's offsets from the slot bottom (3,) m: before
    pressing, and after."""
    _grasp(env, seed=4)
    for _ in range(40):
        s = env.expert_state()
        bottom = s["part_pos"] - s["part_R"][:, 2] * P.PART_HALF[2]
        goal = s["slot_bottom"] + np.array([0.0, offset_y, P.SLOT_DEPTH + 0.004])
        e = s["tcp_R"].T @ (goal - bottom)               # tcp frame, m
        rot = P.part_yaw(s["slot_R_in_tcp"]) - P.part_yaw(s["part_R_in_tcp"])   # part -> slot yaw, rad
        env.step(np.r_[np.clip(0.8 * e / 0.01, -0.5, 0.5), 0.0, 0.0, np.clip(0.8 * rot / 0.03, -0.5, 0.5), 1.0])
    before = env.expert_state()["part_in_slot"].copy()
    for _ in range(15):                                  # tcp z points down
        env.step(np.r_[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0])
    return before, env.expert_state()["part_in_slot"]


def test_the_chamfer_guides_an_off_axis_part_into_the_slot(env, monkeypatch):
    """2.5 mm off the axis (1 mm more than the clearance), as the seed-0 policy stalled: with the
    lead-in chamfer pressing down seats the part; with plain walls it stays on the wall's top."""
    before, after = _press_off_axis(env, 0.0025)
    assert abs(before[1] - 0.0025) < 5e-4 and before[2] > P.SLOT_DEPTH, before
    assert after[2] < 0.004 and abs(after[1]) < P.SLOT_CLEARANCE + 2e-4, after
    monkeypatch.setattr(P, "SLOT_CHAMFER", 0.0)
    plain = E.make("pick_insert")
    assert plain.model.ngeom < env.model.ngeom           # the chamfer bars are gone
    before, after = _press_off_axis(plain, 0.0025)
    assert abs(before[1] - 0.0025) < 5e-4 and after[2] > P.SLOT_DEPTH - 0.002, after
