"""Humans in the loop (HIL-SERL Section 3.4): who may take over, when, and where the data goes.

During an autonomous rollout a human may take over at any step for up to ``N`` steps, several
times per episode. The executed human action ``a_itv`` replaces the policy's ``a_RL`` and is what
gets stored. Intervention transitions go to BOTH the demo and the RL buffer; the policy's own
transitions (before and after a takeover) go to the RL buffer only.

A human is anything with the three methods of ``Human``: the scripted one below (an expert from
``minihil.human`` plus a schedule), ``NoHuman``, or a person at a device: ``minihil.teleop``'s
``KeyboardHuman`` (the MuJoCo viewer; Enter takes over and gives back, and while the person has
control their keys' action is returned, ``None`` otherwise) and ``SpaceMouseHuman``.
"""
import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Human(Protocol):
    """The interface between the loop and a person (or a script standing in for one)."""

    def reset(self, rng: np.random.Generator) -> None:
        """Called at the start of every training episode, with the human's random stream."""

    def intervene(self, env, obs: dict, policy_action: np.ndarray) -> np.ndarray | None:
        """The action to execute instead of ``policy_action`` (shape ``(A,)``), or ``None`` to
        let the policy keep control. Called once per step, before the env steps."""

    def end_episode(self, success: bool) -> None:
        """Called when an episode ends (a person sees whether it worked; a device may ignore it)."""


class NoHuman:
    """Nobody watching: the policy always keeps control (the paper's choice for ``flip``)."""

    def reset(self, rng):
        pass

    def intervene(self, env, obs, policy_action):
        return None

    def end_episode(self, success):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


@dataclass
class InterventionSchedule:
    """When and for how long the scripted human takes over (HIL-SERL Section 3.4).

    The paper's operator intervenes often early, less as the policy improves, with short specific
    corrections, and warns that long interventions which finish the task inflate Q. So: a takeover
    starts only where the policy is off course (it disagrees with the expert), with a probability
    that falls as the running success rate rises, lasts at most ``max_steps`` (shorter as the
    policy improves), and an episode gets at most ``max_per_episode`` intervened steps.
    """
    p_start: float = 0.1
    """chance per off-course step that a takeover starts, at a running success rate of 0"""
    max_steps: int = 10
    """N: the longest single takeover, in env steps (1 s at 10 Hz)"""
    max_per_episode: int = 20
    """cap on intervened steps per episode, so the human never solves the task for the policy"""
    off_course: float = 0.25
    """RMS distance between policy and expert actions (normalised units) that counts as off course"""
    window: int = 20
    """episodes in the running success rate the human watches (the paper's curves use 20)"""
    fade_steps: int = 0
    """steps watched over which the takeover chance falls linearly to 0 (0: it never fades; opt-in per task, settings.TASK_ITV)"""
    count: str = "all"
    """which successes the running rate counts: all (the human's help included) or own (only episodes without a takeover)"""

    def __post_init__(self):
        if self.count not in ("all", "own"):
            raise ValueError(f"InterventionSchedule: count must be 'all' or 'own', got {self.count!r}")
        if self.fade_steps < 0:
            raise ValueError(f"InterventionSchedule: fade_steps must be >= 0, got {self.fade_steps}")


def fade(steps_watched: int, schedule: InterventionSchedule) -> float:
    # HIL-SERL Section 3.4: the operators intervene less as training goes on.
    """Factor (1 .. 0) on the takeover chance after ``steps_watched`` training steps: 1 - steps /
    fade_steps, at least 0; always 1 when ``fade_steps`` is 0."""
    if schedule.fade_steps == 0:
        return 1.0
    return max(0.0, 1.0 - steps_watched / schedule.fade_steps)


def takeover_probability(success_rate: float, schedule: InterventionSchedule, steps_watched: int = 0) -> float:
    # HIL-SERL Section 3.4: intervene often early, less as the policy improves.
    """Chance that a takeover starts at an off-course step, given the running success rate (0..1)
    and (with ``fade_steps``) the training steps watched so far."""
    return schedule.p_start * (1.0 - success_rate) * fade(steps_watched, schedule)


def takeover_length(success_rate: float, schedule: InterventionSchedule) -> int:
    # HIL-SERL Section 3.2/3.4: long sparse interventions early, shorter ones as the policy improves.
    """Steps of one takeover (1..max_steps) given the running success rate (0..1)."""
    return max(1, math.ceil(schedule.max_steps * (1.0 - success_rate)))


