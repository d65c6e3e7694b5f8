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

Not in the CSV: on a learned reward, the progress line's ``unconfirmed(20)``, the share of the
last 20 episodes the classifier ended on a success the ground truth does not confirm
(``EpisodeLog.add``'s ``rewarded``, ``EpisodeLog.fooled_warning``).

``learner.csv``: one row per progress interval (``--log-every`` online transitions), each value the
mean over the agent updates of that interval (empty before the first update):

- ``step``: online env transitions collected so far, at the end of the interval.
- ``updates``: agent updates so far (each is critic_actor_ratio critic steps and one actor step).
- ``updates_per_transition``: updates of the interval / transitions of the interval (the UTD ratio
  actually run; 0 before ``--learning-starts``).
- ``loss/critic``: Eq. (1), mean squared TD error of the critic ensemble against its target.
- ``loss/actor``: Eq. (2), alpha * log pi - mean Q over the critics (lower is better).
- ``loss/temperature``: alpha * (entropy - target entropy); pushes alpha toward the target entropy.
- ``alpha``: the entropy temperature after the update.
- ``q/mean``: mean Q of the batch's actions over critics and rows (return-scale: discounted sparse rewards).
- ``q/std``: spread of Q between the critics (ensemble disagreement), mean over rows.
- ``q/target``: mean TD target y of Eq. (1).
- ``policy/entropy``: -mean log pi of the sampled actions (nats).
- ``loss/grasp``, ``grasp/q_mean`` (runs with a grasp critic only: pick_insert and handover
  without ``--no-grasp-critic``): Eq. (3), the grasp critic's mean squared TD error, and its mean
  Q of the batch's gripper actions. (A run folder from before these columns keeps its header.)
"""
import csv
import math
import os
from collections import deque

import numpy as np

from minihil.runfolder import atomic_write

EPISODE_COLUMNS = ["episode", "step", "episode/success", "episode/cycle_time_s",
                   "episode/intervention_rate", "avg20/success", "avg20/cycle_time_s",
                   "avg20/intervention_rate"]
LEARNER_STATS = ["loss/critic", "loss/actor", "loss/temperature", "alpha", "q/mean", "q/std",
                 "q/target", "policy/entropy"]
LEARNER_COLUMNS = ["step", "updates", "updates_per_transition"] + LEARNER_STATS
GRASP_STATS = ["loss/grasp", "grasp/q_mean"]  # dqn.GraspAgent.update's


def learner_columns(grasp: bool) -> list:
    """learner.csv's header: ``LEARNER_COLUMNS``, and ``GRASP_STATS`` for a run with a grasp critic."""
    return LEARNER_COLUMNS + (GRASP_STATS if grasp else [])


def learner_columns_of(path) -> list:
    """The header an existing learner.csv was written with, when it is one of ``learner_columns``'
    (a grasp critic's run from before ``GRASP_STATS`` has the short one); else ``LEARNER_COLUMNS``
    (which the file's check then reports)."""
    try:
        with open(path, newline="") as f:
            header = next(csv.reader([f.readline()]), [])
    except (OSError, UnicodeDecodeError):
        return LEARNER_COLUMNS
    return learner_columns(True) if header == learner_columns(True) else LEARNER_COLUMNS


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
        self.unconfirmed = RunningAverage(window)  # learned reward only: see ``add``
        self.warned = False
        self.rows = []

    def add(self, step: int, success: bool, length: int, intervened_steps: int, rewarded=None) -> dict:
        """Record one episode and return its row (dict keyed by ``EPISODE_COLUMNS``).

        ``rewarded`` (runs on a learned reward only): whether the reward classifier ended the
        episode on a success. An episode it rewarded that the simulator's ground truth calls a
        failure is "unconfirmed": a policy that learns to fool its classifier shows up here first
        (README, "The grasp critic and pick_insert"). Only a simulator can tell; on a real robot the
        paper's operators "collect extra data to address any false negative and false positive
        issues with the reward classifier" (Section 3.5, "Training Process")."""
        if length <= 0:
            raise ValueError(f"an episode has at least one step, got length={length}")
        if rewarded is not None:
            self.unconfirmed.add(float(bool(rewarded) and not success))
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

    def fooled_warning(self, task: str = "TASK", run_dir: str = "RUN", threshold: float = 0.75):
        """A warning (once a session: a resumed run counts its episodes afresh, as they are not in
        metrics.csv) when at least ``threshold`` of the last 20 episodes ended on a classifier
        success the simulator does not confirm; else None.

        Why 0.75: an honest classifier has unconfirmed successes too. flip's fires while the
        pancake, turned over, is still sliding (the simulator counts it at rest only): up to 12 of
        20 in a row in the main job's runs, against 18 and 20 in the two pick_insert runs whose
        policies fooled their classifiers (README, "The grasp critic and pick_insert")."""
        values = self.unconfirmed.values
        if self.warned or len(values) < values.maxlen or self.unconfirmed.mean() < threshold:
            return None
        self.warned = True
        return (f"warning: {int(sum(values))} of the last {len(values)} episodes ended on a reward-classifier "
                f"success that the simulator does not confirm: the policy may be fooling its classifier. Look "
                f"at rollout frames; remake the classifier with its false positives (python -m "
                f"minihil.classifier --task {task} --hard-examples --hard-policy {run_dir}) and train again")

    def _append(self, row):
        """Add one line to the CSV as each episode ends, so the file can be watched live."""
        append_row(self.path, EPISODE_COLUMNS, row, new_file=len(self.rows) == 1)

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


class LearnerLog:
    """Turns the agent's update statistics into ``learner.csv`` rows, one per interval (see the
    module docstring): ``add`` after each batch of updates, ``row`` at the interval's end."""

    def __init__(self, path, columns=LEARNER_COLUMNS):
        self.path, self.columns = path, list(columns)  # (``learner_columns``)
        self.rows = []
        self.interval = {"sums": {}, "updates": 0, "transitions": 0}  # since the last row

    def add(self, stats: dict, n_updates: int, n_transitions: int) -> None:
        """``stats``: the means over ``n_updates`` updates run for ``n_transitions`` transitions."""
        acc = self.interval
        for k, v in stats.items():
            acc["sums"][k] = acc["sums"].get(k, 0.0) + float(v) * n_updates
        acc["updates"] += int(n_updates)
        acc["transitions"] += int(n_transitions)

    def row(self, step: int, updates: int) -> dict:
        """Close the interval: its row, appended to the CSV."""
        acc = self.interval
        n = acc["updates"]
        row = {"step": int(step), "updates": int(updates),
               "updates_per_transition": n / acc["transitions"] if acc["transitions"] else 0.0,
               **{k: (acc["sums"][k] / n if n and k in acc["sums"] else None) for k in self.columns[3:]}}
        self.rows.append(row)
        self.interval = {"sums": {}, "updates": 0, "transitions": 0}
        append_row(self.path, self.columns, row, new_file=len(self.rows) == 1)
        return row

    def restore(self, rows: list, interval: dict | None) -> None:
        """Continue from rows read back (``runfolder.read_rows``) and a saved open interval; the
        file keeps the columns its rows were written with (``learner_columns_of``)."""
        if rows:
            self.columns = list(rows[0])
        self.rows = [dict(r, step=int(r["step"]), updates=int(r["updates"])) for r in rows]
        if interval:
            self.interval = {"sums": dict(interval["sums"]), "updates": int(interval["updates"]),
                             "transitions": int(interval["transitions"])}
        self.write()

    def write(self):
        write_csv(self.path, self.columns, self.rows)


def _fmt(value):
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def append_row(path, columns, row, new_file=False):
    """Append one dict row to the CSV at ``path`` (a header first when the file is new, or when
    ``new_file``: the log's first row starts the file again), so the file can be watched live."""
    new_file = new_file or not os.path.exists(path)
    with open(path, "w" if new_file else "a", newline="") as f:
        writer = csv.writer(f)
        if new_file:
            writer.writerow(columns)
        writer.writerow([_fmt(row.get(c)) for c in columns])


def write_csv(path, columns, rows):
    """Write dict rows to ``path`` (``None`` becomes an empty cell), atomically
    (``runfolder.atomic_write``: a temporary file, flushed to disk, renamed)."""
    def write(f):
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_fmt(row.get(c)) for c in columns])
    atomic_write(path, write)


