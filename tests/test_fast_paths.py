"""The engine's cheaper ways to compute the same numbers (issue 13, the fixed cost of an update):
each against the NumPy call it replaces (values, dtypes, edge cases). No timing here."""
import threading

import numpy as np
import pytest

from minihil import autodiff as ad
from minihil import nn, optim, rlpd


def _values(dtype):
    x = np.concatenate([np.linspace(-100, 100, 2001), [0.0, 1e-8, -1e-8, 1e-30, 88.0, -88.0, 700.0, -700.0]])
    return x.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_softplus_equals_logaddexp(dtype):
    x = _values(dtype)
    got = ad.softplus(ad.Tensor(x)).data
    ref = np.logaddexp(0, x.astype(np.float64))
    assert got.dtype == dtype and got.shape == x.shape
    tiny = np.finfo(dtype).tiny
    np.testing.assert_allclose(got, ref, rtol=4 * np.finfo(dtype).eps, atol=tiny)
    assert np.all(np.isfinite(got))


def test_softplus_of_a_scalar_and_of_an_empty_array():
    x = ad.Tensor(np.array(-3.0), requires_grad=True)
    y = ad.softplus(x)
    assert y.shape == ()
    np.testing.assert_allclose(y.data, np.logaddexp(0, -3.0), rtol=1e-15)
    y.backward()
    np.testing.assert_allclose(x.grad, 1 / (1 + np.exp(3.0)))
    assert ad.softplus(ad.Tensor(np.zeros((0, 3), np.float32))).shape == (0, 3)


def test_softplus_keeps_nan_and_infinities():
    got = ad.softplus(ad.Tensor(np.array([np.nan, np.inf, -np.inf], np.float32))).data
    assert np.isnan(got[0]) and got[1] == np.inf and got[2] == 0.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("axis", [None, 0, -1, (0, 2)])
@pytest.mark.parametrize("keepdims", [False, True])
def test_sum_and_mean_give_numpys_bits(dtype, axis, keepdims):
    x = np.random.default_rng(3).standard_normal((4, 5, 6)).astype(dtype)
    s = ad.sum_(ad.Tensor(x), axis, keepdims).data
    m = ad.mean(ad.Tensor(x), axis, keepdims).data
    for got, ref in ((s, np.sum(x, axis=axis, keepdims=keepdims)), (m, np.mean(x, axis=axis, keepdims=keepdims))):
        ref = np.asarray(ref)
        assert got.dtype == ref.dtype and got.shape == ref.shape
        assert np.array_equal(got, ref)


def test_the_gradient_of_a_full_mean_and_sum_fills_the_input_shape():
    x = ad.Tensor(np.ones((3, 4), np.float32), requires_grad=True)
    (ad.mean(x) + ad.sum_(x) * 2.0).backward()
    assert x.grad.shape == (3, 4)
    np.testing.assert_allclose(x.grad, np.full((3, 4), 1 / 12 + 2), rtol=1e-6)


def test_clip_gives_np_clips_values_nan_included():
    x = np.array([-30, -20, -1, 0, 2, 3, np.nan, np.inf, -np.inf], np.float32)
    got = ad.clip(ad.Tensor(x), -20.0, 2.0).data
    ref = np.clip(x, -20.0, 2.0)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, ref)  # NaN in the same place (assert_array_equal treats NaN == NaN)


def test_concat_records_integer_column_edges_of_its_parts():
    a, b = ad.Tensor(np.zeros((2, 5), np.float32)), ad.Tensor(np.zeros((2, 3), np.float32), requires_grad=True)
    out = ad.concat([a, b], axis=-1)
    tensors, edges, needs = out._parts
    assert edges == (0, 5, 8) and all(type(e) is int for e in edges)
    assert tensors == (a, b) and needs == (False, True)
    out.sum().backward()
    np.testing.assert_array_equal(b.grad, np.ones((2, 3)))


def test_topological_order_lists_each_node_once_after_its_parents():
    x = ad.Tensor(np.ones(3), requires_grad=True)
    a, b = x * 2.0, ad.exp(x)
    c = a * b + a  # a diamond: a reached twice
    order = ad._topological_order(c)
    assert len(order) == len(set(map(id, order))) == 5
    pos = {id(n): i for i, n in enumerate(order)}
    for node in order:
        for p in node._parents:
            assert pos[id(p)] < pos[id(node)]
    c.sum().backward()
    np.testing.assert_allclose(x.grad, 2 * np.exp(1) + 2 * np.exp(1) + 2)


