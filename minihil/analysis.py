"""``python -m minihil.analysis RUN``: the paper's Section 5 on a training run (HIL-SERL Eq. 4, Figs. 6 and 7).

    python -m minihil.train --task insert --obs state --keep-checkpoints --out runs/ins    # or the table's hilserl cell
    python -m minihil.analysis runs/ins [--compare runs/ins-hgdagger] [--points 3]

Three figures (PNG, into ``RUN/analysis/`` or ``--out``) and ``analysis.json`` with every number:

- ``funnel.png``: where the end effector went, as heatmaps of visited states over the task's
  workspace, for ``--points`` stages of training (the paper's Fig. 6 A and D): HIL-SERL's run and,
  when there is one, the HG-DAgger run matched to it (``--compare``; in a table folder the sibling
  ``hgdagger/seed<k>`` is found by itself). The paper sees HIL-SERL's visits narrow into a
  "funnel" toward the target and HG-DAgger's stay spread out. ``analysis.json`` gives each
  heatmap's share of visits in its busiest tenth of cells (1.0: all in a few cells).
- ``critical_states.png``: Eq. (4), the variance of Q when uniform noise in [-c, c] (c = 0.2) is
  added to the policy's action, by Monte Carlo over 100 samples, for states visited in each stage,
  with the critics of the checkpoint that closes the stage (Fig. 6 B and C): over the workspace,
  and against Q itself. The paper calls states of high variance "critical" and finds them in the
  funnel, with high Q.
- ``policy_std.png``: the final policy's standard deviation (of its Gaussian, before the tanh)
  along evaluation episodes (Fig. 7 E-H): the paper's insertion policy starts high (~0.6) and
  falls near the target (reactive), its whipping policy stays near 0 throughout (predictive).

The states are the run's own: HIL-SERL's RL buffer (``checkpoint/rl_buffer.npz``: every online
transition, in order, when the buffer kept them all, the default) and HG-DAgger's ``visited.npz``.
The critics of earlier points in training need ``train --keep-checkpoints`` (the table's hilserl
cell has it); a run without them gets Eq. (4) for its last stage only, with the critics of its
final checkpoint. Workspaces: insert,
the end effector relative to the slot bottom (world y and z, cm; from ``target_pose``); flip, the
object relative to the pan (its x and z, cm; from ``object_pose``); state runs only.
"""
import argparse
import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from minihil import runfolder  # noqa: E402
from minihil.figures import COLORS, Figure, colorbar, colormap  # noqa: E402

NOISE = 0.2     # HIL-SERL Section 5.1: "uniform random noise from [-0.2, 0.2] to the action"
SAMPLES = 100   # "... using Monte Carlo sampling with 100 samples"
BINS = 40       # heatmap cells per axis


# ----------------------------------------------------------------------------------------------
# HIL-SERL Eq. (4): critical states.

