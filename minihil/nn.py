"""The layers HIL-SERL's networks are built from, on top of the engine in ``minihil/autodiff.py``.

Read ``autodiff.py`` first: it holds ``Tensor``, ``Parameter``, the ops with their backwards,
``Tensor.backward()``, ``no_grad`` and ``gradcheck`` (micrograd's engine.py). This file (micrograd's
nn.py) holds what is made of them:

1. Modules (Linear, EnsembleLinear, LayerNorm, Conv2d, GroupNorm, MLP, EnsembleMLP) that hold
   ``Parameter`` tensors and find them by walking their attributes (``named_parameters``).
2. ``save`` / ``load`` / ``write_npz``: a module's parameters to and from an .npz file, no pickle.

For convenience every public name of the engine and of ``minihil/optim.py`` (Adam over one flat
buffer, the Polyak update) is re-exported here, so the rest of minihil writes ``from minihil import
nn`` and uses ``nn.Tensor``, ``nn.conv2d``, ``nn.Adam``: these are the very same objects as
``autodiff.Tensor``, ``autodiff.conv2d``, ``optim.Adam``.
"""
import os

import numpy as np

# The engine and the optimizer, re-exported so that nn.X keeps working for every name (see above).
from minihil.autodiff import (  # noqa: F401
    GradcheckError, Parameter, Tensor, abs_, add, avg_pool2d, bce_with_logits, clip, concat, conv2d,
    div, einsum, exp, gather, getitem, gradcheck, group_norm, layer_norm, linear, linear_layer_norm, log,
    log_softmax,
    matmul, max_pool2d, maximum, mean, minimum, mul, no_grad, power, relu, reshape, sigmoid,
    softplus, sqrt, square, stack, sub, sum_, tanh, transpose)
from minihil.fused import layer_norm_mlp  # noqa: F401
from minihil.optim import Adam, flat_span, pack_parameters, polyak_arrays, polyak_update, split_work  # noqa: F401
from minihil.npzfile import read_npz  # noqa: F401  (re-exported: every loader's checks)


# ========================================== modules =============================================

class Module:
    """A container of Parameters and sub-modules (found by walking attributes, lists included).

    Not thread-safe: a forward/backward in one thread and a load_state_dict or optimizer step in
    another race on the same arrays (the actor and learner share snapshots, never modules)."""

    def __call__(self, *args, **kwargs):
        return self.forward(*args, **kwargs)

    def named_parameters(self, prefix=""):
        """dict name -> Parameter, in attribute order, e.g. {'layers.0.W': ..., 'layers.0.b': ...}."""
        found, seen = {}, set()

        def visit(value, name):
            if isinstance(value, Parameter):
                if id(value) not in seen:
                    seen.add(id(value))
                    value.name = value.name or name
                    found[name] = value
            elif isinstance(value, Module):
                for k, v in vars(value).items():
                    visit(v, f"{name}.{k}" if name else k)
            elif isinstance(value, (list, tuple)):
                for i, v in enumerate(value):
                    visit(v, f"{name}.{i}")
        visit(self, prefix)
        return found

    def parameters(self):
        return list(self.named_parameters().values())

    def state_dict(self):
        """dict name -> copy of the parameter's array (safe to keep while training goes on)."""
        return {k: p.data.copy() for k, p in self.named_parameters().items()}

    def load_state_dict(self, state):
        """Copy arrays into the parameters in place (so optimizer buffers stay attached).
        Checks every name, shape, dtype (real numbers) and finiteness first: on a mismatch a
        ValueError names the parameter and nothing is changed."""
        if not isinstance(state, dict):
            raise TypeError(f"load_state_dict: expected a dict of arrays, got {type(state).__name__}")
        params = self.named_parameters()
        missing, unexpected = sorted(set(params) - set(state)), sorted(set(state) - set(params))
        if missing or unexpected:
            raise ValueError(f"load_state_dict: missing parameters {missing}, unexpected {unexpected}")
        for k, p in params.items():
            if np.shape(state[k]) != p.shape:
                raise ValueError(f"load_state_dict: {k} has shape {np.shape(state[k])}, expected {p.shape}")
            a = np.asarray(state[k])
            if a.dtype.kind not in "fiu":
                raise ValueError(f"load_state_dict: {k} has dtype {a.dtype}, expected real numbers")
            if not np.isfinite(a).all():
                raise ValueError(f"load_state_dict: {k} holds non-finite values (NaN or inf); "
                                 f"expected finite weights")
        for k, p in params.items():
            np.copyto(p.data, state[k], casting="unsafe")

    def astype(self, dtype):
        """Re-create every parameter's arrays in dtype (float64 for gradient checks). Returns self."""
        for p in self.parameters():
            p.data, p._gbuf, p._has_grad = p.data.astype(dtype), np.zeros(p.shape, dtype), False
        return self


