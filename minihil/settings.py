"""The settings of ``python -m minihil.train``: ``TrainConfig``, its command line, the paper's values.

One dataclass of settings (each field with a one-line docstring, its range in ``cli.field``),
parsed from the command line by ``minihil.cli``; ``resolve`` fills the ``None`` settings with the
paper's per-task values. A run folder's config.json holds the resolved settings
(``saved_config``, ``load_run_config``); ``--resume`` may change only a few of them
(``config_for_resume``). Nothing here builds anything: ``minihil.wiring`` does that.
"""
import argparse
import dataclasses
import os
import time
import typing
from dataclasses import dataclass

from minihil import cli, runfolder

DESCRIPTION = "``python -m minihil.train``: HIL-SERL's training loop (Sections 3.1-3.4, Fig. 2), in one process (or, with --processes, a learner and actor processes)."

# "Total number of RL transitions" in the HIL-SERL appendix tables ("Policy training details for
# the object flipping task" / "... for the RAM insertion task"): the online budget per task.
PAPER_STEPS = {"flip": 25_000, "insert": 32_000, "pick_insert": 50_000,  # pick_insert: "USB Grasp-Insertion"
               "handover": 43_000}                                       # handover: "Object Handover"
# Section 3.4 and the task descriptions: the toss cannot be corrected mid-air, so flip learns
# from the 20 demonstrations alone; insert gets scripted interventions as well.
PAPER_HUMAN = {"flip": "none", "insert": "scripted", "pick_insert": "scripted", "handover": "scripted"}
PEOPLE = ("keyboard", "spacemouse")  # --human values that are a person at a device (minihil.teleop)
# Defaults that depend on the observations: (state, pixels). See the TrainConfig fields.
OBS_DEFAULTS = {"reward": ("env", "classifier"), "utd": (1.0, 0.5), "num_qs": (None, 2)}
# --preset: what fills steps, utd and num_qs when they are not given.
#   paper: the paper's budgets (PAPER_STEPS) and RLPD's 10 critics at one update per transition
#     with state (OBS_DEFAULTS; from pixels the official code's 2 critics at 0.5);
#   laptop (the default): what learns on a 2-core laptop CPU in minutes, measured (README
#     "Defaults"): 2 critics at 0.5 updates per transition, and budgets in transitions per task,
#     (state, pixels). The state runs of flip and insert reach 1.00 training success by about
#     3,000 transitions, so 25,000-32,000 at 10 critics (35 minutes here) bought nothing.
#     A task without an entry gets the paper's budget.
LAPTOP_STEPS = {"flip": (6_000, 6_000), "insert": (6_000, 10_000), "pick_insert": (50_000, 50_000)}
LAPTOP_DEFAULTS = {"utd": (0.5, 0.5), "num_qs": (2, 2)}
# Where a task needs more than that on a laptop, (state, pixels) again. handover from state learns
# with RLPD's 10 critics at one update per transition (seeds 0-2: README "Two arms and handover")
# and not with 2 at 0.5 (0.13 and 0.00 on seeds 0 and 1); about an hour on one core.
LAPTOP_TASK_DEFAULTS = {"handover": {"utd": (1.0, 0.5), "num_qs": (10, 2)}}
# The scripted human's schedule (hil.InterventionSchedule) per task, where it is not ITV_DEFAULTS.
# handover: its expert needs ~80 of the 200 steps, so a cap of 20 intervened steps never carried
# an episode to success (seed 0: 0 of 215 training episodes, README "Two arms and handover"); so
# up to 80 steps in takeovers of at most 20, a running success rate that counts only episodes
# without a takeover (with the human's successes counted it backed off while the policy alone
# still evaluated 0.00), and a takeover chance that falls to 0 by 35,000 of the 43,000
# transitions, as the paper's operators intervene less as training goes on.
ITV_DEFAULTS = {"max_steps": 10, "max_per_episode": 20, "fade_steps": 0, "count": "all"}
TASK_ITV = {"handover": {"max_steps": 20, "max_per_episode": 80, "fade_steps": 35_000, "count": "own"}}
PRESETS = ("laptop", "paper")


