"""minihil/kernels.c (the learner's C loops) against their NumPy references, and the fast update
against the plain one. The C loops add in another order than NumPy's pairwise sums, so float32
results agree to a few ulps of the row sums (tolerances below); the Adam and Polyak loops do the
NumPy operations in the same order and must agree bit for bit."""
import numpy as np
import pytest

from minihil import autodiff as ad
from minihil import kernels, nn, optim, rlpd

needs_c = pytest.mark.skipif(not kernels.available(), reason="minihil._kernels is not built (pip install -e .)")


@pytest.fixture
def numpy_only():
    """Run the body with the C loops switched off (the NumPy references), then switch back."""
    previous = kernels.use_c(False)
    yield
    kernels.use_c(previous)


_both = kernels.with_c_and_reference  # (fn() with the C loops, then with the NumPy references)


def _f32(rng, shape, low=None, high=None):
    data = rng.standard_normal(shape) if low is None else rng.uniform(low, high, shape)
    return data.astype(np.float32)


@needs_c
@pytest.mark.parametrize("activation", [None, "tanh", "relu"])
@pytest.mark.parametrize("E,B,D,with_bias", [(1, 7, 33, False), (3, 5, 40, True), (3, 64, 256, False),
                                             (10, 256, 256, True)])
def test_c_layer_norm_matches_the_numpy_reference(E, B, D, with_bias, activation):
    rng = np.random.default_rng(E * 1000 + D)
    shape_x, shape_g = ((B, 9), (9, D), (D,)) if E == 1 else ((E, B, 9), (E, 9, D), (E, 1, D)), None
    sx, sw, sg = shape_x
    x, W = nn.Tensor(_f32(rng, sx), requires_grad=True), nn.Parameter(_f32(rng, sw))
    gamma, beta = nn.Parameter(_f32(rng, sg, 0.5, 1.5)), nn.Parameter(_f32(rng, sg))
    bias = nn.Parameter(_f32(rng, sg)) if with_bias else None
    w = _f32(rng, sx[:-1] + (D,))
    params = [x, W, gamma, beta] + ([bias] if with_bias else [])

    def run():
        for p in params:
            p.grad = None
        y = ad.linear_layer_norm(x, W, bias, gamma, beta, activation=activation)
        y.backward(w)
        with nn.no_grad():  # the forward without a graph (no xhat kept) gives the same values
            y2 = ad.linear_layer_norm(x, W, bias, gamma, beta, activation=activation)
        h = ad.linear(x, W, bias)
        y3 = ad.layer_norm(h, gamma, beta, activation=activation)  # the plain node, too
        return [y.data, y2.data, y3.data] + [p.grad.copy() for p in params]
    fast, ref = _both(run)
    for k, (a, b) in enumerate(zip(fast, ref)):
        assert a.dtype == np.float32
        scale = max(1.0, float(np.abs(b).max()))
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-5 * scale, err_msg=f"output {k}")


@needs_c
def test_c_layer_norm_backward_may_write_dx_over_its_input_gradient():
    """fused.layer_norm_mlp passes the same buffer as g and dx (dz below the top layer is written
    over dy): the same bits as with a separate dx."""
    rng = np.random.default_rng(3)
    E, R, D = 2, 5, 37
    h = _f32(rng, (E, R, D))
    gamma, beta = _f32(rng, (E, 1, D), 0.5, 1.5), _f32(rng, (E, 1, D))
    y, xhat, rstd = np.empty_like(h), np.empty_like(h), np.empty((E, R, 1), np.float32)
    p = kernels.ptr
    kernels.lib().mh_layer_norm_forward(R, D, 0, E * R, p(h), p(None), p(gamma), p(beta), 1e-5, 1, p(xhat),
                                        p(rstd), p(y), p(None), p(None))
    g = _f32(rng, (E, R, D))
    out = []
    for same in (False, True):
        g_in = g.copy()
        dx = g_in if same else np.empty_like(g)
        dgamma, dbeta, dbias = (np.zeros((E, D), np.float32) for _ in range(3))
        kernels.lib().mh_layer_norm_backward(R, D, 0, E, 1, p(g_in), p(None), p(None), p(None), p(None), p(y),
                                             p(xhat),
                                             p(rstd), p(gamma), p(dx), p(dgamma), p(dbeta), p(dbias))
        out.append([dx.copy(), dgamma, dbeta, dbias])
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)
    assert np.abs(out[0][0]).max() > 0



