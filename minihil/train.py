"""``python -m minihil.train``: HIL-SERL's training loop (Sections 3.1-3.4, Fig. 2), in one process.

    python -m minihil.train --task flip                    # the paper's system: cameras + learned reward
    python -m minihil.train --task insert --obs state --seed 0
    python -m minihil.train --task flip --algo bc          # the BC baseline on the same demos (pixels)
    python -m minihil.train --resume runs/<folder>         # continue from its checkpoint

By default the policy sees the wrist and side cameras (as backbone codes, ``vision.CachedFeaturesEnv``)
and proprioception, and the reward is the task's learned classifier (``classifier.make_pixel_env``;
Sections 3.3 and 3.5); the simulator's ground truth only judges the evaluation.

1. Collect ``demos`` SUCCESSFUL episodes of the scripted expert into the demo buffer.
2. Loop: the actor runs the env (with the human, Section 3.4) and sends a TransitionBatch; the
   learner routes it (interventions to both buffers), runs ``utd`` RLPD updates per transition,
   and every ``sync_every`` steps sends a ParamSnapshot back to the actor.
3. Evaluate the final policy alone on ``eval_trials`` fresh seeds, by ground truth.

The run folder holds config.json, metrics.csv (see ``minihil.metrics`` for each column),
learning_curves.png, eval.json, rollout.gif, policy.npz (the final policy, ``load_policy``) and
checkpoint/ (what ``--resume`` needs).
"""
import argparse
import contextlib
import dataclasses
import json
import os
import shlex
import shutil
import sys
import time
import typing
from dataclasses import dataclass

# One BLAS thread unless the user chose: on this shared 2-core machine one RLPD update took
# 148 ms with one OpenBLAS thread and 2453 ms with the default two (threads spin while the env
# and other jobs hold the cores). Effective only when numpy is not imported yet, as with -m.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402  (after the thread setting)

from minihil import cli  # noqa: E402
from minihil.actor import EVAL_SEED_BASE  # noqa: E402  (evaluation seeds are EVAL_SEED_BASE + i)

# "Total number of RL transitions" in the HIL-SERL appendix tables ("Policy training details for
# the object flipping task" / "... for the RAM insertion task"): the online budget per task.
PAPER_STEPS = {"flip": 25_000, "insert": 32_000, "pick_insert": 50_000}  # pick_insert: "USB Grasp-Insertion"
# Section 3.4 and the task descriptions: the toss cannot be corrected mid-air, so flip learns
# from the 20 demonstrations alone; insert gets scripted interventions as well.
PAPER_HUMAN = {"flip": "none", "insert": "scripted", "pick_insert": "scripted"}
# Defaults that depend on the observations: (state, pixels). See the TrainConfig fields.
OBS_DEFAULTS = {"reward": ("env", "classifier"), "utd": (1.0, 0.5), "num_qs": (None, 2)}


