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

The run folder holds config.json, metrics.csv and learner.csv (see ``minihil.metrics`` for each
column), learning_curves.png, eval.json, rollout.gif, policy.npz (the final policy, ``load_policy``)
and checkpoint/ (what ``--resume`` needs); ``minihil.runfolder`` writes and checks every one of them.
"""
import argparse
import contextlib
import dataclasses
import os
import shlex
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

from minihil import cli, runfolder  # noqa: E402
from minihil.runfolder import CHECKPOINT, POLICY  # noqa: E402,F401  (names kept for callers)
from minihil.actor import EVAL_SEED_BASE  # noqa: E402  (evaluation seeds are EVAL_SEED_BASE + i)

# "Total number of RL transitions" in the HIL-SERL appendix tables ("Policy training details for
# the object flipping task" / "... for the RAM insertion task"): the online budget per task.
PAPER_STEPS = {"flip": 25_000, "insert": 32_000, "pick_insert": 50_000}  # pick_insert: "USB Grasp-Insertion"
# Section 3.4 and the task descriptions: the toss cannot be corrected mid-air, so flip learns
# from the 20 demonstrations alone; insert gets scripted interventions as well.
PAPER_HUMAN = {"flip": "none", "insert": "scripted", "pick_insert": "scripted"}
PEOPLE = ("keyboard", "spacemouse")  # --human values that are a person at a device (minihil.teleop)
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
    seed: int = cli.field(0, low=0)
    """seed of every random stream (env, demos, human, agent, actor sampling, batch sampling)"""
    steps: typing.Optional[int] = cli.field(None, low=0)
    """online env transitions (interventions included); default the paper's: flip 25000, insert 32000"""
    demos: int = cli.field(20, low=0, high=10_000)
    """successful expert demonstrations put in the demo buffer before training"""
    demos_from: typing.Optional[str] = None
    """a demo file recorded with python -m minihil.teleop: its episodes, replayed in the training env, replace the scripted expert's demos (--demos is then not used)"""
    human: typing.Optional[str] = None
    """who may intervene: scripted, keyboard (you, in the MuJoCo viewer: Enter takes over and gives back; needs a display), spacemouse (pip install -e '.[spacemouse]') or none; default none for flip, scripted for insert"""
    human_speed: float = cli.field(1.0, low=0, low_open=True, high=100)
    """--human keyboard/spacemouse: the pace of the env as a multiple of real time (1: 10 steps/s, a slower training step is not slowed further); '-' and '=' change it in the viewer"""
    expert_skill: typing.Optional[float] = cli.field(None, low=0, low_open=True, high=1)
    """skill of the scripted expert (demos and interventions); default the expert's own"""
    out: typing.Optional[str] = None
    """run folder; default runs/<task>-<obs>-<algo>-seed<seed>-<time>"""
    resume: typing.Optional[str] = None
    """run folder to continue from its checkpoint (settings are taken from its config.json)"""
    eval_trials: int = cli.field(100, low=0, high=100_000)
    """evaluation episodes after training, on seeds never used in training (0: no evaluation; a later --resume RUN --eval-trials N evaluates the finished run)"""
    utd: typing.Optional[float] = cli.field(None, low=0, low_open=True, high=100)
    """update-to-data ratio: agent updates per online transition (each is critic_actor_ratio critic steps); may be fractional. Default 1.0 with state; 0.5 with pixels, where an update costs far more (6000 pixel transitions of flip at utd 0.5 took 18 minutes on this 2-core machine, README Figures)"""
    learning_starts: int = cli.field(100, low=0)
    """online transitions before the first update"""
    random_steps: int = cli.field(0, low=0)
    """first online steps taken uniformly at random (0: the demos seed exploration)"""
    batch_size: typing.Optional[int] = cli.field(None, low=2, high=65_536)
    """transitions per update, half demo half RL; default RLPDConfig's (256)"""
    augment: str = "codes"
    """random crop of the camera views on every update (pixels): codes (shift the cached backbone feature map by up to one cell, i.e. 4 px: cheap, the default), pixels (the paper's crop of the images with 4-px edge padding, then the frozen backbone on every batch: a flip run took 6x the wall time, README Figures; the buffers then hold images), none (no augmentation)"""
    num_qs: typing.Optional[int] = cli.field(None, low=2, high=100)
    """critics in the ensemble; default RLPDConfig's 10 (RLPD) with state, 2 with pixels, the ensemble of the official HIL-SERL code, so that a pixel run fits a laptop CPU"""
    hidden: typing.Optional[int] = cli.field(None, low=1, high=8192)
    """width of the two hidden layers of actor and critics; default RLPDConfig's (256)"""
    buffer_capacity: typing.Optional[int] = cli.field(None, low=1)
    """transitions each buffer keeps; default steps + demo transitions (keep everything)"""
    send_every: int = cli.field(10, low=1)
    """most transitions per actor message (a message never spans two episodes)"""
    sync_every: int = cli.field(10, low=1)
    """online transitions between parameter snapshots sent to the actor"""
    itv_p_start: float = cli.field(0.1, low=0, high=1)
    """scripted human: takeover chance per off-course step at running success 0"""
    itv_max_steps: int = cli.field(10, low=1)
    """scripted human: N, the longest takeover in steps"""
    itv_max_per_episode: int = cli.field(20, low=0)
    """scripted human: cap on intervened steps per episode"""
    itv_off_course: float = cli.field(0.25, low=0)
    """scripted human: RMS action gap to the expert that counts as off course"""
    bc_steps: int = cli.field(2000, low=1)
    """--algo bc: gradient steps on the demos"""
    checkpoint_every: int = cli.field(5000, low=1)
    """online transitions between checkpoints (taken at the next episode end); one more at the end of the budget"""
    keep_checkpoints: bool = False
    """keep a copy of every checkpoint's agent as checkpoints/learner-<step>.npz (the critics at several points in training, for python -m minihil.analysis); by default only the newest checkpoint is kept"""
    log_every: int = cli.field(1000, low=1)
    """online transitions between learner.csv rows and progress lines (a progress line also comes at least every 10 s)"""
    gif: bool = True
    """save rollout.gif of the first evaluation episode"""
    overwrite: bool = False
    """start a new run in an --out folder that already holds one (its run files are deleted first)"""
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
           "human": ("scripted", "keyboard", "spacemouse", "none"), "reward": ("classifier", "env"), "augment": ("codes", "pixels", "none")}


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
    cli.check(cfg)  # every number against its field's range (TrainConfig), NaN and inf refused
    if cfg.obs not in ("state", "pixels"):
        raise ValueError(f"--obs must be pixels or state, got {cfg.obs!r}")
    if cfg.augment not in CHOICES["augment"]:
        raise ValueError(f"--augment must be one of {', '.join(CHOICES['augment'])}, got {cfg.augment!r}")
    if cfg.augment != "codes" and cfg.obs != "pixels":
        raise ValueError(f"--augment {cfg.augment} crops camera views; it needs --obs pixels")
    if cfg.algo == "bc" and cfg.demos == 0 and cfg.demos_from is None:
        raise ValueError("--algo bc learns from the demos alone; it needs --demos >= 1 or --demos-from FILE")
    if cfg.demos_from is not None and not os.path.isfile(cfg.demos_from):
        raise ValueError(f"--demos-from {cfg.demos_from}: no such file (record one with python -m minihil.teleop)")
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
    """Restore every stream (``runfolder.read_state`` has checked each saved state)."""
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


