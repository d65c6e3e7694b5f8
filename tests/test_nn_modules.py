"""Modules, Adam, Polyak updates and saving/loading of minihil.nn (the ops are in test_autodiff.py)."""
import numpy as np
import pytest

from minihil import nn


def rng(seed=0):
    return np.random.default_rng(seed)


def X(shape, seed=1):
    return nn.Tensor(rng(seed).standard_normal(shape))  # float64, no gradient


def check_module(module, *xs):
    """Gradient check of module(*xs) with respect to the inputs and every parameter (float64)."""
    module.astype(np.float64)
    params = module.parameters()
    n = len(xs)
    return nn.gradcheck(lambda *ts: module(*ts[:n]), [*xs, *params])


def test_linear_gradcheck_and_shapes():
    layer = nn.Linear(3, 4, rng())
    assert layer.W.shape == (3, 4) and layer.b.shape == (4,)
    x = X((5, 3))
    x.requires_grad = True
    assert check_module(layer, x)


def test_ensemble_linear_gradcheck_shared_and_stacked_input():
    layer = nn.EnsembleLinear(3, 4, 2, rng())
    assert layer.W.shape == (3, 4, 2) and layer.b.shape == (3, 1, 2)
    shared, stacked = X((5, 4)), X((3, 5, 4))
    shared.requires_grad = stacked.requires_grad = True
    assert check_module(layer, shared)
    assert check_module(layer, stacked)
    assert layer(shared).shape == (3, 5, 2)
    with pytest.raises(ValueError, match="members"):
        layer(X((2, 5, 4)))


def test_layer_norm_module_gradcheck_shared_and_per_member():
    ln = nn.LayerNorm(6)
    ln.gamma.data[:] = rng().uniform(0.5, 2, 6)
    assert check_module(ln, X((4, 6)))
    ens = nn.LayerNorm(6, ensemble=3)
    assert ens.gamma.shape == (3, 1, 6) and ens.beta.shape == (3, 1, 6)
    assert check_module(ens, X((3, 4, 6)))


def test_conv_groupnorm_modules_gradcheck():
    conv = nn.Conv2d(2, 3, 3, stride=2, padding=1, rng=rng())
    assert conv.W.shape == (3, 3, 2, 3)
    x = X((2, 5, 5, 2))
    x.requires_grad = True
    assert check_module(conv, x)
    assert conv(x).shape == (2, 3, 3, 3)
    gn = nn.GroupNorm(2, 4)
    assert check_module(gn, X((2, 3, 3, 4)))


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_mlp_gradcheck(activation):
    mlp = nn.MLP([3, 5, 4, 2], rng(), activation=activation, final_activation="tanh")
    assert len(mlp.layers) == 3 and len(mlp.norms) == 2
    x = X((4, 3))
    x.requires_grad = True
    assert check_module(mlp, x)


def test_mlp_without_layer_norm():
    mlp = nn.MLP([3, 5, 2], rng(), layer_norm=False)
    assert mlp.norms == [] and check_module(mlp, X((4, 3)))
    with pytest.raises(ValueError, match="activation"):
        nn.MLP([3, 2], rng(), activation="swish")


def test_ensemble_mlp_gradcheck_and_members_are_independent():
    E = 3
    net = nn.EnsembleMLP(E, [4, 6, 6, 1], rng())
    x = X((5, 4))
    x.requires_grad = True
    assert check_module(net, x)
    # every layer, the output layer included, has its own weights per member
    for name, p in net.named_parameters().items():
        assert p.shape[0] == E, name
        assert not np.allclose(p.data[0], p.data[1]) or name.startswith("norms"), name
    # the loss of member 0 alone gives gradient only to member 0's slices
    net.astype(np.float32)
    for p in net.parameters():
        p.grad = None
    net(x)[0].sum().backward()
    for name, p in net.named_parameters().items():
        assert np.any(p.grad[0] != 0), name
        assert np.all(p.grad[1:] == 0), name
    # member k equals an MLP built from member k's weights
    single = nn.MLP([4, 6, 6, 1], rng(9))
    for (name, p), (_, q) in zip(single.named_parameters().items(), net.named_parameters().items()):
        p.data[...] = q.data[1].reshape(p.shape)
    assert np.allclose(single(x).data, net(x).data[1], atol=1e-5)


def test_parameter_used_twice_accumulates():
    layer = nn.Linear(3, 3, rng())
    layer.astype(np.float64)
    assert nn.gradcheck(lambda x, W, b: layer(layer(x)), [X((2, 3)), layer.W, layer.b])


@pytest.mark.parametrize("ensemble", [None, 3])
def test_every_parameter_kind_accumulates_when_used_twice(ensemble):
    net = nn.MLP([4, 5, 2], rng()) if ensemble is None else nn.EnsembleMLP(3, [4, 5, 2], rng())
    net.astype(np.float64)
    x = X((6, 4))
    assert nn.gradcheck(lambda *p: net(x) + net(x * 2.0), net.parameters())