def preset_defaults(preset: str, task: str, pixels: bool) -> dict:
    """{steps, utd, num_qs, reward}: the values --preset gives the settings left unset (num_qs None:
    RLPDConfig's own, 10)."""
    if preset not in PRESETS:
        raise ValueError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    values = {name: by_obs[pixels] for name, by_obs in OBS_DEFAULTS.items()}
    values["steps"] = PAPER_STEPS[task]
    if preset == "laptop":
        values.update({name: by_obs[pixels] for name, by_obs in LAPTOP_DEFAULTS.items()})
        values.update({name: by_obs[pixels] for name, by_obs in LAPTOP_TASK_DEFAULTS.get(task, {}).items()})
        values["steps"] = LAPTOP_STEPS.get(task, (PAPER_STEPS[task],) * 2)[pixels]
    return values


@dataclass
class TrainConfig:
    """Settings of one training run (``None`` means: the paper's value for the task)."""
    task: str = "flip"
    """task to learn: flip, insert, pick_insert (grasp a free part, insert it, release: the gripper task) or handover (two arms hand a bar over: 12-D twist + 9 grasp actions)"""
    obs: str = "pixels"
    """observations: pixels (wrist and side cameras + proprioception, the paper's) or state (proprioception + object pose)"""
    reward: typing.Optional[str] = None
    """training reward: classifier (the task's learned reward classifier; needs pixels) or env (the simulator's ground truth); default classifier with pixels, env with state. Evaluation always uses the ground truth"""
    algo: str = "rlpd"
    """rlpd (HIL-SERL) or bc (behaviour cloning on the same demos, the baseline; from pixels it trains the same image encoder as RLPD's)"""
    seed: int = cli.field(0, low=0)
    """seed of every random stream (env, demos, human, agent, actor sampling, batch sampling)"""
    steps: typing.Optional[int] = cli.field(None, low=0)
    """online env transitions (interventions included); default --preset's: laptop flip 6000, insert 6000 (state) or 10000 (pixels), pick_insert 50000, handover 43000; paper flip 25000, insert 32000, pick_insert 50000, handover 43000"""
    preset: str = "laptop"
    """what fills --steps, --utd and --num-qs when they are not given: laptop (2 critics, 0.5 updates per transition and short budgets, measured to learn in minutes on a 2-core CPU, README Defaults; handover from state: 10 critics at 1, with which it learns) or paper (the paper's budgets, and RLPD's 10 critics at 1 update per transition with state)"""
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
    """update-to-data ratio: agent updates per online transition (each is critic_actor_ratio critic steps); may be fractional; with --processes a cap (at most that many). Default 0.5 (--preset laptop; handover from state 1.0); --preset paper: 1.0 with state, 0.5 with pixels, where an update costs far more (6000 pixel transitions of flip at utd 0.5 took 18 minutes on this 2-core machine, README Figures)"""
    learning_starts: int = cli.field(100, low=0)
    """online transitions before the first update"""
    random_steps: int = cli.field(0, low=0)
    """first online steps taken uniformly at random (0: the demos seed exploration)"""
    batch_size: typing.Optional[int] = cli.field(None, low=2, high=65_536)
    """transitions per update, half demo half RL; default RLPDConfig's (256)"""
    augment: str = "codes"
    """random crop of the camera views on every update (pixels): codes (shift the cached backbone feature map by up to one cell, i.e. 4 px: cheap, the default), pixels (the paper's crop of the images with 4-px edge padding, then the frozen backbone on every batch: a flip run took 6x the wall time, README Figures; the buffers then hold images), none (no augmentation)"""
    num_qs: typing.Optional[int] = cli.field(None, low=2, high=100)
    """critics in the ensemble; default 2, the ensemble of the official HIL-SERL code, so that a run fits a laptop CPU (handover from state: 10, with which it learns); --preset paper: RLPDConfig's 10 (RLPD) with state, 2 with pixels"""
    num_min_qs: typing.Optional[int] = cli.field(None, low=1, high=100)
    """critics in the random subset whose minimum makes the target (Eq. 1); default RLPDConfig's 2; --num-min-qs equal to --num-qs takes the minimum over the whole ensemble"""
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
    itv_max_steps: typing.Optional[int] = cli.field(None, low=1)
    """scripted human: N, the longest takeover in steps; default 10 (handover 20: TASK_ITV)"""
    itv_max_per_episode: typing.Optional[int] = cli.field(None, low=0)
    """scripted human: cap on intervened steps per episode; default 20 (handover 80: TASK_ITV)"""
    itv_fade_steps: typing.Optional[int] = cli.field(None, low=0)
    """scripted human: training steps over which its takeover chance falls linearly to 0; 0 never; default 0 (handover 35000: TASK_ITV)"""
    itv_count: typing.Optional[str] = None
    """scripted human: the successes its running rate counts: all (its own help included) or own (episodes without a takeover); default all (handover own: TASK_ITV)"""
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
    """tasks with grippers (pick_insert, handover): learn the gripper action with the grasp critic (DQN, Eq. 3, minihil/dqn.py); --no-grasp-critic makes it one more continuous RLPD dimension, thresholded at +-0.5 by the env"""
    grasp_epsilon: float = 0.0
    """grasp critic: epsilon-greedy rate of the gripper action at the first step, decaying linearly to min(0.01, this) over 10000 actor steps. Default 0: the plain argmax, as the official HIL-SERL code acts (exploration of the gripper comes from demos and interventions); a random "open" during a carry drops the part (at 0.1, two carries in three of 30 steps would)"""
    grasp_penalty: float = cli.field(-0.02, low=-1, high=0)
    """grasp critic: reward added (to its own reward only) on every step whose gripper command changed the gripper's state (the task's reward is 0 or 1 per step)"""
    processes: bool = False
    """run the learner and --actors actor processes (Section 3.2, Fig. 2), spawned and supervised by this command, talking over minihil.transport on 127.0.0.1: the actors step their envs while the learner updates, and --utd caps the learner (see --actor-lead). Default: actor and learner take turns in one process (repeatable from the seed, easy to step through in a debugger)"""
    actors: int = cli.field(1, low=1, high=64)
    """--processes: how many actor processes feed the learner"""
    learner_threads: int = cli.field(1, low=1, high=64)
    """--processes: BLAS threads of the learner process, for machines with cores to spare beyond the actors'. On the 2-core reference machine with one actor, 2 did not pay (the actor's rendering needs the second core; README, "Actor and learner as processes")"""
    actor_lead: int = cli.field(30, low=1)
    """--processes: transitions an actor may collect beyond what the learner has taken in; the learner takes a batch in only once it has made the updates --utd allows for the earlier ones, so a run keeps --utd updates per transition while actor and learner work at the same time (a large value: the actors never wait, and the learner falls behind --utd)"""


