"""The parts of one training run, built from the other layers (HIL-SERL Fig. 2: env, human,
buffers, agent, actor, learner), and a finished run's policy read back (``load_policy``).

Everything the loop (``minihil.loop``) needs from env, human, buffers and agent goes through these
few functions; ``build_run`` puts them together into a ``Run``. Nothing here steps an env or
updates an agent.
"""
import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from minihil import runfolder
from minihil.runfolder import CHECKPOINT, POLICY
from minihil.settings import TrainConfig, load_run_config


STREAMS = ("env", "demo", "human", "agent", "policy", "sample", "bc", "crop")  # append only: a
# SeedSequence child depends on its index alone, so a new stream leaves the others unchanged


def make_rngs(seed: int) -> dict:
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children)}


def rng_states(rngs: dict) -> dict:
    return {name: rng.bit_generator.state for name, rng in rngs.items()}


def set_rng_states(rngs: dict, states: dict) -> None:
    """Restore every stream (``runfolder.read_state`` has checked each saved state)."""
    for name, rng in rngs.items():
        rng.bit_generator.state = states[name]



# ----------------------------------------------------------------------------------------------
# The parts.

def reward_module():
    """``minihil.reward`` (the learned reward: ``make_pixel_env``, ``fingerprint``), imported when a
    pixel run needs it."""
    from minihil import reward
    return reward


def make_env(cfg: TrainConfig, evaluation: bool = False):
    """The training env (with ``cfg.reward``), or with ``evaluation`` the ground-truth one."""
    if cfg.obs == "pixels":  # cameras arrive as backbone codes (32, 16, 16) uint8, or images (64, 64, 3)
        return reward_module().make_pixel_env(cfg.task, reward="env" if evaluation else cfg.reward,
                                              codes=cfg.augment != "pixels")
    from minihil import env as env_lib
    return env_lib.make(cfg.task, obs=cfg.obs)


def make_expert(cfg: TrainConfig, rng):
    from minihil import human as human_lib
    kwargs = {} if cfg.expert_skill is None else {"skill": cfg.expert_skill}
    return human_lib.make_expert(cfg.task, rng=rng, **kwargs)


def make_human(cfg: TrainConfig, rngs, env=None):
    from minihil.hil import InterventionSchedule, NoHuman, ScriptedHuman
    if cfg.human == "none":
        return NoHuman()
    if cfg.human in ("keyboard", "spacemouse"):  # a person, in the MuJoCo viewer (minihil.teleop)
        from minihil import teleop
        run_dir = cfg.resume or cfg.out  # (named in the message when the person's viewer closes)
        if cfg.human == "spacemouse":
            return teleop.SpaceMouseHuman(env, cfg.task, speed=cfg.human_speed, viewer=teleop.Viewer(env),
                                          run_dir=run_dir)
        return teleop.KeyboardHuman(env, cfg.task, speed=cfg.human_speed, run_dir=run_dir)
    schedule = InterventionSchedule(p_start=cfg.itv_p_start, max_steps=cfg.itv_max_steps,
                                    max_per_episode=cfg.itv_max_per_episode,
                                    off_course=cfg.itv_off_course, fade_steps=cfg.itv_fade_steps,
                                    count=cfg.itv_count)
    return ScriptedHuman(make_expert(cfg, rngs["human"]), schedule)


def policy_keys(observation_space: dict, obs_mode: str) -> list:
    """Observation entries the policy sees (and the buffers store): every entry with pixels (camera
    codes + proprioception, read by the PixelEncoder), every float vector with state."""
    from minihil import encoders
    if obs_mode == "pixels":
        return sorted(observation_space)
    return encoders.state_keys(observation_space)


def make_featurize(obs_mode: str, keys: list):
    """A batch ``{k: (B, ...)}`` -> what the agent takes: (B, D) float32 for state; for pixels the
    dict itself (the agent's PixelEncoder reads the uint8 codes and crops them on updates)."""
    from minihil import encoders
    if obs_mode == "pixels":
        return lambda obs: {k: obs[k] for k in keys}
    return lambda obs: np.asarray(encoders.flatten_obs(obs, keys), dtype=np.float32)


def agent_config(cfg: TrainConfig):
    """RLPD settings: the paper's for the task, with any command-line overrides applied."""
    from minihil import rlpd
    config = rlpd.RLPDConfig.for_task(cfg.task)
    overrides = {"batch_size": cfg.batch_size, "num_qs": cfg.num_qs, "num_min_qs": cfg.num_min_qs}
    if cfg.hidden is not None:
        overrides["hidden_dims"] = (cfg.hidden, cfg.hidden)
    return dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})