# HIL-SERL Eq. (4): Var[Q(s, a)] = E_eps[(Q(s, a + eps) - E_eps Q(s, a + eps))^2], eps ~ U[-c, c].
def q_variance(q_fn, obs, action, rng, c: float = NOISE, samples: int = SAMPLES, chunk: int = 128,
               noise_dims: int | None = None) -> tuple:
    """Monte Carlo estimate of Eq. (4) at N states.

    Args:
        q_fn: ``(obs (M, D), action (M, A)) -> (M,)`` Q-values (e.g. the mean over the critics).
        obs: (N, D) features; action: (N, A) the policy's actions, normalised to [-1, 1].
        rng: np.random.Generator for the noise; c: half-width of the uniform noise; samples: K.
        noise_dims: the noise goes on the first ``noise_dims`` action entries only (None: all of
            them). A gripper's entries (the last ones of pick_insert's action when the gripper is
            a continuous RLPD dimension, ``--no-grasp-critic``) keep the policy's value: the
            paper perturbs the arm's motion, and a gripper command is discrete.
    The noisy action is clipped to [-1, 1] (the env's action space: an action beyond it is the
    same as the bound). Returns ``(var (N,), mean (N,))``: the population variance (1/K) and the
    mean of the K sampled Q-values of each state.
    """
    obs, action = np.asarray(obs, np.float32), np.asarray(action, np.float32)
    N, A = action.shape
    k = A if noise_dims is None else int(noise_dims)
    if not 0 < k <= A:
        raise ValueError(f"q_variance: noise_dims must be in 1..{A} (the action's size), got {noise_dims}")
    var, mean = np.empty(N), np.empty(N)
    for s in range(0, N, chunk):
        o, a = obs[s:s + chunk], action[s:s + chunk]                            # (n, D), (n, A)
        n = len(a)
        eps = np.zeros((samples, n, A), np.float32)                             # (K, n, A)
        eps[..., :k] = rng.uniform(-c, c, size=(samples, n, k))
        noisy = np.clip(a[None] + eps, -1.0, 1.0).reshape(samples * n, A)       # (K n, A)
        q = np.asarray(q_fn(np.tile(o, (samples, 1)), noisy), np.float64).reshape(samples, n)  # (K, n)
        var[s:s + n], mean[s:s + n] = q.var(axis=0), q.mean(axis=0)
    return var, mean


# ----------------------------------------------------------------------------------------------
# Where the robot was: the task's workspace coordinates of visited states.

def _quat_to_R(q) -> np.ndarray:
    """Quaternions (N, 4) w-x-y-z -> rotation matrices (N, 3, 3)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


SLOT_R = np.diag([-1.0, 1.0, -1.0])  # insert's slot_bottom site in the world (env.py: quat "0 0 1 0")


def workspace(task: str, obs: dict) -> tuple:
    """``(coords (N, 2) in cm, (x label, y label))`` of visited states for the heatmaps.

    insert: the tcp relative to the slot bottom in world axes, from ``target_pose`` (the slot in
    the tcp frame, t, and its rotation Q = R_tcp^T R_slot): tcp - slot = R_slot (-Q^T t), of which
    world y and z are plotted (the paper's Fig. 6 axes: the end effector's Y and Z). flip: the
    object in the pan's frame (``object_pose[:3]``): x and z."""
    if task in ("insert", "pick_insert"):  # pick_insert: the same slot (its target_pose), 10 cm in +y of the part
        if "target_pose" not in obs:
            raise ValueError(f"analysis of {task} needs target_pose in the observations (an --obs state run)")
        t = np.asarray(obs["target_pose"], np.float64)                           # (N, 7)
        Q = _quat_to_R(t[:, 3:7])                                                # (N, 3, 3)
        p = -np.einsum("nji,nj->ni", Q, t[:, :3])                                # (N, 3) tcp in the slot frame
        world = p @ SLOT_R.T                                                     # (N, 3)
        return 100.0 * world[:, 1:3], ("tcp y - slot y (cm)", "tcp height above slot bottom (cm)")
    if task == "flip":
        if "object_pose" not in obs:
            raise ValueError("analysis of flip needs object_pose in the observations (an --obs state run)")
        o = np.asarray(obs["object_pose"], np.float64)
        return 100.0 * o[:, [0, 2]], ("object x in the pan frame (cm)", "object z above the pan (cm)")
    raise ValueError(f"minihil.analysis knows the workspaces of insert, pick_insert and flip, not {task!r}")


def heatmap_counts(coords, extent, bins: int = BINS) -> np.ndarray:
    """Visits per cell: (bins_y, bins_x) int, row 0 at the TOP (largest y). A state outside
    ``extent`` ((x0, x1), (y0, y1)) is counted in the nearest edge cell, so the counts always sum
    to the number of states."""
    c = np.asarray(coords, np.float64).reshape(-1, 2)
    (x0, x1), (y0, y1) = extent
    ix = np.clip(((c[:, 0] - x0) / (x1 - x0) * bins).astype(np.int64), 0, bins - 1)
    iy = np.clip(((c[:, 1] - y0) / (y1 - y0) * bins).astype(np.int64), 0, bins - 1)
    counts = np.zeros((bins, bins), np.int64)
    np.add.at(counts, (bins - 1 - iy, ix), 1)
    return counts


