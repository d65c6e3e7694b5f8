"""Observations -> feature vectors: the step in front of the actor, the critics and the grasp critic.

HIL-SERL (Section 3.3) puts one encoder in front of every network: a frozen pretrained backbone
with a learned spatial embedding per camera, plus a small proprio encoder, trained through the
critic loss and shared by the actor and the critics. Keeping that step a separate object means
RLPD (``minihil/rlpd.py``) and the grasp critic (``minihil/dqn.py``) only ever see a (B, D) feature
array, and the vision encoder can replace the state encoder without touching them.

With state observations there is nothing to learn: the features are the float vector entries of
the observation dict, concatenated in a fixed order -- sorted by key name -- so that the same
observation always gives the same vector, whatever order the dict was built in.

An encoder object offers:
    ``dim``                 the feature size D;
    ``__call__(obs)``       obs dict of (B, ...) arrays -> nn.Tensor (B, D);
    ``parameters()``        the trainable parameters (none for the state encoder), which the
                            RLPD agent trains with the critic loss;
    ``state_dict()`` / ``load_state_dict(d)``.
"""
import numpy as np

from minihil import nn


# Fixed per-entry multipliers applied by ``flatten_obs`` so that every state feature is of order
# one where it matters. insert's ``target_pose`` position is in metres, but the task needs ~1 mm
# precision (1 mm clearance): unscaled, a 1 mm slot offset is 0.001 in the input, beside wrist
# forces of several newtons, and the first LayerNorm leaves it invisible to actor and critics.
# Measured (seed 0 and 1, 6000 transitions, --num-qs 2 --utd 0.5): eval success 0.00 -> 1.00.
STATE_SCALES = {
    "target_pose": (100.0, 100.0, 100.0, 1.0, 10.0, 10.0, 10.0),  # m -> cm; quaternion x, y, z x10
    "part_pose": (100.0, 100.0, 100.0, 1.0, 10.0, 10.0, 10.0),    # pick_insert's part, likewise
    "left_object_pose": (100.0,) * 3 + (1.0,) * 6,   # handover's bar per arm: cm, then two axes
    "right_object_pose": (100.0,) * 3 + (1.0,) * 6,
    "left_basket_pos": (10.0,) * 3,                  # m -> dm
}


def state_keys(observation_space):
    """The observation entries used as state features: every float vector, sorted by name.

    Args:
        observation_space: {key: Box}. Images (uint8, 3 axes) are left out.
    Returns: list of keys, e.g. ['q', 'tcp_pose', 'tcp_vel'].
    """
    keys = sorted(k for k, box in observation_space.items()
                  if np.dtype(box.dtype).kind == "f" and len(box.shape) == 1)
    if not keys:
        raise ValueError(f"state_keys: no float vector entries in the observation space {sorted(observation_space)}")
    return keys


def obs_dim(observation_space, keys):
    """D, the length of ``flatten_obs(obs, keys)``: the sum of the entries' sizes."""
    missing = [k for k in keys if k not in observation_space]
    if missing:
        raise ValueError(f"obs_dim: keys {missing} are not in the observation space {sorted(observation_space)}")
    return int(sum(int(np.prod(observation_space[k].shape)) for k in keys))


def flatten_obs(obs, keys):
    """Concatenate the entries ``keys`` of one observation or of a batch, each multiplied by its
    ``STATE_SCALES`` factors (1 for entries not listed).

    Args:
        obs: dict with 1-D arrays (one observation) or 2-D arrays (B, n_k) (a batch).
        keys: the entries to use, in this order (see ``state_keys``).
    Returns: (D,) or (B, D) float32.
    """
    if not isinstance(obs, dict):
        raise ValueError(f"flatten_obs: obs must be a dict of arrays, got {type(obs).__name__}")
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"flatten_obs: obs lacks the keys {missing}; it has {sorted(obs)}")
    parts = [np.asarray(obs[k], dtype=np.float32) * np.asarray(STATE_SCALES.get(k, 1.0), np.float32)
             for k in keys]
    ndims = {p.ndim for p in parts}
    if ndims not in ({1}, {2}):
        raise ValueError(f"flatten_obs: entries must all be 1-D (one observation) or all 2-D (a batch), "
                         f"got shapes {[p.shape for p in parts]} for keys {list(keys)}")
    return np.concatenate(parts, axis=-1)  # (D,) or (B, D)


def flatten_batch(batch, keys):
    """A copy of a replay batch whose ``obs`` and ``next_obs`` are (B, D) float32 features.

    Every other field (action, reward, mask, done, from_demo, ...) is passed through unchanged.
    """
    out = dict(batch)
    out["obs"] = flatten_obs(batch["obs"], keys)
    out["next_obs"] = flatten_obs(batch["next_obs"], keys)
    return out


class StateEncoder(nn.Module):
    """The encoder for state observations: concatenation, no parameters.

    ``StateEncoder(keys, observation_space)``; ``enc(obs_dict) -> nn.Tensor (B, D)``.
    """

    def __init__(self, keys, observation_space):
        self.keys = list(keys)
        self.dim = obs_dim(observation_space, self.keys)

    def forward(self, obs):
        x = flatten_obs(obs, self.keys)
        return nn.Tensor(x[None] if x.ndim == 1 else x)  # (B, D)