def grasp_config(cfg: TrainConfig, env):
    """The grasp critic's settings (``dqn.GraspConfig``) for a task with a gripper run with
    ``--grasp-critic``, else None (no gripper, or the gripper as a continuous RLPD dimension)."""
    from minihil import dqn, rlpd
    n = int(getattr(env, "n_grippers", 0))
    if not n or not cfg.grasp_critic or cfg.algo != "rlpd":
        return None
    config = agent_config(cfg)
    end = min(0.01, cfg.grasp_epsilon)
    return dqn.GraspConfig(n_grippers=n, discount=rlpd.TASK_DISCOUNTS[cfg.task], tau=config.tau,
                           penalty=cfg.grasp_penalty, epsilon_start=cfg.grasp_epsilon, epsilon_end=end,
                           hidden_dims=config.hidden_dims)


def make_agent(env, keys: list, obs_mode: str, config, rng, crop_rng=None, policy_only=False, grasp=None):
    """An RLPDAgent (the learner's), or with ``policy_only`` an ``rlpd.Policy`` (the actor's copy:
    the actor network alone, its weights from snapshots). With pixels either owns a PixelEncoder
    (Section 3.3) on the env's backbone, cropping on every update when ``crop_rng`` is given (the
    learner's) and never without (the actor's). With ``grasp`` (a ``dqn.GraspConfig``) RLPD gets
    the continuous part of the action and a grasp critic is added (``dqn.GraspAgent``, or for the
    actor ``dqn.GraspPolicy``): the policy's twist, then the critic's argmax (Section 3.3)."""
    from minihil import dqn, encoders, rlpd
    act_dim = env.action_space.shape[0] - (grasp.n_grippers if grasp is not None else 0)
    cls = rlpd.Policy if policy_only else rlpd.RLPDAgent
    if obs_mode == "pixels":
        enc = make_pixel_encoder(env, rng, crop_rng)
        motion = cls(enc.feature_dim, act_dim, config, rng, encoder=enc)
    else:
        motion = cls(encoders.obs_dim(env.observation_space, keys), act_dim, config, rng)
    if grasp is None:
        return motion
    return (dqn.GraspPolicy if policy_only else dqn.GraspAgent)(motion, grasp, rng)


def make_pixel_encoder(env, rng, crop_rng=None):
    """The policy's image encoder (Section 3.3) for a pixel env, on its backbone: RLPD's and BC's."""
    from minihil import vision
    backbone = getattr(env, "backbone", None)  # CachedFeaturesEnv's; images: the shipped one
    return vision.PixelEncoder(env.observation_space, rng, backbone=backbone, augment_rng=crop_rng)


def make_buffer(capacity: int, observation_space: dict, keys: list, act_dim: int, extras=None, n_grippers=0):
    from minihil.buffers import ReplayBuffer
    return ReplayBuffer(capacity, {k: observation_space[k] for k in keys}, act_dim, extras=extras,
                        extras_rule=grasp_rule(n_grippers) if extras and n_grippers else None)


def grasp_rule(n_grippers: int):
    """The gripper columns' law for ``ReplayBuffer(extras_rule=...)``: every ``grasp_action`` is one
    of the K = 3^G joint indices and is the index of the action's last G (gripper) entries,
    ``dqn.commands_to_index``, as the actor records it; else the first bad row as text."""
    from minihil import dqn
    G, K = int(n_grippers), dqn.n_actions(n_grippers)

    def rule(action, extra):  # action (N, A), extra {name: (N,)}
        g = extra.get("grasp_action")
        if g is None:
            return None
        out = (g < 0) | (g >= K)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            return f"grasp_action of row {i} is {int(g[i])}, expected 0..{K - 1} (one of the {K} gripper actions)"
        want = dqn.commands_to_index(action[:, -G:])
        wrong = g != want
        if wrong.any():
            i = int(np.flatnonzero(wrong)[0])
            return (f"grasp_action of row {i} is {int(g[i])}, but that row's gripper entries "
                    f"{np.round(action[i, -G:], 3).tolist()} are the gripper action {int(want[i])} "
                    f"(dqn.commands_to_index); the two must agree")
        return None
    return rule


def buffer_extras(env):
    """The integer columns a task's transitions carry: the gripper's (``dqn.GRASP_COLUMNS``) or none."""
    from minihil import dqn
    return dict(dqn.GRASP_COLUMNS) if getattr(env, "n_grippers", 0) else None


def only(obs: dict, keys: list) -> dict:
    return {k: obs[k] for k in keys}



