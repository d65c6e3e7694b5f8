"""The loop of HIL-SERL (Sections 3.1-3.4, Fig. 2) in one process: demos, then actor -> learner -> actor.

``start`` fills the demo buffer (or continues from a checkpoint), ``learn`` runs the loop until the
budget of online transitions: the actor collects a TransitionBatch, the learner routes it
(interventions to both buffers) and runs ``utd`` RLPD updates per transition, and every
``sync_every`` steps a ParamSnapshot goes back to the actor. Checkpoints are taken at episode ends.
The parts come from ``minihil.wiring``; the run folder's files from ``minihil.runfolder``.
"""
import os
import time

import numpy as np

from minihil import runfolder
from minihil.actor import EVAL_SEED_BASE
from minihil.runfolder import CHECKPOINT, POLICY
from minihil.settings import PEOPLE
from minihil.wiring import Run, make_env, make_expert, only, rng_states, set_rng_states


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
    episodes, attempts, early = [], 0, 0  # early: ended by a learned reward before the true success
    while len(episodes) < n:
        if attempts >= max_attempts:
            why = (f"; the reward classifier ended {early} of them before the simulator's success "
                   f"(it fires too early: retrain it, python -m minihil.classifier --task ...)" if early else "")
            raise TrainingStopped(f"the scripted expert succeeded in only {len(episodes)} of {attempts} "
                                  f"episodes{why}; cannot collect {n} demonstrations")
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
        if terminated and reward > 0 and not info.get("success", False):
            early += 1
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
    run.transport = point["state"].get("transport")
    run.counters = dict(point["state"]["counters"])



# ----------------------------------------------------------------------------------------------
# The start (demos or a checkpoint), the loop, the curves.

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
    if run.transport is not None:  # --processes: which batches of each actor the buffers hold
        state["transport"] = dict(run.transport)
    runfolder.save_checkpoint(run.dir, run.learner, run.actor, run.snapshot, state)
    hook, run.after_checkpoint = run.after_checkpoint, None
    if hook is not None:  # (runner: a resume changes the rest of the folder only now)
        hook()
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
        room = run.learner.buffers["demo"].capacity
        if n > room:  # the FIFO would silently keep only the last `room` of them
            raise ValueError(f"--buffer-capacity {room}: the demos hold {n} transitions, more than a buffer "
                             f"keeps; give --buffer-capacity {n} or more (or leave it out: room for the demos "
                             f"and every step)")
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


def record(run, message: dict, stats: dict, n_updates: int, n: int, steps: int, next_row: int) -> tuple:
    """Log one message's episodes and the updates made for its ``n`` transitions; write a
    learner.csv row once ``steps`` passes ``next_row`` (or the budget). Returns (row written,
    the next row's step). The one bookkeeping of every loop (this one and ``ray_roles``')."""
    run.learner_log.add(stats if n_updates else {}, n_updates, n)
    log_episodes(run, message, steps)
    row_due = steps >= next_row or steps >= run.cfg.steps
    if row_due:
        run.learner_log.row(steps, run.learner.updates)
        next_row = (steps // run.cfg.log_every + 1) * run.cfg.log_every
    return row_due, next_row


def log_episodes(run, message: dict, steps: int) -> None:
    """metrics.csv rows for the episodes a message ends; on a learned reward, also whether the
    classifier ended each one on a success (its last reward, 1), and the warning when those
    successes are mostly not real ones (``metrics.EpisodeLog.fooled_warning``)."""
    ends = np.flatnonzero(message["done"])  # one done row per finished episode (Learner.check)
    rewarded = [bool(message["reward"][i] >= 1.0) if run.cfg.reward == "classifier" else None for i in ends]
    for success, length, itv, by_reward in zip(message["episode/success"], message["episode/length"],
                                               message["episode/intervened_steps"], rewarded):
        run.log.add(steps, bool(success), int(length), int(itv), rewarded=by_reward)
    warning = run.log.fooled_warning(run.cfg.task, run.dir)
    if warning:
        print(f"train: {warning}", flush=True)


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
        row_due, next_row = record(run, message, stats, n_updates, n, actor.steps, next_row)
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
    unconfirmed = log.unconfirmed.mean()  # learned reward only (None otherwise)
    return (f"episodes {actor.episodes} | success(20) {last.get('avg20/success') or 0:.2f} | "
            f"intervention(20) {last.get('avg20/intervention_rate') or 0:.2f} | "
            + (f"unconfirmed(20) {unconfirmed:.2f} | " if unconfirmed is not None else "")
            + f"updates {learner.updates}" + (f" | {losses}" if losses else ""))


def finish_curves(run: Run, evaluation: dict | None = None) -> None:
    """learning_curves.png from metrics.csv's rows, with the evaluation's result once there is one."""
    from minihil.metrics import plot_curves
    run.log.write()
    c = run.cfg
    plot_curves(os.path.join(run.dir, runfolder.CURVES), run.log.rows, evaluation=evaluation,
                title=f"{c.task} {c.obs} {c.algo} seed {c.seed}: running averages over 20 training episodes")


# ----------------------------------------------------------------------------------------------
# Evaluation: the policy alone, deterministic, on seeds never used in training.

def run_eval(cfg, act, run_dir, counters: dict) -> dict:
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
