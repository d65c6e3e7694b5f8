"""The grasp critic of HIL-SERL (Section 3.3 "Gripper Control", Eq. (3)): DQN for the gripper.

HIL-SERL solves two MDPs on the same observations: RLPD (``minihil/rlpd.py``) learns the
continuous motion (a 6-D twist), and a separate critic learns the *discrete* gripper action
with DQN and a target network. At acting time the policy gives the twist, the grasp critic's
argmax gives the gripper action, and the two are concatenated for the robot.

Reading order: the action set (a product of {open, stay, close} over the grippers), one pure
function per equation (``dqn_target``, ``dqn_loss``, ``grasp_reward``, ``epsilon_greedy``),
``GraspConfig`` (the paper's table values), then ``GraspPolicy`` (what the actor holds: the
motion policy + the grasp critic) and ``GraspAgent`` (what the learner holds: RLPD + the grasp
critic, its target network and its Adam).

Shapes: B batch, D features (``agent.features(obs)``: what the RLPD critics see), K = 3^G
discrete actions for G grippers, A continuous action size.

How the gripper travels through the system: the env's action is (A + G,) float, each gripper's
entry a command -1 (open), 0 (stay) or +1 (close) (thresholded at +-0.5, so a continuous
policy can drive it too: ``--no-grasp-critic``). The buffers keep that executed action and, as
integer columns, ``grasp_action`` (the index in 0..K-1 of what was executed) and
``gripper_changed`` (1 when the executed command changed the gripper's state: a "close" on a
closed gripper changes nothing), so the learner never has to guess either.
"""
import dataclasses
import json

import numpy as np

from minihil import nn

# ====================================== the action set ==========================================

GRIPPER_ACTIONS = ("open", "stay", "close")   # per-gripper index 0, 1, 2
GRIPPER_COMMANDS = np.array([-1.0, 0.0, 1.0], np.float32)   # the env's value for each index
COMMAND_THRESHOLD = 0.5   # env: command <= -0.5 opens, >= 0.5 closes, anything between stays
# The integer columns a gripper task's transitions carry (buffers, actor messages, demos).
GRASP_COLUMNS = {"grasp_action": np.int64, "gripper_changed": np.bool_}


def n_actions(n_grippers):
    """K = 3^G joint discrete actions (paper: 3 for one gripper, 3^2 = 9 for two)."""
    if int(n_grippers) < 1:
        raise ValueError(f"n_grippers must be >= 1, got {n_grippers!r}")
    return 3 ** int(n_grippers)