# ----------------------------------------------------------------------------------------------
# Command line: argparse built from the dataclass (minihil.cli), so --help lists every field and
# its default.

field_docs = cli.field_docs  # (the name train.field_docs is kept for older callers)

CHOICES = {"task": ("flip", "insert", "pick_insert", "handover"), "obs": ("pixels", "state"), "algo": ("rlpd", "bc"), "preset": PRESETS,
           "human": ("scripted", "keyboard", "spacemouse", "none"), "reward": ("classifier", "env"), "augment": ("codes", "pixels", "none"),
           "itv_count": ("all", "own")}



def build_parser(suppress_defaults: bool = False) -> argparse.ArgumentParser:
    """The parser of ``TrainConfig``; with ``suppress_defaults`` only given flags appear."""
    return cli.dataclass_parser(TrainConfig, prog="python -m minihil.train",
                                description=DESCRIPTION, choices=CHOICES,
                                suppress_defaults=suppress_defaults)


GRASP_FLAGS = ("grasp_critic", "grasp_penalty", "grasp_epsilon")  # the grasp critic's (minihil/dqn.py)
GRIPPER_TASKS = ("pick_insert", "handover")


def check_flags_apply(cfg: TrainConfig, given: set) -> None:
    """Refuse the grasp critic's flags given (``given``: ``parse_args``'s) where they mean nothing,
    as ``--augment`` without ``--obs pixels`` is refused: on a task without a gripper, with
    ``--algo bc``, and ``--grasp-penalty``/``--grasp-epsilon`` with ``--no-grasp-critic``."""
    grasp = [n for n in GRASP_FLAGS if n in given]
    if not grasp:
        return
    names = " ".join(("--no-grasp-critic" if not cfg.grasp_critic else "--grasp-critic") if n == "grasp_critic"
                     else cli.flag(n) for n in grasp)
    if cfg.task not in GRIPPER_TASKS:
        raise ValueError(f"{names}: --task {cfg.task} has no gripper; the grasp critic's flags are for "
                         f"{' and '.join(GRIPPER_TASKS)} (leave them out)")
    if cfg.algo != "rlpd":
        raise ValueError(f"{names}: --algo {cfg.algo} learns no grasp critic (only --algo rlpd does; leave them out)")
    tuned = [cli.flag(n) for n in grasp if n != "grasp_critic"]
    if tuned and not cfg.grasp_critic:
        raise ValueError(f"{' '.join(tuned)}: set(s) the grasp critic, which --no-grasp-critic turns off "
                         f"(leave them out, or drop --no-grasp-critic)")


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
    pixels = cfg.obs == "pixels"
    defaults = preset_defaults(cfg.preset, cfg.task, pixels)
    by_obs = {name: (getattr(cfg, name) if getattr(cfg, name) is not None else defaults[name])
              for name in OBS_DEFAULTS}
    from minihil.rlpd import RLPDConfig  # (RLPD's own default ensemble size when num_qs is None)
    num_qs = by_obs["num_qs"] or RLPDConfig.num_qs
    if cfg.num_min_qs is not None and cfg.num_min_qs > num_qs:
        raise ValueError(f"--num-min-qs {cfg.num_min_qs} is more than the {num_qs} critics (--num-qs); "
                         f"it must be between 1 and --num-qs")
    if by_obs["reward"] == "classifier" and not pixels:
        raise ValueError("--reward classifier needs --obs pixels (the classifier reads camera images); "
                         "with --obs state use --reward env")
    if cfg.itv_count is not None and cfg.itv_count not in CHOICES["itv_count"]:
        raise ValueError(f"--itv-count must be all or own, got {cfg.itv_count!r}")
    itv = {**ITV_DEFAULTS, **TASK_ITV.get(cfg.task, {})}
    itv = {f"itv_{k}": v if getattr(cfg, f"itv_{k}") is None else getattr(cfg, f"itv_{k}") for k, v in itv.items()}
    steps = defaults["steps"] if cfg.steps is None else cfg.steps
    human = PAPER_HUMAN[cfg.task] if cfg.human is None else cfg.human
    out = cfg.out or os.path.join(
        "runs", f"{cfg.task}-{cfg.obs}-{cfg.algo}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    return dataclasses.replace(cfg, steps=steps, human=human, out=out, **by_obs, **itv)



# ----------------------------------------------------------------------------------------------
# The settings a run folder was made with.

RESUMABLE = {"resume", "steps", "eval_trials", "log_every", "checkpoint_every", "gif"}


def saved_config(run_dir: str) -> TrainConfig:
    """The TrainConfig in a run folder's config.json, checked (not resolved); ValueError naming the
    file when it is missing, damaged or holds settings this version does not know."""
    path = os.path.join(run_dir, runfolder.CONFIG)
    saved = runfolder.read_config(run_dir)["train"]
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    # A run made before --preset existed filled its unset settings with the paper's values.
    saved = {"preset": "paper", **saved}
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

