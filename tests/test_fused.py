"""fused.layer_norm_mlp (a whole LayerNorm MLP, or ensemble of them, as one node) against finite
differences, against the composition of the unfused nodes, and its C path (kernels.c, with the
1-unit output layer inside the LayerNorm pass) against its NumPy path."""
import numpy as np
import pytest

from minihil import autodiff as ad
from minihil import kernels, nn, optim
from minihil.fused import layer_norm_mlp


def T(shape, seed, low=None, high=None, dtype=np.float64, grad=True):
    rng = np.random.default_rng(seed)
    data = rng.standard_normal(shape) if low is None else rng.uniform(low, high, shape)
    return nn.Tensor(data.astype(dtype), requires_grad=grad)


def P(shape, seed, low=None, high=None, dtype=np.float64):
    """A Parameter (its gradient goes into its own buffer, as the networks' weights do)."""
    return nn.Parameter(T(shape, seed, low, high, dtype).data)


def layers(E, sizes, seed, dtype=np.float64, bias=(True, True, True)):
    """hidden [(W, b, gamma, beta, eps)] and out (W, b) for sizes [in, h1, ..., out]."""
    lead = (E,) if E else ()
    vec = (lambda D: (E, 1, D)) if E else (lambda D: (D,))
    hidden = []
    for l, (k, D) in enumerate(zip(sizes[:-2], sizes[1:-1])):
        b = P(vec(D), seed + 10 * l + 1, dtype=dtype) if bias[l] else None
        hidden.append((P(lead + (k, D), seed + 10 * l, dtype=dtype), b, P(vec(D), seed + 10 * l + 2, 0.5, 1.5, dtype=dtype),
                       P(vec(D), seed + 10 * l + 3, dtype=dtype), 1e-5))
    out = (P(lead + (sizes[-2], sizes[-1]), seed + 100, dtype=dtype), P(vec(sizes[-1]), seed + 101, dtype=dtype))
    return hidden, out


def flat(hidden, out):
    return [t for h in hidden for t in h[:4] if t is not None] + [t for t in out if t is not None]


def rebuild(hidden, out, tensors):
    """hidden and out with their tensors replaced, in flat() order."""
    it = iter(tensors)
    new_hidden = [tuple(next(it) if t is not None else None for t in h[:4]) + (h[4],) for h in hidden]
    return new_hidden, tuple(next(it) if t is not None else None for t in out)


def unfused(x, hidden, out, activation):
    act = {"tanh": ad.tanh, "relu": ad.relu}[activation]
    for W, b, g, be, eps in hidden:
        x = act(ad.layer_norm(ad.linear(x, W, b), g, be, eps))
    return ad.linear(x, *out)


CASES = [  # (ensemble size or None, input shape, sizes, hidden biases)
    (None, (4, 5), [5, 6, 3], (True,)),
    (None, (2, 3, 5), [5, 6, 7, 2], (True, False)),
    (3, (4, 5), [5, 6, 7, 1], (True, True)),
    (3, (3, 4, 5), [5, 6, 1], (False,)),
    (2, (4, 5), [5, 6, 4], (True,)),
]


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("E,sx,sizes,bias", CASES)
def test_layer_norm_mlp_gradcheck_and_equals_the_unfused_nodes(E, sx, sizes, bias, activation):
    hidden, out = layers(E, sizes, 7, bias=bias)
    x = T(sx, 1, 0.2, 1.0) if activation == "relu" else T(sx, 1)  # relu: keep away from its kink
    params = flat(hidden, out)

    def fused_fn(x, *ps):
        return layer_norm_mlp(x, *rebuild(hidden, out, ps), activation=activation)

    def plain_fn(x, *ps):
        return unfused(x, *rebuild(hidden, out, ps), activation)

    assert ad.gradcheck(fused_fn, [x] + params)
    w = np.random.default_rng(0).standard_normal(np.shape(plain_fn(x, *params).data))
    results = []
    for fn in (fused_fn, plain_fn):
        for t in [x] + params:
            t.grad = None
        y = fn(x, *params)
        y.backward(w)
        results.append([y.data.copy()] + [t.grad.copy() for t in [x] + params])
    for k, (a, c) in enumerate(zip(*results)):
        np.testing.assert_allclose(a, c, rtol=1e-10, atol=1e-12, err_msg=f"output {k}")


