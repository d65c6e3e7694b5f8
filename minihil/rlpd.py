"""RLPD, the off-policy learner of HIL-SERL (Section 3.1, Eq. (1) and (2)).

RLPD (Ball et al. 2023) is soft actor-critic with three changes that make it learn from a handful
of demonstrations: an *ensemble* of critics (``num_qs=10``), a target that takes the minimum over
a *random subset* of them (``num_min_qs=2``), and *LayerNorm* in the critics. The fourth piece,
sampling half of every batch from the demo buffer, lives in ``minihil/buffers.py``
(``sample_symmetric``). Everything HIL-SERL sets differently is a field of ``RLPDConfig``.

Reading order: the config, then one pure function per equation (``target_q``, ``critic_loss``,
``actor_loss``, ``temperature_loss``, ``tanh_gaussian``), then ``RLPDAgent`` that wires them to the
networks of ``minihil/nn.py``.

Shapes: B batch, D features (the encoder's output), A continuous action size, E critics.

Room for the grasp critic (Section 3.3, Eq. (3), a later ``minihil/dqn.py``): RLPD trains only on
the continuous action; a discrete gripper head picks its action by argmax over its own Q-values
from the same features, and the two are concatenated for the robot. ``update`` ignores batch keys
it does not know (a stored gripper action, ``from_demo``, ...), and the observation -> features
step is a separate encoder object (``minihil/encoders.py``) that both heads can share:
``agent.features(obs)`` gives exactly what the critics see.
"""
import dataclasses
import json
import math
import typing

import numpy as np

from minihil import nn


# ============================================ config ============================================

# Discount per task, from the HIL-SERL appendix tables: object flipping 0.985 (Table "Policy
# training details for the object flipping task"), RAM insertion 0.97 (Table "... RAM insertion").
TASK_DISCOUNTS = {"flip": 0.985, "insert": 0.97, "pick_insert": 0.98,  # pick_insert: "USB Grasp-Insertion" table
                  "handover": 0.97}                                    # "Object Handover" table


@dataclasses.dataclass
class RLPDConfig:
    """RLPD settings. Each default names where it comes from."""

    num_qs: int = 10
    """critics in the ensemble (RLPD: 10; the official HIL-SERL code uses 2)."""
    num_min_qs: int = 2
    """target critics in the random subset whose minimum is the target (RLPD: 2)."""
    hidden_dims: tuple = (256, 256)
    """hidden layer sizes of the critics and the actor (HIL-SERL tables: "Policy MLP size 256x256")."""
    layer_norm: bool = True
    """LayerNorm after every hidden layer (RLPD's critic change; HIL-SERL code uses it in the actor too)."""
    activation: str = "tanh"
    """hidden activation (official HIL-SERL code: LayerNorm + tanh MLPs; RLPD uses relu)."""
    discount: float = 0.97
    """gamma (HIL-SERL tables: insert 0.97, flip 0.985; use ``RLPDConfig.for_task``)."""
    tau: float = 0.005
    """Polyak rate of the target critics (RLPD and HIL-SERL code: 0.005)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (HIL-SERL tables: 3e-4)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics and of a trainable encoder (HIL-SERL tables: 3e-4)."""
    temp_lr: float = 3e-4
    """Adam learning rate of log(alpha) (RLPD / HIL-SERL code: 3e-4)."""
    batch_size: int = 256
    """rows per critic update, half demo and half RL (RLPD and HIL-SERL code: 256)."""
    critic_actor_ratio: int = 2
    """critic updates per actor update (official HIL-SERL code: 2)."""
    init_temperature: float = 0.01
    """initial alpha (official HIL-SERL code: 0.01; RLPD uses 1.0). With a sparse 0/1 reward the
    Q-values are at most 1, and Adam moves log(alpha) by about lr per update, so alpha = 1 would
    drown the Q term in entropy for thousands of updates of a 25k-transition budget."""
    target_entropy: typing.Optional[float] = None
    """entropy the temperature aims for; None means -|A|/2 (RLPD and HIL-SERL code)."""
    backup_entropy: bool = False
    """subtract alpha * log pi(a'|s') in the target (RLPD: False; SAC: True)."""
    log_std_min: float = -20.0
    """lower clip of the actor's log standard deviation (RLPD's TanhNormal: -20)."""
    log_std_max: float = 2.0
    """upper clip of the actor's log standard deviation (RLPD's TanhNormal: 2)."""

    @classmethod
    def for_task(cls, task, **overrides):
        """The defaults with the task's discount from the HIL-SERL tables (flip 0.985, insert 0.97)."""
        if task not in TASK_DISCOUNTS:
            raise ValueError(f"RLPDConfig.for_task: unknown task {task!r}; known tasks: {sorted(TASK_DISCOUNTS)}")
        return cls(**{"discount": TASK_DISCOUNTS[task], **overrides})

    def __post_init__(self):
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        if not 1 <= self.num_min_qs <= self.num_qs:
            raise ValueError(f"RLPDConfig: need 1 <= num_min_qs <= num_qs, got {self.num_min_qs} and {self.num_qs}")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"RLPDConfig: discount must be in [0, 1], got {self.discount}")
        if self.critic_actor_ratio < 1:
            raise ValueError(f"RLPDConfig: critic_actor_ratio must be >= 1, got {self.critic_actor_ratio}")
        if self.init_temperature <= 0:
            raise ValueError(f"RLPDConfig: init_temperature must be > 0, got {self.init_temperature}")


