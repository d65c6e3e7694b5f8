"""Vision costs and the augmentation choice, measured (run by hand; prints figures).

    python benchmarks/bench_vision.py                     # costs and memory (~1 min)
    python benchmarks/bench_vision.py --augmentation      # + classifier trained with each crop (~10 min)
    python benchmarks/bench_vision.py --classifiers       # + shipped classifiers on fresh rollouts (~2 min)
    python benchmarks/bench_vision.py --reward-env        # + insert's and pick_insert's training envs, classifier views the policy does not see

1. Backbone cost per image (batch 1, 2 = one env step with two cameras, 256).
2. Encoder cost per learner update (batch 256, two cameras, obs with gradient + next obs without):
   from cached codes with the feature-cell crop, and the faithful way (pixel crop, then the
   backbone on every image of the batch).
3. Memory per stored transition: raw images against codes, and ReplayBuffer's own figure.
4. (--augmentation) The cheap crop against the paper's: reward classifiers trained on the same
   frames with augment = codes / pixels / none (1000 Adam steps each), held-out accuracy, FP/FN
   and wall time, also on fresh episodes with more action noise.
5. (--classifiers) The shipped reward classifiers judged against the simulator on fresh episodes
   (seeds never used to train them; the expert with action noise 0.3 in every other episode).
6. (--reward-env) What a camera only the classifier sees costs: steps per second of the training
   env with the shipped classifier and without that camera (insert: wrist + wrist2 against wrist;
   pick_insert: slot + wrist against side + wrist).

The crops compared in RL are ``python -m minihil.train --task flip --steps 6000 --augment
{codes,pixels,none}`` (README, Figures).
"""
import argparse
import time

import numpy as np

from minihil import nn, vision
from minihil.spaces import Box


def timeit(fn, repeat):
    fn()
    t = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t) / repeat * 1e3  # ms


def costs(bb, rng):
    S = bb.image_size
    images = rng.integers(0, 256, (256, S, S, 3), dtype=np.uint8)
    print("1. backbone (frozen, no graph)")
    for B, rep in ((1, 50), (2, 50), (256, 3)):
        ms = timeit(lambda: bb.features(images[:B]), rep)
        print(f"   batch {B:3d}: {ms:8.2f} ms  ({ms / B:.3f} ms per image)")
    ms = timeit(lambda: bb.codes(images[:2]), 50)
    print(f"   CachedFeaturesEnv per env step (2 cameras -> codes): {ms:.2f} ms")

    space = {c: Box(bb.code_shape, np.uint8, 0, 255) for c in ("side", "wrist")}
    space["tcp_pose"] = Box((7,), np.float32, -np.inf, np.inf)
    space["tcp_vel"] = Box((6,), np.float32, -np.inf, np.inf)
    enc = vision.PixelEncoder(space, rng, backbone=bb)
    codes = {c: bb.codes(images) for c in ("side", "wrist")}
    prop = {"tcp_pose": rng.standard_normal((256, 7)).astype(np.float32),
            "tcp_vel": rng.standard_normal((256, 6)).astype(np.float32)}
    obs_codes, obs_images = {**codes, **prop}, {"side": images, "wrist": images[::-1].copy(), **prop}

    def update(obs, next_obs):
        y = enc(obs, rng)  # (256, 576), cropped, with graph
        with nn.no_grad():
            enc(next_obs, rng)  # target side: cropped independently, no graph
        (y * y).sum().backward()

    print(f"2. encoder per learner update (batch 256, 2 cameras, obs + next obs), feature_dim {enc.feature_dim}")
    print(f"   crop of one camera's codes (256, {bb.code_shape}): "
          f"{timeit(lambda: vision.random_crop_codes(codes['side'], 1, rng), 10):.2f} ms; "
          f"pixel crop of 256 images: {timeit(lambda: vision.random_crop(images, 4, rng), 10):.2f} ms")
    ms_codes = timeit(lambda: update(obs_codes, obs_codes), 10)
    print(f"   from cached codes, feature-cell crop:  {ms_codes:8.1f} ms")
    ms_pix = timeit(lambda: update(obs_images, obs_images), 2)
    print(f"   faithful (pixel crop + backbone):       {ms_pix:8.1f} ms  ({ms_pix / ms_codes:.0f}x)")
    return enc


def memory(bb):
    from minihil.buffers import ReplayBuffer
    S = bb.image_size
    raw = 2 * S * S * 3
    code = 2 * int(np.prod(bb.code_shape))
    print("3. memory per stored transition (two cameras)")
    print(f"   raw uint8 images: {raw} B; cached codes: {code} B ({code / raw:.2f} of raw)")
    for name, shape in (("images", (S, S, 3)), ("codes", bb.code_shape)):
        space = {c: Box(shape, np.uint8, 0, 255) for c in ("side", "wrist")}
        space["tcp_pose"] = Box((7,), np.float32, -np.inf, np.inf)
        space["tcp_vel"] = Box((6,), np.float32, -np.inf, np.inf)
        space["q"] = Box((7,), np.float32, -np.inf, np.inf)
        space["dq"] = Box((7,), np.float32, -np.inf, np.inf)
        buf = ReplayBuffer(10_000, space, action_dim=3)
        print(f"   ReplayBuffer with {name:6s} (flip obs): {buf.nbytes_per_transition:8.0f} B per transition "
              f"(frames shared between obs and next obs)")


