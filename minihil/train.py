"""``python -m minihil.train``: HIL-SERL's training loop (Sections 3.1-3.4, Fig. 2), in one process.

    python -m minihil.train --task insert --obs state --seed 0
    python -m minihil.train --task flip --algo bc          # the BC baseline on the same demos
    python -m minihil.train --resume runs/<folder>         # continue from its checkpoint

1. Collect ``demos`` SUCCESSFUL episodes of the scripted expert into the demo buffer.
2. Loop: the actor runs the env (with the human, Section 3.4) and sends a TransitionBatch; the
   learner routes it (interventions to both buffers), runs ``utd`` RLPD updates per transition,
   and every ``sync_every`` steps sends a ParamSnapshot back to the actor.
3. Evaluate the final policy alone on ``eval_trials`` fresh seeds, by ground truth.

The run folder holds config.json, metrics.csv (see ``minihil.metrics`` for each column),
learning_curves.png, eval.json, rollout.gif and checkpoint/ (what ``--resume`` needs).
"""
import argparse
import ast
import dataclasses
import inspect
import json
import os
import shlex
import shutil
import sys
import time
import typing
from dataclasses import dataclass

import numpy as np

# Paper budgets (HIL-SERL Table of task settings / Fig. 5): online transitions per task.
PAPER_STEPS = {"flip": 25_000, "insert": 32_000}
# Section 3.4 and the task descriptions: the toss cannot be corrected mid-air, so flip learns
# from the 20 demonstrations alone; insert gets scripted interventions as well.
PAPER_HUMAN = {"flip": "none", "insert": "scripted"}
EVAL_SEED_BASE = 2 ** 31  # evaluation seeds are EVAL_SEED_BASE + i; training draws below it


@dataclass
class TrainConfig:
    """Settings of one training run (``None`` means: the paper's value for the task)."""
    task: str = "flip"
    """task to learn: flip or insert"""
    obs: str = "state"
    """observations: state (proprioception + object pose) or pixels (cameras; needs the vision issue)"""
    algo: str = "rlpd"
    """rlpd (HIL-SERL) or bc (behaviour cloning on the same demos, the baseline)"""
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
    utd: int = 1
    """update-to-data ratio: learner updates per online transition"""
    learning_starts: int = 100
    """online transitions before the first update"""
    random_steps: int = 0
    """first online steps taken uniformly at random (0: the demos seed exploration)"""
    batch_size: typing.Optional[int] = None
    """transitions per update, half demo half RL; default RLPDConfig's (256)"""
    num_qs: typing.Optional[int] = None
    """critics in the ensemble; default RLPDConfig's (10)"""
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
    itv_off_course: float = 0.5
    """scripted human: RMS action gap to the expert that counts as off course"""
    bc_steps: int = 2000
    """--algo bc: gradient steps on the demos"""
    checkpoint_every: int = 5000
    """online transitions between checkpoints (taken at the next episode end)"""
    log_every: int = 1000
    """online transitions between progress lines"""
    gif: bool = True
    """save rollout.gif of the first evaluation episode"""


# ----------------------------------------------------------------------------------------------
# Command line: argparse built from the dataclass, so --help lists every field and its default.

def field_docs(cls) -> dict:
    """``{field name: docstring}`` from the string literal under each field of a dataclass."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
            docs[node.target.id] = nxt.value.value
    return docs


def _arg_type(annotation):
    if typing.get_origin(annotation) is typing.Union:
        return next(a for a in typing.get_args(annotation) if a is not type(None))
    return annotation


CHOICES = {"task": ("flip", "insert"), "obs": ("state", "pixels"), "algo": ("rlpd", "bc"),
           "human": ("scripted", "none")}


def build_parser(suppress_defaults: bool = False) -> argparse.ArgumentParser:
    """The parser of ``TrainConfig``; with ``suppress_defaults`` only given flags appear."""
    parser = argparse.ArgumentParser(prog="python -m minihil.train", description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    docs = field_docs(TrainConfig)
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kind = _arg_type(hints[f.name])
        default = argparse.SUPPRESS if suppress_defaults else f.default
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=docs.get(f.name, ""))
        else:
            parser.add_argument(flag, type=kind, default=default, choices=CHOICES.get(f.name),
                                help=docs.get(f.name, ""))
    return parser


def parse_args(argv=None) -> tuple:
    """``(TrainConfig, set of the field names given on the command line)``."""
    args = build_parser().parse_args(argv)
    given = set(vars(build_parser(suppress_defaults=True).parse_args(argv)))
    return TrainConfig(**vars(args)), given


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Fill the ``None`` settings with the paper's per-task values and check the rest."""
    if cfg.task not in PAPER_STEPS:
        raise ValueError(f"unknown task {cfg.task!r}; known tasks: {sorted(PAPER_STEPS)}")
    for name, value in (("steps", cfg.steps), ("demos", cfg.demos), ("eval_trials", cfg.eval_trials),
                        ("send_every", cfg.send_every), ("sync_every", cfg.sync_every)):
        if value is not None and value < (0 if name in ("demos", "eval_trials", "steps") else 1):
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {value}")
    steps = PAPER_STEPS[cfg.task] if cfg.steps is None else cfg.steps
    human = PAPER_HUMAN[cfg.task] if cfg.human is None else cfg.human
    out = cfg.out or os.path.join(
        "runs", f"{cfg.task}-{cfg.obs}-{cfg.algo}-seed{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}")
    return dataclasses.replace(cfg, steps=steps, human=human, out=out)


