"""Gradient checks for every op of the engine (minihil.autodiff), plus its edge cases.
The modules built on it are tested in test_nn_modules.py."""
import numpy as np
import pytest

from minihil import autodiff as ad


def T(shape, seed=0, low=None, high=None, grad=True):
    """A float64 tensor of the given shape (uniform in [low, high] if given, else standard normal)."""
    rng = np.random.default_rng(seed)
    data = rng.standard_normal(shape) if low is None else rng.uniform(low, high, size=shape)
    return ad.Tensor(data.astype(np.float64), requires_grad=grad)


# ---------------------------------------------------------------- the checker itself can fail

def test_gradcheck_catches_a_wrong_backward():
    def bad_square(x):  # forward x^2, backward claims 3x instead of 2x
        return ad.Tensor._make(x.data ** 2, (x,), lambda g: x._accum(g * 3 * x.data))
    with pytest.raises(ad.GradcheckError, match="backward gives"):
        ad.gradcheck(bad_square, [T((3, 2))])
    assert ad.gradcheck(ad.square, [T((3, 2))])


def test_gradcheck_catches_a_missing_gradient():
    def dropped(x, y):  # forgets the gradient of y
        return ad.Tensor._make(x.data * y.data, (x, y), lambda g: x._accum(g * y.data))
    with pytest.raises(ad.GradcheckError):
        ad.gradcheck(dropped, [T((4,), 1), T((4,), 2)])


def test_gradcheck_refuses_float32():
    with pytest.raises(ValueError, match="float64"):
        ad.gradcheck(ad.exp, [ad.Tensor(np.ones(3, np.float32), requires_grad=True)])


# ---------------------------------------------------------------- elementwise ops, with broadcasting

BINARY = {
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "minimum": ad.minimum,
    "maximum": ad.maximum,
}


@pytest.mark.parametrize("name", sorted(BINARY))
@pytest.mark.parametrize("shapes", [((3, 4), (3, 4)), ((2, 3, 4), (4,)), ((3, 1), (1, 4)), ((2, 1, 4), (3, 1))])
def test_binary_ops_gradcheck_with_broadcasting(name, shapes):
    a, b = T(shapes[0], 1, 0.5, 2.0), T(shapes[1], 2, -2.0, -0.5)  # a > b: no ties for min/max
    assert ad.gradcheck(BINARY[name], [a, b])


def test_scalar_operands_and_reflected_operators():
    x = T((3,), 0, 0.5, 2.0)
    assert ad.gradcheck(lambda x: 2.0 - x * 3.0 + 1.0 / x - x / 4.0 + (-x), [x])
    assert ad.gradcheck(lambda x: x ** 3 + x ** 0.5, [x])
    assert ad.gradcheck(lambda x: np.ones(3) * x + np.ones(3), [x])


UNARY = {
    "exp": (ad.exp, None), "log": (ad.log, (0.5, 3.0)), "tanh": (ad.tanh, None),
    "relu": (ad.relu, "away"), "softplus": (ad.softplus, None), "sigmoid": (ad.sigmoid, None),
    "square": (ad.square, None), "sqrt": (ad.sqrt, (0.5, 3.0)), "abs": (ad.abs_, "away"),
    "clip": (lambda x: ad.clip(x, -0.5, 0.5), "away"), "neg": (lambda x: -x, None),
}


@pytest.mark.parametrize("name", sorted(UNARY))
def test_unary_ops_gradcheck(name):
    fn, domain = UNARY[name]
    if domain is None:
        x = T((4, 5), 3)
    elif domain == "away":  # keep clear of the kinks at 0 and +-0.5
        x = T((4, 5), 3, 0.1, 0.4)
        x.data *= np.where(np.random.default_rng(4).random((4, 5)) < 0.5, -1, 1) * np.array([1, 2, 1, 2, 1])
    else:
        x = T((4, 5), 3, *domain)
    assert ad.gradcheck(fn, [x])


def test_softplus_and_sigmoid_do_not_overflow():
    x = ad.Tensor(np.array([-1000.0, 0.0, 1000.0]))
    assert np.allclose(ad.softplus(x).data, [0.0, np.log(2), 1000.0])
    assert np.allclose(ad.sigmoid(x).data, [0.0, 0.5, 1.0])


# ---------------------------------------------------------------- reductions and shapes