def read_csv(path) -> list:
    """Rows of a metrics CSV as dicts of floats (``None`` for empty cells)."""
    with open(path, newline="") as f:
        return [{k: (float(v) if v != "" else None) for k, v in row.items()}
                for row in csv.DictReader(f)]


# ----------------------------------------------------------------------------------------------
# The evaluation's numbers (eval.json; README "eval.json" documents each field)

def eval_summary(seeds, success, length, dt: float) -> dict:
    """eval.json's results from one episode per seed (the policy alone, ground truth).

    Args: seeds: N env seeds; success: (N,) bool; length: (N,) int steps; dt: seconds per step.
    Returns the rate with its spread (binomial standard error, Wilson 95% interval), the cycle
    times of the successes (mean, std, min, max; None without a success) and every trial.
    """
    ok = np.asarray(success, bool)
    steps = np.asarray(length, np.int64)
    n = len(ok)
    cycle = steps[ok] * dt  # (successes,)
    p = float(ok.mean()) if n else None
    trials = [{"seed": int(s), "success": bool(o), "steps": int(t),
               "cycle_time_s": round(float(t * dt), 6) if o else None, "intervened_steps": 0}
              for s, o, t in zip(seeds, ok, steps)]
    return {"success_rate": p, "eval_trials": n,
            "success_rate_stderr": math.sqrt(p * (1 - p) / n) if n else None,
            "success_rate_ci95": wilson_interval(int(ok.sum()), n) if n else None,
            "mean_cycle_time_s": finite_or_none(cycle.mean()) if len(cycle) else None,
            "cycle_time_s_std": finite_or_none(cycle.std()) if len(cycle) else None,
            "cycle_time_s_min": finite_or_none(cycle.min()) if len(cycle) else None,
            "cycle_time_s_max": finite_or_none(cycle.max()) if len(cycle) else None,
            "human": "none", "eval_seeds": [int(s) for s in seeds], "trials": trials}


