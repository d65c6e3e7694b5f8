"""``python -m minihil.classifier --task {flip,insert,pick_insert,handover}``: the learned reward (HIL-SERL Sections 3.3, 3.5).

Collects labelled frames and trains the task's reward classifier (the model, its file format and
its use as the reward are in ``minihil/reward.py``; their names are re-exported here).

In the paper a person teleoperates the robot and clicks a button while the task is done; those
frames are positives, all others negatives (about 200 and 1000). Here the scripted expert plays
the person and the simulator's success flag stands in for the button; the ground truth is
otherwise used only to measure the classifier. Training (appendix "Reward Classifier Training
Details"): binary cross-entropy and Adam 3e-4 on balanced batches with random crop.

``--hard-examples`` runs fresh rollouts after training, adds the frames the classifier got wrong
to the training set and retrains (the paper's extra false-positive / false-negative data).
``--hard-policy RUN`` does the same with rollouts of a training run's policy: when a policy has
learnt to collect the reward where the task is not done (reward hacking), its own states are the
hard examples.

The result is written to ``minihil/weights/classifier_<task>.npz`` by default, where
``reward.load_classifier(task)`` (used by ``python -m minihil.train``) finds it.
"""
import dataclasses
import datetime
import os
import sys
import time
import typing

import numpy as np

from minihil import cli, nn, progress, vision

# The learned reward itself (model, files, env wrapper) lives in minihil.reward (layer 1); its names
# are re-exported here so that ``classifier.load_classifier`` etc. keep working.
from minihil.reward import (CLASSIFIER_FORMAT, DEFAULT_THRESHOLD, DEFAULT_VIEWS, POLICY_CAMERAS, TASK_POLICY_CAMERAS,  # noqa: F401
                            ClassifierRewardEnv, RewardClassifier, default_path, load_classifier,
                            load_or_train, make_pixel_env, save_classifier)


# ========================================= training =============================================

def classifier_loss(clf, obs, labels, rng):
    """Binary cross-entropy of the success logits against 0/1 labels (B,), on cropped views."""
    return nn.bce_with_logits(clf.logits(obs, rng), labels.astype(np.float32))