def is_off_course(policy_action, expert_action, threshold: float) -> bool:
    """True when the RMS difference of two actions (shape ``(A,)``, normalised) exceeds threshold.

    The expert computes its action from privileged simulator state, so this is the scripted
    stand-in for a person seeing that the robot is going the wrong way.
    """
    diff = np.asarray(policy_action, np.float64) - np.asarray(expert_action, np.float64)
    return float(np.sqrt(np.mean(diff ** 2))) > threshold


class ScriptedHuman:
    """A scripted expert (``minihil.human.make_expert``) that takes over on a schedule.

    Args:
        expert: object with ``.reset()`` and ``.act(env, obs) -> action (A,)``.
        schedule: an ``InterventionSchedule``.
    """

    def __init__(self, expert, schedule: InterventionSchedule | None = None):
        self.expert = expert
        self.schedule = schedule or InterventionSchedule()
        self.outcomes = deque(maxlen=self.schedule.window)  # last episodes' successes
        self.rng = None
        self._left = 0  # steps left in the current takeover
        self._used = 0  # intervened steps so far this episode
        self.watched = 0  # training steps seen (every call of intervene), for the schedule's fade
        self.takeovers = []  # lengths granted to this episode's takeovers (for inspection)

    @property
    def success_rate(self) -> float:
        """Running success rate over the last ``window`` episodes (0 before any episode)."""
        return float(np.mean(self.outcomes)) if self.outcomes else 0.0

    def reset(self, rng):
        self.rng = rng
        self._left = 0
        self._used = 0
        self.takeovers = []
        self.expert.reset()

    def intervene(self, env, obs, policy_action):
        # The expert watches every step, so a stateful expert keeps its own clock.
        expert_action = np.asarray(self.expert.act(env, obs), dtype=np.float32)
        s = self.schedule
        self.watched += 1
        if self._left == 0 and self._used < s.max_per_episode:
            if (is_off_course(policy_action, expert_action, s.off_course)
                    and self.rng.random() < takeover_probability(self.success_rate, s, self.watched - 1)):
                self._left = min(takeover_length(self.success_rate, s), s.max_per_episode - self._used)
                self.takeovers.append(self._left)
        if self._left == 0:
            return None
        self._left -= 1
        self._used += 1
        return expert_action

    def end_episode(self, success):
        # count "own": a person judges the robot, so an episode it helped in is not a success
        self.outcomes.append(bool(success) and (self.schedule.count == "all" or self._used == 0))
        self._left = 0

    def state_dict(self) -> dict:
        """The human's memory, as arrays (for checkpoints)."""
        return {"outcomes": np.array(self.outcomes, dtype=bool), "watched": np.array(self.watched, np.int64)}

    def load_state_dict(self, state: dict) -> None:
        self.outcomes.clear()
        self.outcomes.extend(bool(x) for x in state["outcomes"])
        self.watched = int(state["watched"]) if "watched" in state else 0  # (older checkpoints: 0)


# ----------------------------------------------------------------------------------------------
# Routing (HIL-SERL Section 3.4)

def route_transition(transition, intervened: bool) -> tuple:
    # HIL-SERL Section 3.4: intervention data go to the demo AND the RL buffer,
    # the policy's own transitions to the RL buffer only.
    """The names of the buffers one transition goes to: ``("demo", "rl")`` or ``("rl",)``.

    ``transition`` is not inspected: only who acted decides the route. It is an argument so that
    the call reads as the rule does.
    """
    # BEGIN ASSIGNMENT intervention-routing
    return ("demo", "rl") if intervened else ("rl",)
    # END ASSIGNMENT intervention-routing


def route_batch(batch: dict, buffers: dict) -> dict:
    """Add every transition of ``batch`` to the buffers ``route_transition`` names.

    Args:
        batch: ``obs`` (dict of (T, ...)), ``action`` (T, A), ``reward`` (T,), ``next_obs``,
            ``mask`` (T,), ``done`` (T,), ``intervened`` (T,) bool.
        buffers: ``{"demo": ReplayBuffer, "rl": ReplayBuffer}``.
    Returns:
        ``{name: number of transitions added}``.
    """
    intervened = np.asarray(batch["intervened"], dtype=bool)  # (T,)
    routes = [route_transition(None, bool(flag)) for flag in intervened]
    added = {}
    for name, buffer in buffers.items():
        idx = np.array([i for i, route in enumerate(routes) if name in route], dtype=np.int64)
        added[name] = len(idx)
        if len(idx) == 0:
            continue
        buffer.add_batch(
            obs={k: v[idx] for k, v in batch["obs"].items()},
            action=batch["action"][idx], reward=batch["reward"][idx],
            next_obs={k: v[idx] for k, v in batch["next_obs"].items()},
            mask=batch["mask"][idx], done=batch["done"][idx],
            **{k: batch[k][idx] for k in buffer.extras})  # a gripper's integer columns
    return added
