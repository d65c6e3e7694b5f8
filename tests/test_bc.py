"""BC: fits demonstrations of a toy problem, takes every input form, saves and loads, bad input."""
import numpy as np
import pytest

from minihil import bc
from minihil.buffers import ReplayBuffer
from minihil.spaces import Box


def toy_demos(rng, n=512):
    """An expert whose action is a smooth function of the state: a = tanh(W s)."""
    W = np.array([[1.0, -0.5, 0.3], [0.2, 0.8, -1.0]])
    x = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    return x, np.tanh(x @ W.T).astype(np.float32)


SMALL = bc.BCConfig(hidden_dims=(64, 64), lr=3e-3, batch_size=64, steps=400)


def test_bc_fits_the_demonstrations_of_a_toy_problem():
    rng = np.random.default_rng(0)
    x, a = toy_demos(rng)
    policy = bc.train_bc(x, a, config=SMALL, rng=np.random.default_rng(1))
    before = np.mean((bc.BCPolicy(3, 2, SMALL, np.random.default_rng(1)).act(x) - a) ** 2)
    after = np.mean((policy.act(x) - a) ** 2)
    assert after < 0.01 and after < 0.05 * before, (before, after)
    held_out, target = toy_demos(np.random.default_rng(5), n=64)
    assert np.mean((policy.act(held_out) - target) ** 2) < 0.02
    assert len(policy.losses) == 400 and policy.losses[-1] < policy.losses[0]
    single = policy.act(x[0])
    assert single.shape == (2,) and np.all(np.abs(single) <= 1)


def test_bc_takes_a_replay_buffer_with_dict_observations():
    space = {"tcp_pose": Box((3,), np.float32, -1, 1), "image": Box((2, 2, 3), np.uint8, 0, 255)}
    buf = ReplayBuffer(600, space, 2)
    x, a = toy_demos(np.random.default_rng(0), n=300)
    img = np.zeros((2, 2, 3), np.uint8)
    for i in range(len(x)):
        nxt = x[i + 1] if i + 1 < len(x) else x[i]
        buf.add({"tcp_pose": x[i], "image": img}, a[i], 0.0, {"tcp_pose": nxt, "image": img}, 1.0, 0.0)
    policy = bc.train_bc(buf, obs_keys=["tcp_pose"], config=SMALL, rng=np.random.default_rng(1))
    assert np.mean((policy.act({"tcp_pose": x, "image": np.zeros((300, 2, 2, 3), np.uint8)}) - a) ** 2) < 0.02
    same = bc.train_bc({"obs": {"tcp_pose": x}, "action": a}, obs_keys=["tcp_pose"], config=SMALL,
                       rng=np.random.default_rng(1))
    assert same.act(x[:4]).shape == (4, 2)


def test_same_seed_same_policy_and_save_load_round_trip(tmp_path):
    x, a = toy_demos(np.random.default_rng(0), n=64)
    p1 = bc.train_bc(x, a, steps=20, config=SMALL, rng=np.random.default_rng(3))
    p2 = bc.train_bc(x, a, steps=20, config=SMALL, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(p1.act(x), p2.act(x))
    path = tmp_path / "bc.npz"
    p1.save(path)
    p3 = bc.BCPolicy.load(path)
    np.testing.assert_array_equal(p1.act(x), p3.act(x))
    with pytest.raises(ValueError, match="dims"):
        bc.BCPolicy(4, 2, SMALL, np.random.default_rng(0)).load_state_dict(p1.state_dict())
    p1.save(tmp_path / "policy")  # exactly this path: no ".npz" appended
    np.testing.assert_array_equal(p1.act(x), bc.BCPolicy.load(tmp_path / "policy").act(x))


@pytest.mark.parametrize("x, a, match", [
    (np.zeros((5, 3)), np.zeros((4, 2)), "N > 0"),
    (np.zeros((5, 3)), np.full((5, 2), 2.0), r"\[-1, 1\]"),
    (np.full((5, 3), np.nan), np.zeros((5, 2)), "NaN"),
    ({"tcp_pose": np.zeros((5, 3))}, np.zeros((5, 2)), "obs_keys"),
])
def test_bad_demonstrations_raise_value_error(x, a, match):
    with pytest.raises(ValueError, match=match):
        bc.train_bc(x, a, config=SMALL, rng=np.random.default_rng(0))


def _tiny_pixel_setup(rng):
    """A tiny frozen backbone and an encoder over one 16x16 camera: BC must learn from the image
    which way to move (a bright square on the left: +0.5, on the right: -0.5)."""
    from minihil import vision
    net = vision.Backbone(np.random.default_rng(0), channels=(4, 8))
    bb = vision.FrozenBackbone(net, 16, np.ones(8, np.float32))
    space = {"wrist": Box((16, 16, 3), np.uint8, 0, 255)}
    images = rng.integers(60, 120, (256, 16, 16, 3), dtype=np.uint8)
    left = rng.random(256) < 0.5
    images[left, 5:11, 1:7] = 250
    images[~left, 5:11, 9:15] = 250
    actions = np.where(left, 0.5, -0.5).astype(np.float32)[:, None]  # (N, 1)
    encoder = vision.PixelEncoder(space, np.random.default_rng(1), backbone=bb, bottleneck_dim=32, proprio=())
    return images, actions, encoder


def test_bc_from_pixels_trains_its_encoder_and_saves_it(tmp_path):
    rng = np.random.default_rng(0)
    images, actions, encoder = _tiny_pixel_setup(rng)
    before = {k: v.copy() for k, v in encoder.state_dict().items()}
    cfg = bc.BCConfig(hidden_dims=(32, 32), lr=3e-3, batch_size=32, steps=150)
    policy = bc.train_bc({"wrist": images}, actions, config=cfg, rng=np.random.default_rng(2),
                         encoder=encoder, crop_rng=np.random.default_rng(3))
    assert np.mean(policy.losses[-10:]) < 0.2 * np.mean(policy.losses[:10])
    assert any(not np.array_equal(before[k], v) for k, v in encoder.state_dict().items())  # trained too
    pred = policy.act({"wrist": images})
    assert pred.shape == (256, 1) and np.mean(np.sign(pred) == np.sign(actions)) > 0.95
    policy.save(tmp_path / "p.npz")
    _, _, other_encoder = _tiny_pixel_setup(np.random.default_rng(5))
    again = bc.BCPolicy.load(tmp_path / "p.npz", encoder=other_encoder)
    np.testing.assert_array_equal(again.act({"wrist": images}), pred)
    with pytest.raises(ValueError, match="encoder"):
        bc.BCPolicy.load(tmp_path / "p.npz")
    with pytest.raises(ValueError, match="lack"):
        bc.train_bc({"side": images}, actions, config=cfg, rng=np.random.default_rng(2), encoder=encoder)