def wilson_interval(k: int, n: int, z: float = 1.96) -> list:
    """[low, high]: the Wilson score interval of a success rate k/n (95% for z = 1.96); unlike
    p +- z*stderr it stays inside [0, 1] and is not empty at 0/n or n/n."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, centre - half), 6), round(min(1.0, centre + half), 6)]


# ----------------------------------------------------------------------------------------------
# The one plotting function

def font(size: int):
    """A scalable font of ``size`` pixels: Pillow's own (Pillow >= 10.1), else DejaVu Sans, else
    Pillow's small bitmap font (readable, not pretty)."""
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: load_default takes no size
        try:
            return ImageFont.truetype("DejaVuSans.ttf", size)
        except OSError:
            return ImageFont.load_default()


def nice_ticks(lo: float, hi: float, n: int = 5, cover: bool = False) -> list:
    """About ``n`` round tick values (steps of 1, 2 or 5 times a power of ten) within [lo, hi];
    with ``cover`` the last tick is at or above ``hi`` (an axis that holds every value)."""
    span = hi - lo if hi > lo else 1.0
    raw = span / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    count = (math.ceil((hi - first) / step - 1e-9) if cover else int((hi - first) / step + 1e-9)) + 1
    return [round(first + i * step, 10) for i in range(count)]


