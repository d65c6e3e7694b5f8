"""``python -m minihil.pretrain``: pretrain the frozen vision backbone on frames from minihil's envs.

The paper's backbone is a ResNet-10 pretrained on ImageNet. minihil needs no downloads, so it
pretrains its small Backbone (``minihil/vision.py``) on images rendered from its own two tasks,
with targets that cost nothing because the simulator knows them:

- self-supervised: every 4x4-pixel patch of the input is reconstructed from the feature cell that
  covers it (a per-cell linear decoder), so the features keep local appearance;
- supervised, per task and camera (a small spatial-embedding head): the object's position
  relative to the end effector (flip: the pancake, insert: the slot), flip's flipped-or-not
  cosine, and the success flag.

Frames come from the scripted experts with noise added to their actions, and from random
actions, on both cameras of both tasks; after a success the arm holds still for a few steps so
that success frames are common enough to learn. The result is written to
``minihil/weights/backbone.npz`` (with its provenance inside, and a readable copy in
``backbone.json``); it ships with the package, so training never needs this step.

Example: ``python -m minihil.pretrain --seed 0`` (about 10 minutes on 2 cores).
"""
import dataclasses
import datetime
import json
import os
import sys
import time

import numpy as np

from minihil import cli, nn, vision

TASKS = ("flip", "insert")
CAMERAS = ("wrist", "side")
POSITION_KEY = {"flip": "object_pos", "insert": "slot_bottom_in_tcp"}


@dataclasses.dataclass
class PretrainConfig:
    """Settings of ``python -m minihil.pretrain`` (every field is a command-line flag)."""
    expert_episodes: int = cli.field(16, low=0)
    """expert episodes per task (its actions plus Gaussian noise of a per-episode size)"""
    random_episodes: int = cli.field(4, low=0)
    """episodes of uniformly random actions per task"""
    hold_steps: int = cli.field(8, low=0)
    """steps the arm holds still after a success (success frames for the success head)"""
    steps: int = cli.field(1200, low=0)
    """Adam steps"""
    batch_size: int = cli.field(32, low=1, high=65_536)
    """frames per step (split evenly between the task x camera groups)"""
    lr: float = cli.field(1e-3, low=0, low_open=True, high=1)
    """Adam learning rate"""
    image_size: int = cli.field(64, low=16, high=1024)
    """camera image side in pixels (the encoder's input size)"""
    channels: str = "16,32"
    """backbone channels of its two stages"""
    seed: int = cli.field(0, low=0)
    """seed of every random choice (episodes, noise, initial weights, batches)"""
    out: str = vision.DEFAULT_WEIGHTS
    """where to write the weights (.npz; a .json with the same provenance is written next to it)"""


# ----------------------------------------------------------------------------------------------
# Data: frames and simulator targets

def collect_frames(task, cfg, rng, log=print):
    """Render frames of one task with noisy-expert and random episodes.

    Returns dict: images {camera: (N, S, S, 3) uint8}, position (N, 3) float32 (relative to the
    end effector), cosine (N,) float32 (flip: object normal vs pan normal; insert: 0), success (N,).
    """
    from minihil import env as envs
    from minihil import human

    env = envs.make(task, obs="pixels", image_size=cfg.image_size, cameras=CAMERAS)
    expert = human.make_expert(task, rng=np.random.default_rng(rng.integers(2 ** 31)))
    images, position, cosine, success = {c: [] for c in CAMERAS}, [], [], []

    def record(obs, info):
        s = env.expert_state()
        for c in CAMERAS:
            images[c].append(obs[c])
        position.append(s[POSITION_KEY[task]])
        cosine.append(s.get("object_normal_cos", 0.0))
        success.append(info["success"])

    for ep in range(cfg.expert_episodes + cfg.random_episodes):
        random_actions = ep >= cfg.expert_episodes
        noise = rng.uniform(0.0, 0.4)
        obs, info = env.reset(seed=int(rng.integers(2 ** 31)))
        expert.reset()
        record(obs, info)
        hold = 0
        for _ in range(env.max_steps):
            if random_actions:
                action = env.action_space.sample(rng)
            elif info["success"]:
                action = np.zeros(env.action_space.shape, np.float32)
                hold += 1
            else:
                action = expert.act(env, obs) + noise * rng.standard_normal(env.action_space.shape)
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1))
            record(obs, info)
            if truncated or hold >= cfg.hold_steps or (terminated and not info["success"]):
                break
    env.close()
    out = {"images": {c: np.stack(v) for c, v in images.items()},
           "position": np.asarray(position, np.float32), "cosine": np.asarray(cosine, np.float32),
           "success": np.asarray(success, np.float32)}
    log(f"  {task}: {len(out['success'])} frames, {int(out['success'].sum())} of them successes")
    return out