def test_gradients_accumulate_across_backward_calls_into_owned_buffers():
    net = nn.EnsembleMLP(2, [3, 4, 1], rng())
    opt = nn.Adam(net.parameters())  # gradients now live in the optimizer's flat buffer
    x = X((5, 3))
    net(x).sum().backward()
    once = {k: p.grad.copy() for k, p in net.named_parameters().items()}
    net(x).sum().backward()
    for k, p in net.named_parameters().items():
        assert np.allclose(p.grad, 2 * once[k], rtol=1e-5), k
    opt.zero_grad()


def test_float32_graph_keeps_float32_gradients():
    net = nn.EnsembleMLP(2, [3, 4, 1], np.random.default_rng(0))
    x = nn.Tensor(np.ones((5, 3), np.float32), requires_grad=True)
    h = net(x)
    loss = (nn.square(h - 1.0).mean() + h.max() * 0.5 + nn.log_softmax(h, axis=1).sum() * 1e-3
            + nn.minimum(h, h * 0.5).sum() + nn.maximum(h, 0.0).mean() + nn.clip(h, -1, 1).sum())
    loss.backward()
    assert loss.dtype == np.float32 and x.grad.dtype == np.float32 and h.grad.dtype == np.float32
    assert all(p.grad.dtype == np.float32 for p in net.parameters())
    minimum_ties = nn.Tensor(np.ones(2, np.float32), requires_grad=True)
    nn.minimum(minimum_ties, np.ones(2, np.float32)).sum().backward()
    assert minimum_ties.grad.dtype == np.float32 and np.allclose(minimum_ties.grad, 0.5)


def test_nn_re_exports_the_engine_and_the_optimizer():
    from minihil import autodiff, optim
    engine = [k for k, v in vars(autodiff).items()
              if not k.startswith("_") and getattr(v, "__module__", None) == autodiff.__name__]
    assert "Tensor" in engine and "conv2d" in engine and "gradcheck" in engine
    for k in engine:  # an op added to autodiff.py must be added to nn.py's import list too
        assert getattr(nn, k, None) is getattr(autodiff, k), k
    for k in ["Adam", "pack_parameters", "polyak_update", "split_work"]:
        assert getattr(nn, k, None) is getattr(optim, k), k


def test_the_engine_does_not_import_the_layers():
    import subprocess
    import sys
    code = "import sys, minihil.autodiff; assert 'minihil.nn' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------- Adam