MAX_DIM = 1 << 20           # widths, channels, kernel sizes and ensemble sizes a layer accepts
MAX_LAYER_SIZE = 1 << 28    # weights in one layer (1 GiB of float32): larger is a typo, not a net


def _check_dims(layer, **dims):
    """TypeError/ValueError naming the layer and argument unless every dim is an int in
    1..MAX_DIM (bool refused); ValueError when the layer would hold more than MAX_LAYER_SIZE
    weights. Returns the dims as Python ints, in order."""
    out = []
    for name, n in dims.items():
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise TypeError(f"{layer}: {name} must be an int, got {type(n).__name__} {n!r}")
        if not 1 <= n <= MAX_DIM:
            raise ValueError(f"{layer}: {name} must be in 1..{MAX_DIM}, got {n}")
        out.append(int(n))
    if np.prod(out, dtype=np.float64) > MAX_LAYER_SIZE:
        raise ValueError(f"{layer}: {dict(zip(dims, out))} makes more than {MAX_LAYER_SIZE} weights")
    return out


def _check_eps(layer, eps):
    if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating)) or not 0 < eps < 1:
        raise ValueError(f"{layer}: eps must be a number in (0, 1), got {eps!r}")
    return float(eps)


def _uniform(rng, fan_in, shape):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)), the usual default for linear and conv layers."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"expected an np.random.Generator for initialisation, got {type(rng).__name__}")
    bound = 1.0 / np.sqrt(fan_in)
    return rng.uniform(-bound, bound, size=shape).astype(np.float32)


class Linear(Module):
    """y = x @ W + b. x: (..., in_f) -> (..., out_f); W: (in_f, out_f), b: (out_f,)."""

    def __init__(self, in_f, out_f, rng, bias=True):
        in_f, out_f = _check_dims("Linear", in_f=in_f, out_f=out_f)
        self.W = Parameter(_uniform(rng, in_f, (in_f, out_f)))
        self.b = Parameter(_uniform(rng, in_f, (out_f,))) if bias else None

    def forward(self, x):
        return linear(x, self.W, self.b)


class EnsembleLinear(Module):
    """E independent linear layers evaluated as one stacked matmul.
    x: (B, in_f) (the same input for every member) or (E, B, in_f) -> (E, B, out_f).
    W: (E, in_f, out_f), b: (E, 1, out_f): no weight is shared between members."""

    def __init__(self, E, in_f, out_f, rng, bias=True):
        E, in_f, out_f = _check_dims("EnsembleLinear", E=E, in_f=in_f, out_f=out_f)
        self.E = E
        self.W = Parameter(_uniform(rng, in_f, (E, in_f, out_f)))
        self.b = Parameter(_uniform(rng, in_f, (E, 1, out_f))) if bias else None

    def check_input(self, x):
        if x.ndim == 3 and x.shape[0] != self.E:
            raise ValueError(f"EnsembleLinear: input shape {x.shape} has {x.shape[0]} members, "
                             f"expected {self.E}")

    def forward(self, x):
        self.check_input(x)
        return linear(x, self.W, self.b)