@pytest.mark.parametrize("axis,keepdims", [(None, False), (0, False), (1, True), ((0, 2), False), (-1, True)])
@pytest.mark.parametrize("op", ["sum", "mean", "max", "min"])
def test_reductions_gradcheck(op, axis, keepdims):
    x = T((3, 4, 5), 5)
    assert ad.gradcheck(lambda x: getattr(x, op)(axis=axis, keepdims=keepdims), [x])


def test_max_splits_gradient_between_ties():
    x = ad.Tensor(np.array([1.0, 3.0, 3.0]), requires_grad=True)
    x.max().backward()
    assert np.allclose(x.grad, [0.0, 0.5, 0.5])


def test_shape_ops_gradcheck():
    x = T((2, 3, 4), 6)
    assert ad.gradcheck(lambda x: x.reshape(6, 4), [x])
    assert ad.gradcheck(lambda x: x.reshape((4, 6)) * 1.0, [x])
    assert ad.gradcheck(lambda x: x.transpose(2, 0, 1), [x])
    assert ad.gradcheck(lambda x: x.transpose((1, 2, 0)), [x])  # a tuple, as NumPy accepts
    assert ad.gradcheck(lambda x: x.T, [x])
    assert ad.gradcheck(lambda x: x[1, :, 1:3], [x])
    assert ad.gradcheck(lambda x: x[:, [0, 0, 2]], [x])  # repeated index: gradients add up
    assert ad.gradcheck(lambda x: x[x.data > 0], [x])


def test_concat_stack_gather_gradcheck():
    a, b = T((2, 3), 7), T((2, 5), 8)
    assert ad.gradcheck(lambda a, b: ad.concat([a, b], axis=-1), [a, b])
    assert ad.gradcheck(lambda a, b: ad.concat([a, b[:, :3]], axis=0), [a, b])
    assert ad.gradcheck(lambda a: ad.stack([a, a * 2.0], axis=1), [a])
    q = T((4, 3), 9)
    actions = np.array([[2], [0], [0], [1]])
    assert ad.gradcheck(lambda q: ad.gather(q, actions, axis=1), [q])
    assert np.allclose(ad.gather(q, actions, axis=1).data[:, 0], q.data[np.arange(4), actions[:, 0]])
    assert ad.gradcheck(lambda q: ad.gather(q, np.array([[0, 0, 1]]), axis=0), [q])  # repeats add


def test_log_softmax_gradcheck_and_stability():
    x = T((4, 6), 10)
    assert ad.gradcheck(lambda x: ad.log_softmax(x, axis=-1), [x])
    assert ad.gradcheck(lambda x: ad.log_softmax(x, axis=0), [x])
    big = ad.log_softmax(ad.Tensor(np.array([[1000.0, 0.0]])))
    assert np.allclose(big.data, [[0.0, -1000.0]])


def test_bce_with_logits_gradcheck_matches_formula_and_is_stable():
    z, y = T((5, 1), 11), (np.random.default_rng(0).random((5, 1)) < 0.5).astype(np.float64)
    for reduction in ("mean", "sum", "none"):
        assert ad.gradcheck(lambda z: ad.bce_with_logits(z, y, reduction=reduction), [z])
    p = 1 / (1 + np.exp(-z.data))
    naive = -(y * np.log(p) + (1 - y) * np.log(1 - p)).mean()
    assert np.isclose(ad.bce_with_logits(z, y).item(), naive)
    extreme = ad.bce_with_logits(ad.Tensor(np.array([1000.0, -1000.0])), np.array([0.0, 1.0]), "none")
    assert np.allclose(extreme.data, [1000.0, 1000.0])
    with pytest.raises(ValueError, match="bce_with_logits"):
        ad.bce_with_logits(z, np.zeros(5))


# ---------------------------------------------------------------- matmul, linear, einsum

@pytest.mark.parametrize("sa,sb", [((3, 4), (4, 5)), ((2, 3, 4), (2, 4, 5)), ((3, 4), (2, 4, 5)),
                                   ((2, 3, 4), (4, 5)), ((1, 3, 4), (2, 4, 5)), ((2, 2, 3, 4), (4, 5)),
                                   ((2, 2, 3, 4), (2, 2, 4, 5))])
def test_matmul_gradcheck_plain_stacked_and_broadcast(sa, sb):
    assert ad.gradcheck(lambda a, b: a @ b, [T(sa, 1), T(sb, 2)])


@pytest.mark.parametrize("sx,sw,sb", [((5, 3), (3, 4), (4,)), ((2, 5, 3), (2, 3, 4), (2, 1, 4)),
                                      ((5, 3), (2, 3, 4), (2, 1, 4)), ((2, 5, 3), (3, 4), (4,))])
