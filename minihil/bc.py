"""Behaviour cloning: the imitation baseline trained on the same demonstrations as HIL-SERL.

The paper compares RL against imitation (Section 4.3, "Experimental Results", Table 1: HG-DAgger
for most tasks, "flat" BC on 200 demonstrations for object flipping); minihil's baseline uses the
same demonstrations as RL, so the comparison is on equal data. BC here is the standard one: a
policy network regressed onto the demonstrated actions. It is a Gaussian policy with a fixed
unit variance, whose maximum-likelihood fit is exactly the mean-squared-error regression of its
mean, so we fit the mean with MSE and act with it (deterministic). The network is the one RLPD's actor uses -- an MLP
256x256 with LayerNorm and tanh hidden units -- with a tanh output, so actions stay in [-1, 1].

    policy = train_bc(features, actions, rng=rng)            # (N, D), (N, A) arrays
    policy = train_bc(demo_buffer, obs_keys=keys, rng=rng)   # or straight from a ReplayBuffer
    action = policy.act(features)                            # (D,) -> (A,), (B, D) -> (B, A)

From pixels, the policy owns an image encoder (``vision.PixelEncoder``: the frozen backbone, then
the trainable spatial embedding and bottleneck, as RLPD's), trained through the BC loss with the
same random crop, so that BC and RL differ only in the objective:

    policy = train_bc(obs, actions, encoder=PixelEncoder(space, rng), crop_rng=rng2, rng=rng)
    action = policy.act({k: (B, ...) arrays})                # -> (B, A)

With a gripper (``n_grippers=G``, pick_insert) the last G action entries are discrete commands:
BC then regresses the continuous part and trains a classification head (its own MLP, same sizes)
with cross-entropy on the demonstrated discrete action (``minihil.dqn``'s index), and acts with
its argmax -- the imitation counterpart of the grasp critic.
"""
import dataclasses
import json

import numpy as np

from minihil import dqn, nn
from minihil.encoders import flatten_obs


@dataclasses.dataclass
class BCConfig:
    """BC settings (network as RLPD's actor; optimiser as in the HIL-SERL tables)."""

    hidden_dims: tuple = (256, 256)
    """hidden layer sizes (HIL-SERL tables: policy MLP 256x256)."""
    layer_norm: bool = True
    """LayerNorm after each hidden layer (as the RLPD actor)."""
    activation: str = "tanh"
    """hidden activation (as the RLPD actor)."""
    lr: float = 3e-4
    """Adam learning rate (HIL-SERL tables: 3e-4)."""
    batch_size: int = 256
    """demo transitions per gradient step (as RLPD)."""
    steps: int = 2000
    """gradient steps (about 250 passes over 20 demos of ~100 steps)."""

    def __post_init__(self):
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        if self.steps < 0 or self.batch_size < 1 or not self.lr > 0:
            raise ValueError(f"BCConfig: need steps >= 0, batch_size >= 1 and lr > 0, got {self}")


# HIL-SERL Section 4.3, the BC baseline: max-likelihood of the demo actions under a
# fixed-variance Gaussian policy, i.e. the mean-squared error of its mean.
def bc_loss(predicted, action):
    """Args: predicted: Tensor (B, A) the policy's mean; action: (B, A) demonstrated actions.
    Returns: scalar Tensor, mean over batch and action dimensions of the squared error."""
    return nn.square(predicted - action).mean()


# Max-likelihood of the demonstrated discrete gripper action under a softmax policy.
def gripper_cross_entropy(logits, index):
    """Args: logits: Tensor (B, K); index: (B,) int demonstrated discrete actions.
    Returns: scalar Tensor, mean of log-sum-exp(logits) - logits[index]."""
    m = np.max(logits.data, axis=1, keepdims=True)                           # (B, 1), a constant
    lse = nn.log(nn.exp(logits - m).sum(axis=1)) + m[:, 0]                   # (B,)
    picked = nn.gather(logits, np.asarray(index, np.int64)[:, None], axis=1).reshape(-1)  # (B,)
    return (lse - picked).mean()