class LayerNorm(Module):
    """Normalise the last axis (dim) and apply a learned scale/shift: (D,) shared, or with
    ensemble=E one per member of shape (E, 1, D) for inputs (E, B, D)."""

    def __init__(self, dim, ensemble=None, eps=1e-5):
        dim, = _check_dims("LayerNorm", dim=dim)
        if ensemble is not None:
            ensemble, _ = _check_dims("LayerNorm", ensemble=ensemble, dim=dim)
        eps = _check_eps("LayerNorm", eps)
        shape = (dim,) if ensemble is None else (ensemble, 1, dim)
        self.gamma = Parameter(np.ones(shape, np.float32))
        self.beta = Parameter(np.zeros(shape, np.float32))
        self.eps = eps

    def forward(self, x):
        return layer_norm(x, self.gamma, self.beta, self.eps)


class Conv2d(Module):
    """Convolution on NHWC input: (B, H, W, in_c) -> (B, Ho, Wo, out_c); W: (k, k, in_c, out_c)."""

    def __init__(self, in_c, out_c, k, stride=1, padding=0, rng=None, bias=True):
        in_c, out_c, k, stride = _check_dims("Conv2d", in_c=in_c, out_c=out_c, k=k, stride=stride)
        if in_c * k * k * out_c > MAX_LAYER_SIZE:
            raise ValueError(f"Conv2d: {k}x{k}x{in_c}x{out_c} makes more than {MAX_LAYER_SIZE} weights")
        if isinstance(padding, bool) or not isinstance(padding, (int, np.integer)) or not 0 <= padding <= MAX_DIM:
            raise ValueError(f"Conv2d: padding must be an int in 0..{MAX_DIM}, got {padding!r}")
        self.stride, self.padding = stride, int(padding)
        self.W = Parameter(_uniform(rng, in_c * k * k, (k, k, in_c, out_c)))
        self.b = Parameter(_uniform(rng, in_c * k * k, (out_c,))) if bias else None

    def forward(self, x):
        return conv2d(x, self.W, self.b, self.stride, self.padding)


class GroupNorm(Module):
    """group_norm with learned per-channel scale and shift: (B, H, W, C) -> same shape."""

    def __init__(self, num_groups, channels, eps=1e-5):
        num_groups, channels = _check_dims("GroupNorm", num_groups=num_groups, channels=channels)
        if channels % num_groups:
            raise ValueError(f"GroupNorm: channels ({channels}) must be a multiple of num_groups ({num_groups})")
        self.num_groups, self.eps = num_groups, _check_eps("GroupNorm", eps)
        self.gamma = Parameter(np.ones(channels, np.float32))
        self.beta = Parameter(np.zeros(channels, np.float32))

    def forward(self, x):
        return group_norm(x, self.num_groups, self.gamma, self.beta, self.eps)


ACTIVATIONS = {"tanh": tanh, "relu": relu, "sigmoid": sigmoid, None: lambda x: x, "none": lambda x: x}


def _activation(name):
    if name is not None and not isinstance(name, str) or name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; expected one of {sorted(map(str, ACTIVATIONS))}")
    return ACTIVATIONS[name]