def make_human(cfg: TrainConfig, rngs, env=None):
    from minihil.hil import InterventionSchedule, NoHuman, ScriptedHuman
    if cfg.human == "none":
        return NoHuman()
    if cfg.human in ("keyboard", "spacemouse"):  # a person, in the MuJoCo viewer (minihil.teleop)
        from minihil import teleop
        if cfg.human == "spacemouse":
            return teleop.SpaceMouseHuman(env, cfg.task, speed=cfg.human_speed, viewer=teleop.Viewer(env))
        return teleop.KeyboardHuman(env, cfg.task, speed=cfg.human_speed)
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
# Checkpoints and the final policy (the files themselves: ``minihil.runfolder``).

_load_npz = runfolder.load_npz  # (the old name, kept for callers)


def save_policy(run) -> None:
    """The final policy (what the evaluation measures) as ``policy.npz``: a ParamSnapshot of the
    learner's actor (and encoder), written atomically."""
    from minihil.actor import pack_params
    snapshot = pack_params(run.learner.version, run.learner.agent.actor_params())
    runfolder.save_npz(os.path.join(run.dir, POLICY), snapshot)


def restore_checkpoint(run, point: dict) -> None:
    """Load a checkpoint that ``runfolder.check_resume`` has read and checked into the run's
    learner, actor and random streams (nothing on disk changes)."""
    from minihil.actor import unpack_obs
    learner, actor = run.learner, run.actor
    try:
        learner.load_state_dict(point["learner"])
        for name in ("demo", "rl"):
            learner.buffers[name].load(os.path.join(point["path"], f"{name}_buffer.npz"))
        actor.load_state_dict(point["actor"])
        run.snapshot = unpack_obs("snapshot", point["actor"])
        actor.load_params(run.snapshot)
    except (KeyError, ValueError) as e:
        raise ValueError(f"--resume {run.dir}: its checkpoint does not fit the run's settings "
                         f"({type(e).__name__}: {e})") from None
    set_rng_states(run.rngs, point["state"]["rng_states"])
    run.counters = dict(point["state"]["counters"])