@dataclass
class TrainConfig:
    """Settings of one training run (``None`` means: the paper's value for the task)."""
    task: str = "flip"
    """task to learn: flip, insert or pick_insert (grasp a free part, insert it, release: the gripper task)"""
    obs: str = "pixels"
    """observations: pixels (wrist and side cameras + proprioception, the paper's) or state (proprioception + object pose)"""
    reward: typing.Optional[str] = None
    """training reward: classifier (the task's learned reward classifier; needs pixels) or env (the simulator's ground truth); default classifier with pixels, env with state. Evaluation always uses the ground truth"""
    algo: str = "rlpd"
    """rlpd (HIL-SERL) or bc (behaviour cloning on the same demos, the baseline; from pixels it trains the same image encoder as RLPD's)"""
    seed: int = 0
    """seed of every random stream (env, demos, human, agent, actor sampling, batch sampling)"""
    steps: typing.Optional[int] = None
    """online env transitions (interventions included); default the paper's: flip 25000, insert 32000"""
    demos: int = 20
    """successful expert demonstrations put in the demo buffer before training"""
    human: typing.Optional[str] = None
    """who may intervene: scripted or none; default none for flip, scripted for insert"""
    expert_skill: typing.Optional[float] = None
    """skill of the scripted expert (demos and interventions); default the expert's own"""
    out: typing.Optional[str] = None
    """run folder; default runs/<task>-<obs>-<algo>-seed<seed>-<time>"""
    resume: typing.Optional[str] = None
    """run folder to continue from its checkpoint (settings are taken from its config.json)"""
    eval_trials: int = 100
    """evaluation episodes after training, on seeds never used in training"""
    utd: typing.Optional[float] = None
    """update-to-data ratio: agent updates per online transition (each is critic_actor_ratio critic steps); may be fractional. Default 1.0 with state; 0.5 with pixels, where an update costs far more (6000 pixel transitions of flip at utd 0.5 took 18 minutes on this 2-core machine, README Figures)"""
    learning_starts: int = 100
    """online transitions before the first update"""
    random_steps: int = 0
    """first online steps taken uniformly at random (0: the demos seed exploration)"""
    batch_size: typing.Optional[int] = None
    """transitions per update, half demo half RL; default RLPDConfig's (256)"""
    augment: str = "codes"
    """random crop of the camera views on every update (pixels): codes (shift the cached backbone feature map by up to one cell, i.e. 4 px: cheap, the default), pixels (the paper's crop of the images with 4-px edge padding, then the frozen backbone on every batch: a flip run took 6x the wall time, README Figures; the buffers then hold images), none (no augmentation)"""
    num_qs: typing.Optional[int] = None
    """critics in the ensemble; default RLPDConfig's 10 (RLPD) with state, 2 with pixels, the ensemble of the official HIL-SERL code, so that a pixel run fits a laptop CPU"""
    hidden: typing.Optional[int] = None
    """width of the two hidden layers of actor and critics; default RLPDConfig's (256)"""
    buffer_capacity: typing.Optional[int] = None
    """transitions each buffer keeps; default steps + demo transitions (keep everything)"""
    send_every: int = 10
    """most transitions per actor message (a message never spans two episodes)"""
    sync_every: int = 10
    """online transitions between parameter snapshots sent to the actor"""
    itv_p_start: float = 0.1
    """scripted human: takeover chance per off-course step at running success 0"""
    itv_max_steps: int = 10
    """scripted human: N, the longest takeover in steps"""
    itv_max_per_episode: int = 20
    """scripted human: cap on intervened steps per episode"""
    itv_off_course: float = 0.25
    """scripted human: RMS action gap to the expert that counts as off course"""
    bc_steps: int = 2000
    """--algo bc: gradient steps on the demos"""
    checkpoint_every: int = 5000
    """online transitions between checkpoints (taken at the next episode end)"""
    log_every: int = 1000
    """online transitions between progress lines"""
    gif: bool = True
    """save rollout.gif of the first evaluation episode"""
    grasp_critic: bool = True
    """tasks with a gripper (pick_insert): learn the gripper action with the grasp critic (DQN, Eq. 3, minihil/dqn.py); --no-grasp-critic makes it one more continuous RLPD dimension, thresholded at +-0.5 by the env"""
    grasp_epsilon: float = 0.0
    """grasp critic: epsilon-greedy rate of the gripper action at the first step, decaying linearly to min(0.01, this) over 10000 actor steps. Default 0: the plain argmax, as the official HIL-SERL code acts (exploration of the gripper comes from demos and interventions); a random "open" during a carry drops the part (at 0.1, two carries in three of 30 steps would)"""
    grasp_penalty: float = -0.02
    """grasp critic: reward added (to its own reward only) on every step whose gripper command changed the gripper's state"""


# ----------------------------------------------------------------------------------------------
# Command line: argparse built from the dataclass (minihil.cli), so --help lists every field and
# its default.

field_docs = cli.field_docs  # (the name train.field_docs is kept for older callers)

CHOICES = {"task": ("flip", "insert", "pick_insert"), "obs": ("pixels", "state"), "algo": ("rlpd", "bc"),
           "human": ("scripted", "none"), "reward": ("classifier", "env"), "augment": ("codes", "pixels", "none")}


def build_parser(suppress_defaults: bool = False) -> argparse.ArgumentParser:
    """The parser of ``TrainConfig``; with ``suppress_defaults`` only given flags appear."""
    return cli.dataclass_parser(TrainConfig, prog="python -m minihil.train",
                                description=__doc__.split("\n")[0], choices=CHOICES,
                                suppress_defaults=suppress_defaults)


