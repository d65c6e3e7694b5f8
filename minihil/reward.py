"""The learned reward (HIL-SERL Sections 3.3, 3.5): a binary success classifier on the frozen
pretrained backbone, used as the sparse reward of RL.

In the paper a person teleoperates the robot and clicks a button while the task is done; those
frames are positives, all others negatives (about 200 and 1000). A binary classifier on the
frozen pretrained backbone then *is* the reward: 1 when it says success (which ends the episode),
else 0.

The model (appendix "Reward Classifier Training Details"): the frozen backbone, per view a learned
spatial embedding and a 256-d bottleneck (the same trunk as the policy's encoder, without
proprio), then a two-layer MLP (256, LayerNorm, ReLU, 1). ``RewardClassifier.reward`` thresholds
the success probability at ``threshold`` (default 0.75, inside the 0.7-0.85 of the official
code): false positives are the failure to fear, since a reward for a non-success teaches the
policy to stop there, so the threshold sits above one half.

This module is what RL needs at run time (layer 1): the model, ``save_classifier`` /
``load_classifier`` (``minihil/weights/classifier_<task>.npz`` by default, ``default_path``),
``ClassifierRewardEnv`` (the classifier as the env's reward) and ``make_pixel_env`` (the paper's
pixel setup for ``python -m minihil.train``). Collecting the frames and training the classifier
is the command ``python -m minihil.classifier`` (layer 3), which re-exports these names.
"""
import hashlib
import json
import os

import numpy as np

from minihil import nn, vision
from minihil.spaces import Box

# The cameras each task's classifier sees, as in the paper (flip "wrist"; RAM insertion "wrist_1,
# wrist_2"). Measured here, on rollouts of an insert policy that parks the peg part-way down the
# slot: a wrist-only classifier called 541 of 823 frames a success, a wrist + wrist2 one 60 of
# 1,002 (other rollouts of the same policy): the second view resolves the depth.
DEFAULT_VIEWS = {"flip": ("wrist",), "insert": ("wrist", "wrist2"), "pick_insert": ("slot", "wrist"),
                 "handover": ("side", "left_wrist", "right_wrist")}
# pick_insert: the paper's "USB Grasp-Insertion" table names side_1 only. Two pixel runs here
# learnt to fool side-only classifiers: the first held the part in front of the slot (where the
# side view shows a seated part), the second, on a classifier remade with those frames, let go
# of the part tilted on the slot's mouth (12 of 12 of its rollouts ended on a false positive,
# 2026-12-16 16:00 UTC). The file shipped since sees the wrist too (the policy sees it) and was
# trained with both runs' frames as hard negatives (README, issue 9); a third run fooled that one
# as well (the part let go beside the mouth), and its frames were added (20:19 UTC); a fourth run
# fooled that one too (the part let go on the block's top, beside the hole). Since 2026-12-17 the
# classifier sees ``slot``, a close side view of the slot's mouth that only it sees (a seated part
# stands 25 mm above the block, one let go on it 40 mm), and is trained on near misses too (the
# part let go near the slot; classifier.near_miss_episode): trained with the first two runs'
# frames only, it called 34 of 600 frames of the third run's policy and 0 of 600 of the fourth's
# a success, where the side + wrist file trained on the same runs was fooled in 12 of 12 episodes.
# handover: the paper's table names "side" only, but at 64x64 the side view cannot tell the left
# gripper closed on the bar in the basket (not yet a success) from open (success): the finger gap
# is about a pixel. A side-only classifier made at 08:21 UTC on 2026-12-16 fired on the expert's
# "placed, still gripped" frames in 6 of 6 episodes, ending them before the release, so no demo
# could be collected. The left wrist camera, which the policy sees too, shows the fingers open.
# The right wrist was added after a pixel run's episodes were rewarded with the bar in the left
# basket and the right gripper shut on air (not a success: both must be open; README, issue 15).
POLICY_CAMERAS = ("wrist", "side")  # what the policy sees with pixels (the env's default cameras)
TASK_POLICY_CAMERAS = {"handover": ("left_wrist", "right_wrist", "side")}   # two wrists (wrist_1, wrist_2)
DEFAULT_THRESHOLD = 0.75
CLASSIFIER_FORMAT = "minihil-reward-classifier"


