"""Replay buffers: next_obs across episode ends and wraparound, symmetric sampling, files, bad input."""
import threading

import numpy as np
import pytest

from minihil.buffers import ReplayBuffer, sample_symmetric
from minihil.spaces import Box

SPACE = {"state": Box((3,), np.float32, -np.inf, np.inf), "image": Box((4, 4, 3), np.uint8, 0, 255)}
A = 2
ID_SCALE = 1e-6  # actions carry the observation id too, scaled into the action range [-1, 1]


def make_obs(t):
    """A distinct observation for every integer t (so every frame can be identified)."""
    return {"state": np.array([t, -t, 0.5 * t], np.float32),
            "image": np.full((4, 4, 3), t % 256, np.uint8)}


def fill(buf, episode_lengths, start=0, terminal=True):
    """Add episodes of the given lengths; observation ids count up, +1000 at every reset.
    Returns the list of (obs id, next obs id, mask, done) added."""
    added, t = [], start
    for L in episode_lengths:
        t += 1000  # reset: a fresh observation never seen before
        for step in range(L):
            last = step == L - 1
            mask = 0.0 if (last and terminal) else 1.0
            buf.add(make_obs(t), np.full(A, t * ID_SCALE, np.float32), float(t), make_obs(t + 1), mask, float(last))
            added.append((t, t + 1, mask, float(last)))
            t += 1
    return added


def ids(batch_obs):
    return batch_obs["state"][:, 0].astype(np.int64)


def check_consistent(buf, rng, n=500):
    """Every sampled row: next_obs is obs + 1 (our numbering), action/reward match obs."""
    b = buf.sample(n, rng)
    o, o2 = ids(b["obs"]), ids(b["next_obs"])
    np.testing.assert_array_equal(o2, o + 1)
    np.testing.assert_array_equal(np.rint(b["action"][:, 0] / ID_SCALE).astype(np.int64), o)
    np.testing.assert_array_equal(b["reward"].astype(np.int64), o)
    np.testing.assert_array_equal(b["next_obs"]["image"][:, 0, 0, 0], (o + 1) % 256)
    assert b["obs"]["image"].dtype == np.uint8 and b["obs"]["state"].dtype == np.float32
    return b


def test_next_obs_is_right_across_episode_boundaries():
    buf = ReplayBuffer(100, SPACE, A)
    added = fill(buf, [3, 1, 5, 2])
    assert len(buf) == len(added) == 11
    got = buf.transitions()
    np.testing.assert_array_equal(ids(got["obs"]), [a[0] for a in added])
    np.testing.assert_array_equal(ids(got["next_obs"]), [a[1] for a in added])
    np.testing.assert_array_equal(got["mask"], [a[2] for a in added])
    np.testing.assert_array_equal(got["done"], [a[3] for a in added])
    # Frames are shared within an episode: 11 transitions in 4 episodes use 11 + 4 frames.
    assert buf._frame_head == 15
    check_consistent(buf, np.random.default_rng(0))


def test_frames_are_not_shared_when_obs_differs_from_last_next_obs():
    """The sharing check is on the data: a gap in the stream must not reuse the old frame."""
    buf = ReplayBuffer(10, SPACE, A)
    buf.add(make_obs(1), np.zeros(A), 0.0, make_obs(2), 1.0, 0.0)
    buf.add(make_obs(7), np.zeros(A), 0.0, make_obs(8), 1.0, 0.0)  # not 2: a new segment
    got = buf.transitions()
    np.testing.assert_array_equal(ids(got["obs"]), [1, 7])
    np.testing.assert_array_equal(ids(got["next_obs"]), [2, 8])


def test_ring_wraparound_keeps_newest_and_next_obs_right():
    buf = ReplayBuffer(7, SPACE, A)  # frame ring of 7 + 1 + 2 = 10
    rng = np.random.default_rng(1)
    lengths = [3, 4, 1, 6, 2, 5, 3, 1, 1, 4]
    added = fill(buf, lengths)
    got = buf.transitions()
    n = len(buf)
    assert 1 <= n <= 7
    # FIFO: the live transitions are exactly the newest n added, oldest first.
    np.testing.assert_array_equal(ids(got["obs"]), [a[0] for a in added[-n:]])
    np.testing.assert_array_equal(ids(got["next_obs"]), [a[1] for a in added[-n:]])
    np.testing.assert_array_equal(got["mask"], [a[2] for a in added[-n:]])
    check_consistent(buf, rng)