def patches(images, stride=vision.STRIDE):
    """uint8 images (B, S, S, 3) -> reconstruction targets (B, S/4, S/4, 48): each cell's 4x4x3
    patch, preprocessed like the backbone's input."""
    B, S, _, _ = images.shape
    n = S // stride
    x = vision.preprocess(images).reshape(B, n, stride, n, stride, 3).transpose(0, 1, 3, 2, 4, 5)
    return np.ascontiguousarray(x.reshape(B, n, n, stride * stride * 3))


# ----------------------------------------------------------------------------------------------
# Model: backbone + the pretraining heads (thrown away afterwards)

class PretrainHeads(nn.Module):
    """The heads on top of the backbone during pretraining only.

    recon: per feature cell, Linear C -> 48 (its 4x4x3 patch).
    probes[g]: per (task, camera) group g, SpatialEmbedding (4 features per channel) -> Linear to
    5 outputs: position (3, standardised), cosine (1), success logit (1).
    """

    def __init__(self, code_shape, groups, rng):
        C, h, w = code_shape
        self.recon = nn.Linear(C, vision.STRIDE * vision.STRIDE * 3, rng)
        self.embeddings = [vision.SpatialEmbedding(C, h * w, 4, rng) for _ in groups]
        self.outputs = [nn.Linear(C * 4, 5, rng) for _ in groups]


def pretrain_loss(net, heads, images, targets, groups_of_batch):
    """Loss of one batch. images (B, S, S, 3) uint8; targets dict of (B, ...) arrays;
    groups_of_batch: list of (group index, slice of the batch). Returns (loss Tensor, parts dict)."""
    f = net(nn.Tensor(vision.preprocess(images)))  # (B, h, w, C)
    B, h, w, C = f.shape
    recon = heads.recon(f.reshape(B * h * w, C))  # (B*h*w, 48)
    loss_recon = nn.square(recon - patches(images).reshape(B * h * w, -1)).mean()
    cbp = f.reshape(B, h * w, C).transpose(2, 0, 1)  # (C, B, P)
    loss_pose, loss_success = 0.0, 0.0
    for g, sl in groups_of_batch:
        out = heads.outputs[g](heads.embeddings[g](cbp[:, sl]))  # (b, 5)
        y = np.concatenate([targets["position"][sl], targets["cosine"][sl, None]], axis=1)  # (b, 4)
        loss_pose = loss_pose + nn.square(out[:, :4] - y).mean() * (1.0 / len(groups_of_batch))
        loss_success = loss_success + nn.bce_with_logits(out[:, 4], targets["success"][sl]) * (1.0 / len(groups_of_batch))
    loss = loss_recon * 10.0 + loss_pose + loss_success * 0.5
    return loss, {"recon": float(loss_recon.data), "pose": float(loss_pose.data), "success": float(loss_success.data)}


# ----------------------------------------------------------------------------------------------

def parse_channels(text: str) -> tuple:
    """``--channels "16,32"`` -> (16, 32): two positive whole numbers, or a ValueError naming the flag."""
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() and 1 <= int(p) <= 4096 for p in parts):
        raise ValueError(f"--channels must be two whole numbers in 1..4096 separated by a comma "
                         f"(the backbone's two stages, e.g. 16,32), got {text!r}")
    return tuple(int(p) for p in parts)