# ====================================== the equations ===========================================

# RLPD (Ball et al. 2023, Sec. 4): the target uses the minimum over a random subset of the critics.
def sample_min_subset(num_qs, num_min_qs, rng):
    """Which target critics enter the minimum of Eq. (1): ``num_min_qs`` distinct members of
    ``range(num_qs)``, drawn uniformly with ``rng``, once per update (as RLPD does).
    Returns: (num_min_qs,) int64, sorted."""
    # BEGIN ASSIGNMENT rlpd-target
    return np.sort(rng.choice(num_qs, size=num_min_qs, replace=False))
    # END ASSIGNMENT rlpd-target


# HIL-SERL Eq. (1): the target y = r + gamma * E_{a'~pi}[Q_target(s', a')], with RLPD's subset min.
def target_q(reward, mask, next_q, gamma, next_logp=None, alpha=0.0, backup_entropy=False):
    """The regression target of the critics (computed without gradients).

    Args:
        reward: (B,) r(s, a).
        mask: (B,) 0 on a true termination (no bootstrap), 1 otherwise -- a time limit keeps
            mask = 1, because the state after a time-out still has a future.
        next_q: (M, B) Q_target(s', a') of the M target critics chosen by ``sample_min_subset``,
            with a' ~ pi(s') drawn from the *current* policy (there is no target policy).
        gamma: discount.
        next_logp: (B,) log pi(a'|s'), needed only with ``backup_entropy``.
        alpha: temperature, used only with ``backup_entropy``.
    Returns: y, (B,) float32.
    """
    # BEGIN ASSIGNMENT rlpd-target
    q_next = np.min(next_q, axis=0)                                         # (B,)
    if backup_entropy:
        q_next = q_next - alpha * next_logp                                 # soft value of s'
    return (reward + gamma * mask * q_next).astype(np.float32)              # (B,)
    # END ASSIGNMENT rlpd-target


# HIL-SERL Eq. (1): L_Q = E[(Q(s, a) - y)^2], every ensemble member regressed on the same y.
def critic_loss(q, y):
    """Mean squared error over critics and batch.

    Args: q: Tensor (E, B) Q_phi(s, a) of every critic; y: (B,) target (a constant).
    Returns: scalar Tensor.
    """
    return nn.square(q - y).mean()                                          # (E, B) -> ()


# HIL-SERL Eq. (2): L_pi = -E_s[ E_{a~pi}[Q(s, a)] + alpha * H(pi(.|s)) ], Q = mean over critics.
def actor_loss(q, logp, alpha):
    """The policy loss with the entropy bonus written as -alpha * log pi (one-sample estimate).

    Args: q: Tensor (E, B) Q(s, a) for a ~ pi(s) (reparameterised, so gradients reach the actor);
          logp: Tensor (B,) log pi(a|s); alpha: float temperature (a constant here).
    Returns: scalar Tensor.
    """
    # BEGIN ASSIGNMENT rlpd-actor
    return (alpha * logp - q.mean(axis=0)).mean()                           # (B,) -> ()
    # END ASSIGNMENT rlpd-actor


# SAC (Haarnoja et al. 2018), used by HIL-SERL Eq. (2): alpha is tuned so that H(pi) -> target.
def temperature_loss(log_alpha, logp, target_entropy):
    """alpha * (H - target_entropy), with the entropy H = -E[log pi] held constant.

    Gradient descent on log_alpha raises alpha while the policy's entropy is below the target and
    lowers it while above.
    Args: log_alpha: Tensor (1,) (the trained parameter); logp: (B,) array; target_entropy: float.
    Returns: scalar Tensor.
    """
    # BEGIN ASSIGNMENT rlpd-actor
    entropy = -float(np.mean(logp))
    return (nn.exp(log_alpha) * (entropy - target_entropy)).sum()           # (1,) -> ()
    # END ASSIGNMENT rlpd-actor


