"""``python -m minihil.plot RUN...``: the learning curves of several run folders together.

    python -m minihil.plot runs/a-seed0 runs/a-seed1 runs/b-seed0 --out curves.png

Runs with the same settings but for the seed form one group (the whole config.json but the seed,
the folder and the command line; its label: the method, HIL-SERL, "no itv", "no demo no itv",
HG-DAgger, BC, with the settings that set it apart from another group of that method; a folder
given twice, or two runs of one seed in a group, is refused); a group is drawn as the mean over
its seeds with a band from the lowest to the highest seed, for the running averages of metrics.csv
(success, cycle time, intervention rate, each over the last 20 training episodes, as the paper's
Fig. 5). Each seed's
curve is read as a step function of the online env steps (the value of the last finished episode),
and the mean is drawn where every seed has one. The evaluation (eval.json) is a diamond at the end:
the mean over seeds. A run without training episodes (BC) is a dashed line at its evaluation's
level. ``python -m minihil.experiments table`` draws its figure with ``plot_runs``. The numbers drawn are saved
next to the PNG (``<out>.json``).
"""
import argparse
import json
import os
import sys
import warnings

import numpy as np

from minihil import runfolder
from minihil.figures import COLORS, Figure

PANELS = (("avg20/success", "success rate", (0.0, 1.0)), ("avg20/cycle_time_s", "cycle time (s)", None),
          ("avg20/intervention_rate", "intervention rate", (0.0, 1.0)))
GRID = 120  # points of the common step axis


def run_label(run_dir: str) -> str:
    """A group label from a run's config.json: which Table 1(b) method it is."""
    return _method(runfolder.read_config(run_dir))


def _method(config: dict) -> str:
    t = config["train"]
    if config.get("algo") == "hgdagger":
        return "HG-DAgger"
    if t.get("algo") == "bc":
        return f"BC ({t.get('demos')} demos)"
    if not t.get("demos") and not t.get("demos_from") and t.get("human") == "none":
        return "HIL-SERL no demo no itv"
    return "HIL-SERL no itv" if t.get("human") == "none" else "HIL-SERL"


# What names one run rather than its method: runs alike in everything else are seeds of one group.
RUN_ONLY = {"train": ("seed", "out", "resume", "overwrite"), "hgdagger": ("reference", "out", "overwrite"),
            "": ("command", "resumed", "reference")}


def run_settings(config: dict) -> dict:
    """A run's config.json as ``{"section.setting": value}`` (``train``'s settings without the
    prefix) without ``RUN_ONLY``; ``steps`` is the budget of the last ``--resume``, if any."""
    flat = {}
    for section, value in config.items():
        if section in RUN_ONLY[""]:
            continue
        if not isinstance(value, dict):
            flat[section] = value
            continue
        for k, v in value.items():
            if k not in RUN_ONLY.get(section, ()):
                flat[k if section == "train" else f"{section}.{k}"] = v
    resumed = config.get("resumed")
    if isinstance(resumed, list) and resumed and isinstance(resumed[-1], dict) and "steps" in resumed[-1]:
        flat["steps"] = resumed[-1]["steps"]
    return flat


def read_run(run_dir: str) -> dict:
    """``{"rows": metrics.csv rows (maybe []), "eval": eval.json's dict or None}``."""
    from minihil.metrics import EPISODE_COLUMNS
    path = os.path.join(run_dir, runfolder.METRICS)
    rows = runfolder.read_rows(path, EPISODE_COLUMNS) if os.path.exists(path) else []
    try:
        ev = runfolder.read_json(os.path.join(run_dir, runfolder.EVAL), "eval.json")
    except ValueError:
        ev = None
    return {"rows": rows, "eval": ev}