def test_long_episodes_fill_capacity_exactly():
    buf = ReplayBuffer(50, SPACE, A)
    added = fill(buf, [30, 40, 25], terminal=False)  # time limits: mask stays 1 at the end
    assert len(buf) == 50
    got = buf.transitions()
    np.testing.assert_array_equal(ids(got["obs"]), [a[0] for a in added[-50:]])
    assert np.all(got["mask"] == 1.0) and got["done"].sum() == 2  # two episode ends in the last 50
    check_consistent(buf, np.random.default_rng(2))


def test_images_are_stored_as_uint8_and_bytes_per_transition():
    buf = ReplayBuffer(1000, SPACE, A)
    assert buf._frames["image"].dtype == np.uint8
    # One uint8 image (48 B) + one float32 state (12 B) per frame, 1.25 frames per transition,
    # plus indices (16 B) and action/reward/mask/done (8 + 12 B): well under two copies.
    frame = 48 + 12
    assert buf.nbytes_per_transition < 2 * frame + 36
    assert buf.nbytes_per_transition > frame


def test_save_load_round_trip(tmp_path):
    buf = ReplayBuffer(9, SPACE, A)
    fill(buf, [4, 3, 5])  # wraps
    path = tmp_path / "buf.npz"
    buf.save(path)
    other = ReplayBuffer(9, SPACE, A)
    other.load(path)
    a, b = buf.transitions(), other.transitions()
    for field in ("obs", "next_obs"):
        for k in SPACE:
            np.testing.assert_array_equal(a[field][k], b[field][k])
    for field in ("action", "reward", "mask", "done"):
        np.testing.assert_array_equal(a[field], b[field])
    # Adding after loading continues the same episode: the next frame is shared again.
    last = ids(b["next_obs"])[-1]
    other.add(make_obs(last), np.full(A, last * ID_SCALE, np.float32), float(last), make_obs(last + 1), 1.0, 0.0)
    np.testing.assert_array_equal(ids(other.transitions()["next_obs"])[-1], last + 1)
    check_consistent(other, np.random.default_rng(3))
    # The file holds no pickled objects.
    with np.load(path, allow_pickle=False) as f:
        assert all(f[k].dtype != object for k in f.files)


def test_load_rejects_mismatched_buffer(tmp_path):
    buf = ReplayBuffer(9, SPACE, A)
    fill(buf, [4])
    path = tmp_path / "buf.npz"
    buf.save(path)
    wrong = ReplayBuffer(9, {"state": SPACE["state"]}, A)
    with pytest.raises(ValueError, match="keys"):
        wrong.load(path)
    small = ReplayBuffer(2, SPACE, A)
    with pytest.raises(ValueError, match="capacity"):
        small.load(path)
    assert len(small) == 0


def test_save_writes_exactly_the_given_path(tmp_path):
    buf = ReplayBuffer(9, SPACE, A)
    fill(buf, [4])
    buf.save(tmp_path / "buf")              # no ".npz" appended
    other = ReplayBuffer(9, SPACE, A)
    other.load(tmp_path / "buf")
    assert len(other) == len(buf)


