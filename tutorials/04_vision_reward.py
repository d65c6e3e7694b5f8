# %% [markdown]
# # 04 - Vision and the learned reward (HIL-SERL Sections 3.3 and 3.5)
#
# HIL-SERL learns from camera images. Two ideas make that work on a real robot in an hour or two:
#
# 1. **A pretrained, frozen backbone shared by all cameras.** The paper uses a ResNet-10 trained
#    on ImageNet. RL never changes it; per camera, a small trainable *learned spatial embedding*
#    summarises its feature map, then a 256-d bottleneck (Dense, LayerNorm, tanh). The critic loss
#    trains only these small layers, which is far more stable than learning convolutions from a
#    sparse reward.
# 2. **A reward you do not have to write.** A person labels ~200 "success" and ~1000 "not yet"
#    frames; a binary classifier on the same frozen backbone then gives the reward: 1 when it says
#    success (and the episode ends), else 0.
#
# minihil scales the backbone down for a laptop CPU (64x64 images, four 3x3 convolutions with one
# residual block, a 16x16x32 feature map) and pretrains it on frames from its own simulator
# (`python -m minihil.pretrain`; the weights ship in `minihil/weights/`). This tutorial shows what
# the backbone sees, the random-crop augmentation, and trains a reward classifier.
#
# It takes about 2-3 minutes on a 2-core laptop (121 s, 16 Dec 2026, at load 2; 154 s earlier at
# load 1 on older code), most of it the short pixel run of section 5 (89 s of training). Set `MINIHIL_QUICK=1` for a run of a few seconds (no pixel run);
# images go to `MINIHIL_TUTORIAL_OUT`.

# %%
import os
import time

import numpy as np
from PIL import Image

from minihil import classifier, nn, reward, vision  # minihil first: it selects headless rendering
from minihil import env as envs

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)
rng = np.random.default_rng(0)

# %% [markdown]
# ## 1. What the backbone sees
#
# We render one frame of the flip task from both cameras and run the frozen backbone. Each of
# the 32 output channels is a 16x16 map (one cell per 4x4 pixels). We save the input and all
# channels as one image: bright cells are where a channel responds.

# %%
backbone = vision.load_backbone()
print("backbone:", backbone.meta["channels"], "channels,", backbone.feature_shape, "feature map,",
      sum(p.data.size for p in backbone.net.parameters()), "parameters")
print("pretrained by:", backbone.meta["provenance"].get("command"), "on", backbone.meta["provenance"].get("date_utc"))

env = envs.make("flip", obs="pixels", image_size=backbone.image_size)
obs, info = env.reset(seed=0)
frames = np.stack([obs["wrist"], obs["side"]])  # (2, 64, 64, 3) uint8
features = backbone.features(frames)  # (2, 16, 16, 32) float32