@pytest.mark.parametrize("E", [None, 3])
def test_concatenated_input_gets_gradients_only_into_the_parts_that_need_them(E):
    hidden, out = layers(E, [5, 6, 7, 1], 3)
    a, b = T((4, 3), 1, grad=False), T((4, 2), 2)
    params = flat(hidden, out)
    for p in params:
        p.requires_grad = False  # as the actor step freezes the critics

    def fn(b):
        return layer_norm_mlp(ad.concat([a, b], axis=-1), hidden, out, activation="tanh")
    assert ad.gradcheck(fn, [b])
    w = np.random.default_rng(0).standard_normal(fn(b).shape)
    grads = []
    for f in (fn, lambda b: unfused(ad.concat([a, b], axis=-1), hidden, out, "tanh")):
        b.grad = None
        f(b).backward(w)
        grads.append(b.grad.copy())
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-10, atol=1e-12)
    assert a.grad is None and all(p.grad is None for p in params)
    # the concatenation used twice (by the node and by a sum): both gradients arrive
    b.grad = None
    x = ad.concat([a, b], axis=-1)
    (layer_norm_mlp(x, hidden, out, activation="tanh") * w).sum().__add__(x.sum()).backward()
    np.testing.assert_allclose(b.grad, grads[0] + 1.0, rtol=1e-10, atol=1e-12)


def test_gradients_accumulate_into_parameters_that_already_have_one():
    hidden, out = layers(2, [5, 6, 1], 4)
    x, params = T((4, 5), 1), flat(hidden, out)
    layer_norm_mlp(x, hidden, out).sum().backward()
    once = [p.grad.copy() for p in [x] + params]
    layer_norm_mlp(x, hidden, out).sum().backward()
    for a, p in zip(once, [x] + params):
        np.testing.assert_allclose(p.grad, 2 * a, rtol=1e-12)


def test_shape_errors_name_the_layer_and_the_shapes():
    hidden, out = layers(3, [5, 6, 1], 4)
    with pytest.raises(ValueError, match="ensemble of 3"):
        layer_norm_mlp(T((2, 4, 5), 1), hidden, out)
    with pytest.raises(ValueError, match="layer 0 weight shape"):
        layer_norm_mlp(T((4, 7), 1), hidden, out)
    with pytest.raises(ValueError, match="activation"):
        layer_norm_mlp(T((4, 5), 1), hidden, out, activation="sigmoid")
    bad = [(hidden[0][0], hidden[0][1], T((6,), 1), hidden[0][3], 1e-5)]
    with pytest.raises(ValueError, match="layer 0 scale shape"):
        layer_norm_mlp(T((4, 5), 1), bad, out)


needs_c = pytest.mark.skipif(not kernels.available(), reason="minihil._kernels is not built (pip install -e .)")


_c_and_numpy = kernels.with_c_and_reference  # (fn() with the C loops, then with the NumPy references)


@needs_c
@pytest.mark.parametrize("E,sizes,frozen", [(10, [43, 256, 256, 1], False), (2, [43, 64, 64, 1], True),
                                             (None, [40, 256, 256, 6], False), (3, [9, 33, 5], False)])
def test_c_path_with_its_head_matches_the_numpy_path(E, sizes, frozen):
    """float32: the C loops add in another order than NumPy's pairwise sums and BLAS's products,
    so results agree to a few ulps of the row sums (the tolerance of tests/test_kernels.py)."""
    hidden, out = layers(E, sizes, 5, dtype=np.float32)
    params = flat(hidden, out)
    for p in params:
        p.data *= 0.3
        p.requires_grad = not frozen
    feats, act = T((256, sizes[0] - 3), 1, dtype=np.float32, grad=False), T((256, 3), 2, -1, 1, dtype=np.float32)
    w = T((E, 256, sizes[-1]) if E else (256, sizes[-1]), 3, dtype=np.float32, grad=False).data

    def run():
        for t in [act] + params:
            t.grad = None
        y = layer_norm_mlp(ad.concat([feats, act], axis=-1), hidden, out)
        y.backward(w)
        with nn.no_grad():
            y2 = layer_norm_mlp(ad.concat([feats, act], axis=-1), hidden, out)
        return [y.data, y2.data] + [t.grad.copy() for t in [act] + params if t.grad is not None]
    fast, ref = _c_and_numpy(run)
    assert len(fast) == len(ref) == 3 + (0 if frozen else len(params))
    for k, (a, b) in enumerate(zip(fast, ref)):
        assert a.dtype == np.float32
        scale = max(1.0, float(np.abs(b).max()))
        np.testing.assert_allclose(a, b, rtol=0, atol=3e-5 * scale, err_msg=f"output {k}")