def run(cfg, argv=None, log=print):
    t0 = time.time()
    rng = np.random.default_rng(cfg.seed)
    channels = parse_channels(cfg.channels)
    log(f"pretrain: rendering frames from {', '.join(TASKS)} ({', '.join(CAMERAS)} cameras)")
    data = {task: collect_frames(task, cfg, rng, log) for task in TASKS}
    # Standardise positions per task so both tasks' targets are of order one.
    for d in data.values():
        mu, sd = d["position"].mean(0), d["position"].std(0) + 1e-6
        d["position"] = (d["position"] - mu) / sd
    groups = [(task, cam) for task in TASKS for cam in CAMERAS]
    net = vision.Backbone(rng, channels=channels)
    code_shape = (channels[1], cfg.image_size // vision.STRIDE, cfg.image_size // vision.STRIDE)
    heads = PretrainHeads(code_shape, groups, rng)
    opt = nn.Adam(net.parameters() + heads.parameters(), lr=cfg.lr)
    per_group = max(1, cfg.batch_size // len(groups))
    t_collect = time.time() - t0
    log(f"pretrain: {cfg.steps} Adam steps, batch {per_group * len(groups)}")
    history = []
    for step in range(1, cfg.steps + 1):
        imgs, tg, spans = [], {"position": [], "cosine": [], "success": []}, []
        for g, (task, cam) in enumerate(groups):
            d = data[task]
            idx = rng.integers(0, len(d["success"]), per_group)
            spans.append((g, slice(g * per_group, (g + 1) * per_group)))
            imgs.append(vision.random_crop(d["images"][cam][idx], pad=4, rng=rng))
            for k in tg:
                tg[k].append(d[k][idx])
        tg = {k: np.concatenate(v) for k, v in tg.items()}
        opt.zero_grad()
        loss, parts = pretrain_loss(net, heads, np.concatenate(imgs), tg, spans)
        loss.backward()
        opt.step()
        history.append(parts)
        if step % max(1, cfg.steps // 10) == 0 or step == cfg.steps:
            avg = {k: np.mean([h[k] for h in history[-50:]]) for k in parts}
            log(f"  step {step:5d}  recon {avg['recon']:.4f}  pose {avg['pose']:.3f}  "
                f"success {avg['success']:.3f}  ({time.time() - t0:.0f} s)")
    # Code scale: the 99.9th percentile of each channel over frames of every group.
    sample = np.concatenate([data[t]["images"][c][rng.permutation(len(data[t]["success"]))[:256]]
                             for t, c in groups])
    feats = vision.FrozenBackbone(net, cfg.image_size, np.ones(channels[1])).features(sample)
    scale = np.maximum(np.percentile(feats.reshape(-1, channels[1]), 99.9, axis=0), 1e-3)
    backbone = vision.FrozenBackbone(net, cfg.image_size, scale)
    final = {k: float(np.mean([h[k] for h in history[-100:]])) for k in history[-1]}
    provenance = {
        "command": "python -m minihil.pretrain " + " ".join(argv if argv is not None else sys.argv[1:]),
        "config": dataclasses.asdict(cfg),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "seconds_collecting": round(t_collect, 1), "seconds_total": round(time.time() - t0, 1),
        "frames": {t: int(len(data[t]["success"])) for t in TASKS},
        "success_frames": {t: int(data[t]["success"].sum()) for t in TASKS},
        "data": "frames rendered from minihil's flip and insert envs (wrist and side cameras): "
                "scripted experts with per-episode action noise, random-action episodes, holds after success",
        "objectives": "4x4 patch reconstruction per feature cell (x10) + per task/camera spatial-embedding "
                      "probes: object/slot position relative to the end effector, flip cosine, success (BCE x0.5)",
        "final_losses": final, "numpy": np.__version__,
        "parameters": int(sum(p.data.size for p in net.parameters())),
    }
    os.makedirs(os.path.dirname(os.path.abspath(cfg.out)), exist_ok=True)
    meta = vision.save_backbone(cfg.out, backbone, provenance)
    with open(os.path.splitext(cfg.out)[0] + ".json", "w") as f:
        json.dump(meta, f, indent=2)
    vision.load_backbone(cfg.out)  # what we wrote must load
    log(f"pretrain: wrote {cfg.out} ({os.path.getsize(cfg.out) / 1024:.0f} KB) in {time.time() - t0:.0f} s")
    return backbone, provenance


def parse_args(argv=None):
    """``PretrainConfig`` from the command line (``--help`` lists every field and its default)."""
    return cli.parse_dataclass(PretrainConfig, argv, prog="python -m minihil.pretrain",
                               description=__doc__.split("\n\n")[0])


def main(argv=None) -> int:
    cfg = parse_args(argv)
    return cli.run_command("minihil.pretrain", lambda: run(cfg, argv))


if __name__ == "__main__":
    sys.exit(main())
