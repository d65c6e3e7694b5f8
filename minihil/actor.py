"""The actor (HIL-SERL Section 3, Fig. 2): runs the robot with a copy of the policy and a human.

The actor and the learner talk only through messages, plain dicts of NumPy arrays that
``encode``/``decode`` turn into ``.npz`` bytes (no pickle), so that a later issue can put them
in separate processes or machines without changing either side:

TransitionBatch (actor -> learner), T transitions and E finished episodes:
    ``obs/<key>``       (T, ...)  observation entries, dtype as in ``env.observation_space``
    ``next_obs/<key>``  (T, ...)  the observation after the step
    ``action``          (T, A)    float32, the EXECUTED action (the human's during a takeover)
    ``reward``          (T,)      float32, the training env's sparse reward (with pixels: the
                                  reward classifier's; ``episode/success`` stays the ground truth)
    ``mask``            (T,)      float32, 0 only on true termination (a time limit bootstraps)
    ``done``            (T,)      bool, the episode ended here (termination or time limit)
    ``intervened``      (T,)      bool, the human acted at this step
    ``grasp_action``    (T,)      int64, tasks with a gripper only: the executed gripper action
                                  as an index of ``minihil.dqn``'s discrete set (the human's
                                  during a takeover)
    ``gripper_changed`` (T,)      bool, tasks with a gripper only: that action changed the
                                  gripper's state (``info["gripper_changed"]``)
    ``episode/success`` (E,)      bool, ground truth at each finished episode's last step
    ``episode/length``  (E,)      int64, steps of each finished episode
    ``episode/intervened_steps`` (E,) int64
    ``policy_version``  ()        int64, the parameter snapshot the policy acted with

ParamSnapshot (learner -> actor):
    ``version``         ()        int64, increases with every snapshot the learner emits
    ``actor/<name>``    arrays    the policy's parameters (``agent.actor_params()``)
"""
import os
import sys

if __name__ == "__main__":  # python -m minihil.actor: one BLAS thread, as python -m minihil.train sets
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import io

import numpy as np

from minihil import dqn

# Training episodes (and demos) draw env seeds below this; evaluation uses EVAL_SEED_BASE + i,
# so a policy is never evaluated on a start state it was trained from.
EVAL_SEED_BASE = 2 ** 31


# ----------------------------------------------------------------------------------------------
# Messages

def pack_obs(prefix: str, obs: dict) -> dict:
    """``{"tcp_pose": x}`` -> ``{"<prefix>/tcp_pose": x}``."""
    return {f"{prefix}/{k}": v for k, v in obs.items()}


def unpack_obs(prefix: str, message: dict) -> dict:
    """The inverse of ``pack_obs``: the entries of ``message`` under ``<prefix>/``."""
    start = prefix + "/"
    return {k[len(start):]: v for k, v in message.items() if k.startswith(start)}


def encode(message: dict) -> bytes:
    """A message (dict of arrays) as ``.npz`` bytes, for a pipe or a socket."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in message.items()})
    return buf.getvalue()


def decode(data: bytes) -> dict:
    """The inverse of ``encode``; never unpickles (object arrays are refused)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def pack_params(version: int, params: dict) -> dict:
    """A ParamSnapshot from the policy's parameters (copied, so later updates do not leak in)."""
    return {"version": np.array(version, np.int64),
            **{f"actor/{k}": np.array(v, copy=True) for k, v in params.items()}}


def unpack_params(snapshot: dict) -> tuple:
    """``(version, params)`` from a ParamSnapshot."""
    if "version" not in snapshot:
        raise ValueError(f"a ParamSnapshot needs a 'version' entry, got keys {sorted(snapshot)[:5]}")
    return int(snapshot["version"]), unpack_obs("actor", snapshot)


def _stack(dicts: list) -> dict:
    return {k: np.stack([d[k] for d in dicts]) for k in dicts[0]}


# ----------------------------------------------------------------------------------------------
# The actor