# HIL-SERL Section 3.3: A_2 is the product of {open, stay, close} over the grippers.
def index_to_gripper_actions(index, n_grippers):
    """Joint index -> per-gripper indices, first gripper most significant (row-major).

    Args: index: int or (...) ints in 0..3^G-1; n_grippers: G.
    Returns: (..., G) int64 in {0, 1, 2} (0 open, 1 stay, 2 close).
    """
    index = np.asarray(index)
    K = n_actions(n_grippers)
    if index.dtype.kind not in "iu" or np.any(index < 0) or np.any(index >= K):
        raise ValueError(f"grasp action index must be an integer in 0..{K - 1} for {n_grippers} "
                         f"gripper(s), got {index!r}")
    powers = 3 ** np.arange(int(n_grippers) - 1, -1, -1)                   # (G,) e.g. [3, 1]
    return (index[..., None] // powers) % 3                                  # (..., G)


def gripper_actions_to_index(per_gripper):
    """The inverse of ``index_to_gripper_actions``: (..., G) ints in {0, 1, 2} -> (...) int64."""
    a = np.asarray(per_gripper)
    if a.ndim < 1 or a.dtype.kind not in "iu" or np.any(a < 0) or np.any(a > 2):
        raise ValueError(f"per-gripper actions must be (..., G) integers in {{0, 1, 2}}, got {per_gripper!r}")
    powers = 3 ** np.arange(a.shape[-1] - 1, -1, -1)                         # (G,)
    return (a * powers).sum(axis=-1).astype(np.int64)                        # (...)


def index_to_commands(index, n_grippers):
    """Joint index (...) -> the env's gripper entries (..., G) float32 in {-1, 0, 1}."""
    return GRIPPER_COMMANDS[index_to_gripper_actions(index, n_grippers)]


def commands_to_index(commands):
    """The env's gripper entries (..., G) (any floats; thresholded at +-0.5 as the env does)
    -> joint index (...) int64. This is how an executed action (the human's, or a continuous
    policy's) is recorded as a discrete one."""
    c = np.asarray(commands, np.float64)
    if c.ndim < 1 or not np.all(np.isfinite(c)):
        raise ValueError(f"gripper commands must be a finite (..., G) array, got {commands!r}")
    per = np.where(c <= -COMMAND_THRESHOLD, 0, np.where(c >= COMMAND_THRESHOLD, 2, 1))
    return gripper_actions_to_index(per)


def gripper_changes(index, n_grippers=1):
    """What a sequence of executed joint indices did to grippers that start open: (T,) bool,
    True where a command changed some gripper's state (open -> closed or back; "stay" and a
    repeated command change nothing). The env reports the same in ``info["gripper_changed"]``;
    this recovers it for recorded episodes that lack it (demo files)."""
    per = index_to_gripper_actions(np.asarray(index), n_grippers)           # (T, G)
    closed = np.zeros(per.shape[1], bool)
    out = np.zeros(per.shape[0], bool)
    for t, a in enumerate(per):
        new = np.where(a == 2, True, np.where(a == 0, False, closed))
        out[t], closed = bool(np.any(new != closed)), new
    return out


# ====================================== the equations ===========================================

# HIL-SERL Eq. (3): y = r + gamma * Q_theta'(s', argmax_a' Q_theta(s', a'))   (double DQN).
def dqn_target(reward, mask, next_q_online, next_q_target, gamma, double=True):
    """The regression target of the grasp critic (no gradients).

    Args:
        reward: (B,) the grasp critic's reward (``grasp_reward``: the task reward + penalty).
        mask: (B,) 0 on a true termination (no bootstrap), 1 otherwise; a time limit keeps 1.
        next_q_online: (B, K) Q_theta(s', .) of the online network.
        next_q_target: (B, K) Q_theta'(s', .) of the target network.
        gamma: discount (the task's).
        double: True (Eq. 3, double DQN): the argmax from the online network, its value from the
            target network. False (plain DQN with a target network): max over the target network,
            which picks and values with the same noisy estimates and so overestimates.
    Returns: y, (B,) float32.
    """
    # BEGIN ASSIGNMENT double-dqn
    if double:
        a_star = np.argmax(next_q_online, axis=1)                           # (B,)
        q_next = np.take_along_axis(next_q_target, a_star[:, None], axis=1)[:, 0]  # (B,)
    else:
        q_next = np.max(next_q_target, axis=1)                               # (B,)
    return (np.asarray(reward) + gamma * np.asarray(mask) * q_next).astype(np.float32)
    # END ASSIGNMENT double-dqn


# HIL-SERL Eq. (3): L(theta) = E[(y - Q_theta(s, a))^2].
def dqn_loss(q, action, y):
    """Mean squared error of the Q-value of the executed discrete action.

    Args: q: Tensor (B, K) Q_theta(s, .); action: (B,) int64 executed indices; y: (B,) target.
    Returns: scalar Tensor.
    """
    q_a = nn.gather(q, np.asarray(action, np.int64)[:, None], axis=1)        # (B, 1)
    return nn.square(q_a.reshape(-1) - y).mean()                             # (B,) -> ()


# HIL-SERL Section 3.3 / official code: a small penalty on gripper actions, in the grasp MDP only.
def grasp_reward(reward, gripper_changed, penalty):
    """r_grasp = r + penalty * [the executed gripper command changed the gripper's state].

    Only the grasp critic sees it (RLPD trains on ``reward``), and only real toggles pay: a
    "close" on a closed gripper, or "stay", costs nothing.
    Args: reward (B,), gripper_changed (B,) 0/1, penalty: float <= 0. Returns (B,) float32.
    """
    return (np.asarray(reward, np.float32)
            + np.float32(penalty) * np.asarray(gripper_changed, np.float32))


def epsilon_schedule(step, start, end, decay_steps):
    """Linear decay of the exploration rate from ``start`` to ``end`` over ``decay_steps`` actor
    steps, then ``end``: float."""
    if decay_steps <= 0:
        return float(end)
    frac = min(max(step, 0) / decay_steps, 1.0)
    return float(start + frac * (end - start))


def epsilon_greedy(q, epsilon, rng):
    """argmax_a Q(s, a) per row; with probability epsilon a uniform random action instead.

    Args: q: (B, K); epsilon: in [0, 1]; rng: np.random.Generator (only drawn from when
    epsilon > 0). Returns: (B,) int64.
    """
    a = np.argmax(q, axis=1).astype(np.int64)                                # (B,)
    if epsilon > 0:
        explore = rng.random(a.shape) < epsilon
        a = np.where(explore, rng.integers(0, q.shape[1], size=a.shape), a)
    return a


# ========================================== config ==============================================

@dataclasses.dataclass
class GraspConfig:
    """Grasp-critic settings. Each default names where it comes from."""

    n_grippers: int = 1
    """G grippers; K = 3^G discrete actions (paper: 3 for one gripper, 9 for two)."""
    hidden_dims: tuple = (256, 256)
    """hidden sizes (HIL-SERL table "USB Grasp-Insertion": "Grasp critic MLP size 256x256")."""
    layer_norm: bool = True
    """LayerNorm after every hidden layer, like the RLPD critics."""
    activation: str = "tanh"
    """hidden activation, like the RLPD critics (official code: LayerNorm + tanh)."""
    lr: float = 3e-4
    """Adam learning rate (HIL-SERL tables: 3e-4)."""
    tau: float = 0.005
    """Polyak rate of the target network: the critics' (RLPD and HIL-SERL code: 0.005)."""
    discount: float = 0.98
    """gamma: the task's (USB grasp-insertion table: 0.98)."""
    double: bool = True
    """Eq. (3) as double DQN (argmax online, value target); False: plain DQN max over the target."""
    penalty: float = -0.02
    """added to the grasp critic's reward on every real gripper toggle (official code: about
    -0.02 to -0.1; the paper: "a small negative penalty")."""
    epsilon_start: float = 0.0
    """epsilon-greedy exploration of the gripper at the first actor step (0: the plain argmax, as
    the official HIL-SERL code acts; a random "open" while carrying drops the part)."""
    epsilon_end: float = 0.0
    """... and after ``epsilon_steps`` actor steps."""
    epsilon_steps: int = 10_000
    """actor steps of the linear decay."""

    def __post_init__(self):
        self.hidden_dims = tuple(int(h) for h in self.hidden_dims)
        n_actions(self.n_grippers)
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"GraspConfig: discount must be in [0, 1], got {self.discount}")
        if not -np.inf < self.penalty <= 0:
            raise ValueError(f"GraspConfig: penalty must be finite and <= 0 (a cost), got {self.penalty}")
        if not 0 < self.lr < np.inf:
            raise ValueError(f"GraspConfig: lr must be positive and finite, got {self.lr}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"GraspConfig: tau (the Polyak rate) must be in (0, 1], got {self.tau}")
        if not self.hidden_dims or min(self.hidden_dims) < 1:
            raise ValueError(f"GraspConfig: hidden_dims must be positive widths, got {self.hidden_dims}")
        for name in ("epsilon_start", "epsilon_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"GraspConfig: {name} must be in [0, 1], got {getattr(self, name)}")


class GraspCritic(nn.Module):
    """Q_theta(s, .): an MLP over the RLPD features with one output per discrete action.
    ``critic(features Tensor (B, D)) -> Tensor (B, K)``."""

    def __init__(self, obs_dim, config, rng):
        self.net = nn.MLP([int(obs_dim), *config.hidden_dims, n_actions(config.n_grippers)], rng,
                          layer_norm=config.layer_norm, activation=config.activation)

    def forward(self, features):
        return self.net(features)                                            # (B, K)


# ========================================== acting ==============================================

class GraspPolicy:
    """What the actor holds for a task with a gripper: the motion policy (an ``rlpd.Policy``)
    and the grasp critic. ``act`` returns the concatenated action (B, A + G) the env takes.

    Args:
        motion: an ``rlpd.Policy`` (the actor's copy) or ``rlpd.RLPDAgent`` (the learner's).
        config: GraspConfig.
        rng: np.random.Generator for the grasp critic's initial weights.
    ``step`` (set by the actor before each action) drives the epsilon schedule.
    """

    def __init__(self, motion, config, rng):
        self.motion, self.grasp_config = motion, config
        self.grasp_critic = GraspCritic(motion.obs_dim, config, rng)
        self.step = 0

    # the attributes the loop reads from a policy
    obs_dim = property(lambda self: self.motion.obs_dim)
    act_dim = property(lambda self: self.motion.act_dim + self.grasp_config.n_grippers)
    encoder = property(lambda self: self.motion.encoder)
    config = property(lambda self: self.motion.config)

    def features(self, obs):
        return self.motion.features(obs)

    def grasp_q(self, obs_features):
        """Q_theta(s, .) for a batch: (B, K) array (no gradients)."""
        with nn.no_grad():
            return self.grasp_critic(self.motion.features(obs_features)).data

    def act(self, obs_features, rng=None, deterministic=False):
        """(B, A + G) float32: the policy's twist, then the gripper commands of the grasp critic's
        argmax (epsilon-greedy unless ``deterministic``). One observation (D,) gives (A + G,)."""
        single = self.motion.encoder is None and np.ndim(obs_features) == 1
        x = np.asarray(obs_features, np.float32)[None] if single else obs_features
        a = self.motion.act(x, rng, deterministic)                           # (B, A)
        rng = self.motion.rng if rng is None else rng
        cfg = self.grasp_config
        eps = 0.0 if deterministic else epsilon_schedule(self.step, cfg.epsilon_start,
                                                         cfg.epsilon_end, cfg.epsilon_steps)
        k = epsilon_greedy(self.grasp_q(x), eps, rng)                        # (B,)
        out = np.concatenate([a, index_to_commands(k, cfg.n_grippers)], axis=1)  # (B, A + G)
        return out[0] if single else out

    def actor_params(self):
        """The motion policy's snapshot plus ``grasp/<name>``: the actor's copy needs the critic."""
        d = self.motion.actor_params()
        d.update({f"grasp/{k}": v for k, v in self.grasp_critic.state_dict().items()})
        return d

    def load_actor_params(self, params):
        grasp = {k[len("grasp/"):]: v for k, v in params.items() if k.startswith("grasp/")}
        mine = self.grasp_critic.named_parameters()
        if set(grasp) != set(mine) or any(np.shape(grasp[k]) != p.shape for k, p in mine.items()):
            raise ValueError("load_actor_params: the snapshot's grasp critic weights do not fit this "
                             "policy (no grasp critic in the run, or other sizes?)")
        self.motion.load_actor_params({k: v for k, v in params.items() if not k.startswith("grasp/")})
        self.grasp_critic.load_state_dict(grasp)


# ========================================== learning ============================================

class GraspAgent(GraspPolicy):
    """RLPD for the motion and DQN for the gripper, on the same batch (the learner's agent).

    ``update(batch)`` runs RLPD's update on the continuous part of ``action`` with the task
    reward, then one grasp-critic step per RLPD critic step (on the same strided minibatches),
    each followed by the Polyak update of the grasp target network (the critics' tau).
    The batch needs ``grasp_action`` (B,) int and ``gripper_changed`` (B,) 0/1 besides RLPD's keys.
    The features are RLPD's (``motion.features``), detached: the encoder is trained by RLPD's
    critic loss only.
    """

    def __init__(self, motion, config, rng):
        super().__init__(motion, config, rng)
        self.target_grasp_critic = GraspCritic(motion.obs_dim, config, rng)
        self.target_grasp_critic.load_state_dict(self.grasp_critic.state_dict())
        self.grasp_opt = nn.Adam(self.grasp_critic.parameters(), lr=config.lr)
        self.num_grasp_updates = 0

    rows_per_update = property(lambda self: self.motion.rows_per_update)

    def _grasp_step(self, obs, next_obs, action, reward, mask, changed):
        cfg = self.grasp_config
        # ---- ALGO LOGIC: Eq. (3) target with the target network, no gradients ----
        with nn.no_grad():
            f = self.motion.features(obs)
            f_next = self.motion.features(next_obs)
            next_online = self.grasp_critic(f_next).data                     # (B, K)
            next_target = self.target_grasp_critic(f_next).data              # (B, K)
        r = grasp_reward(reward, changed, cfg.penalty)                       # (B,)
        y = dqn_target(r, mask, next_online, next_target, cfg.discount, cfg.double)
        q = self.grasp_critic(nn.Tensor(f.data))                             # (B, K)
        loss = dqn_loss(q, action, y)
        # ---- plumbing: guard, step, Polyak ----
        if not np.isfinite(loss.data):
            from minihil.rlpd import NonFiniteLossError
            raise NonFiniteLossError(f"grasp critic: the loss is {float(loss.data)}; no weights were changed")
        self.grasp_opt.zero_grad()
        loss.backward()
        self.grasp_opt.step()
        nn.polyak_update(self.target_grasp_critic, self.grasp_critic, cfg.tau)
        self.num_grasp_updates += 1
        return {"loss/grasp": float(loss.data), "grasp/q_mean": float(q.data.mean())}

    def update(self, batch):
        """RLPD's update (Eq. 1-2) on the twist, then the grasp critic's (Eq. 3): dict of floats."""
        A, K = self.motion.act_dim, n_actions(self.grasp_config.n_grippers)
        for key in ("grasp_action", "gripper_changed"):
            if key not in batch:
                raise ValueError(f"GraspAgent.update: batch lacks {key!r}; it has {sorted(batch)}")
        action = np.asarray(batch["action"], np.float32)
        ga = np.asarray(batch["grasp_action"])
        if ga.shape != action.shape[:1] or ga.dtype.kind not in "iu" or np.any(ga < 0) or np.any(ga >= K):
            raise ValueError(f"GraspAgent.update: grasp_action must be ({action.shape[0]},) integers in "
                             f"0..{K - 1}, got shape {ga.shape} dtype {ga.dtype}")
        metrics = self.motion.update({**batch, "action": action[:, :A]})
        R = self.motion.config.critic_actor_ratio
        for k in range(R):
            rows = slice(k, None, R)
            sub = {key: (self.motion._rows(batch[key], rows)) for key in ("obs", "next_obs")}
            metrics.update(self._grasp_step(sub["obs"], sub["next_obs"], ga[rows],
                                            np.asarray(batch["reward"])[rows], np.asarray(batch["mask"])[rows],
                                            np.asarray(batch["gripper_changed"])[rows]))
        return metrics

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self):
        d = self.motion.state_dict()
        d.update({f"grasp/{k}": v for k, v in self.grasp_critic.state_dict().items()})
        d.update({f"grasp_target/{k}": v for k, v in self.target_grasp_critic.state_dict().items()})
        d.update({f"grasp_optim/{k}": v for k, v in self.grasp_opt.state_dict().items()})
        d["grasp_counters"] = np.array([self.num_grasp_updates], np.int64)
        d["grasp_config"] = np.array([json.dumps(dataclasses.asdict(self.grasp_config))])
        return d

    def load_state_dict(self, d):
        groups = {p: {k[len(p) + 1:]: v for k, v in d.items() if k.startswith(p + "/")}
                  for p in ("grasp", "grasp_target", "grasp_optim")}
        if "grasp_counters" not in d:
            raise ValueError("GraspAgent.load_state_dict: the checkpoint has no grasp critic "
                             "(made with --no-grasp-critic?)")
        for name, module in (("grasp", self.grasp_critic), ("grasp_target", self.target_grasp_critic)):
            mine = module.named_parameters()
            if set(groups[name]) != set(mine) or any(np.shape(groups[name][k]) != p.shape for k, p in mine.items()):
                raise ValueError(f"GraspAgent.load_state_dict: the {name} weights do not fit this agent")
        self.motion.load_state_dict({k: v for k, v in d.items() if not k.startswith("grasp")})
        self.grasp_critic.load_state_dict(groups["grasp"])
        self.target_grasp_critic.load_state_dict(groups["grasp_target"])
        self.grasp_opt.load_state_dict(groups["grasp_optim"])
        self.num_grasp_updates = int(d["grasp_counters"][0])