def step_curve(rows: list, column: str, grid: np.ndarray) -> np.ndarray:
    """A metrics column as a step function of the online step, on ``grid`` (G,): the value of
    the last episode finished at or before each point; NaN before the first episode, after the
    last one, and where the value is empty."""
    steps = np.array([r["step"] for r in rows], np.float64)                     # (E,)
    vals = np.array([np.nan if r.get(column) is None else r[column] for r in rows], np.float64)
    idx = np.searchsorted(steps, grid, side="right") - 1                        # (G,)
    out = np.full(len(grid), np.nan)
    ok = (idx >= 0) & (grid <= steps[-1])  # (nothing after the run's last episode)
    out[ok] = vals[idx[ok]]
    return out


def seed_band(curves: list) -> tuple:
    """(mean, min, max) over seeds, each (G,); NaN where any seed has no value yet."""
    c = np.stack(curves)                                                        # (S, G)
    bad = np.isnan(c).any(axis=0)
    with warnings.catch_warnings():  # (columns where every seed is NaN: set to NaN below anyway)
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, lo, hi = np.nanmean(c, axis=0), np.nanmin(c, axis=0), np.nanmax(c, axis=0)
    for a in (mean, lo, hi):
        a[bad] = np.nan
    return mean, lo, hi


def _none(a):
    return [None if not np.isfinite(v) else float(v) for v in a]


def plot_runs(groups: dict, path: str, title: str = "", width: int = 1350, height: int = 420) -> dict:
    """Draw ``groups`` ({label: [run folders]}) into ``path`` (PNG); returns what was drawn (also
    written as ``path`` + ``.json``): the grid and per group and panel the mean, min and max, and
    the evaluation's mean and per-seed values."""
    data = {label: [read_run(d) for d in dirs] for label, dirs in groups.items()}
    last = max([r["rows"][-1]["step"] for runs in data.values() for r in runs if r["rows"]] + [1])
    grid = np.linspace(0.0, last, GRID)
    drawn = {"grid": grid.tolist(), "groups": {}}
    cycle_top = 1.0
    for label, runs in data.items():
        g = drawn["groups"][label] = {"runs": groups[label], "panels": {}}
        evs = [r["eval"] for r in runs if r["eval"]]
        g["eval_success"] = [e["success_rate"] for e in evs]
        g["eval_cycle_time_s"] = [e["mean_cycle_time_s"] for e in evs]
        g["last_step"] = max([r["rows"][-1]["step"] for r in runs if r["rows"]], default=None)
        if all(r["rows"] for r in runs):
            for column, _, _ in PANELS:
                mean, lo, hi = seed_band([step_curve(r["rows"], column, grid) for r in runs])
                g["panels"][column] = {"mean": _none(mean), "min": _none(lo), "max": _none(hi)}
                if column.endswith("cycle_time_s") and np.isfinite(hi).any():
                    cycle_top = max(cycle_top, float(np.nanmax(hi)))
        cycle_top = max([cycle_top] + [c for c in g["eval_cycle_time_s"] if c is not None])
    note = ("Lines: mean over seeds of the running average over the last 20 training episodes (the stochastic policy, "
            "with the human's takeovers); band: lowest to highest seed. Diamonds: the final policy's evaluation "
            "(mean action, no human, fresh seeds), mean over seeds. Dashed: a method without training episodes "
            "(BC), at its evaluation.")
    fig = Figure(width, height, title=title, note=note)
    n = len(PANELS)
    for i, (column, name, ylim) in enumerate(PANELS):
        ylim = ylim or (0.0, cycle_top * 1.05)
        p = fig.panel((i / n, 0.05, (i + 1) / n, 1.0), (0, last), ylim, xlabel="online env steps (transitions)",
                      ylabel=name + ", mean of last 20 episodes")
        for j, (label, g) in enumerate(drawn["groups"].items()):
            color = COLORS[j % len(COLORS)]
            curve = g["panels"].get(column)
            if curve is not None:
                p.band(grid, curve["min"], curve["max"], color)
                p.line(grid, curve["mean"], color)
            vals = g["eval_success"] if column.endswith("success") else (
                g["eval_cycle_time_s"] if column.endswith("cycle_time_s") else [])
            vals = [v for v in vals if v is not None]
            if not vals:
                continue
            if curve is None:
                p.line([0, last], [np.mean(vals)] * 2, color, dash=True)
            else:
                p.diamond(g["last_step"], float(np.mean(vals)), color)  # at the group's end of training
    fig.legend([(label, COLORS[j % len(COLORS)]) for j, label in enumerate(drawn["groups"])])
    fig.save(path)
    runfolder.write_json(path + ".json", drawn)
    return drawn