def concentration(counts, share: float = 0.1) -> float:
    """Fraction of all visits that fall in the busiest ``share`` of the visited cells (a funnel:
    high; visits spread evenly: close to ``share``)."""
    v = np.sort(np.asarray(counts).ravel())[::-1]
    v = v[v > 0]
    if not len(v):
        return 0.0
    k = max(1, int(round(share * len(v))))
    return float(v[:k].sum() / v.sum())


# ----------------------------------------------------------------------------------------------
# The run's data: visited states, stages, critics at checkpoints, the final policy.

def visited_states(run_dir: str) -> dict:
    """``{"obs": {k: (N, ...)}, "step": (N,)}``: every state a run's training episodes visited, in
    order (``step``: the online step it was visited at, from 1). HIL-SERL: its RL buffer in the
    checkpoint; HG-DAgger: ``visited.npz``."""
    from minihil.hgdagger import VISITED
    path = os.path.join(run_dir, VISITED)
    if os.path.exists(path):
        d = runfolder.load_npz(path)
        return {"obs": {k[4:]: v for k, v in d.items() if k.startswith("obs/")}, "step": d["step"]}
    path = os.path.join(runfolder.checkpoint_path(run_dir), "rl_buffer.npz")
    if not os.path.exists(path):
        raise ValueError(f"{run_dir}: neither {VISITED} nor a checkpoint's rl_buffer.npz there (not a training run?)")
    d = runfolder.load_npz(path)
    obs = {k[len("frames/"):]: v[d["obs_idx"]] for k, v in d.items() if k.startswith("frames/")}
    state = runfolder.read_json(os.path.join(runfolder.checkpoint_path(run_dir), runfolder.STATE))
    n, total = len(d["obs_idx"]), int(state["counters"]["env_transitions"])
    # The buffer keeps the newest transitions: with a smaller capacity the oldest are gone.
    return {"obs": obs, "step": np.arange(total - n + 1, total + 1, dtype=np.int64)}


def stage_ends(kept: list, last_step: int, points: int) -> list:
    """The steps closing up to ``points`` stages of training: for each of 1/points, 2/points, ..., 1
    of the run the nearest kept checkpoint after the previous stage's (``kept``: their steps; fewer
    stages when fewer checkpoints were kept; none kept: the even fractions themselves)."""
    targets = [last_step * (j + 1) / points for j in range(points)]
    if not kept:
        return sorted({max(1, int(round(t))) for t in targets})
    ends = []
    for t in targets:
        later = [s for s in kept if s > (ends[-1] if ends else 0)]
        if later:
            ends.append(min(later, key=lambda s: abs(s - t)))
    return ends


def load_agent(run_dir: str, learner_file: str):
    """``(agent, cfg, featurize, noise_dims)``: the RLPD agent (critics and actor) saved in a kept
    checkpoint's learner.npz, for the run's settings (the motion part when the task has a grasp
    critic), and how many leading entries of its action are the arm's twist (Eq. 4's noise)."""
    from minihil import wiring as W
    from minihil.actor import unpack_obs
    cfg = W.load_run_config(run_dir)
    env = W.make_env(cfg, evaluation=True)
    keys = W.policy_keys(env.observation_space, cfg.obs)
    agent = W.make_agent(env, keys, cfg.obs, W.agent_config(cfg), np.random.default_rng(0),
                         grasp=W.grasp_config(cfg, env))
    n_grippers = int(getattr(env, "n_grippers", 0))
    env.close()
    try:
        agent.load_state_dict(unpack_obs("agent", runfolder.load_npz(learner_file)))
    except (KeyError, ValueError) as e:
        raise ValueError(f"{learner_file}: does not fit the run's settings ({e})") from None
    # The twist's share of the action: the whole of RLPD's with a grasp critic (its own agent), all
    # but the gripper entries when the gripper is an RLPD dimension (--no-grasp-critic).
    motion = getattr(agent, "motion", agent)
    noise_dims = motion.act_dim - (0 if hasattr(agent, "motion") else n_grippers)
    return motion, cfg, W.make_featurize(cfg.obs, keys), noise_dims