def test_linear_gradcheck(sx, sw, sb):
    assert ad.gradcheck(ad.linear, [T(sx, 1), T(sw, 2), T(sb, 3)])
    assert ad.gradcheck(lambda x, w: ad.linear(x, w), [T(sx, 1), T(sw, 2)])


def test_einsum_gradcheck_including_spatial_embedding():
    f, k = T((2, 3, 4, 5), 1), T((3, 4, 5, 2), 2)  # features (B,H,W,C), kernel (H,W,C,K)
    assert ad.gradcheck(lambda f, k: ad.einsum("bhwc,hwck->bck", f, k).reshape(2, 10), [f, k])
    assert ad.gradcheck(lambda a, b: ad.einsum("ij,jk->ik", a, b), [T((3, 4), 3), T((4, 2), 4)])
    assert ad.gradcheck(lambda a: ad.einsum("ij->i", a), [T((3, 4), 5)])
    assert ad.gradcheck(lambda a, b: ad.einsum("ij,k->ik", a, b), [T((3, 4), 6), T((2,), 7)])
    with pytest.raises(ValueError, match="einsum"):
        ad.einsum("ii->i", T((3, 3)))


def test_shape_mismatch_names_op_and_both_shapes():
    a, b = ad.Tensor(np.ones((3, 4))), ad.Tensor(np.ones((5, 6)))
    for fn, name in [(lambda: a + b, "add"), (lambda: a * b, "mul"), (lambda: a @ b, "matmul"),
                     (lambda: ad.linear(a, b), "linear"), (lambda: a - b, "sub")]:
        with pytest.raises(ValueError) as err:
            fn()
        assert name in str(err.value) and "(3, 4)" in str(err.value) and "(5, 6)" in str(err.value)


# ---------------------------------------------------------------- layer_norm, conv, pooling, group_norm

@pytest.mark.parametrize("sx,sg", [((4, 6), (6,)), ((3, 4, 6), (3, 1, 6)), ((3, 4, 6), (6,))])
def test_layer_norm_gradcheck(sx, sg):
    assert ad.gradcheck(ad.layer_norm, [T(sx, 1), T(sg, 2), T(sg, 3)])


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("sx,sg", [((4, 6), (6,)), ((3, 4, 6), (3, 1, 6))])
def test_fused_layer_norm_activation_gradcheck_and_matches_separate_ops(sx, sg, activation):
    x, g, b = T(sx, 1), T(sg, 2, 0.5, 1.5), T(sg, 3)
    assert ad.gradcheck(lambda x, g, b: ad.layer_norm(x, g, b, activation=activation), [x, g, b])
    act = ad.tanh if activation == "tanh" else ad.relu
    fused, separate = ad.layer_norm(x, g, b, activation=activation), act(ad.layer_norm(x, g, b))
    assert np.allclose(fused.data, separate.data)
    w = np.random.default_rng(0).standard_normal(sx)
    grads = []
    for y in (fused, separate):
        for t in (x, g, b):
            t.grad = None
        y.backward(w)
        grads.append([t.grad.copy() for t in (x, g, b)])
    for a, c in zip(*grads):
        assert np.allclose(a, c)
    with pytest.raises(ValueError, match="activation"):
        ad.layer_norm(x, g, b, activation="gelu")


def test_layer_norm_normalises():
    y = ad.layer_norm(T((5, 8), 1, -3, 9), ad.Tensor(np.ones(8)), ad.Tensor(np.zeros(8))).data
    assert np.allclose(y.mean(-1), 0) and np.allclose(y.std(-1), 1, atol=1e-4)


@pytest.mark.parametrize("k,stride,padding", [(3, 1, 0), (3, 2, 1), (1, 1, 0), (2, 2, 0)])
def test_conv2d_gradcheck(k, stride, padding):
    assert ad.gradcheck(lambda x, w, b: ad.conv2d(x, w, b, stride, padding),
                        [T((2, 5, 5, 2), 1), T((k, k, 2, 3), 2), T((3,), 3)])


