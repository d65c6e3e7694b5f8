"""The engine: reverse-mode automatic differentiation over NumPy arrays (micrograd's engine.py).

Every network in minihil (the critic ensemble and actor of RLPD, the grasp critic, the vision
encoder, the reward classifier) is trained with this file; the layers built on it (Linear,
LayerNorm, MLP, ...) are in ``minihil/nn.py``. Read this file for how gradients are computed, and
nn.py for how the networks are put together. This file has three parts:

1. ``Tensor``: an array plus the recipe for its gradient. Each operation computes its forward value
   and, right next to it, a ``backward(g)`` closure that receives the gradient ``g`` of the loss
   with respect to the op's output and adds the gradients of its inputs into them. ``g`` is never
   modified in place: it may be shared by several inputs. ``Parameter`` is a Tensor that a
   module owns and an optimizer (``minihil/optim.py``) updates.
2. ``Tensor.backward()``: walks the graph in reverse topological order. The sort is iterative, so
   a graph 10,000 nodes deep does not hit Python's recursion limit. ``no_grad()`` switches graph
   building off (for targets and acting).
3. The differentiable ops (elementwise, reductions, indexing, matmul, linear, einsum, layer_norm,
   group_norm, log_softmax, bce_with_logits, conv2d, pooling) and ``gradcheck``, which holds every
   backward against finite differences.

This file imports nothing from nn.py (layers sit on the engine, never the other way round); every
public name here is also reachable as ``nn.<name>`` (``nn.Tensor``, ``nn.conv2d``, ...).

Speed: the critic update is dominated by stacked matmuls, LayerNorm and Adam, so ``linear`` and
``layer_norm`` are single fused nodes with hand-written backwards, and gradients of parameters are
written straight into their (flat-buffer) gradient storage with ``out=`` where possible.
"""
import contextlib
import math
import threading

import numpy as np

from minihil import kernels  # the C loops of layer_norm (minihil/kernels.c)
from minihil import optim as _optim  # its MIN_PARALLEL_SIZE, read on each call (tests change it)
from minihil.optim import split_work  # cuts big elementwise work over two threads

# Whether ops record a graph. Per thread, so that an actor thread acting under no_grad() cannot
# switch off graph building in a learner thread of the same process. The class attribute is every
# thread's default (a plain attribute read: this is asked on every op).
class _Mode(threading.local):
    enabled = True


_mode = _Mode()


def _grad_enabled():
    return _mode.enabled


@contextlib.contextmanager
def no_grad():
    """Inside this context (in this thread), operations build no graph: for targets and acting."""
    previous, _mode.enabled = _grad_enabled(), False
    try:
        yield
    finally:
        _mode.enabled = previous


def _as_array(x, like=None):
    """An ndarray for x: float64 is kept, everything else becomes float32 (or like's dtype)."""
    if isinstance(x, Tensor):
        return x.data
    if isinstance(x, np.ndarray) and x.dtype in (np.float32, np.float64):
        return x
    dtype = like.dtype if like is not None else np.float32
    return np.asarray(x, dtype=dtype)


def _unbroadcast(g, shape):
    """Sum g over the axes that broadcasting added or stretched, so that g.shape == shape."""
    if g.shape == shape:
        return g
    extra = g.ndim - len(shape)
    stretched = tuple(i + extra for i, n in enumerate(shape) if n == 1 and g.shape[i + extra] != 1)
    axes = tuple(range(extra)) + stretched
    g = g.sum(axis=axes, keepdims=True) if axes else g
    return g.reshape(shape)


class Tensor:
    """An array (``.data``, float32 unless given float64) and, after backward, its ``.grad``."""

    __slots__ = ("data", "grad", "requires_grad", "_parents", "_backward", "_owned", "name", "_parts")
    __array_priority__ = 1000  # so that ndarray + Tensor calls Tensor.__radd__

    def __init__(self, data, requires_grad=False, name=None):
        self.data = _as_array(data)
        self.grad = None
        self.requires_grad = requires_grad
        self._parents = ()
        self._backward = None
        self._owned = False  # True when self.grad is an array this tensor may add into in place
        self.name = name
        self._parts = None  # set by concat on the last axis: (tensors, edges, needs), see concat

    @classmethod
    def _make(cls, data, parents, backward):
        """The output of an op: tracks parents only when some input needs a gradient."""
        out = Tensor.__new__(Tensor)
        if not isinstance(data, np.ndarray):  # NumPy turns 0-d results into scalars
            data = np.asarray(data)
        out.data, out.grad, out._owned, out.name, out._parts = data, None, False, None, None
        tracked = None
        if _mode.enabled:
            for p in parents:  # a plain loop first: most nodes of a no-grad pass track nothing
                if p.requires_grad:
                    tracked = [p for p in parents if p.requires_grad]
                    break
        if tracked:
            # Which inputs get a gradient is decided here, when the graph is built (each op's
            # backward captured the same flags), even if requires_grad changes before backward().
            out.requires_grad, out._backward, out._parents = True, backward, tracked
        else:
            out.requires_grad, out._parents, out._backward = False, (), None
        return out

    def _accum(self, g):
        """self.grad += g without ever changing g in place (g may be shared with other inputs)."""
        if self.grad is None:
            self.grad, self._owned = g, False
        elif self._owned:
            self.grad += g
        else:
            self.grad, self._owned = self.grad + g, True

    def _fresh_buffer(self):
        """An array the caller may overwrite with this tensor's whole gradient, or None."""
        return None

    shape = property(lambda self: self.data.shape)
    size = property(lambda self: self.data.size)
    ndim = property(lambda self: self.data.ndim)
    dtype = property(lambda self: self.data.dtype)
    T = property(lambda self: self.transpose())

    def __repr__(self):
        return f"Tensor(shape={self.shape}, dtype={self.dtype}, requires_grad={self.requires_grad})"

    def __len__(self):
        return len(self.data)

    def numpy(self):
        return self.data

    def item(self):
        return self.data.item()

    def detach(self):
        """The same values as a graph leaf: no gradient flows back through it."""
        return Tensor(self.data)

    def backward(self, grad=None):
        """Accumulate d(self)/d(leaf) into every leaf's .grad (self must be a scalar if grad is None)."""
        if grad is None:
            if self.data.size != 1:
                raise ValueError(f"backward: grad can be omitted only for a scalar, got shape {self.shape}")
            grad = np.ones(self.data.shape, self.data.dtype)
        grad = _as_array(grad, like=self.data)
        if grad.shape != self.shape:
            raise ValueError(f"backward: grad has shape {grad.shape}, expected {self.shape}")
        order = _topological_order(self)
        self._accum(grad)
        for node in reversed(order):
            if node._backward is not None and node.grad is not None:
                node._backward(node.grad)
                node._owned = False  # its grad array now may be shared with its parents

    # ---- operators (each defined below as a function) ----
    def __add__(self, other): return add(self, other)
    def __radd__(self, other): return add(other, self)
    def __sub__(self, other): return sub(self, other)
    def __rsub__(self, other): return sub(other, self)
    def __mul__(self, other): return mul(self, other)
    def __rmul__(self, other): return mul(other, self)
    def __truediv__(self, other): return div(self, other)
    def __rtruediv__(self, other): return div(other, self)
    def __pow__(self, p): return power(self, p)
    def __matmul__(self, other): return matmul(self, other)
    def __rmatmul__(self, other): return matmul(other, self)
    def __neg__(self): return mul(self, -1.0)
    def __getitem__(self, idx): return getitem(self, idx)
    def sum(self, axis=None, keepdims=False): return sum_(self, axis, keepdims)
    def mean(self, axis=None, keepdims=False): return mean(self, axis, keepdims)
    def max(self, axis=None, keepdims=False): return _extreme(self, axis, keepdims, np.max)
    def min(self, axis=None, keepdims=False): return _extreme(self, axis, keepdims, np.min)
    def reshape(self, *shape): return reshape(self, shape[0] if len(shape) == 1 else shape)
    def transpose(self, *axes):  # x.transpose(1, 0) or x.transpose((1, 0)), as NumPy allows
        return transpose(self, axes[0] if len(axes) == 1 and not np.isscalar(axes[0]) else (axes or None))