def _wrap(text: str, width_of, width: float) -> list:
    """``text`` in lines no wider than ``width`` pixels (``width_of(line)`` measures one)."""
    lines, line = [], ""
    for word in text.split():
        trial = f"{line} {word}".strip()
        if line and width_of(trial) > width:
            lines.append(line)
            trial = word
        line = trial
    return lines + ([line] if line else [])


def _tick_text(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 1000 or float(v).is_integer() else f"{v:g}"


TRAIN_VS_EVAL = ("Training success: ground truth of the training episodes (the stochastic policy, with "
                 "the human's takeovers; with pixels the classifier's reward may end an episode early). "
                 "Evaluation: the final policy's mean action alone, no human, on fresh seeds.")


def plot_curves(path, rows, panels=(("avg20/success", "success rate", ""),
                                    ("avg20/cycle_time_s", "cycle time", "s"),
                                    ("avg20/intervention_rate", "intervention rate", "")),
                x="step", title="", size=(1200, 380), evaluation=None, note=TRAIN_VS_EVAL):
    """Draw one line chart per metric side by side (x = ``x`` column) and save a PNG with Pillow.

    Args:
        path: output ``.png``.
        rows: list of dicts (e.g. ``EpisodeLog.rows`` or ``read_csv``); ``None`` values are gaps.
        panels: (column, name, unit) triples, one panel each (panel width = width / len(panels)).
        title: the line above the panels; note: the line below them (what the curves measure).
        evaluation: eval.json's dict: its success rate (and mean cycle time) are marked in red at
            the last step, with the number of trials.
    Each panel has ticks, a light grid and axis labels with units; rates run from 0 to 1.
    """
    from PIL import Image, ImageDraw

    w, h = size
    f_title, f_label, f_tick = font(18), font(15), font(13)
    top = 32 if title else 6
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    lines = _wrap(note, lambda t: measure.textlength(t, font=f_tick), w - 24) if note else []
    bottom = 8 + 18 * len(lines)
    img = Image.new("RGB", (w, h + top + bottom), "white")
    draw = ImageDraw.Draw(img)
    if title:
        draw.text((12, 7), title, fill="black", font=f_title)
    lx = w - 380  # the legend, top right
    draw.line([(lx, 17), (lx + 24, 17)], fill="blue", width=2)
    draw.text((lx + 30, 9), "training episodes", fill="black", font=f_tick)
    draw.polygon([(lx + 190, 11), (lx + 196, 17), (lx + 190, 23), (lx + 184, 17)], fill=(210, 30, 30))
    draw.text((lx + 202, 9), "evaluation (final policy)", fill="black", font=f_tick)
    for j, line in enumerate(lines):
        draw.text((12, top + h + 4 + 18 * j), line, fill=(70, 70, 70), font=f_tick)
    pw = w // len(panels)
    ev = evaluation or {}
    xs_all = [r[x] for r in rows if r.get(x) is not None] + (
        [ev["env_transitions"]] if x == "step" and ev.get("env_transitions") else [])
    x0, x1 = (0.0, max(xs_all)) if xs_all else (0.0, 1.0)
    x1 = x1 if x1 > x0 else x0 + 1.0
    for i, (column, name, unit) in enumerate(panels):
        left, right = i * pw + 62, (i + 1) * pw - 26
        upper, lower = top + 30, top + h - 48
        pts = [(r[x], r[column]) for r in rows if r.get(x) is not None and r.get(column) is not None]
        ys = [p[1] for p in pts]
        mark = ev.get("success_rate") if column.endswith("success") else (
            ev.get("mean_cycle_time_s") if column.endswith("cycle_time_s") else None)
        if column.endswith("cycle_time_s"):
            top_value = max(ys + ([mark] if mark is not None else []), default=1.0)
            y_ticks = nice_ticks(0.0, top_value * 1.05, cover=True)
        else:  # rates
            y_ticks = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
        y0, y1 = 0.0, max(y_ticks[-1], 1e-9)
        draw.text((left, top + 6), name + (f" ({unit})" if unit else "") + ", mean of last 20 episodes",
                  fill="black", font=f_label)

        def to_px(px, py):
            return (left + (px - x0) / (x1 - x0) * (right - left),
                    lower - (py - y0) / (y1 - y0) * (lower - upper))

        for yt in y_ticks:  # light grid and y ticks
            _, py = to_px(x0, yt)
            draw.line([(left, py), (right, py)], fill=(225, 225, 225))
            draw.line([(left - 5, py), (left, py)], fill="black")
            text = _tick_text(yt)
            tw = draw.textlength(text, font=f_tick)
            draw.text((left - 8 - tw, py - 7), text, fill="black", font=f_tick)
        for xt in nice_ticks(x0, x1, 4):
            px, _ = to_px(xt, y0)
            draw.line([(px, upper), (px, lower)], fill=(225, 225, 225))
            draw.line([(px, lower), (px, lower + 5)], fill="black")
            text = _tick_text(xt)
            tw = draw.textlength(text, font=f_tick)
            draw.text((px - tw / 2, lower + 7), text, fill="black", font=f_tick)
        draw.rectangle([left, upper, right, lower], outline="black")
        xlabel = "online env steps (transitions)" if x == "step" else x
        tw = draw.textlength(xlabel, font=f_tick)
        draw.text(((left + right - tw) / 2, lower + 25), xlabel, fill="black", font=f_tick)
        if len(pts) == 1:
            cx, cy = to_px(*pts[0])
            draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill="blue")
        elif pts:
            draw.line([to_px(*p) for p in pts], fill="blue", width=2)
        if mark is not None:  # the evaluation's result, at the step it was measured
            cx, cy = to_px(x1, mark)
            draw.polygon([(cx, cy - 7), (cx + 7, cy), (cx, cy + 7), (cx - 7, cy)], fill=(210, 30, 30))
            label = (f"eval {mark:.2f}" if column.endswith("success") else f"eval {mark:.1f} s") + \
                f" ({ev.get('eval_trials', '?')} trials)"
            tw = draw.textlength(label, font=f_tick)
            ty = cy - 24 if cy - 24 > upper else cy + 10
            draw.text((cx - tw - 6, ty), label, fill=(210, 30, 30), font=f_tick)
    img.save(path)


