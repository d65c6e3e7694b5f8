"""``python -m minihil.train``: HIL-SERL's training loop (Sections 3.1-3.4, Fig. 2), in one process.

With ``--processes`` the command supervises a learner and actor processes instead
(``minihil.processes``, ``minihil.roles``); the run folder is the same.

    python -m minihil.train --task flip                    # the paper's system: cameras + learned reward
    python -m minihil.train --task insert --obs state --seed 0
    python -m minihil.train --task flip --algo bc          # the BC baseline on the same demos (pixels)
    python -m minihil.train --resume runs/<folder>         # continue from its checkpoint
    python -m minihil.train --task insert --obs state --processes --actors 2   # learner + 2 actor processes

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
import dataclasses  # noqa: F401  (train.dataclasses, for older callers)
import os
import sys
import time

# One BLAS thread unless the user chose: on this shared 2-core machine one RLPD update took
# 148 ms with one OpenBLAS thread and 2453 ms with the default two (threads spin while the env
# and other jobs hold the cores). Effective only when numpy is not imported yet, as with -m.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from minihil import cli, runfolder  # noqa: E402
from minihil.actor import EVAL_SEED_BASE  # noqa: E402  (evaluation seeds are EVAL_SEED_BASE + i)
# The run's ideas live in their own modules; their names are re-exported here, so that
# ``from minihil.train import TrainConfig, load_policy, build_run, ...`` keeps working.
from minihil.loop import (TrainingStopped, checkpoint, collect_demos, demonstrations,  # noqa: E402,F401
                          elapsed, finish_curves, learn, progress_text, restore_checkpoint, run_eval,
                          save_policy, start)
from minihil.runner import check_reward, reward_record, run_training, train_bc, write_config  # noqa: E402,F401
from minihil.runfolder import CHECKPOINT, POLICY  # noqa: E402,F401  (names kept for callers)
from minihil.settings import (CHOICES, OBS_DEFAULTS, PAPER_HUMAN, PAPER_STEPS, PEOPLE,  # noqa: E402,F401
                              RESUMABLE, TrainConfig, build_parser, check_flags_apply, config_for_resume, field_docs,
                              load_run_config, parse_args, resolve, saved_config)
from minihil.wiring import (STREAMS, Run, _load_npz, agent_config, buffer_extras, build_run,  # noqa: E402,F401
                            check_memory, grasp_config, load_policy, make_agent, make_buffer, make_env,
                            make_expert, make_featurize, make_human, make_pixel_encoder, make_rngs, only,
                            policy_keys, reward_module, rng_states, set_rng_states)


def train(cfg: TrainConfig, argv=None) -> dict:
    """Run one experiment into ``cfg.out`` (or continue ``cfg.resume``); returns eval.json's dict
    (the counters alone with ``eval_trials`` 0). The run folder has one writer: a second train on
    it while this one runs is refused (``runfolder.exclusive``)."""
    clock = time.time()  # wall time counts from here: demonstrations included
    cfg = resolve(cfg)
    if cfg.processes:  # the learner process holds the folder's lock and writes it (minihil.processes)
        if cfg.algo != "rlpd":
            raise ValueError(f"--processes runs RLPD's actors and learner; --algo {cfg.algo} has no actors")
        from minihil import processes
        return processes.supervise(cfg)
    with runfolder.exclusive(cfg.resume or cfg.out):
        # (run_eval looked up here, at each call, so that a test may replace train.run_eval)
        return run_training(cfg, argv, clock, run_eval=lambda *a: run_eval(*a))


def main(argv=None) -> int:
    if any(a == "--ray" or a.startswith("--ray=") for a in (sys.argv[1:] if argv is None else argv)):
        from minihil import ray_cluster  # many machines, on Ray (optional extra: pip install -e '.[ray]')
        return ray_cluster.main(argv)
    cfg, given = parse_args(argv)

    def body():
        if not cfg.resume:  # (--resume refuses these flags itself: the run's settings are kept)
            check_flags_apply(cfg, given)
        train(config_for_resume(cfg.resume, cfg, given) if cfg.resume else cfg, argv)
    from minihil.teleop import ViewerGone  # (a person's viewer closed: the run stops with a message)
    return cli.run_command("minihil.train", body, errors=(TrainingStopped, ValueError, ViewerGone))


if __name__ == "__main__":
    sys.exit(main())