class Parameter(Tensor):
    """A trainable leaf. Its gradient lives in ``_gbuf`` (a view into an optimizer's flat buffer
    once an Adam owns it); ``.grad`` is that buffer when a gradient arrived since ``zero_grad``."""

    __slots__ = ("_gbuf", "_has_grad")

    def __init__(self, data, name=None):
        super().__init__(data, requires_grad=True, name=name)
        self._gbuf = np.zeros_like(self.data)
        self._has_grad = False

    @property
    def grad(self):
        return self._gbuf if self._has_grad else None

    @grad.setter
    def grad(self, value):
        if value is None:
            self._has_grad = False
        else:
            np.copyto(self._gbuf, value)
            self._has_grad = True

    def _accum(self, g):
        if self._has_grad:
            self._gbuf += g
        else:
            np.copyto(self._gbuf, g)
            self._has_grad = True

    def _fresh_buffer(self):
        if self._has_grad:
            return None
        self._has_grad = True
        return self._gbuf

    def __repr__(self):
        return f"Parameter(name={self.name!r}, shape={self.shape}, dtype={self.dtype})"


def _topological_order(root):
    """Nodes reachable from root, each after all of its parents (iterative depth-first search).
    Tensors define no __eq__, so a set of them compares identities (as a set of id()s would)."""
    order, visited, stack = [], set(), [(root, False)]
    append, push, pop, seen = order.append, stack.append, stack.pop, visited.add
    while stack:
        node, parents_done = pop()
        if parents_done:
            append(node)
            continue
        if node in visited:
            continue
        seen(node)
        push((node, True))
        for p in node._parents:
            if p not in visited:
                if p._parents:
                    push((p, False))
                else:  # a leaf (a parameter, an input): it comes first, nothing to visit under it
                    seen(p)
                    append(p)
    return order


def _tensor(x, like=None):
    return x if isinstance(x, Tensor) else Tensor(_as_array(x, like=None if like is None else like.data))


def _reduce_into(t, g):
    """t.grad += g summed over the axes broadcasting added or stretched (bias-style gradients).
    The two layouts of the layers, (D,) from (..., D) and (E, 1, D) from (E, B, D), use einsum
    with out= (one read of g, no temporary)."""
    D = g.shape[-1]
    if t.shape == (D,):
        _set_or_add(t, lambda out: np.einsum("rd->d", g.reshape(-1, D), out=out, casting="same_kind"))
    elif t.ndim == 3 == g.ndim and t.shape == (g.shape[0], 1, D):
        _set_or_add(t, lambda out: np.einsum("ebd->ed", g, out=None if out is None else out.reshape(-1, D),
                                             casting="same_kind").reshape(t.shape))
    else:
        t._accum(_unbroadcast(g, t.shape))


def _set_or_add(t, compute):
    """t.grad += compute(out) where compute writes into out if given (saves a temporary)."""
    buf = t._fresh_buffer()
    if buf is not None:
        compute(buf)
    else:
        t._accum(compute(None).reshape(t.shape))


# =========================== elementwise arithmetic with broadcasting ===========================

def _binary(name, a, b, forward, grad_a, grad_b):
    a_t, b_t = isinstance(a, Tensor), isinstance(b, Tensor)
    if not (a_t or b_t):  # two constants: arrays in float32 (or a float64 one's dtype)
        a, b = Tensor(_as_array(a)), Tensor(_as_array(b))
        a_t = b_t = True
    # A constant is used as it is (no Tensor wrapper): a Python number next to an array of at
    # least one axis (NumPy computes with it in the array's dtype, exactly as with a 0-d array of
    # that dtype), else an array in the other side's dtype.
    xa = a.data if a_t else a if type(a) in (float, int) and b.data.ndim else _as_array(a, like=b.data)
    xb = b.data if b_t else b if type(b) in (float, int) and a.data.ndim else _as_array(b, like=a.data)
    try:
        data = forward(xa, xb)
    except ValueError:
        raise ValueError(f"{name}: shapes {np.shape(xa)} and {np.shape(xb)} do not broadcast") from None

    need_a, need_b = a_t and a.requires_grad, b_t and b.requires_grad  # decided now, as the graph is built

    def backward(g):
        if need_a:
            a._accum(_unbroadcast(grad_a(g, xa, xb, data), a.shape))
        if need_b:
            b._accum(_unbroadcast(grad_b(g, xa, xb, data), b.shape))
    return Tensor._make(data, (a, b) if a_t and b_t else (a,) if a_t else (b,), backward)


def add(a, b):
    return _binary("add", a, b, np.add, lambda g, x, y, z: g, lambda g, x, y, z: g)


def sub(a, b):
    return _binary("sub", a, b, np.subtract, lambda g, x, y, z: g, lambda g, x, y, z: -g)


def mul(a, b):
    return _binary("mul", a, b, np.multiply, lambda g, x, y, z: g * y, lambda g, x, y, z: g * x)


def div(a, b):
    return _binary("div", a, b, np.divide, lambda g, x, y, z: g / y, lambda g, x, y, z: -g * z / y)


def _share(wins, ties, like):
    """1 where an input won a min/max, 1/2 where it tied, 0 elsewhere (in like's dtype)."""
    return wins.astype(like.dtype) + ties.astype(like.dtype) * like.dtype.type(0.5)


def minimum(a, b):
    """Elementwise min; at ties the gradient is split equally between a and b."""
    return _binary("minimum", a, b, np.minimum,
                   lambda g, x, y, z: g * _share(x < y, x == y, g),
                   lambda g, x, y, z: g * _share(y < x, x == y, g))


def maximum(a, b):
    """Elementwise max; at ties the gradient is split equally between a and b."""
    return _binary("maximum", a, b, np.maximum,
                   lambda g, x, y, z: g * _share(x > y, x == y, g),
                   lambda g, x, y, z: g * _share(y > x, x == y, g))