def train_classifier(clf, data, steps, batch_size, lr, rng, augment="codes", log=None):
    """Adam on balanced batches (half positives, half negatives, drawn with replacement).

    data: dict with ``label`` (N,) and, per view, ``codes/<view>`` (N, C, h, w) uint8 and (for
    augment="pixels") ``images/<view>`` (N, S, S, 3) uint8.
    augment: "codes" (crop the cached feature map by pad/4 cells), "pixels" (the paper's crop of
    the images, then the backbone on every batch: slower) or "none".
    Returns the list of losses.
    """
    if augment not in ("codes", "pixels", "none"):
        raise ValueError(f"augment must be 'codes', 'pixels' or 'none', got {augment!r}")
    pos, neg = np.flatnonzero(data["label"] > 0.5), np.flatnonzero(data["label"] <= 0.5)
    if not len(pos) or not len(neg):
        raise ValueError(f"the classifier needs positive and negative frames, got {len(pos)} and {len(neg)}")
    opt = nn.Adam(clf.parameters(), lr=lr)
    key = "images" if augment == "pixels" else "codes"
    losses = []
    for step in range(steps):
        idx = np.concatenate([rng.choice(pos, batch_size // 2), rng.choice(neg, batch_size - batch_size // 2)])
        obs = {v: data[f"{key}/{v}"][idx] for v in clf.views}
        opt.zero_grad()
        loss = classifier_loss(clf, obs, data["label"][idx], rng if augment != "none" else None)
        loss.backward()
        opt.step()
        losses.append(float(loss.data))
        if log and (step + 1) % max(1, steps // 5) == 0:
            log(f"  step {step + 1:4d}  loss {np.mean(losses[-20:]):.4f}")
    return losses


def predict(clf, data, idx=None):
    """The classifier's 0/1 rewards for frames idx (default all) of a data dict, (n,) float32."""
    idx = np.arange(len(data["label"])) if idx is None else idx
    if not len(idx):
        return np.zeros(0, np.float32)
    return np.concatenate([clf.reward({v: data[f"codes/{v}"][idx[i:i + 256]] for v in clf.views})
                           for i in range(0, len(idx), 256)])


def confusion(clf, data, idx=None):
    """Counts and rates of the classifier's decisions on frames idx (default all), judged by the
    simulator's labels: dict tp, fp, tn, fn, accuracy, fp_rate (of negatives), fn_rate (of positives)."""
    idx = np.arange(len(data["label"])) if idx is None else idx
    pred = predict(clf, data, idx)
    y = data["label"][idx] > 0.5
    p = pred > 0.5
    tp, fp = int(np.sum(p & y)), int(np.sum(p & ~y))
    tn, fn = int(np.sum(~p & ~y)), int(np.sum(~p & y))
    n = max(len(idx), 1)
    return {"tp": tp, "fp": fp, "tn": tn, "fn": fn, "accuracy": (tp + tn) / n,
            "fp_rate": fp / max(fp + tn, 1), "fn_rate": fn / max(fn + tp, 1), "frames": int(len(idx))}


# ========================================= data =================================================

SOURCE = {"expert": 0, "wander": 1, "policy": 2, "near_miss": 3}  # data["source"]: where each frame comes from


NEAR_MISS_DEFAULTS = {"pick_insert": 0.3}  # --near-misses when not given; the tasks that have them


def check_near_misses(task, near_misses, wander):
    """Refuse near misses for a task without them, or shares of the negatives above 1 in all."""
    if near_misses and task not in NEAR_MISS_DEFAULTS:
        raise ValueError(f"--near-misses: only {', '.join(NEAR_MISS_DEFAULTS)} has near-miss episodes "
                         f"(the part let go near the slot); --task {task} takes 0")
    if not 0.0 <= near_misses <= 1.0 or wander + near_misses > 1.0:
        raise ValueError(f"--near-misses {near_misses} and --wander {wander} are shares of the negatives: "
                         f"each in [0, 1], together at most 1")


def near_miss_episode(env, expert, rng, record, ep, settle=12, max_wiggle=3):
    """One near miss (pick_insert): the expert carries the part towards the slot; once it is pinched
    within 3 cm of the slot's axis, at a random step (more likely the closer it is), a few small
    random moves, then the gripper opens and the arm holds still while the part settles beside,
    on or tilted in the slot's mouth: the places an RL policy finds where a classifier trained on
    the expert alone says "success". Only the frames from the drop on are recorded."""
    obs, info = env.reset(seed=int(rng.integers(2 ** 31)))
    expert.reset()
    A = env.action_space.shape[0]
    for _ in range(env.max_steps):
        s = env.expert_state()
        e = s["part_in_slot"]
        lateral = np.hypot(e[0], e[1])
        pinched = s["closed"] and s["pads_touching"] == 2
        if pinched and lateral < 0.03 and e[2] < 0.035 and rng.random() < (0.4 if lateral < 0.008 else 0.1):
            moves = [np.concatenate([rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.6, 0.2, 1), np.zeros(A - 4), [0.0]])
                     for _ in range(int(rng.integers(0, max_wiggle + 1)))]
            opening = [np.concatenate([np.zeros(A - 1), [-1.0]])] + [np.zeros(A)] * settle
            for action in moves + opening:
                obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1))
                record(obs, info, ep)
                if terminated or truncated:
                    return
            return
        obs, _, terminated, truncated, info = env.step(np.clip(expert.act(env, obs), -1, 1))
        if terminated or truncated:
            return


def collect(task, views, positives, negatives, rng, backbone, image_size=64, hold_steps=2,
            noise=0.0, max_episodes=200, wander=0.0, log=None, near_misses=0.0):
    """Frames from scripted-expert episodes, labelled by the simulator's success flag.

    Half of the episodes add Gaussian noise of std ``noise`` to the expert's actions (failures and
    near-misses: the negatives that matter). After a success the arm holds nearly still for up to
    hold_steps steps, as the person in the paper keeps the button down while the task stays done.
    Then ``near_misses`` (a fraction; pick_insert) of the negatives come from ``near_miss_episode``:
    the part let go near the slot but not in it, the states four pixel runs found where classifiers
    trained without them said "success" (README, issue 9). Then ``wander`` (a fraction) of the
    negatives come from episodes of smooth random motion
    (``wander_actions``) that cover the whole workspace: an RL policy explores far from the
    expert's path, and a classifier that has never seen those places may call them a success
    (found here: an insert policy that learnt to park the peg 3 cm beside the slot, where the
    expert-only classifier said "success"). Stops when at least ``positives`` and ``negatives``
    frames are in, then keeps a random subset of that many.
    Returns dict: label (N,), episode (N,) int, source (N,) int8 (``SOURCE``), images/<view>
    (N, S, S, 3), codes/<view> (N, C, h, w).
    """
    from minihil import env as envs
    from minihil import human

    check_wander(wander)
    check_near_misses(task, near_misses, wander)
    env = envs.make(task, obs="pixels", image_size=image_size, cameras=tuple(views))
    expert = human.make_expert(task, rng=np.random.default_rng(rng.integers(2 ** 31)))
    frames = {v: [] for v in views}
    labels, episodes = [], []
    expert_negatives = negatives - int(round(wander * negatives)) - int(round(near_misses * negatives))

    def record(obs, info, ep):
        for v in views:
            frames[v].append(obs[v])
        labels.append(bool(info["success"]))
        episodes.append(ep)

    ep, shown = 0, time.time()

    def show_progress():  # a line every few seconds, so that a long collection is never silent
        nonlocal shown
        if log and time.time() - shown >= progress.EVERY_S:
            shown = time.time()
            log(f"  collecting: {ep} episodes so far, {int(sum(labels))} positive and "
                f"{len(labels) - int(sum(labels))} negative frames")

    while (sum(labels) < positives or len(labels) - sum(labels) < expert_negatives) and ep < max_episodes:
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)))
        expert.reset()
        held = 0
        ep_noise = noise if rng.random() < 0.5 else 0.0  # half the episodes clean, half clumsy
        for _ in range(env.max_steps):
            if info["success"]:
                action = 0.02 * rng.standard_normal(env.action_space.shape)
                held += 1
            else:
                action = expert.act(env, obs) + ep_noise * rng.standard_normal(env.action_space.shape)
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1))
            record(obs, info, ep)
            if truncated or held >= hold_steps or (terminated and not info["success"]):
                break
        ep += 1
        show_progress()
    n_expert_frames = len(labels)
    n_near = int(round(near_misses * negatives))
    n_wander = negatives - expert_negatives - n_near
    # Three times the frames needed, of which a random third is kept: more episodes (start states
    # and paths) for the same count, fewer near-duplicate neighbours. Each source has its own
    # episode budget (the near misses' do not count against the wandering's).
    near_episodes = 0
    while (n_near and len(labels) - n_expert_frames - sum(labels[n_expert_frames:]) < 3 * n_near
           and near_episodes < 2 * max_episodes):
        near_miss_episode(env, expert, rng, record, ep)
        ep, near_episodes = ep + 1, near_episodes + 1
        show_progress()
    n_near_frames = len(labels)
    while (n_wander and len(labels) - n_near_frames - sum(labels[n_near_frames:]) < 3 * n_wander
           and ep - near_episodes < 2 * max_episodes):
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)))
        for action in wander_actions(env.action_space.shape[0], env.max_steps, rng):
            obs, _, terminated, truncated, info = env.step(action)
            record(obs, info, ep)
            if terminated or truncated:
                break
        ep += 1
        show_progress()
    env.close()
    labels, episodes = np.asarray(labels), np.asarray(episodes)
    index = np.arange(len(labels))
    from_expert = index < n_expert_frames
    from_near = (index >= n_expert_frames) & (index < n_near_frames)
    from_wander = index >= n_near_frames
    keep = np.concatenate([rng.permutation(np.flatnonzero(labels))[:positives],
                           rng.permutation(np.flatnonzero(~labels & from_expert))[:expert_negatives],
                           rng.permutation(np.flatnonzero(~labels & from_near))[:n_near],
                           rng.permutation(np.flatnonzero(~labels & from_wander))[:n_wander]])
    keep.sort()
    source = np.where(from_expert, SOURCE["expert"], np.where(from_near, SOURCE["near_miss"], SOURCE["wander"]))
    data = {"label": labels[keep].astype(np.float32), "episode": episodes[keep],
            "source": source[keep].astype(np.int8)}
    for v in views:
        images = np.stack(frames[v])[keep]
        data[f"images/{v}"] = images
        data[f"codes/{v}"] = backbone.codes(images)
    if log:
        log(f"  {ep} episodes -> {int(labels.sum())} positive and {int((~labels).sum())} negative frames "
            f"({int((~labels & from_wander).sum())} of them wandering"
            f"{f', {int((~labels & from_near).sum())} near misses' if n_near else ''}); "
            f"kept {int(data['label'].sum())} and {int((1 - data['label']).sum())}")
    return data


