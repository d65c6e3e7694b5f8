"""Training metrics: one CSV row per episode, running averages, one plot, and GIFs (Pillow only).

The metrics, one line each (the paper's Fig. 5 curves are running averages over 20 episodes):

- ``episode``: index of the training episode, from 1.
- ``step``: online env transitions collected so far (interventions included), at the episode's end.
- ``episode/success``: 1 if the simulator's ground truth says the episode succeeded, else 0.
- ``episode/cycle_time_s``: steps * dt of a successful episode; EMPTY for a failed one (a failure
  has no cycle time, and writing the time limit instead would mix two measures).
- ``episode/intervention_rate``: intervened steps / steps of the episode.
- ``avg20/success``, ``avg20/intervention_rate``: means over the last 20 episodes (fewer at first).
- ``avg20/cycle_time_s``: mean cycle time over the SUCCESSFUL episodes among the last 20; empty
  when none of them succeeded.
"""
import csv
import math
import os
from collections import deque

import numpy as np

EPISODE_COLUMNS = ["episode", "step", "episode/success", "episode/cycle_time_s",
                   "episode/intervention_rate", "avg20/success", "avg20/cycle_time_s",
                   "avg20/intervention_rate"]


def _mean_or_none(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


class RunningAverage:
    """Means of the last ``window`` values; ``None`` values are skipped (e.g. failed cycle times)."""

    def __init__(self, window: int = 20):
        self.values = deque(maxlen=window)

    def add(self, value):
        self.values.append(value)

    def mean(self):
        return _mean_or_none(self.values)


class EpisodeLog:
    """Turns finished episodes into ``metrics.csv`` rows (see the module docstring), appending
    each row to the file as it is added."""

    def __init__(self, path, dt: float, window: int = 20):
        self.path, self.dt = path, dt
        self.success = RunningAverage(window)
        self.cycle_time = RunningAverage(window)
        self.intervention = RunningAverage(window)
        self.rows = []

    def add(self, step: int, success: bool, length: int, intervened_steps: int) -> dict:
        """Record one episode and return its row (dict keyed by ``EPISODE_COLUMNS``)."""
        if length <= 0:
            raise ValueError(f"an episode has at least one step, got length={length}")
        cycle = length * self.dt if success else None
        rate = intervened_steps / length
        self.success.add(float(success))
        self.cycle_time.add(cycle)
        self.intervention.add(rate)
        row = {"episode": len(self.rows) + 1, "step": int(step), "episode/success": int(success),
               "episode/cycle_time_s": cycle, "episode/intervention_rate": rate,
               "avg20/success": self.success.mean(), "avg20/cycle_time_s": self.cycle_time.mean(),
               "avg20/intervention_rate": self.intervention.mean()}
        self.rows.append(row)
        self._append(row)
        return row

    def _append(self, row):
        """Add one line to the CSV as each episode ends, so the file can be watched live."""
        new_file = not os.path.exists(self.path) or len(self.rows) == 1
        with open(self.path, "w" if new_file else "a", newline="") as f:
            writer = csv.writer(f)
            if new_file:
                writer.writerow(EPISODE_COLUMNS)
            writer.writerow([_fmt(row.get(c)) for c in EPISODE_COLUMNS])

    def restore(self, rows: list) -> None:
        """Continue a log from rows read back from its CSV (``read_csv``), e.g. on resume."""
        self.rows = []
        for row in rows:
            self.success.add(row["episode/success"])
            self.cycle_time.add(row["episode/cycle_time_s"])
            self.intervention.add(row["episode/intervention_rate"])
            self.rows.append({c: row.get(c) for c in EPISODE_COLUMNS})
        for row in self.rows:  # counters are integers in the CSV
            row["episode"], row["step"] = int(row["episode"]), int(row["step"])
            row["episode/success"] = int(row["episode/success"])
        self.write()  # drop rows past the checkpoint; later episodes are appended again

    def write(self):
        """(Re)write the whole CSV atomically, so an interrupted run never leaves half a file."""
        write_csv(self.path, EPISODE_COLUMNS, self.rows)


def _fmt(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_csv(path, columns, rows):
    """Write dict rows to ``path`` (``None`` becomes an empty cell), via a temporary file."""
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_fmt(row.get(c)) for c in columns])
    os.replace(tmp, path)


def read_csv(path) -> list:
    """Rows of a metrics CSV as dicts of floats (``None`` for empty cells)."""
    with open(path, newline="") as f:
        return [{k: (float(v) if v != "" else None) for k, v in row.items()}
                for row in csv.DictReader(f)]


# ----------------------------------------------------------------------------------------------
# The one plotting function

def plot_curves(path, rows, panels=(("avg20/success", "success rate (avg 20)"),
                                    ("avg20/cycle_time_s", "cycle time s (avg 20)"),
                                    ("avg20/intervention_rate", "intervention rate (avg 20)")),
                x="step", title="", size=(900, 260)):
    """Draw one line chart per metric side by side (x = ``x`` column) and save a PNG with Pillow.

    Args:
        path: output ``.png``.
        rows: list of dicts (e.g. ``EpisodeLog.rows`` or ``read_csv``); ``None`` values are gaps.
        panels: (column, label) pairs, one panel each.
    """
    from PIL import Image, ImageDraw

    w, h = size
    img = Image.new("RGB", (w, h + (20 if title else 0)), "white")
    draw = ImageDraw.Draw(img)
    top = 0
    if title:
        draw.text((8, 4), title, fill="black")
        top = 20
    pw = w // len(panels)
    xs_all = [r[x] for r in rows if r.get(x) is not None]
    x0, x1 = (min(xs_all), max(xs_all)) if xs_all else (0.0, 1.0)
    x1 = x1 if x1 > x0 else x0 + 1.0
    for i, (column, label) in enumerate(panels):
        left, right = i * pw + 45, (i + 1) * pw - 10
        upper, lower = top + 20, top + h - 25
        pts = [(r[x], r[column]) for r in rows if r.get(x) is not None and r.get(column) is not None]
        ys = [p[1] for p in pts]
        y0 = 0.0
        y1 = max(1.0, max(ys)) if ys else 1.0
        if column.endswith("cycle_time_s"):
            y1 = max(ys) * 1.1 if ys else 1.0
        draw.text((left, top + 4), label, fill="black")
        draw.rectangle([left, upper, right, lower], outline="black")
        draw.text((left - 40, upper - 5), f"{y1:.3g}", fill="black")
        draw.text((left - 40, lower - 8), f"{y0:.3g}", fill="black")
        draw.text((left, lower + 4), f"{x0:.0f}", fill="black")
        draw.text((right - 40, lower + 4), f"{x1:.0f} {x}", fill="black")

        def to_px(px, py):
            return (left + (px - x0) / (x1 - x0) * (right - left),
                    lower - (py - y0) / (y1 - y0) * (lower - upper))

        if len(pts) == 1:
            cx, cy = to_px(*pts[0])
            draw.ellipse([cx - 2, cy - 2, cx + 2, cy + 2], fill="blue")
        elif pts:
            draw.line([to_px(*p) for p in pts], fill="blue", width=2)
    img.save(path)


# ----------------------------------------------------------------------------------------------
# GIFs

def write_gif(path, frames, fps: float = 10.0):
    """Save RGB frames (list of (H, W, 3) uint8) as a looping GIF at ``fps`` frames per second."""
    from PIL import Image

    if not frames:
        raise ValueError("write_gif needs at least one frame")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:],
                   duration=max(1, int(round(1000.0 / fps))), loop=0)


def finite_or_none(x):
    """``x`` as a float, or ``None`` when it is missing or not finite (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