def feature_grid(image, fmap, scale=4):
    """The image next to an 8x4 grid of its channels (each normalised to 0..255), upscaled."""
    h, w, C = fmap.shape
    f = fmap / (fmap.max(axis=(0, 1), keepdims=True) + 1e-6)
    tiles = (f.transpose(2, 0, 1).reshape(4, 8, h, w).transpose(0, 2, 1, 3).reshape(4 * h, 8 * w) * 255).astype(np.uint8)
    tiles = np.repeat(np.repeat(tiles, 2, 0), 2, 1)  # (128, 256): 16x16 cells drawn 2x
    img = np.zeros((max(tiles.shape[0], image.shape[0] * 2), image.shape[1] * 2 + tiles.shape[1], 3), np.uint8)
    img[:image.shape[0] * 2, :image.shape[1] * 2] = np.repeat(np.repeat(image, 2, 0), 2, 1)
    img[:tiles.shape[0], image.shape[1] * 2:] = tiles[..., None]
    return Image.fromarray(img).resize((img.shape[1] * scale // 2, img.shape[0] * scale // 2), Image.NEAREST)


for name, image, fmap in zip(("wrist", "side"), frames, features):
    path = os.path.join(OUT, f"04_features_{name}.png")
    feature_grid(image, fmap).save(path)
    print("saved", path)

# Expected: the wrist grid shows channels lighting up on the pancake (yellow side up), others on
# the pan's rim or the background: the reconstruction objective keeps local appearance, the
# probes (object position, flipped-or-not, success) make some channels object-specific.

# %% [markdown]
# ## 2. Random crop, and why minihil crops the feature map
#
# The paper (following DrQ) pads each image by 4 pixels, repeating its edge, and crops a random
# 64x64 window back, independently for the observation and the next observation of every sample
# on every update. Let us check that `vision.random_crop` is exactly that.

# %%
crops = vision.random_crop(np.repeat(frames[:1], 6, axis=0), pad=4, rng=rng)  # (6, 64, 64, 3)
padded = np.pad(frames[0], ((4, 4), (4, 4), (0, 0)), mode="edge")
for crop in crops:
    found = [(dy, dx) for dy in range(9) for dx in range(9) if np.array_equal(padded[dy:dy + 64, dx:dx + 64], crop)]
    assert found, "every crop must be a window of the padded image"
Image.fromarray(np.concatenate(list(crops), axis=1)).resize((6 * 128, 128), Image.NEAREST).save(
    os.path.join(OUT, "04_random_crops.png"))
print("six crops of one frame saved; each is a window of the edge-padded frame")

# %% [markdown]
# Running the backbone on every update would cost: batch 256 x (obs + next obs) x 2 cameras =
# 1024 images. Time a batch of 256 here:

# %%
t = time.perf_counter()
backbone.features(np.repeat(frames, 128, axis=0))
per_image_ms = (time.perf_counter() - t) / 256 * 1e3
print(f"backbone: {per_image_ms:.2f} ms per image -> {per_image_ms * 1024 / 1000:.2f} s per update")

# %% [markdown]
# That is ten times the whole budget of a transition. Since the backbone is frozen, the features
# of a stored image never change, so minihil computes them once, when the frame is recorded
# (`vision.CachedFeaturesEnv`), and stores them as uint8 *codes* (channel-first, 32x16x16 = 8 KB,
# against 12 KB for the raw image). The crop then happens on the feature map: a 4-pixel shift of
# the image is a 1-cell shift of a stride-4 feature map (exact for multiples of 4 pixels).

# %%
codes = backbone.codes(frames)  # (2, 32, 16, 16) uint8
print("raw image bytes:", frames[0].nbytes, " code bytes:", codes[0].nbytes)
decoded = backbone.decode(codes.transpose(1, 0, 2, 3)).transpose(1, 2, 3, 0)  # back to (2, 16, 16, 32)
err = np.abs(decoded - np.minimum(features, backbone.code_scale)).max()
print(f"largest quantisation error {err:.4f} (half a code step is {backbone.code_scale.max() / 510:.4f})")

# %% [markdown]
# ## 3. The learned spatial embedding
#
# For each channel c, F = 8 learned weighted sums over the 256 positions:
# `out[b, c, f] = sum_p x[b, p, c] * K[c, p, f]`. Unlike average pooling it keeps *where* a
# channel fired (where the pancake is), with far fewer weights than a Dense layer on the
# flattened 8192 numbers (32 x 256 x 8 = 65k against 8192 x 256 = 2.1M).

# %%
emb = vision.SpatialEmbedding(channels=32, positions=256, num_features=8, rng=rng)
x = backbone.decode(codes.transpose(1, 0, 2, 3)).reshape(32, 2, 256)  # (C, B, P)
out = emb(nn.Tensor(x))
check = np.einsum("cbp,cpf->bcf", x, emb.K.data).reshape(2, 256)
print("embedding output", out.shape, "matches the formula:", np.allclose(out.data, check, atol=1e-5))

# %% [markdown]
# ## 4. A reward classifier
#
# The scripted expert plays the person with the button: the simulator's success flag labels each
# frame. We train the frozen backbone plus a small head on balanced batches (half successes)
# with binary cross-entropy and Adam 3e-4, then look at frames it has never seen.

# %%
n_pos, n_neg, steps = (20, 100, 150) if QUICK else (200, 1000, 1000)
t = time.perf_counter()
# (wander=0: every negative from the expert's episodes, as for the shipped flip classifier; the
# command's default also takes 30% from random motion, see section 6)
data = classifier.collect("flip", ("wrist",), n_pos, n_neg, rng, backbone, noise=0.15, wander=0.0, log=print)
train, held = classifier.holdout_split(data, 0.2, rng)  # whole episodes, with and without success
clf = reward.RewardClassifier(("wrist",), rng, backbone=backbone)
losses = classifier.train_classifier(clf, train, steps=steps, batch_size=64, lr=3e-4, rng=rng, log=print)
print(f"trained in {time.perf_counter() - t:.0f} s; loss {np.mean(losses[:10]):.3f} -> {np.mean(losses[-10:]):.3f}")

c = classifier.confusion(clf, held)
print("confusion table on held-out episodes (rows: simulator's truth, columns: classifier):")
print("                 says success   says not yet")
print(f"  success        {c['tp']:12d}   {c['fn']:12d}")
print(f"  not yet        {c['fp']:12d}   {c['tn']:12d}")
print(f"accuracy {c['accuracy']:.3f}, false-positive rate {c['fp_rate']:.3f}, false-negative rate {c['fn_rate']:.3f}")
# Expected (full run): accuracy near 0.99 on held-out episodes. The shipped classifier
# (minihil/weights/classifier_flip.npz) was trained this way with --hard-examples.

# %% [markdown]
# A false positive (reward for a frame that is not a success) is the failure to fear: the policy
# learns to stop there. That is why the threshold on the probability is 0.75, not 0.5. Look at
# the frames the classifier was least sure about:

# %%
p = clf.predict_proba({"wrist": held["codes/wrist"]})
order = np.argsort(np.abs(p - 0.5))[:6]
Image.fromarray(np.concatenate([held["images/wrist"][i] for i in order], axis=1)).resize(
    (6 * 128, 128), Image.NEAREST).save(os.path.join(OUT, "04_least_sure.png"))
for i in order:
    print(f"  p(success) = {p[i]:.3f}, truth = {bool(held['label'][i])}")

# %% [markdown]
# ## 5. Training from pixels
#
# `python -m minihil.train --task flip --obs pixels` puts all of this in front of RLPD:
# `CachedFeaturesEnv` turns each camera image into codes as it is recorded, `PixelEncoder`
# (built with `augment_rng` on the learner) crops and embeds them on every update, and the
# classifier's `reward(next_obs)` replaces the simulator's reward. The run below is a third of
# the README's 6,000-transition run (which evaluated 1.00): 1.5-4 minutes on a 2-core laptop,
# with a progress line every few seconds. Expected result: the policy is only starting to flip,
# about 0.1-0.3 success (0.13 over 100 trials on seed 0 at load 3; 0.30 over this cell's 20
# trials, 89 s of training, at load 2; both 2026-12-16; with 20 trials expect 0.0-0.4); the
# training success of the progress lines stays near 0.05; the learning curves in `04_pixels_run/` show the running success
# starting to rise. Continue it with `python -m minihil.train --resume tutorial_out/04_pixels_run
# --steps 6000` to see it reach the README's figure.

# %%
import subprocess
import sys

if QUICK:
    print("MINIHIL_QUICK=1: skipping the pixel training run")
else:
    cmd = [sys.executable, "-m", "minihil.train", "--task", "flip", "--obs", "pixels", "--steps", "2000",
           "--eval-trials", "20", "--out", os.path.join(OUT, "04_pixels_run"), "--overwrite"]
    print("running:", " ".join(cmd[1:]), flush=True)
    result = subprocess.run(cmd)  # its progress lines (with an ETA) appear as it goes
    if result.returncode != 0:
        raise SystemExit(f"the pixel run failed with exit code {result.returncode} (its messages are above)")

# %% [markdown]
# ## 6. When the policy finds the classifier's mistakes
#
# RL maximises the reward it is given, not the one we meant: any state the classifier wrongly
# calls a success is a place the policy will learn to go, and it explores far more than the
# expert who produced the training frames. In minihil's insert task this happened twice:
#
# - trained on expert frames only, the classifier was fooled by the peg held in the air a few
#   centimetres beside the slot, a place no expert ever went; `--wander` (negatives from smooth
#   random motion over the workspace) fixed it;
# - then the policy learnt to push the peg only part-way down the slot (3-7 mm above the bottom;
#   success needs 3 mm): of 823 frames of that policy, a classifier on the wrist camera alone
#   called 541 a success. With the second wrist camera as well (the paper's RAM insertion
#   classifier uses two wrist views) it was 60 of 1,002. `--hard-policy RUN` (add the frames of
#   that run's own policy that the classifier gets wrong, then retrain) is the other remedy: the
#   wrist-only classifier retrained so made 8 false positives in 548 frames of new rollouts.
#
# Watch the shipped insert classifier along one expert episode: how far above the bottom of the
# slot is the peg when it starts to say "success"?

# %%
from minihil import env as envs
from minihil import human

clf_insert = classifier.load_classifier("insert")
insert_env = envs.make("insert", obs="pixels", image_size=backbone.image_size, cameras=clf_insert.views)
expert = human.make_expert("insert", rng=np.random.default_rng(0))
obs, info = insert_env.reset(seed=3)
expert.reset()
print(f"insert classifier views: {clf_insert.views}, threshold {clf_insert.threshold}")
print("step  tip above slot bottom (mm)  p(success)  simulator")
for t in range(insert_env.max_steps):
    obs, _, terminated, truncated, info = insert_env.step(expert.act(insert_env, obs))
    depth_mm = 1000 * insert_env.expert_state()["slot_bottom_in_tcp"][2]
    p_success = clf_insert.predict_proba(obs)  # raw images work as well as codes
    if depth_mm < 15:  # the peg well inside the slot (its opening is 20 mm above the bottom)
        print(f"{t:4d}  {depth_mm:26.1f}  {p_success:10.3f}  {'success' if info['success'] else '-'}")
    if terminated or truncated:
        break
insert_env.close()

# %% [markdown]
# Expected output (env seed 3): p(success) about 0 while the tip is 11-14 mm above the bottom,
# 0.02 at 5 mm, and 1.00 at the step the simulator counts success (0.1 mm): the shipped
# classifier switches within the last 5 mm of travel.

# %% [markdown]
# ## Questions
#
# 1. The flip classifier's hardest negatives are frames where the pancake is already turned over
#    but still sliding (the simulator counts success only at rest). Why can no single-frame
#    classifier get those right, and what does a false positive there do to RL?
# 2. The feature-map crop shifts by whole cells (4 pixels). Which image shifts does it not
#    produce, and why might that matter less for a frozen backbone than for a trained one?
#    (Measured on flip, README "Figures": both crops reach 1.00, but the pixel crop learns faster
#    per transition; without any crop RL reaches 0.37. What does the crop buy the critic?)
# 3. Average pooling over positions is the spatial embedding with every weight K[c, p, f] = 1/256.
#    In section 3, render a second flip frame with the pancake elsewhere (`env.reset(seed=5)`),
#    and compare the two frames' pooled codes (`x.mean(axis=2)`) with their embeddings `out`:
#    which of the two can tell where the pancake is, and what would a policy built on the pooled
#    one lose? (No edit of minihil is needed: build the second `x` as section 3 builds the first.)
# 4. Section 6: the peg part-way down the slot looks almost like the peg seated. Why does a second
#    camera at another angle help more than more frames from the same camera? What would happen
#    to training if the threshold were lowered to 0.5?