def test_adam_matches_hand_computed_steps():
    p = nn.Parameter(np.array([1.0, -2.0], np.float32), name="w")
    opt = nn.Adam([p], lr=0.1, betas=(0.9, 0.999), eps=1e-8)
    m = v = np.zeros(2)
    w = np.array([1.0, -2.0])
    for t, g in enumerate([np.array([0.5, -1.0]), np.array([0.2, 3.0])], start=1):
        opt.zero_grad()
        (nn.Tensor(g.astype(np.float32)) * p).sum().backward()
        opt.step()
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        w = w - 0.1 * (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
        assert np.allclose(p.data, w, atol=1e-6)


def test_adam_first_step_is_lr_times_sign():
    p = nn.Parameter(np.array([1.0, 1.0, 1.0], np.float32))
    opt = nn.Adam([p], lr=0.01)
    (p * nn.Tensor(np.array([3.0, -0.5, 100.0], np.float32))).sum().backward()
    opt.step()
    assert np.allclose(p.data, [0.99, 1.01, 0.99], atol=1e-6)


def test_adam_refuses_non_finite_gradient_and_changes_nothing():
    net = nn.MLP([2, 4, 1], rng())
    opt = nn.Adam(net.parameters(), lr=0.1)
    before = net.state_dict()
    net(X((3, 2))).sum().backward()
    net.layers[1].b.grad[0] = np.nan
    with pytest.raises(ValueError, match=r"layers\.1\.b"):
        opt.step()
    for k, v in net.state_dict().items():
        assert np.array_equal(v, before[k])
    assert opt.t == 0 and not opt.m.any()


def test_adam_parameters_live_in_one_flat_buffer():
    net = nn.EnsembleMLP(2, [3, 4, 1], rng())
    opt = nn.Adam(net.parameters())
    assert all(p.data.base is opt._data for p in net.parameters())
    net(X((5, 3))).sum().backward()
    assert all(p.grad.base is opt._grad for p in net.parameters())
    before = net.state_dict()
    opt.step()
    assert all(not np.array_equal(before[k], v) for k, v in net.state_dict().items())
    opt.zero_grad()
    assert all(p.grad is None for p in net.parameters())


def test_adam_treats_missing_gradient_as_zero():
    a, b = nn.Parameter(np.ones(2, np.float32)), nn.Parameter(np.ones(2, np.float32))
    opt = nn.Adam([a, b], lr=0.1)
    (a * 2.0).sum().backward()
    opt.step()
    assert np.allclose(b.data, 1.0) and np.allclose(a.data, 0.9)


def test_adam_detects_parameters_moved_to_another_optimizer():
    p = nn.Parameter(np.ones(2, np.float32), name="w")
    first = nn.Adam([p])
    nn.Adam([p])
    with pytest.raises(RuntimeError, match="w"):
        first.step()


# ---------------------------------------------------------------- Polyak, save/load

def test_polyak_update():
    src, tgt = nn.MLP([2, 3, 1], rng(1)), nn.MLP([2, 3, 1], rng(2))
    s0, t0 = src.state_dict(), tgt.state_dict()
    nn.polyak_update(tgt, src, tau=0.25)
    for k in s0:
        assert np.allclose(tgt.state_dict()[k], 0.75 * t0[k] + 0.25 * s0[k])
    assert all(np.array_equal(src.state_dict()[k], s0[k]) for k in s0)
    with pytest.raises(ValueError, match="differ"):
        nn.polyak_update(nn.MLP([2, 3, 3, 1], rng()), src, 0.1)
    with pytest.raises(ValueError, match="tau"):
        nn.polyak_update(tgt, src, 1.5)


def test_save_load_round_trip_without_pickle(tmp_path):
    net = nn.EnsembleMLP(2, [3, 4, 1], rng(1))
    opt = nn.Adam(net.parameters())
    path = tmp_path / "net.npz"
    nn.save(path, net)
    other = nn.EnsembleMLP(2, [3, 4, 1], rng(2))
    nn.load(path, other)
    x = X((5, 3))
    assert np.array_equal(other(x).data, net(x).data)
    with np.load(path, allow_pickle=False) as f:
        assert sorted(f.files) == sorted(net.named_parameters())
    # loading into an optimizer-owned module writes into the flat buffer in place
    nn.load(path, net)
    assert all(p.data.base is opt._data for p in net.parameters())


def test_save_writes_exactly_the_given_path(tmp_path):
    net = nn.MLP([2, 3, 1], rng())
    nn.save(tmp_path / "checkpoint", net)  # no .npz suffix added behind the caller's back
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint"]
    nn.load(tmp_path / "checkpoint", nn.MLP([2, 3, 1], rng(1)))


def test_load_rejects_mismatches_and_changes_nothing(tmp_path):
    path = tmp_path / "small.npz"
    nn.save(path, nn.MLP([3, 4, 1], rng(1)))
    net = nn.MLP([3, 5, 1], rng(2))
    before = net.state_dict()
    with pytest.raises(ValueError, match="shape"):
        nn.load(path, net)
    assert all(np.array_equal(net.state_dict()[k], v) for k, v in before.items())
    with pytest.raises(ValueError, match="missing"):
        nn.load(path, nn.MLP([3, 4, 4, 1], rng()))


def test_constructors_need_a_generator():
    with pytest.raises(ValueError, match="Generator"):
        nn.Linear(2, 3, 0)


def test_threaded_adam_equals_serial_adam(monkeypatch):
    from minihil import optim
    monkeypatch.setattr(optim, "MIN_PARALLEL_SIZE", 0)
    results = []
    for threads in (1, 3):
        monkeypatch.setattr(optim, "THREADS", threads)
        net = nn.MLP([3, 8, 2], rng(1))
        opt = nn.Adam(net.parameters(), lr=0.01)
        for _ in range(3):
            opt.zero_grad()
            nn.square(net(X((4, 3)))).mean().backward()
            opt.step()
        results.append(net.state_dict())
    for k in results[0]:
        assert np.array_equal(results[0][k], results[1][k]), k


def test_adam_refuses_infinite_gradient_too():
    p = nn.Parameter(np.ones(3, np.float32), name="log_alpha")
    opt = nn.Adam([p])
    (p * np.array([1.0, np.inf, 1.0], np.float32)).sum().backward()
    with pytest.raises(ValueError, match="log_alpha"):
        opt.step()
    assert np.array_equal(p.data, np.ones(3))


def test_threaded_work_still_runs_in_a_forked_child(monkeypatch):
    import multiprocessing
    from minihil import optim
    monkeypatch.setattr(optim, "MIN_PARALLEL_SIZE", 0)
    monkeypatch.setattr(optim, "THREADS", 2)
    optim.split_work(lambda lo, hi: None, 4)  # the parent's pool exists now
    ctx = multiprocessing.get_context("fork")
    child = ctx.Process(target=optim.split_work, args=(lambda lo, hi: None, 4))
    child.start()
    child.join(timeout=10)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0