# HIL-SERL Eq. (2) policy: a Gaussian squashed by tanh into the action box [-1, 1].
def tanh_gaussian(mean, log_std, eps):
    """a = tanh(u), u = mean + exp(log_std) * eps, and log pi(a|s) with the tanh correction.

    log pi(a) = log N(u; mean, std) - sum_i log(1 - tanh(u_i)^2), and the correction is written
    as log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite when |u| is large
    (the naive form takes log of 0 as tanh(u) rounds to +-1).
    Args: mean, log_std: Tensor (B, A); eps: (B, A) standard normal noise (fixed, so that a is
          a differentiable function of mean and log_std: the reparameterisation trick).
    Returns: (a Tensor (B, A) in (-1, 1), logp Tensor (B,)).
    """
    # BEGIN ASSIGNMENT tanh-gaussian
    u = mean + nn.exp(log_std) * eps                                        # (B, A)
    a = nn.tanh(u)
    # log N(u; mean, std) with (u - mean) / std = eps:
    log_normal = (-0.5 * eps * eps - 0.5 * math.log(2 * math.pi)) - log_std  # (B, A)
    log_det = 2.0 * (math.log(2.0) - u - nn.softplus(-2.0 * u))             # (B, A) log(1 - a^2)
    return a, (log_normal - log_det).sum(axis=-1)                           # (B, A), (B,)
    # END ASSIGNMENT tanh-gaussian


class NonFiniteLossError(FloatingPointError, ValueError):
    """A loss (or a gradient) became NaN or inf; raised before any weight changed in that step.
    Both a FloatingPointError and a ValueError, so either ``except`` catches it."""


# ========================================== the agent ===========================================

def _ensemble_subset_forward(ensemble, x, members):
    """Evaluate only the ensemble members ``members`` of an nn.EnsembleMLP (no graph is built).

    The target of Eq. (1) needs 2 of the 10 target critics; evaluating only those costs a fifth of
    a full forward. x: (B, in) -> (len(members), B, out). The fused node reads the members' weights
    in place (``members=``); the plain path copies them out of the MLP's layer lists (nn.EnsembleMLP
    has no member selection of its own).
    """
    members = [int(m) for m in members]
    every = members == list(range(ensemble.E))  # all of them, in order

    def take(p):
        return nn.Tensor(p.data if every else p.data[members])

    with nn.no_grad():
        fused = ensemble.fused_layers()
        if fused is not None and members == sorted(set(members)):  # one node, the weights read in place (fused.py)
            return ensemble.final_act(nn.layer_norm_mlp(x, *fused, activation=ensemble.activation,
                                                        members=None if every else members))  # (M, B, out)
        h = x
        for k, layer in enumerate(ensemble.layers):
            W = take(layer.W)
            b = None if layer.b is None else take(layer.b)
            if k < len(ensemble.layers) - 1 and ensemble.norms:
                norm = ensemble.norms[k]
                gamma, beta = take(norm.gamma), take(norm.beta)
                h = ensemble.act(nn.layer_norm(nn.linear(h, W, b), gamma, beta, norm.eps))  # the plain path
            else:
                h = nn.linear(h, W, b)                                      # (M, B, out)
                if k < len(ensemble.layers) - 1:
                    h = ensemble.act(h)
        return ensemble.final_act(h)


def _ensemble_stats(q):
    """The metrics q/mean and q/std of an (E, B) array: its mean, and the mean over the rows of
    its spread over the ensemble -- the values of ``q.mean()`` and ``q.std(axis=0).mean()``,
    with the same arithmetic, in a few ufunc calls (NumPy's mean and std are Python functions
    that cost more than the numbers here). Returns two floats."""
    E, B = q.shape
    mean_e = np.add.reduce(q, axis=0, keepdims=True) / E                   # (1, B)
    d = q - mean_e
    np.multiply(d, d, out=d)
    std = np.sqrt(np.add.reduce(d, axis=0) / E)                              # (B,)
    return float(np.add.reduce(q, axis=None) / q.size), float(np.add.reduce(std) / B)


class _Frozen:
    """Context manager: the given parameters get no gradient inside (the critics while the actor
    loss is backpropagated, which only needs d Q / d a)."""

    def __init__(self, params):
        self.params = params

    def __enter__(self):
        for p in self.params:
            p.requires_grad = False

    def __exit__(self, *exc):
        for p in self.params:
            p.requires_grad = True