# ----------------------------------------------------------------------------------------------
# Evaluation: the policy alone, deterministic, on seeds never used in training.

def run_eval(cfg: TrainConfig, act, run_dir, counters: dict) -> dict:
    """Evaluate ``act`` on ``cfg.eval_trials`` fresh seeds (ground truth, no human); write eval.json
    (README "eval.json" documents each field) and rollout.gif; return eval.json's dict."""
    from minihil.actor import evaluate
    from minihil.metrics import eval_summary, write_gif
    from minihil.progress import Ticker, WatchedEnv
    env = make_env(cfg, evaluation=True)  # success judged by the simulator, never the classifier
    seeds = [EVAL_SEED_BASE + i for i in range(cfg.eval_trials)]
    watched = WatchedEnv(env, Ticker("eval", cfg.eval_trials, "episodes"))
    result = evaluate(watched, act, seeds, record=1 if cfg.gif else 0)
    watched.ticker.done()
    if cfg.gif and result["frames"]:
        write_gif(os.path.join(run_dir, runfolder.GIF), result["frames"][0], fps=1.0 / env.dt)
    summary = {"algo": cfg.algo, "task": cfg.task, "obs": cfg.obs, "seed": cfg.seed,
               **eval_summary(seeds, result["success"], result["length"], env.dt), **counters}
    watched.close()
    runfolder.write_json(os.path.join(run_dir, runfolder.EVAL), summary)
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
    learner_log: object = None  # learner.csv (metrics.LearnerLog)
    capacity: int = 0  # transitions each buffer keeps


def build_run(cfg: TrainConfig, clock: float) -> Run:
    from minihil.actor import Actor
    from minihil.buffers import sample_symmetric
    from minihil.learner import Learner
    from minihil.metrics import EpisodeLog, LearnerLog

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
    run.actor = Actor(env, make_human(cfg, run.rngs, env), policy_copy, run.featurize, keys, run.rngs,
                      random_steps=cfg.random_steps)
    run.log = EpisodeLog(os.path.join(run.dir, runfolder.METRICS), dt=env.dt)
    run.learner_log = LearnerLog(os.path.join(run.dir, runfolder.LEARNER))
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


def elapsed(run: Run) -> float:
    """Training wall time so far, earlier sessions of a resumed run included."""
    return run.counters["wall_seconds_before"] + (time.time() - run.clock)


