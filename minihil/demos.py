"""Demonstration files: what a person recorded (``python -m minihil.teleop``), for ``train --demos-from``.

A demo file is a ``minihil.buffers.ReplayBuffer`` file (npz, no pickle; ``ReplayBuffer.load``
reads it) whose metadata also holds ``demos``, the provenance (task, seed, who, date_utc,
action_dim, device, format ``minihil.demos`` and its version), and whose arrays also hold each
episode's start seed, length and success. The observations are the state-mode ones.

The simulation is deterministic, so replaying an episode's actions from its seed in the training
env (``replay_demos``) gives that env's observations (state, or camera codes) and rewards (the
simulator's or the classifier's); the recorded observations check on the way that the replay is
the recorded episode.
"""
import json
import os

import numpy as np

from minihil import npzfile

DEMO_FORMAT = "minihil.demos"
DEMO_VERSION = 1


def save_demos(path: str, episodes: list, provenance: dict, observation_space: dict) -> None:
    """Write demos to ``path`` (.npz, no pickle), replacing it atomically.

    ``episodes``: dicts with ``seed`` (int), ``success`` (bool) and the ``add_batch`` fields
    ``obs`` {k: (L, ...)}, ``action`` (L, A), ``reward``, ``next_obs``, ``mask``, ``done`` (L,).
    The file is a ``ReplayBuffer.save`` file (``ReplayBuffer.load`` reads it) whose metadata also
    holds ``demos`` (the provenance) and whose arrays also hold ``episode_seed``,
    ``episode_length`` and ``episode_success`` (E,).
    """
    from minihil.buffers import ReplayBuffer
    keys = sorted(observation_space)
    act_dim = int(provenance["action_dim"])
    total = int(sum(len(ep["action"]) for ep in episodes))
    buf = ReplayBuffer(max(total, 1), {k: observation_space[k] for k in keys}, act_dim)
    for ep in episodes:
        buf.add_batch(**{f: ep[f] for f in ("obs", "action", "reward", "next_obs", "mask", "done")})
    tmp = f"{path}.tmp.npz"
    buf.save(tmp)
    with np.load(tmp, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"][0]))
    meta["demos"] = dict(provenance, format=DEMO_FORMAT, version=DEMO_VERSION, episodes=len(episodes),
                         transitions=total)
    arrays["meta"] = np.array([json.dumps(meta)])
    arrays["episode_seed"] = np.array([int(ep["seed"]) for ep in episodes], np.int64)
    arrays["episode_length"] = np.array([len(ep["action"]) for ep in episodes], np.int64)
    arrays["episode_success"] = np.array([bool(ep["success"]) for ep in episodes], bool)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load_demos(path: str, task: str | None = None, action_dim: int | None = None) -> tuple:
    """``(episodes, provenance)`` from a demo file; ValueError naming the file when it is missing,
    damaged, not a demo file, or of another task or action size than asked.

    Each episode: ``seed``, ``success``, ``obs`` {k: (L, ...)}, ``action`` (L, A), ``reward``,
    ``next_obs``, ``mask``, ``done`` (L,). Also refused: an episode seed of the evaluation
    (>= ``actor.EVAL_SEED_BASE``), and every value ``ReplayBuffer.load`` refuses (an action entry
    outside [-1, 1]: a recording holds what the env executed, which it clips).
    """
    from minihil import env as env_lib
    from minihil.buffers import ReplayBuffer
    what = f"demo file {path}"
    if not os.path.isfile(path):
        raise ValueError(f"{what} does not exist (record one with python -m minihil.teleop)")
    fix = "it is damaged or not written by minihil.teleop"
    try:  # headers checked (dtypes, absurd shapes, no pickle) before any array is read
        arrays = npzfile.read_npz(path, kind="demo file", fix=fix, finite=False,
                                  expect={"meta": (None, "U"), "action": (None, "f")})
        meta = json.loads(str(arrays["meta"].reshape(-1)[0]))
    except (json.JSONDecodeError, IndexError) as e:
        raise ValueError(f"{what} cannot be read (its 'meta' entry is not one JSON text: {e}); {fix}") from None
    prov = meta.get("demos") if isinstance(meta, dict) else None
    if not isinstance(prov, dict) or prov.get("format") != DEMO_FORMAT:
        raise ValueError(f"{what} is not a minihil demo file (no '{DEMO_FORMAT}' provenance in its "
                         f"metadata); record one with python -m minihil.teleop")
    if prov.get("version") != DEMO_VERSION:
        raise ValueError(f"{what} has demo format version {prov.get('version')!r}, this minihil "
                         f"reads version {DEMO_VERSION}")
    if task is not None and prov.get("task") != task:
        raise ValueError(f"{what} holds demos of task {prov.get('task')!r}, expected {task!r}")
    if action_dim is not None and prov.get("action_dim") != int(action_dim):
        raise ValueError(f"{what} holds actions of size {prov.get('action_dim')!r}, the env's "
                         f"action has {action_dim} entries")
    n_actions = len(arrays["action"])
    if type(prov.get("transitions")) is not int or prov["transitions"] != n_actions or n_actions < 1:
        raise ValueError(f"{what}: its provenance says {prov.get('transitions')!r} transitions, its "
                         f"arrays hold {n_actions} actions; {fix}")
    episode_kinds = {"episode_seed": "iu", "episode_length": "iu", "episode_success": "b"}
    for name, kinds in episode_kinds.items():
        a = arrays.get(name)
        if a is None or a.ndim != 1 or a.dtype.kind not in kinds:
            raise ValueError(f"{what}: array {name!r} is "
                             f"{'missing' if a is None else f'{a.dtype} of shape {a.shape}'}, expected "
                             f"one {'bool' if kinds == 'b' else 'whole number'} per episode; {fix}")
    seeds = arrays["episode_seed"]
    if len(seeds) and (seeds.min() < 0 or seeds.max() > np.iinfo(np.int64).max):
        raise ValueError(f"{what}: episode seeds must be in 0..2^63-1, got {seeds.min()}..{seeds.max()}; {fix}")
    from minihil.actor import EVAL_SEED_BASE
    if len(seeds) and seeds.max() >= EVAL_SEED_BASE:
        i = int(np.argmax(seeds >= EVAL_SEED_BASE))
        raise ValueError(f"{what}: episode {i} starts from seed {int(seeds[i])}, one of the evaluation's "
                         f"seeds (>= {EVAL_SEED_BASE}); training on them would measure the policy on its "
                         f"own demos. Record demos on seeds below {EVAL_SEED_BASE}")
    if prov.get("episodes") != len(arrays["episode_length"]):
        raise ValueError(f"{what}: its provenance says {prov.get('episodes')!r} episodes, its arrays "
                         f"hold {len(arrays['episode_length'])}; {fix}")
    try:
        space = env_lib.make(prov["task"], obs="state").observation_space
        buf = ReplayBuffer(max(int(prov["transitions"]), 1), space, int(prov["action_dim"]))
        buf.load(path)  # checks keys, shapes, dtypes and every array against the metadata
        lengths = arrays["episode_length"].astype(np.int64)
        seeds, success = arrays["episode_seed"], arrays["episode_success"]
    except (KeyError, ValueError) as e:
        raise ValueError(f"{what} is damaged or of another minihil version ({type(e).__name__}: {e})") from None
    data = buf.transitions()
    if lengths.sum() != len(data["action"]) or len(seeds) != len(lengths) or len(success) != len(lengths) \
            or (lengths < 1).any() or prov.get("transitions") != len(data["action"]):
        raise ValueError(f"{what}: its {len(lengths)} episode lengths (sum {int(lengths.sum())}) do not "
                         f"match its {len(data['action'])} transitions")
    episodes, start = [], 0
    for seed, length, ok in zip(seeds, lengths, success):
        sl = slice(start, start + int(length))
        episodes.append({"seed": int(seed), "success": bool(ok),
                         "obs": {k: v[sl] for k, v in data["obs"].items()},
                         "next_obs": {k: v[sl] for k, v in data["next_obs"].items()},
                         **{f: data[f][sl] for f in ("action", "reward", "mask", "done")}})
        start += int(length)
    return episodes, prov


def replay_demos(env, path: str, keys: list, task: str) -> tuple:
    """Replay a demo file's episodes in ``env`` (the training env): ``(episodes, provenance)``.

    Each episode is reset from its recorded seed and driven by its recorded actions, stopping
    where the training env ends it (e.g. the classifier's success) or where the recording ended
    (then ``done`` = 1, ``mask`` = 1: a cut, not a termination). The observation entries both the
    file and ``env`` have are checked against the recording at every step; a difference means
    another env version or options, and is an error naming the file. Episodes are returned in
    ``train.collect_demos``' format, with the ``keys`` the buffers store.
    """
    recorded, prov = load_demos(path, task=task, action_dim=env.action_space.shape[0])
    episodes = []
    for i, rec in enumerate(recorded):
        obs, _ = env.reset(seed=rec["seed"])
        rows = []
        for t, action in enumerate(rec["action"]):
            for k in set(obs) & set(rec["obs"]):
                if not np.allclose(obs[k], rec["obs"][k][t], atol=1e-5):
                    raise ValueError(f"demo file {path}: replaying episode {i} (seed {rec['seed']}) does "
                                     f"not reproduce its recorded {k!r} at step {t}; it was recorded "
                                     f"with another version of the env or other env options")
            next_obs, reward, terminated, truncated, info = env.step(action)
            last = t == len(rec["action"]) - 1
            rows.append(({k: obs[k] for k in keys}, action, reward, {k: next_obs[k] for k in keys},
                         0.0 if terminated else 1.0, float(terminated or truncated or last)))
            obs = next_obs
            if terminated or truncated:
                break
        o, a, r, o2, m, d = zip(*rows)
        episodes.append({"obs": {k: np.stack([x[k] for x in o]) for k in keys},
                         "action": np.stack(a).astype(np.float32), "reward": np.array(r, np.float32),
                         "next_obs": {k: np.stack([x[k] for x in o2]) for k in keys},
                         "mask": np.array(m, np.float32), "done": np.array(d, np.float32)})
    return episodes, prov