def power(a, p):
    """a ** p for a constant exponent p."""
    if isinstance(p, Tensor):
        raise ValueError("power: the exponent must be a constant number, not a Tensor")
    a = _tensor(a)
    data = a.data ** p
    return Tensor._make(data, (a,), lambda g: a._accum(g * (p * a.data ** (p - 1))))


# ================================ elementwise functions =========================================

def _unary(x, data, dlocal):
    """An elementwise op whose local derivative dlocal(x_data, out_data) multiplies g."""
    x = _tensor(x)

    def backward(g):
        d = np.asarray(dlocal(x.data, data))
        d *= g  # d is a fresh array made by dlocal, so this is not a mutation of g
        x._accum(d)
    return Tensor._make(data, (x,), backward)


def exp(x):
    x = _tensor(x)
    return _unary(x, np.exp(x.data), lambda xd, y: y.copy())


def log(x):
    x = _tensor(x)
    return _unary(x, np.log(x.data), lambda xd, y: 1.0 / xd)


def tanh(x):
    """tanh, with forward and backward split over threads (it sits in every hidden layer)."""
    x = _tensor(x)
    xf = x.data.reshape(-1)
    y = np.empty_like(xf)
    if xf.size < _optim.MIN_PARALLEL_SIZE:  # one piece: no closure, no views (the policy's (B, A) actions)
        np.tanh(xf, out=y)
    else:
        split_work(lambda lo, hi: np.tanh(xf[lo:hi], out=y[lo:hi]), xf.size)

    def backward(g):
        gf = g.reshape(-1)
        d = np.empty(y.shape, np.result_type(y, g))

        def rows(lo, hi):  # d = g * (1 - y^2)
            np.multiply(y[lo:hi], y[lo:hi], out=d[lo:hi])
            np.subtract(1.0, d[lo:hi], out=d[lo:hi])
            d[lo:hi] *= gf[lo:hi]
        if y.size < _optim.MIN_PARALLEL_SIZE:
            rows(0, y.size)
        else:
            split_work(rows, y.size)
        x._accum(d.reshape(x.shape))
    return Tensor._make(y.reshape(x.shape), (x,), backward)


def relu(x):
    x = _tensor(x)
    return _unary(x, np.maximum(x.data, 0), lambda xd, y: (xd > 0).astype(xd.dtype))


def sigmoid(x):
    x = _tensor(x)
    return _unary(x, _sigmoid(x.data), lambda xd, y: y * (1.0 - y))


def _sigmoid(v):
    return 0.5 * (1.0 + np.tanh(0.5 * v))  # no overflow for large |v|


def softplus(x):
    """log(1 + e^x), computed without overflow."""
    x = _tensor(x)
    return _unary(x, _softplus(x.data), lambda xd, y: _sigmoid(xd))


def _softplus(v):
    """log(1 + e^v) = max(v, 0) + log1p(e^-|v|), in v's dtype: the same values as
    np.logaddexp(0, v) (tests/test_fast_paths.py) in a third of its time."""
    y = np.abs(v, out=np.empty_like(v))  # out=: an array even for a 0-d v (ufuncs return scalars)
    np.negative(y, out=y)
    np.exp(y, out=y)
    np.log1p(y, out=y)
    y += np.maximum(v, 0)
    return y


def square(x):
    x = _tensor(x)
    return _unary(x, np.square(x.data), lambda xd, y: 2.0 * xd)


def sqrt(x):
    x = _tensor(x)
    return _unary(x, np.sqrt(x.data), lambda xd, y: 0.5 / y)


def abs_(x):
    x = _tensor(x)
    return _unary(x, np.abs(x.data), lambda xd, y: np.sign(xd))


def clip(x, low, high):
    """Clamp to [low, high]; the gradient passes where low <= x <= high and is 0 outside."""
    x = _tensor(x)
    return _unary(x, np.minimum(np.maximum(x.data, low), high),  # np.clip's values, without its wrapper
                  lambda xd, y: ((xd >= low) & (xd <= high)).astype(xd.dtype))


# ============================= reductions and shape operations ==================================

def _norm_axis(axis, ndim):
    if axis is None:
        return tuple(range(ndim))
    axis = (axis,) if np.isscalar(axis) else tuple(axis)
    return tuple(a % ndim for a in axis)


def _expand_reduced(g, shape, axis, keepdims):
    """Give a reduced gradient back the axes that the reduction removed (for broadcasting)."""
    if not keepdims:
        if axis is None:  # everything was reduced (a loss): g is a scalar
            return g.reshape((1,) * len(shape))
        g = np.expand_dims(g, _norm_axis(axis, len(shape)))
    return g


def _spread(g, x, axis, keepdims):
    """The gradient of a sum over axis, g, given back x's shape: a new array holding g's value(s)
    repeated along the reduced axes (filled in two C calls: np.broadcast_to is a Python function
    that costs more than these small arrays)."""
    out = np.empty(x.shape, g.dtype)
    np.copyto(out, _expand_reduced(g, x.shape, axis, keepdims))
    return out


def sum_(x, axis=None, keepdims=False):
    x = _tensor(x)
    data = np.asarray(np.add.reduce(x.data, axis=axis, keepdims=keepdims))  # np.sum without its wrapper
    return Tensor._make(data, (x,), lambda g: x._accum(_spread(g, x, axis, keepdims)))


def mean(x, axis=None, keepdims=False):
    x = _tensor(x)
    n = math.prod([x.shape[a] for a in _norm_axis(axis, x.ndim)])
    # np.mean's arithmetic (a sum, then one division by n) without its Python wrapper:
    data = np.asarray(np.true_divide(np.add.reduce(x.data, axis=axis, keepdims=keepdims), n))
    return Tensor._make(data, (x,), lambda g: x._accum(_spread(g * (1.0 / n), x, axis, keepdims)))


def _extreme(x, axis, keepdims, reduce):
    """max or min over axis; at ties the gradient is split equally between the tied entries."""
    x = _tensor(x)
    data = np.asarray(reduce(x.data, axis=axis, keepdims=keepdims))

    def backward(g):
        full = _expand_reduced(data, x.shape, axis, keepdims)
        mask = (x.data == full).astype(x.dtype)
        mask /= mask.sum(axis=_norm_axis(axis, x.ndim), keepdims=True)
        x._accum(mask * _expand_reduced(g, x.shape, axis, keepdims))
    return Tensor._make(data, (x,), backward)


def reshape(x, shape):
    x = _tensor(x)
    try:
        data = x.data.reshape(shape)
    except ValueError:
        raise ValueError(f"reshape: cannot reshape shape {x.shape} into {tuple(np.atleast_1d(shape))}") \
            from None
    return Tensor._make(data, (x,), lambda g: x._accum(g.reshape(x.shape)))