def check_wander(wander):
    """Refuse a ``wander`` fraction outside [0, 1]."""
    if not 0.0 <= wander <= 1.0:
        raise ValueError(f"--wander is the fraction of the negatives from random motion, in [0, 1]; got {wander}")


def wander_actions(act_dim, steps, rng, smooth=0.8):
    """Smooth random motion, (steps, act_dim) in [-1, 1]: a_t = smooth a_(t-1) + noise, with the
    noise scaled so that each coordinate's spread stays about 0.6 (a person moving the arm
    around, not a jitter in place); the env's safety box bounds where it goes."""
    scale = 0.6 * np.sqrt(1.0 - smooth ** 2)
    a = np.zeros(act_dim)
    out = np.empty((steps, act_dim))
    for t in range(steps):
        a = smooth * a + scale * rng.standard_normal(act_dim)
        out[t] = np.clip(a, -1.0, 1.0)
    return out


def policy_frames(run_dir, views, episodes, rng, backbone, task=None, log=None):
    """Frames from rollouts of a training run's policy (``minihil.wiring.load_policy``), labelled by
    the simulator's success flag: the states RL actually visits, where reward hacking happens.

    The policy samples its actions (as the actor does in training) and each episode runs until the
    simulator ends it or the time limit, so that it also goes on past the frames a wrong
    classifier would have stopped it at. Returns the same dict as ``collect`` (episode ids count
    from 0 here too: they are unique within one source, which is all ``holdout_split`` needs).
    """
    from minihil import wiring  # (the parts of a run, below the commands; not the train command)

    check_policy_run(run_dir, task)
    act, run_cfg = wiring.load_policy(run_dir)
    as_codes = run_cfg.augment != "pixels"  # the observations the policy was trained on
    env = make_pixel_env(run_cfg.task, reward="env", codes=as_codes,
                         cameras=tuple(dict.fromkeys(TASK_POLICY_CAMERAS.get(run_cfg.task, POLICY_CAMERAS) + tuple(views))))
    frames = {v: [] for v in views}
    labels, eps = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=int(rng.integers(2 ** 31)))
        for _ in range(env.max_steps):
            obs, _, terminated, truncated, info = env.step(act(obs, rng))
            for v in views:
                frames[v].append(env.last_images[v] if as_codes else obs[v])
            labels.append(float(info["success"]))
            eps.append(ep)
            if terminated or truncated:
                break
    env.close()
    data = {"label": np.asarray(labels, np.float32), "episode": np.asarray(eps),
            "source": np.full(len(labels), SOURCE["policy"], np.int8)}
    for v in views:
        data[f"images/{v}"] = np.stack(frames[v])
        data[f"codes/{v}"] = backbone.codes(data[f"images/{v}"])  # on the classifier's backbone
    if log:
        log(f"  {episodes} policy episodes from {run_dir} -> {len(labels)} frames, {int(sum(labels))} successes")
    return data