class BCPolicy:
    """A deterministic policy features -> action in [-1, 1].

    Args: obs_dim D, act_dim A, config BCConfig, rng (initial weights), obs_keys (optional: the
    observation entries whose concatenation are the features, so ``act`` also takes obs dicts),
    encoder (optional: an image encoder such as ``vision.PixelEncoder``, ``.encode(obs, crop_rng)
    -> Tensor (B, D)``; then observations are dicts of batches and D is its feature size).
    """

    def __init__(self, obs_dim, act_dim, config, rng, obs_keys=None, encoder=None, n_grippers=0):
        self.obs_dim, self.act_dim, self.config = int(obs_dim), int(act_dim), config
        self.obs_keys = None if obs_keys is None else list(obs_keys)
        self.encoder = encoder
        self.n_grippers = int(n_grippers)   # the last G of the act_dim entries are gripper commands
        self.net = nn.MLP([self.obs_dim, *config.hidden_dims, self.act_dim - self.n_grippers], rng,
                          layer_norm=config.layer_norm, activation=config.activation, final_activation="tanh")
        self.grip_net = None if not self.n_grippers else nn.MLP(
            [self.obs_dim, *config.hidden_dims, dqn.n_actions(self.n_grippers)], rng,
            layer_norm=config.layer_norm, activation=config.activation)

    def parameters(self):
        """What BC trains: the MLP, and the encoder's trainable layers (the backbone is frozen)."""
        return (self.net.parameters() + (self.grip_net.parameters() if self.grip_net is not None else [])
                + (list(self.encoder.parameters()) if self.encoder is not None else []))

    def heads(self, obs, crop_rng=None):
        """(mean Tensor (B, A - G), gripper logits Tensor (B, K) or None), with a graph."""
        f = self.encoder.encode(obs, crop_rng) if self.encoder is not None else nn.Tensor(self._features(obs))
        return self.net(f), (self.grip_net(f) if self.grip_net is not None else None)

    def mean(self, obs, crop_rng=None):
        """The policy's action as a Tensor (B, A) (with a graph), from features (B, D) or, with an
        encoder, an observation dict of batches (cropped when ``crop_rng`` is given)."""
        if self.encoder is not None:
            return self.net(self.encoder.encode(obs, crop_rng))
        return self.net(nn.Tensor(self._features(obs)))

    def _features(self, obs):
        if isinstance(obs, dict):
            if self.obs_keys is None:
                raise ValueError("BCPolicy.act: got an observation dict but the policy has no obs_keys; "
                                 "pass features (D,) or (B, D)")
            obs = flatten_obs(obs, self.obs_keys)
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1:] != (self.obs_dim,) or x.ndim not in (1, 2):
            raise ValueError(f"BCPolicy: features have shape {x.shape}, expected ({self.obs_dim},) or (B, {self.obs_dim})")
        return x

    def act(self, features):
        """(D,) -> (A,) or (B, D) -> (B, A) float32 in [-1, 1] (an obs dict works with obs_keys);
        with an encoder: a dict of (B, ...) batches -> (B, A), never cropped."""
        with nn.no_grad():
            if self.encoder is not None:
                return self._with_gripper(features, self.mean(features).data)
            x = self._features(features)
            x2 = x[None] if x.ndim == 1 else x
            a = self._with_gripper(x2, self.net(nn.Tensor(x2)).data)
        return a[0] if x.ndim == 1 else a

    def _with_gripper(self, obs, mean):
        """mean (B, A - G), then the classification head's argmax as gripper commands: (B, A)."""
        if self.grip_net is None:
            return mean
        f = self.encoder.encode(obs, None) if self.encoder is not None else nn.Tensor(obs)
        k = np.argmax(self.grip_net(f).data, axis=1)                          # (B,)
        return np.concatenate([mean, dqn.index_to_commands(k, self.n_grippers)], axis=1)

    def state_dict(self):
        """{name: array}: the weights (and the encoder's), plus dims, keys and config as JSON (no pickle)."""
        d = {f"net/{k}": v for k, v in self.net.state_dict().items()}
        if self.grip_net is not None:
            d.update({f"grip_net/{k}": v for k, v in self.grip_net.state_dict().items()})
        if self.encoder is not None:
            d.update({f"encoder/{k}": v for k, v in self.encoder.state_dict().items()})
        d["meta"] = np.array([json.dumps({"obs_dim": self.obs_dim, "act_dim": self.act_dim,
                                          "obs_keys": self.obs_keys, "encoder": self.encoder is not None,
                                          "n_grippers": self.n_grippers,
                                          "config": dataclasses.asdict(self.config)})])
        return d

    def load_state_dict(self, d):
        meta = json.loads(str(np.asarray(d["meta"])[0])) if "meta" in d else {}
        if (meta.get("obs_dim"), meta.get("act_dim")) != (self.obs_dim, self.act_dim):
            raise ValueError(f"BCPolicy.load_state_dict: saved dims {(meta.get('obs_dim'), meta.get('act_dim'))}, "
                             f"this policy has {(self.obs_dim, self.act_dim)}")
        if bool(meta.get("encoder", False)) != (self.encoder is not None):
            raise ValueError("BCPolicy.load_state_dict: the saved policy "
                             f"{'reads images through an encoder' if meta.get('encoder') else 'has no encoder'}, "
                             f"this one {'has one' if self.encoder is not None else 'has none'}; build it with "
                             f"{'encoder=vision.PixelEncoder(observation_space, rng)' if meta.get('encoder') else 'encoder=None'}")
        if int(meta.get("n_grippers", 0)) != self.n_grippers:
            raise ValueError(f"BCPolicy.load_state_dict: saved n_grippers {meta.get('n_grippers', 0)}, "
                             f"this policy has {self.n_grippers}")
        self.net.load_state_dict({k[4:]: v for k, v in d.items() if k.startswith("net/")})
        if self.grip_net is not None:
            self.grip_net.load_state_dict({k[9:]: v for k, v in d.items() if k.startswith("grip_net/")})
        if self.encoder is not None:
            self.encoder.load_state_dict({k[8:]: v for k, v in d.items() if k.startswith("encoder/")})
        self.obs_keys = meta.get("obs_keys", self.obs_keys)

    def save(self, path):
        """Write ``state_dict()`` to the .npz file ``path`` exactly, atomically (no pickle)."""
        nn.write_npz(path, self.state_dict())

    @classmethod
    def load(cls, path, encoder=None):
        """A policy rebuilt from a file written by ``save`` (or ``np.savez(**state_dict())``);
        a policy from pixels needs its ``encoder`` built again (same observation space), the
        weights come from the file."""
        d = nn.read_npz(path, "BC policy", "save it again with BCPolicy.save", expect={"meta": (None, "U")})
        try:
            meta = json.loads(str(d["meta"].reshape(-1)[0]))
            policy = cls(meta["obs_dim"], meta["act_dim"], BCConfig(**meta["config"]),
                         np.random.default_rng(0), meta["obs_keys"], encoder=encoder,
                         n_grippers=meta.get("n_grippers", 0))
            policy.load_state_dict(d)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise ValueError(f"BC policy {path}: its metadata or weights do not describe a BC policy "
                             f"({type(e).__name__}: {e}); save it again with BCPolicy.save") from None
        return policy