def transpose(x, axes=None):
    x = _tensor(x)
    data = np.transpose(x.data, axes)
    inverse = None if axes is None else np.argsort(axes)
    return Tensor._make(data, (x,), lambda g: x._accum(np.transpose(g, inverse)))


def _is_basic_index(idx):
    items = idx if isinstance(idx, tuple) else (idx,)
    return all(isinstance(i, (int, np.integer, slice)) or i is None or i is Ellipsis for i in items)


def getitem(x, idx):
    """x[idx] with NumPy's indexing rules; repeated integer indices accumulate their gradients."""
    x = _tensor(x)
    if isinstance(idx, Tensor):
        idx = idx.data.astype(np.int64)
    data = x.data[idx]

    def backward(g):
        gx = np.zeros(x.data.shape, x.data.dtype)
        if _is_basic_index(idx):
            gx[idx] = g
        else:
            np.add.at(gx, idx, g)
        x._accum(gx)
    return Tensor._make(data, (x,), backward)


def _along_axis(index, axis):
    """The full fancy index (one integer array per axis) that take_along_axis uses."""
    grids = list(np.ogrid[tuple(slice(n) for n in index.shape)])
    grids[axis] = index
    return tuple(grids)


def gather(x, index, axis):
    """np.take_along_axis(x, index, axis): e.g. Q(s, a) = gather(q, a[:, None], axis=1) -> (B, 1)."""
    x = _tensor(x)
    index = np.asarray(index.data if isinstance(index, Tensor) else index).astype(np.int64)
    if index.ndim != x.ndim:
        raise ValueError(f"gather: index must have as many axes as x: "
                         f"index shape {index.shape}, x shape {x.shape}")
    data = np.take_along_axis(x.data, index, axis=axis)

    def backward(g):
        gx = np.zeros_like(x.data)
        np.add.at(gx, _along_axis(index, axis % x.ndim), g)
        x._accum(gx)
    return Tensor._make(data, (x,), backward)


def concat(tensors, axis=0):
    """Join along an existing axis, e.g. concat([obs, action], axis=-1) -> (B, obs+act)."""
    tensors = [_tensor(t) for t in tensors]
    try:
        data = np.concatenate([t.data for t in tensors], axis=axis)
    except ValueError:
        shapes = [t.shape for t in tensors]
        raise ValueError(f"concat: shapes {shapes} do not match outside axis {axis}") from None
    if not _mode.enabled or not any(t.requires_grad for t in tensors):  # no graph: only the array
        return Tensor._make(data, (), None)
    edges = [0]
    for t in tensors:
        edges.append(edges[-1] + t.shape[axis])
    needs = [t.requires_grad for t in tensors]

    def backward(g):
        for t, need, lo, hi in zip(tensors, needs, edges[:-1], edges[1:]):
            if need:
                sl = [slice(None)] * g.ndim
                sl[axis] = slice(lo, hi)
                t._accum(g[tuple(sl)])
    out = Tensor._make(data, tuple(tensors), backward)
    if out.requires_grad and axis % data.ndim == data.ndim - 1:
        # For a layer that reads this concatenation as its input (fused.layer_norm_mlp): it can
        # add into the parts that need a gradient directly, computing only their columns (the
        # actor step needs dQ/d action, not dQ/d features).
        out._parts = (tuple(tensors), tuple(edges), tuple(needs))
    return out


def stack(tensors, axis=0):
    """Join along a new axis."""
    tensors = [_tensor(t) for t in tensors]
    return concat([reshape(t, t.shape[:axis % (t.ndim + 1)] + (1,) + t.shape[axis % (t.ndim + 1):])
                   for t in tensors], axis=axis)


# ========================================= matmul ===============================================

def _swap(a):
    return np.swapaxes(a, -1, -2)


def _check_matmul(name, a, b):
    if a.ndim < 1 or b.ndim < 2 or a.shape[-1] != b.shape[-2]:
        raise ValueError(f"{name}: shapes {a.shape} and {b.shape} do not align "
                         f"(last axis of the first must equal second-to-last of the second)")


def _bmm(a, b, out=None):
    """np.matmul for 2-D or stacked 3-D operands (a 2-D operand is shared by every member).

    NumPy's stacked matmul hands a slice to BLAS only when it is contiguous, and otherwise runs a
    slow generic loop: measured here, (10,256,256) @ (10,256,70)-transposed took 136 ms that way
    against 0.8 ms as ten 2-D matmuls (2-D matmul passes transposes to BLAS as flags)."""
    plain = a.ndim == 2 and b.ndim == 2 or a.ndim > 3 or b.ndim > 3
    if plain or (a.ndim == b.ndim == 3 and a.shape[0] != b.shape[0]):
        return np.matmul(a, b, out=out)
    if a.shape[-1] == 1:  # an outer product (the backward of a 1-unit output layer)
        return np.multiply(a, b, out=out)
    if b.ndim == 2 and out is None:  # a shared matrix: fold the members into the rows (one GEMM)
        return np.matmul(a.reshape(-1, a.shape[-1]), b).reshape(a.shape[:-1] + (b.shape[-1],))
    E = a.shape[0] if a.ndim == 3 else b.shape[0]
    if out is None:
        out = np.empty((E, a.shape[-2], b.shape[-1]), np.result_type(a, b))
    for e in range(E):
        np.matmul(a[e] if a.ndim == 3 else a, b[e] if b.ndim == 3 else b, out=out[e])
    return out


def _bmm_summed(a, b, out=None):
    """sum_e a[e] @ b[e] for stacked a (E, n, k) and b (E, k, m) -> (n, m), without an (E, n, m)
    temporary (the gradient of an input shared by all ensemble members)."""
    out = np.matmul(a[0], b[0], out=out)
    tmp = np.empty_like(out)
    for e in range(1, a.shape[0]):
        out += np.matmul(a[e], b[e], out=tmp)
    return out


def _matmul_backward(g, a, b, need_a, need_b):
    """Add the gradients of a @ b (a: (..., n, k), b: (..., k, m), g: (..., n, m)) into a and b
    (into those of them that needed a gradient when the graph was built)."""
    # BEGIN ASSIGNMENT matmul-backward
    if need_a:
        if b.ndim == 2:  # one shared matrix: fold every leading axis of g into the rows (one GEMM)
            g2 = g.reshape(-1, g.shape[-1])
            _set_or_add(a, lambda out: np.matmul(g2, b.data.T, out=None if out is None else out.reshape(
                -1, a.shape[-1])).reshape(a.shape))
        elif a.ndim == 2 and b.ndim == 3:  # a shared by every member of b
            _set_or_add(a, lambda out: _bmm_summed(g, _swap(b.data), out=out))
        elif a.shape == g.shape[:-1] + (b.shape[-2],) and (a.ndim <= 3 and b.ndim <= 3):
            _set_or_add(a, lambda out: _bmm(g, _swap(b.data), out=out))
        else:
            a._accum(_unbroadcast(np.matmul(g, _swap(b.data)), a.shape))
    if need_b:
        if b.ndim == 2:  # shared weight: fold every leading axis of a into the batch (one GEMM)
            a2, g2 = a.data.reshape(-1, a.shape[-1]), g.reshape(-1, g.shape[-1])
            _set_or_add(b, lambda out: np.matmul(a2.T, g2, out=out))
        elif b.ndim == 3 and a.ndim <= 3 and g.shape[0] == b.shape[0]:
            _set_or_add(b, lambda out: _bmm(_swap(a.data), g, out=out))
        else:
            b._accum(_unbroadcast(np.matmul(_swap(a.data), g), b.shape))
    # END ASSIGNMENT matmul-backward