def _check_finite(name, value):
    if not (math.isfinite(float(value)) if value.size == 1 else np.all(np.isfinite(value))):  # a loss: one float
        raise NonFiniteLossError(f"RLPD: {name} is {np.asarray(value).ravel()[:4]} (not finite); no weights "
                                 f"were changed by this step. Lower the learning rates, check rewards and "
                                 f"observations for huge values, or resume from the last good checkpoint.")


def _step(optimizer, name, **options):
    """optimizer.step(**options), with nn.Adam's refusal of a non-finite gradient (it raises
    before changing anything) turned into NonFiniteLossError."""
    try:
        optimizer.step(**options)
    except ValueError as err:
        raise NonFiniteLossError(f"RLPD: the {name} update was refused: {err}") from err


class Policy:
    """pi(a|s) alone: the actor network, and the observation encoder when there is one. It is all
    the actor process needs (Section 3.2): it acts, and its weights arrive as snapshots from the
    learner's ``RLPDAgent`` (``actor_params`` -> ``load_actor_params``). ``RLPDAgent`` is a Policy
    with the critics, the temperature and the optimisers added.

    Args:
        obs_dim, act_dim, config, encoder: as for ``RLPDAgent`` (the sizes must match the agent
            whose snapshots it loads).
        rng: np.random.Generator for the initial weights and the default action noise.
    """

    def __init__(self, obs_dim, act_dim, config, rng, encoder=None):
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"{type(self).__name__}: rng must be an np.random.Generator, got {type(rng).__name__}")
        self.obs_dim, self.act_dim, self.config, self.rng = int(obs_dim), int(act_dim), config, rng
        self.encoder = encoder
        self.actor = nn.MLP([self.obs_dim, *config.hidden_dims, 2 * self.act_dim], rng,
                            layer_norm=config.layer_norm, activation=config.activation)

    # ------------------------------------------------------------------ features and policy
    def _features(self, obs):
        """Raw observations -> Tensor (B, D) (through the encoder when there is one)."""
        if self.encoder is not None:
            f = self.encoder(obs)
        else:
            f = nn.Tensor(np.asarray(obs, dtype=np.float32))
        if f.ndim != 2 or f.shape[1] != self.obs_dim:
            raise ValueError(f"Policy: features have shape {f.shape}, expected (B, {self.obs_dim})")
        return f

    def features(self, obs):
        """The features the critics and the actor see: Tensor (B, D) (a graph through a trainable
        encoder unless called under nn.no_grad()). For heads that share the encoder."""
        return self._features(obs)

    def _policy(self, features):
        """pi(.|s): mean and clipped log-std, each Tensor (B, A)."""
        out = self.actor(features)                                          # (B, 2A)
        mean, log_std = out[:, :self.act_dim], out[:, self.act_dim:]
        return mean, nn.clip(log_std, self.config.log_std_min, self.config.log_std_max)

    def _sample(self, features, rng, eps=None):
        """a ~ pi(.|s) and log pi(a|s) (tanh_gaussian), with noise eps (B, A) drawn from rng
        unless given."""
        mean, log_std = self._policy(features)
        if eps is None:
            eps = rng.standard_normal(mean.shape).astype(np.float32)        # (B, A)
        return tanh_gaussian(mean, log_std, eps)

    def act(self, obs_features, rng=None, deterministic=False):
        """An action in [-1, 1]^A for one observation (D,) or a batch (B, D).

        ``deterministic`` returns tanh(mean) (evaluation); otherwise a sample, drawn with ``rng``
        (default: the agent's own generator).
        """
        single = self.encoder is None and np.ndim(obs_features) == 1
        with nn.no_grad():
            f = self._features(np.asarray(obs_features, np.float32)[None] if single else obs_features)
            if deterministic:
                a = nn.tanh(self._policy(f)[0]).data
            else:
                a = self._sample(f, self.rng if rng is None else rng)[0].data
        a = np.asarray(a, dtype=np.float32)
        return a[0] if single else a

    # ------------------------------------------------------------------ snapshots
    def actor_params(self):
        """What the actor process needs to act: {name: array copy} (actor, plus encoder if any)."""
        d = {f"actor/{k}": v for k, v in self.actor.state_dict().items()}
        if self.encoder is not None:
            d.update({f"encoder/{k}": v for k, v in self.encoder.state_dict().items()})
        return d

    def load_actor_params(self, params):
        """Load a snapshot made by ``actor_params`` (checked first; on a mismatch nothing changes)."""
        actor = {k[len("actor/"):]: v for k, v in params.items() if k.startswith("actor/")}
        encoder = {k[len("encoder/"):]: v for k, v in params.items() if k.startswith("encoder/")}
        other = [k for k in params if not k.startswith(("actor/", "encoder/"))]
        if other:
            raise ValueError(f"load_actor_params: unexpected entries {other}")
        if self.encoder is None and encoder:
            raise ValueError("load_actor_params: the snapshot has encoder weights but this policy has no encoder")
        pairs = [("actor", self.actor, actor)] + ([("encoder", self.encoder, encoder)] if self.encoder else [])
        for name, module, weights in pairs:  # check both before changing either
            mine = module.named_parameters()
            if set(weights) != set(mine) or any(np.shape(weights[k]) != p.shape for k, p in mine.items()):
                raise ValueError(f"load_actor_params: the snapshot's {name} weights do not fit this policy "
                                 f"(other sizes or settings?)")
            ints = sorted(k for k in mine if np.asarray(weights[k]).dtype.kind != "f")
            if ints:  # a snapshot is always floats: whole numbers mean a damaged file (silently truncated weights)
                raise ValueError(f"load_actor_params: the snapshot's {name} weights {ints} are not floating-point "
                                 f"numbers")
        for _, module, weights in pairs:
            module.load_state_dict(weights)


