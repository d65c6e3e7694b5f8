"""``python -m minihil.experiments table``: the cells of the paper's Table 1(b) that make sense in simulation.

    python -m minihil.experiments table --task insert --seeds 0 1 2          # the README's size
    python -m minihil.experiments table --task flip --seeds 0 --quick        # minutes, for a tutorial
    python -m minihil.experiments table --task insert --seeds 1 --cells hilserl no_itv   # some cells only

Table 1(b) compares HIL-SERL with baselines and with itself ablated. The cells run here, each one
run folder per seed (``OUT/<cell>/seed<k>``):

    bc              BC on ``--bc-demos`` (200) expert demonstrations ("flat" BC, ``train --algo bc``)
    hgdagger        HG-DAgger with the same episodes and interventions as the hilserl cell (``minihil.hgdagger``)
    no_demo_no_itv  HIL-SERL from scratch: no demonstrations, no interventions (``--demos 0 --human none``)
    no_itv          HIL-SERL with the 20 demonstrations, no interventions (``--human none``)
    hilserl         HIL-SERL: 20 demonstrations and the scripted human's interventions (``--human scripted``)

The paper's DP, IBRL, Residual RL and DAPG columns need other learners and are not run. In the
paper, object flipping had no interventions (its HIL-SERL and "no itv" are one configuration) and
its HG-DAgger column is flat BC; here every task runs every cell the same way, so flip's hilserl
cell DOES get the scripted human, and flip's HG-DAgger is matched to that run.

A finished cell (its eval.json there, made with the same settings) is skipped; a half-finished
RLPD cell is continued (``train --resume``: the run folder's checkpoint); a half-finished BC or
HG-DAgger cell, which train in one go, is started again. A folder whose config.json holds other
settings is refused, naming it. ``--cells`` runs some cells only (so that two commands, e.g. on
the two cores of a laptop, can share one ``--out``); the results are written once every cell of
every seed is done. At the end: ``OUT/results.md`` (success over the evaluation trials
and cycle time, mean and spread over seeds, next to the paper's numbers), ``OUT/results.json``
(every number of it, with each run's) and ``OUT/learning_curves.png`` (mean over seeds with a
band, ``minihil.plot``).
"""
import argparse
import dataclasses
import os
import sys
import time
import typing
from dataclasses import dataclass

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as train: one BLAS thread
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from minihil import cli, runfolder  # noqa: E402

CELLS = ("bc", "hgdagger", "no_demo_no_itv", "no_itv", "hilserl")  # hilserl runs before hgdagger (its reference)
ORDER = ("hilserl", "no_itv", "no_demo_no_itv", "hgdagger", "bc")
LABELS = {"bc": "BC (flat, {bc_demos} demos)", "hgdagger": "HG-DAgger", "no_demo_no_itv": "HIL-SERL no demo no itv",
          "no_itv": "HIL-SERL no itv", "hilserl": "HIL-SERL"}
# HIL-SERL Table 1(b), success rate (%) over 100 trials: RAM insertion and object flipping (the
# tasks minihil's insert and flip stand for). Flip's HG-DAgger column is flat BC (Section 4.3).
PAPER_TABLE_1B = {"insert": {"hgdagger": 29, "bc": 12, "no_demo_no_itv": 0, "no_itv": 48, "hilserl": 100},
                  "flip": {"hgdagger": 46, "bc": 46, "no_demo_no_itv": 0, "no_itv": 100, "hilserl": 100}}
# Table 1(a), cycle time (s) for the same tasks: BC (HG-DAgger for RAM insertion) against HIL-SERL.
PAPER_CYCLE_1A = {"insert": {"hgdagger": 8.3, "hilserl": 4.8}, "flip": {"bc": 3.9, "hilserl": 3.8}}
QUICK = {"steps": 300, "hidden": 64, "eval_trials": 10, "bc_demos": 20, "bc_steps": 300, "retrain_every": 5,
         "batch_size": 64}


