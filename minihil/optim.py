"""Adam (Kingma & Ba 2015) over one flat buffer, and the Polyak (soft) target-network update.

Design: ``Adam(params)`` copies every parameter into ONE contiguous float32 array and makes each
``param.data`` a view into it; it does the same for the gradients (``param._gbuf``). The backward
pass then writes gradients straight into those views, and one Adam step is a handful of in-place
vector operations over all the weights at once, instead of a dozen small operations per tensor.
Anything that keeps using ``param.data`` (modules, load_state_dict, polyak_update) sees the same
memory, so nothing else needs to know. Hold ``param.data``, not an old copy of it, after creating
the optimizer.

This file knows nothing about the autodiff: parameters are objects with ``.data`` (ndarray),
``._gbuf`` (ndarray of the same shape), ``._has_grad`` (bool) and ``.name``.
"""
import ctypes
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from minihil import kernels  # the C loop of the Adam step (minihil/kernels.c)

# ------------------------------------------------------------------ two cores for vector work
# NumPy runs elementwise operations on one core (BLAS uses all of them for matmuls). NumPy
# releases the GIL inside its loops, so cutting a big vector operation into pieces and running
# them on threads uses the other cores too. MINIHIL_THREADS=1 turns this off.
THREADS = max(1, int(os.environ.get("MINIHIL_THREADS", min(2, os.cpu_count() or 1))))
MIN_PARALLEL_SIZE = 65536  # elements; below this a thread hand-off costs more than it saves
_pool = None


def _forget_pool_after_fork():
    global _pool
    _pool = None  # a forked child has no copy of the pool's threads: it must start its own


os.register_at_fork(after_in_child=_forget_pool_after_fork)


# ------------------------------------------------------------------ keep freed memory for reuse
# Every op returns a fresh array, and a 10-critic update makes and frees hundreds of (10, 256, 256)
# float32 arrays (2.6 MB each). glibc's malloc hands memory above its trim threshold back to the
# kernel, and the next array of that size is page-faulted in again, zeroed page by page: measured
# here, 20,800 page faults and 37 ms of system time per 10-critic update (a third of it). Raising
# the trim threshold to 256 MB (and fixing the mmap threshold at its 32 MB maximum, so that such
# arrays come from the reusable heap) keeps the freed memory for the next array: no faults, at the
# price of up to 256 MB held by the process. glibc only; MINIHIL_MALLOC=default leaves malloc alone.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # mallopt parameters (glibc's malloc.h)


