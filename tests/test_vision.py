"""Vision (HIL-SERL Section 3.3): random crop, backbone and spatial-embedding gradients, weights files."""
import numpy as np
import pytest

from minihil import nn, vision
from minihil.spaces import Box


def _brute_force_crop_offset(padded, crop):
    """The (dy, dx) at which crop sits inside padded, or None."""
    H, W = crop.shape[:2]
    hits = [(dy, dx) for dy in range(padded.shape[0] - H + 1) for dx in range(padded.shape[1] - W + 1)
            if np.array_equal(padded[dy:dy + H, dx:dx + W], crop)]
    return hits[0] if hits else None


def test_random_crop_is_a_true_crop_of_the_edge_padded_image():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(16, 12, 10, 3), dtype=np.uint8)
    out = vision.random_crop(images, pad=4, rng=np.random.default_rng(1))
    assert out.shape == images.shape and out.dtype == np.uint8
    offsets = set()
    for img, crop in zip(images, out):
        padded = np.pad(img, ((4, 4), (4, 4), (0, 0)), mode="edge")
        where = _brute_force_crop_offset(padded, crop)
        assert where is not None, "the output is not a window of the edge-padded image"
        offsets.add(where)
    assert len(offsets) > 4, "every image should get its own random offset"


def test_random_crop_without_padding_is_the_identity_and_checks_its_input():
    images = np.arange(2 * 5 * 5 * 3, dtype=np.uint8).reshape(2, 5, 5, 3)
    assert np.array_equal(vision.random_crop(images, pad=0, rng=np.random.default_rng(0)), images)
    with pytest.raises(ValueError, match="B, H, W, C"):
        vision.random_crop(images[0], pad=4, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        vision.random_crop(images, pad=4, rng=None)


def test_code_crop_equals_the_pixel_crop_of_the_same_array_channel_major():
    codes = np.random.default_rng(0).integers(0, 256, size=(9, 4, 6, 7), dtype=np.uint8)  # (B, C, h, w)
    got = vision.random_crop_codes(codes, pad=1, rng=np.random.default_rng(3))  # (C, B, h, w)
    want = vision.random_crop(codes.transpose(0, 2, 3, 1), pad=1, rng=np.random.default_rng(3))  # (B, h, w, C)
    assert got.shape == (4, 9, 6, 7) and got.flags["C_CONTIGUOUS"]
    assert np.array_equal(got, want.transpose(3, 0, 1, 2))


def _tiny_backbone(seed=0):
    return vision.Backbone(np.random.default_rng(seed), channels=(2, 3)).astype(np.float64)


def test_backbone_gradients_match_finite_differences():
    net = _tiny_backbone()
    x = nn.Tensor(np.random.default_rng(1).uniform(-0.5, 0.5, (2, 8, 8, 3)), requires_grad=True)
    assert nn.gradcheck(lambda x, *params: net(x), [x] + net.parameters())


def test_residual_block_gradient_includes_the_skip_path():
    # With the residual convs zeroed the block is relu(h): its gradient must still reach h.
    net = _tiny_backbone()
    net.res_b.W.data[...] = 0.0
    net.res_b.b.data[...] = 0.0
    x = nn.Tensor(np.random.default_rng(2).uniform(-0.5, 0.5, (1, 8, 8, 3)), requires_grad=True)
    net(x).sum().backward()
    assert np.abs(x.grad).sum() > 0
    assert nn.gradcheck(lambda x: net(x), [x])


def test_spatial_embedding_gradients_and_formula():
    rng = np.random.default_rng(0)
    emb = vision.SpatialEmbedding(channels=3, positions=5, num_features=2, rng=rng).astype(np.float64)
    x = nn.Tensor(rng.standard_normal((3, 4, 5)), requires_grad=True)  # (C, B, P)
    out = emb(x)
    assert out.shape == (4, 3 * 2)
    want = np.einsum("cbp,cpf->bcf", x.data, emb.K.data).reshape(4, 6)
    np.testing.assert_allclose(out.data, want, rtol=1e-12)
    assert nn.gradcheck(lambda x, K: emb(x), [x, emb.K])
    with pytest.raises(ValueError, match="expected input"):
        emb(nn.Tensor(np.zeros((4, 3, 5))))


def _frozen(seed=0, size=16):
    net = vision.Backbone(np.random.default_rng(seed), channels=(4, 6))
    return vision.FrozenBackbone(net, size, np.full(6, 0.5, np.float32), {"test": True})


def test_codes_roundtrip_within_quantisation_error():
    bb = _frozen()
    images = np.random.default_rng(0).integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    f = bb.features(images)  # (B, h, w, C)
    codes = bb.codes(images)
    assert f.shape == (3, 4, 4, 6) and codes.shape == (3, 6, 4, 4) and codes.dtype == np.uint8
    back = bb.decode(codes.transpose(1, 0, 2, 3)).transpose(1, 2, 3, 0)  # (B, h, w, C)
    np.testing.assert_allclose(back, np.minimum(f, 0.5), atol=0.5 / 255 / 2 + 1e-6)


def _space(bb, cams=("side", "wrist")):
    space = {c: Box(bb.code_shape, np.uint8, 0, 255) for c in cams}
    space["tcp_pose"] = Box((7,), np.float32, -np.inf, np.inf)
    return space


def test_encoder_trains_only_its_own_layers_and_accepts_images_or_codes():
    bb = _frozen()
    rng = np.random.default_rng(0)
    enc = vision.PixelEncoder(_space(bb), rng, backbone=bb, bottleneck_dim=16, proprio_dim=8)
    assert enc.feature_dim == enc.dim == 2 * 16 + 8
    backbone_ids = {id(p) for p in bb.net.parameters()}
    assert not backbone_ids & {id(p) for p in enc.parameters()}
    images = {c: rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8) for c in ("side", "wrist")}
    codes = {c: bb.codes(v) for c, v in images.items()}
    prop = {"tcp_pose": rng.standard_normal((5, 7)).astype(np.float32)}
    y_img, y_codes = enc({**images, **prop}), enc({**codes, **prop})
    assert y_img.shape == (5, enc.feature_dim)
    np.testing.assert_allclose(y_img.data, y_codes.data, atol=0.05)  # quantisation only
    (y_codes * y_codes).sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    assert all(p.grad is None for p in bb.net.parameters())
    one = enc.featurize({k: v[0] for k, v in {**codes, **prop}.items()})
    np.testing.assert_allclose(one, y_codes.data[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="expected images"):
        enc({"side": codes["side"][:, :, :2], "wrist": codes["wrist"], **prop})


def test_encoder_crops_obs_and_next_obs_independently():
    bb = _frozen()
    enc = vision.PixelEncoder(_space(bb), np.random.default_rng(0), backbone=bb, augment_rng=np.random.default_rng(1))
    rng = np.random.default_rng(2)
    obs = {c: bb.codes(rng.integers(0, 256, (8, 16, 16, 3), dtype=np.uint8)) for c in ("side", "wrist")}
    obs["tcp_pose"] = np.zeros((8, 7), np.float32)
    a, b = enc(obs).data, enc(obs).data
    assert not np.allclose(a, b), "two calls on the same batch should draw different crops"
    with enc.no_crop():
        np.testing.assert_array_equal(enc(obs).data, enc(obs).data)
    assert enc.augment_rng is not None
    np.testing.assert_allclose(enc.featurize({k: v[0] for k, v in obs.items()}),
                               enc.encode(obs, None).data[0], rtol=1e-5, atol=1e-6)


def test_weights_roundtrip(tmp_path):
    bb = _frozen()
    path = tmp_path / "bb.npz"
    vision.save_backbone(path, bb, provenance={"command": "test"})
    again = vision.load_backbone(path)
    images = np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    np.testing.assert_array_equal(again.features(images), bb.features(images))
    assert again.meta["provenance"] == {"command": "test"}
    odd = tmp_path / "backbone.weights"  # written to exactly this path, no ".npz" appended
    vision.save_backbone(odd, bb)
    assert odd.exists() and vision.load_backbone(odd).fingerprint() == bb.fingerprint()


def test_corrupt_or_mismatched_weights_give_a_clear_error(tmp_path):
    bb = _frozen()
    good = tmp_path / "good.npz"
    vision.save_backbone(good, bb)
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(good.read_bytes()[:200])  # truncated download
    with pytest.raises(ValueError, match="not a readable .npz"):
        vision.load_backbone(corrupt)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file at all")
    with pytest.raises(ValueError, match="not a readable .npz"):
        vision.load_backbone(garbage)
    with pytest.raises(ValueError, match="not found"):
        vision.load_backbone(tmp_path / "missing.npz")
    # Right format, wrong architecture: conv2 stored with other channel counts.
    with np.load(good, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["net/conv2.W"] = np.zeros((3, 3, 4, 7), np.float32)
    np.savez(tmp_path / "mismatch.npz", **arrays)
    with pytest.raises(ValueError, match="do not match the Backbone"):
        vision.load_backbone(tmp_path / "mismatch.npz")
    arrays = {k: v for k, v in arrays.items() if k != "meta"}
    np.savez(tmp_path / "nometa.npz", **arrays)
    with pytest.raises(ValueError, match="meta"):
        vision.load_backbone(tmp_path / "nometa.npz")



def test_read_npz_with_meta_names_the_file_and_the_problem(tmp_path):
    path = tmp_path / "w.npz"
    nn.write_npz(path, {"meta": np.array('{"format": "a"}'), "x": np.arange(3)})
    arrays, meta = vision.read_npz_with_meta(path, "test weights", "make new ones", expected_format="a")
    assert meta == {"format": "a"} and list(arrays) == ["x"]
    with pytest.raises(ValueError, match=r"test weights .*w.npz: format 'a', expected 'b'; make new ones"):
        vision.read_npz_with_meta(path, "test weights", "make new ones", expected_format="b")
    nn.write_npz(path, {"meta": np.array("[1, 2]")})
    with pytest.raises(ValueError, match="no valid 'meta' entry"):
        vision.read_npz_with_meta(path, "test weights", "make new ones")

def test_cached_features_env_replaces_images_by_codes():
    bb = _frozen()

    class FakeEnv:
        observation_space = {"wrist": Box((16, 16, 3), np.uint8, 0, 255),
                             "tcp_pose": Box((7,), np.float32, -np.inf, np.inf)}
        dt = 0.1

        def _obs(self):
            return {"wrist": np.full((16, 16, 3), 7, np.uint8), "tcp_pose": np.zeros(7, np.float32)}

        def reset(self, seed=None):
            return self._obs(), {"success": False}

        def step(self, action):
            return self._obs(), 0.0, False, False, {"success": False}

    env = vision.CachedFeaturesEnv(FakeEnv(), backbone=bb)
    assert env.observation_space["wrist"].shape == bb.code_shape and env.dt == 0.1
    obs, _ = env.reset(seed=0)
    assert obs["wrist"].shape == bb.code_shape and obs["wrist"].dtype == np.uint8
    np.testing.assert_array_equal(obs["wrist"], bb.codes(np.full((1, 16, 16, 3), 7, np.uint8))[0])
    assert env.last_images["wrist"].shape == (16, 16, 3)
    obs, *_ = env.step(np.zeros(3))
    assert env.observation_space["wrist"].contains(obs["wrist"])


def test_cached_features_env_refuses_images_of_the_wrong_size():
    bb = _frozen()

    class FakeEnv:
        observation_space = {"wrist": Box((32, 32, 3), np.uint8, 0, 255)}
    with pytest.raises(ValueError, match="image_size=16"):
        vision.CachedFeaturesEnv(FakeEnv(), backbone=bb)


def test_rlpd_agent_trains_the_encoder_through_the_critic_loss_only():
    from minihil import rlpd
    bb = _frozen()
    space = _space(bb)
    rng = np.random.default_rng(0)
    enc = vision.PixelEncoder(space, rng, backbone=bb, bottleneck_dim=16, proprio_dim=8,
                              augment_rng=np.random.default_rng(1))
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(16, 16), batch_size=8)
    agent = rlpd.RLPDAgent(enc.feature_dim, 3, cfg, rng, encoder=enc)
    B = agent.rows_per_update

    def obs():
        o = {c: bb.codes(rng.integers(0, 256, (B, 16, 16, 3), dtype=np.uint8)) for c in ("side", "wrist")}
        o["tcp_pose"] = rng.standard_normal((B, 7)).astype(np.float32)
        return o
    batch = {"obs": obs(), "next_obs": obs(), "action": rng.uniform(-1, 1, (B, 3)).astype(np.float32),
             "reward": (rng.random(B) < 0.5).astype(np.float32), "mask": np.ones(B, np.float32)}
    before = {k: v.copy() for k, v in enc.state_dict().items()}
    backbone_before = bb.net.state_dict()
    agent.update(batch)
    assert any(not np.array_equal(before[k], v) for k, v in enc.state_dict().items()), "encoder not trained"
    assert all(np.array_equal(backbone_before[k], v) for k, v in bb.net.state_dict().items()), "backbone changed"
    with enc.no_crop():
        a = agent.act({k: v[:1] for k, v in batch["obs"].items()}, None, True)
    assert a.shape == (1, 3) and np.all(np.abs(a) <= 1)


def test_pretrain_command_smoke(tmp_path):
    import subprocess
    import sys
    out = tmp_path / "bb.npz"
    cmd = [sys.executable, "-m", "minihil.pretrain", "--expert-episodes", "1", "--random-episodes", "0",
           "--steps", "2", "--batch-size", "8", "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    bb = vision.load_backbone(out)
    assert bb.meta["provenance"]["config"]["steps"] == 2 and (tmp_path / "bb.json").exists()
    assert bb.codes(np.zeros((1, 64, 64, 3), np.uint8)).shape == (1,) + bb.code_shape