# ----------------------------------------------------------------------------------------------
# One run: everything it is made of.

@dataclass
class Run:
    """Everything one training run is made of (built by ``build_run``)."""
    cfg: TrainConfig
    dir: str
    env: object
    keys: list
    featurize: object
    rngs: dict
    learner: object = None
    actor: object = None
    log: object = None
    counters: dict = None
    snapshot: dict = None  # the ParamSnapshot the actor holds (saved with checkpoints)
    clock: float = 0.0  # time.time() at which this process started the run
    learner_log: object = None  # learner.csv (metrics.LearnerLog)
    capacity: int = 0  # transitions each buffer keeps
    transport: dict = None  # --processes: actor id -> the last of its batches in the buffers (saved with checkpoints)
    after_checkpoint: object = None  # called once after the next checkpoint is saved (runner: a resume's folder changes)


def build_run(cfg: TrainConfig, clock: float) -> Run:
    from minihil.actor import Actor
    from minihil.buffers import sample_symmetric
    from minihil.learner import Learner
    from minihil.metrics import EpisodeLog, LearnerLog, learner_columns

    env = make_env(cfg)
    keys = policy_keys(env.observation_space, cfg.obs)
    run = Run(cfg, cfg.resume or cfg.out, env, keys, make_featurize(cfg.obs, keys),
              make_rngs(cfg.seed), clock=clock)
    act_dim = env.action_space.shape[0]
    if cfg.demos_from:  # the whole file checked now, before the run folder is written (bc too)
        from minihil.demos import load_demos
        demo_room = load_demos(cfg.demos_from, task=cfg.task, action_dim=act_dim)[1]["transitions"]
    else:
        demo_room = env.max_steps * cfg.demos
    if cfg.algo == "bc":
        return run
    agent_cfg = agent_config(cfg)
    capacity = cfg.buffer_capacity or (cfg.steps + demo_room + 1000)
    check_memory(capacity, {k: env.observation_space[k] for k in keys}, act_dim)
    run.capacity = capacity
    n_grip = int(getattr(env, "n_grippers", 0))
    demo_buffer = make_buffer(capacity, env.observation_space, keys, act_dim, buffer_extras(env), n_grip)
    rl_buffer = make_buffer(capacity, env.observation_space, keys, act_dim, buffer_extras(env), n_grip)
    crop_rng = run.rngs["crop"] if cfg.augment != "none" else None
    grasp = grasp_config(cfg, env)
    agent = make_agent(env, keys, cfg.obs, agent_cfg, run.rngs["agent"], crop_rng=crop_rng, grasp=grasp)
    run.learner = Learner(agent, demo_buffer, rl_buffer, run.featurize, sample_symmetric,
                          run.rngs["sample"],  # batches of agent.rows_per_update rows
                          max_episode_steps=env.max_steps)
    # The actor's policy copy (an rlpd.Policy: no critics) gets its weights only from snapshots;
    # its own init is irrelevant, and it never crops (no crop_rng).
    policy_copy = make_agent(env, keys, cfg.obs, agent_cfg, np.random.default_rng(0), policy_only=True,
                             grasp=grasp)
    run.actor = Actor(env, make_human(cfg, run.rngs, env), policy_copy, run.featurize, keys, run.rngs,
                      random_steps=cfg.random_steps)
    run.log = EpisodeLog(os.path.join(run.dir, runfolder.METRICS), dt=env.dt)
    run.learner_log = LearnerLog(os.path.join(run.dir, runfolder.LEARNER), learner_columns(grasp is not None))
    return run