def matmul(a, b):
    """a @ b, with stacked (batched) matrices broadcast as in np.matmul. Both need >= 2 axes."""
    a, b = _tensor(a), _tensor(b)
    if a.ndim < 2:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape}: both operands need at least 2 axes")
    _check_matmul("matmul", a, b)
    need_a, need_b = a.requires_grad, b.requires_grad
    return Tensor._make(_bmm(a.data, b.data), (a, b), lambda g: _matmul_backward(g, a, b, need_a, need_b))


def linear(x, W, b=None):
    """x @ W + b as one node. x: (B, in) or (E, B, in); W: (in, out) or (E, in, out);
    b: (out,) or (E, 1, out). Returns (B, out) or (E, B, out)."""
    x = _tensor(x)
    _check_matmul("linear", x, W)
    data = _bmm(x.data, W.data)
    if b is not None:
        data += b.data  # data is a fresh array, not anyone's input

    need_x, need_W, need_b = x.requires_grad, W.requires_grad, b is not None and b.requires_grad

    def backward(g):
        _matmul_backward(g, x, W, need_x, need_W)
        if need_b:
            _reduce_into(b, g)
    return Tensor._make(data, (x, W) + ((b,) if b is not None else ()), backward)


def einsum(subscripts, *operands):
    """np.einsum with a backward, for explicit subscripts with '->' and no index repeated within
    one operand, e.g. the spatial embedding einsum('bhwc,hwck->bck', features, kernel)."""
    operands = [_tensor(t) for t in operands]
    if "->" not in subscripts or "." in subscripts:
        raise ValueError(f"einsum: need explicit subscripts like 'ij,jk->ik', got {subscripts!r}")
    inputs, output = subscripts.replace(" ", "").split("->")
    inputs = inputs.split(",")
    if len(inputs) != len(operands):
        raise ValueError(f"einsum: {subscripts!r} names {len(inputs)} operands, got {len(operands)}")
    for s, t in zip(inputs, operands):
        if len(s) != t.ndim or len(set(s)) != len(s):
            raise ValueError(f"einsum: subscripts {s!r} do not fit an operand of shape {t.shape}")
    try:
        data = np.einsum(subscripts, *[t.data for t in operands], optimize=len(operands) > 2)
    except ValueError as e:
        raise ValueError(f"einsum {subscripts!r}: shapes {[t.shape for t in operands]}: {e}") from None

    needs = [t.requires_grad for t in operands]

    def backward(g):
        for i, (s, t) in enumerate(zip(inputs, operands)):
            if not needs[i]:
                continue
            others = [(inputs[j], operands[j].data) for j in range(len(operands)) if j != i]
            present = set(output).union(*[set(o) for o, _ in others])
            kept = "".join(c for c in s if c in present)
            spec = ",".join([output] + [o for o, _ in others]) + "->" + kept
            gi = np.einsum(spec, g, *[d for _, d in others], optimize=len(others) > 1)
            if kept != s:  # an index summed inside this operand alone: broadcast back over it
                lost = [k for k, c in enumerate(s) if c not in present]
                gi = np.broadcast_to(np.expand_dims(gi, lost), t.shape)
            t._accum(gi)
    return Tensor._make(data, tuple(operands), backward)


# ================================ normalisation and losses ======================================

def _layer_norm_rows_numpy(rows, g3, b3, eps, xhat, rstd, z, lo, hi):
    """NumPy reference of the LayerNorm forward (kernels.c's mh_layer_norm_forward) on rows
    lo:hi of every member. rows, xhat, z: (E, R, D); g3, b3: (E, 1, D); rstd: (E, R, 1).
    Writes xhat = (x - mean) / sqrt(var + eps), rstd = 1 / sqrt(var + eps), z = g3 * xhat + b3."""
    D = rows.shape[-1]
    r, xh, sd, zr = rows[:, lo:hi], xhat[:, lo:hi], rstd[:, lo:hi], z[:, lo:hi]
    np.einsum("erd->er", r, out=sd[..., 0])
    sd *= 1.0 / D  # the row means, for now
    np.subtract(r, sd, out=xh)
    np.einsum("erd,erd->er", xh, xh, out=sd[..., 0])
    sd *= 1.0 / D
    sd += eps
    np.sqrt(sd, out=sd)
    np.divide(1.0, sd, out=sd)  # 1 / sqrt(var + eps)
    xh *= sd
    np.multiply(xh, g3, out=zr)
    zr += b3


def _layer_norm_grad_rows_numpy(g, y, xhat, rstd, g3, activation, dx, lo, hi):
    """NumPy reference of the LayerNorm backward's dx (kernels.c's mh_layer_norm_backward) on
    rows lo:hi. g, y, xhat, dx: (E, R, D); rstd: (E, R, 1); g3: (E, 1, D). With gz = g * act'(z)
    and gh = gz * gamma:  dx = (gh - mean(gh) - xhat * mean(gh * xhat)) * rstd."""
    # BEGIN ASSIGNMENT layernorm-backward
    D = xhat.shape[-1]
    xh, d = xhat[:, lo:hi], dx[:, lo:hi]
    gh = _activation_grad(g[:, lo:hi], y[:, lo:hi], activation)  # a fresh array (E, r, D)
    gh *= g3
    a = np.einsum("erd->er", gh)[..., None] * (1.0 / D)  # mean(gh)
    b = np.einsum("erd,erd->er", gh, xh)[..., None] * (1.0 / D)  # mean(gh * xhat)
    np.multiply(xh, b, out=d)
    np.subtract(gh, d, out=d)
    d -= a
    d *= rstd[:, lo:hi]
    # END ASSIGNMENT layernorm-backward


def _activation_grad(g, y, activation):
    """gz = g * act'(z) from the activation's output y, as a fresh array (g is not modified)."""
    if activation == "tanh":
        d = np.multiply(y, y)
        np.subtract(1.0, d, out=d)  # tanh' = 1 - y^2
        d *= g
        return d
    if activation == "relu":
        return np.multiply(g, y > 0)
    return g.copy()


_ACT_CODES = {None: 0, "tanh": 1, "relu": 2}  # kernels.c's act argument