# ----------------------------------------------------------------------------------------------
# GIFs

def follow_camera(env):
    """A free camera on the midpoint of the end effector and the part (flip: the object on the
    pan; insert: the slot), far enough back to hold both: the GIF keeps the action in frame.
    ``"side"`` (the fixed camera) for an env without ``expert_state`` or with two arms."""
    import mujoco
    try:
        st = env.expert_state()
    except AttributeError:
        return "side"
    if "tcp_pos" not in st:   # two arms (handover): the fixed side camera frames both
        return "side"
    p = np.asarray(st["tcp_pos"], float)
    other = p + st["tcp_R"] @ st["object_pos"] if "object_pos" in st else np.asarray(st["slot_bottom"], float)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (p + other) / 2
    cam.distance = float(np.clip(0.45 + 1.6 * np.linalg.norm(p - other), 0.55, 1.6))  # metres
    cam.azimuth, cam.elevation = 135.0, -28.0  # degrees: from the front left, looking down
    return cam


def annotate(frame, text: str, good: bool = False):
    """``frame`` (H, W, 3) uint8 with ``text`` on a dark band at its top (green when ``good``)."""
    from PIL import Image, ImageDraw
    img = Image.fromarray(np.asarray(frame, np.uint8))
    draw = ImageDraw.Draw(img)
    f = font(max(12, img.height // 14))
    draw.rectangle([0, 0, img.width, f.size + 8 if hasattr(f, "size") else 22], fill=(25, 25, 25))
    draw.text((6, 3), text, fill=(80, 230, 80) if good else (240, 240, 240), font=f)
    return np.asarray(img)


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
