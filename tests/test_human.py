"""The scripted experts: imperfect but competent, and able to take over mid-episode."""
import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import numpy as np
import pytest

from minihil import human

# Documented in minihil/human.py: success at the default skill over 50 episodes (seeds 0-49,
# expert rng default_rng(0)) measured 0.68 (flip) and 0.76 (insert). The ranges are the
# "succeeds often but not always" band.
SUCCESS_RANGE = {"flip": (0.55, 0.90), "insert": (0.60, 0.95), "pick_insert": (0.75, 1.0)}  # measured 1.00 (100 episodes): it recovers


@pytest.mark.parametrize("task", E.TASKS)
def test_default_expert_succeeds_often_but_not_always(task):
    rate, _ = human.evaluate(task, episodes=50)
    lo, hi = SUCCESS_RANGE[task]
    assert lo <= rate <= hi, f"{task} expert success {rate:.2f} outside [{lo}, {hi}]"


def test_skilled_insert_expert_is_faster_than_the_default():
    """The default expert is slower than it could be: room for RL on cycle time."""
    _, slow = human.evaluate("insert", episodes=8)
    _, fast = human.evaluate("insert", episodes=8, skill=1.0)
    assert fast < 0.6 * slow


def test_run_episode_returns_transitions():
    env = E.make("flip")
    episode = human.run_episode(env, human.make_expert("flip", rng=np.random.default_rng(1)), seed=3)
    for obs, action, reward, terminated, truncated, info in episode:
        assert set(obs) == set(env.observation_space)
        assert env.action_space.contains(action)
        assert reward in (0.0, 1.0) and "success" in info
    assert episode[-1][3] or episode[-1][4]
    assert not any(t or tr for _, _, _, t, tr, _ in episode[:-1])


def test_insert_expert_recovers_from_an_off_course_state():
    """A policy drove the peg 3 cm sideways and pressed it onto the slot block; the expert takes
    over from there and still inserts it (a steady expert, so that misjudging is not the test)."""
    env = E.make("insert")
    expert = human.make_expert("insert", skill=1.0, rng=np.random.default_rng(0))
    wins = 0
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        for _ in range(6):                                   # off course: sideways and down
            obs, *_ = env.step(np.array([0.0, 1.0, 0.6, 0.0, 0.0, 0.5]))
        assert np.linalg.norm(env.expert_state()["slot_bottom_in_tcp"][:2]) > 0.02
        for _ in range(90):
            obs, reward, terminated, truncated, info = env.step(expert.act(env, obs))
            if terminated or truncated:
                break
        wins += info["success"]
    assert wins >= 4


def test_flip_expert_takes_over_after_a_failed_toss():
    env = E.make("flip")
    expert = human.make_expert("flip", skill=1.0, rng=np.random.default_rng(0))
    obs, _ = env.reset(seed=2)
    for a in [(0, 0.4, -0.2), (0, -0.4, 0.2)] + [(0, 0, 0)] * 6:   # too weak: no flip
        obs, _, terminated, _, info = env.step(np.array(a))
    assert not terminated and not info["success"]
    for _ in range(40):
        obs, reward, terminated, truncated, info = env.step(expert.act(env, obs))
        if terminated:
            break
    assert info["success"]


def test_make_expert_rejects_bad_input():
    with pytest.raises(ValueError, match="flip, insert"):
        human.make_expert("stack")
    with pytest.raises(ValueError, match="skill"):
        human.make_expert("flip", skill=0.0)
    with pytest.raises(ValueError, match="Generator"):
        human.make_expert("flip", rng=np.random.RandomState(0))


def test_fold_half_turn_maps_a_yaw_error_into_a_half_turn():
    from minihil.human import fold_half_turn
    assert fold_half_turn(np.pi) == pytest.approx(0.0, abs=1e-12)           # turned 180 deg: the same
    assert fold_half_turn(np.pi / 2 + 0.1) == pytest.approx(-np.pi / 2 + 0.1)
    assert fold_half_turn(-0.3) == pytest.approx(-0.3)
    x = np.linspace(-10, 10, 101)
    assert np.all((fold_half_turn(x) >= -np.pi / 2) & (fold_half_turn(x) < np.pi / 2))