def retain_freed_memory(trim_bytes=256 << 20, mmap_bytes=32 << 20):
    """Ask glibc's malloc to keep up to trim_bytes of freed memory (see above). Returns True when
    it took the settings, False elsewhere (musl, macOS, Windows: nothing is changed)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, mmap_bytes)) and bool(mallopt(M_TRIM_THRESHOLD, trim_bytes))


if os.environ.get("MINIHIL_MALLOC", "retain") != "default":
    retain_freed_memory()


def split_work(fn, n, size=None):
    """Call fn(lo, hi) on THREADS consecutive pieces of range(n), in parallel; returns when all
    are done. size: the number of elements involved (run serially when it is small)."""
    global _pool
    parts = min(THREADS, n)
    if parts < 2 or (size if size is not None else n) < MIN_PARALLEL_SIZE:
        fn(0, n)
        return
    if _pool is None:
        _pool = ThreadPoolExecutor(THREADS - 1, thread_name_prefix="minihil")
    cuts = [n * k // parts for k in range(parts + 1)]
    futures = [_pool.submit(fn, lo, hi) for lo, hi in zip(cuts[1:-1], cuts[2:])]
    fn(cuts[0], cuts[1])  # this thread does the first piece
    for f in futures:
        f.result()


def pack_parameters(params):
    """Move params into one flat data buffer and one flat gradient buffer (views keep shapes).
    Returns (params without duplicates, flat data (N,), flat grad (N,))."""
    unique, seen = [], set()
    for p in params:
        if id(p) not in seen:
            seen.add(id(p))
            unique.append(p)
    if not unique:
        raise ValueError("pack_parameters: got an empty parameter list")
    dtypes = {p.data.dtype for p in unique}
    if len(dtypes) != 1:
        raise ValueError(f"pack_parameters: parameters have mixed dtypes {sorted(map(str, dtypes))}")
    dtype = dtypes.pop()
    n = sum(p.data.size for p in unique)
    data, grad = np.empty(n, dtype), np.zeros(n, dtype)
    offset = 0
    for p in unique:
        size, shape = p.data.size, p.data.shape
        view, gview = data[offset:offset + size].reshape(shape), grad[offset:offset + size].reshape(shape)
        view[...] = p.data
        gview[...] = p._gbuf
        p.data, p._gbuf = view, gview
        offset += size
    return unique, data, grad


def adam_step_numpy(w, g, m, v, tmp, k1, k2, c2, eps, neg_lr1):
    """The NumPy reference of one Adam step (kernels.c's mh_adam_step), in place on flat arrays:
    m += k1 (g - m);  v += k2 (g^2 - v);  w += m / (sqrt(v) c2 + eps) * neg_lr1, with
    k1 = 1 - b1, k2 = 1 - b2, c2 = 1 / sqrt(1 - b2^t), neg_lr1 = -lr / (1 - b1^t). tmp: scratch."""
    np.subtract(g, m, out=tmp)          # m += (1 - b1) (g - m)
    tmp *= k1
    m += tmp
    np.multiply(g, g, out=tmp)          # v += (1 - b2) (g^2 - v)
    tmp -= v
    tmp *= k2
    v += tmp
    np.sqrt(v, out=tmp)                 # tmp = sqrt(v_hat) + eps
    tmp *= c2
    tmp += eps
    np.divide(m, tmp, out=tmp)          # tmp = m / (sqrt(v_hat) + eps)
    tmp *= neg_lr1
    w += tmp


def _real(x):
    """True for a real number that is not a bool (Python or NumPy)."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _check_hyper(lr, betas, eps):
    """Adam's hyperparameters as floats, or a ValueError naming the bad one and its range."""
    if not (_real(lr) and math.isfinite(lr) and 0 < lr <= 1):
        raise ValueError(f"Adam: lr must be a finite number in (0, 1], got {lr!r}")
    if (isinstance(betas, (str, bytes)) or not hasattr(betas, "__len__") or len(betas) != 2
            or not all(_real(b) and 0 <= b < 1 for b in betas)):
        raise ValueError(f"Adam: betas must be two numbers in [0, 1), got {betas!r}")
    if not (_real(eps) and 0 < eps < 1):
        raise ValueError(f"Adam: eps must be a number in (0, 1), got {eps!r}")
    return float(lr), (float(betas[0]), float(betas[1])), float(eps)


class Adam:
    """Adam with bias correction:  m = b1 m + (1-b1) g;  v = b2 v + (1-b2) g^2;
    w -= lr * (m / (1-b1^t)) / (sqrt(v / (1-b2^t)) + eps).
    A parameter that received no gradient since zero_grad() counts as gradient 0.
    A non-finite gradient raises ValueError naming the parameter, before anything is changed.
    lr in (0, 1], betas in [0, 1), eps in (0, 1), else ValueError. Not thread-safe (its step
    splits work over its own threads, but two steps at once race on the same buffers)."""

    def __init__(self, params, lr=3e-4, betas=(0.9, 0.999), eps=1e-8):
        lr, betas, eps = _check_hyper(lr, betas, eps)
        self.params, self._data, self._grad = pack_parameters(list(params))
        self.lr, (self.b1, self.b2), self.eps = lr, betas, eps
        self.m, self.v = np.zeros_like(self._data), np.zeros_like(self._data)
        self._tmp = np.empty_like(self._data)
        self.t = 0
        self._pointers = None  # the C loop's pointers to the four buffers, made on the first step
        self._moments = (self.m, self.v)  # the m and v the pointers are of
        self._polyak = None

    def zero_grad(self):
        for p in self.params:
            p._has_grad = False

    def _check(self):
        for p in self.params:
            if p.data.base is not self._data or p._gbuf.base is not self._grad:
                raise RuntimeError(f"Adam: parameter {p.name!r} no longer lives in this optimizer's buffer "
                                   f"(was it given to another optimizer, or its .data replaced?)")
            if not p._has_grad:
                p._gbuf.fill(0)
        g = self._grad
        if not np.isfinite(np.dot(g, g)):  # one fast pass; inf/nan anywhere makes it non-finite
            for p in self.params:
                if not np.all(np.isfinite(p._gbuf)):
                    raise ValueError(f"Adam: parameter {p.name!r} (shape {p.data.shape}) has a non-finite "
                                     f"gradient (nan or inf); no weights were changed")

    def _check_moments(self):
        """m and v replaced by a caller (opt.m = ...) are used if they fit the flat buffer, and the C
        loop's pointers follow them; anything else is refused before a weight changes."""
        if self._moments[0] is self.m and self._moments[1] is self.v:
            return
        for name in ("m", "v"):
            a = getattr(self, name)
            if not (isinstance(a, np.ndarray) and a.shape == self._data.shape and a.dtype == self._data.dtype
                    and a.flags.c_contiguous and a.flags.writeable):
                raise ValueError(f"Adam: {name} must be a writeable, contiguous {self._data.dtype} array of shape "
                                 f"{self._data.shape} (as state_dict/load_state_dict keep it), got "
                                 f"{type(a).__name__} {getattr(a, 'shape', '')} {getattr(a, 'dtype', '')}")
        self._moments, self._pointers = (self.m, self.v), None

    def __getstate__(self):  # (copy.deepcopy: the C loop's pointers are not copied; a copy makes its own)
        return {**self.__dict__, "_pointers": None, "_polyak": None}

    def step(self, polyak=None):
        """One Adam step over every parameter (after the checks of _check).

        polyak: None, or (target, tau): then also target <- (1 - tau) target + tau w for the
            first target.size weights w of this optimiser's flat buffer, in the same pass over
            them (polyak_arrays' arithmetic on the new weights, so the same bits as calling it
            right after this step). target: a flat float array (e.g. a flat_span of target
            networks laid out as these first parameters); tau in [0, 1]."""
        if polyak is not None:
            if not (isinstance(polyak, tuple) and len(polyak) == 2):
                raise ValueError(f"Adam.step: polyak must be a pair (target, tau), got {polyak!r:.80}")
            target, tau = polyak
            if not (isinstance(target, np.ndarray) and target.ndim == 1 and target.dtype == self._data.dtype
                    and target.size <= self._data.size and target.flags.writeable) \
                    or not (_real(tau) and 0.0 <= tau <= 1.0):
                raise ValueError(f"Adam.step: polyak must be (a flat, writeable {self._data.dtype} array of at most "
                                 f"{self._data.size} values, tau in [0, 1]), got {type(target).__name__} "
                                 f"{getattr(target, 'shape', '')} {getattr(target, 'dtype', '')}"
                                 f"{'' if getattr(target, 'flags', None) is None or target.flags.writeable else ' read-only'}"
                                 f" and {tau!r}")
        self._check()
        self._check_moments()
        self.t += 1
        self._polyak = polyak
        split_work(self._step_slice, self._data.size)

    def _step_slice(self, lo, hi):
        """The Adam update of elements lo:hi of the flat buffers, in place (C for float32), and
        the Polyak step of step()'s polyak target over the same elements."""
        k1, k2 = 1 - self.b1, 1 - self.b2
        c2, neg_lr1 = 1 / np.sqrt(1 - self.b2 ** self.t), -self.lr / (1 - self.b1 ** self.t)
        target, tau = self._polyak if self._polyak is not None else (None, 0.0)
        if kernels.available() and self._data.dtype == np.float32 and kernels.fits(target):
            if self._pointers is None:  # made once; _check_moments drops them when m or v is replaced
                self._pointers = [kernels.ptr(a) for a in (self._data, self._grad, self.m, self.v)]
            kernels.lib().mh_adam_step(lo, hi, *self._pointers, k1, k2, c2, self.eps, neg_lr1, kernels.ptr(target),
                                       0 if target is None else target.size, 1.0 - tau, tau)
        else:
            adam_step_numpy(*(a[lo:hi] for a in (self._data, self._grad, self.m, self.v, self._tmp)),
                            k1, k2, c2, self.eps, neg_lr1)
            if target is not None and lo < target.size:
                polyak_arrays(target[lo:min(hi, target.size)], self._data[lo:min(hi, target.size)], tau)

    def state_dict(self):
        """Adam's moments and step count, e.g. for checkpoints: dict of arrays."""
        return {"m": self.m.copy(), "v": self.v.copy(), "t": np.array(self.t)}

    def load_state_dict(self, state):
        """Restore ``state_dict()``; ValueError (nothing changed) unless it holds "m" and "v" of
        this optimizer's size, finite, v >= 0, and a step count t >= 0."""
        missing = [k for k in ("m", "v", "t") if k not in state]
        if missing:
            raise ValueError(f"Adam.load_state_dict: missing {missing}; expected a dict from state_dict()")
        m, v, t = (np.asarray(state[k]) for k in ("m", "v", "t"))
        if m.shape != self.m.shape or v.shape != self.v.shape:
            raise ValueError(f"Adam.load_state_dict: moments of shape {m.shape}, {v.shape}, "
                             f"expected {self.m.shape}")
        if m.dtype.kind != "f" or v.dtype.kind != "f" or not (np.isfinite(m).all() and np.isfinite(v).all()) \
                or (v < 0).any():
            raise ValueError("Adam.load_state_dict: moments must be finite floats (and v >= 0)")
        if t.shape != () or t.dtype.kind not in "iu" or not 0 <= int(t) < 2**62:
            raise ValueError(f"Adam.load_state_dict: t must be an integer step count >= 0, got {t!r}")
        self.m[...], self.v[...], self.t = m, v, int(t)


def flat_span(params):
    """The 1-D array that params' data fill exactly, one after the other in one buffer (as
    pack_parameters lays them out), or None when they do not. params: list of parameters."""
    if not params:
        return None
    base = params[0].data.base
    if base is None or base.ndim != 1:
        return None
    start = (params[0].data.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // base.itemsize
    offset = start
    for p in params:
        d = p.data
        if d.base is not base or not d.flags.c_contiguous or \
                d.__array_interface__["data"][0] != base.__array_interface__["data"][0] + offset * base.itemsize:
            return None
        offset += d.size
    return base[start:offset]


def polyak_update(target, source, tau):
    """Soft target update  target <- (1 - tau) target + tau source,  in place, per parameter.
    target, source: Modules with the same parameter names and shapes (or lists of parameters).
    When both sides lie in order in one flat buffer each (e.g. the target was given to
    pack_parameters, the source to an Adam), it is two vector operations over the whole span,
    with the same arithmetic per element."""
    if not _real(tau) or not 0.0 <= tau <= 1.0:
        raise ValueError(f"polyak_update: tau must be in [0, 1], got {tau}")
    t_params = target.named_parameters() if hasattr(target, "named_parameters") else dict(enumerate(target))
    s_params = source.named_parameters() if hasattr(source, "named_parameters") else dict(enumerate(source))
    if list(t_params) != list(s_params):
        raise ValueError(f"polyak_update: target parameters {list(t_params)} differ from "
                         f"source {list(s_params)}")
    for k, t in t_params.items():
        s = s_params[k]
        if t.data.shape != s.data.shape:
            raise ValueError(f"polyak_update: {k} has shape {t.data.shape} in target, "
                             f"{s.data.shape} in source")
    t_flat, s_flat = flat_span(list(t_params.values())), flat_span(list(s_params.values()))
    pairs = [(t_flat, s_flat)] if t_flat is not None and s_flat is not None and t_flat.dtype == s_flat.dtype \
        else [(t.data, s_params[k].data) for k, t in t_params.items()]
    for t, s in pairs:
        polyak_arrays(t, s, tau)


def polyak_arrays(t, s, tau):
    """target <- (1 - tau) target + tau source for two arrays t, s of one shape and dtype, in
    place on t: polyak_update's arithmetic without its per-parameter checks, for a caller that
    made them once (RLPDAgent, on the flat spans of its target critics and critics)."""
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"polyak_arrays: tau must be in [0, 1], got {tau}")
    if not t.flags.writeable:  # (the C loop would write through a read-only buffer)
        raise ValueError("polyak_arrays: the target array is read-only")
    if kernels.available() and kernels.fits(t, s) and t.size >= MIN_PARALLEL_SIZE:
        split_work(lambda lo, hi: kernels.lib().mh_polyak(lo, hi, kernels.ptr(t), kernels.ptr(s),
                                                          1.0 - tau, tau), t.size)
    else:  # the NumPy reference (the C loop does these two lines in one pass)
        t *= 1.0 - tau
        t += tau * s
