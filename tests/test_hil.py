"""Humans in the loop (HIL-SERL Section 3.4): the schedule, the routing, and the messages.

A tiny point-mass env stands in for the robot so that these tests say exactly which action was
executed at which step; the real env is exercised by tests/test_train.py.
"""
import numpy as np
import pytest

import minihil  # noqa: F401  (sets MUJOCO_GL before anything imports mujoco)
from minihil.actor import Actor, decode, encode, message_batch, pack_params, unpack_params
from minihil.buffers import ReplayBuffer, sample_symmetric
from minihil.hil import (InterventionSchedule, NoHuman, ScriptedHuman, is_off_course, route_batch,
                         route_transition, takeover_length, takeover_probability)
from minihil.learner import Learner
from minihil.spaces import Box


class PointEnv:
    """x in R^2 moves by 0.1 * action; success within 0.05 of the goal; 30-step time limit."""
    dt = 0.1

    def __init__(self):
        self.action_space = Box((2,), np.float32, -1.0, 1.0)
        self.observation_space = {"x": Box((2,), np.float32, -np.inf, np.inf),
                                  "goal": Box((2,), np.float32, -np.inf, np.inf)}
        self.executed = []  # every action passed to step

    def _obs(self):
        return {"x": self.x.copy(), "goal": self.goal.copy()}

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.x = rng.uniform(-1, 1, 2).astype(np.float32)
        self.goal = rng.uniform(-1, 1, 2).astype(np.float32)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, np.float32), -1, 1)
        self.executed.append(action.copy())
        self.x = self.x + 0.1 * action
        self.t += 1
        success = bool(np.linalg.norm(self.x - self.goal) < 0.05)
        return self._obs(), float(success), success, self.t >= 30 and not success, {"success": success}


class GoalExpert:
    """Privileged expert: heads straight for the goal."""

    def reset(self):
        pass

    def act(self, env, obs):
        return np.clip((env.goal - env.x) * 10.0, -1, 1).astype(np.float32)


class AwayPolicy:
    """A policy that always moves the wrong way (so the expert disagrees with it at every step)."""

    def act(self, features, rng, deterministic):
        x, goal = features[:, :2], features[:, 2:]
        return np.clip((x - goal) * 10.0, -1, 1).astype(np.float32)

    def load_actor_params(self, params):
        self.params = params


def featurize(obs):
    return np.concatenate([obs["x"], obs["goal"]], axis=-1).astype(np.float32)


def make_actor(human, policy=None):
    env = PointEnv()
    rngs = {name: np.random.default_rng(i) for i, name in enumerate(("env", "human", "policy"))}
    return Actor(env, human, policy or AwayPolicy(), featurize, ["goal", "x"], rngs)


def make_buffers(env, capacity=1000):
    return {name: ReplayBuffer(capacity, env.observation_space, 2) for name in ("demo", "rl")}


# ----------------------------------------------------------------------------------------------

def test_route_transition_follows_the_paper():
    assert route_transition({}, intervened=True) == ("demo", "rl")
    assert route_transition({}, intervened=False) == ("rl",)


def test_route_batch_sends_interventions_to_both_buffers_and_policy_steps_to_rl_only():
    env = PointEnv()
    buffers = make_buffers(env)
    T = 6
    rng = np.random.default_rng(0)
    x = rng.normal(size=(T + 1, 2)).astype(np.float32)
    goal = np.zeros((T + 1, 2), np.float32)
    batch = {"obs": {"x": x[:-1], "goal": goal[:-1]}, "next_obs": {"x": x[1:], "goal": goal[1:]},
             "action": np.arange(T * 2, dtype=np.float32).reshape(T, 2) / 100,
             "reward": np.zeros(T, np.float32), "mask": np.ones(T, np.float32),
             "done": np.zeros(T, bool), "intervened": np.array([0, 1, 1, 0, 0, 1], bool)}
    added = route_batch(batch, buffers)
    assert added == {"demo": 3, "rl": 6}
    demo, rl = buffers["demo"].transitions(), buffers["rl"].transitions()
    np.testing.assert_array_equal(demo["action"], batch["action"][[1, 2, 5]])
    np.testing.assert_array_equal(demo["obs"]["x"], x[[1, 2, 5]])
    np.testing.assert_array_equal(demo["next_obs"]["x"], x[[2, 3, 6]])
    np.testing.assert_array_equal(rl["action"], batch["action"])
    np.testing.assert_array_equal(rl["next_obs"]["x"], x[1:])