def critics_at(run_dir: str) -> dict:
    """``{step: learner file}``: the checkpoints ``train --keep-checkpoints`` kept, and the run's
    last checkpoint (``checkpoint/learner.npz``, at its step), so that a run without kept
    checkpoints still has its final critics."""
    found = dict(runfolder.kept_checkpoints(run_dir))
    last = os.path.join(runfolder.checkpoint_path(run_dir), "learner.npz")
    if os.path.exists(last):
        state = runfolder.read_json(os.path.join(runfolder.checkpoint_path(run_dir), runfolder.STATE))
        found.setdefault(int(state["counters"]["env_transitions"]), last)
    return found


def critical_states(run_dir: str, ends: list, visited: dict, rng, states: int = 400) -> list:
    """Per stage: up to ``states`` visited states of the stage, their workspace coordinates, Q and
    Eq. (4)'s variance under the critics of the checkpoint that closes it (``critics_at``; None
    for a stage without one)."""
    kept = critics_at(run_dir)
    out, start = [], 0
    for end in ends:
        rows = np.nonzero((visited["step"] > start) & (visited["step"] <= end))[0]
        start = end
        if end not in kept or not len(rows):
            out.append(None)
            continue
        rows = np.sort(rng.choice(rows, size=min(states, len(rows)), replace=False))
        agent, cfg, featurize, noise_dims = load_agent(run_dir, kept[end])
        obs = {k: v[rows] for k, v in visited["obs"].items()}
        f = featurize(obs)                                                       # (n, D)
        a = np.asarray(agent.act(f, None, True), np.float32)                     # (n, A) the policy's action

        def q_fn(o, act):
            return agent.q_values(o, act).mean(axis=0)                          # mean over the critics
        var, q = q_variance(q_fn, f, a, rng, noise_dims=noise_dims)
        out.append({"step": int(end), "coords": workspace(cfg.task, obs)[0], "var": var, "q": q})
    return out


def policy_std(run_dir: str, episodes: int = 3, tries: int = 20) -> list:
    """The final policy (policy.npz) on evaluation seeds, acting with its mean: per step its
    Gaussian's std (before the tanh) and its action, for the first ``episodes`` successful
    episodes (failed ones when fewer succeed in ``tries``). Returns
    ``[{"seed", "success", "std" (T, A), "mean" (T, A), "gripper" (T, G)}]``: A the twist's entries
    (the whole action of a task without a gripper), G the gripper commands executed (0 columns
    without a gripper)."""
    from minihil import nn, wiring as W
    from minihil.actor import EVAL_SEED_BASE, unpack_params
    cfg = W.load_run_config(run_dir)
    env = W.make_env(cfg, evaluation=True)
    keys = W.policy_keys(env.observation_space, cfg.obs)
    policy = W.make_agent(env, keys, cfg.obs, W.agent_config(cfg), np.random.default_rng(0), policy_only=True,
                          grasp=W.grasp_config(cfg, env))
    policy.load_actor_params(unpack_params(runfolder.load_npz(os.path.join(run_dir, runfolder.POLICY)))[1])
    motion, featurize = getattr(policy, "motion", policy), W.make_featurize(cfg.obs, keys)
    n_grippers = int(getattr(env, "n_grippers", 0))
    # The twist's entries of RLPD's Gaussian: all of them with a grasp critic, all but the gripper's
    # when the gripper is an RLPD dimension (--no-grasp-critic).
    cut = None if hasattr(policy, "motion") or not n_grippers else -n_grippers
    found, failed = [], []
    for i in range(tries):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + i)
        stds, means, grips = [], [], []
        while True:
            f = featurize({k: np.asarray(obs[k])[None] for k in keys})
            with nn.no_grad():
                mu, log_std = motion._policy(motion._features(f))
            stds.append(np.exp(log_std.data[0][:cut]))
            means.append(np.tanh(mu.data[0][:cut]))
            action = np.asarray(policy.act(f, None, True), np.float32)[0]
            grips.append(action[len(action) - n_grippers:])                     # (n_grippers,) executed
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        ep = {"seed": EVAL_SEED_BASE + i, "success": bool(info.get("success", False)),
              "std": np.array(stds), "mean": np.array(means), "gripper": np.array(grips).reshape(len(grips), n_grippers)}
        (found if ep["success"] else failed).append(ep)
        if len(found) == episodes:
            break
    env.close()
    return (found + failed)[:episodes]


