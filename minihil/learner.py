"""The learner (HIL-SERL Section 3, Fig. 2): owns the demo and RL buffers and the agent.

It takes TransitionBatch messages from the actor, routes each transition to its buffers
(``minihil.hil.route_batch``: interventions to both, the policy's own steps to RL only), runs
RLPD updates on batches drawn half from each buffer, and emits ParamSnapshot messages
(``minihil.actor.pack_params``) that the actor loads. It never touches the env.
"""
import os
import sys

if __name__ == "__main__":  # python -m minihil.learner: one BLAS thread, as python -m minihil.train sets
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import math  # noqa: E402

import numpy as np  # noqa: E402

from minihil.actor import message_batch, pack_params, unpack_obs
from minihil.hil import route_batch
from minihil.rlpd import NonFiniteLossError

EPISODE_KEYS = ("episode/success", "episode/length", "episode/intervened_steps")  # (E,) each
def check_episodes(message: dict, max_steps) -> None:
    """ValueError unless the ``episode/*`` entries (one row per episode the batch ends) are ones
    the batch can have: as many as its done rows, a length in 1..``max_steps`` (the env's time
    limit; None: unbounded) and at least the batch's T (the batch holds that episode's last T
    steps), intervened steps in 0..length, success 0 or 1."""
    length = np.asarray(message["episode/length"])
    itv = np.asarray(message["episode/intervened_steps"])
    success = np.asarray(message["episode/success"])
    done = int(np.count_nonzero(message["done"]))
    if len(length) != done:
        raise ValueError(f"the batch ends {len(length)} episode(s) (episode/*) but has {done} done row(s)")
    top = np.iinfo(np.int64).max if max_steps is None else int(max_steps)
    T = len(message["action"])
    low = max(1, min(T, top))
    bad = ~((length >= low) & (length <= top))
    if bad.any():
        raise ValueError(f"episode/length {length[bad][0]} outside {low}..{top} (the batch's "
                         f"{T} steps .. the env's time limit)")
    bad = ~((itv >= 0) & (itv <= length))
    if bad.any():
        raise ValueError(f"episode/intervened_steps {itv[bad][0]} outside 0..length ({length[bad][0]})")
    bad = ~((success == 0) | (success == 1))
    if bad.any():
        raise ValueError(f"episode/success {success[bad][0]} must be 0 or 1")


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
        max_episode_steps: the env's time limit (``check`` refuses longer episodes); None: none.
    """

    def __init__(self, agent, demo_buffer, rl_buffer, featurize, sample, rng, batch_size=None,
                 max_episode_steps=None):
        self.agent = agent
        self.max_episode_steps = max_episode_steps
        self.buffers = {"demo": demo_buffer, "rl": rl_buffer}
        self.featurize, self.sample = featurize, sample
        self.rng = rng
        self.batch_size = agent.rows_per_update if batch_size is None else int(batch_size)
        self.updates = 0
        self.version = 0
        self.received = 0  # online transitions ingested (interventions included)

    def check(self, message: dict) -> None:
        """ValueError (saying what is wrong) unless ``ingest`` and the loops that log a message's
        episodes can take this TransitionBatch: the ``episode/*`` entries, one row per finished
        episode, and transitions the RL buffer (which gets every one) accepts. Reads only the
        buffers' layout, so a server thread may call it for a batch from another process before
        it counts it: a bad batch is then its sender's fault, not the learner's crash. The buffers'
        own checks hold the values (``ReplayBuffer.check_batch``: actions in [-1, 1], rewards,
        masks, a gripper task's ``grasp_action`` against its action, ``wiring.grasp_rule``);
        ``check_episodes`` the episodes' statistics."""
        shapes = {k: np.shape(message.get(k)) for k in EPISODE_KEYS}
        if any(k not in message for k in EPISODE_KEYS) or len({s for s in shapes.values()}) != 1 or any(
                len(s) != 1 or message[k].dtype.kind not in "biu" for k, s in shapes.items()):
            raise ValueError(f"a TransitionBatch needs {list(EPISODE_KEYS)} as (E,) bool/int arrays of one "
                             f"length E, got shapes {shapes}")
        if np.asarray(message.get("intervened")).dtype.kind != "b":
            raise ValueError(f"'intervened' must be a bool array, got {np.asarray(message.get('intervened')).dtype}")
        batch, rl = message_batch(message), self.buffers["rl"]
        missing = [k for k in rl.extras if k not in batch]
        if missing:
            raise ValueError(f"a TransitionBatch of this task needs the columns {missing}")
        rl.check_batch(batch["obs"], batch["action"], batch["reward"], batch["next_obs"], batch["mask"],
                       batch["done"], **{k: batch[k] for k in rl.extras})
        check_episodes(message, self.max_episode_steps)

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


class BackgroundLearner:
    """A ``Learner`` whose updates run in a thread beside the actor: for a person in the loop.

    With the scripted human the loop alternates (collect, then update), so the robot stands still
    while the learner computes; a person watching the viewer needs the robot to move in real
    time. Here ``update(n)`` only adds ``n`` to the updates owed and returns at once (with the
    statistics of the last updates done); the thread runs them one at a time, and after each one
    makes a ParamSnapshot, which ``snapshot()`` hands out (the newest; it never waits for an
    update). ``ingest`` adds to the buffers from the actor's thread (the buffers lock). A
    non-finite loss in the thread is raised by the next ``update`` call. ``state_dict`` waits for
    the update in progress (checkpoints). ``stop()`` runs the updates still owed and returns the
    plain ``Learner``. Threads interleave as the OS schedules them, so such a run is not
    repeatable from its seed (nor is a person).
    """

    def __init__(self, learner: Learner):
        import threading
        self.learner = learner
        self._lock = threading.Lock()           # held for each update and for state_dict
        self._wake = threading.Condition()
        self._owed, self._stop, self._error, self._stats = 0, False, None, {}
        self._snapshot = learner.snapshot()
        # The updates hold the GIL for long stretches of Python; the actor (and the viewer's key
        # callback) wait for it at every hand-over, up to the switch interval (5 ms by default),
        # many times per env step. A shorter interval bounds those waits.
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        self._thread = threading.Thread(target=self._run, name="minihil-learner", daemon=True)
        self._thread.start()

    def __getattr__(self, name):                # agent, buffers, updates, version, received, ...
        return getattr(self.learner, name)

    def ingest(self, message: dict) -> dict:
        return self.learner.ingest(message)

    def update(self, n: int) -> dict:
        if self._error is not None:
            raise self._error
        with self._wake:
            self._owed += int(n)
            self._wake.notify()
        return self._stats

    def snapshot(self) -> dict:
        return self._snapshot

    def state_dict(self) -> dict:
        with self._lock:
            return self.learner.state_dict()

    def _run(self):
        while True:
            with self._wake:
                while self._owed == 0 and not self._stop:
                    self._wake.wait()
                if self._owed == 0:
                    return
                self._owed -= 1
            try:
                with self._lock:
                    self._stats = self.learner.update(1)
                    self._snapshot = self.learner.snapshot()
            except FloatingPointError as err:
                self._error = err
                return

    def stop(self) -> Learner:
        """Run the updates still owed, end the thread, and return the plain learner."""
        with self._wake:
            self._stop = True
            self._wake.notify()
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self.learner


if __name__ == "__main__":  # python -m minihil.learner: the learner role, in minihil.roles
    from minihil.roles import learner_main
    sys.exit(learner_main())
