"""The run folder of ``python -m minihil.train``: every file in it, written atomically, read back checked.

    RUN/config.json          resolved settings, the command line, each resume's command (``write_json``)
    RUN/metrics.csv          one row per finished training episode (``minihil.metrics`` documents each column)
    RUN/learner.csv          one row per progress interval: losses, Q-values, alpha (``metrics.LEARNER_COLUMNS``)
    RUN/learning_curves.png  the running averages, and the evaluation's result (``metrics.plot_curves``)
    RUN/eval.json            the evaluation: every seed, every trial, the spread (README "eval.json")
    RUN/rollout.gif          the first evaluation episode
    RUN/policy.npz           the final policy, a ParamSnapshot (``train.load_policy``)
    RUN/checkpoint/          learner.npz, actor.npz, demo_buffer.npz, rl_buffer.npz, state.json:
                             what ``--resume`` needs, replaced as a whole (checkpoint.tmp -> checkpoint)

Reading goes through ``npzfile.read_npz`` for every .npz. Two rules keep a run safe. Every file is written to a temporary name, flushed to disk and renamed
over the old one (``atomic_write``), so a kill leaves the old file or the new one, never half of
one. And ``check_resume`` reads and cross-checks the whole folder before ``--resume`` changes
anything: a damaged file is refused by name, and the folder is left as it was.
"""
import contextlib
import csv
import json
import math
import os
import shutil
import warnings

try:
    import fcntl  # the run folder's lock (POSIX)
except ImportError:  # Windows
    fcntl = None

import numpy as np

from minihil.npzfile import read_npz

CONFIG, METRICS, LEARNER, EVAL = "config.json", "metrics.csv", "learner.csv", "eval.json"
CURVES, GIF, POLICY, CHECKPOINT, STATE = "learning_curves.png", "rollout.gif", "policy.npz", "checkpoint", "state.json"
CHECKPOINT_FILES = ("learner.npz", "actor.npz", "demo_buffer.npz", "rl_buffer.npz", STATE)
# Every name a run writes; a folder holding any of them holds a run.
KEPT = "checkpoints"  # --keep-checkpoints: learner-<step>.npz of every checkpoint (keep_checkpoint)
VISITED = "visited.npz"  # an HG-DAgger run's visited states (hgdagger.VISITED)
ANALYSIS = "analysis"    # minihil.analysis's default output folder inside the run
RUN_FILES = (CONFIG, METRICS, LEARNER, EVAL, CURVES, GIF, POLICY, "bc_policy.npz", CHECKPOINT,
             CHECKPOINT + ".old", CHECKPOINT + ".tmp", KEPT, VISITED, ANALYSIS)
COUNTERS = ("env_transitions", "episodes", "demo_transitions", "intervention_transitions", "updates",
            "last_sync", "next_checkpoint")  # whole numbers >= 0 in state.json


# ----------------------------------------------------------------------------------------------
# Writing: temporary file, fsync, rename.

def atomic_write(path, write, binary=False) -> None:
    """Call ``write(f)`` on a temporary file next to ``path``, flush it to disk and rename it to
    ``path``: readers (and a kill) see the old file or the new one, never a part."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    _fsync_dir(os.path.dirname(path) or ".")


def _fsync_dir(folder) -> None:
    """Make a rename in ``folder`` durable (where the OS allows opening a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json(path, obj) -> None:
    atomic_write(path, lambda f: json.dump(obj, f, indent=2))


def save_npz(path, arrays: dict) -> None:
    """``np.savez`` to exactly ``path``, atomically."""
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True)


# ----------------------------------------------------------------------------------------------
# Reading: every failure becomes a ValueError that names the file.

def read_json(path, what="a minihil run file") -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} cannot be read as {what} ({type(e).__name__}: {e}); "
                         f"it is damaged or not written by minihil.train") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not {what}: expected a JSON object, got {type(data).__name__}")
    return data


def load_npz(path) -> dict:
    """All arrays of a run file (checkpoint part or policy.npz), through the one checked reader
    (``npzfile.read_npz``: no pickle, truncation, absurd shapes and NaN/inf refused); ValueError
    naming the file."""
    return read_npz(path, "run file", "it is damaged or not written by minihil.train")