def test_schedule_intervenes_less_and_shorter_as_the_policy_improves():
    s = InterventionSchedule(p_start=0.2, max_steps=10)
    rates = [0.0, 0.25, 0.5, 0.75, 1.0]
    p = [takeover_probability(r, s) for r in rates]
    n = [takeover_length(r, s) for r in rates]
    assert p[0] == pytest.approx(0.2) and p[-1] == 0.0
    assert all(a > b for a, b in zip(p, p[1:]))
    assert n[0] == 10 and n[-1] == 1 and all(a >= b for a, b in zip(n, n[1:]))
    assert is_off_course([1, 1], [-1, -1], 0.5) and not is_off_course([0.1, 0], [0, 0], 0.5)


def test_scripted_human_executes_the_expert_action_and_the_message_stores_it():
    schedule = InterventionSchedule(p_start=1.0, max_steps=4, max_per_episode=7)
    actor = make_actor(ScriptedHuman(GoalExpert(), schedule))
    message = actor.collect(100)  # one whole episode (30 steps, never succeeds going away)
    itv = message["intervened"]
    executed = np.stack(actor.env.executed)
    # The executed action is what is stored, intervention or not.
    np.testing.assert_array_equal(message["action"], executed)
    # Always off course and p=1: takeovers follow each other until the per-episode cap.
    assert itv[:7].all() and not itv[7:].any()
    assert message["episode/intervened_steps"][0] == 7
    # During a takeover the expert acts (toward the goal): compare with the expert's own action.
    obs = message_batch(message)["obs"]
    expert = np.clip((obs["goal"] - obs["x"]) * 10.0, -1, 1)
    np.testing.assert_allclose(message["action"][itv], expert[itv], atol=1e-6)
    np.testing.assert_array_equal(message["mask"], 1.0)  # the time limit still bootstraps
    assert message["done"][-1] and not message["done"][:-1].any()


def test_takeovers_are_several_per_episode_and_at_most_n_steps_each():
    schedule = InterventionSchedule(p_start=0.3, max_steps=4, max_per_episode=30)
    human = ScriptedHuman(GoalExpert(), schedule)
    itv = make_actor(human).collect(100)["intervened"]
    assert len(human.takeovers) >= 2
    # (the last takeover may be cut short by the end of the episode)
    assert max(human.takeovers) <= 4 and itv.sum() <= sum(human.takeovers) <= 30
    edges = np.diff(np.r_[0, itv.astype(int), 0])
    assert (edges == 1).sum() >= 2  # separate takeovers, with the policy in control between them


def test_scripted_human_backs_off_once_the_policy_succeeds():
    human = ScriptedHuman(GoalExpert(), InterventionSchedule(p_start=1.0))
    for _ in range(20):
        human.end_episode(True)
    assert human.success_rate == 1.0
    actor = make_actor(human)
    message = actor.collect(100)
    assert not message["intervened"].any()
    state = human.state_dict()
    other = ScriptedHuman(GoalExpert())
    other.load_state_dict(state)
    assert other.success_rate == human.success_rate


def test_no_human_never_intervenes():
    message = make_actor(NoHuman()).collect(100)
    assert not message["intervened"].any() and message["episode/intervened_steps"][0] == 0


def test_learner_ingest_fills_the_demo_buffer_with_exactly_the_interventions():
    schedule = InterventionSchedule(p_start=0.5, max_steps=3, max_per_episode=12)
    actor = make_actor(ScriptedHuman(GoalExpert(), schedule))
    buffers = make_buffers(actor.env)
    learner = Learner(agent=None, demo_buffer=buffers["demo"], rl_buffer=buffers["rl"],
                      featurize=featurize, sample=sample_symmetric,
                      rng=np.random.default_rng(0), batch_size=8)
    total = intervened = 0
    for _ in range(10):
        message = decode(encode(actor.collect(7)))  # through the wire format, as between processes
        learner.ingest(message)
        total += len(message["action"])
        intervened += int(message["intervened"].sum())
    assert 0 < intervened < total
    assert len(buffers["rl"]) == total and len(buffers["demo"]) == intervened
    assert learner.received == total


def test_messages_round_trip_without_pickle():
    message = make_actor(NoHuman()).collect(5)
    back = decode(encode(message))
    assert sorted(back) == sorted(message)
    for k in message:
        np.testing.assert_array_equal(back[k], message[k])
        assert back[k].dtype == np.asarray(message[k]).dtype
    snapshot = pack_params(3, {"actor/W": np.ones((2, 2), np.float32)})
    version, params = unpack_params(decode(encode(snapshot)))
    assert version == 3 and list(params) == ["actor/W"]
    # An object array would need pickle: the wire format refuses it.
    with pytest.raises(ValueError):
        decode(encode({"bad": np.array([{"a": 1}], dtype=object)}))