def check_memory(capacity: int, spaces: dict, act_dim: int, limit: int | None = None) -> None:
    """Refuse a budget whose two replay buffers would not fit in this machine's memory, before
    allocating them (``--steps 1e11`` would ask for terabytes). Per buffer: ``capacity`` transitions
    (action, reward, mask, done, two frame indices) and ``capacity * 1.25`` frames."""
    frame = sum(int(np.prod(b.shape)) * np.dtype(b.dtype).itemsize for b in spaces.values())
    need = 2 * (capacity * (4 * act_dim + 4 + 4 + 1 + 1 + 16) + (capacity + capacity // 4 + 2) * frame)
    if limit is None:
        try:
            limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            return  # (no way to ask this OS: let the allocation decide)
    if need > limit:
        raise ValueError(f"--steps / --buffer-capacity: the two replay buffers of {capacity:,} transitions "
                         f"each would need {need / 2**30:,.1f} GiB, more than this machine's "
                         f"{limit / 2**30:,.1f} GiB of memory; lower --steps or set a smaller --buffer-capacity")



# ----------------------------------------------------------------------------------------------
# A run's policy, read back from its folder.

_load_npz = runfolder.load_npz  # (the old name, kept for callers)


def load_policy(run_dir: str) -> tuple:
    """A run's policy, to roll out elsewhere (e.g. ``python -m minihil.classifier --hard-policy``):
    the final one (``policy.npz``, the policy eval.json measured) when training has finished,
    else (still training, or a run from before policy.npz existed) the latest checkpoint's. Returns ``(act, cfg)``: ``act(obs, rng=None)`` maps one
    observation of ``make_env(cfg)``'s kind to an action (A,), sampled with ``rng``, the mean
    without (the observation and rng checked first: ``check_observation``); ``cfg`` is the run's
    TrainConfig. Raises ValueError when run_dir is not a run folder or its files cannot be read."""
    cfg = load_run_config(run_dir)
    if cfg.algo != "rlpd":
        raise ValueError(f"{run_dir}: a {cfg.algo} run has no RLPD policy checkpoint")
    from minihil.actor import unpack_obs, unpack_params
    final = os.path.join(run_dir, POLICY)
    if os.path.exists(final):
        snapshot = _load_npz(final)
    else:
        ckpt = os.path.join(run_dir, CHECKPOINT)
        ckpt = ckpt if os.path.isdir(ckpt) else ckpt + ".old"
        actor_file = os.path.join(ckpt, "actor.npz")
        if not os.path.exists(actor_file):
            raise ValueError(f"{run_dir}: neither {POLICY} nor {CHECKPOINT}/actor.npz there to load a policy from")
        snapshot = unpack_obs("snapshot", _load_npz(actor_file))
    if "version" not in snapshot:
        raise ValueError(f"{run_dir}: its policy file holds no policy snapshot (no 'version' entry)")
    env = make_env(cfg, evaluation=True)  # only for the spaces (and the backbone with pixels)
    space = env.observation_space
    keys = policy_keys(space, cfg.obs)
    agent = make_agent(env, keys, cfg.obs, agent_config(cfg), np.random.default_rng(0), policy_only=True,
                       grasp=grasp_config(cfg, env))
    env.close()
    _, params = unpack_params(snapshot)
    try:
        agent.load_actor_params(params)
    except (KeyError, ValueError) as e:
        raise ValueError(f"{run_dir}: its policy does not fit the run's settings ({e})") from None
    featurize = make_featurize(cfg.obs, keys)

    def act(obs, rng=None):
        batch = {k: v[None] for k, v in check_observation(obs, space, keys, rng, f"the policy of {run_dir}").items()}
        return np.asarray(agent.act(featurize(batch), rng, rng is None), dtype=np.float32)[0]

    return act, cfg


def check_observation(obs, space: dict, keys: list, rng=None, who: str = "act") -> dict:
    """One observation of ``space`` (the env's observation_space), as the policy reads it:
    ``{key: array}`` for ``keys``, each of its Box's shape, real numbers and finite (not against
    the Box's bounds, which the simulator's own readings can leave: gripper_pos did in
    benchmarks/bench_grasp.py's probe);
    ``rng`` None or an np.random.Generator. TypeError for a wrong type, ValueError for a wrong
    value, each naming the key and what is expected (``who``: the caller, for the messages)."""
    if rng is not None and not isinstance(rng, np.random.Generator):
        raise TypeError(f"{who}: rng must be None (the mean action) or an np.random.Generator, "
                        f"got {type(rng).__name__}")
    if not hasattr(obs, "keys") or not hasattr(obs, "__getitem__"):
        raise TypeError(f"{who}: obs must be a dict of arrays {{{', '.join(keys)}}} (one observation of the "
                        f"run's env, as env.reset and env.step return it), got {type(obs).__name__}")
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(f"{who}: obs lacks {missing}; the policy reads {keys} (an observation of another "
                         f"task or --obs?)")
    out = {}
    for k in keys:
        box, x = space[k], np.asarray(obs[k])
        if x.dtype.kind not in "fiu":
            raise TypeError(f"{who}: obs[{k!r}] must hold real numbers ({box.dtype.name}), got dtype {x.dtype}")
        if x.shape != box.shape:
            raise ValueError(f"{who}: obs[{k!r}] has shape {x.shape}, expected {box.shape} (one observation, "
                             f"no batch axis)")
        if not np.isfinite(x).all():
            raise ValueError(f"{who}: obs[{k!r}] holds NaN or inf")
        out[k] = x
    return out

