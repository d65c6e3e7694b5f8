"""Fuzz suite, files: damaged versions of every file minihil loads (empty, truncated at seeded
random points, flipped bytes, NaN/inf weights, wrong dtypes, a header claiming an absurd shape,
pickled objects, missing or ill-typed metadata), each of which must be refused with a ValueError
that names the file (TypeError for a path that is not a path). See tests/test_fuzz.py for the
code boundaries and the count.
"""
import json
import os
import sys
import zipfile

import numpy as np

from minihil import bc, buffers, nn, reward, rlpd, vision
from minihil.spaces import Box

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_fuzz import _case, _check, _rng  # noqa: E402  (one case format for both files)


# ========================================= weight loaders ======================================

def _npy_bytes(shape, dtype, payload):
    """An .npy member whose header claims shape/dtype, followed by payload bytes (maybe fewer)."""
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                               "fortran_order": False, "shape": shape})
    return buf.getvalue() + payload


def damaged_files(good, tmp, rng, arrays):
    """(label, path, expected exception) for damaged versions of the file ``good``; ``arrays`` is
    its content (so that poisoned copies keep every other entry)."""
    raw = open(good, "rb").read()
    out = []

    def write(name, data):
        path = os.path.join(tmp, name)
        with open(path, "wb") as f:
            f.write(data)
        return path
    out.append(("empty file", write("empty.npz", b""), ValueError))
    out.append(("random bytes", write("random.npz", rng.bytes(300)), ValueError))
    out.append(("a text file", write("text.npz", b"not a zip\n" * 20), ValueError))
    out.append(("missing file", os.path.join(tmp, "does_not_exist.npz"), ValueError))
    out.append(("a directory", tmp, ValueError))
    for cut in sorted(set(rng.integers(1, len(raw) - 1, 12).tolist())) + [len(raw) - 1, 30]:
        out.append((f"truncated at {cut} of {len(raw)} bytes", write(f"cut{cut}.npz", raw[:cut]), ValueError))
    for k in range(4):   # flipped bytes inside the archive
        b = bytearray(raw)
        for i in rng.integers(0, len(b), 8):
            b[i] ^= 0xFF
        out.append((f"8 bytes flipped (#{k})", write(f"flip{k}.npz", bytes(b)), ValueError))
    name = next(k for k, v in arrays.items() if v.dtype.kind == "f" and v.size)
    for bad, label in [(np.nan, "NaN"), (np.inf, "inf"), (-np.inf, "-inf")]:
        poisoned = dict(arrays)
        poisoned[name] = arrays[name].copy()
        poisoned[name].flat[rng.integers(poisoned[name].size)] = bad
        path = os.path.join(tmp, f"poison_{label}.npz")
        nn.write_npz(path, poisoned)
        out.append((f"a {label} weight in {name}", path, ValueError))
    for dtype, label in [(np.complex64, "complex"), ("U3", "text")]:
        wrong = dict(arrays)
        wrong[name] = np.zeros(arrays[name].shape, dtype)
        path = os.path.join(tmp, f"dtype_{label}.npz")
        nn.write_npz(path, wrong)
        out.append((f"{name} as {label}", path, ValueError))
    # a header claiming an absurd shape (3 TiB) in a small file: refused before allocating
    with zipfile.ZipFile(os.path.join(tmp, "absurd.npz"), "w") as z:
        for k, v in arrays.items():
            if k == name:
                z.writestr(k + ".npy", _npy_bytes((2**40, 3), np.float32, b"\0" * 64))
            else:
                z.writestr(k + ".npy", _npy_bytes(v.shape, v.dtype, v.tobytes()))
    out.append(("a header claiming shape (2**40, 3)", os.path.join(tmp, "absurd.npz"), ValueError))
    with zipfile.ZipFile(os.path.join(tmp, "object.npz"), "w") as z:   # a pickled object array
        for k, v in arrays.items():
            import io
            buf = io.BytesIO()
            np.save(buf, np.array([{"x": 1}], dtype=object) if k == name else v, allow_pickle=True)
            z.writestr(k + ".npy", buf.getvalue())
    out.append(("an object (pickle) array", os.path.join(tmp, "object.npz"), ValueError))
    with zipfile.ZipFile(os.path.join(tmp, "notnpy.npz"), "w") as z:
        z.writestr("readme.txt", "hello")
    out.append(("a zip without arrays", os.path.join(tmp, "notnpy.npz"), ValueError))
    return out


def _loader_cases(kind, good, load, tmp_path, rng, none_is_default=False):
    tmp = str(tmp_path / kind)
    os.makedirs(tmp)
    arrays = nn.read_npz(good)
    cases = []
    for label, path, exc in damaged_files(good, tmp, rng, arrays):
        # the message must name the file (its path or, for the folder, its name)
        cases.append(_case(f"{kind}: {label}", lambda p=path: load(p), exc, _re_path(path)))
    for path in [3, ["a.npz"], b"\xff".decode("latin-1").encode(), 2.5] + ([] if none_is_default else [None]):
        cases.append(_case(f"{kind}: path {path!r}", lambda p=path: load(p), (TypeError, ValueError)))
    return cases


def _re_path(path):
    import re
    return re.escape(os.fspath(path))


def _small_backbone():
    net = vision.Backbone(np.random.default_rng(0), channels=(4, 8))
    return vision.FrozenBackbone(net, 16, np.ones(8, np.float32))