def group_runs(run_dirs: list) -> dict:
    """{label: [run folders]}: one group per set of settings (``run_settings``: all of config.json
    but the seed, the folder and the command line), labelled by its method (``run_label``) and, where
    groups of one method differ, by the settings that differ (e.g. ``HIL-SERL (grasp_critic=False)``).
    ValueError for a folder given twice, or two runs of the same settings and seed."""
    seen, groups = {}, {}
    for d in run_dirs:
        real = os.path.realpath(d)
        if real in seen:
            raise ValueError(f"{d}: given twice (also as {seen[real]}); each run folder is one seed, give it once")
        seen[real] = d
        config = runfolder.read_config(d)
        settings = run_settings(config)
        key = json.dumps(settings, sort_keys=True, default=str)
        g = groups.setdefault(key, {"method": _method(config), "settings": settings, "dirs": [], "seeds": {}})
        seed = config["train"].get("seed")
        if seed in g["seeds"]:
            raise ValueError(f"{d} and {g['seeds'][seed]} are runs of the same settings and the same seed {seed}, "
                             f"not two seeds of one method; give one of them")
        g["seeds"][seed] = d
        g["dirs"].append(d)
    out = {}
    for g in groups.values():
        label = g["method"]
        alike = [h for h in groups.values() if h["method"] == label and h is not g]
        if alike:
            label += f" ({_difference(g['settings'], [h['settings'] for h in alike])})"
        while label in out:  # (two groups that differ only where the label is cut)
            label += "'"
        out[label] = g["dirs"]
    return out


LABEL_FIRST = ("task", "obs", "algo", "reward", "grasp_critic", "human", "demos", "demos_from", "steps", "utd")


def _difference(mine: dict, others: list, most: int = 3) -> str:
    """``k=v, ...`` of the settings where ``mine`` differs from any of ``others``: train's settings
    first (the others only when train's are all alike), at most ``most`` of them."""
    keys = sorted({k for o in others for k in set(o) | set(mine) if o.get(k, "?") != mine.get(k, "?")})
    keys = [k for k in keys if "." not in k] or keys
    keys.sort(key=lambda k: LABEL_FIRST.index(k) if k in LABEL_FIRST else len(LABEL_FIRST))
    text = ", ".join(f"{k}={mine.get(k, '-')}" for k in keys[:most])
    return text + (", ..." if len(keys) > most else "")


def main(argv=None) -> int:
    from minihil import cli
    parser = argparse.ArgumentParser(prog="python -m minihil.plot", description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run folders (of minihil.train, minihil.hgdagger)")
    parser.add_argument("--out", default="curves.png", help="the PNG to write (its numbers: <out>.json)")
    parser.add_argument("--title", default="", help="the line above the panels")
    args = parser.parse_args(argv)

    def body():
        for d in args.runs:
            if not os.path.isdir(d):
                raise ValueError(f"{d}: not a folder (give run folders of minihil.train or minihil.hgdagger)")
        groups = group_runs(args.runs)
        plot_runs(groups, args.out, title=args.title or "; ".join(f"{k}: {len(v)} seed(s)" for k, v in groups.items()))
        print(f"plot: {sum(map(len, groups.values()))} runs in {len(groups)} groups -> {args.out}", flush=True)
    return cli.run_command("minihil.plot", body)


if __name__ == "__main__":
    sys.exit(main())