def checkpoint(run: Run) -> None:
    """Save the run as it is now (at an episode end, or at the end of the budget)."""
    run.counters.update(env_transitions=run.actor.steps, episodes=run.actor.episodes,
                        updates=run.learner.updates, wall_seconds=elapsed(run),
                        episode_cut=not run.actor.at_episode_boundary)
    state = {"counters": {k: v for k, v in run.counters.items() if k != "wall_seconds_before"},
             "rng_states": rng_states(run.rngs), "learner_interval": run.learner_log.interval,
             "learner_rows": len(run.learner_log.rows),
             "buffer_capacity": run.capacity}
    runfolder.save_checkpoint(run.dir, run.learner, run.actor, run.snapshot, state)
    if run.cfg.keep_checkpoints:  # (minihil.analysis reads the critics of every kept step)
        runfolder.keep_checkpoint(run.dir, run.actor.steps)


def demonstrations(run: Run) -> tuple:
    """``(episodes, demo_transitions)``: the scripted expert's successful episodes (Section 3.5), or
    with ``--demos-from`` a person's recorded ones, replayed in the training env."""
    from minihil.progress import Ticker, WatchedEnv
    episodes, attempts = [], 0
    if run.cfg.demos_from:
        from minihil.demos import replay_demos
        episodes, prov = replay_demos(run.env, run.cfg.demos_from, run.keys, run.cfg.task)
        n = int(sum(len(ep["action"]) for ep in episodes))
        print(f"demos: {len(episodes)} episodes from {run.cfg.demos_from} (recorded by {prov.get('who')} "
              f"on {prov.get('date_utc')}), {n} transitions", flush=True)
        return episodes, n
    if run.cfg.demos > 0:
        expert = make_expert(run.cfg, run.rngs["demo"])
        watched = WatchedEnv(run.env, Ticker("demos", run.cfg.demos, "successful"), count="successes")
        episodes, attempts = collect_demos(watched, expert, run.cfg.demos, run.rngs["demo"], run.keys)
    n = int(sum(len(ep["action"]) for ep in episodes))
    print(f"demos: {len(episodes)} successful of {attempts} expert episodes, {n} transitions", flush=True)
    return episodes, n


def start(run: Run, point: dict | None) -> None:
    """Fill the demo buffer and save checkpoint 0, or continue from the checked checkpoint ``point``
    (already loaded by ``restore_checkpoint``): the logs are cut back to its step."""
    if point is not None:
        run.log.restore(point["metrics"])
        run.learner_log.restore(point["learner_log"], point["state"].get("learner_interval"))
        print(f"resuming {run.dir} at step {run.counters['env_transitions']} "
              f"(episode {run.counters['episodes']}, {run.learner.updates} updates)", flush=True)
    else:
        episodes, n = demonstrations(run)
        for ep in episodes:
            extras = run.learner.buffers["demo"].extras
            if extras and not set(extras) <= set(ep):  # a demo file's episodes: derive the gripper's columns
                from minihil import dqn
                G = int(getattr(run.env, "n_grippers", 1))
                ep = dict(ep, grasp_action=dqn.commands_to_index(np.asarray(ep["action"])[:, -G:]))
                ep["gripper_changed"] = dqn.gripper_changes(ep["grasp_action"], G)
            run.learner.buffers["demo"].add_batch(**ep)  # demos go to the demo buffer only
        run.snapshot = run.learner.snapshot()
        run.actor.load_params(run.snapshot)
        run.counters = {"env_transitions": 0, "episodes": 0, "demo_transitions": n,
                        "intervention_transitions": 0, "updates": 0, "wall_seconds": 0.0,
                        "last_sync": 0, "next_checkpoint": run.cfg.checkpoint_every}
    run.counters["wall_seconds_before"] = run.counters["wall_seconds"]
    if point is None:
        checkpoint(run)


