"""``python -m minihil.classifier --task {flip,insert}``: the learned reward (HIL-SERL Sections 3.3, 3.5).

Collects labelled frames and trains the task's reward classifier (the model, its file format and
its use as the reward are in ``minihil/reward.py``; their names are re-exported here).

In the paper a person teleoperates the robot and clicks a button while the task is done; those
frames are positives, all others negatives (about 200 and 1000). Here the scripted expert plays
the person and the simulator's success flag stands in for the button; the ground truth is
otherwise used only to measure the classifier. Training (appendix "Reward Classifier Training
Details"): binary cross-entropy and Adam 3e-4 on balanced batches with random crop.

``--hard-examples`` runs fresh rollouts after training, adds the frames the classifier got wrong
to the training set and retrains (the paper's extra false-positive / false-negative data).

The result is written to ``minihil/weights/classifier_<task>.npz`` by default, where
``reward.load_classifier(task)`` (used by ``python -m minihil.train``) finds it.
"""
import dataclasses
import datetime
import os
import sys
import time

import numpy as np

from minihil import cli, nn, vision

# The learned reward itself (model, files, env wrapper) lives in minihil.reward (layer 1); its names
# are re-exported here so that ``classifier.load_classifier`` etc. keep working.
from minihil.reward import (CLASSIFIER_FORMAT, DEFAULT_THRESHOLD, DEFAULT_VIEWS,  # noqa: F401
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


def confusion(clf, data, idx=None):
    """Counts and rates of the classifier's decisions on frames idx (default all), judged by the
    simulator's labels: dict tp, fp, tn, fn, accuracy, fp_rate (of negatives), fn_rate (of positives)."""
    idx = np.arange(len(data["label"])) if idx is None else idx
    pred = np.concatenate([clf.reward({v: data[f"codes/{v}"][idx[i:i + 256]] for v in clf.views})
                           for i in range(0, len(idx), 256)]) if len(idx) else np.zeros(0)
    y = data["label"][idx] > 0.5
    p = pred > 0.5
    tp, fp = int(np.sum(p & y)), int(np.sum(p & ~y))
    tn, fn = int(np.sum(~p & ~y)), int(np.sum(~p & y))
    n = max(len(idx), 1)
    return {"tp": tp, "fp": fp, "tn": tn, "fn": fn, "accuracy": (tp + tn) / n,
            "fp_rate": fp / max(fp + tn, 1), "fn_rate": fn / max(fn + tp, 1), "frames": int(len(idx))}


# ========================================= data =================================================

def collect(task, views, positives, negatives, rng, backbone, image_size=64, hold_steps=2,
            noise=0.0, max_episodes=200, log=None):
    """Frames from scripted-expert episodes, labelled by the simulator's success flag.

    Half of the episodes add Gaussian noise of std ``noise`` to the expert's actions (failures and
    near-misses: the negatives that matter). After a success the arm holds nearly still for up to
    hold_steps steps, as the person in the paper keeps the button down while the task stays done. Stops when at least
    ``positives`` and ``negatives`` frames are in, then keeps a random subset of that many.
    Returns dict: label (N,), episode (N,) int, images/<view> (N, S, S, 3), codes/<view> (N, C, h, w).
    """
    from minihil import env as envs
    from minihil import human

    env = envs.make(task, obs="pixels", image_size=image_size, cameras=tuple(views))
    expert = human.make_expert(task, rng=np.random.default_rng(rng.integers(2 ** 31)))
    frames = {v: [] for v in views}
    labels, episodes = [], []
    ep = 0
    while (sum(labels) < positives or len(labels) - sum(labels) < negatives) and ep < max_episodes:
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
            for v in views:
                frames[v].append(obs[v])
            labels.append(bool(info["success"]))
            episodes.append(ep)
            if truncated or held >= hold_steps or (terminated and not info["success"]):
                break
        ep += 1
    env.close()
    labels, episodes = np.asarray(labels), np.asarray(episodes)
    keep = np.concatenate([rng.permutation(np.flatnonzero(labels))[:positives],
                           rng.permutation(np.flatnonzero(~labels))[:negatives]])
    keep.sort()
    data = {"label": labels[keep].astype(np.float32), "episode": episodes[keep]}
    for v in views:
        images = np.stack(frames[v])[keep]
        data[f"images/{v}"] = images
        data[f"codes/{v}"] = backbone.codes(images)
    if log:
        log(f"  {ep} episodes -> {int(labels.sum())} positive and {int((~labels).sum())} negative frames; "
            f"kept {int(data['label'].sum())} and {int((1 - data['label']).sum())}")
    return data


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
    """task: flip or insert"""
    views: str = ""
    """comma-separated cameras the classifier sees (default: the task's, flip: wrist, insert: wrist)"""
    positives: int = 200
    """success frames to collect (the paper: about 200)"""
    negatives: int = 1000
    """other frames to collect (the paper: about 1000)"""
    holdout: float = 0.2
    """fraction of the episodes held out for evaluation (whole episodes, so no near-duplicate leaks)"""
    steps: int = 1000
    """Adam steps"""
    batch_size: int = 64
    """frames per step, half positives and half negatives"""
    lr: float = 3e-4
    """Adam learning rate (the paper: 3e-4)"""
    hidden: int = 256
    """hidden units of the MLP head"""
    threshold: float = DEFAULT_THRESHOLD
    """success threshold on the predicted probability (0.7-0.85 in the official code)"""
    augment: str = "codes"
    """random crop on 'codes' (cached feature map, 1 cell = 4 px), 'pixels' (the paper's, slower) or 'none'"""
    hard_examples: bool = False
    """after training, roll out fresh episodes, add the frames it got wrong, retrain"""
    hard_episodes: int = 20
    """at most this many fresh episodes (expert with twice the noise) are searched for hard examples"""
    noise: float = 0.15
    """action noise of the expert in half of the data episodes (more failures and near-misses)"""
    hold_steps: int = 2
    """steps kept after each success (few per episode: positives from many episodes, many places)"""
    image_size: int = 64
    """camera image side in pixels"""
    seed: int = 0
    """seed of every random choice"""
    out: str = ""
    """output file (default: minihil/weights/classifier_<task>.npz, where train finds it)"""


def run(cfg, argv=None, log=print):
    """Collect, train, evaluate (and optionally add hard examples); save. Returns (clf, report)."""
    t0 = time.time()
    if cfg.task not in DEFAULT_VIEWS:
        raise ValueError(f"unknown task {cfg.task!r}; known tasks: {', '.join(DEFAULT_VIEWS)}")
    views = tuple(v for v in cfg.views.split(",") if v) or DEFAULT_VIEWS[cfg.task]
    rng = np.random.default_rng(cfg.seed)
    backbone = vision.load_backbone()
    log(f"classifier[{cfg.task}]: collecting ~{cfg.positives} positive and ~{cfg.negatives} negative frames "
        f"(views: {', '.join(views)}) with the scripted expert")
    data = collect(cfg.task, views, cfg.positives, cfg.negatives, rng, backbone, cfg.image_size,
                   hold_steps=cfg.hold_steps, noise=cfg.noise, log=log)
    train, held = holdout_split(data, cfg.holdout, rng)
    clf = RewardClassifier(views, rng, backbone=backbone, hidden=cfg.hidden, threshold=cfg.threshold)
    log(f"classifier[{cfg.task}]: training on {len(train['label'])} frames ({int(train['label'].sum())} positive), "
        f"holding out {len(held['label'])} ({int(held['label'].sum())} positive)")
    train_classifier(clf, train, cfg.steps, cfg.batch_size, cfg.lr, rng, cfg.augment, log)
    report = {"held_out": confusion(clf, held), "train": confusion(clf, train)}
    if cfg.hard_examples:
        fresh = collect(cfg.task, views, cfg.positives // 2, cfg.negatives // 2, rng, backbone, cfg.image_size,
                        hold_steps=cfg.hold_steps, noise=2 * cfg.noise, max_episodes=cfg.hard_episodes, log=log)
        before = confusion(clf, fresh)
        pred = np.concatenate([clf.reward({v: fresh[f"codes/{v}"][i:i + 256] for v in views})
                               for i in range(0, len(fresh["label"]), 256)])
        wrong = np.flatnonzero(pred != fresh["label"])
        log(f"classifier[{cfg.task}]: {len(wrong)} hard examples in fresh rollouts "
            f"({before['fp']} false positives, {before['fn']} false negatives); retraining")
        train = merge(train, subset(fresh, wrong))
        train_classifier(clf, train, cfg.steps, cfg.batch_size, cfg.lr, rng, cfg.augment, log)
        report.update(fresh_before=before, fresh_after=confusion(clf, fresh), hard_examples=int(len(wrong)),
                      held_out=confusion(clf, held))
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


def main(argv=None):
    run(parse_args(argv), argv)


if __name__ == "__main__":
    main()