@needs_c
@pytest.mark.parametrize("act", [0, 1, 2])
def test_c_layer_norm_rows_give_the_same_bits_however_the_calls_group_them(act):
    """mh_layer_norm_forward sums rows two at a time (two chains of additions): a row's xhat, rstd,
    output and head value are the same bits whether it is paired with its neighbour, alone at the
    end of an odd range, or alone in a call (here: all rows in one call, against one row per call
    and against ranges starting at odd rows), with the bias and the head."""
    rng = np.random.default_rng(7)
    E, R, D = 2, 7, 40  # odd R: each member ends with a row alone
    h0 = _f32(rng, (E, R, D)) * 3.0 + 1.0
    bias, gamma, beta, head = _f32(rng, (E, 1, D)), _f32(rng, (E, 1, D), 0.5, 1.5), _f32(rng, (E, 1, D)), _f32(rng, (E, D))
    p = kernels.ptr

    def forward(ranges):
        h, y, rstd, q = h0.copy(), np.empty_like(h0), np.empty((E, R, 1), np.float32), np.empty((E, R), np.float32)
        for lo, hi in ranges:
            kernels.lib().mh_layer_norm_forward(R, D, lo, hi, p(h), p(bias), p(gamma), p(beta), 1e-5, act, p(h),
                                                p(rstd), p(y), p(head), p(q))
        return h, y, rstd, q
    whole = forward([(0, E * R)])
    for ranges in ([(k, k + 1) for k in range(E * R)], [(0, 1), (1, 4), (4, 9), (9, E * R)]):
        for a, b in zip(whole, forward(ranges)):
            np.testing.assert_array_equal(a, b)
    expected = np.tanh if act == 1 else (lambda z: np.maximum(z, 0)) if act == 2 else (lambda z: z)
    xhat = (h0 + bias - (h0 + bias).mean(-1, keepdims=True)) / np.sqrt((h0 + bias).var(-1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(whole[1], expected(gamma * xhat + beta), atol=2e-5)  # and it is LayerNorm
    np.testing.assert_allclose(whole[3], np.einsum("erd,ed->er", whole[1], head), atol=2e-5)

@needs_c
def test_c_adam_and_polyak_equal_the_numpy_reference_bit_for_bit():
    rng = np.random.default_rng(0)
    shapes = [(3, 70, 300), (300,), (1,)]
    grads = [[_f32(rng, s) * 10.0 ** rng.integers(-6, 2) for s in shapes] for _ in range(5)]
    start = [_f32(rng, s) for s in shapes]
    source = [_f32(rng, s) for s in shapes]
    results = []
    for use in (True, False):
        previous = kernels.use_c(use)
        try:
            params = [nn.Parameter(w.copy()) for w in start]
            opt = nn.Adam(params, lr=1e-2)
            target = [nn.Parameter(w.copy()) for w in start]
            nn.pack_parameters(target)
            for g in grads:
                opt.zero_grad()
                for p, gp in zip(params, g):
                    p.grad = gp
                opt.step()
                nn.polyak_update(target, params, 0.05)
            results.append([opt.m.copy(), opt.v.copy(), opt._data.copy()] + [t.data.copy() for t in target])
        finally:
            kernels.use_c(previous)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(results[0][2], np.concatenate([w.ravel() for w in start]))  # it moved


def test_polyak_over_one_flat_buffer_equals_the_per_parameter_update():
    rng = np.random.default_rng(0)
    a, b, a2, b2 = (nn.MLP([4, 8, 2], rng, layer_norm=False) for _ in range(4))
    a2.load_state_dict(a.state_dict())
    b2.load_state_dict(b.state_dict())
    nn.pack_parameters(a.parameters())
    nn.pack_parameters(b.parameters())
    assert optim.flat_span(a.parameters()) is not None and optim.flat_span(a2.parameters()) is None
    nn.polyak_update(a, b, 0.3)
    nn.polyak_update(a2, b2, 0.3)  # the per-parameter path
    for k, v in a.state_dict().items():
        np.testing.assert_array_equal(v, a2.state_dict()[k])
        assert not np.array_equal(v, b.state_dict()[k])


def _agent_and_batch(num_qs, fused):
    rng = np.random.default_rng(0)
    agent = rlpd.RLPDAgent(12, 3, rlpd.RLPDConfig(num_qs=num_qs, batch_size=32, hidden_dims=(64, 64)), rng)
    agent.critic.fused = agent.target_critic.fused = agent.actor.fused = fused
    n = agent.rows_per_update
    b = np.random.default_rng(1)
    batch = dict(obs=_f32(b, (n, 12)), action=_f32(b, (n, 3), -1, 1), reward=(b.random(n) < 0.3).astype(np.float32),
                 next_obs=_f32(b, (n, 12)), mask=np.ones(n, np.float32))
    return agent, batch


@pytest.mark.parametrize("num_qs", [2, 10])
def test_fast_update_equals_the_plain_update(num_qs):
    """The fast path (C loops, fused Linear+LayerNorm+tanh nodes, flat Polyak) against the plain
    one (NumPy references, three unfused nodes per hidden layer) over three updates on fixed
    batches: metrics to 1e-4 relative, every weight to 1e-5 absolute (Adam's first steps move
    each weight by about lr = 3e-4, whatever the size of its gradient, so the tolerance is set
    well under one step; float32 sums in another order differ by ~1e-7 relative)."""
    out = []
    for fast in (True, False):
        previous = kernels.use_c(fast and kernels.available())
        try:
            agent, batch = _agent_and_batch(num_qs, fused=fast)
            metrics = [agent.update(batch) for _ in range(3)]
            out.append((metrics, agent.state_dict()))
        finally:
            kernels.use_c(previous)
    (m_fast, s_fast), (m_plain, s_plain) = out
    for a, b in zip(m_fast, m_plain):
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), k
    for k, v in s_fast.items():
        if v.dtype.kind == "f":
            np.testing.assert_allclose(v, s_plain[k], rtol=0, atol=1e-5, err_msg=k)
        else:
            np.testing.assert_array_equal(v, s_plain[k], err_msg=k)


def test_same_seed_gives_bitwise_the_same_fast_update():
    runs = []
    for _ in range(2):
        agent, batch = _agent_and_batch(2, fused=True)
        runs.append([agent.update(batch) for _ in range(2)] and agent.state_dict())
    for k, v in runs[0].items():
        np.testing.assert_array_equal(v, runs[1][k], err_msg=k)


def test_use_c_switches_and_reports():
    previous = kernels.use_c(False)
    try:
        assert kernels.available() is False
    finally:
        kernels.use_c(previous)
    assert kernels.fits(np.zeros(3, np.float32), None) and not kernels.fits(np.zeros(3))


TANH_ABS, TANH_STEPS = 4e-7, 7  # kernels.c's mh_tanh against np.tanh (benchmarks/fit_tanh.py: 3.6e-7, 6 steps)


def _c_tanh(x):
    y = np.empty_like(x)
    kernels.lib().mh_tanh_array(0, x.size, kernels.ptr(x), kernels.ptr(y))
    return y


@needs_c
def test_c_tanh_is_within_its_stated_error_of_numpy_everywhere():
    """The rational tanh of kernels.c on a dense grid over [-12, 12] (past the +-9 where it turns
    to +-1), tiny values down to 1e-30, and the special values: at most 4e-7 and 7 float steps
    from np.tanh, odd, never beyond +-1, +-1 at the infinities, NaN for NaN."""
    x = np.concatenate([np.linspace(-12, 12, 2_400_001), np.geomspace(1e-30, 1, 20_001),
                        -np.geomspace(1e-30, 1, 20_001), [0.0, 8.999, 9.0, 9.001, 1e30, 3e38]]).astype(np.float32)
    y, ref = _c_tanh(x), np.tanh(x)
    err = np.abs(y.astype(np.float64) - ref)
    assert err.max() <= TANH_ABS, (err.max(), x[np.argmax(err)])
    assert np.all(err <= TANH_STEPS * np.spacing(np.abs(ref))), x[np.argmax(err / np.spacing(np.abs(ref)))]
    np.testing.assert_array_equal(_c_tanh(-x), -y)                   # odd, to the bit
    assert np.all(np.abs(y) <= 1) and np.all(y[x >= 9.0001] == 1)
    special = _c_tanh(np.array([np.inf, -np.inf, np.nan, -0.0], np.float32))
    assert special[0] == 1 and special[1] == -1 and np.isnan(special[2])
    assert special[3] == 0 and np.signbit(special[3])
    assert np.mean(err) < 1e-7  # typically about one float step, not the worst case everywhere


@needs_c
def test_c_tanh_inside_layer_norm_is_the_elementwise_c_tanh():
    """With gamma = 0 the LayerNorm's output is beta, so its tanh is the C tanh of beta itself:
    the same bits as mh_tanh_array, and so within the stated error of NumPy."""
    D = 200_001
    beta = np.concatenate([np.linspace(-20, 20, D - 50_001), np.linspace(-0.3, 0.3, 50_001)]).astype(np.float32)
    x = nn.Tensor(_f32(np.random.default_rng(0), (2, D)))
    y = ad.layer_norm(x, nn.Tensor(np.zeros(D, np.float32)), nn.Tensor(beta), activation="tanh").data
    np.testing.assert_array_equal(y, np.broadcast_to(_c_tanh(beta), y.shape))
    ref = np.tanh(beta)
    assert np.all(np.abs(y - ref) <= TANH_STEPS * np.spacing(np.abs(ref))), np.abs(y - ref).max()
    assert np.all(np.abs(y) <= 1) and np.all(y[:, beta == 0] == 0)


@needs_c
def test_c_crop_and_decode_of_codes_equals_the_numpy_take_and_decode_bit_for_bit():
    from minihil import vision
    rng = np.random.default_rng(0)
    codes = rng.integers(0, 256, (12, 5, 6, 7), dtype=np.uint8)
    scale = rng.uniform(0.1, 2.0, 5).astype(np.float32)
    for batch in (codes, codes[1::3]):  # contiguous, and a strided view of every third row
        fast, ref_numpy = _both(lambda: (vision.random_crop_codes(batch, 2, np.random.default_rng(7), scale),
                                       vision.decode_codes(batch, scale)))
        for a, b in zip(fast, ref_numpy):  # (crop, no-crop decode) from C and from NumPy
            assert a.dtype == np.float32 and a.shape == (5, len(batch), 6, 7)
            np.testing.assert_array_equal(a, b)
        ref = np.multiply(vision.random_crop_codes(batch, 2, np.random.default_rng(7)),  # uint8 crop
                          scale.reshape(-1, 1, 1, 1), dtype=np.float32)
        np.testing.assert_array_equal(fast[0], ref)
        np.testing.assert_array_equal(fast[1], np.multiply(batch.transpose(1, 0, 2, 3), scale.reshape(-1, 1, 1, 1),
                                                            dtype=np.float32))


@needs_c
@pytest.mark.parametrize("shape, pad", [((3, 2, 1, 1), 2),       # one cell: every read is an edge
                                        ((4, 3, 5, 3), 4),       # offsets beyond the map's width
                                        ((9, 32, 16, 16), 1),    # the backbone's code maps
                                        ((2, 1, 3, 300), 3)])    # rows longer than a vector loop
def test_c_crop_and_decode_equals_numpy_at_the_edges_of_its_loops(shape, pad):
    from minihil import vision
    rng = np.random.default_rng(1)
    codes = rng.integers(0, 256, shape, dtype=np.uint8)
    scale = rng.uniform(0.1, 2.0, shape[1]).astype(np.float32)
    fast, ref = _both(lambda: vision.random_crop_codes(codes, pad, np.random.default_rng(5), scale))
    assert fast.shape == (shape[1], shape[0]) + shape[2:]
    np.testing.assert_array_equal(fast, ref)


def test_the_agents_polyak_step_moves_every_target_weight_by_tau():
    """RLPDAgent's Polyak step runs inside the critics' Adam pass (the target's flat span): every target
    parameter must end at (1 - tau) target + tau critic, the law of optim.polyak_update."""
    agent, batch = _agent_and_batch(3, fused=True)
    tau = agent.config.tau
    before = agent.target_critic.state_dict()
    agent._critic_step({k: v[:32] for k, v in batch.items()})
    after, critic = agent.target_critic.state_dict(), agent.critic.state_dict()
    for k, v in before.items():
        expect = (v * np.float32(1 - tau) + critic[k] * np.float32(tau)).astype(np.float32)
        np.testing.assert_allclose(after[k], expect, rtol=0, atol=1e-7, err_msg=k)
        assert not np.array_equal(after[k], v) or np.array_equal(critic[k], v), k


@pytest.mark.parametrize("use_c", [True, False])
@pytest.mark.parametrize("threads", [1, 2])
def test_adam_step_with_polyak_equals_the_step_then_polyak_bit_for_bit(use_c, threads, monkeypatch):
    """Adam.step(polyak=(target, tau)) moves target toward the first target.size new weights in
    the same pass: the same bits as the step followed by polyak_arrays, on the C path and the
    NumPy path, in one piece and split over two threads (a split inside and outside the target)."""
    if use_c and not kernels.available():
        pytest.skip("minihil._kernels is not built")
    monkeypatch.setattr(optim, "THREADS", threads)
    monkeypatch.setattr(optim, "MIN_PARALLEL_SIZE", 16)
    rng = np.random.default_rng(5)
    shapes = [(7, 30), (30,), (13,)]  # the target covers the first two parameters (240 of 253 weights)
    start, grads = [_f32(rng, s) for s in shapes], [[_f32(rng, s) for s in shapes] for _ in range(3)]
    target0 = _f32(rng, (240,))
    previous = kernels.use_c(use_c)
    try:
        results = []
        for merged in (True, False):
            params = [nn.Parameter(w.copy()) for w in start]
            opt, target = nn.Adam(params, lr=1e-2), target0.copy()
            for g in grads:
                opt.zero_grad()
                for p, gp in zip(params, g):
                    p.grad = gp
                if merged:
                    opt.step(polyak=(target, 0.05))
                else:
                    opt.step()
                    nn.polyak_arrays(target, opt._data[:240], 0.05)
            results.append([target, opt._data.copy(), opt.m.copy(), opt.v.copy()])
    finally:
        kernels.use_c(previous)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(results[0][0], target0)
    with pytest.raises(ValueError, match="polyak"):
        opt.step(polyak=(np.zeros(254, np.float32), 0.05))  # longer than the buffer
    with pytest.raises(ValueError, match="polyak"):
        opt.step(polyak=(target, 1.5))


@pytest.mark.parametrize("use_c", [True, False])
def test_adam_refuses_read_only_targets_and_bad_moments_and_follows_replaced_ones(use_c):
    """A hostile review's probes: a read-only Polyak target (the C loop wrote through it: a
    segfault for a read-only memory map), m and v replaced by the caller (the C loop kept
    updating the old arrays), and a deep copy of an optimiser after its first step (its C pointers
    could not be copied: a TypeError). Each refusal changes no weight."""
    if use_c and not kernels.available():
        pytest.skip("minihil._kernels is not built")
    import copy
    rng = np.random.default_rng(6)
    previous = kernels.use_c(use_c)
    try:
        params = [nn.Parameter(_f32(rng, (40,)))]
        opt = nn.Adam(params, lr=1e-2)

        def step(**kwargs):
            opt.zero_grad()
            params[0].grad = np.ones(40, np.float32)
            opt.step(**kwargs)
        step()
        before = (opt._data.copy(), opt.t)
        frozen = np.zeros(40, np.float32)
        frozen.flags.writeable = False
        for bad, why in (((frozen, 0.5), "read-only"), ((frozen,), "pair"), (0.5, "pair")):
            with pytest.raises(ValueError, match=why):
                step(polyak=bad)
        with pytest.raises(ValueError, match="read-only"):
            nn.polyak_arrays(frozen, np.ones(40, np.float32), 0.5)
        np.testing.assert_array_equal(opt._data, before[0])
        assert opt.t == before[1]
        twin = copy.deepcopy(opt)  # (after a step: the C pointers are not copied, the copy makes its own)
        opt.m, opt.v = np.zeros_like(opt.m), np.zeros_like(opt.v)  # replaced: the step must use these
        step()
        assert np.all(opt.m > 0) and np.all(opt.v > 0)
        assert twin._pointers is None and twin.t == opt.t - 1  # (a copy of the state, e.g. a snapshot)
        opt.m = np.zeros(3, np.float32)  # too short: the C loop would write past it
        with pytest.raises(ValueError, match="m must be"):
            step()
    finally:
        kernels.use_c(previous)