def default_path(task):
    """Where the shipped (or regenerated) classifier of a task lives."""
    return os.path.join(os.path.dirname(vision.DEFAULT_WEIGHTS), f"classifier_{task}.npz")


# ============================================ model =============================================

class RewardClassifier(nn.Module):
    """Frozen backbone -> per-view spatial embedding + bottleneck -> MLP (hidden, LN, ReLU, 1).

    ``logits(obs, rng=None) -> Tensor (B,)``; ``predict_proba(obs) -> (B,)`` or a float for one
    unbatched observation; ``reward(obs) -> 0.0/1.0`` likewise (probability >= threshold).
    ``obs`` holds the views as raw uint8 images (B, S, S, 3) or backbone codes (B, C, S/4, S/4)
    (other keys are ignored), so it works on the env's observations with or without
    ``vision.CachedFeaturesEnv``.
    """

    def __init__(self, views, rng, backbone=None, hidden=256, threshold=DEFAULT_THRESHOLD, bottleneck_dim=256):
        backbone = backbone if backbone is not None else vision.load_backbone()
        self.views, self.threshold, self.hidden = tuple(views), float(threshold), int(hidden)
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"RewardClassifier: threshold must be in (0, 1), got {threshold}")
        space = {v: Box(backbone.code_shape, np.uint8, 0, 255) for v in self.views}
        self.encoder = vision.PixelEncoder(space, rng, backbone=backbone, proprio=(), bottleneck_dim=bottleneck_dim)
        self.head = nn.MLP([self.encoder.feature_dim, self.hidden, 1], rng, layer_norm=True, activation="relu")
        self.meta = {}

    @property
    def backbone(self):
        return self.encoder.backbone

    def logits(self, obs, rng=None):
        """obs: dict of (B, ...) view arrays -> success logits, Tensor (B,). rng: crop generator."""
        return self.head(self.encoder.encode(obs, rng)).reshape(-1)

    def _batched(self, obs):
        first = np.asarray(obs[self.views[0]])
        single = first.ndim == 3
        return ({v: np.asarray(obs[v])[None] for v in self.views} if single else obs), single

    def predict_proba(self, obs):
        """Probability of success: (B,) float32 for a batch, a float for one observation."""
        batch, single = self._batched(obs)
        with nn.no_grad():
            z = self.logits(batch).data
        p = 0.5 * (1.0 + np.tanh(0.5 * z))  # sigmoid(z), without overflow for large |z|
        return float(p[0]) if single else p.astype(np.float32)

    def reward(self, obs):
        """The learned sparse reward: 1.0 where predict_proba >= threshold, else 0.0."""
        # BEGIN ASSIGNMENT reward-threshold
        p = self.predict_proba(obs)
        return float(p >= self.threshold) if np.isscalar(p) else (p >= self.threshold).astype(np.float32)
        # END ASSIGNMENT reward-threshold


def fingerprint(clf):
    """A short hash of a classifier's weights, threshold and views: a training run records the
    reward it was trained with (config.json), so that a resume on another reward fails clearly."""
    h = hashlib.sha256(json.dumps([list(clf.views), clf.threshold]).encode())
    return vision.hash_arrays(clf.state_dict(), h).hexdigest()[:16]


def save_classifier(path, clf):
    """Weights + JSON metadata (views, threshold, the backbone's fingerprint, metrics) in one .npz."""
    meta = dict(clf.meta, format=CLASSIFIER_FORMAT, views=list(clf.views), threshold=clf.threshold,
                hidden=clf.hidden, bottleneck_dim=clf.encoder.bottlenecks[0].W.shape[1],
                backbone_fingerprint=clf.backbone.fingerprint())
    nn.write_npz(path, dict(meta=np.array(json.dumps(meta)), **clf.state_dict()))