def test_conv2d_matches_direct_loop():
    x, w = T((1, 4, 5, 2), 1, grad=False), T((3, 3, 2, 3), 2, grad=False)
    y = ad.conv2d(x, w, stride=1, padding=1).data
    xp = np.pad(x.data, ((0, 0), (1, 1), (1, 1), (0, 0)))
    expect = np.zeros((1, 4, 5, 3))
    for i in range(4):
        for j in range(5):
            expect[0, i, j] = np.einsum("hwc,hwco->o", xp[0, i:i + 3, j:j + 3], w.data)
    assert np.allclose(y, expect)


def test_pooling_and_group_norm_gradcheck():
    x = T((2, 4, 4, 3), 1)
    assert ad.gradcheck(lambda x: ad.max_pool2d(x, 2), [x])
    assert ad.gradcheck(lambda x: ad.max_pool2d(x, 3, stride=2, padding=1), [x])
    assert ad.gradcheck(lambda x: ad.avg_pool2d(x, 2), [x])
    assert ad.gradcheck(lambda x, g, b: ad.group_norm(x, 3, g, b), [T((2, 3, 3, 6), 1), T((6,), 2), T((6,), 3)])
    with pytest.raises(ValueError, match="group_norm"):
        ad.group_norm(T((1, 2, 2, 5)), 2, T((5,)), T((5,)))


# ---------------------------------------------------------------- the engine

def test_node_reuse_accumulates():
    a = ad.Tensor(np.array([1.5, -2.0]), requires_grad=True)
    b = a + a
    c = b * b  # c = 4 a^2, dc/da = 8 a
    c.sum().backward()
    assert np.allclose(a.grad, 8 * a.data)
    assert ad.gradcheck(lambda a: (a + a) * (a + a), [T((3,))])


def test_upstream_gradient_is_not_mutated():
    a, b = ad.Tensor(np.ones(3), requires_grad=True), ad.Tensor(np.ones(3), requires_grad=True)
    s = a + b  # a and b receive the very same gradient array
    out = s * 1.0 + a * 2.0  # a then gets a second contribution
    out.sum().backward()
    assert np.allclose(a.grad, 3.0) and np.allclose(b.grad, 1.0)


def test_backward_twice_accumulates_without_corrupting_siblings():
    a, b = ad.Tensor(np.ones(2), requires_grad=True), ad.Tensor(np.ones(2), requires_grad=True)
    (a + b).sum().backward()
    (a * 3.0 + b).sum().backward()
    assert np.allclose(a.grad, 4.0) and np.allclose(b.grad, 2.0)


def test_deep_chain_has_no_recursion_limit():
    x = ad.Tensor(np.array([1.0]), requires_grad=True)
    y = x
    for _ in range(10_000):
        y = y * 1.0001
    y.sum().backward()
    assert np.allclose(x.grad, 1.0001 ** 10_000)


def test_no_grad_and_detach_build_no_graph():
    x = ad.Tensor(np.ones(3), requires_grad=True)
    with ad.no_grad():
        y = x * 2.0
    assert not y.requires_grad and y._parents == ()
    z = (x * 2.0).detach() * x
    z.sum().backward()
    assert np.allclose(x.grad, 2.0)  # the detached factor is a constant


def test_backward_needs_scalar_or_grad():
    x = ad.Tensor(np.ones(3), requires_grad=True)
    with pytest.raises(ValueError, match="scalar"):
        (x * 2.0).backward()
    with pytest.raises(ValueError, match="shape"):
        (x * 2.0).backward(np.ones(4))


def test_float32_by_default_float64_kept():
    assert ad.Tensor([1, 2]).dtype == np.float32
    assert ad.Tensor(np.zeros(2)).dtype == np.float64
    assert (ad.Tensor(np.zeros(2, np.float32)) * 2.0).dtype == np.float32


def test_requires_grad_is_decided_when_the_graph_is_built():
    w = ad.Parameter(np.ones(3, np.float32))
    x = ad.Tensor(np.full(3, 2.0, np.float32), requires_grad=True)
    w.requires_grad = False  # frozen while the graph is built (as the critic in the actor loss)
    y = (w * x).sum()
    w.requires_grad = True  # unfrozen before backward: w must still get nothing
    y.backward()
    assert w.grad is None and np.allclose(x.grad, 1.0)