def hard_policy_runs(text):
    """The run folders of ``--hard-policy A,B,...`` (spaces around each stripped); ValueError for a
    list that names none, or one folder twice (its policy would be rolled out twice)."""
    runs = [r.strip() for r in text.split(",") if r.strip()]
    if text.strip() and not runs:
        raise ValueError(f"--hard-policy {text!r} names no run folder; expected RUN or RUN1,RUN2")
    seen = {}
    for r in runs:
        real = os.path.realpath(r)
        if real in seen:
            raise ValueError(f"--hard-policy lists the run folder {seen[real]!r} twice (also as {r!r})")
        seen[real] = r
    return runs


def check_policy_run(run_dir, task=None):
    """Refuse, before any work, a ``--hard-policy`` folder that is not a finished or checkpointed
    RLPD run from pixels (of ``task``). Returns its TrainConfig."""
    from minihil import settings
    cfg = settings.load_run_config(run_dir)
    if cfg.obs != "pixels" or cfg.algo != "rlpd":
        raise ValueError(f"--hard-policy {run_dir}: an {cfg.algo} run with --obs {cfg.obs}; it needs an "
                         f"RLPD run trained with --obs pixels (its policy must see the cameras)")
    if task is not None and cfg.task != task:
        raise ValueError(f"--hard-policy {run_dir}: a {cfg.task} run, not {task}")
    from minihil import wiring
    try:  # its policy file too, now, not after minutes of collecting
        wiring.load_policy(run_dir)
    except ValueError as err:
        raise ValueError(f"--hard-policy {run_dir}: {err}") from None
    return cfg