@dataclass
class TableConfig:
    """Settings of ``python -m minihil.experiments table`` (the seeds are ``--seeds 0 1 2``)."""
    task: str = "insert"
    """task: flip, insert or pick_insert"""
    obs: str = "state"
    """observations of every cell: state (fast) or pixels (the paper's; hours per cell on a laptop CPU)"""
    steps: int = cli.field(6000, low=1)
    """online transitions of each HIL-SERL cell (the README's Learning figures used 6000)"""
    eval_trials: int = cli.field(100, low=1, high=100_000)
    """evaluation episodes per run (the paper: 100 trials)"""
    demos: int = cli.field(20, low=1, high=10_000)
    """demonstrations of the hgdagger, no_itv and hilserl cells (the paper: 20-30)"""
    bc_demos: int = cli.field(200, low=1, high=10_000)
    """demonstrations of the flat BC cell (the paper: 200)"""
    num_qs: int = cli.field(2, low=2, high=100)
    """critics of the HIL-SERL cells (2: the official HIL-SERL code's ensemble, as the README's runs)"""
    utd: float = cli.field(0.5, low=0, low_open=True, high=100)
    """updates per online transition of the HIL-SERL cells"""
    hidden: typing.Optional[int] = cli.field(None, low=1, high=8192)
    """hidden layer width of every network; default RLPDConfig's / BCConfig's (256)"""
    batch_size: typing.Optional[int] = cli.field(None, low=2, high=65_536)
    """batch size of every learner; default theirs (256)"""
    bc_steps: int = cli.field(2000, low=1)
    """gradient steps of BC and of each HG-DAgger retraining"""
    retrain_every: int = cli.field(10, low=1)
    """HG-DAgger: episodes between retrainings"""
    checkpoints: int = cli.field(6, low=1, high=1000)
    """checkpoints kept by the hilserl cell over its budget (--checkpoint-every steps/this, --keep-checkpoints), for python -m minihil.analysis"""
    quick: bool = False
    """a tutorial's size, minutes in all: 300 transitions, hidden 64, batch 64, 10 evaluation trials, BC on 20 demos (overrides those settings)"""
    out: typing.Optional[str] = None
    """folder of the table's runs and results; default runs/table-<task>-<obs>[-quick]"""


def resolve(cfg: TableConfig) -> TableConfig:
    cli.check(cfg)
    if cfg.task not in ("flip", "insert", "pick_insert"):
        raise ValueError(f"--task must be flip, insert or pick_insert, got {cfg.task!r}")
    if cfg.quick:
        cfg = dataclasses.replace(cfg, **QUICK)
    out = cfg.out or os.path.join("runs", f"table-{cfg.task}-{cfg.obs}" + ("-quick" if cfg.quick else ""))
    return dataclasses.replace(cfg, out=out)


def cell_dir(cfg: TableConfig, cell: str, seed: int) -> str:
    return os.path.join(cfg.out, cell, f"seed{seed}")