class RLPDAgent(Policy):
    """RLPD's actor, critic ensemble, target critics and temperature, with their optimisers (the
    acting part, ``act`` and the snapshots, is ``Policy``'s).

    Args:
        obs_dim: D, size of the feature vector (``encoders.obs_dim`` for state observations).
        act_dim: A, size of the continuous action (the gripper of a grasp critic is not part of it).
        config: RLPDConfig.
        rng: np.random.Generator for the initial weights, the target subset and the policy noise.
        encoder: optional object mapping a batch of raw observations to an nn.Tensor (B, D) (see
            ``minihil/encoders.py``). None: observations are already (B, D) features. A trainable
            encoder is updated by the critic loss only; the actor sees its output detached.
    """

    def __init__(self, obs_dim, act_dim, config, rng, encoder=None):
        super().__init__(obs_dim, act_dim, config, rng, encoder)  # the actor (drawn first from rng)
        cfg = config
        hidden = list(cfg.hidden_dims)
        self.critic = nn.EnsembleMLP(cfg.num_qs, [self.obs_dim + self.act_dim, *hidden, 1], rng,
                                     layer_norm=cfg.layer_norm, activation=cfg.activation)
        self.target_critic = nn.EnsembleMLP(cfg.num_qs, [self.obs_dim + self.act_dim, *hidden, 1], rng,
                                            layer_norm=cfg.layer_norm, activation=cfg.activation)
        self.target_critic.load_state_dict(self.critic.state_dict())  # targets start equal
        nn.pack_parameters(self.target_critic.parameters())  # one flat buffer: Polyak is two vector ops
        self.log_alpha = nn.Parameter(np.array([math.log(cfg.init_temperature)], np.float32), name="log_alpha")
        self.target_entropy = -0.5 * self.act_dim if cfg.target_entropy is None else float(cfg.target_entropy)

        encoder_params = [] if encoder is None else list(encoder.parameters())
        self.critic_opt = nn.Adam(self.critic.parameters() + encoder_params, lr=cfg.critic_lr)
        self._encoder_params = encoder_params  # a trained encoder (features change in every critic step)
        # The same Parameter objects for the whole run (loading copies into them in place), listed
        # once: walking the modules for them on every step cost more than the Polyak update itself.
        self._critic_params, self._target_params = self.critic.parameters(), self.target_critic.parameters()
        # ... and Polyak's two sides as the one flat span each fills in its buffer (the target's
        # from pack_parameters, the critics' the head of critic_opt's): the Polyak step is then
        # part of the critics' Adam pass (Adam.step(polyak=...)), without per-parameter checks.
        spans = [nn.flat_span(ps) for ps in (self._target_params, self._critic_params)]
        head = spans[1] is not None and spans[1].base is self.critic_opt._data and \
            spans[1].__array_interface__["data"][0] == self.critic_opt._data.__array_interface__["data"][0]
        self._polyak_target = spans[0] if head and spans[0] is not None and spans[0].shape == spans[1].shape \
            and spans[0].dtype == spans[1].dtype else None
        self.actor_opt = nn.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.temp_opt = nn.Adam([self.log_alpha], lr=cfg.temp_lr)
        self.num_updates = 0          # calls of update(): actor and temperature steps
        self.num_critic_updates = 0   # critic steps (critic_actor_ratio per update)

    @property
    def alpha(self):
        return float(np.exp(self.log_alpha.data[0]))

    @property
    def rows_per_update(self):
        """Rows ``update`` wants: critic_actor_ratio * batch_size (one minibatch per critic step)."""
        return self.config.critic_actor_ratio * self.config.batch_size

    def _q(self, critic, features, action):
        """Q of every member: Tensor (E, B)."""
        x = nn.concat([features, action], axis=-1)                          # (B, D + A)
        q = critic(x)                                                       # (E, B, 1)
        return q.reshape(q.shape[0], q.shape[1])                            # (E, B)

    def q_values(self, obs, action):
        """Q of every critic for given (obs, action): (E, B) array (for analysis, no gradients)."""
        with nn.no_grad():
            return self._q(self.critic, self._features(obs), nn.Tensor(np.asarray(action, np.float32))).data

    # ------------------------------------------------------------------ updates
    def _check_batch(self, batch):
        need = ("obs", "action", "reward", "next_obs", "mask")
        missing = [k for k in need if k not in batch]
        if missing:
            raise ValueError(f"RLPDAgent.update: batch lacks {missing}; it has {sorted(batch)}")
        action = np.asarray(batch["action"], np.float32)
        B = action.shape[0]
        if action.shape != (B, self.act_dim):
            raise ValueError(f"RLPDAgent.update: action has shape {action.shape}, expected (B, {self.act_dim})")
        out = {"action": action}
        for k in ("reward", "mask"):
            v = np.asarray(batch[k], np.float32)
            if v.shape != (B,):
                raise ValueError(f"RLPDAgent.update: {k} has shape {v.shape}, expected ({B},)")
            out[k] = v
        if self.encoder is None:
            for k in ("obs", "next_obs"):
                v = np.asarray(batch[k], np.float32)
                if v.shape != (B, self.obs_dim):
                    raise ValueError(f"RLPDAgent.update: {k} has shape {v.shape}, expected ({B}, {self.obs_dim})")
                out[k] = v
        else:
            out["obs"], out["next_obs"] = batch["obs"], batch["next_obs"]
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite values may overflow the sums
            for k in ("action", "reward", "mask") + (("obs", "next_obs") if self.encoder is None else ()):
                # A NaN or inf makes the sum non-finite; only then (or when finite values overflow
                # the sum) is every element looked at.
                if not math.isfinite(np.add.reduce(out[k], axis=None)) and not np.all(np.isfinite(out[k])):
                    raise ValueError(f"RLPDAgent.update: batch[{k!r}] contains NaN or inf")
        R = self.config.critic_actor_ratio
        if B % R:
            raise ValueError(f"RLPDAgent.update: {B} rows cannot be split into critic_actor_ratio={R} "
                             f"minibatches; pass a multiple of {R} (normally rows_per_update={self.rows_per_update})")
        return out

    @staticmethod
    def _rows(x, rows):
        if isinstance(x, dict):
            return {k: np.ascontiguousarray(v[rows]) for k, v in x.items()}
        return np.ascontiguousarray(x[rows])

    def update(self, batch):
        """critic_actor_ratio critic steps, then one actor step and one temperature step.

        Args:
            batch: dict(obs (B, D), action (B, A), reward (B,), next_obs (B, D), mask (B,)); other
                keys (done, from_demo, a grasp action, ...) are ignored. With an encoder, obs and
                next_obs are whatever the encoder takes. The B rows are split into
                critic_actor_ratio minibatches by striding (rows k, k+R, k+2R, ...), so that a
                symmetric batch (demo rows first, RL rows last) gives every minibatch half of each;
                the actor uses the last minibatch. Sample ``rows_per_update`` rows per call.
        Returns: dict of floats: loss/critic, loss/actor, loss/temperature, alpha, q/mean, q/std
            (spread over the ensemble), q/target, policy/entropy (the critic's of the last
            critic step).
        Raises: ValueError on a malformed batch (nothing changes); NonFiniteLossError
            (a FloatingPointError) when a loss or gradient is not finite, before that step changes
            any weight (earlier steps of the same call stay applied; the loop falls back to its
            last good checkpoint).
        """
        b = self._check_batch(batch)
        R = self.config.critic_actor_ratio
        minibatches = [{key: self._rows(v, slice(k, None, R)) for key, v in b.items()} for k in range(R)]
        # The actor is the same in all R critic steps, so without a trained encoder a' ~ pi(.|s')
        # of every minibatch comes from one pass of the policy over all of them (fewer, larger
        # matrix products); a trained encoder changes in every critic step, which then makes its own.
        next_pi = [None] * R if self._encoder_params else self._next_policy(minibatches)
        metrics = {}
        for k, mb in enumerate(minibatches):  # the metrics are the last critic step's
            metrics.update(self._critic_step(mb, next_pi[k], with_metrics=k == R - 1))
        metrics.update(self._actor_step(minibatches[-1]))
        self.num_updates += 1
        return metrics

    def _next_policy(self, minibatches):
        """For each minibatch, what the target of Eq. (1) draws: (features of s' (B, D),
        a' ~ pi(.|s') (B, A), log pi(a'|s') (B,), the target critics' subset (M,)), from one pass
        of the policy over the next observations of all of them (no graph). The random draws are
        the critic steps' own, in their order (each minibatch's policy noise, then its subset), so
        the numbers are those of drawing them step by step."""
        cfg, eps, subsets = self.config, [], []
        for mb in minibatches:
            eps.append(self.rng.standard_normal((len(mb["reward"]), self.act_dim)).astype(np.float32))  # (B, A)
            subsets.append(sample_min_subset(cfg.num_qs, cfg.num_min_qs, self.rng))
        with nn.no_grad():
            obs = [mb["next_obs"] for mb in minibatches]
            if len(obs) > 1:  # (R B, ...): the minibatches one after the other
                obs = [{k: np.concatenate([o[k] for o in obs]) for k in obs[0]} if isinstance(obs[0], dict)
                       else np.concatenate(obs)]
            f = self._features(obs[0])                                      # (R B, D)
            # the current policy, not a target policy
            a, logp = self._sample(f, self.rng, eps[0] if len(eps) == 1 else np.concatenate(eps))
        if len(minibatches) == 1:
            return [(f, a, logp.data, subsets[0])]
        cuts = np.cumsum([0] + [len(e) for e in eps])
        return [(nn.Tensor(f.data[lo:hi]), nn.Tensor(a.data[lo:hi]), logp.data[lo:hi], m)
                for lo, hi, m in zip(cuts[:-1], cuts[1:], subsets)]

    def _critic_step(self, mb, next_pi=None, with_metrics=True):
        cfg = self.config
        # ---- ALGO LOGIC: Eq. (1) target, no gradients ----
        with nn.no_grad():
            # a' ~ pi(.|s') from the current policy, not a target policy, and RLPD's random subset
            # of the target critics (sample_min_subset), both drawn by _next_policy
            next_f, next_a, next_logp, members = next_pi if next_pi is not None else self._next_policy([mb])[0]
            x_next = nn.concat([next_f, next_a], axis=-1)                   # (B, D + A)
            next_q = _ensemble_subset_forward(self.target_critic, x_next, members).data[..., 0]  # (M, B)
        y = target_q(mb["reward"], mb["mask"], next_q, cfg.discount,
                     next_logp, self.alpha, cfg.backup_entropy)             # (B,)
        # ---- Eq. (1) loss ----
        q = self._q(self.critic, self._features(mb["obs"]), nn.Tensor(mb["action"]))  # (E, B)
        loss = critic_loss(q, y)
        # ---- plumbing: guard, step, Polyak ----
        _check_finite("the critic loss", loss.data)
        self.critic_opt.zero_grad()
        loss.backward()
        # ... and the target critics move toward the critics (in the same pass over the weights
        # when they lie at the head of the optimiser's buffer, as __init__ lays them out):
        if self._polyak_target is not None:
            _step(self.critic_opt, "critic", polyak=(self._polyak_target, cfg.tau))
        else:
            _step(self.critic_opt, "critic")
            nn.polyak_update(self._target_params, self._critic_params, cfg.tau)
        self.num_critic_updates += 1
        if not with_metrics:
            return {}
        q_mean, q_std = _ensemble_stats(q.data)
        return {"loss/critic": float(loss.data), "q/mean": q_mean, "q/std": q_std,
                "q/target": float(np.add.reduce(y) / y.size)}

    def _actor_step(self, mb):
        # ---- ALGO LOGIC: Eq. (2), gradients reach the actor through a = tanh(mean + std * eps) ----
        with nn.no_grad():
            f = self._features(mb["obs"])  # the encoder is trained by the critic loss only
        a, logp = self._sample(f, self.rng)
        # The critics are frozen through forward and backward: only dQ/da is needed, not dQ/dphi.
        with _Frozen(self._critic_params):
            q = self._q(self.critic, f, a)                                  # (E, B)
            loss = actor_loss(q, logp, self.alpha)
            t_loss = temperature_loss(self.log_alpha, logp.data, self.target_entropy)
            # ---- plumbing: guard, then step ----
            _check_finite("the actor loss", loss.data)
            _check_finite("the temperature loss", t_loss.data)
            self.actor_opt.zero_grad()
            loss.backward()
        _step(self.actor_opt, "actor")
        self.temp_opt.zero_grad()
        t_loss.backward()
        _step(self.temp_opt, "temperature")
        return {"loss/actor": float(loss.data), "loss/temperature": float(t_loss.data),
                "alpha": self.alpha, "policy/entropy": -float(np.add.reduce(logp.data) / logp.data.size)}  # np.mean's arithmetic

    # ------------------------------------------------------------------ checkpoints
    def _modules(self):
        mods = {"actor": self.actor, "critic": self.critic, "target_critic": self.target_critic}
        if self.encoder is not None:
            mods["encoder"] = self.encoder
        return mods

    def _optimizers(self):
        return {"critic": self.critic_opt, "actor": self.actor_opt, "temperature": self.temp_opt}

    def state_dict(self):
        """Everything a checkpoint needs, as {name: ndarray}: weights, target critics, log_alpha,
        optimiser moments, counters, the generator state and the config (JSON strings)."""
        d = {}
        for name, m in self._modules().items():
            d.update({f"{name}/{k}": v for k, v in m.state_dict().items()})
        d["log_alpha"] = self.log_alpha.data.copy()
        for name, opt in self._optimizers().items():
            d.update({f"optim/{name}/{k}": v for k, v in _optimizer_state(opt).items()})
        d["counters"] = np.array([self.num_updates, self.num_critic_updates], np.int64)
        d["rng_state"] = np.array([json.dumps(self.rng.bit_generator.state)])
        d["config"] = np.array([json.dumps(dataclasses.asdict(self.config))])
        d["dims"] = np.array([self.obs_dim, self.act_dim], np.int64)
        return d

    def load_state_dict(self, d):
        """Restore a ``state_dict``. Shapes are checked (nn's load_state_dict) before copying."""
        d = dict(d)
        missing = [k for k in ("dims", "log_alpha", "counters", "rng_state") if k not in d]
        if missing:
            raise ValueError(f"RLPDAgent.load_state_dict: the checkpoint lacks {missing}; "
                             f"expected a file written by RLPDAgent.save")
        if tuple(np.asarray(d["dims"]).tolist()) != (self.obs_dim, self.act_dim):
            raise ValueError(f"RLPDAgent.load_state_dict: checkpoint dims {d.get('dims')} differ from "
                             f"(obs_dim, act_dim) = {(self.obs_dim, self.act_dim)}")
        groups = {}
        for name in list(self._modules()) + [f"optim/{o}" for o in self._optimizers()]:
            groups[name] = {k[len(name) + 1:]: v for k, v in d.items() if k.startswith(name + "/")}
        # Check every module first so that a mismatch changes nothing ...
        for name, m in self._modules().items():
            params = m.named_parameters()
            if set(params) != set(groups[name]) or any(np.shape(groups[name][k]) != p.shape for k, p in params.items()):
                raise ValueError(f"RLPDAgent.load_state_dict: the {name} weights do not match this agent "
                                 f"(different sizes or config?)")
        for name, opt in self._optimizers().items():
            saved, mine = groups[f"optim/{name}"], opt.state_dict()
            if set(saved) != set(mine) or any(np.shape(saved[k]) != np.shape(v) for k, v in mine.items()):
                raise ValueError(f"RLPDAgent.load_state_dict: the {name} optimizer state does not match "
                                 f"this agent: {sorted(saved)} of shapes {[np.shape(v) for v in saved.values()]}, "
                                 f"expected {sorted(mine)} of shapes {[np.shape(v) for v in mine.values()]}")
        # ... then copy.
        for name, m in self._modules().items():
            m.load_state_dict(groups[name])
        np.copyto(self.log_alpha.data, d["log_alpha"])
        for name, opt in self._optimizers().items():
            _load_optimizer_state(opt, groups[f"optim/{name}"])
        self.num_updates, self.num_critic_updates = (int(x) for x in d["counters"])
        self.rng.bit_generator.state = json.loads(str(d["rng_state"][0]))

    def save(self, path):
        """Write ``state_dict()`` to the .npz file ``path`` exactly, atomically (no pickle)."""
        nn.write_npz(path, self.state_dict())

    def load(self, path):
        """Load a file written by ``save``."""
        d = nn.read_npz(path, "RLPD agent", "save it again with RLPDAgent.save")
        try:
            self.load_state_dict(d)
        except (KeyError, TypeError, ValueError, IndexError, OverflowError) as e:
            raise ValueError(f"RLPD agent {path}: does not fit this agent ({type(e).__name__}: {e})") from None


def _optimizer_state(opt):
    """{name: array} of an nn.Adam's moments and step count."""
    return {k: np.array(v, copy=True) for k, v in opt.state_dict().items()}


def _load_optimizer_state(opt, state):
    opt.load_state_dict(state)