def holdout_split(data, fraction, rng):
    """Split by whole episodes (near-duplicate frames of one episode never straddle the split),
    holding out `fraction` of the episodes with a success and of those without.
    Returns (train, held) data dicts."""
    eps = np.unique(data["episode"])
    has_pos = np.array([data["label"][data["episode"] == e].max() > 0.5 for e in eps])
    held_eps = []
    for group in (eps[has_pos], eps[~has_pos]):
        if len(group):
            held_eps.extend(rng.choice(group, max(1, int(round(fraction * len(group)))), replace=False))
    is_held = np.isin(data["episode"], held_eps)
    return subset(data, np.flatnonzero(~is_held)), subset(data, np.flatnonzero(is_held))


def subset(data, idx):
    return {k: v[idx] for k, v in data.items()}


def merge(a, b):
    return {k: np.concatenate([a[k], b[k]]) for k in a}


# ========================================= command ==============================================

@dataclasses.dataclass
class ClassifierConfig:
    """Settings of ``python -m minihil.classifier`` (every field is a command-line flag)."""
    task: str = "flip"
    """task: flip, insert, pick_insert or handover"""
    views: str = ""
    """comma-separated cameras the classifier sees (default: the task's, flip: wrist, insert: wrist,wrist2, pick_insert: slot,wrist, handover: side,left_wrist,right_wrist)"""
    positives: int = cli.field(200, low=1)
    """success frames to collect (the paper: about 200)"""
    negatives: int = cli.field(1000, low=1)
    """other frames to collect (the paper: about 1000)"""
    holdout: float = cli.field(0.2, low=0, high=0.9)
    """fraction of the episodes held out for evaluation (whole episodes, so no near-duplicate leaks)"""
    steps: int = cli.field(1000, low=0)
    """Adam steps"""
    batch_size: int = cli.field(64, low=2, high=65_536)
    """frames per step, half positives and half negatives"""
    lr: float = cli.field(3e-4, low=0, low_open=True, high=1)
    """Adam learning rate (the paper: 3e-4)"""
    hidden: int = cli.field(256, low=1, high=8192)
    """hidden units of the MLP head"""
    threshold: float = cli.field(DEFAULT_THRESHOLD, low=0, low_open=True, high=1)
    """success threshold on the predicted probability (0.7-0.85 in the official code)"""
    augment: str = "codes"
    """random crop on 'codes' (cached feature map, 1 cell = 4 px), 'pixels' (the paper's, slower) or 'none'"""
    hard_examples: bool = False
    """after training, roll out fresh episodes, add the frames it got wrong, retrain"""
    hard_episodes: int = cli.field(20, low=0)
    """at most this many fresh expert episodes (with twice the noise), and up to as many again of random motion (--wander), are searched for hard examples"""
    hard_policy: str = ""
    """pixel training run folders (minihil.train --out), comma-separated: also roll out each run's
    policy and add the frames the classifier gets wrong there (the paper's extra false-positive
    data; fixes a reward the policy has learnt to hack)"""
    hard_policy_episodes: int = cli.field(20, low=0)
    """episodes of that policy to search"""
    noise: float = cli.field(0.15, low=0, high=10)
    """action noise of the expert in half of the data episodes (more failures and near-misses)"""
    wander: float = cli.field(0.3, low=0, high=1)
    """fraction of the negatives taken from episodes of smooth random motion over the workspace
    (where an exploring policy goes and the expert never does)"""
    near_misses: typing.Optional[float] = cli.field(None, low=0, high=1)
    """fraction of the negatives taken from near-miss episodes: the part let go beside, on or tilted in the slot's mouth (pick_insert only); default 0.3 for pick_insert (NEAR_MISS_DEFAULTS), 0 for the other tasks"""
    hold_steps: int = cli.field(2, low=0)
    """steps kept after each success (few per episode: positives from many episodes, many places)"""
    image_size: int = cli.field(64, low=16, high=1024)
    """camera image side in pixels"""
    seed: int = cli.field(0, low=0)
    """seed of every random choice"""
    out: str = ""
    """output file (default: minihil/weights/classifier_<task>.npz, where train finds it)"""