def read_config(run_dir) -> dict:
    """config.json's dict; its ``train`` entry must be a dict of settings."""
    path = os.path.join(run_dir, CONFIG)
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir}: no {CONFIG} there (not a minihil run folder?)")
    config = read_json(path, "a minihil run's config")
    if not isinstance(config.get("train"), dict):
        raise ValueError(f"{path} is not a minihil run's config: it has no 'train' settings")
    clf = config.get("reward_classifier")
    if clf is not None and not (isinstance(clf, dict) and isinstance(clf.get("fingerprint"), str)):
        raise ValueError(f"{path}: 'reward_classifier' must be null or a record with a fingerprint, got {clf!r}")
    return config


@contextlib.contextmanager
def exclusive(run_dir):
    """Hold ``run_dir`` for this process while the block runs: a second ``minihil.train`` on the
    same folder is refused (two writers would interleave its checkpoints and CSVs).

    An advisory ``flock`` on the folder itself: nothing is written into it, and the kernel drops
    the lock when the process ends, even by kill -9. A folder that does not exist yet is made for
    the lock and removed again if the run left it empty (a refused command leaves nothing). Where
    there is no ``fcntl`` (Windows) the block runs unlocked.
    """
    if fcntl is None or (os.path.exists(run_dir) and not os.path.isdir(run_dir)):
        yield  # (check_new_folder / check_resume name a path that is not a folder)
        return
    made = not os.path.exists(run_dir)
    os.makedirs(run_dir, exist_ok=True)
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(f"{run_dir} is in use by another minihil.train process (a run folder has one "
                             f"writer); wait for it to end, or choose another --out") from None
        yield
    finally:
        os.close(fd)
        if made:
            try:
                os.rmdir(run_dir)  # only succeeds while it is still empty
            except OSError:
                pass


def holds_run(folder) -> list:
    """The run files already in ``folder`` (empty when it holds none)."""
    return [name for name in RUN_FILES if os.path.exists(os.path.join(folder, name))]


def check_new_folder(out, overwrite: bool, resumable: bool = True) -> None:
    """A new run's folder: refused when it is a file, or already holds a run (unless ``overwrite``).
    ``resumable``: the command has ``--resume`` (train's RLPD runs; not hgdagger, not ``--algo bc``);
    only then, and only when the folder holds a checkpoint, does the refusal suggest it."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} is a file, not a folder")
    parent = os.path.dirname(os.path.abspath(out))
    while parent != os.path.dirname(parent):  # a run inside another's folder (its checkpoint/, say)
        if os.path.isfile(os.path.join(parent, CONFIG)) and os.path.isdir(os.path.join(parent, CHECKPOINT)):
            raise ValueError(f"--out {out} is inside the run folder {parent} (it would be lost when that run "
                             f"checkpoints or is overwritten); choose an --out outside every run folder")
        parent = os.path.dirname(parent)
    found = holds_run(out) if os.path.isdir(out) else []
    if found and not overwrite:
        if resumable and os.path.isdir(checkpoint_path(out)):
            nxt = f"continue it with --resume {out}, choose another --out, or give --overwrite to replace it"
        else:
            nxt = ("it has no checkpoint to continue from" + ("" if resumable else " (this command trains in one go)")
                   + "; give --overwrite to replace it (start it again), or choose another --out")
        raise ValueError(f"--out {out} already holds a run ({', '.join(found)}); {nxt}")


@contextlib.contextmanager
def nothing_half_made(run_dir, kept: str):
    """A new run that fails (or is interrupted) before ``kept`` exists in ``run_dir`` (its first
    checkpoint; a bc or HG-DAgger run's policy) has nothing to continue from: its files go, so that
    the same command works again (not "already holds a run")."""
    try:
        yield
    except BaseException:
        if not os.path.exists(os.path.join(run_dir, kept)):
            clear_run(run_dir)
        raise


def finished(state: dict, steps: int, eval_trials: int) -> bool:
    """The checkpoint (its state.json) is at the end of ``steps`` and already evaluated on
    ``eval_trials`` trials (0: evaluation skipped): a resume has nothing to do."""
    ev = state.get("evaluation")
    return (state["counters"]["env_transitions"] >= steps and isinstance(ev, dict)
            and ev.get("eval_trials") == eval_trials)


def clear_run(folder) -> None:
    """Remove a run's files (only the names a run writes; anything else in the folder stays)."""
    for name in holds_run(folder):
        path = os.path.join(folder, name)
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)