def _norm_rows(name, h, gamma, beta, activation):
    """h (..., D) as rows (E, R, D) for gamma, beta of shape (D,) (E = 1) or (E, 1, D) (h (E, B, D))."""
    D = h.shape[-1]
    if activation not in _ACT_CODES:
        raise ValueError(f"{name}: activation must be None, 'tanh' or 'relu', got {activation!r}")
    if gamma.ndim == 1 and gamma.shape == (D,):
        rows = h.reshape(1, -1, D)  # (1, R, D): every row shares one gamma
    elif gamma.ndim == 3 and h.ndim == 3 and gamma.shape == (h.shape[0], 1, D):
        rows = h
    else:
        raise ValueError(f"{name}: input shape {h.shape} and scale shape {gamma.shape} do not fit; "
                         f"expected (..., D) with (D,), or (E, B, D) with (E, 1, D)")
    if beta.shape != gamma.shape:
        raise ValueError(f"{name}: shift shape {beta.shape} differs from scale shape {gamma.shape}")
    return rows


def _layer_norm_forward(rows, bias, g3, b3, eps, activation, keep_xhat):
    """The forward shared by layer_norm and linear_layer_norm. rows: (E, R, D); bias: (E, 1, D)
    or None, added to rows IN PLACE first (only a node's own fresh array may be passed with a
    bias); g3, b3: (E, 1, D). Returns y = act(g3 * xhat + b3) (E, R, D), xhat (E, R, D) (None
    when not keep_xhat on the C path), rstd (E, R, 1), and whether the C loops ran."""
    E, R, D = rows.shape
    use_c = kernels.available() and kernels.fits(rows, bias, g3, b3)
    y = np.empty_like(rows)
    xhat = np.empty_like(rows) if keep_xhat or not use_c else None
    rstd = np.empty((E, R, 1), rows.dtype)  # 1 / sqrt(var + eps)

    def forward_rows(lo, hi):  # flat rows lo:hi of the (E * R) rows
        if use_c:
            kernels.lib().mh_layer_norm_forward(R, D, lo, hi, *map(kernels.ptr, (rows, bias, g3, b3)), eps,
                                                _ACT_CODES[activation], *map(kernels.ptr, (xhat, rstd, y, None, None)))
            return  # the activation too
        else:  # the reference: whole members when E > 1, rows when E == 1
            m = slice(lo // R, hi // R) if E > 1 else slice(None)
            r = slice(0, R) if E > 1 else slice(lo, hi)
            if bias is not None:
                rows[m, r] += bias[m]
            _layer_norm_rows_numpy(rows[m], g3[m], b3[m], eps, xhat[m], rstd[m], y[m], r.start, r.stop)
        z = y.reshape(-1, D)[lo:hi]
        if activation == "tanh":
            np.tanh(z, out=z)
        elif activation == "relu":
            np.maximum(z, 0, out=z)
    step = 1 if E == 1 or use_c else R  # the reference splits members, not rows, when E > 1
    split_work(lambda lo, hi: forward_rows(lo * step, hi * step), E * R // step, rows.size)
    return y, xhat, rstd, use_c


def _layer_norm_backward(g, y, xhat, rstd, g3, activation, use_c, need_x, need_gamma, need_bias):
    """Gradients of _layer_norm_forward's inputs from g = dL/dy (E, R, D): returns dx (E, R, D)
    (the gradient of rows, and of the linear layer's output), dgamma, dbeta, dbias (E, D); each
    None when not needed (dbias needs need_x)."""
    E, R, D = y.shape
    if use_c and g.dtype == np.float32:
        g = np.ascontiguousarray(g)  # e.g. a broadcast gradient from a sum
    dx = np.empty(y.shape, np.result_type(g, y)) if need_x else None
    if use_c and kernels.fits(g):
        dg = np.zeros((E, D), np.float32) if need_gamma else None
        db = np.zeros((E, D), np.float32) if need_gamma else None
        dbias = np.zeros((E, D), np.float32) if need_bias and need_x else None

        def members(lo, hi):  # each thread owns whole members (it adds into their rows of dg, db)
            kernels.lib().mh_layer_norm_backward(
                R, D, lo, hi, _ACT_CODES[activation],
                *map(kernels.ptr, (g, None, None, None, None, y, xhat, rstd, g3, dx, dg, db, dbias)))
        split_work(members, E, y.size)
        return dx, dg, db, dbias
    gz = _activation_grad(g, y, activation) if activation is not None else g
    # BEGIN ASSIGNMENT layernorm-backward
    dg = np.einsum("erd,erd->ed", gz, xhat) if need_gamma else None
    db = np.einsum("erd->ed", gz) if need_gamma else None
    # END ASSIGNMENT layernorm-backward
    if need_x:
        split_work(lambda lo, hi: _layer_norm_grad_rows_numpy(g, y, xhat, rstd, g3, activation, dx, lo, hi),
                   R, y.size)
    dbias = np.einsum("erd->ed", dx) if need_bias and need_x else None
    return dx, dg, db, dbias


def layer_norm(x, gamma, beta, eps=1e-5, activation=None):
    """Normalise over the last axis, scale and shift, then (optionally) tanh or relu: one node
    with its analytic backward. x: (..., D) with gamma, beta: (D,) shared; or x: (E, B, D) with
    gamma, beta: (E, 1, D), one scale/shift per ensemble member. Returns the shape of x.

    Forward:  xhat = (x - mean(x)) / sqrt(var(x) + eps),  z = gamma * xhat + beta,  y = act(z).
    Backward (per row, with gz = g * act'(z) and gh = gz * gamma):
        dgamma = sum_rows gz * xhat,  dbeta = sum_rows gz,
        dx = (gh - mean(gh) - xhat * mean(gh * xhat)) / sqrt(var + eps)
    Why fused: every (E, B, D) array this node allocates is fresh memory, and each NumPy pass
    over it is a trip through memory (a separate tanh node measured about 1.6x slower for the
    pair). For float32 the row loops run in C (minihil/kernels.c: each row is read into cache
    once, about 3x faster than the NumPy passes), otherwise (float64 as in gradcheck, or
    MINIHIL_KERNELS=numpy) in the NumPy reference above. The C loop computes the tanh too, as a
    rational function within 4e-7 of np.tanh (kernels.c's mh_tanh); the reference calls np.tanh.
    Work is split over two threads (rows forward, ensemble members backward)."""
    x = _tensor(x)
    rows = _norm_rows("layer_norm", x.data, gamma, beta, activation)
    D = rows.shape[-1]
    g3, b3 = gamma.data.reshape(-1, 1, D), beta.data.reshape(-1, 1, D)
    graph = _grad_enabled() and (x.requires_grad or gamma.requires_grad or beta.requires_grad)
    y, xhat, rstd, use_c = _layer_norm_forward(rows, None, g3, b3, eps, activation, keep_xhat=graph)
    need_x, need_gamma, need_beta = x.requires_grad, gamma.requires_grad, beta.requires_grad

    def backward(g):
        dx, dg, db, _ = _layer_norm_backward(g.reshape(rows.shape), y, xhat, rstd, g3, activation, use_c,
                                             need_x, need_gamma or need_beta, False)
        if need_gamma:
            gamma._accum(dg.reshape(gamma.shape))
        if need_beta:
            beta._accum(db.reshape(beta.shape))
        if need_x:
            x._accum(dx.reshape(x.shape))
    return Tensor._make(y.reshape(x.shape), (x, gamma, beta), backward)


def linear_layer_norm(x, W, b, gamma, beta, eps=1e-5, activation=None):
    """layer_norm(linear(x, W, b), gamma, beta, eps, activation) as one node: a hidden layer of
    the critics and the actor (HIL-SERL's Linear -> LayerNorm -> tanh). Shapes as for linear and
    layer_norm: x (B, in) or (E, B, in), W (in, D) or (E, in, D), b and gamma, beta (D,) or
    (E, 1, D); returns (B, D) or (E, B, D).

    Why fused: the bias is added inside the LayerNorm's first pass over each row and its
    gradient summed in the backward's last, instead of two more passes over (E, B, D) and two
    more nodes; h = x @ W is a fresh array that nothing else sees, so it is normalised in place.
    Backward: dh from the LayerNorm backward (see layer_norm), db = sum_rows dh, then
    dW = x^T dh and dx = dh W^T as in linear. tests/test_autodiff.py holds it against the
    composition of the three unfused nodes and against finite differences."""
    x = _tensor(x)
    _check_matmul("linear_layer_norm", x, W)
    if x.ndim == 3 and W.ndim == 3 and x.shape[0] != W.shape[0]:
        raise ValueError(f"linear_layer_norm: input shape {x.shape} has {x.shape[0]} members, "
                         f"weights {W.shape} have {W.shape[0]}")
    h = _bmm(x.data, W.data)  # (B, D) or (E, B, D), fresh
    rows = _norm_rows("linear_layer_norm", h, gamma, beta, activation)
    D = rows.shape[-1]
    if b is not None and b.shape != gamma.shape:
        raise ValueError(f"linear_layer_norm: bias shape {b.shape} differs from scale shape {gamma.shape}")
    g3, b3 = gamma.data.reshape(-1, 1, D), beta.data.reshape(-1, 1, D)
    bias = None if b is None else b.data.reshape(-1, 1, D)
    params = (W, gamma, beta) + (() if b is None else (b,))
    graph = _grad_enabled() and (x.requires_grad or any(p.requires_grad for p in params))
    y, xhat, rstd, use_c = _layer_norm_forward(rows, bias, g3, b3, eps, activation, keep_xhat=graph)
    need_x, need_W, need_b = x.requires_grad, W.requires_grad, b is not None and b.requires_grad
    need_gamma, need_beta = gamma.requires_grad, beta.requires_grad

    def backward(g):
        dh, dg, db, dbias = _layer_norm_backward(g.reshape(rows.shape), y, xhat, rstd, g3, activation, use_c,
                                                 need_x or need_W or need_b, need_gamma or need_beta, need_b)
        if need_gamma:
            gamma._accum(dg.reshape(gamma.shape))
        if need_beta:
            beta._accum(db.reshape(beta.shape))
        if need_b:
            b._accum(dbias.reshape(b.shape))
        if need_x or need_W:
            _matmul_backward(dh.reshape(h.shape), x, W, need_x, need_W)
    return Tensor._make(y.reshape(h.shape), (x, W, gamma, beta) + (() if b is None else (b,)), backward)


def log_softmax(x, axis=-1):
    """log(softmax(x)) computed stably (subtracting the max)."""
    x = _tensor(x)
    shifted = x.data - np.max(x.data, axis=axis, keepdims=True)
    data = shifted - np.log(np.sum(np.exp(shifted), axis=axis, keepdims=True))

    def backward(g):
        x._accum(g - np.exp(data) * np.sum(g, axis=axis, keepdims=True))
    return Tensor._make(data, (x,), backward)


def bce_with_logits(logits, labels, reduction="mean"):
    """Binary cross-entropy of sigmoid(logits) against labels in [0, 1], computed stably:
    max(z, 0) - z*y + log(1 + e^-|z|). reduction: "mean" (a scalar), "sum" or "none" (per element)."""
    z = _tensor(logits)
    y = _as_array(labels, like=z.data)
    if y.shape != z.shape:
        raise ValueError(f"bce_with_logits: logits shape {z.shape} and labels shape {y.shape} differ")
    loss = np.maximum(z.data, 0) - z.data * y + np.log1p(np.exp(-np.abs(z.data)))
    n = loss.size
    out = Tensor._make(loss, (z,), lambda g: z._accum(g * (_sigmoid(z.data) - y)))
    if reduction == "none":
        return out
    if reduction == "sum":
        return out.sum()
    if reduction == "mean":
        return out.sum() * (1.0 / n)
    raise ValueError(f"bce_with_logits: reduction must be 'mean', 'sum' or 'none', got {reduction!r}")


# ================================ convolution and pooling (NHWC) ================================

def _windows(xp, kh, kw, stride, Ho, Wo):
    """Strided view of the (kh, kw) windows of xp (B, Hp, Wp, C) -> (B, Ho, Wo, kh, kw, C)."""
    B, _, _, C = xp.shape
    sB, sH, sW, sC = xp.strides
    return np.lib.stride_tricks.as_strided(
        xp, (B, Ho, Wo, kh, kw, C), (sB, sH * stride, sW * stride, sH, sW, sC), writeable=False)


def _pad(x, padding, value=0.0):
    if padding == 0:
        return x
    return np.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)), constant_values=value)