def test_graph_building_is_on_by_default_in_a_new_thread_even_inside_no_grad():
    seen = []
    x = ad.Tensor(np.ones(2), requires_grad=True)
    with ad.no_grad():
        t = threading.Thread(target=lambda: seen.append((x * 2.0).requires_grad))
        t.start()
        t.join()
        seen.append((x * 2.0).requires_grad)
    assert seen == [True, False] and (x * 2.0).requires_grad


def test_ensemble_stats_equal_numpys_mean_and_std():
    q = np.random.default_rng(5).standard_normal((10, 256)).astype(np.float32) * 3 + 1
    for e in (1, 2, 10):
        mean, std = rlpd._ensemble_stats(q[:e])
        assert mean == float(q[:e].mean()) and std == float(q[:e].std(axis=0).mean())


def test_polyak_arrays_equals_polyak_update_and_checks_tau():
    rng = np.random.default_rng(0)
    for n in (10, optim.MIN_PARALLEL_SIZE + 7):  # the NumPy line and the C pass
        t, s = rng.standard_normal(n).astype(np.float32), rng.standard_normal(n).astype(np.float32)
        target = nn.Parameter(t.copy())
        nn.polyak_arrays(t, s, 0.3)
        nn.polyak_update([target], [nn.Parameter(s)], 0.3)
        np.testing.assert_array_equal(t, target.data)
        assert not np.array_equal(t, s)
    p_t, p_s = nn.Parameter(np.ones(4, np.float32)), nn.Parameter(np.zeros(4, np.float32))
    expect = p_t.data.copy()
    nn.polyak_update([p_t], [p_s], 0.25)
    a = expect.copy()
    nn.polyak_arrays(a, p_s.data, 0.25)
    np.testing.assert_array_equal(a, p_t.data)
    for tau in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="tau"):
            nn.polyak_arrays(a, p_s.data, tau)
    np.testing.assert_array_equal(a, p_t.data)  # nothing changed by the refused calls


def test_the_batch_check_finds_one_non_finite_value_and_passes_huge_finite_ones():
    """RLPDAgent._check_batch sums each array first (a NaN or inf makes the sum non-finite) and
    looks at every element only then: a lone inf, +inf and -inf together, and a NaN are caught;
    values whose sum overflows but which are all finite pass."""
    D, A, n = 5, 2, 8
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(8, 8), batch_size=4)
    agent = rlpd.RLPDAgent(D, A, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    batch = dict(obs=rng.standard_normal((n, D)), action=rng.uniform(-1, 1, (n, A)), reward=np.zeros(n),
                 next_obs=rng.standard_normal((n, D)), mask=np.ones(n))
    assert agent._check_batch(batch)["obs"].dtype == np.float32
    for key, bad in (("obs", [np.inf]), ("next_obs", [np.inf, -np.inf]), ("action", [np.nan]), ("mask", [-np.inf])):
        b = {k: v.copy() for k, v in batch.items()}
        b[key].reshape(-1)[:len(bad)] = bad
        with pytest.raises(ValueError, match=f"batch\\['{key}'\\] contains NaN or inf"):
            agent._check_batch(b)
    huge = {k: v.copy() for k, v in batch.items()}
    huge["obs"][:] = 3e38  # finite in float32; their float32 sum is inf
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.add.reduce(huge["obs"].astype(np.float32), axis=None))
    assert agent._check_batch(huge)["obs"].max() == np.float32(3e38)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_constants_in_binary_ops_give_the_bits_of_their_array_in_the_tensors_dtype(dtype):
    """add/sub/mul/div with a Python number or an array constant use it as it is (no Tensor is
    made for it): the same values and dtype as with the constant as an array of the tensor's
    dtype, a gradient only into the tensor, and two constants still make a float32 tensor."""
    rng = np.random.default_rng(0)
    x = nn.Tensor(rng.standard_normal((3, 4)).astype(dtype), requires_grad=True)
    c = rng.standard_normal(4).astype(dtype)
    for op in (ad.add, ad.sub, ad.mul, ad.div):
        for k, const in ((0.3, np.asarray(0.3, dtype)), (-2, np.asarray(-2, dtype)), (c, c), (c.tolist(), c)):
            for args, ref in (((x, k), (x.data, const)), ((k, x), (const, x.data))):
                y = op(*args)
                expect = {ad.add: np.add, ad.sub: np.subtract, ad.mul: np.multiply, ad.div: np.divide}[op](*ref)
                assert y.dtype == dtype and y.requires_grad
                np.testing.assert_array_equal(y.data, expect)
    x.grad = None
    (ad.mul(0.5, x) - ad.div(x, 4)).sum().backward()
    np.testing.assert_allclose(x.grad, np.full(x.shape, 0.25), rtol=1e-6)
    both = ad.add(1.5, 2)
    assert both.dtype == np.float32 and both.data == 3.5 and not both.requires_grad