# ----------------------------------------------------------------------------------------------
# Metrics files: read back with a torn last line dropped (a kill while appending).

def read_rows(path, columns, required=True) -> list:
    """Rows of a metrics CSV (dicts of floats, ``None`` for empty cells). A last line cut by a
    kill is dropped with a warning; any other bad line is refused, naming the file and line."""
    try:
        with open(path, newline="") as f:
            text = f.read()
    except FileNotFoundError:
        if required:
            raise ValueError(f"{path} is missing") from None
        return []
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} cannot be read ({type(e).__name__}: {e})") from None
    lines = text.splitlines(keepends=True)
    if not lines:
        raise ValueError(f"{path} is empty; expected the header {','.join(columns)}")
    header = next(csv.reader([lines[0]]))
    if header != list(columns):
        raise ValueError(f"{path}: header {header} is not {list(columns)}")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        last = i == len(lines)
        try:
            cells = next(csv.reader([line]))
            if len(cells) != len(columns) or not line.endswith("\n"):
                raise ValueError(f"{len(cells)} cells, expected {len(columns)}")
            row = {c: (float(v) if v != "" else None) for c, v in zip(columns, cells)}
            if any(v is not None and not math.isfinite(v) for v in row.values()):
                raise ValueError("a value is not finite")
        except (ValueError, StopIteration) as e:
            if last:
                warnings.warn(f"{path}: its last line (line {i}) is incomplete ({e}); dropped it "
                              f"(a run stopped while writing it)", stacklevel=2)
                break
            raise ValueError(f"{path}: line {i} is damaged ({e}): {line.strip()[:80]!r}") from None
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------------
# The checkpoint: a folder of .npz files and one JSON, replaced as a whole.

def checkpoint_path(run_dir) -> str:
    """The checkpoint folder to read: ``checkpoint/``, or ``checkpoint.old/`` after a crash between
    the two renames of ``save_checkpoint``."""
    path = os.path.join(run_dir, CHECKPOINT)
    if not os.path.isdir(path) and os.path.isdir(path + ".old"):
        return path + ".old"
    return path


def save_checkpoint(run_dir, learner, actor, snapshot, state: dict) -> None:
    """Agent + buffers + the actor's policy snapshot + ``state`` (counters, rng states) as
    ``checkpoint/``, no pickle. Written into checkpoint.tmp/ (each file flushed to disk), then
    renamed: a crash while saving leaves the previous checkpoint whole."""
    final = os.path.join(run_dir, CHECKPOINT)
    tmp, old = final + ".tmp", final + ".old"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    save_npz(os.path.join(tmp, "learner.npz"), learner.state_dict())
    save_npz(os.path.join(tmp, "actor.npz"), {**actor.state_dict(),
                                              **{f"snapshot/{k}": v for k, v in snapshot.items()}})
    for name in ("demo", "rl"):
        path = os.path.join(tmp, f"{name}_buffer.npz")
        learner.buffers[name].save(path)
        _fsync_file(path)
    write_json(os.path.join(tmp, STATE), state)
    if os.path.exists(final):
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    _fsync_dir(run_dir)
    shutil.rmtree(old, ignore_errors=True)


def keep_checkpoint(run_dir, step: int) -> str:
    """Copy the checkpoint's learner.npz (the agent: actor, critics, temperature) to
    ``checkpoints/learner-<step>.npz`` (``train --keep-checkpoints``), so that the critics of
    earlier points in training stay readable after the checkpoint is replaced. Returns the path."""
    folder = os.path.join(run_dir, KEPT)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"learner-{int(step):08d}.npz")
    with open(os.path.join(checkpoint_path(run_dir), "learner.npz"), "rb") as src:
        atomic_write(path, lambda f: shutil.copyfileobj(src, f), binary=True)
    return path


def kept_checkpoints(run_dir) -> list:
    """``[(step, path)]`` of the learner files ``keep_checkpoint`` kept, by step."""
    folder = os.path.join(run_dir, KEPT)
    if not os.path.isdir(folder):
        return []
    found = []
    for name in os.listdir(folder):
        stem = name[len("learner-"):-len(".npz")] if name.startswith("learner-") and name.endswith(".npz") else ""
        if stem.isdigit():
            found.append((int(stem), os.path.join(folder, name)))
    return sorted(found)


