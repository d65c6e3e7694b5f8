"""HG-DAgger (Kelly et al. 2019), the paper's main imitation baseline (HIL-SERL Section 4.3, Table 1).

    python -m minihil.hgdagger --reference runs/insert-state-rlpd-seed0-...   # match that HIL-SERL run

HG-DAgger is interactive imitation: the novice policy drives, a human expert watches and takes the
controls when the novice goes off course, and gives them back once it has corrected the course.
Every corrective action is a new label. The policy is then retrained, by plain supervised
learning, on the demonstrations and ALL corrections gathered so far (DAgger's data aggregation):

    D = demos
    policy = BC(D)
    for every episode:
        run the policy; where the human takes over, add (s, a_human) to D
        every ``retrain_every`` episodes: policy = BC(D)

HIL-SERL uses the same kind of human data but optimises a reward with RL. The paper compares them
on equal human effort: "we run it for the same number of episodes as our method and aim to
provide a comparable number of interventions per episode". Here the human is the scripted expert
(``minihil.human``) with the reference run's settings, and the match is exact by construction:

- episodes: as many as the reference run's metrics.csv has rows;
- interventions: the gate takes over at an off-course step (``hil.is_off_course``, the reference's
  ``itv_off_course``) for up to ``itv_max_steps`` steps, as long as the intervened steps so far do
  not exceed the reference's up to this episode (at most ``itv_max_per_episode`` per episode).
  So HG-DAgger never gets more corrections than HIL-SERL had; it gets as many whenever its
  policy goes off course often enough (eval.json's ``reference`` entry records both totals).

The same seed gives the same demonstrations as the reference run (the ``demo`` random stream of
``train.make_rngs``). The supervised learner is ``minihil.bc`` (its classification head learns the
gripper of pick_insert). The run folder: config.json, metrics.csv (the same columns as a HIL-SERL
run's, so ``minihil.plot`` draws both), visited.npz (every state the training episodes visited, for
``minihil.analysis``'s heatmaps), bc_policy.npz (the final policy) and eval.json (the policy
alone on the evaluation seeds, as ``train`` evaluates). It trains in one go: a run stopped half-way
is started again.
"""
import dataclasses
import os
import shlex
import sys
import time
import typing
from dataclasses import dataclass

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as train: one BLAS thread
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from minihil import cli, runfolder  # noqa: E402
from minihil.hil import is_off_course  # noqa: E402

VISITED = runfolder.VISITED  # "visited.npz": obs/<key> (T, ...), action (T, A) executed, intervened (T,), episode (T,), step (T,)
HGDAGGER_FILES = (VISITED,)


@dataclass
class HGDAggerConfig:
    """Settings of one HG-DAgger run, matched to a HIL-SERL run (``--reference``)."""
    reference: str = ""
    """the HIL-SERL run folder to match: its task, observations, seed, demos and scripted human come from its config.json, the number of episodes and of intervened steps from its metrics.csv"""
    out: typing.Optional[str] = None
    """run folder; default <reference>-hgdagger"""
    retrain_every: int = cli.field(10, low=1)
    """training episodes between two retrainings on demos + corrections"""
    bc_steps: typing.Optional[int] = cli.field(None, low=1)
    """gradient steps of each (re)training; default the reference's --bc-steps"""
    eval_trials: typing.Optional[int] = cli.field(None, low=0, high=100_000)
    """evaluation episodes of the final policy (0: none); default the reference's"""
    overwrite: bool = False
    """replace a run already in --out"""


# ----------------------------------------------------------------------------------------------
# The reference run: how many episodes, how many intervened steps in each.

def reference_budget(run_dir: str) -> dict:
    """What HG-DAgger must match, read from a HIL-SERL run folder.

    Returns ``{"cfg": TrainConfig, "episodes": E, "intervened": (E,) int}``: the run's resolved
    settings and, per finished training episode of its metrics.csv, the intervened steps
    (intervention rate x episode length, the length being the step difference). ValueError naming
    the folder when it is not a finished RLPD run."""
    from minihil.metrics import EPISODE_COLUMNS
    from minihil.settings import load_run_config
    cfg = load_run_config(run_dir)
    if cfg.algo != "rlpd":
        raise ValueError(f"--reference {run_dir}: a {cfg.algo} run; HG-DAgger is matched to a HIL-SERL (rlpd) run")
    rows = runfolder.read_rows(os.path.join(run_dir, runfolder.METRICS), EPISODE_COLUMNS)
    if not rows:
        raise ValueError(f"--reference {run_dir}: its metrics.csv has no finished episode to match")
    steps = np.array([r["step"] for r in rows], np.int64)                      # (E,)
    lengths = np.diff(np.concatenate([[0], steps]))                            # (E,)
    rates = np.array([r["episode/intervention_rate"] for r in rows], np.float64)
    intervened = np.rint(rates * lengths).astype(np.int64)                     # (E,)
    return {"cfg": cfg, "episodes": len(rows), "intervened": intervened}


