"""HIL-SERL Section 3.3 and Fig. 3: the image encoder shared by the actor and the critics.

Each camera image goes through the same pretrained, frozen backbone; a trainable *learned spatial
embedding* turns its feature map into a vector, then a 256-d bottleneck (Dense, LayerNorm, tanh).
The cameras' vectors are concatenated with a 64-d proprio encoding (Dense, LayerNorm, tanh)::

    wrist (64,64,3) uint8 --crop--> Backbone (frozen) --> (16,16,32) --> SpatialEmbedding --> Dense 256, LN, tanh --+
    side  (64,64,3) uint8 --crop--> Backbone (same)   --> (16,16,32) --> SpatialEmbedding --> Dense 256, LN, tanh --+-> concat
    tcp_pose, tcp_vel, ... float32 ------------------------------------------------------> Dense 64,  LN, tanh --+   (B, 576)

Scaled down for a CPU (the paper: ResNet-10 pretrained on ImageNet, 128x128 images, a 4x4x512
feature map): here a 4-conv ResNet-style network (one residual block) on 64x64 images, pretrained
by ``python -m minihil.pretrain`` on frames rendered from minihil's own environments, shipped as
``minihil/weights/backbone.npz`` (see ``minihil/weights/README.md`` for its provenance).

Why features are cached. The backbone is frozen, so the features of a stored image never change.
Running it on every update (batch 256, obs and next obs, two cameras: 1024 images) costs about a
second on 2 cores, ten times the whole per-transition budget. ``CachedFeaturesEnv`` therefore runs
the backbone once per camera per env step and hands out the feature map as uint8 *codes*
(channel-first ``(32, 16, 16)``: 8 KB against the raw image's 12 KB), and the encoder reads codes.
The paper's random crop (4-pixel edge padding, crop back, independently for obs and next obs on
every update) then becomes the same operation on the feature map: the backbone's stride is 4
pixels, so a 4-pixel crop of the image is a 1-cell crop of the feature map (exact for shifts that
are multiples of 4 pixels, approximate in between, and at the borders where zero padding inside
the convs sees edge pixels). Measured on the reward classifier (``benchmarks/bench_vision.py
--augmentation``) it generalises as well as the pixel crop, at a tenth of the training time. The
faithful pixel crop stays available: give the encoder raw images and it crops them and runs the
backbone itself (``random_crop`` below).

Using it in a training loop (what ``python -m minihil.train --obs pixels`` wires)::

    env = classifier.make_pixel_env(task)   # CachedFeaturesEnv + the classifier reward (ClassifierRewardEnv)
    eval_env = classifier.make_pixel_env(task, reward="env")   # success judged by the simulator
    # buffers store env.observation_space as is: codes (32, 16, 16) uint8 per camera + float vectors
    encoder = vision.PixelEncoder(env.observation_space, init_rng, augment_rng=crop_rng)
    agent = RLPDAgent(encoder.feature_dim, act_dim, config, rng, encoder=encoder)   # learner side
    # actor side: the same PixelEncoder without augment_rng, loaded from the learner's snapshots
    # evaluating with the learner's encoder: ``with encoder.no_crop(): ...``
"""
import contextlib
import hashlib
import json
import os

import numpy as np

from minihil import kernels, nn
from minihil.spaces import Box

WEIGHTS_FORMAT = "minihil-backbone"
WEIGHTS_VERSION = 1
DEFAULT_WEIGHTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights", "backbone.npz")


# ===================================== augmentation =============================================