class Actor:
    """Steps the env with the policy copy; the human may replace the action (Section 3.4).

    Args:
        env: a ``minihil.env`` environment.
        human: a ``minihil.hil.Human`` (``NoHuman()`` for none).
        policy: object with ``.act(featurize(batch), rng, deterministic) -> (1, A)`` and
            ``.load_actor_params(dict)``; its weights come only from learner snapshots (an
            ``rlpd.Policy``: the actor network alone, with its own ``PixelEncoder`` copy for
            pixels; no critics, no optimisers).
        featurize: a batch of observations ``{k: (B, ...)}`` -> what ``policy.act`` takes, the
            same function the learner uses: (B, D) float32 for state vectors, or the dict as it
            is for pixels (the policy's encoder reads the camera codes itself).
        keys: observation entries to send (those the learner's buffers store).
        rngs: dict of ``np.random.Generator`` with keys ``env`` (episode seeds), ``human``,
            ``policy`` (action sampling).
        random_steps: the first steps act uniformly at random (exploration before learning).
    """

    def __init__(self, env, human, policy, featurize, keys, rngs: dict, random_steps: int = 0):
        self.env, self.human, self.policy, self.featurize = env, human, policy, featurize
        self.keys = list(keys)
        self.rngs = rngs
        self.random_steps = random_steps
        self.version = -1  # no snapshot loaded yet
        self.steps = 0  # transitions produced, interventions included
        self.episodes = 0
        self._obs = None  # None: the next step starts a new episode
        self._length = 0
        self._intervened = 0
        self.n_grippers = int(getattr(env, "n_grippers", 0))  # tasks with a gripper record its action

    def load_params(self, snapshot: dict) -> None:
        """Load a learner ``ParamSnapshot`` into the policy copy."""
        version, params = unpack_params(snapshot)
        self.policy.load_actor_params(params)
        self.version = version

    def _start_episode(self):
        seed = int(self.rngs["env"].integers(0, EVAL_SEED_BASE))  # training seeds only
        self._obs, _ = self.env.reset(seed=seed)
        self.human.reset(self.rngs["human"])
        self._length = 0
        self._intervened = 0

    def policy_action(self, obs) -> np.ndarray:
        """The policy's action (A,) for one observation (uniform at random during warm-up)."""
        if self.steps < self.random_steps:
            return self.env.action_space.sample(self.rngs["policy"]).astype(np.float32)
        batch = {k: np.asarray(obs[k])[None] for k in self.keys}  # a batch of one: {k: (1, ...)}
        if hasattr(self.policy, "step"):
            self.policy.step = self.steps  # a grasp critic's epsilon schedule follows the actor's steps
        return np.asarray(self.policy.act(self.featurize(batch), self.rngs["policy"], False),
                          dtype=np.float32)[0]  # (A,)

    def collect(self, max_steps: int) -> dict:
        """Run up to ``max_steps`` steps, stopping early at an episode's end; a TransitionBatch.

        Messages never span two episodes, so between calls the actor is either mid-episode or at
        a clean boundary (where checkpoints are taken).
        """
        if max_steps < 1:
            raise ValueError(f"collect needs max_steps >= 1, got {max_steps}")
        obs_l, next_l, act_l, rew_l, mask_l, done_l, itv_l = [], [], [], [], [], [], []
        grasp_l, changed_l = [], []
        episodes = {"success": [], "length": [], "intervened_steps": []}
        for _ in range(max_steps):
            if self._obs is None:
                self._start_episode()
            obs = self._obs
            # ---------------- ALGO LOGIC: the human may take over (Section 3.4) ----------------
            a_rl = self.policy_action(obs)
            a_itv = self.human.intervene(self.env, obs, a_rl)
            intervened = a_itv is not None
            action = np.clip(np.asarray(a_itv if intervened else a_rl, dtype=np.float32),
                             self.env.action_space.low, self.env.action_space.high)  # executed
            # ---------------------------------------------------------------------------------
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            obs_l.append({k: obs[k] for k in self.keys})
            next_l.append({k: next_obs[k] for k in self.keys})
            act_l.append(action)
            rew_l.append(np.float32(reward))
            mask_l.append(np.float32(0.0 if terminated else 1.0))  # a time limit still bootstraps
            done_l.append(bool(terminated or truncated))
            itv_l.append(intervened)
            if self.n_grippers:  # what the gripper did, so the learner need not guess (dqn.py)
                grasp_l.append(dqn.commands_to_index(action[-self.n_grippers:]))
                changed_l.append(bool(info["gripper_changed"]))
            self.steps += 1
            self._length += 1
            self._intervened += int(intervened)
            self._obs = next_obs
            if terminated or truncated:
                success = bool(info.get("success", False))
                self.human.end_episode(success)
                episodes["success"].append(success)
                episodes["length"].append(self._length)
                episodes["intervened_steps"].append(self._intervened)
                self.episodes += 1
                self._obs = None
                break
        message = {**pack_obs("obs", _stack(obs_l)), **pack_obs("next_obs", _stack(next_l)),
                   "action": np.stack(act_l), "reward": np.array(rew_l, np.float32),
                   "mask": np.array(mask_l, np.float32), "done": np.array(done_l, bool),
                   "intervened": np.array(itv_l, bool),
                   "episode/success": np.array(episodes["success"], bool),
                   "episode/length": np.array(episodes["length"], np.int64),
                   "episode/intervened_steps": np.array(episodes["intervened_steps"], np.int64),
                   "policy_version": np.array(self.version, np.int64)}
        if self.n_grippers:
            message["grasp_action"] = np.array(grasp_l, np.int64)
            message["gripper_changed"] = np.array(changed_l, bool)
        return message

    @property
    def at_episode_boundary(self) -> bool:
        return self._obs is None

    def state_dict(self) -> dict:
        """Counters and the human's memory (rng states are saved by the caller)."""
        state = {"steps": np.array(self.steps), "episodes": np.array(self.episodes)}
        if hasattr(self.human, "state_dict"):
            state.update(pack_obs("human", self.human.state_dict()))
        return state

    def load_state_dict(self, state: dict) -> None:
        self.steps, self.episodes = int(state["steps"]), int(state["episodes"])
        self._obs = None
        if hasattr(self.human, "load_state_dict"):
            self.human.load_state_dict(unpack_obs("human", state))