class GatedHuman:
    """HG-DAgger's expert gate: takes over at an off-course step for up to ``max_steps`` steps,
    within a budget of intervened steps set before each episode (``budget``).

    Unlike HIL-SERL's ``hil.ScriptedHuman`` it does not take over less as the policy improves:
    HG-DAgger's human corrects every mistake it sees, up to the effort the comparison allows.
    It has the ``hil.Human`` methods (reset, intervene, end_episode).
    """

    def __init__(self, expert, off_course: float, max_steps: int):
        self.expert, self.off_course, self.max_steps = expert, float(off_course), int(max_steps)
        self.budget = 0   # intervened steps this episode may still use
        self._left = 0    # steps left in the current takeover

    def reset(self, rng=None):
        self._left = 0
        self.expert.reset()

    def intervene(self, env, obs, policy_action):
        expert_action = np.asarray(self.expert.act(env, obs), dtype=np.float32)  # watches every step
        if self._left == 0 and self.budget > 0 and is_off_course(policy_action, expert_action, self.off_course):
            self._left = min(self.max_steps, self.budget)
        if self._left == 0:
            return None
        self._left -= 1
        self.budget -= 1
        return expert_action

    def end_episode(self, success):
        self._left = 0


def episode_budget(target_cumulative: int, used: int, cap: int) -> int:
    """Intervened steps the next episode may use: what keeps the total at or below the reference's
    total up to this episode (``target_cumulative``), at most ``cap`` per episode."""
    return int(max(0, min(cap, target_cumulative - used)))


# ----------------------------------------------------------------------------------------------
# The run

def resolve(hcfg: HGDAggerConfig) -> HGDAggerConfig:
    if not hcfg.reference:
        raise ValueError("--reference: give the HIL-SERL run folder to match (python -m minihil.train ... --out DIR)")
    cli.check(hcfg)
    out = hcfg.out or hcfg.reference.rstrip("/") + "-hgdagger"
    return dataclasses.replace(hcfg, out=out)


def train_hgdagger(hcfg: HGDAggerConfig, argv=None) -> dict:
    """Run HG-DAgger matched to ``hcfg.reference`` into ``hcfg.out``; returns eval.json's dict (the
    counters alone with 0 evaluation trials). The folder has one writer (``runfolder.exclusive``)."""
    hcfg = resolve(hcfg)
    clock = time.time()
    ref = reference_budget(hcfg.reference)
    with runfolder.exclusive(hcfg.out):
        runfolder.check_new_folder(hcfg.out, hcfg.overwrite, resumable=False)
        if hcfg.overwrite:
            runfolder.clear_run(hcfg.out)
            for name in HGDAGGER_FILES:
                if os.path.exists(os.path.join(hcfg.out, name)):
                    os.remove(os.path.join(hcfg.out, name))
        with runfolder.nothing_half_made(hcfg.out, "bc_policy.npz"):  # (a failure leaves no half run)
            return _train(hcfg, ref, clock, argv)


def _retrain(cfg, data: dict, keys: list, env, rngs: dict, steps: int):
    """BC (``minihil.bc``) on every (obs, action) pair in ``data`` so far: the supervised step of
    HG-DAgger. From pixels, a fresh image encoder trained with the policy (as ``train --algo bc``)."""
    from minihil import bc
    from minihil.wiring import make_pixel_encoder
    obs = {k: np.concatenate(data["obs"][k]) for k in keys}                     # (N, ...)
    actions = np.concatenate(data["action"])                                   # (N, A)
    encoder = make_pixel_encoder(env, rngs["bc"]) if cfg.obs == "pixels" else None
    crop = rngs["crop"] if cfg.obs == "pixels" and cfg.augment != "none" else None
    overrides = {"batch_size": cfg.batch_size, "hidden_dims": None if cfg.hidden is None else (cfg.hidden, cfg.hidden)}
    bc_cfg = dataclasses.replace(bc.BCConfig(), **{k: v for k, v in overrides.items() if v is not None})
    return bc.train_bc(obs, actions, obs_keys=None if encoder else keys, config=bc_cfg, steps=steps,
                       rng=rngs["bc"], encoder=encoder, crop_rng=crop,
                       n_grippers=int(getattr(env, "n_grippers", 0)))


