"""The scripted human's opt-in schedule (hil.InterventionSchedule fade_steps / count), the per-task
defaults of settings.TASK_ITV, and handover's twist scale."""
import numpy as np
import pytest

from minihil import settings
from minihil.hil import InterventionSchedule, ScriptedHuman, fade, takeover_probability


class AlwaysOffExpert:
    """Its action is always far from the policy's (so every step is off course)."""

    def reset(self):
        pass

    def act(self, env, obs):
        return np.ones(2, np.float32)


def watch(human, steps):
    """``steps`` calls of intervene with a policy action of zeros: how many were taken over."""
    return sum(human.intervene(None, {}, np.zeros(2, np.float32)) is not None for _ in range(steps))


def test_fade_falls_linearly_to_zero_and_is_off_by_default():
    s = InterventionSchedule(p_start=0.2, fade_steps=100)
    assert fade(0, s) == 1.0 and fade(50, s) == pytest.approx(0.5) and fade(100, s) == 0.0 and fade(10**6, s) == 0.0
    assert takeover_probability(0.5, s, 50) == pytest.approx(0.2 * 0.5 * 0.5)
    off = InterventionSchedule(p_start=0.2)
    assert fade(10**9, off) == 1.0 and takeover_probability(0.0, off, 10**9) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="count"):
        InterventionSchedule(count="mine")


def test_a_faded_human_stops_taking_over_and_remembers_across_a_checkpoint():
    s = InterventionSchedule(p_start=1.0, max_steps=1, max_per_episode=10**6, fade_steps=50)
    human = ScriptedHuman(AlwaysOffExpert(), s)
    human.reset(np.random.default_rng(0))
    early = watch(human, 10)
    watch(human, 40)
    assert early >= 8 and watch(human, 100) == 0        # chance 1 - t/50, then 0
    other = ScriptedHuman(AlwaysOffExpert(), s)
    other.load_state_dict(human.state_dict())
    other.reset(np.random.default_rng(1))
    assert other.watched == 150 and watch(other, 20) == 0
    legacy = ScriptedHuman(AlwaysOffExpert(), s)
    legacy.load_state_dict({"outcomes": np.array([True])})   # a checkpoint from before fade_steps
    assert legacy.watched == 0


def test_count_own_ignores_successes_the_human_helped_with():
    for count, expected in (("all", 1.0), ("own", 0.5)):
        human = ScriptedHuman(AlwaysOffExpert(), InterventionSchedule(p_start=1.0, max_steps=3, count=count))
        human.reset(np.random.default_rng(0))
        assert watch(human, 5) > 0                           # helped, then succeeded
        human.end_episode(True)
        human.reset(np.random.default_rng(0))
        human.end_episode(True)                              # succeeded alone
        assert human.success_rate == expected


def test_handover_gets_its_schedule_by_default_and_flags_override_it():
    cfg = settings.resolve(settings.TrainConfig(task="handover", obs="state"))
    assert (cfg.itv_max_steps, cfg.itv_max_per_episode, cfg.itv_fade_steps, cfg.itv_count) == (20, 80, 35_000, "own")
    other = settings.resolve(settings.TrainConfig(task="insert", obs="state"))
    assert (other.itv_max_steps, other.itv_max_per_episode, other.itv_fade_steps, other.itv_count) == (10, 20, 0, "all")
    given, _ = settings.parse_args(["--task", "handover", "--obs", "state", "--itv-max-steps", "7", "--itv-count", "all"])
    given = settings.resolve(given)
    assert given.itv_max_steps == 7 and given.itv_count == "all" and given.itv_max_per_episode == 80
    with pytest.raises(ValueError, match="itv-count"):
        settings.resolve(settings.TrainConfig(task="handover", obs="state", itv_count="mine"))


def test_handover_twists_move_twice_as_far_as_inserts():
    from minihil import env as E
    from minihil import handover as H
    env = E.make("handover", obs="state")
    env.reset(seed=0)
    p0 = env.right._tcp_pos.copy()
    a = np.zeros(14, np.float32)
    a[6 + 1] = 1.0                          # right arm: v_y = 1 in its tcp frame
    for _ in range(5):
        env.step(a)
    moved = np.linalg.norm(env.right._tcp_pos - p0)
    env.close()
    # 5 steps at 0.2 m/s: 10 cm of reference motion; the tcp followed 6.7 cm of it (measured;
    # 4.4 cm with insert's 0.1 m/s and the controller's default 1 cm reference limit)
    assert H.V_MAX == pytest.approx(0.2) and 0.06 < moved < 0.1