def _demo_arrays(data, actions, obs_keys):
    """(features (N, D) float32, actions (N, A) float32) from any of the accepted inputs."""
    if hasattr(data, "transitions"):                  # a ReplayBuffer
        data = data.transitions()
    if isinstance(data, dict) and "action" in data:   # {obs, action} with obs a dict or (N, D)
        if actions is not None:
            raise ValueError("train_bc: give actions either inside data['action'] or as an argument, not both")
        obs, actions = data["obs"], data["action"]
    else:
        obs = data
    if isinstance(obs, dict):
        if obs_keys is None:
            raise ValueError("train_bc: dict observations need obs_keys (e.g. encoders.state_keys(space))")
        obs = flatten_obs(obs, obs_keys)
    if actions is None:
        raise ValueError("train_bc: no actions given")
    x, a = np.asarray(obs, dtype=np.float32), np.asarray(actions, dtype=np.float32)
    if x.ndim != 2 or a.ndim != 2 or len(x) != len(a) or len(x) == 0:
        raise ValueError(f"train_bc: need features (N, D) and actions (N, A) with N > 0, got {x.shape} and {a.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(a))):
        raise ValueError("train_bc: the demonstrations contain NaN or inf")
    if np.any(np.abs(a) > 1):
        raise ValueError(f"train_bc: actions must lie in [-1, 1] (the env's normalised space), max |a| = {np.abs(a).max()}")
    return x, a


def _image_demo_arrays(data, actions, encoder):
    """(obs dict of (N, ...) arrays, actions (N, A) float32) for a policy with an image encoder."""
    if hasattr(data, "transitions"):
        data = data.transitions()
    if isinstance(data, dict) and "action" in data:
        data, actions = data["obs"], data["action"]
    if not isinstance(data, dict) or actions is None:
        raise ValueError("train_bc with an encoder: need an observation dict of (N, ...) arrays and actions (N, A)")
    keys = list(encoder.cameras) + list(encoder.proprio_keys)
    missing = [k for k in keys if k not in data]
    if missing:
        raise ValueError(f"train_bc: the observations lack {missing}, which the encoder reads")
    obs, a = {k: np.asarray(data[k]) for k in keys}, np.asarray(actions, dtype=np.float32)
    if a.ndim != 2 or len(a) == 0 or any(len(v) != len(a) for v in obs.values()):
        raise ValueError(f"train_bc: need N > 0 observations of each entry and actions (N, A), got "
                         f"{ {k: v.shape for k, v in obs.items()} } and {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1):
        raise ValueError("train_bc: the demonstrated actions must be finite and in [-1, 1]")
    return obs, a


def train_bc(data, actions=None, obs_keys=None, config=None, rng=None, steps=None, log_every=0,
             encoder=None, crop_rng=None, n_grippers=0):
    """Fit a BCPolicy to demonstrations.

    Args:
        data: features (N, D) or an observation dict of (N, ...) arrays, with ``actions``
            (N, A); or a dict ``{obs, action}``; or a ReplayBuffer (its live transitions).
        obs_keys: the entries to concatenate when observations are dicts (``encoders.state_keys``).
        config: BCConfig (default: BCConfig()). ``steps`` overrides config.steps.
        rng: np.random.Generator for the weights and the minibatches (required).
        log_every: print the loss every this many steps (0: quiet).
        encoder: an image encoder (``vision.PixelEncoder``) trained with the policy: then data is an
            observation dict with the cameras it reads. crop_rng: Generator for its random crop
            on every batch (None: no augmentation).
        n_grippers: G > 0: the last G action entries are gripper commands, learnt by a
            classification head (cross-entropy) instead of the regression.
    Returns: BCPolicy, with ``.losses`` the per-step training loss (list of floats).
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"train_bc: rng must be an np.random.Generator, got {type(rng).__name__}")
    config = BCConfig() if config is None else config
    if steps is not None:
        config = dataclasses.replace(config, steps=int(steps))
    if encoder is None:
        x, a = _demo_arrays(data, actions, obs_keys)
        policy = BCPolicy(x.shape[1], a.shape[1], config, rng, obs_keys, n_grippers=n_grippers)
        batch = lambda rows: x[rows]  # noqa: E731  (features (B, D))
    else:
        x, a = _image_demo_arrays(data, actions, encoder)
        policy = BCPolicy(encoder.feature_dim, a.shape[1], config, rng, obs_keys, encoder=encoder,
                          n_grippers=n_grippers)
        batch = lambda rows: {k: v[rows] for k, v in x.items()}  # noqa: E731  ({k: (B, ...)})
    opt = nn.Adam(policy.parameters(), lr=config.lr)
    policy.losses = []
    for step in range(config.steps):
        rows = rng.integers(0, len(a), size=min(config.batch_size, len(a)))  # (B,)
        # ---- ALGO LOGIC: regress the demonstrated actions ----
        if n_grippers:   # regression for the motion, classification for the gripper
            mean, logits = policy.heads(batch(rows), crop_rng)
            G = int(n_grippers)
            loss = bc_loss(mean, a[rows, :-G]) + gripper_cross_entropy(logits, dqn.commands_to_index(a[rows, -G:]))
        else:
            loss = bc_loss(policy.mean(batch(rows), crop_rng), a[rows])
        if not np.isfinite(loss.data):
            raise FloatingPointError(f"train_bc: the loss is {float(loss.data)} at step {step}")
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.losses.append(float(loss.data))
        if log_every and (step + 1) % log_every == 0:
            print(f"bc step {step + 1}/{config.steps}: loss {np.mean(policy.losses[-log_every:]):.5f}", flush=True)
    return policy