@needs_c
def test_members_split_over_threads_give_the_same_bits(monkeypatch):
    hidden, out = layers(4, [20, 256, 256, 1], 6, dtype=np.float32)
    params = flat(hidden, out)
    x = T((256, 20), 1, dtype=np.float32)
    runs = []
    for threads in (1, 2):
        monkeypatch.setattr(optim, "THREADS", threads)
        for t in [x] + params:
            t.grad = None
        y = layer_norm_mlp(x, hidden, out)
        y.sum().backward()
        runs.append([y.data.copy()] + [t.grad.copy() for t in [x] + params])
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("use_c", [True, False])
def test_members_give_the_full_ensembles_rows_bit_for_bit_and_check_their_arguments(use_c):
    """members= (RLPD's target subset) reads the chosen members' weights in place: their rows of
    the full ensemble's output, the same bits, on the C path (its vectors shifted to the member)
    and on the NumPy path."""
    if use_c and not kernels.available():
        pytest.skip("minihil._kernels is not built")
    hidden, out = layers(5, [9, 16, 12, 1], 8, dtype=np.float32)
    x = T((6, 9), 1, dtype=np.float32, grad=False)
    previous = kernels.use_c(use_c)
    try:
        with nn.no_grad():
            full = layer_norm_mlp(x, hidden, out).data
            for members in ([1, 3], [0, 2, 3, 4], [4], [0, 1, 2, 3, 4]):
                np.testing.assert_array_equal(layer_norm_mlp(x, hidden, out, members=members).data, full[members])
            for bad in ([3, 1], [2, 2], [5], [-1, 2], np.array([], np.int64)):
                with pytest.raises(ValueError, match="sorted, distinct members"):
                    layer_norm_mlp(x, hidden, out, members=bad)
            for bad in ([0.9, 2.7], np.array([False, True]), [True], "13", 3, [], [[1, 2]]):  # no silent int()
                with pytest.raises(ValueError, match="integer member indices"):
                    layer_norm_mlp(x, hidden, out, members=bad)
        with pytest.raises(ValueError, match="under no_grad"):  # the parameters need gradients: a graph
            layer_norm_mlp(x, hidden, out, members=[1, 3])
        one_hidden, one_out = layers(None, [9, 16, 1], 8, dtype=np.float32)
        with nn.no_grad(), pytest.raises(ValueError, match="needs an ensemble"):
            layer_norm_mlp(x, one_hidden, one_out, members=[0])
    finally:
        kernels.use_c(previous)


def test_the_kept_plan_follows_new_arrays_flags_and_networks():
    """The node keeps what it derives from the parameters between calls (fused._plan): a
    parameter given a new array, a frozen parameter, and networks made and dropped one after the
    other (whose arrays may reuse freed addresses) each give what the unfused nodes give."""
    hidden, out = layers(3, [5, 6, 1], 4)
    x = T((4, 5), 1, grad=False)

    def check(hidden, out):
        with nn.no_grad():
            np.testing.assert_allclose(layer_norm_mlp(x, hidden, out).data, unfused(x, hidden, out, "tanh").data,
                                       rtol=1e-10, atol=1e-12)
    check(hidden, out)
    W = hidden[0][0]
    W.data = W.data * 2.0  # a new array (as Module.astype or pack_parameters give)
    check(hidden, out)
    W.requires_grad = False
    layer_norm_mlp(x, hidden, out).sum().backward()
    assert W.grad is None and hidden[0][2].grad is not None
    for seed in range(60):  # other sizes each time: a plan taken for a dead network's would not fit
        check(*layers(2 + seed % 3, [5, 6 + seed % 4, 1 + seed % 2], 100 + seed))
    square, square_out = layers(None, [5, 6, 4, 1], 7)
    check(square, square_out)
    W2 = square[1][0]
    W2.data.shape = (4, 6)  # reshaped in place: the same array, another layout (it was (6, 4))
    with pytest.raises(ValueError):  # as the unfused nodes refuse it; before: the kept plan read the old layout
        with nn.no_grad():
            layer_norm_mlp(x, square, square_out)


def test_a_kept_plan_is_never_taken_for_other_arrays_at_the_same_addresses():
    """The plans are keyed by the arrays' id()s, which a new array may reuse once the old one is
    gone: the weak references stored with the plan tell them apart."""
    import weakref

    from minihil import fused
    hidden, out = layers(3, [5, 6, 1], 4)
    plan = fused._plan(hidden, out, "tanh")
    assert fused._plan(hidden, out, "tanh") is plan  # kept
    key = next(k for k, v in fused._PLANS.items() if v[1] is plan)
    gone = [np.zeros(1) for _ in fused._PLANS[key][0]]  # stand-ins for dead arrays at the same addresses
    fused._PLANS[key] = ([weakref.ref(a) for a in gone], "a stale plan")
    fresh = fused._plan(hidden, out, "tanh")
    assert isinstance(fresh, fused._Plan) and fresh.dims == plan.dims