def _crop_offsets(n, pad, rng):
    """Per-sample crop offsets in [-pad, pad] (rows, cols), each (n,) int64."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"random crop needs an np.random.Generator, got {type(rng).__name__}")
    return rng.integers(-pad, pad + 1, size=n), rng.integers(-pad, pad + 1, size=n)


def _clamped_indices(offsets, size):
    """Row (or column) indices of a crop shifted by offsets, clamped to [0, size) -> (n, size).
    Clamping the index is the same as reading from an edge-padded image."""
    return np.clip(offsets[:, None] + np.arange(size), 0, size - 1)


def random_crop(images, pad=4, rng=None):
    """HIL-SERL's image augmentation (DrQ): pad every image by `pad` pixels repeating its edge
    pixels, then crop back a window of the original size at a random offset, per image.

    Args:
        images: (B, H, W, C) array of any dtype (uint8 camera images).
        pad: padding in pixels (the paper: 4).
        rng: np.random.Generator (one offset pair per image).
    Returns:
        (B, H, W, C), same dtype: out[b] == np.pad(images[b], pad, mode="edge")[dy:dy+H, dx:dx+W]
        with dy, dx uniform in [0, 2*pad].
    """
    images = np.asarray(images)
    if images.ndim != 4:
        raise ValueError(f"random_crop: expected images of shape (B, H, W, C), got {images.shape}")
    B, H, W, _ = images.shape
    dy, dx = _crop_offsets(B, int(pad), rng)
    rows, cols = _clamped_indices(dy, H), _clamped_indices(dx, W)  # (B, H), (B, W)
    return images[np.arange(B)[:, None, None], rows[:, :, None], cols[:, None, :]]  # (B, H, W, C)


def random_crop_codes(codes, pad=1, rng=None, scale=None):
    """The same crop on channel-first feature codes, returned channel-major for the embedding.

    Args:
        codes: (B, C, h, w) array (uint8 feature codes from ``FrozenBackbone.codes``).
        pad: padding in feature cells (the backbone's stride is 4 pixels, so 1 cell = 4 pixels).
        rng: np.random.Generator; None: no crop (every offset 0).
        scale: optional (C,) float32: return the crop decoded, float32 ``scale[c] * code`` (what
            ``FrozenBackbone.decode`` computes), in one pass (minihil/kernels.c for uint8 codes).
    Returns:
        (C, B, h, w), same dtype (float32 with scale): out[:, b] is an edge-padded crop of codes[b].
    """
    codes = np.asarray(codes)
    if codes.ndim != 4:
        raise ValueError(f"random_crop_codes: expected codes of shape (B, C, h, w), got {codes.shape}")
    B, C, h, w = codes.shape
    dy, dx = _crop_offsets(B, int(pad), rng) if rng is not None else (np.zeros(B, np.int64),) * 2
    if scale is not None and kernels.available() and codes.dtype == np.uint8 and B > 0 and \
            codes[0].flags.c_contiguous and codes.strides[0] > 0:
        return _crop_decode_c(codes, dy.astype(np.int64), dx.astype(np.int64), np.asarray(scale, np.float32))
    rows, cols = _clamped_indices(dy, h), _clamped_indices(dx, w)  # (B, h), (B, w)
    src = rows[:, :, None] * w + cols[:, None, :] + (np.arange(B) * (h * w))[:, None, None]  # (B, h, w)
    # Channel-major first (a fast copy: rows of h*w bytes), then every channel gathers the same
    # B*h*w cells: the result is contiguous (C, B, h, w), what the embedding's matmul wants.
    cb = np.ascontiguousarray(codes.reshape(B, C, h * w).transpose(1, 0, 2)).reshape(C, B * h * w)
    out = np.take(cb, src.reshape(-1), axis=1).reshape(C, B, h, w)
    if scale is not None:  # the NumPy reference of the decode (FrozenBackbone.decode)
        out = np.multiply(out, np.asarray(scale, np.float32).reshape(C, 1, 1, 1), dtype=np.float32)
    return out


def decode_codes(codes, scale):
    """Codes (B, C, h, w) uint8 -> float32 features channel-major (C, B, h, w), ``scale[c] * code``,
    without a crop (one pass in C; NumPy: a transposed copy, then FrozenBackbone.decode's multiply)."""
    codes = np.asarray(codes)
    scale = np.asarray(scale, np.float32)
    B = len(codes)
    if kernels.available() and codes.dtype == np.uint8 and codes.ndim == 4 and B > 0 and \
            codes[0].flags.c_contiguous and codes.strides[0] > 0:
        return _crop_decode_c(codes, np.zeros(B, np.int64), np.zeros(B, np.int64), scale)
    cb = np.ascontiguousarray(codes.transpose(1, 0, 2, 3))
    return np.multiply(cb, scale.reshape(-1, 1, 1, 1), dtype=np.float32)


def _crop_decode_c(codes, dy, dx, scale):
    """random_crop_codes with a scale through kernels.c's mh_crop_decode (codes may be a strided
    batch view, e.g. every second row; each sample contiguous). Returns float32 (C, B, h, w)."""
    B, C, h, w = codes.shape
    out = np.empty((C, B, h, w), np.float32)
    ffi, lib = kernels.ffi(), kernels.lib()
    src = ffi.cast("const unsigned char *", codes.__array_interface__["data"][0])
    dyp, dxp = (ffi.cast("const long long *", a.ctypes.data) for a in (dy, dx))
    nn.split_work(lambda lo, hi: lib.mh_crop_decode(B, C, h, w, lo, hi, src, codes.strides[0], dyp, dxp,
                                                    kernels.ptr(scale), kernels.ptr(out)), B, out.size)
    return out


# ======================================= backbone ===============================================

class Backbone(nn.Module):
    """A tiny ResNet-style conv net (the paper's ResNet-10, scaled down for a CPU).

    (B, S, S, 3) float -> (B, S/4, S/4, C2), NHWC:
        conv 3x3 stride 2 (3 -> C1), relu          # (B, S/2, S/2, C1)
        conv 3x3 stride 2 (C1 -> C2), relu         # (B, S/4, S/4, C2)
        residual block: relu(h + conv(relu(conv(h))))  (3x3, C2 -> C2, stride 1)
    No normalisation layers: frozen, it has no batch statistics to go stale.
    """

    def __init__(self, rng, channels=(16, 32)):
        c1, c2 = channels
        self.channels = (int(c1), int(c2))
        self.conv1 = nn.Conv2d(3, c1, 3, stride=2, padding=1, rng=rng)
        self.conv2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1, rng=rng)
        self.res_a = nn.Conv2d(c2, c2, 3, stride=1, padding=1, rng=rng)
        self.res_b = nn.Conv2d(c2, c2, 3, stride=1, padding=1, rng=rng)

    def forward(self, x):
        h = nn.relu(self.conv1(x))
        h = nn.relu(self.conv2(h))
        return nn.relu(h + self.res_b(nn.relu(self.res_a(h))))


def preprocess(images):
    """uint8 images (B, H, W, 3) -> float32 in [-0.5, 0.5], same shape."""
    return np.asarray(images, dtype=np.float32) * np.float32(1 / 255) - np.float32(0.5)


STRIDE = 4  # pixels per feature cell of Backbone


class FrozenBackbone:
    """A Backbone used without gradients, plus the scale that turns its features into uint8 codes.

    Deliberately not an nn.Module: an encoder holding it does not list its weights among its
    parameters, so no optimizer can train them and checkpoints do not repeat them.

    Attributes:
        net: the Backbone.  image_size: S.  feature_shape: (S/4, S/4, C) of ``features``.
        code_shape: (C, S/4, S/4) of ``codes``.  code_scale: (C,) float32, the feature value that
        maps to code 255 per channel (99.9th percentile on the pretraining frames).
        meta: the weights file's metadata (provenance included).
    """

    def __init__(self, net, image_size, code_scale, meta=None):
        self.net, self.image_size = net, int(image_size)
        if self.image_size % STRIDE:
            raise ValueError(f"FrozenBackbone: image_size must be a multiple of {STRIDE}, got {image_size}")
        c = net.channels[1]
        n = self.image_size // STRIDE
        self.feature_shape, self.code_shape = (n, n, c), (c, n, n)
        self.code_scale = np.asarray(code_scale, np.float32).reshape(c)
        self.meta = meta or {}

    def features(self, images, chunk=64):
        """Backbone features of uint8 images (B, S, S, 3) -> float32 (B, S/4, S/4, C), no graph."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[1:] != (self.image_size, self.image_size, 3):
            raise ValueError(f"FrozenBackbone.features: expected images (B, {self.image_size}, "
                             f"{self.image_size}, 3), got {images.shape}")
        out = np.empty((len(images),) + self.feature_shape, np.float32)
        with nn.no_grad():
            for i in range(0, len(images), chunk):  # chunks keep im2col buffers in cache
                out[i:i + chunk] = self.net(nn.Tensor(preprocess(images[i:i + chunk]))).data
        return out

    def encode(self, features):
        """float features (B, h, w, C) -> uint8 codes (B, C, h, w) (channel-first, see decode)."""
        q = np.rint(features * (255.0 / self.code_scale))  # (B, h, w, C)
        return np.clip(q, 0, 255).astype(np.uint8).transpose(0, 3, 1, 2).copy()

    def decode_scale(self):
        """(C,) float32: feature value of code 1 per channel (decode multiplies by it)."""
        return (self.code_scale / np.float32(255)).astype(np.float32)

    def decode(self, codes_cb):
        """uint8 codes with the channel axis first, (C, ...) -> float32 features (C, ...)."""
        scale = self.decode_scale().reshape((-1,) + (1,) * (codes_cb.ndim - 1))
        return np.multiply(codes_cb, scale, dtype=np.float32)  # one pass: cast and scale

    def codes(self, images):
        """uint8 images (B, S, S, 3) -> uint8 codes (B, C, S/4, S/4)."""
        return self.encode(self.features(images))

    def fingerprint(self):
        """A short hash of the weights and code scale: models trained on these features (the
        reward classifier) record it, so that loading them on another backbone fails clearly."""
        h = hash_arrays(self.net.state_dict())
        h.update(self.code_scale.tobytes())
        return h.hexdigest()[:16]


def hash_arrays(named, h=None):
    """Feed {name: array} into a sha256 (``h``, or a new one), names sorted, values as float32
    bytes; returns it. What the backbone's and the classifier's fingerprints are made of."""
    h = hashlib.sha256() if h is None else h
    for k, v in sorted(named.items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v, np.float32).tobytes())
    return h


def read_npz_with_meta(path, kind, fix, expected_format=None):
    """The arrays and the JSON metadata of a weights file written as ``meta=`` + arrays (what
    ``save_backbone`` and the reward classifier's ``save_classifier`` write with ``nn.write_npz``). No pickle.

    kind: what the file is, for the messages ("backbone weights"); fix: what to do about a bad
    file ("regenerate it with ..."); expected_format: when given, ``meta["format"]`` must equal it.
    Returns ``(arrays {name: ndarray} without "meta", meta dict)``. Raises ValueError naming the
    file and the problem when it is missing, empty, truncated, not a readable .npz, holds
    non-finite numbers or objects (``npzfile.read_npz``), has no valid JSON ``meta`` entry, or is
    of another format.
    """
    arrays = nn.read_npz(path, kind, fix)   # every file problem -> ValueError naming the file
    path = os.fspath(path)
    try:
        meta = json.loads(str(arrays.pop("meta")))
        if not isinstance(meta, dict):
            raise ValueError(f"a JSON {type(meta).__name__}, expected an object")
    except (KeyError, ValueError) as e:  # (json.JSONDecodeError is a ValueError)
        raise ValueError(f"{kind} {path}: no valid 'meta' entry ({e}); {fix}") from None
    if expected_format is not None and meta.get("format") != expected_format:
        raise ValueError(f"{kind} {path}: format {meta.get('format')!r}, expected {expected_format!r}; {fix}")
    return arrays, meta


def save_backbone(path, backbone, provenance=None):
    """Write a FrozenBackbone to .npz: its weights, code_scale and a JSON metadata string.
    Returns the metadata (a dict)."""
    meta = {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION, "image_size": backbone.image_size,
            "channels": list(backbone.net.channels), "provenance": provenance or {}}
    arrays = {f"net/{k}": v for k, v in backbone.net.state_dict().items()}
    nn.write_npz(path, dict(meta=np.array(json.dumps(meta)), code_scale=backbone.code_scale, **arrays))
    return meta


def load_backbone(path=None):
    """Load a FrozenBackbone from a weights file (default: the one shipped in minihil/weights).

    Raises ValueError naming the file and the problem when it is missing, corrupt, of another
    format or version, or its arrays do not fit the architecture its metadata describes.
    """
    path = DEFAULT_WEIGHTS if path is None else os.fspath(path)
    regen = "regenerate it with `python -m minihil.pretrain`"
    arrays, meta = read_npz_with_meta(path, "backbone weights", regen)
    if meta.get("format") != WEIGHTS_FORMAT or meta.get("version") != WEIGHTS_VERSION:
        raise ValueError(f"backbone weights {path} have format {meta.get('format')!r} version "
                         f"{meta.get('version')!r}, expected {WEIGHTS_FORMAT!r} version {WEIGHTS_VERSION}")
    channels, size = meta.get("channels"), meta.get("image_size")
    if not (isinstance(channels, list) and len(channels) == 2
            and all(isinstance(c, int) and not isinstance(c, bool) and 1 <= c <= 4096 for c in channels)):
        raise ValueError(f"backbone weights {path}: metadata 'channels' must be two integers in 1..4096, "
                         f"got {channels!r}; {regen}")
    if not (isinstance(size, int) and not isinstance(size, bool) and 8 <= size <= 480):
        raise ValueError(f"backbone weights {path}: metadata 'image_size' must be an integer in 8..480, "
                         f"got {size!r}; {regen}")
    try:
        net = Backbone(np.random.default_rng(0), channels=tuple(meta["channels"]))
        net.load_state_dict({k[4:]: v for k, v in arrays.items() if k.startswith("net/")})
        backbone = FrozenBackbone(net, meta["image_size"], arrays["code_scale"], meta)
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"backbone weights {path} do not match the Backbone architecture: {e}") from None
    if not all(np.all(np.isfinite(p.data)) for p in net.parameters()) or not np.all(backbone.code_scale > 0):
        raise ValueError(f"backbone weights {path} contain non-finite weights or non-positive code scales; {regen}")
    return backbone


# ================================ learned spatial embedding =====================================

class SpatialEmbedding(nn.Module):
    """HIL-SERL Fig. 3: a learned spatial embedding of a feature map (SERL's "spatial learned
    embeddings"): each channel c is summarised by F learned weighted sums over the positions,
    out[b, c, f] = sum_p x[b, p, c] * K[c, p, f]. It keeps *where* things are, unlike average
    pooling, with far fewer weights than a Dense layer on the flattened map.

    K: (C, P, F) with P = h * w positions. Input channel-major (C, B, P) (what random_crop_codes
    gives), output (B, C * F).
    """

    def __init__(self, channels, positions, num_features, rng):
        self.shape = (int(channels), int(positions), int(num_features))
        std = 1.0 / np.sqrt(positions)
        self.K = nn.Parameter((rng.standard_normal(self.shape) * std).astype(np.float32))

    def forward(self, x):
        C, P, F = self.shape
        if x.ndim != 3 or x.shape[0] != C or x.shape[2] != P:
            raise ValueError(f"SpatialEmbedding: expected input (C={C}, B, P={P}), got {tuple(x.shape)}")
        y = nn.matmul(x, self.K)  # (C, B, F): one (B, P) @ (P, F) product per channel
        return y.transpose(1, 0, 2).reshape(x.shape[1], C * F)  # (B, C * F)


# ======================================== the encoder ===========================================

def image_keys(observation_space):
    """Names of the camera entries of an observation space: uint8 arrays with 3 axes, sorted."""
    return sorted(k for k, b in observation_space.items() if np.dtype(b.dtype) == np.uint8 and len(b.shape) == 3)


def proprio_keys(observation_space):
    """Names of the float vector entries (the proprioceptive state), sorted."""
    return sorted(k for k, b in observation_space.items() if np.dtype(b.dtype).kind == "f")


class PixelEncoder(nn.Module):
    """Observation dicts -> feature vectors, shared by the actor and the critics (Section 3.3).

    ``encoder(obs, rng=None) -> Tensor (B, feature_dim)`` (``dim`` is the same number, the name
    ``minihil.encoders`` uses). ``obs`` maps each camera to a batch of either raw uint8 images
    (B, S, S, 3) or cached uint8 codes (B, C, S/4, S/4) (from ``CachedFeaturesEnv``), and each
    proprio key to float vectors (B, d). Random crop: every call with a Generator (``rng``, or
    ``augment_rng`` given at construction) draws its own crop per sample, so calling it once for
    obs and once for next obs crops them independently, as the paper does. The learner's encoder
    is built with ``augment_rng``; the actor's without (no augmentation when acting or
    evaluating). Only the embedding, bottleneck and proprio layers are in ``.parameters()``; the
    backbone is frozen and builds no graph.

    Args:
        observation_space: dict {key: Box} of the env (or of CachedFeaturesEnv).
        rng: np.random.Generator for the initial weights.
        backbone: a FrozenBackbone (default: the shipped weights).
        cameras: image keys to use (default: every uint8 image entry).
        proprio: float keys to use (default: every float entry; () for none).
        bottleneck_dim: 256 in the paper.  proprio_dim: 64 (the paper's "proprio encoder size").
        num_features: spatial embedding features per channel (8 in SERL's code).
        pad: crop padding in pixels (4), i.e. pad // 4 feature cells on codes.
        augment_rng: np.random.Generator used for the crop on every call (None: no crop unless a
            call passes rng).
    """

    def __init__(self, observation_space, rng, backbone=None, cameras=None, proprio=None,
                 bottleneck_dim=256, proprio_dim=64, num_features=8, pad=4, augment_rng=None):
        self.augment_rng = augment_rng
        self.backbone = backbone if backbone is not None else load_backbone()
        self.cameras = list(image_keys(observation_space) if cameras is None else cameras)
        self.proprio_keys = list(proprio_keys(observation_space) if proprio is None else proprio)
        for k in self.cameras + self.proprio_keys:
            if k not in observation_space:
                raise ValueError(f"PixelEncoder: key {k!r} is not in the observation space {sorted(observation_space)}")
        if not self.cameras:
            raise ValueError(f"PixelEncoder: no camera images in the observation space {sorted(observation_space)}")
        self.pad = int(pad)
        C, h, w = self.backbone.code_shape
        self.embeddings = [SpatialEmbedding(C, h * w, num_features, rng) for _ in self.cameras]
        self.bottlenecks = [nn.Linear(C * num_features, bottleneck_dim, rng) for _ in self.cameras]
        self.bottleneck_norms = [nn.LayerNorm(bottleneck_dim) for _ in self.cameras]
        self.proprio_in = sum(int(np.prod(observation_space[k].shape)) for k in self.proprio_keys)
        if self.proprio_keys:
            self.proprio_dense = nn.Linear(self.proprio_in, proprio_dim, rng)
            self.proprio_norm = nn.LayerNorm(proprio_dim)
        self.feature_dim = bottleneck_dim * len(self.cameras) + (proprio_dim if self.proprio_keys else 0)
        self.dim = self.feature_dim

    def camera_features(self, x, rng=None):
        """One camera's batch -> backbone features channel-major (C, B, P) float32, cropped if rng.
        x: raw images (B, S, S, 3) (cropped in pixels, then the backbone runs) or codes (B, C, h, w)
        (cropped in feature cells)."""
        bb = self.backbone
        x = np.asarray(x)
        if x.dtype != np.uint8:
            raise ValueError(f"PixelEncoder: camera input must be uint8 (images or codes), got {x.dtype}")
        C, h, w = bb.code_shape
        if x.shape[1:] == bb.code_shape:  # crop (or not) and decode in one pass
            cb = (random_crop_codes(x, self.pad // STRIDE, rng, bb.decode_scale()) if rng is not None
                  else decode_codes(x, bb.decode_scale()))  # (C, B, h, w) float32
            return cb.reshape(C, len(x), h * w)  # (C, B, P)
        if x.shape[1:] == (bb.image_size, bb.image_size, 3):
            if rng is not None:
                x = random_crop(x, self.pad, rng)
            f = bb.features(x)  # (B, h, w, C)
            return np.ascontiguousarray(f.reshape(len(x), h * w, C).transpose(2, 0, 1))  # (C, B, P)
        raise ValueError(f"PixelEncoder: camera input of shape {x.shape}; expected images "
                         f"(B, {bb.image_size}, {bb.image_size}, 3) or codes (B, {C}, {h}, {w})")

    def forward(self, obs, rng=None):
        return self.encode(obs, self.augment_rng if rng is None else rng)

    def encode(self, obs, crop_rng):
        """forward with an explicit crop Generator (None: no crop). Returns Tensor (B, feature_dim)."""
        parts = []
        for k, emb, dense, norm in zip(self.cameras, self.embeddings, self.bottlenecks, self.bottleneck_norms):
            x = nn.Tensor(self.camera_features(obs[k], crop_rng))  # a constant: no graph into the backbone
            parts.append(nn.tanh(norm(dense(emb(x)))))  # (B, 256)
        if self.proprio_keys:
            B = len(obs[self.cameras[0]])
            s = np.concatenate([np.asarray(obs[k], np.float32).reshape(B, -1) for k in self.proprio_keys], axis=1)
            parts.append(nn.tanh(self.proprio_norm(self.proprio_dense(s))))  # (B, 64)
        return nn.concat(parts, axis=1) if len(parts) > 1 else parts[0]  # (B, feature_dim)

    @contextlib.contextmanager
    def no_crop(self):
        """Inside this context calls do not crop (e.g. evaluating with the learner's encoder)."""
        saved, self.augment_rng = self.augment_rng, None
        try:
            yield self
        finally:
            self.augment_rng = saved

    def featurize(self, obs):
        """One observation dict (unbatched arrays) -> (feature_dim,) float32, no crop, no graph
        (the ``featurize`` function an actor calls)."""
        with nn.no_grad():
            batch = {k: np.asarray(obs[k])[None] for k in self.cameras + self.proprio_keys}
            return self.encode(batch, None).data[0]


# ================================ the feature cache (env side) ==================================

class CachedFeaturesEnv:
    """Wraps a pixel env so that every camera image arrives as backbone codes (C, S/4, S/4) uint8.

    The backbone runs once per camera per step here, instead of on every learner update. The
    raw images of the last observation stay in ``.last_images`` (for GIFs); everything else
    (``render``, ``expert_state``, ``action_space``, ``dt``, ...) is forwarded to the env.
    """

    def __init__(self, env, backbone=None, cameras=None):
        self.env = env
        self.backbone = backbone if backbone is not None else load_backbone()
        space = env.observation_space
        self.cameras = list(image_keys(space) if cameras is None else cameras)
        S = self.backbone.image_size
        for k in self.cameras:
            if tuple(space[k].shape) != (S, S, 3):
                raise ValueError(f"CachedFeaturesEnv: camera {k!r} has shape {space[k].shape}; the backbone "
                                 f"expects ({S}, {S}, 3) (make the env with image_size={S})")
        self.observation_space = dict(space)
        for k in self.cameras:
            self.observation_space[k] = Box(self.backbone.code_shape, np.uint8, 0, 255)
        self.last_images = {}

    def _convert(self, obs):
        obs = dict(obs)
        self.last_images = {k: obs[k] for k in self.cameras}
        codes = self.backbone.codes(np.stack([obs[k] for k in self.cameras]))  # (ncam, C, h, w)
        for k, c in zip(self.cameras, codes):
            obs[k] = c
        return obs

    def reset(self, *args, **kwargs):
        obs, info = self.env.reset(*args, **kwargs)
        return self._convert(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._convert(obs), reward, terminated, truncated, info

    def __getattr__(self, name):  # only called for attributes not found on the wrapper
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)