# ----------------------------------------------------------------------------------------------
# Random streams: one Generator per consumer, all from --seed, so nothing shares a stream.

STREAMS = ("env", "demo", "human", "agent", "policy", "sample", "bc")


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

def make_env(cfg: TrainConfig):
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
    """Observation entries the policy sees: every float vector (images need the vision encoder)."""
    from minihil import encoders
    if obs_mode == "pixels":
        raise ValueError("--obs pixels needs the vision encoder (the vision issue); use --obs state")
    return encoders.state_keys(observation_space)


def make_featurize(observation_space: dict, keys: list):
    """obs dict -> float32 features: (D,) for one observation, (B, D) for a batch."""
    from minihil import encoders
    return lambda obs: np.asarray(encoders.flatten_obs(obs, keys), dtype=np.float32)


def agent_config(cfg: TrainConfig):
    """RLPD settings: the paper's for the task, with any command-line overrides applied."""
    from minihil import rlpd
    config = rlpd.RLPDConfig.for_task(cfg.task)
    overrides = {"batch_size": cfg.batch_size, "num_qs": cfg.num_qs}
    if cfg.hidden is not None:
        overrides["hidden_dims"] = (cfg.hidden, cfg.hidden)
    return dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})


def make_agent(obs_dim: int, act_dim: int, config, rng):
    from minihil import rlpd
    return rlpd.RLPDAgent(obs_dim, act_dim, config, rng)


def rows_per_update(agent_cfg) -> int:
    """Rows per agent.update call: one batch per critic step (critic_actor_ratio of them)."""
    return agent_cfg.critic_actor_ratio * agent_cfg.batch_size


def make_buffer(capacity: int, observation_space: dict, keys: list, act_dim: int):
    from minihil.buffers import ReplayBuffer
    return ReplayBuffer(capacity, {k: observation_space[k] for k in keys}, act_dim)