def augmentation(task, seed):
    from minihil import classifier
    print(f"4. augmentation: reward classifiers for {task} on the same frames (seed {seed})")
    rng = np.random.default_rng(seed)
    bb = vision.load_backbone()
    views = classifier.DEFAULT_VIEWS[task]
    data = classifier.collect(task, views, 200, 1000, rng, bb, noise=0.15, log=print)
    train, held = classifier.holdout_split(data, 0.2, rng)
    fresh = classifier.collect(task, views, 100, 500, np.random.default_rng(seed + 100), bb, noise=0.3, log=print)
    for augment in ("codes", "pixels", "none"):
        r = np.random.default_rng(seed + 1)
        clf = classifier.RewardClassifier(views, r, backbone=bb)
        t = time.perf_counter()
        classifier.train_classifier(clf, train, 1000, 64, 3e-4, r, augment)
        dt = time.perf_counter() - t
        for name, d in (("held-out", held), ("fresh", fresh)):
            c = classifier.confusion(clf, d)
            print(f"   augment={augment:6s} {name:8s}: accuracy {c['accuracy']:.3f}  FP {c['fp']} ({c['fp_rate']:.3f})  "
                  f"FN {c['fn']} ({c['fn_rate']:.3f})  of {c['frames']} frames; training {dt:.0f} s")


def shipped_classifiers(episodes, seed, tasks=("flip", "insert", "pick_insert", "handover")):
    from minihil import human, reward
    from minihil import env as envs
    print(f"5. shipped classifiers on {episodes} fresh episodes per task (seed {seed})")
    for task in tasks:
        clf = reward.load_classifier(task)
        env = envs.make(task, obs="pixels", image_size=clf.backbone.image_size, cameras=clf.views)
        expert = human.make_expert(task, rng=np.random.default_rng(seed))
        rng = np.random.default_rng(seed + 1)
        y, p, fp_episodes = [], [], 0
        for ep in range(episodes):
            obs, info = env.reset(seed=10_000 + seed * 1000 + ep)
            expert.reset()
            noise, held, ended = (0.3 if ep % 2 else 0.0), 0, False
            for _ in range(env.max_steps):
                if info["success"]:
                    action, held = 0.02 * rng.standard_normal(env.action_space.shape), held + 1
                else:
                    action = expert.act(env, obs) + noise * rng.standard_normal(env.action_space.shape)
                obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1))
                y.append(info["success"])
                p.append(clf.reward(obs) > 0.5)
                if p[-1] and not y[-1] and not ended and not held:
                    fp_episodes += 1   # in training this false "success" would have ended the episode
                ended |= p[-1] or y[-1]
                if truncated or held >= 5 or (terminated and not info["success"]):
                    break
        y, p = np.array(y), np.array(p)
        fp, fn = int(np.sum(p & ~y)), int(np.sum(~p & y))
        print(f"   {task:6s} (views {','.join(clf.views)}, threshold {clf.threshold}): {len(y)} frames, "
              f"{int(y.sum())} successes; accuracy {np.mean(p == y):.3f}, FP {fp} ({fp / max((~y).sum(), 1):.3f} of "
              f"negatives), FN {fn} ({fn / max(y.sum(), 1):.3f} of positives); episodes ended by a false "
              f"positive {fp_episodes} of {episodes}")


def reward_env_cost(steps=300):
    """Steps per second of a training env whose classifier sees a camera the policy does not:
    insert's shipped classifier (wrist + wrist2) against a wrist-only one, pick_insert's (slot +
    wrist) against a side + wrist one (the policy's cameras: nothing rendered for the reward
    alone). The other classifiers are untrained: the cost does not depend on the weights."""
    from minihil import env as envs
    from minihil import reward

    def rate(env):
        env.reset(seed=0)
        a = np.zeros(env.action_space.shape, np.float32)
        t = time.perf_counter()
        for i in range(steps):
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset(seed=i)
        return steps / (time.perf_counter() - t)

    bb = vision.load_backbone()
    for task, other in (("insert", ("wrist",)), ("pick_insert", ("side", "wrist"))):
        shipped = reward.make_pixel_env(task)
        views = " + ".join(shipped.clf.views)
        alt = reward.RewardClassifier(other, np.random.default_rng(0), backbone=bb)
        plain = reward.ClassifierRewardEnv(vision.CachedFeaturesEnv(
            envs.make(task, obs="pixels", image_size=bb.image_size), bb), alt)
        print(f"6. {task} training env ({steps} zero-action steps): classifier on {views} "
              f"{rate(shipped):.0f} steps/s, on {' + '.join(other)} {rate(plain):.0f} steps/s")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--augmentation", action="store_true", help="also compare the crops on the classifier")
    p.add_argument("--classifiers", action="store_true", help="also test the shipped classifiers on fresh episodes")
    p.add_argument("--episodes", type=int, default=30, help="fresh episodes per task for --classifiers")
    p.add_argument("--classifier-tasks", default="flip,insert,pick_insert,handover",
                   help="comma-separated tasks whose shipped classifier --classifiers tests")
    p.add_argument("--reward-env", action="store_true", help="also time insert's and pick_insert's training envs with and without a classifier-only camera")
    p.add_argument("--task", default="flip")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    tasks = tuple(t for t in args.classifier_tasks.split(",") if t)
    unknown = sorted(set(tasks) - {"flip", "insert", "pick_insert", "handover"})
    if unknown or not tasks:
        p.error(f"--classifier-tasks: expected names among flip, insert, pick_insert, handover; got {args.classifier_tasks!r}")
    bb = vision.load_backbone()
    costs(bb, np.random.default_rng(args.seed))
    memory(bb)
    if args.augmentation:
        augmentation(args.task, args.seed)
    if args.classifiers:
        shipped_classifiers(args.episodes, args.seed, tasks)
    if args.reward_env:
        reward_env_cost()


if __name__ == "__main__":
    main()