def test_load_rejects_a_damaged_file_and_changes_nothing(tmp_path):
    buf = ReplayBuffer(9, SPACE, A)
    fill(buf, [4])
    buf.save(tmp_path / "buf.npz")
    with np.load(tmp_path / "buf.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    target = ReplayBuffer(9, SPACE, A)
    fill(target, [3], start=500)
    before = target.transitions()
    for name, value in (("frames/image", arrays["frames/image"][:, :2]),       # wrong frame shape
                        ("next_idx", arrays["next_idx"] + 100),                 # points past the frames
                        ("reward", arrays["reward"][:-1])):                     # wrong length
        np.savez(tmp_path / "bad.npz", **{**arrays, name: value})
        with pytest.raises(ValueError, match=name):
            target.load(tmp_path / "bad.npz")
        after = target.transitions()
        np.testing.assert_array_equal(after["action"], before["action"])
        np.testing.assert_array_equal(after["next_obs"]["image"], before["next_obs"]["image"])


@pytest.mark.parametrize("version", [10**12, "abc", None, 0, True, 1.0])
def test_load_refuses_a_format_version_it_does_not_read(tmp_path, version):
    import json
    buf = ReplayBuffer(9, SPACE, A)
    fill(buf, [4])
    buf.save(tmp_path / "buf.npz")
    with np.load(tmp_path / "buf.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["meta"].reshape(-1)[0]))
    meta["version"] = version
    np.savez(tmp_path / "bad.npz", **{**arrays, "meta": np.array(json.dumps(meta))})
    with pytest.raises(ValueError, match="format version"):
        ReplayBuffer(9, SPACE, A).load(tmp_path / "bad.npz")


@pytest.mark.parametrize("bad, match", [
    (dict(obs={"state": np.zeros(3, np.float32)}), "keys"),
    (dict(obs={"state": np.zeros(4, np.float32), "image": np.zeros((4, 4, 3), np.uint8)}), "shape"),
    (dict(obs={"state": np.zeros(3, np.float32), "image": np.zeros((4, 4, 3), np.float32)}), "dtype"),
    (dict(obs={"state": np.array([0, np.nan, 0], np.float32), "image": np.zeros((4, 4, 3), np.uint8)}), "NaN"),
    (dict(action=np.zeros(3)), "action"),
    (dict(action=np.array([0.0, np.inf])), "action"),
    (dict(reward=np.nan), "reward"),
    (dict(mask=0.5), "mask"),
    (dict(done=np.zeros(2)), "done"),
])
def test_bad_input_raises_and_stores_nothing(bad, match):
    buf = ReplayBuffer(5, SPACE, A)
    good = dict(obs=make_obs(1), action=np.zeros(A), reward=0.0, next_obs=make_obs(2), mask=1.0, done=0.0)
    with pytest.raises(ValueError, match=match):
        buf.add(**{**good, **bad})
    assert len(buf) == 0
    buf.add(**good)
    assert len(buf) == 1


def test_add_batch_matches_single_adds_and_checks_all_rows_first():
    one, many = ReplayBuffer(20, SPACE, A), ReplayBuffer(20, SPACE, A)
    fill(one, [3, 2])
    rows = one.transitions()
    many.add_batch(rows["obs"], rows["action"], rows["reward"], rows["next_obs"], rows["mask"], rows["done"])
    np.testing.assert_array_equal(ids(many.transitions()["next_obs"]), ids(rows["next_obs"]))
    assert many._frame_head == one._frame_head  # the same frames were shared
    rows["reward"][-1] = np.nan
    with pytest.raises(ValueError, match="reward"):
        many.add_batch(rows["obs"], rows["action"], rows["reward"], rows["next_obs"], rows["mask"], rows["done"])
    assert len(many) == 5


def test_sample_is_deterministic_given_the_generator():
    buf = ReplayBuffer(30, SPACE, A)
    fill(buf, [10, 10])
    a = buf.sample(16, np.random.default_rng(5))
    b = buf.sample(16, np.random.default_rng(5))
    np.testing.assert_array_equal(a["action"], b["action"])
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, SPACE, A).sample(1, np.random.default_rng(0))


def test_symmetric_sampling_takes_exactly_half_from_each():
    demo, rl = ReplayBuffer(50, SPACE, A), ReplayBuffer(50, SPACE, A)
    fill(demo, [5, 5], start=0)          # ids around 1000-2010
    fill(rl, [5, 5], start=100_000)      # ids above 101000
    batch = sample_symmetric(demo, rl, 64, np.random.default_rng(0))
    from_rl = ids(batch["obs"]) > 50_000
    assert batch["from_demo"].sum() == 32 and from_rl.sum() == 32
    np.testing.assert_array_equal(batch["from_demo"], ~from_rl)
    np.testing.assert_array_equal(ids(batch["next_obs"]), ids(batch["obs"]) + 1)
    with pytest.raises(ValueError, match="even"):
        sample_symmetric(demo, rl, 63, np.random.default_rng(0))
    with pytest.raises(ValueError, match="empty"):
        sample_symmetric(demo, ReplayBuffer(5, SPACE, A), 8, np.random.default_rng(0))


def test_concurrent_add_and_sample_stay_consistent():
    """The actor thread adds while the learner samples: every sample must be a whole transition."""
    buf = ReplayBuffer(64, SPACE, A)
    fill(buf, [4])
    errors = []

    def learner():
        rng = np.random.default_rng(0)
        try:
            for _ in range(200):
                check_consistent(buf, rng, n=32)
        except AssertionError as e:  # pragma: no cover - only on a race
            errors.append(e)

    thread = threading.Thread(target=learner)
    thread.start()
    fill(buf, [7] * 60, start=10_000)
    thread.join()
    assert not errors, errors[0]