def test_threaded_paths_match_and_gradcheck(monkeypatch):
    from minihil import optim
    monkeypatch.setattr(optim, "MIN_PARALLEL_SIZE", 0)  # split even tiny arrays over threads
    monkeypatch.setattr(optim, "THREADS", 3)
    assert ad.gradcheck(ad.tanh, [T((5, 7), 1)])
    assert ad.gradcheck(ad.layer_norm, [T((3, 5, 6), 1), T((3, 1, 6), 2), T((3, 1, 6), 3)])
    assert ad.gradcheck(ad.layer_norm, [T((5, 6), 1), T((6,), 2), T((6,), 3)])
    assert ad.gradcheck(lambda x, g, b: ad.layer_norm(x, g, b, activation="tanh"),
                        [T((3, 5, 6), 1), T((3, 1, 6), 2), T((3, 1, 6), 3)])
    x = ad.Tensor(np.random.default_rng(0).standard_normal((4, 9, 8)).astype(np.float32))
    g, b = ad.Tensor(np.ones((4, 1, 8), np.float32)), ad.Tensor(np.zeros((4, 1, 8), np.float32))
    threaded = ad.layer_norm(x, g, b).data
    monkeypatch.setattr(optim, "THREADS", 1)
    assert np.allclose(threaded, ad.layer_norm(x, g, b).data, atol=1e-6)


def test_no_grad_is_per_thread():
    import threading
    x = ad.Tensor(np.ones(2), requires_grad=True)
    inside, other = threading.Event(), {}

    def learner():
        inside.wait()
        other["y"] = x * 2.0  # built while the main thread is inside no_grad()
    t = threading.Thread(target=learner)
    t.start()
    with ad.no_grad():
        inside.set()
        t.join()
    assert other["y"].requires_grad


def test_conv_and_layer_norm_shape_errors_name_the_op_and_shapes():
    x = ad.Tensor(np.ones((1, 5, 5, 3)))
    with pytest.raises(ValueError, match=r"conv2d.*\(1, 5, 5, 3\).*\(3, 3, 2, 4\)"):
        ad.conv2d(x, ad.Tensor(np.ones((3, 3, 2, 4))))
    with pytest.raises(ValueError, match="too small"):
        ad.conv2d(x, ad.Tensor(np.ones((7, 7, 3, 4))))
    with pytest.raises(ValueError, match=r"layer_norm.*\(2, 6\).*\(5,\)"):
        ad.layer_norm(ad.Tensor(np.ones((2, 6))), ad.Tensor(np.ones(5)), ad.Tensor(np.zeros(5)))


@pytest.mark.parametrize("activation", [None, "tanh", "relu"])
@pytest.mark.parametrize("sx,sw,sg", [((4, 5), (5, 6), (6,)), ((3, 4, 5), (3, 5, 6), (3, 1, 6)),
                                      ((4, 5), (3, 5, 6), (3, 1, 6))])
def test_linear_layer_norm_gradcheck_and_matches_the_unfused_composition(sx, sw, sg, activation):
    x, W, bias, g, b = T(sx, 1), T(sw, 2), T(sg, 3), T(sg, 4, 0.5, 1.5), T(sg, 5)
    fused_fn = lambda x, W, bias, g, b: ad.linear_layer_norm(x, W, bias, g, b, activation=activation)  # noqa: E731
    assert ad.gradcheck(fused_fn, [x, W, bias, g, b])
    act = {"tanh": ad.tanh, "relu": ad.relu, None: lambda v: v}[activation]
    plain = lambda x, W, bias, g, b: act(ad.layer_norm(ad.linear(x, W, bias), g, b))  # noqa: E731
    w = np.random.default_rng(0).standard_normal(np.shape(plain(x, W, bias, g, b).data))
    results = []
    for fn in (fused_fn, plain):
        for t in (x, W, bias, g, b):
            t.grad = None
        y = fn(x, W, bias, g, b)
        y.backward(w)
        results.append([y.data.copy()] + [t.grad.copy() for t in (x, W, bias, g, b)])
    for a, c in zip(*results):
        np.testing.assert_allclose(a, c, rtol=1e-10, atol=1e-12)


def test_linear_layer_norm_without_bias_and_shape_errors():
    x, W, g, b = T((4, 5), 1), T((5, 6), 2), T((6,), 4, 0.5, 1.5), T((6,), 5)
    assert ad.gradcheck(lambda x, W, g, b: ad.linear_layer_norm(x, W, None, g, b, activation="tanh"), [x, W, g, b])
    with pytest.raises(ValueError, match="members"):
        ad.linear_layer_norm(T((2, 4, 5), 1), T((3, 5, 6), 2), None, T((3, 1, 6), 3), T((3, 1, 6), 4))
    with pytest.raises(ValueError, match="bias shape"):
        ad.linear_layer_norm(x, W, T((7,), 3), g, b)