# ----------------------------------------------------------------------------------------------
# Figures

def _extent(coords_list) -> tuple:
    c = np.concatenate([c for c in coords_list if len(c)])
    lo, hi = np.percentile(c, 0.5, axis=0), np.percentile(c, 99.5, axis=0)
    pad = 0.05 * (hi - lo) + 1e-3
    return ((lo[0] - pad[0], hi[0] + pad[0]), (lo[1] - pad[1], hi[1] + pad[1]))


def funnel_figure(path, rows: dict, ends_by_row: dict, task: str, labels, extent) -> dict:
    """Heatmaps: one row per run (``rows``: {name: visited}), one column per stage. Returns the
    numbers drawn: counts per stage, their concentration."""
    n = max(len(e) for e in ends_by_row.values())
    fig = Figure(330 * n + 120, 300 * len(rows), title=f"{task}: visited states over training (log colour per panel)",
                 note="Each panel: the states visited during one stage of training (steps after the previous stage up "
                      "to the step named), counted per cell; colour: log(1 + count) / log(1 + the panel's largest count). "
                      "'top 10%': share of the visits in the busiest tenth of the visited cells.")
    numbers = {}
    for r, (name, visited) in enumerate(rows.items()):
        coords = workspace(task, visited["obs"])[0]
        start, numbers[name] = 0, []
        for j, end in enumerate(ends_by_row[name]):
            sel = (visited["step"] > start) & (visited["step"] <= end)
            counts = heatmap_counts(coords[sel], extent)
            top = concentration(counts)
            box = (j / (n + 0.35), r / len(rows), (j + 1) / (n + 0.35), (r + 1) / len(rows))
            p = fig.panel(box, extent[0], extent[1], xlabel=labels[0], ylabel=f"{name}, steps {start + 1}-{end}")
            p.heatmap(np.log1p(counts) / np.log1p(max(counts.max(), 1)))
            p.text(extent[0][0], extent[1][1], f" {int(sel.sum())} states, top 10%: {top:.2f}", color=(255, 255, 255))
            numbers[name].append({"steps": [start + 1, int(end)], "states": int(sel.sum()), "top10_share": top,
                                  "counts": counts.tolist()})
            start = end
    colorbar(fig, (n / (n + 0.35), 0.1, 1.0, 0.9), 0.0, 1.0, "log scale")
    fig.save(path)
    return {"extent_cm": [list(extent[0]), list(extent[1])], "axes": list(labels), "runs": numbers}