def learn(run: Run) -> None:
    """The loop of Fig. 2 until ``cfg.steps`` online transitions: actor -> learner -> actor."""
    from minihil.progress import Ticker
    if run.cfg.human in PEOPLE:  # a person watches: the robot keeps real time while the learner updates
        from minihil.learner import BackgroundLearner
        run.learner = BackgroundLearner(run.learner)
    cfg, actor, learner, counters = run.cfg, run.actor, run.learner, run.counters
    ticker = Ticker("train", cfg.steps, "transitions", start=actor.steps)
    next_row = (actor.steps // cfg.log_every + 1) * cfg.log_every
    stats = {}
    while actor.steps < cfg.steps:
        message = actor.collect(min(cfg.send_every, cfg.steps - actor.steps))
        learner.ingest(message)  # routing: interventions to both buffers (Section 3.4)
        counters["intervention_transitions"] += int(message["intervened"].sum())
        n, n_updates = len(message["action"]), 0
        # ---------------- ALGO LOGIC: RLPD updates at the update-to-data ratio ----------------
        if learner.received >= cfg.learning_starts:
            # updates: multiples of 1/utd crossed by this message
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
        run.learner_log.add(stats if n_updates else {}, n_updates, n)
        for success, length, itv in zip(message["episode/success"], message["episode/length"],
                                        message["episode/intervened_steps"]):
            run.log.add(actor.steps, bool(success), int(length), int(itv))
        row_due = actor.steps >= next_row or actor.steps >= cfg.steps
        if row_due:
            run.learner_log.row(actor.steps, learner.updates)
            next_row = (actor.steps // cfg.log_every + 1) * cfg.log_every
        if actor.at_episode_boundary and actor.steps >= counters["next_checkpoint"]:
            run.log.write()
            counters["next_checkpoint"] = actor.steps + cfg.checkpoint_every
            checkpoint(run)
        ticker.update(actor.steps, progress_text(actor, learner, run.log, stats), force=row_due)
    if run.cfg.human in PEOPLE:
        run.learner = run.learner.stop()  # the updates still owed, then the plain learner again
    # The final checkpoint, at the end of the budget even when it cuts an episode: a later
    # --resume --steps M (more) starts a new episode there (the cut one has no metrics row).
    if counters.get("env_transitions") != actor.steps or counters.get("episode_cut") is None:
        checkpoint(run)


def progress_text(actor, learner, log, stats) -> str:
    """The training part of a progress line: episodes, success and intervention rates, losses."""
    last = log.rows[-1] if log.rows else {}
    losses = " ".join(f"{k} {v:.3g}" for k, v in stats.items() if k in ("loss/critic", "q/mean", "alpha", "loss/grasp"))
    return (f"episodes {actor.episodes} | success(20) {last.get('avg20/success') or 0:.2f} | "
            f"intervention(20) {last.get('avg20/intervention_rate') or 0:.2f} | "
            f"updates {learner.updates}" + (f" | {losses}" if losses else ""))


def finish_curves(run: Run, evaluation: dict | None = None) -> None:
    """learning_curves.png from metrics.csv's rows, with the evaluation's result once there is one."""
    from minihil.metrics import plot_curves
    run.log.write()
    c = run.cfg
    plot_curves(os.path.join(run.dir, runfolder.CURVES), run.log.rows, evaluation=evaluation,
                title=f"{c.task} {c.obs} {c.algo} seed {c.seed}: running averages over 20 training episodes")


def reward_record(env) -> dict | None:
    """What config.json records of the training reward: the classifier's fingerprint, views and
    date (None when the reward is the simulator's)."""
    clf = getattr(env, "clf", None)  # ClassifierRewardEnv's
    if clf is None:
        return None
    return {"fingerprint": reward_module().fingerprint(clf), "views": list(clf.views),
            "threshold": clf.threshold, "date_utc": clf.meta.get("date_utc")}


def check_reward(run: Run, config: dict) -> None:
    """A resume must train on the same reward classifier as the run began with."""
    before, now = config.get("reward_classifier"), reward_record(run.env)
    if before is not None and (now is None or not isinstance(before, dict)
                               or now["fingerprint"] != before.get("fingerprint")):
        raise ValueError(f"--resume {run.dir}: its config.json says the run was trained on the reward classifier {before}, "
                         f"but the one found now is {now}; restore that classifier file to continue")


def write_config(run: Run, command: str, saved: dict | None = None) -> None:
    """config.json (atomically): resolved settings and the exact command line; a resume appends
    its command to ``saved`` (the config it read)."""
    if saved is not None:
        config = dict(saved)
        config["resumed"] = list(config.get("resumed") or []) + [{"command": command, "steps": run.cfg.steps}]
    else:
        config = {"train": dataclasses.asdict(run.cfg), "command": command, "policy_keys": run.keys,
                  "reward_classifier": reward_record(run.env)}
        if run.cfg.algo == "rlpd":
            config["agent"] = dataclasses.asdict(run.learner.agent.config)
            if hasattr(run.learner.agent, "grasp_config"):
                config["grasp"] = dataclasses.asdict(run.learner.agent.grasp_config)
    runfolder.write_json(os.path.join(run.dir, runfolder.CONFIG), config)


def train(cfg: TrainConfig, argv=None) -> dict:
    """Run one experiment into ``cfg.out`` (or continue ``cfg.resume``); returns eval.json's dict
    (the counters alone with ``eval_trials`` 0). The run folder has one writer: a second train on
    it while this one runs is refused (``runfolder.exclusive``)."""
    clock = time.time()  # wall time counts from here: demonstrations included
    cfg = resolve(cfg)
    with runfolder.exclusive(cfg.resume or cfg.out):
        return _train(cfg, argv, clock)


def _train(cfg: TrainConfig, argv, clock: float) -> dict:
    run_dir = cfg.resume or cfg.out
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "minihil.train"] +
                       list(sys.argv[1:] if argv is None else argv))
    point = None
    if cfg.resume:  # read and check the whole folder before anything in it changes
        from minihil.metrics import EPISODE_COLUMNS, LEARNER_COLUMNS
        if cfg.algo != "rlpd":
            raise ValueError(f"--resume {run_dir}: a {cfg.algo} run trains in one go and has no checkpoint")
        point = runfolder.check_resume(run_dir, STREAMS, EPISODE_COLUMNS, LEARNER_COLUMNS)
        at = point["state"]["counters"]["env_transitions"]
        if cfg.steps < at:
            raise ValueError(f"--steps {cfg.steps}: the run {run_dir} is already at step {at}; "
                             f"give --steps {at} or more")
        if runfolder.finished(point["state"], cfg.steps, cfg.eval_trials):
            try:  # (a missing or damaged eval.json is made again below: no training, a new evaluation)
                summary = runfolder.read_json(os.path.join(run_dir, runfolder.EVAL), "eval.json") \
                    if cfg.eval_trials else dict(point["state"]["counters"])
            except ValueError:
                summary = None
            if summary is not None:
                print(f"{run_dir}: already trained to step {at} and evaluated on {cfg.eval_trials} trials; "
                      f"nothing to do (give --steps above {at} to train longer, or another --eval-trials "
                      f"to evaluate again)", flush=True)
                return summary
    else:
        runfolder.check_new_folder(cfg.out, cfg.overwrite)
    run = build_run(cfg, clock)  # (nothing is written yet)
    if point is not None:
        check_reward(run, point["config"])
        restore_checkpoint(run, point)
    elif cfg.overwrite:
        runfolder.clear_run(run_dir)
    os.makedirs(run_dir, exist_ok=True)
    write_config(run, command, point["config"] if point else None)
    if cfg.algo == "bc":
        return train_bc(run)
    if point is not None and run.actor.steps < cfg.steps and os.path.exists(os.path.join(run_dir, POLICY)):
        os.remove(os.path.join(run_dir, POLICY))  # training goes on: the checkpoint is the newest policy
    start(run, point)
    learn(run)
    finish_curves(run)
    wall = elapsed(run)
    save_policy(run)
    c = run.counters
    counters = {"env_transitions": run.actor.steps, "demo_transitions": c["demo_transitions"],
                "intervention_transitions": c["intervention_transitions"], "episodes": run.actor.episodes,
                "updates": run.learner.updates, "wall_seconds": wall}
    if cfg.eval_trials == 0:
        print(f"eval: skipped (--eval-trials 0); {wall:.0f} s of training -> {run.dir}", flush=True)
        runfolder.update_state(run.dir, evaluation={"eval_trials": 0})
        run.env.close()
        return counters
    # ---------------- evaluation: the final policy alone, deterministic ----------------
    agent, featurize, keys = run.learner.agent, run.featurize, run.keys

    def act(obs):
        batch = {k: np.asarray(obs[k])[None] for k in keys}  # a batch of one
        return np.asarray(agent.act(featurize(batch), None, True))[0]

    no_crop = agent.encoder.no_crop() if agent.encoder is not None else contextlib.nullcontext()
    with no_crop:  # the learner's encoder, without its training augmentation
        summary = run_eval(cfg, act, run.dir, counters)
    finish_curves(run, evaluation=summary)
    runfolder.update_state(run.dir, evaluation={"eval_trials": cfg.eval_trials,
                                                "success_rate": summary["success_rate"]})
    cycle = summary["mean_cycle_time_s"]
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials, "
          f"mean cycle time {'-' if cycle is None else f'{cycle:.2f}'} s; {wall:.0f} s of training "
          f"-> {run.dir}", flush=True)
    if hasattr(run.actor.human, "close"):  # the viewer of a person in the loop, before its env
        run.actor.human.close()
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

    counters = {"env_transitions": 0, "demo_transitions": n, "intervention_transitions": 0,
                "episodes": 0, "updates": cfg.bc_steps, "wall_seconds": wall}
    if cfg.eval_trials == 0:
        print(f"eval: skipped (--eval-trials 0) -> {run.dir}", flush=True)
        run.env.close()
        return counters
    summary = run_eval(cfg, act, run.dir, counters)
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials -> "
          f"{run.dir}", flush=True)
    run.env.close()
    return summary