def _out_size(n, k, stride, padding, name):
    out = (n + 2 * padding - k) // stride + 1
    if out < 1:
        raise ValueError(f"{name}: input size {n} is too small for kernel {k} with padding {padding}")
    return out


def _col2im(dwin, shape_padded, stride, Ho, Wo, padding):
    """Adjoint of _windows: scatter-add window gradients (B, Ho, Wo, kh, kw, C) into the input."""
    gxp = np.zeros(shape_padded, dtype=dwin.dtype)
    kh, kw = dwin.shape[3:5]
    for i in range(kh):
        for j in range(kw):
            gxp[:, i:i + stride * Ho:stride, j:j + stride * Wo:stride, :] += dwin[:, :, :, i, j, :]
    if padding:
        gxp = gxp[:, padding:-padding, padding:-padding, :]
    return gxp


def conv2d(x, W, b=None, stride=1, padding=0):
    """2-D convolution by im2col. x: (B, H, W, C_in) float; W: (kh, kw, C_in, C_out); b: (C_out,).
    Returns (B, Ho, Wo, C_out) with Ho = (H + 2*padding - kh) // stride + 1."""
    x = _tensor(x)
    if x.ndim != 4 or W.ndim != 4 or x.shape[3] != W.shape[2]:
        raise ValueError(f"conv2d: input shape {x.shape} (want B, H, W, C_in) and weight shape {W.shape} "
                         f"(want kh, kw, C_in, C_out) do not fit")
    kh, kw, cin, cout = W.shape
    B, H, Wd, _ = x.shape
    Ho, Wo = _out_size(H, kh, stride, padding, "conv2d"), _out_size(Wd, kw, stride, padding, "conv2d")
    xp = _pad(x.data, padding)
    cols = _windows(xp, kh, kw, stride, Ho, Wo).reshape(B * Ho * Wo, kh * kw * cin)  # copies
    data = (cols @ W.data.reshape(-1, cout)).reshape(B, Ho, Wo, cout)
    if b is not None:
        data += b.data

    need_x, need_W, need_b = x.requires_grad, W.requires_grad, b is not None and b.requires_grad

    def backward(g):
        g2 = g.reshape(-1, cout)
        if need_W:
            _set_or_add(W, lambda out: np.matmul(  # (kh*kw*C_in, C_out), viewed as W's shape
                cols.T, g2, out=None if out is None else out.reshape(-1, cout)).reshape(W.shape))
        if need_b:
            _reduce_into(b, g2)
        if need_x:
            dwin = (g2 @ W.data.reshape(-1, cout).T).reshape(B, Ho, Wo, kh, kw, cin)
            x._accum(_col2im(dwin, xp.shape, stride, Ho, Wo, padding))
    return Tensor._make(data, (x, W) + ((b,) if b is not None else ()), backward)