MAX_WIDTH = 4096  # hidden and bottleneck widths a classifier file may ask for (256 by default)


def _check_meta(path, meta, hint):
    """ValueError naming the file unless its metadata has every key the model needs, well typed
    (checked before any layer is allocated from it)."""
    missing = [k for k in ("views", "hidden", "threshold", "bottleneck_dim") if k not in meta]
    if missing:
        raise ValueError(f"reward classifier {path}: its metadata lacks the keys {missing}; {hint}")
    problems = []
    views = meta.get("views")
    if not (isinstance(views, list) and views and all(isinstance(v, str) and v for v in views)
            and len(set(views)) == len(views)):
        problems.append(f"'views' must be a non-empty list of distinct camera names, got {views!r}")
    for key in ("hidden", "bottleneck_dim"):
        n = meta.get(key)
        if not (isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= MAX_WIDTH):
            problems.append(f"{key!r} must be an integer in 1..{MAX_WIDTH}, got {n!r}")
    t = meta.get("threshold")
    if not (isinstance(t, (int, float)) and not isinstance(t, bool) and 0.0 < t < 1.0):
        problems.append(f"'threshold' must be a number in (0, 1), got {t!r}")
    if problems:
        raise ValueError(f"reward classifier {path}: bad metadata: {'; '.join(problems)}; {hint}")


def load_classifier(task_or_path, backbone=None):
    """A RewardClassifier from a task name (its default path) or a file path.

    Raises ValueError naming the file when it is missing, empty, truncated, unreadable, holds
    non-finite weights, is of another format, made on another backbone, its metadata lacks a key
    or its arrays do not fit; TypeError when ``task_or_path`` is neither a str nor a path."""
    if not isinstance(task_or_path, (str, os.PathLike)):
        raise TypeError(f"load_classifier: expected a task name {sorted(DEFAULT_VIEWS)} or a path, "
                        f"got {type(task_or_path).__name__}")
    path = default_path(task_or_path) if task_or_path in DEFAULT_VIEWS else os.fspath(task_or_path)
    hint = "train one with `python -m minihil.classifier --task <task>`"
    arrays, meta = vision.read_npz_with_meta(path, "reward classifier", hint, expected_format=CLASSIFIER_FORMAT)
    backbone = backbone if backbone is not None else vision.load_backbone()
    if meta.get("backbone_fingerprint") != backbone.fingerprint():
        raise ValueError(f"reward classifier {path} was trained on another backbone (fingerprint "
                         f"{meta.get('backbone_fingerprint')}, current {backbone.fingerprint()}); {hint}")
    _check_meta(path, meta, hint)
    clf = RewardClassifier(meta["views"], np.random.default_rng(0), backbone=backbone, hidden=meta["hidden"],
                           threshold=meta["threshold"], bottleneck_dim=meta["bottleneck_dim"])
    try:
        clf.load_state_dict(arrays)
    except ValueError as e:
        raise ValueError(f"reward classifier {path} does not fit its architecture: {e}") from None
    clf.meta = meta
    return clf


# ================================ the classifier as the reward ==================================