def critical_figure(path, crit: list, task: str, labels, extent) -> dict:
    """Row 1: Var[Q] (Eq. 4) of visited states over the workspace; row 2: Var[Q] against Q."""
    done = [c for c in crit if c is not None]
    vmax = max(float(np.percentile(np.concatenate([c["var"] for c in done]), 99)), 1e-12)
    qs = np.concatenate([c["q"] for c in done])
    n = len(crit)
    fig = Figure(360 * n + 120, 620, title=f"{task}: critical states, Eq. (4): Var of Q under U[-{NOISE}, {NOISE}] "
                                          f"action noise ({SAMPLES} samples), critics of the checkpoint closing each stage",
                 note=f"Top: each dot a visited state of the stage at its place in the workspace (y: {labels[1]}), coloured by Var[Q] "
                      "(colour bar: 0 to the 99th percentile over all panels). Bottom: the same states, Var[Q] against "
                      "Q (the mean over the sampled actions and the critics). The paper: high variance in the funnel, with high Q.")
    numbers = []
    for j, c in enumerate(crit):
        top = fig.panel((j / (n + 0.35), 0.0, (j + 1) / (n + 0.35), 0.5), extent[0], extent[1], xlabel=labels[0],
                        ylabel="-" if c is None else f"critics at step {c['step']}")
        if c is None:
            top.text(extent[0][0], extent[1][1], " no kept checkpoint here (train --keep-checkpoints)")
            numbers.append(None)
            continue
        order = np.argsort(c["var"])  # the critical states drawn last, on top
        top.points(c["coords"][order, 0], c["coords"][order, 1], colormap(c["var"][order] / vmax), r=3)
        bottom = fig.panel((j / (n + 0.35), 0.5, (j + 1) / (n + 0.35), 1.0), (float(qs.min()), float(qs.max())),
                           (0.0, vmax * 1.05), xlabel="Q (mean over critics)", ylabel="Var[Q]" if j == 0 else "")
        bottom.points(c["q"], np.minimum(c["var"], vmax * 1.05), COLORS[0], r=2)
        corr = float(np.corrcoef(c["q"], c["var"])[0, 1]) if np.std(c["var"]) > 0 and np.std(c["q"]) > 0 else None
        numbers.append({"step": c["step"], "states": int(len(c["var"])), "var_mean": float(c["var"].mean()),
                        "var_p90": float(np.percentile(c["var"], 90)), "q_mean": float(c["q"].mean()),
                        "corr_q_var": corr})
    colorbar(fig, (n / (n + 0.35), 0.05, 1.0, 0.45), 0.0, vmax, "Var[Q]")
    fig.save(path)
    return {"noise": NOISE, "samples": SAMPLES, "checkpoints": numbers}


def std_figure(path, episodes: list, task: str) -> dict:
    """Left: the policy's std (mean over action dimensions) along each episode; right: its mean
    action per dimension along the first episode."""
    from minihil.actor import EVAL_SEED_BASE
    T = max(len(e["std"]) for e in episodes)
    top = max(float(max(e["std"].mean(axis=1).max() for e in episodes)) * 1.1, 0.1)
    fig = Figure(1200, 380, title=f"{task}: the final policy along evaluation episodes (reactive or predictive?)",
                 note="Left: the standard deviation of the policy's Gaussian (before the tanh), mean over the action "
                      "dimensions, at every step of each episode (mean action executed, no human). Right: the policy's "
                      "action (tanh of the mean) per dimension along the first episode (dashed black: the gripper command "
                      "executed, -1 open, +1 close, on tasks with a gripper). The paper: RAM insertion's std "
                      "starts near 0.6 and falls near the target; Jenga whipping's stays near 0.")
    left = fig.panel((0, 0.05, 0.5, 1), (0, T), (0, top), xlabel="step of the episode (0.1 s)", ylabel="policy std")
    for i, e in enumerate(episodes):
        left.line(np.arange(len(e["std"])), e["std"].mean(axis=1), COLORS[i % len(COLORS)])
    right = fig.panel((0.5, 0.05, 1, 1), (0, T), (-1, 1), xlabel="step of the episode (0.1 s)",
                      ylabel="action (tanh of the mean), one line per dimension, first episode")
    first = episodes[0]
    for d in range(first["mean"].shape[1]):
        right.line(np.arange(len(first["mean"])), first["mean"][:, d], COLORS[d % len(COLORS)])
    for g in range(first.get("gripper", np.zeros((0, 0))).shape[1]):  # a gripper's executed command, dashed
        right.line(np.arange(len(first["gripper"])), first["gripper"][:, g], (0, 0, 0), dash=True)
    fig.legend([(f"evaluation episode {e['seed'] - EVAL_SEED_BASE} ({'success' if e['success'] else 'failure'})",
                 COLORS[i % len(COLORS)]) for i, e in enumerate(episodes)], x=80)
    fig.save(path)
    k = lambda e, part: float(e["std"][part].mean())  # noqa: E731
    return {"episodes": [{"seed": e["seed"], "success": e["success"], "steps": len(e["std"]),
                          "std_first5": k(e, slice(0, 5)), "std_last5": k(e, slice(-5, None)),
                          "std_mean": float(e["std"].mean())} for e in episodes]}