def parse_args(argv=None) -> tuple:
    """``(TrainConfig, set of the field names given on the command line)``."""
    args = build_parser().parse_args(argv)
    given = set(vars(build_parser(suppress_defaults=True).parse_args(argv)))
    return TrainConfig(**vars(args)), given


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill the ``None`` settings with the paper's per-task (and per-observation) values; check the rest."""
    if cfg.task not in PAPER_STEPS:
        raise ValueError(f"unknown task {cfg.task!r}; known tasks: {sorted(PAPER_STEPS)}")
    for name, value in (("steps", cfg.steps), ("demos", cfg.demos), ("eval_trials", cfg.eval_trials),
                        ("send_every", cfg.send_every), ("sync_every", cfg.sync_every)):
        if value is not None and value < (0 if name in ("demos", "eval_trials", "steps") else 1):
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if cfg.obs not in ("state", "pixels"):
        raise ValueError(f"--obs must be pixels or state, got {cfg.obs!r}")
    if cfg.augment not in CHOICES["augment"]:
        raise ValueError(f"--augment must be one of {', '.join(CHOICES['augment'])}, got {cfg.augment!r}")
    if cfg.augment != "codes" and cfg.obs != "pixels":
        raise ValueError(f"--augment {cfg.augment} crops camera views; it needs --obs pixels")
    if cfg.utd is not None and cfg.utd <= 0:
        raise ValueError(f"--utd must be positive, got {cfg.utd}")
    if not 0.0 <= cfg.grasp_epsilon <= 1.0:
        raise ValueError(f"--grasp-epsilon is a probability, in [0, 1]; got {cfg.grasp_epsilon}")
    if not cfg.grasp_penalty <= 0.0:
        raise ValueError(f"--grasp-penalty is a cost added to the grasp critic's reward, <= 0; got {cfg.grasp_penalty}")
    pixels = cfg.obs == "pixels"
    by_obs = {name: (getattr(cfg, name) if getattr(cfg, name) is not None else values[pixels])
              for name, values in OBS_DEFAULTS.items()}
    if by_obs["reward"] == "classifier" and not pixels:
        raise ValueError("--reward classifier needs --obs pixels (the classifier reads camera images); "
                         "with --obs state use --reward env")
    steps = PAPER_STEPS[cfg.task] if cfg.steps is None else cfg.steps
    human = PAPER_HUMAN[cfg.task] if cfg.human is None else cfg.human
    out = cfg.out or os.path.join(
        "runs", f"{cfg.task}-{cfg.obs}-{cfg.algo}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    return dataclasses.replace(cfg, steps=steps, human=human, out=out, **by_obs)


# ----------------------------------------------------------------------------------------------
# Random streams: one Generator per consumer, all from --seed, so nothing shares a stream.

STREAMS = ("env", "demo", "human", "agent", "policy", "sample", "bc", "crop")  # append only: a
# SeedSequence child depends on its index alone, so a new stream leaves the others unchanged


def make_rngs(seed: int) -> dict:
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {name: np.random.default_rng(child) for name, child in zip(STREAMS, children)}


def rng_states(rngs: dict) -> dict:
    return {name: rng.bit_generator.state for name, rng in rngs.items()}


def set_rng_states(rngs: dict, states: dict) -> None:
    for name, rng in rngs.items():
        rng.bit_generator.state = states[name]


# ----------------------------------------------------------------------------------------------
# The parts, built from the other layers. Everything the loop needs from env, human, buffers and
# agent goes through these few functions.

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


def make_human(cfg: TrainConfig, rngs):
    from minihil.hil import InterventionSchedule, NoHuman, ScriptedHuman
    if cfg.human == "none":
        return NoHuman()
    schedule = InterventionSchedule(p_start=cfg.itv_p_start, max_steps=cfg.itv_max_steps,
                                    max_per_episode=cfg.itv_max_per_episode,
                                    off_course=cfg.itv_off_course)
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
    overrides = {"batch_size": cfg.batch_size, "num_qs": cfg.num_qs}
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


def make_buffer(capacity: int, observation_space: dict, keys: list, act_dim: int, extras=None):
    from minihil.buffers import ReplayBuffer
    return ReplayBuffer(capacity, {k: observation_space[k] for k in keys}, act_dim, extras=extras)


def buffer_extras(env):
    """The integer columns a task's transitions carry: the gripper's (``dqn.GRASP_COLUMNS``) or none."""
    from minihil import dqn
    return dict(dqn.GRASP_COLUMNS) if getattr(env, "n_grippers", 0) else None


def only(obs: dict, keys: list) -> dict:
    return {k: obs[k] for k in keys}


class TrainingStopped(RuntimeError):
    """The run stopped for a stated reason (a non-finite loss, an expert that cannot demonstrate);
    the run folder keeps the last good checkpoint."""


# ----------------------------------------------------------------------------------------------
# Demonstrations: the scripted expert until ``n`` successful episodes (failures are dropped).

def collect_demos(env, expert, n: int, rng, keys: list, max_attempts: int | None = None) -> tuple:
    """``(episodes, attempts)``: ``n`` successful expert episodes, each a batch for ``add_batch``.

    Each episode is ``dict(obs={k: (L, ...)}, action (L, A), reward (L,), next_obs, mask, done)``.
    """
    max_attempts = 10 * max(n, 1) if max_attempts is None else max_attempts
    episodes, attempts = [], 0
    while len(episodes) < n:
        if attempts >= max_attempts:
            raise TrainingStopped(f"the scripted expert succeeded in only {len(episodes)} of {attempts} "
                               f"episodes; cannot collect {n} demonstrations")
        attempts += 1
        obs, _ = env.reset(seed=int(rng.integers(0, EVAL_SEED_BASE)))
        expert.reset()
        steps = []
        while True:
            # store what the env executes: actions are clipped to the action space
            action = np.clip(np.asarray(expert.act(env, obs), dtype=np.float32),
                             env.action_space.low, env.action_space.high)
            next_obs, reward, terminated, truncated, info = env.step(action)
            steps.append((only(obs, keys), action, reward, only(next_obs, keys),
                          0.0 if terminated else 1.0, float(terminated or truncated), info))
            obs = next_obs
            if terminated or truncated:
                break
        if info.get("success", False):
            o, a, r, o2, m, d, infos = zip(*steps)
            episodes.append({"obs": {k: np.stack([x[k] for x in o]) for k in keys},
                             "action": np.stack(a), "reward": np.array(r, np.float32),
                             "next_obs": {k: np.stack([x[k] for x in o2]) for k in keys},
                             "mask": np.array(m, np.float32), "done": np.array(d, np.float32)})
            n_grip = int(getattr(env, "n_grippers", 0))
            if n_grip:  # the gripper's columns, as the actor records them (minihil.dqn)
                from minihil import dqn
                episodes[-1]["grasp_action"] = dqn.commands_to_index(np.stack(a)[:, -n_grip:])
                episodes[-1]["gripper_changed"] = np.array([i["gripper_changed"] for i in infos], bool)
    return episodes, attempts


# ----------------------------------------------------------------------------------------------
# Checkpoints: a folder of .npz files and one JSON, replaced as a whole so that a crash while
# saving leaves the previous one intact.

CHECKPOINT = "checkpoint"
POLICY = "policy.npz"  # the final policy, written when training ends (``save_policy``)


def save_checkpoint(run_dir, learner, actor, snapshot, rngs, counters: dict) -> None:
    """Agent + buffers + the actor's policy snapshot + rng states + counters, no pickle."""
    final = os.path.join(run_dir, CHECKPOINT)
    tmp, old = final + ".tmp", final + ".old"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    np.savez(os.path.join(tmp, "learner.npz"), **learner.state_dict())
    np.savez(os.path.join(tmp, "actor.npz"), **actor.state_dict(), **{f"snapshot/{k}": v for k, v in snapshot.items()})
    learner.buffers["demo"].save(os.path.join(tmp, "demo_buffer.npz"))
    learner.buffers["rl"].save(os.path.join(tmp, "rl_buffer.npz"))
    with open(os.path.join(tmp, "state.json"), "w") as f:
        json.dump({"counters": counters, "rng_states": rng_states(rngs)}, f)
    if os.path.exists(final):
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def save_policy(run) -> None:
    """The final policy (what the evaluation measures) as ``policy.npz``: a ParamSnapshot of the
    learner's actor (and encoder). The checkpoint may be older: it is taken at episode ends."""
    from minihil.actor import pack_params
    snapshot = pack_params(run.learner.version, run.learner.agent.actor_params())
    tmp = os.path.join(run.dir, POLICY + ".tmp.npz")
    np.savez(tmp, **snapshot)
    os.replace(tmp, os.path.join(run.dir, POLICY))


def _load_npz(path) -> dict:
    """All arrays of a run file (checkpoint part or policy.npz); ValueError naming the file when it
    cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, ValueError (pickled object)...
        raise ValueError(f"run file {path} cannot be read ({type(e).__name__}: {e}); "
                         f"it is damaged or not written by minihil.train") from None


def load_checkpoint(run_dir, learner, actor, rngs) -> dict:
    """Restore what ``save_checkpoint`` wrote; returns ``(counters, the actor's snapshot)``."""
    from minihil.actor import unpack_obs
    path = os.path.join(run_dir, CHECKPOINT)
    if not os.path.isdir(path) and os.path.isdir(path + ".old"):
        path = path + ".old"  # a crash between the two renames
    if not os.path.isdir(path):
        raise ValueError(f"--resume {run_dir}: no {CHECKPOINT}/ folder there to continue from")
    learner.load_state_dict(_load_npz(os.path.join(path, "learner.npz")))
    learner.buffers["demo"].load(os.path.join(path, "demo_buffer.npz"))
    learner.buffers["rl"].load(os.path.join(path, "rl_buffer.npz"))
    actor_state = _load_npz(os.path.join(path, "actor.npz"))
    actor.load_state_dict(actor_state)
    snapshot = unpack_obs("snapshot", actor_state)
    actor.load_params(snapshot)
    with open(os.path.join(path, "state.json")) as f:
        state = json.load(f)
    set_rng_states(rngs, state["rng_states"])
    return state["counters"], snapshot


# ----------------------------------------------------------------------------------------------
# Evaluation: the policy alone, deterministic, on seeds never used in training.

def run_eval(cfg: TrainConfig, act, run_dir, counters: dict) -> dict:
    from minihil.actor import evaluate
    from minihil.metrics import finite_or_none, write_gif
    env = make_env(cfg, evaluation=True)  # success judged by the simulator, never the classifier
    seeds = [EVAL_SEED_BASE + i for i in range(cfg.eval_trials)]
    result = evaluate(env, act, seeds, record=1 if cfg.gif else 0)
    if cfg.gif and result["frames"]:
        write_gif(os.path.join(run_dir, "rollout.gif"), result["frames"][0], fps=1.0 / env.dt)
    ok = result["success"]
    cycle = result["length"][ok] * env.dt
    summary = {"algo": cfg.algo, "task": cfg.task, "obs": cfg.obs, "seed": cfg.seed,
               "success_rate": float(ok.mean()) if len(ok) else None,
               "eval_trials": int(len(ok)),
               "mean_cycle_time_s": finite_or_none(cycle.mean()) if len(cycle) else None,
               "eval_seeds": [seeds[0], seeds[-1]] if seeds else [],
               **counters}
    env.close()
    with open(os.path.join(run_dir, "eval.json"), "w") as f:
        json.dump(summary, f, indent=2)
    return summary


# ----------------------------------------------------------------------------------------------
# One run: the parts, the start (demos or a checkpoint), the loop, the end (curves, evaluation).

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


def build_run(cfg: TrainConfig, clock: float) -> Run:
    from minihil.actor import Actor
    from minihil.buffers import sample_symmetric
    from minihil.learner import Learner
    from minihil.metrics import EpisodeLog

    env = make_env(cfg)
    keys = policy_keys(env.observation_space, cfg.obs)
    run = Run(cfg, cfg.resume or cfg.out, env, keys, make_featurize(cfg.obs, keys),
              make_rngs(cfg.seed), clock=clock)
    if cfg.algo == "bc":
        return run
    act_dim = env.action_space.shape[0]
    agent_cfg = agent_config(cfg)
    capacity = cfg.buffer_capacity or (cfg.steps + env.max_steps * cfg.demos + 1000)
    demo_buffer = make_buffer(capacity, env.observation_space, keys, act_dim, buffer_extras(env))
    rl_buffer = make_buffer(capacity, env.observation_space, keys, act_dim, buffer_extras(env))
    crop_rng = run.rngs["crop"] if cfg.augment != "none" else None
    grasp = grasp_config(cfg, env)
    agent = make_agent(env, keys, cfg.obs, agent_cfg, run.rngs["agent"], crop_rng=crop_rng, grasp=grasp)
    run.learner = Learner(agent, demo_buffer, rl_buffer, run.featurize, sample_symmetric,
                          run.rngs["sample"])  # batches of agent.rows_per_update rows
    # The actor's policy copy (an rlpd.Policy: no critics) gets its weights only from snapshots;
    # its own init is irrelevant, and it never crops (no crop_rng).
    policy_copy = make_agent(env, keys, cfg.obs, agent_cfg, np.random.default_rng(0), policy_only=True,
                             grasp=grasp)
    run.actor = Actor(env, make_human(cfg, run.rngs), policy_copy, run.featurize, keys, run.rngs,
                      random_steps=cfg.random_steps)
    run.log = EpisodeLog(os.path.join(run.dir, "metrics.csv"), dt=env.dt)
    return run


def elapsed(run: Run) -> float:
    """Training wall time so far, earlier sessions of a resumed run included."""
    return run.counters["wall_seconds_before"] + (time.time() - run.clock)


def checkpoint(run: Run) -> None:
    run.counters.update(env_transitions=run.actor.steps, episodes=run.actor.episodes,
                        updates=run.learner.updates, wall_seconds=elapsed(run))
    save_checkpoint(run.dir, run.learner, run.actor, run.snapshot, run.rngs, run.counters)


def demonstrations(run: Run) -> tuple:
    """``(episodes, demo_transitions)``: the scripted expert's successful episodes (Section 3.5)."""
    episodes, attempts = [], 0
    if run.cfg.demos > 0:
        expert = make_expert(run.cfg, run.rngs["demo"])
        episodes, attempts = collect_demos(run.env, expert, run.cfg.demos, run.rngs["demo"], run.keys)
    n = int(sum(len(ep["action"]) for ep in episodes))
    print(f"demos: {len(episodes)} successful of {attempts} expert episodes, {n} transitions", flush=True)
    return episodes, n


def start(run: Run) -> None:
    """Fill the demo buffer and save checkpoint 0, or restore the run's checkpoint."""
    from minihil.metrics import read_csv
    if run.cfg.resume:
        run.counters, run.snapshot = load_checkpoint(run.dir, run.learner, run.actor, run.rngs)
        run.log.restore(read_csv(run.log.path)[:run.counters["episodes"]])
        print(f"resuming {run.dir} at step {run.counters['env_transitions']} "
              f"(episode {run.counters['episodes']}, {run.learner.updates} updates)", flush=True)
    else:
        episodes, n = demonstrations(run)
        for ep in episodes:
            run.learner.buffers["demo"].add_batch(**ep)  # demos go to the demo buffer only
        run.snapshot = run.learner.snapshot()
        run.actor.load_params(run.snapshot)
        run.counters = {"env_transitions": 0, "episodes": 0, "demo_transitions": n,
                        "intervention_transitions": 0, "updates": 0, "wall_seconds": 0.0,
                        "last_sync": 0, "next_checkpoint": run.cfg.checkpoint_every}
    run.counters["wall_seconds_before"] = run.counters["wall_seconds"]
    if not run.cfg.resume:
        checkpoint(run)


def learn(run: Run) -> None:
    """The loop of Fig. 2 until ``cfg.steps`` online transitions: actor -> learner -> actor."""
    cfg, actor, learner, counters = run.cfg, run.actor, run.learner, run.counters
    progress = Progress(cfg, actor.steps)
    stats = {}
    while actor.steps < cfg.steps:
        message = actor.collect(min(cfg.send_every, cfg.steps - actor.steps))
        learner.ingest(message)  # routing: interventions to both buffers (Section 3.4)
        counters["intervention_transitions"] += int(message["intervened"].sum())
        # ---------------- ALGO LOGIC: RLPD updates at the update-to-data ratio ----------------
        if learner.received >= cfg.learning_starts:
            n = len(message["action"])  # updates: multiples of 1/utd crossed by this message
            n_updates = int(cfg.utd * learner.received) - int(cfg.utd * (learner.received - n))
            try:
                stats = learner.update(n_updates) or stats
            except FloatingPointError as err:  # rlpd.NonFiniteLossError is one
                finish_curves(run)
                raise TrainingStopped(
                    f"training stopped at step {actor.steps}: {err} The failing step changed nothing, "
                    f"but earlier critic steps of the same update may have; continue from the last "
                    f"good checkpoint, {os.path.join(run.dir, CHECKPOINT)} (step "
                    f"{counters['env_transitions']}), with --resume {run.dir}, or try lower "
                    f"learning rates or another seed") from err
        if actor.steps - counters["last_sync"] >= cfg.sync_every:
            run.snapshot = learner.snapshot()
            actor.load_params(run.snapshot)  # learner -> actor: the only way weights travel
            counters["last_sync"] = actor.steps
        # ------------------------------------------------------------------------------------
        for success, length, itv in zip(message["episode/success"], message["episode/length"],
                                        message["episode/intervened_steps"]):
            run.log.add(actor.steps, bool(success), int(length), int(itv))
        if actor.at_episode_boundary and actor.steps >= counters["next_checkpoint"]:
            run.log.write()
            counters["next_checkpoint"] = actor.steps + cfg.checkpoint_every
            checkpoint(run)
        progress.maybe_print(actor, learner, run.log, stats)
    # The last checkpoint is at the last episode end: an episode cut off by the budget is not in it.
    if actor.at_episode_boundary:
        checkpoint(run)


class Progress:
    """The progress line: steps, episodes, success and intervention rates, steps per second."""

    def __init__(self, cfg, step):
        self.cfg, self.t, self.step = cfg, time.time(), step
        self.next = (step // cfg.log_every + 1) * cfg.log_every

    def maybe_print(self, actor, learner, log, stats):
        if actor.steps < self.next and actor.steps < self.cfg.steps:
            return
        now = time.time()
        last = log.rows[-1] if log.rows else {}
        losses = " ".join(f"{k} {v:.3g}" for k, v in stats.items()
                          if k in ("loss/critic", "q/mean", "alpha", "loss/grasp"))
        print(f"step {actor.steps:6d}/{self.cfg.steps} | episodes {actor.episodes:4d} | "
              f"success(20) {last.get('avg20/success') or 0:.2f} | "
              f"intervention(20) {last.get('avg20/intervention_rate') or 0:.2f} | "
              f"{(actor.steps - self.step) / max(now - self.t, 1e-9):.0f} steps/s | "
              f"updates {learner.updates} | {losses}", flush=True)
        self.t, self.step = now, actor.steps
        self.next = (actor.steps // self.cfg.log_every + 1) * self.cfg.log_every


def finish_curves(run: Run) -> None:
    from minihil.metrics import plot_curves
    run.log.write()
    c = run.cfg
    plot_curves(os.path.join(run.dir, "learning_curves.png"), run.log.rows,
                title=f"{c.task} {c.obs} {c.algo} seed {c.seed}: running averages over 20 episodes")


def reward_record(env) -> dict | None:
    """What config.json records of the training reward: the classifier's fingerprint, views and
    date (None when the reward is the simulator's)."""
    clf = getattr(env, "clf", None)  # ClassifierRewardEnv's
    if clf is None:
        return None
    return {"fingerprint": reward_module().fingerprint(clf), "views": list(clf.views),
            "threshold": clf.threshold, "date_utc": clf.meta.get("date_utc")}


def write_config(run: Run, command: str) -> None:
    """config.json: resolved settings and the exact command line (resumes are appended).
    A resume must train on the same reward classifier as the run began with."""
    path = os.path.join(run.dir, "config.json")
    if run.cfg.resume:
        with open(path) as f:
            config = json.load(f)
        before, now = config.get("reward_classifier"), reward_record(run.env)
        if before is not None and (now is None or now["fingerprint"] != before["fingerprint"]):
            raise ValueError(f"--resume {run.dir}: the run was trained on the reward classifier {before}, "
                             f"but the one found now is {now}; restore that classifier file to continue")
        config.setdefault("resumed", []).append({"command": command, "steps": run.cfg.steps})
    else:
        config = {"train": dataclasses.asdict(run.cfg), "command": command, "policy_keys": run.keys,
                  "reward_classifier": reward_record(run.env)}
        if run.cfg.algo == "rlpd":
            config["agent"] = dataclasses.asdict(run.learner.agent.config)
            if hasattr(run.learner.agent, "grasp_config"):
                config["grasp"] = dataclasses.asdict(run.learner.agent.grasp_config)
    with open(path, "w") as f:
        json.dump(config, f, indent=2)


def train(cfg: TrainConfig, argv=None) -> dict:
    """Run one experiment into ``cfg.out`` (or continue ``cfg.resume``); returns eval.json's dict."""
    clock = time.time()  # wall time counts from here: demonstrations included
    cfg = resolve(cfg)
    run_dir = cfg.resume or cfg.out
    if not cfg.resume and os.path.exists(os.path.join(run_dir, CHECKPOINT)):
        raise ValueError(f"{run_dir} already holds a run; continue it with --resume {run_dir} "
                         f"or choose another --out")
    os.makedirs(run_dir, exist_ok=True)
    run = build_run(cfg, clock)
    write_config(run, " ".join(shlex.quote(a) for a in ["python", "-m", "minihil.train"] +
                               list(sys.argv[1:] if argv is None else argv)))
    if cfg.algo == "bc":
        return train_bc(run)
    if cfg.resume and os.path.exists(os.path.join(run_dir, POLICY)):
        os.remove(os.path.join(run_dir, POLICY))  # training goes on: the checkpoint is the newest policy
    start(run)
    learn(run)
    finish_curves(run)
    wall = elapsed(run)
    save_policy(run)
    # ---------------- evaluation: the final policy alone, deterministic ----------------
    agent, featurize, keys = run.learner.agent, run.featurize, run.keys

    def act(obs):
        batch = {k: np.asarray(obs[k])[None] for k in keys}  # a batch of one
        return np.asarray(agent.act(featurize(batch), None, True))[0]

    c = run.counters
    no_crop = agent.encoder.no_crop() if agent.encoder is not None else contextlib.nullcontext()
    with no_crop:  # the learner's encoder, without its training augmentation
        summary = run_eval(cfg, act, run.dir, {
            "env_transitions": run.actor.steps, "demo_transitions": c["demo_transitions"],
            "intervention_transitions": c["intervention_transitions"], "episodes": run.actor.episodes,
            "updates": run.learner.updates, "wall_seconds": wall})
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials, "
          f"mean cycle time {summary['mean_cycle_time_s']} s; {wall:.0f} s of training -> {run.dir}",
          flush=True)
    run.env.close()
    return summary


# ----------------------------------------------------------------------------------------------
# The BC baseline: the same demos, the same evaluation, no online data.

def train_bc(run: Run) -> dict:
    from minihil import bc
    cfg = run.cfg
    episodes, n = demonstrations(run)
    obs = {k: np.concatenate([ep["obs"][k] for ep in episodes]) for k in run.keys}  # (N, ...)
    actions = np.concatenate([ep["action"] for ep in episodes])  # (N, A)
    overrides = {"batch_size": cfg.batch_size,
                 "hidden_dims": None if cfg.hidden is None else (cfg.hidden, cfg.hidden)}
    bc_cfg = dataclasses.replace(bc.BCConfig(), **{k: v for k, v in overrides.items() if v is not None})
    # From pixels: the same image encoder as RLPD's, trained by the BC loss (with the crop).
    encoder = make_pixel_encoder(run.env, run.rngs["bc"]) if cfg.obs == "pixels" else None
    crop_rng = run.rngs["crop"] if cfg.obs == "pixels" and cfg.augment != "none" else None
    # ---------------- ALGO LOGIC: behaviour cloning on the demonstrations ----------------
    policy = bc.train_bc(obs, actions, obs_keys=None if encoder else run.keys, config=bc_cfg, steps=cfg.bc_steps,
                         rng=run.rngs["bc"], encoder=encoder, crop_rng=crop_rng, log_every=max(1, cfg.bc_steps // 5),
                         n_grippers=int(getattr(run.env, "n_grippers", 0)))
    # ------------------------------------------------------------------------------------
    policy.save(os.path.join(run.dir, "bc_policy.npz"))
    wall = time.time() - run.clock

    def act(obs):
        return np.asarray(policy.act(run.featurize({k: np.asarray(obs[k])[None] for k in run.keys})))[0]

    summary = run_eval(cfg, act, run.dir, {"env_transitions": 0, "demo_transitions": n,
                                           "intervention_transitions": 0, "episodes": 0,
                                           "updates": cfg.bc_steps, "wall_seconds": wall})
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials -> "
          f"{run.dir}", flush=True)
    run.env.close()
    return summary


# ----------------------------------------------------------------------------------------------

RESUMABLE = {"resume", "steps", "eval_trials", "log_every", "checkpoint_every", "gif"}


def load_run_config(run_dir: str) -> TrainConfig:
    """The resolved TrainConfig a run folder was made with (its config.json)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"{run_dir}: no config.json there (not a minihil run folder?)")
    try:
        with open(path) as f:
            saved = json.load(f)["train"]
        return resolve(TrainConfig(**saved))
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a minihil run's config ({type(e).__name__}: {e})") from None


def load_policy(run_dir: str) -> tuple:
    """A run's policy, to roll out elsewhere (e.g. ``python -m minihil.classifier --hard-policy``):
    the final one (``policy.npz``, the policy eval.json measured) when training has finished,
    else (still training, or a run from before policy.npz existed) the latest checkpoint's. Returns ``(act, cfg)``: ``act(obs, rng=None)`` maps one
    observation of ``make_env(cfg)``'s kind to an action (A,), sampled with ``rng``, the mean
    without; ``cfg`` is the run's TrainConfig. Raises ValueError when run_dir is not a run folder
    or its files cannot be read."""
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
    keys = policy_keys(env.observation_space, cfg.obs)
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
        batch = {k: np.asarray(obs[k])[None] for k in keys}
        return np.asarray(agent.act(featurize(batch), rng, rng is None), dtype=np.float32)[0]

    return act, cfg


def config_for_resume(run_dir: str, cfg: TrainConfig, given: set) -> TrainConfig:
    """The run's saved settings, with only the few that may change on resume taken from ``cfg``."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"--resume {run_dir}: no config.json there (not a minihil run folder?)")
    with open(path) as f:
        saved = json.load(f)["train"]
    changed = sorted(given - RESUMABLE)
    if changed:
        raise ValueError(f"--resume keeps the run's settings; only {sorted(RESUMABLE - {'resume'})} "
                         f"may be given again, got {changed}")
    saved.update({name: getattr(cfg, name) for name in given})
    saved["resume"] = run_dir
    return TrainConfig(**saved)


def main(argv=None) -> int:
    cfg, given = parse_args(argv)
    try:
        if cfg.resume:
            cfg = config_for_resume(cfg.resume, cfg, given)
        train(cfg, argv)
    except (TrainingStopped, ValueError) as err:
        print(f"minihil.train: {err}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