class ClassifierRewardEnv:
    """Wraps an env so that its reward is the classifier's, as in HIL-SERL training.

    ``step`` returns reward = ``clf.reward(next_obs)`` (0.0 or 1.0); a classifier reward of 1 ends
    the episode (terminated), as does the env's own failure termination (flip: the object fell,
    ``info["dropped"]``); the env's ground-truth success no longer ends it. ``truncated`` comes
    at ``max_steps``. ``info["success"]`` stays the simulator's ground truth (for metrics and
    evaluation only), ``info["env_reward"]`` the env's reward, ``info["classifier_p"]`` the
    probability. Evaluate success rates on an env without this wrapper.

    ``hide``: observation entries only the classifier reads (insert's second wrist camera): they
    are removed from the observations and the observation space, so the policy (and its buffers)
    never see them, as in the paper, where the reward's cameras and the policy's may differ.
    """

    def __init__(self, env, clf, hide=()):
        self.env, self.clf = env, clf
        self.hide = tuple(hide)
        if self.hide:  # otherwise the env's own space is forwarded (by __getattr__)
            unknown = [k for k in self.hide if k not in env.observation_space]
            if unknown:
                raise ValueError(f"ClassifierRewardEnv: hide={unknown} are not in the observation space "
                                 f"{sorted(env.observation_space)}")
            self.observation_space = {k: b for k, b in env.observation_space.items() if k not in self.hide}
        self._t = None

    def _visible(self, obs):
        return {k: v for k, v in obs.items() if k not in self.hide} if self.hide else obs

    def reset(self, *args, **kwargs):
        self._t = 0
        obs, info = self.env.reset(*args, **kwargs)
        return self._visible(obs), info

    def step(self, action):
        if self._t is None:
            raise RuntimeError("call reset() before step()")
        obs, env_reward, _, _, info = self.env.step(action)
        self._t += 1
        p = self.clf.predict_proba(obs)
        reward = float(p >= self.clf.threshold)
        terminated = reward == 1.0 or bool(info.get("dropped", False))
        truncated = self._t >= self.env.max_steps and not terminated
        info = dict(info, env_reward=env_reward, classifier_p=p)
        return self._visible(obs), reward, terminated, truncated, info

    def __getattr__(self, name):  # everything else (spaces, render, expert_state, dt, ...) as the env's
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


def make_pixel_env(task, reward="classifier", log=print, codes=True, cameras=None, **env_options):
    """The paper's pixel setup for one task: the policy's ``cameras`` (wrist and side) at the
    backbone's image size, images cached as backbone codes (``vision.CachedFeaturesEnv``;
    codes=False keeps the raw images, for the pixel crop) and, with reward="classifier", the
    task's reward classifier as the reward (``load_or_train``: trains one first if none exists);
    cameras only the classifier sees are rendered too and hidden from the observations.
    reward="env" keeps the simulator's reward (use it for evaluation).
    env_options go to ``minihil.env.make`` (max_steps, seed, ...). cameras None: the task's
    (``TASK_POLICY_CAMERAS``, else ``POLICY_CAMERAS``)."""
    from minihil import env as envs
    if cameras is None:
        cameras = TASK_POLICY_CAMERAS.get(task, POLICY_CAMERAS)
    if reward not in ("classifier", "env"):
        raise ValueError(f"reward must be 'classifier' or 'env', got {reward!r}")
    backbone = vision.load_backbone()
    clf = load_or_train(task, log=log) if reward == "classifier" else None
    extra = tuple(v for v in (clf.views if clf else ()) if v not in cameras)
    env = envs.make(task, obs="pixels", image_size=backbone.image_size, cameras=tuple(cameras) + extra,
                    **env_options)
    if codes:
        env = vision.CachedFeaturesEnv(env, backbone)
    if clf is not None:
        env = ClassifierRewardEnv(env, clf, hide=extra)
    return env


def load_or_train(task, log=print, **overrides):
    """The task's classifier; when none exists (or it no longer fits the backbone), train one with
    the default settings first, saying so (what ``python -m minihil.train`` calls).
    overrides: ClassifierConfig fields for that training run."""
    try:
        return load_classifier(task)
    except ValueError as e:
        log(f"no usable reward classifier for {task} ({e}); training one now")
    # Training is the command's job (layer 3, minihil.classifier), imported only here, when there is
    # no usable classifier: this module must not import the command when it loads (imports run one
    # way, and minihil.classifier imports this module).
    from minihil import classifier
    return classifier.train_default(task, log=log, **overrides)
