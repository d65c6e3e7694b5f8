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
import contextlib
import dataclasses
import os
import shlex
import sys
import time

# One BLAS thread unless the user chose: on this shared 2-core machine one RLPD update took
# 148 ms with one OpenBLAS thread and 2453 ms with the default two (threads spin while the env
# and other jobs hold the cores). Effective only when numpy is not imported yet, as with -m.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402  (after the thread setting)

from minihil import cli, runfolder  # noqa: E402
from minihil.actor import EVAL_SEED_BASE  # noqa: E402  (evaluation seeds are EVAL_SEED_BASE + i)
# The run's ideas live in their own modules; their names are re-exported here, so that
# ``from minihil.train import TrainConfig, load_policy, build_run, ...`` keeps working.
from minihil.loop import (TrainingStopped, checkpoint, collect_demos, demonstrations,  # noqa: E402,F401
                          elapsed, finish_curves, learn, progress_text, restore_checkpoint, save_policy,
                          start)
from minihil.runfolder import CHECKPOINT, POLICY  # noqa: E402,F401  (names kept for callers)
from minihil.settings import (CHOICES, OBS_DEFAULTS, PAPER_HUMAN, PAPER_STEPS, PEOPLE,  # noqa: E402,F401
                              RESUMABLE, TrainConfig, build_parser, config_for_resume, field_docs,
                              load_run_config, parse_args, resolve, saved_config)
from minihil.wiring import (STREAMS, Run, _load_npz, agent_config, buffer_extras, build_run,  # noqa: E402,F401
                            check_memory, grasp_config, load_policy, make_agent, make_buffer, make_env,
                            make_expert, make_featurize, make_human, make_pixel_encoder, make_rngs, only,
                            policy_keys, reward_module, rng_states, set_rng_states)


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


def main(argv=None) -> int:
    cfg, given = parse_args(argv)

    def body():
        train(config_for_resume(cfg.resume, cfg, given) if cfg.resume else cfg, argv)
    return cli.run_command("minihil.train", body, errors=(TrainingStopped, ValueError))


if __name__ == "__main__":
    sys.exit(main())