def run(cfg, argv=None, log=print):
    """Collect, train, evaluate (and optionally add hard examples); save. Returns (clf, report)."""
    t0 = time.time()
    if cfg.task not in DEFAULT_VIEWS:
        raise ValueError(f"unknown task {cfg.task!r}; known tasks: {', '.join(DEFAULT_VIEWS)}")
    views = tuple(v for v in cfg.views.split(",") if v) or DEFAULT_VIEWS[cfg.task]
    check_wander(cfg.wander)  # now, not after minutes of collecting
    near = NEAR_MISS_DEFAULTS.get(cfg.task, 0.0) if cfg.near_misses is None else cfg.near_misses
    check_near_misses(cfg.task, near, cfg.wander)
    hard_runs = hard_policy_runs(cfg.hard_policy)
    for run_dir in hard_runs:
        check_policy_run(run_dir, cfg.task)
    rng = np.random.default_rng(cfg.seed)
    backbone = vision.load_backbone()
    log(f"classifier[{cfg.task}]: collecting ~{cfg.positives} positive and ~{cfg.negatives} negative frames "
        f"(views: {', '.join(views)}) with the scripted expert"
        f"{f' ({near:g} of the negatives near misses)' if near else ''}")
    data = collect(cfg.task, views, cfg.positives, cfg.negatives, rng, backbone, cfg.image_size,
                   hold_steps=cfg.hold_steps, noise=cfg.noise, wander=cfg.wander, log=log,
                   near_misses=near)
    train, held = holdout_split(data, cfg.holdout, rng)
    clf = RewardClassifier(views, rng, backbone=backbone, hidden=cfg.hidden, threshold=cfg.threshold)
    log(f"classifier[{cfg.task}]: training on {len(train['label'])} frames ({int(train['label'].sum())} positive), "
        f"holding out {len(held['label'])} ({int(held['label'].sum())} positive)")
    train_classifier(clf, train, cfg.steps, cfg.batch_size, cfg.lr, rng, cfg.augment, log)
    report = {"held_out": confusion(clf, held), "train": confusion(clf, train)}
    sources = {}  # where hard examples are searched: name -> frames
    if cfg.hard_examples:
        sources["fresh"] = collect(cfg.task, views, cfg.positives // 2, cfg.negatives // 2, rng, backbone,
                                   cfg.image_size, hold_steps=cfg.hold_steps, noise=2 * cfg.noise,
                                   max_episodes=cfg.hard_episodes, wander=cfg.wander, log=log,
                                   near_misses=near)
    for i, run_dir in enumerate(hard_runs):  # one source per run: "policy", "policy2", ...
        sources["policy" + (str(i + 1) if i else "")] = policy_frames(run_dir, views, cfg.hard_policy_episodes,
                                                                      rng, backbone, task=cfg.task, log=log)
    if sources:
        before = {name: confusion(clf, frames) for name, frames in sources.items()}
        hard = [subset(frames, np.flatnonzero(predict(clf, frames) != frames["label"]))
                for frames in sources.values()]
        n_hard = sum(len(h["label"]) for h in hard)
        for name, c in before.items():
            log(f"classifier[{cfg.task}]: {c['fp'] + c['fn']} hard examples in {name} rollouts "
                f"({c['fp']} false positives, {c['fn']} false negatives)")
        if n_hard:
            log(f"classifier[{cfg.task}]: retraining with {n_hard} hard examples")
            for h in hard:
                train = merge(train, h)
            train_classifier(clf, train, cfg.steps, cfg.batch_size, cfg.lr, rng, cfg.augment, log)
        else:
            log(f"classifier[{cfg.task}]: no hard examples; the classifier stays as it is")
        report.update(hard_examples=n_hard, held_out=confusion(clf, held))
        for name, frames in sources.items():
            report[f"{name}_before"], report[f"{name}_after"] = before[name], confusion(clf, frames)
    h = report["held_out"]
    log(f"classifier[{cfg.task}]: held-out accuracy {h['accuracy']:.3f}, false positives {h['fp']} "
        f"({h['fp_rate']:.3f} of negatives), false negatives {h['fn']} ({h['fn_rate']:.3f} of positives), "
        f"threshold {clf.threshold}")
    clf.meta = {"task": cfg.task, "report": report, "config": dataclasses.asdict(cfg),
                "command": "python -m minihil.classifier " + " ".join(argv if argv is not None else sys.argv[1:]),
                "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "seconds": round(time.time() - t0, 1)}
    out = cfg.out or default_path(cfg.task)
    save_classifier(out, clf)
    log(f"classifier[{cfg.task}]: wrote {out} in {time.time() - t0:.0f} s")
    return clf, report


def train_default(task, log=print, **overrides):
    """Train and save the task's classifier with the default settings (plus ``overrides``, fields
    of ClassifierConfig): what ``reward.load_or_train`` runs when there is no usable one."""
    cfg = dataclasses.replace(ClassifierConfig(task=task), **overrides)
    if not cfg.out and not os.access(os.path.dirname(default_path(task)), os.W_OK):
        cfg = dataclasses.replace(cfg, out=f"classifier_{task}.npz")  # read-only install: keep it here
    clf, _ = run(cfg, argv=[f"--task={task}"], log=log)
    return clf


def parse_args(argv=None):
    """``ClassifierConfig`` from the command line (``--help`` lists every field and its default)."""
    return cli.parse_dataclass(ClassifierConfig, argv, prog="python -m minihil.classifier",
                               description=__doc__.split("\n\n")[0],
                               choices={"task": list(DEFAULT_VIEWS), "augment": ["codes", "pixels", "none"]})


def main(argv=None) -> int:
    cfg = parse_args(argv)
    return cli.run_command("minihil.classifier", lambda: run(cfg, argv))


if __name__ == "__main__":
    sys.exit(main())