def only(obs: dict, keys: list) -> dict:
    return {k: obs[k] for k in keys}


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
            raise RuntimeError(f"the scripted expert succeeded in only {len(episodes)} of {attempts} "
                               f"episodes; cannot collect {n} demonstrations")
        attempts += 1
        obs, _ = env.reset(seed=int(rng.integers(0, EVAL_SEED_BASE)))
        expert.reset()
        steps = []
        while True:
            action = np.asarray(expert.act(env, obs), dtype=np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            steps.append((only(obs, keys), action, reward, only(next_obs, keys),
                          0.0 if terminated else 1.0, float(terminated or truncated)))
            obs = next_obs
            if terminated or truncated:
                break
        if info.get("success", False):
            o, a, r, o2, m, d = zip(*steps)
            episodes.append({"obs": {k: np.stack([x[k] for x in o]) for k in keys},
                             "action": np.stack(a), "reward": np.array(r, np.float32),
                             "next_obs": {k: np.stack([x[k] for x in o2]) for k in keys},
                             "mask": np.array(m, np.float32), "done": np.array(d, np.float32)})
    return episodes, attempts


# ----------------------------------------------------------------------------------------------
# Checkpoints: a folder of .npz files and one JSON, replaced as a whole so that a crash while
# saving leaves the previous one intact.

CHECKPOINT = "checkpoint"


class TrainingStopped(RuntimeError):
    """Training stopped early (a non-finite loss); the run folder keeps the last good checkpoint."""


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


def _load_npz(path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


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
    env = make_env(cfg)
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
# The loop

def train(cfg: TrainConfig, argv=None) -> dict:
    """Run one experiment into ``cfg.out`` (or continue ``cfg.resume``); returns eval.json's dict."""
    start = time.time()
    cfg = resolve(cfg)
    run_dir = cfg.resume or cfg.out
    os.makedirs(run_dir, exist_ok=True)
    if not cfg.resume and os.path.exists(os.path.join(run_dir, CHECKPOINT)):
        raise ValueError(f"{run_dir} already holds a run; continue it with --resume {run_dir} "
                         f"or choose another --out")
    command = " ".join(shlex.quote(a) for a in (["python", "-m", "minihil.train"] +
                                                 list(sys.argv[1:] if argv is None else argv)))
    rngs = make_rngs(cfg.seed)

    env = make_env(cfg)
    keys = policy_keys(env.observation_space, cfg.obs)
    featurize = make_featurize(env.observation_space, keys)
    act_dim = env.action_space.shape[0]
    from minihil import encoders
    obs_dim = encoders.obs_dim(env.observation_space, keys)
    config = {"train": dataclasses.asdict(cfg), "command": command, "policy_keys": keys}
    if cfg.algo == "bc":
        return train_bc(cfg, env, keys, featurize, obs_dim, act_dim, rngs, run_dir, config, start)

    agent_cfg = agent_config(cfg)
    config["agent"] = dataclasses.asdict(agent_cfg)
    if cfg.resume:  # keep the original settings; note how the run was continued
        with open(os.path.join(run_dir, "config.json")) as f:
            saved = json.load(f)
        saved.setdefault("resumed", []).append({"command": command, "steps": cfg.steps})
        config = saved
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)

    from minihil.actor import Actor
    from minihil.buffers import sample_symmetric
    from minihil.learner import Learner, NonFiniteLoss
    from minihil.metrics import EpisodeLog, plot_curves, read_csv

    # ---- demonstrations (kept only when successful) into the demo buffer ----
    capacity = cfg.buffer_capacity or (cfg.steps + 200 * cfg.demos + 1000)
    demo_buffer = make_buffer(capacity, env.observation_space, keys, act_dim)
    rl_buffer = make_buffer(capacity, env.observation_space, keys, act_dim)
    learner = Learner(make_agent(obs_dim, act_dim, agent_cfg, rngs["agent"]), demo_buffer, rl_buffer,
                      featurize, sample_symmetric, rngs["sample"], rows_per_update(agent_cfg))
    # The actor's policy copy gets its weights only from snapshots; its own init is irrelevant.
    policy_copy = make_agent(obs_dim, act_dim, agent_cfg, np.random.default_rng(0))
    actor = Actor(env, make_human(cfg, rngs), policy_copy,
                  featurize, keys, rngs, random_steps=cfg.random_steps)
    log = EpisodeLog(os.path.join(run_dir, "metrics.csv"), dt=env.dt)

    if cfg.resume:
        counters, snapshot = load_checkpoint(run_dir, learner, actor, rngs)
        log.restore(read_csv(log.path)[:counters["episodes"]])
        print(f"resuming {run_dir} at step {counters['env_transitions']} "
              f"(episode {counters['episodes']}, {learner.updates} updates)", flush=True)
    else:
        episodes, attempts = [], 0
        if cfg.demos > 0:
            episodes, attempts = collect_demos(env, make_expert(cfg, rngs["demo"]), cfg.demos,
                                               rngs["demo"], keys)
        for ep in episodes:
            demo_buffer.add_batch(**ep)
        demo_transitions = int(sum(len(ep["action"]) for ep in episodes))
        print(f"demos: {cfg.demos} successful of {attempts} expert episodes, "
              f"{demo_transitions} transitions", flush=True)
        snapshot = learner.snapshot()
        actor.load_params(snapshot)
        counters = {"env_transitions": 0, "episodes": 0, "demo_transitions": demo_transitions,
                    "intervention_transitions": 0, "updates": 0, "wall_seconds": 0.0,
                    "last_sync": 0, "next_checkpoint": cfg.checkpoint_every}
        save_checkpoint(run_dir, learner, actor, snapshot, rngs, counters)
    wall_before = counters["wall_seconds"]

    def elapsed():
        return wall_before + (time.time() - start)

    def checkpoint():
        counters.update(env_transitions=actor.steps, episodes=actor.episodes,
                        updates=learner.updates, wall_seconds=elapsed())
        save_checkpoint(run_dir, learner, actor, snapshot, rngs, counters)

    next_log = (actor.steps // cfg.log_every + 1) * cfg.log_every
    t_rate, s_rate = time.time(), actor.steps
    stats = {}
    while actor.steps < cfg.steps:
        message = actor.collect(min(cfg.send_every, cfg.steps - actor.steps))
        learner.ingest(message)
        counters["intervention_transitions"] += int(message["intervened"].sum())
        # ---------------- ALGO LOGIC: RLPD updates at the update-to-data ratio ----------------
        if learner.received >= cfg.learning_starts:
            try:
                stats = learner.update(cfg.utd * len(message["action"]))
            except NonFiniteLoss as err:
                log.write()
                plot_curves(os.path.join(run_dir, "learning_curves.png"), log.rows, title=run_dir)
                raise TrainingStopped(
                    f"training stopped at step {actor.steps}: {err}. The weights were not changed; "
                    f"the last good checkpoint is {os.path.join(run_dir, CHECKPOINT)} "
                    f"(step {counters['env_transitions']}); try a lower learning rate or another seed"
                ) from err
        if actor.steps - counters["last_sync"] >= cfg.sync_every:
            snapshot = learner.snapshot()
            actor.load_params(snapshot)  # learner -> actor: the only way weights travel
            counters["last_sync"] = actor.steps
        # ------------------------------------------------------------------------------------
        for success, length, itv in zip(message["episode/success"], message["episode/length"],
                                        message["episode/intervened_steps"]):
            log.add(actor.steps, bool(success), int(length), int(itv))
        if actor.at_episode_boundary and actor.steps >= counters["next_checkpoint"]:
            log.write()
            counters["next_checkpoint"] = actor.steps + cfg.checkpoint_every
            checkpoint()
        if actor.steps >= next_log or actor.steps >= cfg.steps:
            now = time.time()
            last = log.rows[-1] if log.rows else {}
            loss = " ".join(f"{k} {v:.3g}" for k, v in list(stats.items())[:3])
            print(f"step {actor.steps:6d}/{cfg.steps} | episodes {actor.episodes:4d} | "
                  f"success(20) {last.get('avg20/success') or 0:.2f} | "
                  f"intervention(20) {last.get('avg20/intervention_rate') or 0:.2f} | "
                  f"{(actor.steps - s_rate) / max(now - t_rate, 1e-9):.0f} steps/s | "
                  f"updates {learner.updates} | {loss}", flush=True)
            t_rate, s_rate = now, actor.steps
            next_log = (actor.steps // cfg.log_every + 1) * cfg.log_every

    # The last checkpoint is at the last episode boundary; a cut-off episode is not in it.
    if actor.at_episode_boundary:
        checkpoint()
    log.write()
    plot_curves(os.path.join(run_dir, "learning_curves.png"), log.rows,
                title=f"{cfg.task} {cfg.obs} {cfg.algo} seed {cfg.seed}")
    wall = elapsed()

    # ---------------- evaluation: the final policy alone, deterministic ----------------
    policy, eval_rng = learner.agent, np.random.default_rng(0)

    def act(obs):
        return np.asarray(policy.act(featurize(only(obs, keys))[None], eval_rng, True))[0]

    summary = run_eval(cfg, act, run_dir, {
        "env_transitions": actor.steps, "demo_transitions": counters["demo_transitions"],
        "intervention_transitions": counters["intervention_transitions"],
        "episodes": actor.episodes, "updates": learner.updates, "wall_seconds": wall})
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials, "
          f"cycle {summary['mean_cycle_time_s']} s, {wall:.0f} s wall -> {run_dir}", flush=True)
    env.close()
    return summary


# ----------------------------------------------------------------------------------------------
# The BC baseline: the same demos, the same evaluation, no online data.

def train_bc(cfg, env, keys, featurize, obs_dim, act_dim, rngs, run_dir, config, start) -> dict:
    from minihil import bc
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    demo_expert = make_expert(cfg, rngs["demo"])
    episodes, attempts = collect_demos(env, demo_expert, cfg.demos, rngs["demo"], keys)
    demo_transitions = int(sum(len(ep["action"]) for ep in episodes))
    print(f"demos: {cfg.demos} successful of {attempts} expert episodes, "
          f"{demo_transitions} transitions", flush=True)
    # ---------------- ALGO LOGIC: behaviour cloning on the demonstrations ----------------
    features = np.concatenate([featurize(ep["obs"]) for ep in episodes])  # (N, D)
    actions = np.concatenate([ep["action"] for ep in episodes])  # (N, A)
    policy = bc.train_bc(features, actions, steps=cfg.bc_steps, rng=rngs["bc"])
    # ------------------------------------------------------------------------------------
    np.savez(os.path.join(run_dir, "bc_policy.npz"), **policy.state_dict())
    wall = time.time() - start

    def act(obs):
        return np.asarray(policy.act(featurize(only(obs, keys))[None]))[0]

    summary = run_eval(cfg, act, run_dir, {"env_transitions": 0, "demo_transitions": demo_transitions,
                                           "intervention_transitions": 0, "episodes": 0,
                                           "updates": cfg.bc_steps, "wall_seconds": wall})
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials -> "
          f"{run_dir}", flush=True)
    env.close()
    return summary


# ----------------------------------------------------------------------------------------------

RESUMABLE = {"resume", "steps", "eval_trials", "log_every", "checkpoint_every", "gif"}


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