def test_nn_load_refuses_damaged_files(tmp_path, record_property):
    good = str(tmp_path / "net.npz")
    nn.save(good, nn.MLP([3, 8, 2], _rng()))
    cases = _loader_cases("nn.load", good, lambda p: nn.load(p, nn.MLP([3, 8, 2], _rng())), tmp_path, _rng())
    other = str(tmp_path / "other.npz")
    nn.save(other, nn.MLP([3, 9, 2], _rng()))
    cases.append(_case("nn.load: another architecture", lambda: nn.load(other, nn.MLP([3, 8, 2], _rng())),
                       ValueError, "shape"))
    cases.append(_case("nn.load: module None", lambda: nn.load(good, None), TypeError, "module"))
    _check(cases, record_property)


def test_backbone_loader_refuses_damaged_files(tmp_path, record_property):
    good = str(tmp_path / "backbone.npz")
    vision.save_backbone(good, _small_backbone())
    _check(_loader_cases("load_backbone", good, vision.load_backbone, tmp_path, _rng(), none_is_default=True),
           record_property)


def test_backbone_loader_refuses_bad_metadata(tmp_path, record_property):
    good = str(tmp_path / "backbone.npz")
    vision.save_backbone(good, _small_backbone())
    arrays = nn.read_npz(good)
    meta = json.loads(str(arrays["meta"]))
    cases = []
    for key, value in [("channels", None), ("channels", [4]), ("channels", [4, 8, 2]), ("channels", "48"),
                       ("channels", [4, 2**20]), ("channels", [4, 8.0]), ("channels", [0, 8]), ("image_size", None),
                       ("image_size", "16"), ("image_size", 10**9), ("image_size", 15), ("image_size", 16.0),
                       ("image_size", True), ("format", "other"), ("version", 99)]:
        path = str(tmp_path / f"meta_{len(cases)}.npz")
        nn.write_npz(path, dict(arrays, meta=np.array(json.dumps(dict(meta, **{key: value})))))
        cases.append(_case(f"backbone meta {key}={value!r}", lambda p=path: vision.load_backbone(p), ValueError,
                           _re_path(path)))
    for key in ("channels", "image_size", "format", "version"):
        path = str(tmp_path / f"nokey_{key}.npz")
        nn.write_npz(path, dict(arrays, meta=np.array(json.dumps({k: v for k, v in meta.items() if k != key}))))
        cases.append(_case(f"backbone meta without {key!r}", lambda p=path: vision.load_backbone(p), ValueError,
                           _re_path(path)))
    _check(cases, record_property)


def test_classifier_loader_refuses_damaged_files_and_metadata(tmp_path, record_property):
    bb = _small_backbone()
    clf = reward.RewardClassifier(("wrist",), _rng(), backbone=bb, hidden=8, bottleneck_dim=8)
    good = str(tmp_path / "clf.npz")
    reward.save_classifier(good, clf)
    load = lambda p: reward.load_classifier(p, backbone=bb)   # noqa: E731
    cases = _loader_cases("load_classifier", good, load, tmp_path, _rng())
    arrays = nn.read_npz(good)
    meta = json.loads(str(arrays["meta"]))
    for key, value in [("views", None), ("views", []), ("views", "wrist"), ("views", [1]), ("hidden", None),
                       ("hidden", 0), ("hidden", 10**9), ("hidden", "8"), ("hidden", 8.5), ("threshold", 1.5),
                       ("threshold", None), ("threshold", "0.7"), ("bottleneck_dim", -1), ("bottleneck_dim", True)]:
        bad = dict(meta, **{key: value})
        path = str(tmp_path / f"meta_{key}_{len(cases)}.npz")
        nn.write_npz(path, dict(arrays, meta=np.array(json.dumps(bad))))
        cases.append(_case(f"classifier meta {key}={value!r}", lambda p=path: load(p), ValueError, key))
    for key in ("views", "hidden", "threshold", "bottleneck_dim", "backbone_fingerprint", "format"):
        bad = {k: v for k, v in meta.items() if k != key}
        path = str(tmp_path / f"nokey_{key}.npz")
        nn.write_npz(path, dict(arrays, meta=np.array(json.dumps(bad))))
        cases.append(_case(f"classifier meta without {key!r}", lambda p=path: load(p), ValueError, _re_path(path)))
    cases.append(_case("load_classifier(None)", lambda: reward.load_classifier(None, backbone=bb), TypeError, "task"))
    _check(cases, record_property)


def test_buffer_bc_and_rlpd_loaders_refuse_damaged_files(tmp_path, record_property):
    space = {"x": Box((3,), np.float32, -1, 1)}
    buf = buffers.ReplayBuffer(10, space, 2)
    for i in range(4):
        buf.add({"x": np.full(3, i, np.float32)}, np.zeros(2), 0.0, {"x": np.ones(3, np.float32)}, 1.0, 0.0)
    good_buf = str(tmp_path / "buffer.npz")
    buf.save(good_buf)
    cases = _loader_cases("ReplayBuffer.load", good_buf, lambda p: buffers.ReplayBuffer(10, space, 2).load(p),
                          tmp_path, _rng())
    policy = bc.BCPolicy(3, 2, bc.BCConfig(hidden_dims=(4,)), _rng())
    good_bc = str(tmp_path / "bc.npz")
    policy.save(good_bc)
    cases += _loader_cases("BCPolicy.load", good_bc, bc.BCPolicy.load, tmp_path, _rng())
    config = rlpd.RLPDConfig(num_qs=2, hidden_dims=(4,))
    agent = rlpd.RLPDAgent(3, 2, config, _rng())
    good_rl = str(tmp_path / "agent.npz")
    agent.save(good_rl)
    cases += _loader_cases("RLPDAgent.load", good_rl, lambda p: rlpd.RLPDAgent(3, 2, config, _rng()).load(p),
                           tmp_path, _rng())
    _check(cases, record_property)