# ----------------------------------------------------------------------------------------------

RESUMABLE = {"resume", "steps", "eval_trials", "log_every", "checkpoint_every", "gif"}


def saved_config(run_dir: str) -> TrainConfig:
    """The TrainConfig in a run folder's config.json, checked (not resolved); ValueError naming the
    file when it is missing, damaged or holds settings this version does not know."""
    path = os.path.join(run_dir, runfolder.CONFIG)
    saved = runfolder.read_config(run_dir)["train"]
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(saved) - names)
    if unknown:
        raise ValueError(f"{path} is not a minihil run's config: unknown settings {unknown}")
    try:
        cfg = TrainConfig(**saved)
        cli.check(cfg)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path} is not a minihil run's config ({e})") from None
    for name, allowed in CHOICES.items():
        value = getattr(cfg, name)
        if value is not None and value not in allowed:
            raise ValueError(f"{path}: setting {name!r} is {value!r}, expected one of {allowed}")
    return cfg


def load_run_config(run_dir: str) -> TrainConfig:
    """The resolved TrainConfig a run folder was made with (its config.json)."""
    return resolve(saved_config(run_dir))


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
    if not os.path.isfile(os.path.join(run_dir, runfolder.CONFIG)):
        raise ValueError(f"--resume {run_dir}: no config.json there (not a minihil run folder?)")
    changed = sorted(given - RESUMABLE)
    if changed:
        raise ValueError(f"--resume keeps the run's settings; only {sorted(RESUMABLE - {'resume'})} "
                         f"may be given again, got {changed}")
    saved = saved_config(run_dir)
    return dataclasses.replace(saved, resume=run_dir, overwrite=False,
                               **{name: getattr(cfg, name) for name in given - {"resume"}})


def main(argv=None) -> int:
    cfg, given = parse_args(argv)

    def body():
        train(config_for_resume(cfg.resume, cfg, given) if cfg.resume else cfg, argv)
    return cli.run_command("minihil.train", body, errors=(TrainingStopped, ValueError))


if __name__ == "__main__":
    sys.exit(main())