def cell_train_config(cfg: TableConfig, cell: str, seed: int):
    """The ``train.TrainConfig`` of an RLPD or BC cell (HG-DAgger's is ``cell_hgdagger_config``)."""
    from minihil.settings import TrainConfig
    common = dict(task=cfg.task, obs=cfg.obs, seed=seed, steps=cfg.steps, eval_trials=cfg.eval_trials, demos=cfg.demos,
                  num_qs=cfg.num_qs, utd=cfg.utd, hidden=cfg.hidden, batch_size=cfg.batch_size, gif=False,
                  bc_steps=cfg.bc_steps, out=cell_dir(cfg, cell, seed),
                  checkpoint_every=max(1, cfg.steps // cfg.checkpoints))
    # ---------------- the cells: small differences of one config ----------------
    cells = {"hilserl": dict(human="scripted", keep_checkpoints=True),
             "no_itv": dict(human="none"),
             "no_demo_no_itv": dict(human="none", demos=0),  # (overrides common's demos)
             "bc": dict(algo="bc", demos=cfg.bc_demos, human="none")}
    # -----------------------------------------------------------------------------
    return TrainConfig(**{**common, **cells[cell]})


def cell_hgdagger_config(cfg: TableConfig, seed: int):
    from minihil.hgdagger import HGDAggerConfig
    return HGDAggerConfig(reference=cell_dir(cfg, "hilserl", seed), out=cell_dir(cfg, "hgdagger", seed),
                          retrain_every=cfg.retrain_every, bc_steps=cfg.bc_steps, eval_trials=cfg.eval_trials)


# ----------------------------------------------------------------------------------------------
# One cell: skip it, continue it, or run it.

def _settings(run_dir: str) -> dict | None:
    """The saved ``train`` settings of a folder (None when it holds no config.json)."""
    if not os.path.isfile(os.path.join(run_dir, runfolder.CONFIG)):
        return None
    return runfolder.read_config(run_dir)


def _same(saved: dict, wanted: dict, path: str) -> None:
    """Refuse a folder whose saved settings differ from the cell's. Compared: the resolved values
    (``preset`` only picks defaults, which are compared themselves), and only the settings the
    saved run knew (a setting added to minihil later is not a difference)."""
    skip = ("out", "resume", "overwrite", "preset")
    keys = sorted(k for k in wanted if k not in skip and k in saved and saved[k] != wanted[k])
    if keys:
        raise ValueError(f"{path} holds a run with other settings ({', '.join(f'{k}: {saved.get(k)!r} there, {wanted[k]!r} here' for k in keys)}); "
                         f"give another --out, or delete that folder")


def cell_status(run_dir: str, eval_trials: int) -> str:
    """``"done"`` (eval.json over ``eval_trials`` trials there), ``"partial"`` (a run started) or ``"new"``."""
    try:
        ev = runfolder.read_json(os.path.join(run_dir, runfolder.EVAL), "eval.json")
        if ev.get("eval_trials") == eval_trials:
            return "done"
    except ValueError:
        pass
    return "partial" if os.path.isdir(run_dir) and runfolder.holds_run(run_dir) else "new"


def run_cell(cfg: TableConfig, cell: str, seed: int) -> str:
    """Run, continue or skip one cell; returns what was done: ``skipped``, ``resumed``, ``ran``."""
    from minihil import hgdagger, settings
    from minihil import train as T  # (the one module above the train command: it runs it)
    path = cell_dir(cfg, cell, seed)
    status = cell_status(path, cfg.eval_trials)
    saved = _settings(path) if status != "new" else None
    if cell == "hgdagger":
        hcfg = cell_hgdagger_config(cfg, seed)
        if saved is not None:
            _same(saved.get("hgdagger", {}), dataclasses.asdict(hgdagger.resolve(hcfg)), path)
        if status == "done":
            return "skipped"
        hgdagger.train_hgdagger(dataclasses.replace(hcfg, overwrite=status == "partial"),
                                argv=["--reference", hcfg.reference, "--out", hcfg.out])
        return "ran"
    tcfg = cell_train_config(cfg, cell, seed)
    if saved is not None:
        _same(saved.get("train", {}), dataclasses.asdict(settings.resolve(tcfg)), path)
    if status == "done":
        return "skipped"
    argv = ["--task", cfg.task, "--obs", cfg.obs, "--seed", str(seed), "--out", path]  # (config.json's record)
    if status == "partial" and tcfg.algo == "rlpd" and os.path.isdir(runfolder.checkpoint_path(path)):
        T.train(settings.config_for_resume(path, tcfg, {"resume"}), argv=["--resume", path])
        return "resumed"
    T.train(dataclasses.replace(tcfg, overwrite=status == "partial"), argv=argv)
    return "ran"


# ----------------------------------------------------------------------------------------------
# The results: mean and spread over seeds.

def spread(values: list) -> dict:
    """``{"mean", "std" (sample, ddof 1; 0 for one value), "min", "max", "n"}`` of the non-None
    values (all None when there are none)."""
    v = np.array([x for x in values if x is not None], np.float64)
    if not len(v):
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "n": int(len(v))}


def collect(cfg: TableConfig, seeds: list) -> dict:
    """results.json's dict: per cell, each seed's eval.json numbers and their spread over seeds."""
    cells = {}
    for cell in ORDER:
        runs = []
        for seed in seeds:
            ev = runfolder.read_json(os.path.join(cell_dir(cfg, cell, seed), runfolder.EVAL), "eval.json")
            runs.append({"seed": seed, "success_rate": ev["success_rate"], "mean_cycle_time_s": ev["mean_cycle_time_s"],
                         "env_transitions": ev.get("env_transitions"), "episodes": ev.get("episodes"),
                         "intervention_transitions": ev.get("intervention_transitions"),
                         "demo_transitions": ev.get("demo_transitions"), "wall_seconds": ev.get("wall_seconds")})
        cells[cell] = {"label": LABELS[cell].format(bc_demos=cfg.bc_demos), "runs": runs,
                       "success_rate": spread([r["success_rate"] for r in runs]),
                       "mean_cycle_time_s": spread([r["mean_cycle_time_s"] for r in runs]),
                       "paper_success_pct": PAPER_TABLE_1B.get(cfg.task, {}).get(cell),
                       "paper_cycle_time_s": PAPER_CYCLE_1A.get(cfg.task, {}).get(cell)}
    return {"task": cfg.task, "obs": cfg.obs, "seeds": list(seeds), "settings": dataclasses.asdict(cfg),
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "cells": cells}


def _pm(s: dict, fmt: str) -> str:
    if s["mean"] is None:
        return "-"
    return f"{s['mean']:{fmt}} ± {s['std']:{fmt}}" if s["n"] > 1 else f"{s['mean']:{fmt}}"


def results_markdown(results: dict) -> str:
    """results.md: one row per cell."""
    r = results
    lines = [f"# Table 1(b) in simulation: {r['task']}, {r['obs']} observations, seeds {' '.join(map(str, r['seeds']))}",
             "", f"Made {r['date_utc']} UTC by `python -m minihil.experiments table` (settings in results.json).",
             "Success: the final policy alone (mean action, no human) over "
             f"{r['settings']['eval_trials']} evaluation episodes on unseen seeds, ground truth; mean ± sample std over "
             "seeds, each seed's in brackets. Cycle time: mean over the successful episodes (s). "
             "Paper: HIL-SERL Table 1(b) success (%), Table 1(a) cycle time (s), real robot.", "",
             "| method | success | per seed | cycle time (s) | interventions (steps) | paper success (%) | paper cycle (s) |",
             "|---|---|---|---|---|---|---|"]
    for cell in ORDER:
        c = r["cells"][cell]
        per = ", ".join("-" if x["success_rate"] is None else f"{x['success_rate']:.2f}" for x in c["runs"])
        itv = ", ".join(str(x["intervention_transitions"]) for x in c["runs"])
        paper = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731
        lines.append(f"| {c['label']} | {_pm(c['success_rate'], '.2f')} | [{per}] | {_pm(c['mean_cycle_time_s'], '.2f')} "
                     f"| {itv} | {paper(c['paper_success_pct'])} | {paper(c['paper_cycle_time_s'])} |")
    return "\n".join(lines) + "\n"


def write_results(cfg: TableConfig, seeds: list) -> dict:
    from minihil import plot
    results = collect(cfg, seeds)
    runfolder.write_json(os.path.join(cfg.out, "results.json"), results)
    runfolder.atomic_write(os.path.join(cfg.out, "results.md"), lambda f: f.write(results_markdown(results)))
    groups = {results["cells"][c]["label"]: [cell_dir(cfg, c, s) for s in seeds] for c in ORDER}
    plot.plot_runs(groups, os.path.join(cfg.out, "learning_curves.png"),
                   title=f"{cfg.task} ({cfg.obs}): Table 1(b) cells, mean over seeds {', '.join(map(str, seeds))} "
                         f"(band: min-max), running averages over 20 training episodes")
    return results


RUN_ORDER = ("hilserl", "hgdagger", "no_itv", "no_demo_no_itv", "bc")  # hgdagger needs its hilserl cell first


def run_table(cfg: TableConfig, seeds: list, cells=None) -> dict | None:
    """Every cell (or those in ``cells``) for every seed, skipping finished ones; then results.md /
    .json / the figure once every cell of every seed is done (None when some are not: two
    ``--cells`` commands may share one ``--out``, the table being written by the last)."""
    cfg = resolve(cfg)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds: give distinct seeds >= 0, got {seeds}")
    cells = list(RUN_ORDER) if cells is None else list(cells)
    unknown = sorted(set(cells) - set(CELLS))
    if unknown or not cells:
        raise ValueError(f"--cells: give some of {', '.join(RUN_ORDER)}, got {cells}")
    if "hgdagger" in cells and "hilserl" not in cells:
        missing = [s for s in seeds if cell_status(cell_dir(cfg, "hilserl", s), cfg.eval_trials) != "done"]
        if missing:
            raise ValueError(f"--cells hgdagger is matched to the hilserl cell, which is not finished for seed(s) "
                             f"{missing} in {cfg.out}; run --cells hilserl first (or both)")
    os.makedirs(cfg.out, exist_ok=True)
    jobs = [(cell, seed) for seed in seeds for cell in RUN_ORDER if cell in cells]
    t0 = time.time()
    for i, (cell, seed) in enumerate(jobs, 1):
        print(f"table: cell {i}/{len(jobs)}: {cell} seed {seed} -> {cell_dir(cfg, cell, seed)} "
              f"(elapsed {time.time() - t0:.0f} s)", flush=True)
        done = run_cell(cfg, cell, seed)
        print(f"table: {cell} seed {seed}: {done}", flush=True)
    todo = [(c, s) for s in seeds for c in CELLS if cell_status(cell_dir(cfg, c, s), cfg.eval_trials) != "done"]
    if todo:
        print(f"table: results.md not written: {len(todo)} cell(s) not finished yet, e.g. {todo[0][0]} seed "
              f"{todo[0][1]} (run the same command without --cells to finish them)", flush=True)
        return None
    results = write_results(cfg, seeds)
    print(f"table: results in {os.path.join(cfg.out, 'results.md')} ({time.time() - t0:.0f} s)", flush=True)
    return results


def build_parser() -> argparse.ArgumentParser:
    parser = cli.dataclass_parser(TableConfig, prog="python -m minihil.experiments",
                                  description=__doc__.split("\n")[0],
                                  choices={"task": ("flip", "insert", "pick_insert"), "obs": ("state", "pixels")})
    parser.add_argument("command", choices=["table"], help="table: run Table 1(b)'s cells and write results.md")
    parser.add_argument("--seeds", type=cli.ranged(int, 0), nargs="+", default=[0],
                        help="seeds of every cell (one run folder each)")
    parser.add_argument("--cells", nargs="+", choices=RUN_ORDER, default=None,
                        help="run only these cells (default all); results.md is written once every cell is done")
    return parser


def main(argv=None) -> int:
    args = vars(build_parser().parse_args(argv))
    args.pop("command")
    seeds, cells = args.pop("seeds"), args.pop("cells")
    from minihil.loop import TrainingStopped
    return cli.run_command("minihil.experiments", lambda: run_table(TableConfig(**args), seeds, cells),
                           errors=(ValueError, TrainingStopped))


if __name__ == "__main__":
    sys.exit(main())
