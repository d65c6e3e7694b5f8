"""The learner (HIL-SERL Section 3, Fig. 2): owns the demo and RL buffers and the agent.

It takes TransitionBatch messages from the actor, routes each transition to its buffers
(``minihil.hil.route_batch``: interventions to both, the policy's own steps to RL only), runs
RLPD updates on batches drawn half from each buffer, and emits ParamSnapshot messages
(``minihil.actor.pack_params``) that the actor loads. It never touches the env.
"""
import math

import numpy as np

from minihil.actor import message_batch, pack_params, unpack_obs
from minihil.hil import route_batch
from minihil.rlpd import NonFiniteLossError


class Learner:
    """Buffers + agent; the only way in is ``ingest`` and the only way out is ``snapshot``.

    Args:
        agent: ``RLPDAgent`` (``.update(batch) -> dict``, ``.actor_params()``, state dicts).
        demo_buffer, rl_buffer: ``ReplayBuffer`` objects; the demo buffer holds the demos.
        featurize: obs dict of (B, ...) arrays -> what ``agent.update`` takes as obs: (B, D)
            float32 features (state), or the dict itself (pixels: the agent's encoder reads it).
        sample: ``(demo, rl, batch_size, rng) -> batch`` (``buffers.sample_symmetric``).
        rng: ``np.random.Generator`` for batch sampling.
        batch_size: rows per ``agent.update`` call (half from each buffer); default
            ``agent.rows_per_update`` (critic_actor_ratio minibatches of the configured size).
    """

    def __init__(self, agent, demo_buffer, rl_buffer, featurize, sample, rng, batch_size=None):
        self.agent = agent
        self.buffers = {"demo": demo_buffer, "rl": rl_buffer}
        self.featurize, self.sample = featurize, sample
        self.rng = rng
        self.batch_size = agent.rows_per_update if batch_size is None else int(batch_size)
        self.updates = 0
        self.version = 0
        self.received = 0  # online transitions ingested (interventions included)

    def ingest(self, message: dict) -> dict:
        """Route a TransitionBatch into the buffers; returns ``{buffer name: added}``."""
        added = route_batch(message_batch(message), self.buffers)
        self.received += len(message["action"])
        return added

    def _batch(self) -> dict:
        demo, rl = self.buffers["demo"], self.buffers["rl"]
        if len(demo) == 0:  # no demos and no interventions yet: plain off-policy RL (SAC)
            raw = rl.sample(self.batch_size, self.rng)
        else:
            raw = self.sample(demo, rl, self.batch_size, self.rng)
        return {"obs": self.featurize(raw["obs"]), "action": raw["action"],
                "reward": raw["reward"], "next_obs": self.featurize(raw["next_obs"]),
                "mask": raw["mask"], **{k: raw[k] for k in self.buffers["rl"].extras}}  # a gripper's columns

    def update(self, n: int) -> dict:
        """Run ``n`` agent updates; the mean of each returned statistic.

        Raises:
            rlpd.NonFiniteLossError (a FloatingPointError): update ``self.updates + 1`` gave a
                non-finite loss or gradient. The failing step changed nothing, but earlier steps
                (earlier critic steps of the same ``agent.update``, earlier updates of this call)
                stay applied: continue from the last checkpoint, not from this state.
        """
        totals = {}
        for _ in range(n):
            stats = self.agent.update(self._batch())
            bad = {k: v for k, v in stats.items() if not math.isfinite(float(v))}
            if bad:
                raise NonFiniteLossError(f"update {self.updates + 1} returned non-finite statistics {bad}")
            self.updates += 1
            for k, v in stats.items():
                totals[k] = totals.get(k, 0.0) + float(v)
        return {k: v / n for k, v in totals.items()} if n else {}

    def snapshot(self) -> dict:
        """A ParamSnapshot of the current policy, with a new version number."""
        self.version += 1
        return pack_params(self.version, self.agent.actor_params())

    def state_dict(self) -> dict:
        """Agent state and counters (the buffers save themselves, being large)."""
        return {**{f"agent/{k}": v for k, v in self.agent.state_dict().items()},
                "updates": np.array(self.updates), "version": np.array(self.version),
                "received": np.array(self.received)}

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(unpack_obs("agent", state))
        self.updates = int(state["updates"])
        self.version = int(state["version"])
        self.received = int(state["received"])