def max_pool2d(x, kernel, stride=None, padding=0):
    """Max over (kernel x kernel) windows of x (B, H, W, C) -> (B, Ho, Wo, C); padding is -inf.
    The gradient goes to the first maximum of each window."""
    x = _tensor(x)
    stride = stride or kernel
    B, H, Wd, C = x.shape
    Ho = _out_size(H, kernel, stride, padding, "max_pool2d")
    Wo = _out_size(Wd, kernel, stride, padding, "max_pool2d")
    xp = _pad(x.data, padding, value=-np.inf)
    win = _windows(xp, kernel, kernel, stride, Ho, Wo).reshape(B, Ho, Wo, kernel * kernel, C)
    arg = np.argmax(win, axis=3)  # (B, Ho, Wo, C)
    data = np.take_along_axis(win, arg[:, :, :, None, :], axis=3)[:, :, :, 0, :]

    def backward(g):
        onehot = (arg[:, :, :, None, :] == np.arange(kernel * kernel)[:, None]).astype(g.dtype)
        dwin = (onehot * g[:, :, :, None, :]).reshape(B, Ho, Wo, kernel, kernel, C)
        x._accum(_col2im(dwin, xp.shape, stride, Ho, Wo, padding))
    return Tensor._make(data, (x,), backward)


def avg_pool2d(x, kernel, stride=None):
    """Mean over (kernel x kernel) windows of x (B, H, W, C) -> (B, Ho, Wo, C), no padding."""
    x = _tensor(x)
    stride = stride or kernel
    B, H, Wd, C = x.shape
    Ho, Wo = _out_size(H, kernel, stride, 0, "avg_pool2d"), _out_size(Wd, kernel, stride, 0, "avg_pool2d")
    data = _windows(x.data, kernel, kernel, stride, Ho, Wo).mean(axis=(3, 4))

    def backward(g):
        share = (g * (1.0 / (kernel * kernel)))[:, :, :, None, None, :]  # (B, Ho, Wo, 1, 1, C)
        dwin = np.broadcast_to(share, (B, Ho, Wo, kernel, kernel, C))
        x._accum(_col2im(dwin, x.shape, stride, Ho, Wo, 0))
    return Tensor._make(data, (x,), backward)


def group_norm(x, num_groups, gamma, beta, eps=1e-5):
    """GroupNorm on NHWC input: normalise each sample over (H, W, C/G) per group of channels, then
    scale and shift per channel. Uses no batch statistics, so it behaves the same frozen or not.
    x: (B, H, W, C); gamma, beta: (C,). Built from primitive ops (its gradient is automatic)."""
    x = _tensor(x)
    B, H, Wd, C = x.shape
    if C % num_groups:
        raise ValueError(f"group_norm: {C} channels do not split into {num_groups} groups")
    xg = x.reshape(B, H, Wd, num_groups, C // num_groups)
    mu = xg.mean(axis=(1, 2, 4), keepdims=True)
    xc = xg - mu
    var = square(xc).mean(axis=(1, 2, 4), keepdims=True)
    xhat = (xc * power(var + eps, -0.5)).reshape(B, H, Wd, C)
    return xhat * gamma + beta


# ======================================= gradient check =========================================

class GradcheckError(AssertionError):
    """Analytic and numerical gradients disagree."""


def gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, seed=0):
    """Compare backward() against centered finite differences, in float64.

    fn(*inputs) -> Tensor of any shape. The check differentiates L = sum(w * fn(*inputs)) for a
    fixed random w (so every output element matters) and, for every element of every input that
    requires a gradient, compares dL/dx from backward() with (L(x + eps) - L(x - eps)) / (2 eps).
    Passes when |analytic - numeric| <= atol + rtol * |numeric| everywhere. With float64 the
    finite-difference error is about eps**2 * |L'''| + 1e-16 * |L| / eps, i.e. ~1e-10 for smooth ops
    of order-one values, so the defaults leave a wide margin yet catch any real bug (a wrong factor
    or sign gives errors of order one). Keep inputs away from kinks (relu at 0, ties in max).
    Returns True, or raises GradcheckError naming the input, the element and both values.
    """
    inputs = list(inputs)
    for t in inputs:
        t.data = np.ascontiguousarray(t.data)  # so that reshape(-1) below is a view
    for i, t in enumerate(inputs):
        if t.dtype != np.float64:
            raise ValueError(f"gradcheck: input {i} has dtype {t.dtype}; use float64 "
                             f"(e.g. Tensor(x.astype(np.float64)))")
    with_grad = [t for t in inputs if t.requires_grad]
    w = np.random.default_rng(seed).standard_normal(np.shape(fn(*inputs).data))

    def loss():
        with no_grad():
            return float(np.sum(w * fn(*inputs).data))

    for t in with_grad:
        t.grad = None
    out = fn(*inputs)
    out.backward(w.astype(out.dtype))
    for i, t in enumerate(inputs):
        if not t.requires_grad:
            continue
        analytic = np.zeros(t.shape) if t.grad is None else np.array(t.grad, dtype=np.float64)
        flat = t.data.reshape(-1)  # a view: perturbing it perturbs the input
        for k in range(flat.size):
            x0 = flat[k]
            flat[k] = x0 + eps
            up = loss()
            flat[k] = x0 - eps
            down = loss()
            flat[k] = x0
            numeric = (up - down) / (2 * eps)
            a = analytic.reshape(-1)[k]
            if not abs(a - numeric) <= atol + rtol * abs(numeric):
                label = t.name or f"input {i}"
                where = tuple(int(j) for j in np.unravel_index(k, t.shape))
                raise GradcheckError(f"gradcheck: {label} element {where}: "
                                     f"backward gives {a:.8g}, finite differences give {numeric:.8g}")
    return True