def _train(hcfg: HGDAggerConfig, ref: dict, clock: float, argv) -> dict:
    from minihil import loop, wiring as W
    from minihil.actor import EVAL_SEED_BASE
    from minihil.metrics import EpisodeLog
    from minihil.progress import Ticker, WatchedEnv
    cfg = dataclasses.replace(ref["cfg"], algo="bc", out=hcfg.out, resume=None, overwrite=False,
                              eval_trials=ref["cfg"].eval_trials if hcfg.eval_trials is None else hcfg.eval_trials,
                              bc_steps=ref["cfg"].bc_steps if hcfg.bc_steps is None else hcfg.bc_steps)
    os.makedirs(hcfg.out, exist_ok=True)
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "minihil.hgdagger"] +
                       list(sys.argv[1:] if argv is None else argv))
    runfolder.write_json(os.path.join(hcfg.out, runfolder.CONFIG), {
        "algo": "hgdagger", "train": dataclasses.asdict(cfg), "hgdagger": dataclasses.asdict(hcfg),
        "reference": {"run": hcfg.reference, "episodes": ref["episodes"],
                      "intervened_steps": int(ref["intervened"].sum())}, "command": command})
    env = W.make_env(cfg)
    keys = W.policy_keys(env.observation_space, cfg.obs)
    rngs = W.make_rngs(cfg.seed)  # the same streams as the reference run: the same demos
    demos = loop.collect_demos(env, W.make_expert(cfg, rngs["demo"]), cfg.demos, rngs["demo"], keys)[0] \
        if cfg.demos else []
    data = {"obs": {k: [ep["obs"][k] for ep in demos] for k in keys}, "action": [ep["action"] for ep in demos]}
    n_demo = int(sum(len(ep["action"]) for ep in demos))
    print(f"hgdagger: {len(demos)} demos ({n_demo} transitions); matching {ref['episodes']} episodes and "
          f"{int(ref['intervened'].sum())} intervened steps of {hcfg.reference}", flush=True)
    if not n_demo and not ref["intervened"].sum():
        raise ValueError(f"--reference {hcfg.reference}: no demos and no interventions to learn from")
    human = GatedHuman(W.make_expert(cfg, rngs["human"]), cfg.itv_off_course, cfg.itv_max_steps)
    log = EpisodeLog(os.path.join(hcfg.out, runfolder.METRICS), dt=env.dt)
    policy = _retrain(cfg, data, keys, env, rngs, cfg.bc_steps) if n_demo else None
    watched = WatchedEnv(env, Ticker("hgdagger", ref["episodes"], "episodes"))
    target = np.cumsum(ref["intervened"])                                        # (E,)
    visited = {"obs": {k: [] for k in keys}, "action": [], "intervened": [], "episode": []}
    used = steps = corrections_since = 0
    for e in range(ref["episodes"]):
        human.budget = episode_budget(int(target[e]), used, cfg.itv_max_per_episode)
        obs, _ = watched.reset(seed=int(rngs["env"].integers(0, EVAL_SEED_BASE)))
        human.reset()
        length = itv = 0
        while True:
            # ---------------- ALGO LOGIC: the novice acts, the human gates ----------------
            batch = {k: np.asarray(obs[k])[None] for k in keys}                   # a batch of one
            a_novice = (np.asarray(policy.act(batch), np.float32)[0] if policy is not None
                        else np.zeros(env.action_space.shape, np.float32))        # (A,)
            a_human = human.intervene(env, obs, a_novice)
            action = np.clip(a_novice if a_human is None else a_human, env.action_space.low, env.action_space.high)
            if a_human is not None:  # a correction: a new label for the supervised learner
                for k in keys:
                    data["obs"][k].append(batch[k])
                data["action"].append(action[None].astype(np.float32))
                corrections_since += 1
            # ------------------------------------------------------------------------------
            for k in keys:
                visited["obs"][k].append(np.asarray(obs[k]))
            visited["action"].append(np.asarray(action, np.float32))
            visited["intervened"].append(a_human is not None)
            visited["episode"].append(e + 1)
            obs, _, terminated, truncated, info = watched.step(action)
            length, itv, steps = length + 1, itv + int(a_human is not None), steps + 1
            if terminated or truncated:
                break
        human.end_episode(bool(info.get("success", False)))
        used += itv
        log.add(steps, bool(info.get("success", False)), length, itv)
        last = e + 1 == ref["episodes"]
        if corrections_since and ((e + 1) % hcfg.retrain_every == 0 or last):
            # ---------------- ALGO LOGIC: retrain on demos + all corrections ----------------
            policy = _retrain(cfg, data, keys, env, rngs, cfg.bc_steps)
            corrections_since = 0
    watched.ticker.done(f"{used} intervened steps (reference {int(ref['intervened'].sum())})")
    runfolder.save_npz(os.path.join(hcfg.out, VISITED), {
        **{f"obs/{k}": np.stack(v) for k, v in visited["obs"].items()},
        "action": np.stack(visited["action"]), "intervened": np.array(visited["intervened"], bool), "episode": np.array(visited["episode"], np.int64),
        "step": np.arange(1, steps + 1, dtype=np.int64)})
    if policy is None:
        raise ValueError(f"--reference {hcfg.reference}: no demos and no correction was made; nothing to learn")
    policy.save(os.path.join(hcfg.out, "bc_policy.npz"))
    counters = {"env_transitions": steps, "demo_transitions": n_demo, "intervention_transitions": used,
                "episodes": ref["episodes"], "updates": cfg.bc_steps, "wall_seconds": time.time() - clock,
                "reference": {"run": hcfg.reference, "episodes": ref["episodes"],
                              "intervention_transitions": int(ref["intervened"].sum())}}
    from minihil.metrics import plot_curves
    plot_curves(os.path.join(hcfg.out, runfolder.CURVES), log.rows,
                title=f"{cfg.task} {cfg.obs} HG-DAgger seed {cfg.seed}: running averages over 20 training episodes")
    env.close()
    if cfg.eval_trials == 0:
        return counters

    def act(o):
        return np.asarray(policy.act({k: np.asarray(o[k])[None] for k in keys}), np.float32)[0]

    summary = evaluate_policy(cfg, act, counters)
    runfolder.write_json(os.path.join(hcfg.out, runfolder.EVAL), summary)
    plot_curves(os.path.join(hcfg.out, runfolder.CURVES), log.rows, evaluation=summary,
                title=f"{cfg.task} {cfg.obs} HG-DAgger seed {cfg.seed}: running averages over 20 training episodes")
    print(f"eval: success {summary['success_rate']:.2f} over {summary['eval_trials']} trials -> {hcfg.out}", flush=True)
    return summary