def message_batch(message: dict) -> dict:
    """A TransitionBatch as the nested batch the buffers take: ``obs``/``next_obs`` dicts."""
    return {"obs": unpack_obs("obs", message), "next_obs": unpack_obs("next_obs", message),
            "action": message["action"], "reward": message["reward"], "mask": message["mask"],
            "done": message["done"], "intervened": message["intervened"],
            **{k: message[k] for k in dqn.GRASP_COLUMNS if k in message}}


def truncate_batch(message: dict, n: int) -> dict:
    """The first ``n`` transitions of a TransitionBatch (all of them if it holds no more). A batch
    ends at most one episode, at its last transition; cut before it, that episode has not ended
    in what is kept, so its ``episode/*`` entries are dropped."""
    T = len(message["action"])
    if n >= T:
        return message
    if n < 1:
        raise ValueError(f"truncate_batch needs n >= 1, got {n}")
    return {k: (v[:0] if k.startswith("episode/") else v if k == "policy_version" else v[:n])
            for k, v in message.items()}


def evaluate(env, act, seeds, record: int = 0) -> dict:
    """Run one episode per seed with ``act(obs) -> action`` and judge by ground truth.

    Args:
        env: environment (no human: evaluation measures the policy alone).
        act: deterministic policy, obs dict -> (A,).
        seeds: env seeds, disjoint from training seeds.
        record: render and return the frames of the first ``record`` episodes.
    Returns:
        ``{"success": (N,) bool, "length": (N,) int, "frames": [list of (H, W, 3) uint8]}``.
    """
    success, length, frames = [], [], []
    for i, seed in enumerate(seeds):
        obs, _ = env.reset(seed=int(seed))
        episode_frames = [env.render()] if i < record else None
        t, ok = 0, False
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs))
            t += 1
            if episode_frames is not None:
                episode_frames.append(env.render())
            if terminated or truncated:
                ok = bool(info.get("success", False))
                break
        success.append(ok)
        length.append(t)
        if episode_frames is not None:
            frames.append(episode_frames)
    return {"success": np.array(success, bool), "length": np.array(length, np.int64),
            "frames": frames}


if __name__ == "__main__":  # python -m minihil.actor: the actor role, in minihil.roles
    from minihil.roles import actor_main
    sys.exit(actor_main())