def _fsync_file(path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def update_state(run_dir, **entries) -> None:
    """Add entries to the checkpoint's state.json (e.g. ``evaluation`` after the evaluation)."""
    path = os.path.join(checkpoint_path(run_dir), STATE)
    state = read_json(path, "a checkpoint's state")
    state.update(entries)
    write_json(path, state)


def _whole(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def check_rng_state(path, name, state) -> None:
    """A saved bit-generator state that ``np.random.Generator`` accepts; else ValueError naming it."""
    try:
        np.random.default_rng().bit_generator.state = state
    except (TypeError, ValueError, KeyError, OverflowError) as e:
        raise ValueError(f"{path}: the saved state of the random stream {name!r} is damaged "
                         f"({type(e).__name__}: {e})") from None


def read_state(path, streams) -> dict:
    """state.json, checked: every counter a whole number, every random stream's state valid."""
    state = read_json(path, "a checkpoint's state")
    counters, rngs = state.get("counters"), state.get("rng_states")
    if not isinstance(counters, dict) or not isinstance(rngs, dict):
        raise ValueError(f"{path} lacks its 'counters' or 'rng_states' entry")
    for name in COUNTERS:
        if not _whole(counters.get(name)):
            raise ValueError(f"{path}: counter {name!r} must be a whole number >= 0, got {counters.get(name)!r}")
    wall = counters.get("wall_seconds")
    if isinstance(wall, bool) or not isinstance(wall, (int, float)) or not math.isfinite(wall) or wall < 0:
        raise ValueError(f"{path}: wall_seconds must be a finite number >= 0, got {wall!r}")
    interval = state.get("learner_interval")  # learner.csv's open interval (absent in older runs)
    if interval is not None:
        sums = interval.get("sums") if isinstance(interval, dict) else None
        if (not isinstance(sums, dict) or not _whole(interval.get("updates")) or not _whole(interval.get("transitions"))
                or not all(isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
                           and math.isfinite(v) for k, v in sums.items())):
            raise ValueError(f"{path}: 'learner_interval' is damaged, got {str(interval)[:120]}")
    for name in streams:
        if name not in rngs:
            raise ValueError(f"{path}: no saved state for the random stream {name!r}")
        check_rng_state(path, name, rngs[name])
    return state


def _buffer_entries(path) -> dict:
    """A saved buffer's small entries (meta, action), after reading and checking every entry once
    (``load_npz``): a damaged member is refused here, before anything is loaded."""
    data = load_npz(path)
    return {k: data[k] for k in ("meta", "action") if k in data}


def _buffer_size(path, data: dict) -> int:
    if "meta" not in data or "action" not in data or data["action"].ndim != 2:
        raise ValueError(f"run file {path} is not a saved replay buffer (no 'meta'/'action' entries)")
    return int(data["action"].shape[0])


def _scalar(path, data, name) -> int:
    if name not in data or data[name].shape != () or data[name].dtype.kind not in "iu":
        raise ValueError(f"run file {path} lacks the whole-number entry {name!r}")
    return int(data[name])


def check_checkpoint(run_dir, streams) -> dict:
    """Read every file of the run's checkpoint and check them against each other, before anything
    is loaded: ``{"path", "state", "learner", "actor", "demo_buffer", "rl_buffer"}`` (arrays)."""
    path = checkpoint_path(run_dir)
    if not os.path.isdir(path):
        raise ValueError(f"--resume {run_dir}: no {CHECKPOINT}/ folder there to continue from (the run stopped "
                         f"before its first checkpoint was complete); start it again with its command "
                         f"(config.json) and --overwrite")
    for name in CHECKPOINT_FILES:
        if not os.path.isfile(os.path.join(path, name)):
            raise ValueError(f"{os.path.join(path, name)} is missing; the checkpoint is incomplete")
    state = read_state(os.path.join(path, STATE), streams)
    files = {name: load_npz(os.path.join(path, name + ".npz")) for name in ("learner", "actor")}
    files.update({name: _buffer_entries(os.path.join(path, name + ".npz")) for name in ("demo_buffer", "rl_buffer")})
    c = state["counters"]

    def expect(file, found, wanted, what):
        if found != wanted:
            raise ValueError(f"{os.path.join(path, file)} holds {found} {what}, but {STATE} says {wanted}; "
                             f"the checkpoint's files do not belong together")

    learner, actor = os.path.join(path, "learner.npz"), os.path.join(path, "actor.npz")
    expect("learner.npz", _scalar(learner, files["learner"], "received"), c["env_transitions"], "online transitions")
    expect("learner.npz", _scalar(learner, files["learner"], "updates"), c["updates"], "updates")
    expect("actor.npz", _scalar(actor, files["actor"], "steps"), c["env_transitions"], "actor steps")
    expect("actor.npz", _scalar(actor, files["actor"], "episodes"), c["episodes"], "episodes")
    if "snapshot/version" not in files["actor"]:
        raise ValueError(f"run file {actor} holds no policy snapshot (no 'snapshot/version' entry)")
    # The buffers keep every transition unless their capacity (or their frame ring) ran out.
    for name, total in (("rl_buffer", c["env_transitions"]),
                        ("demo_buffer", c["demo_transitions"] + c["intervention_transitions"])):
        file = os.path.join(path, name + ".npz")
        n = _buffer_size(file, files[name])
        capacity = state.get("buffer_capacity")
        exact = isinstance(capacity, int) and total <= capacity and 2 * total <= capacity
        if n > total or (exact and n != total):
            expect(name + ".npz", n, total, "transitions")
    return {"path": path, "state": state, "learner": files["learner"], "actor": files["actor"]}


def check_metrics(run_dir, columns, episodes: int, last_step: int) -> list:
    """metrics.csv's rows up to the checkpoint's ``episodes``: refused by name when it holds fewer
    (a cut file) or when its rows disagree with the checkpoint."""
    path = os.path.join(run_dir, METRICS)
    rows = read_rows(path, columns, required=episodes > 0)
    if len(rows) < episodes:
        raise ValueError(f"{path} holds {len(rows)} episodes, but the checkpoint is at episode {episodes}; "
                         f"the file was cut or replaced (restore it, or start a new run)")
    rows = rows[:episodes]
    for i, row in enumerate(rows, start=1):
        if row["episode"] != i or row["step"] is None or row["step"] > last_step:
            raise ValueError(f"{path}: row {i} (episode {row['episode']}, step {row['step']}) does not fit "
                             f"the checkpoint (episode {episodes} at step {last_step})")
    return rows


def check_learner_log(run_dir, columns, last_step: int, expected=None) -> list:
    """learner.csv's rows up to the checkpoint's step; refused by name when it holds fewer than
    the ``expected`` rows state.json counted (``None``: a run from before learner.csv, no check)."""
    path = os.path.join(run_dir, LEARNER)
    rows = read_rows(path, columns, required=bool(expected))
    rows = [r for r in rows if r["step"] is not None and r["step"] <= last_step]
    if expected is not None and len(rows) < expected:
        raise ValueError(f"{path} holds {len(rows)} rows up to step {last_step}, but the checkpoint counted "
                         f"{expected}; the file was cut or replaced (restore it, or start a new run)")
    return rows


def check_resume(run_dir, streams, episode_columns, learner_columns) -> dict:
    """Everything ``--resume`` reads, read and checked, with nothing written: config.json, the
    checkpoint (state.json, every .npz, their counters against each other and the buffers),
    metrics.csv and learner.csv (``*_columns``: their headers, ``minihil.metrics``'s).
    ValueError naming the first file found wrong."""
    config = read_config(run_dir)
    point = check_checkpoint(run_dir, streams)
    c = point["state"]["counters"]
    point["config"] = config
    point["metrics"] = check_metrics(run_dir, episode_columns, c["episodes"], c["env_transitions"])
    rows = point["state"].get("learner_rows")
    if rows is not None and not _whole(rows):
        raise ValueError(f"{os.path.join(point['path'], STATE)}: 'learner_rows' must be a whole number, got {rows!r}")
    point["learner_log"] = check_learner_log(run_dir, learner_columns, c["env_transitions"], rows)
    return point