# ----------------------------------------------------------------------------------------------

def find_hgdagger(run_dir: str) -> str | None:
    """A table folder's HG-DAgger run matched to this one (``OUT/hgdagger/seed<k>`` beside
    ``OUT/hilserl/seed<k>``), or ``<run>-hgdagger``; None when there is none."""
    run_dir = os.path.normpath(run_dir)
    seed, cell = os.path.basename(run_dir), os.path.dirname(run_dir)
    for cand in (os.path.join(os.path.dirname(cell), "hgdagger", seed), run_dir + "-hgdagger"):
        if os.path.isfile(os.path.join(cand, "visited.npz")):
            return cand
    return None


def check_compare(run_dir: str, compare: str, cfg) -> None:
    """``--compare``: an HG-DAgger run folder (``minihil.hgdagger``) other than ``run_dir``, of its
    task and observations; ValueError saying which is not so."""
    if os.path.realpath(compare) == os.path.realpath(run_dir):
        raise ValueError(f"--compare {compare} is the analysed run itself; give the HG-DAgger run matched to it "
                         f"(python -m minihil.hgdagger --reference {run_dir})")
    try:
        config = runfolder.read_config(compare)
    except ValueError as e:
        raise ValueError(f"--compare: {e}") from None
    t = config["train"]
    if config.get("algo") != "hgdagger":
        raise ValueError(f"--compare {compare}: a run of minihil.train (--algo {t.get('algo')}), not an HG-DAgger "
                         f"run; give a folder of python -m minihil.hgdagger --reference {run_dir}")
    if (t.get("task"), t.get("obs")) != (cfg.task, cfg.obs):
        raise ValueError(f"--compare {compare}: an HG-DAgger run of --task {t.get('task')} --obs {t.get('obs')}, "
                         f"but {run_dir} is one of --task {cfg.task} --obs {cfg.obs}; give the HG-DAgger run of "
                         f"the same task")


def check_out(out: str) -> None:
    """``--out`` must not lie inside a run folder's checkpoint folders, which training replaces
    (the figures would be lost at its next checkpoint); ValueError."""
    managed = (runfolder.CHECKPOINT, runfolder.CHECKPOINT + ".old", runfolder.CHECKPOINT + ".tmp", runfolder.KEPT)
    path = os.path.realpath(out)
    while True:
        parent, name = os.path.split(path)
        if name in managed and os.path.isfile(os.path.join(parent, runfolder.CONFIG)):
            raise ValueError(f"--out {out}: inside the {name}/ folder of the run {parent}, which training rewrites "
                             f"(the figures would be lost); give a folder outside it (default: RUN/analysis)")
        if parent == path:
            return
        path = parent