def evaluate_policy(cfg, act, counters: dict) -> dict:
    """eval.json's dict for ``act`` (the final policy alone) on ``cfg.eval_trials`` evaluation seeds,
    judged by the simulator: the same episodes and fields as ``train``'s evaluation
    (``actor.evaluate``, ``metrics.eval_summary``), with ``algo: hgdagger``."""
    from minihil.actor import EVAL_SEED_BASE, evaluate
    from minihil.metrics import eval_summary
    from minihil.progress import Ticker, WatchedEnv
    from minihil.wiring import make_env
    env = make_env(cfg, evaluation=True)
    seeds = [EVAL_SEED_BASE + i for i in range(cfg.eval_trials)]
    watched = WatchedEnv(env, Ticker("eval", cfg.eval_trials, "episodes"))
    result = evaluate(watched, act, seeds)
    watched.ticker.done()
    watched.close()
    return {"algo": "hgdagger", "task": cfg.task, "obs": cfg.obs, "seed": cfg.seed,
            **eval_summary(seeds, result["success"], result["length"], env.dt), **counters}


def main(argv=None) -> int:
    hcfg = cli.parse_dataclass(HGDAggerConfig, argv, prog="python -m minihil.hgdagger",
                               description=__doc__.split("\n")[0])
    return cli.run_command("minihil.hgdagger", lambda: train_hgdagger(hcfg, argv), errors=(ValueError,))


if __name__ == "__main__":
    sys.exit(main())