class MLP(Module):
    """sizes = [in, h1, ..., out]. Hidden layers: Linear -> LayerNorm (if layer_norm) -> activation;
    the last layer is a plain Linear (then final_activation if given). (..., in) -> (..., out)."""

    def __init__(self, sizes, rng, layer_norm=True, activation="tanh", final_activation=None):
        if isinstance(sizes, (str, bytes)) or not hasattr(sizes, "__len__") or len(sizes) < 2:
            raise ValueError(f"MLP: sizes must list at least [in, out], got {sizes!r}")
        sizes = [_check_dims("MLP", **{f"sizes[{i}]": n})[0] for i, n in enumerate(sizes)]
        self.act, self.final_act = _activation(activation), _activation(final_activation)
        self.activation = activation
        self.layers = [self._linear(i, o, rng) for i, o in zip(sizes[:-1], sizes[1:])]
        self.norms = [self._norm(h) for h in sizes[1:-1]] if layer_norm else []

    def _linear(self, i, o, rng):
        return Linear(i, o, rng)

    def _norm(self, h):
        return LayerNorm(h)

    fused = True
    """The whole MLP as one fused.layer_norm_mlp node (same math; LayerNorm MLPs with tanh or
    relu); False: the plain composition Linear -> LayerNorm -> activation of three nodes per
    hidden layer (the reference the tests compare with)."""

    def fused_layers(self, take=lambda p: p):
        """The (hidden, out) arguments of fused.layer_norm_mlp for this MLP, each parameter passed
        through take (e.g. to select ensemble members), or None when it cannot be fused."""
        if not (self.fused and self.norms and self.activation in ("tanh", "relu")):
            return None
        kinds = {type(layer) for layer in self.layers}
        if len(kinds) != 1 or kinds.pop() not in (Linear, EnsembleLinear):
            return None  # e.g. an ensemble whose output layer is a shared Linear: the plain nodes
        hidden = [(take(layer.W), None if layer.b is None else take(layer.b), take(norm.gamma), take(norm.beta), norm.eps)
                  for layer, norm in zip(self.layers[:-1], self.norms)]
        out = self.layers[-1]
        return hidden, (take(out.W), None if out.b is None else take(out.b))

    def forward(self, x):
        fused = self.fused_layers()
        if fused is not None:
            if isinstance(self.layers[0], EnsembleLinear):
                self.layers[0].check_input(x)
            return self.final_act(layer_norm_mlp(x, *fused, activation=self.activation))
        for k, layer in enumerate(self.layers[:-1]):
            x = layer(x)
            if self.norms:
                x = self.act(self.norms[k](x))
            else:
                x = self.act(x)
        return self.final_act(self.layers[-1](x))


class EnsembleMLP(MLP):
    """E independent MLPs (every layer, the output layer included, has its own weights per member).
    x: (B, in) or (E, B, in) -> (E, B, out)."""

    def __init__(self, E, sizes, rng, layer_norm=True, activation="tanh", final_activation=None):
        self.E, = _check_dims("EnsembleMLP", E=E)
        super().__init__(sizes, rng, layer_norm, activation, final_activation)

    def _linear(self, i, o, rng):
        return EnsembleLinear(self.E, i, o, rng)

    def _norm(self, h):
        return LayerNorm(h, ensemble=self.E)


# ===================================== saving and loading =======================================

def write_npz(path, arrays):
    """np.savez of the dict ``arrays`` to exactly ``path`` (np.savez on a name would append
    ".npz"), plain arrays only, no pickle. The file is written next to path and then renamed,
    so a crash mid-write leaves any older file intact."""
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def save(path, module):
    """Write module.state_dict() to the .npz file path (see write_npz: exact path, atomic)."""
    write_npz(path, module.state_dict())


def load(path, module):
    """Load an .npz written by save into module (in place). Never unpickles anything.

    The file is checked by ``npzfile.read_npz`` before the module is touched: it must hold
    exactly the module's parameter names, with their shapes (checked on the headers, before any
    array is read), as finite floating-point numbers. Otherwise a ValueError names the file and
    what differs, and the module is unchanged."""
    if not isinstance(module, Module):
        raise TypeError(f"nn.load: module must be an nn.Module, got {type(module).__name__}")
    expect = {k: (p.shape, "f") for k, p in module.named_parameters().items()}
    state = read_npz(path, "network weights", "save it again with nn.save(path, module) from a "
                     "module of the same architecture", expect=expect, allow_extra=False)
    module.load_state_dict(state)
    return module