def analyse(run_dir: str, out: str | None = None, compare: str | None = None, points: int = 3,
            states: int = 400, seed: int = 0, tries: int = 20) -> dict:
    """All three figures and analysis.json for ``run_dir``; returns analysis.json's dict."""
    from minihil.progress import Ticker
    from minihil.settings import load_run_config
    cfg = load_run_config(run_dir)
    if cfg.algo != "rlpd":
        raise ValueError(f"{run_dir}: a {cfg.algo} run; give a HIL-SERL run (its HG-DAgger run goes to --compare)")
    if cfg.obs != "state":
        raise ValueError(f"{run_dir}: an --obs {cfg.obs} run; the analysis reads the workspace from state "
                         f"observations (train --obs state)")
    if compare:
        check_compare(run_dir, compare, cfg)
    else:
        compare = find_hgdagger(run_dir)
        try:
            compare and check_compare(run_dir, compare, cfg)
        except ValueError as e:
            print(f"analysis: not comparing with {compare}, found beside the run ({e})", flush=True)
            compare = None
    out = out or os.path.join(run_dir, "analysis")
    check_out(out)
    visited = {"HIL-SERL": visited_states(run_dir)}
    if compare:
        visited["HG-DAgger"] = visited_states(compare)
    if len(visited["HIL-SERL"]["step"]) == 0:
        raise ValueError(f"{run_dir}: no online transitions yet (a --steps 0 run, or one before its first checkpoint "
                         f"with online steps): nothing to analyse; train it further (python -m minihil.train "
                         f"--resume {run_dir} --steps N) first")
    if compare and len(visited["HG-DAgger"]["step"]) == 0:
        raise ValueError(f"--compare {compare}: the HG-DAgger run visited no states (no training episode); "
                         f"give a finished HG-DAgger run")
    os.makedirs(out, exist_ok=True)
    rng = np.random.default_rng(seed)
    tick = Ticker("analysis", 4, "parts")
    kept = [s for s, _ in runfolder.kept_checkpoints(run_dir)]
    ends = {name: stage_ends(kept if name == "HIL-SERL" else [], int(v["step"][-1]), points) for name, v in visited.items()}
    labels = workspace(cfg.task, visited["HIL-SERL"]["obs"])[1]
    extent = _extent([workspace(cfg.task, v["obs"])[0] for v in visited.values()])
    result = {"run": run_dir, "compare": compare, "task": cfg.task, "points": points,
              "kept_checkpoints": kept, "stage_ends": ends}
    result["funnel"] = funnel_figure(os.path.join(out, "funnel.png"), visited, ends, cfg.task, labels, extent)
    tick.update(1, "funnel.png", force=True)
    crit = critical_states(run_dir, ends["HIL-SERL"], visited["HIL-SERL"], rng, states)
    if any(c is not None for c in crit):
        result["critical_states"] = critical_figure(os.path.join(out, "critical_states.png"), crit, cfg.task,
                                                    labels, extent)
    tick.update(2, "critical_states.png" + ("" if kept else " (the last stage only: train --keep-checkpoints keeps "
                                                            "the earlier critics)") if "critical_states" in result else
                "no critical states: the run has no checkpoint", force=True)
    if os.path.exists(os.path.join(run_dir, runfolder.POLICY)):
        result["policy_std"] = std_figure(os.path.join(out, "policy_std.png"), policy_std(run_dir, tries=tries), cfg.task)
    tick.update(3, "policy_std.png", force=True)
    runfolder.write_json(os.path.join(out, "analysis.json"), result)
    tick.update(4, f"-> {out}", force=True)
    return result


def main(argv=None) -> int:
    from minihil import cli
    parser = argparse.ArgumentParser(prog="python -m minihil.analysis", description=__doc__.split("\n")[0])
    parser.add_argument("run", help="a HIL-SERL run folder (--obs state; --keep-checkpoints for Eq. 4)")
    parser.add_argument("--compare", default=None, help="the HG-DAgger run folder for the funnel (default: found beside RUN)")
    parser.add_argument("--out", default=None, help="folder of the figures and analysis.json (default RUN/analysis)")
    parser.add_argument("--points", type=cli.ranged(int, 1, 20), default=3, help="stages of training shown")
    parser.add_argument("--states", type=cli.ranged(int, 1, 100_000), default=400, help="states per stage for Eq. 4")
    parser.add_argument("--seed", type=cli.ranged(int, 0), default=0, help="seed of the state subsample and the noise")
    parser.add_argument("--tries", type=cli.ranged(int, 1, 1000), default=20,
                        help="evaluation episodes tried for 3 successful ones in policy_std.png")
    args = parser.parse_args(argv)
    return cli.run_command("minihil.analysis", lambda: analyse(args.run, args.out, args.compare, args.points,
                                                               args.states, args.seed, args.tries))


if __name__ == "__main__":
    sys.exit(main())
