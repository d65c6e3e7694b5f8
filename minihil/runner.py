"""One training run from start to end: the folder's checks, the parts, the start, a loop, the end.

``run_training`` is what ``python -m minihil.train`` does with its settings: check the run folder
(a new one, or a checkpoint to continue from), build the parts (``wiring.build_run``), write
config.json, fill the demo buffer (``loop.start``), run a loop until the budget, save the final
policy and evaluate it by ground truth. The loop is an argument: ``loop.learn`` (actor and
learner taking turns in one process) or the learner of ``minihil.roles`` serving actor processes.
``train_bc`` is the behaviour-cloning baseline on the same demos.

What a failure leaves: a new run that fails before its first checkpoint (bc: before its policy)
leaves no run files (``runfolder.nothing_half_made``), so the same command works again; a resume changes
nothing of the folder before its own first checkpoint (``resumed``: config.json's record of the
resume, policy.npz removed), so a finished run keeps its policy.npz and config.json.
"""
import contextlib
import dataclasses
import os
import shlex
import sys
import time

import numpy as np

from minihil import runfolder
from minihil.loop import elapsed, finish_curves, learn, restore_checkpoint, run_eval, save_policy, start
from minihil.loop import demonstrations
from minihil.runfolder import POLICY
from minihil.settings import TrainConfig
from minihil.wiring import STREAMS, Run, build_run, make_pixel_encoder, reward_module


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


def resumed(run: Run, command: str, point: dict) -> None:
    """A resumed run's first checkpoint is saved: config.json records the resume, and policy.npz
    goes if training goes on (the checkpoint is then the newest policy)."""
    write_config(run, command, point["config"])
    if run.actor.steps < run.cfg.steps and os.path.exists(os.path.join(run.dir, POLICY)):
        os.remove(os.path.join(run.dir, POLICY))


def run_training(cfg: TrainConfig, argv, clock: float, learn=learn, run_eval=run_eval,
                 prog: str = "minihil.train", build=build_run) -> dict:
    """One run of a resolved ``cfg`` into ``cfg.out`` (or continuing ``cfg.resume``), from its
    folder's checks to its evaluation; returns eval.json's dict (the counters alone with
    ``eval_trials`` 0). ``learn(run)`` is the loop: ``loop.learn`` in one process, or the
    learner serving actor processes (``minihil.roles``). ``run_eval`` evaluates the final policy;
    ``prog`` names the command in config.json's command line; ``build(cfg, clock)`` makes the
    parts (``wiring.build_run``; the learner process swaps the actor for a tally). The caller holds the folder's lock
    (``runfolder.exclusive``)."""
    run_dir = cfg.resume or cfg.out
    command = " ".join(shlex.quote(a) for a in ["python", "-m", prog] +
                       list(sys.argv[1:] if argv is None else argv))
    point = None
    if cfg.resume:  # read and check the whole folder before anything in it changes
        from minihil.metrics import EPISODE_COLUMNS, learner_columns_of
        if cfg.algo != "rlpd":
            raise ValueError(f"--resume {run_dir}: a {cfg.algo} run trains in one go and has no checkpoint; "
                             f"start it again with its command (config.json's 'command') and --overwrite")
        point = runfolder.check_resume(run_dir, STREAMS, EPISODE_COLUMNS,
                                       learner_columns_of(os.path.join(run_dir, runfolder.LEARNER)))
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
        runfolder.check_new_folder(cfg.out, cfg.overwrite, resumable=cfg.algo == "rlpd")
    run = build(cfg, clock)  # (nothing is written yet)
    if point is not None:
        check_reward(run, point["config"])
        restore_checkpoint(run, point)  # every buffer row checked (ReplayBuffer.load) before any write
        # The rest of the folder changes only once the resumed run has saved a checkpoint of its
        # own: a resume that fails before that leaves a finished run's policy.npz and config.json.
        run.after_checkpoint = lambda: resumed(run, command, point)
        start(run, point)
    else:
        if cfg.overwrite:
            runfolder.clear_run(run_dir)
        os.makedirs(run_dir, exist_ok=True)
        with runfolder.nothing_half_made(run_dir, "bc_policy.npz" if cfg.algo == "bc" else runfolder.CHECKPOINT):
            write_config(run, command)
            if cfg.algo == "bc":
                return train_bc(run, run_eval)
            start(run, point)  # the demos, then checkpoint 0
    learn(run)
    if run.after_checkpoint is not None:  # a resume that only evaluates again (no new checkpoint)
        run.after_checkpoint()
        run.after_checkpoint = None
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
    if hasattr(getattr(run.actor, "human", None), "close"):  # the viewer of a person in the loop, before its env
        run.actor.human.close()
    run.env.close()
    return summary


# ----------------------------------------------------------------------------------------------
# The BC baseline: the same demos, the same evaluation, no online data.

def train_bc(run: Run, run_eval=run_eval) -> dict:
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
