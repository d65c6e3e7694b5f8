"""A whole MLP of LayerNorm hidden layers as ONE autodiff node: the critic ensemble and the actor.

HIL-SERL's networks are hidden layers Linear -> LayerNorm -> tanh and a Linear output layer
(``nn.MLP``, ``nn.EnsembleMLP``). As separate nodes (``autodiff.linear_layer_norm`` per hidden
layer, ``autodiff.linear`` for the output) they compute the same numbers; this node only changes
the order and the bookkeeping, which is where a 10-critic update loses time above its BLAS floor:

1. Member by member: member e's whole forward (its matrix products and its C LayerNorm passes)
   runs before member e + 1's, and so does its backward, so every (B, 256) array it makes
   (256 KB) is still in the 2 MB L2 cache when the next step reads it. Layer by layer over all
   ten members, each (10, 256, 256) array (2.6 MB) goes through memory between two steps.
2. The critics' 1-unit output layer is computed inside the last LayerNorm pass (kernels.c's
   "head": q = y . w per row while the row is in cache) instead of as E matrix-vector products,
   and its backward (the outer product g_q w^T, the weight gradient y^T g_q) inside the
   LayerNorm backward's pass over the same rows.
3. A concatenated input (``concat([features, action])``, see ``autodiff.concat``'s ``_parts``)
   gets the gradient of only the parts that need one: the actor step needs dQ/d action, 3 of the
   43 input columns, not a (B, 43) product summed over the ensemble.
4. One node instead of five (concat's aside), and parameter gradients written straight into the
   parameters' flat gradient buffers (``Parameter._fresh_buffer``).
5. What depends on the parameters' shapes and flags only (the checks, the sizes, which
   gradients are needed) is worked out once and kept (``_plan``); each layer's C-call arguments
   are made once per call, not per member.
6. ``members=`` evaluates a subset of an ensemble (RLPD's target critics) reading the chosen
   members' weights in place, where copying them out cost a pass over their weights.

The NumPy path (float64, e.g. gradcheck, or ``MINIHIL_KERNELS=numpy``) runs the same member loop
with ``autodiff``'s NumPy references of the LayerNorm forward and backward and a plain matrix
product for the output layer. tests/test_fused.py holds the node against finite differences and
against the composition of the unfused nodes, and the C path against the NumPy path.

Layer 0 (the engine): imports autodiff, kernels and optim only.
"""
import math
import weakref

import numpy as np

from minihil import kernels
from minihil.autodiff import (_ACT_CODES, Tensor, _grad_enabled, _layer_norm_backward, _layer_norm_rows_numpy,
                              _reduce_into, _tensor)
from minihil.optim import split_work


def _pointers(*arrays):
    """float* of arrays already known to be C-contiguous float32 (None: NULL), for kernels.lib()
    (kernels.ptr checks each array again; here they are this node's own buffers, or checked)."""
    ffi = kernels.ffi()
    NULL, from_buffer = ffi.NULL, ffi.from_buffer
    return [NULL if a is None else from_buffer("float[]", a) for a in arrays]


def _grad_buffer(p, shape, zero):
    """(array to write p's gradient into, whether it is p's own buffer). p's flat-buffer gradient
    view when p has no gradient yet (no copy), else a new array to be added afterwards."""
    buf = p._fresh_buffer()
    if buf is None:
        return (np.zeros if zero else np.empty)(shape, p.data.dtype), False
    buf = buf.reshape(shape)
    if zero:
        buf.fill(0)
    return buf, True


class _Plan:
    """What layer_norm_mlp derives from its parameters' shapes, dtypes and flags alone: the
    checks, the layer sizes, which parameters need a gradient. It holds no array (the arrays come
    from the arguments on every call), so keeping it costs a few hundred bytes (see _plan)."""

    def __init__(self, hidden, out, activation, use_c):
        if activation not in ("tanh", "relu"):
            raise ValueError(f"layer_norm_mlp: activation must be 'tanh' or 'relu', got {activation!r}")
        if not hidden:
            raise ValueError("layer_norm_mlp: needs at least one hidden layer")
        W_out, b_out = out
        self.ensemble = ensemble = W_out.data.ndim == 3
        self.E = E = W_out.data.shape[0] if ensemble else 1
        self.in_dim = k = hidden[0][0].data.shape[-2] if hidden[0][0].data.ndim >= 2 else None
        self.dims = []  # (k, D) per hidden layer
        for l, (W, b, gamma, beta, eps) in enumerate(list(hidden) + [(W_out, b_out, None, None, None)]):
            W = W.data
            want = (E, k) if ensemble else (k,)
            if W.ndim != (3 if ensemble else 2) or W.shape[:-1] != want:
                raise ValueError(f"layer_norm_mlp: layer {l} weight shape {W.shape}, expected {want + ('out',)}")
            D = W.shape[-1]
            vec = (E, 1, D) if ensemble else (D,)
            for name, t in (("bias", b), ("scale", gamma), ("shift", beta)):
                if t is not None and t.data.shape != vec:
                    raise ValueError(f"layer_norm_mlp: layer {l} {name} shape {t.data.shape}, expected {vec}")
            if l < len(hidden):
                if gamma is None or beta is None:
                    raise ValueError(f"layer_norm_mlp: hidden layer {l} needs a scale and a shift")
                self.dims.append((k, D))
            k = D
        self.N, self.L = W_out.data.shape[-1], len(hidden)
        self.eps = [float(h[4]) for h in hidden]
        self.act = _ACT_CODES[activation]
        params = [t for (W, b, g, be, _) in hidden for t in (W, b, g, be) if t is not None]
        self.dtype = np.result_type(*[p.data for p in params + [W_out] + ([b_out] if b_out is not None else [])])
        self.use_c = use_c and self.dtype == np.float32 and kernels.fits(*[p.data for p in params + [W_out]])
        self.head = self.use_c and self.N == 1  # the 1-unit output layer inside the last LayerNorm pass
        self.need_W = [W.requires_grad for (W, *_) in hidden]
        self.need_b = [b is not None and b.requires_grad for (_, b, *_) in hidden]
        self.need_g = [g.requires_grad for (_, _, g, _, _) in hidden]
        self.need_be = [be.requires_grad for (_, _, _, be, _) in hidden]
        self.need_gb = [a or b for a, b in zip(self.need_g, self.need_be)]  # the loops compute dgamma and dbeta together
        self.need_Wo, self.need_bo = W_out.requires_grad, b_out is not None and b_out.requires_grad
        self.any_grad = any(p.requires_grad for p in params + [W_out]) or self.need_bo
        # under[l]: a layer under l has a parameter that needs a gradient
        self.under = [False]
        for l in range(1, self.L):
            self.under.append(self.under[-1] or self.need_W[l - 1] or self.need_b[l - 1] or self.need_gb[l - 1])

    def arrays(self, hidden, out):
        """The layers' arrays, as the loops index them: (Ws (E, k, D) per layer, biases, scales and
        shifts (E, 1, D) or None, the output weight (E, D_last, N))."""
        if self.ensemble:
            return ([t[0].data for t in hidden], [None if t[1] is None else t[1].data for t in hidden],
                    [t[2].data for t in hidden], [t[3].data for t in hidden], out[0].data)
        Ws = [t[0].data.reshape(1, k, D) for t, (k, D) in zip(hidden, self.dims)]
        vecs = [[None if t[i] is None else t[i].data.reshape(1, 1, D) for t, (_, D) in zip(hidden, self.dims)]
                for i in (1, 2, 3)]
        return (Ws, *vecs, out[0].data.reshape(1, *out[0].data.shape))


_PLANS = {}  # key of _plan -> (weak references to the parameters' arrays, _Plan)
_MAX_PLANS = 64


def _plan(hidden, out, activation):
    """The _Plan of these parameters, made on the first call and kept: keyed by the identity of
    their arrays (and the flags and settings the plan reads), and checked with weak references,
    so that a new array at a dead one's address (a new network's, of other shapes) is never taken
    for it. Emptied when it holds _MAX_PLANS plans (networks made and dropped, as in tests)."""
    tensors = [t for (W, b, g, be, _) in hidden for t in (W, b, g, be)] + list(out)
    arrays = [None if t is None else t.data for t in tensors]
    use_c = kernels.available()
    key = (activation, use_c, tuple(map(id, arrays)), tuple(t is not None and t.requires_grad for t in tensors),
           tuple(h[4] for h in hidden), tuple(None if a is None else a.shape for a in arrays))  # (shapes: an
    # array reshaped in place keeps its identity)
    hit = _PLANS.get(key)
    if hit is not None and all(r is None if a is None else r() is a for r, a in zip(hit[0], arrays)):
        return hit[1]
    plan = _Plan(hidden, out, activation, use_c)
    if len(_PLANS) >= _MAX_PLANS:
        _PLANS.clear()
    _PLANS[key] = ([None if a is None else weakref.ref(a) for a in arrays], plan)
    return plan


def layer_norm_mlp(x, hidden, out, activation="tanh", members=None):
    """act(LayerNorm(x W_l + b_l)) for each hidden layer, then a Linear output layer, as one node.

    Args:
        x: Tensor (B, in) shared by every member, or (E, B, in) one input per member; without an
            ensemble (..., in).
        hidden: list of (W, b, gamma, beta, eps) per hidden layer: W (E, in_l, D_l) (or (in_l, D_l)),
            b, gamma, beta (E, 1, D_l) (or (D_l,)); b may be None.
        out: (W, b) of the output layer: W (E, D_last, N) (or (D_last, N)), b (E, 1, N) or None.
        activation: "tanh" or "relu".
        members: None, or the sorted, distinct ensemble members to evaluate (e.g. RLPD's target
            subset), reading their weights in place (no copies); only without a graph (no_grad).
    Returns: Tensor (E, B, N) (with members (M, B, N); without an ensemble (..., N)). Equal to the
        composition ``linear(h, W, b)`` of ``linear_layer_norm`` layers (up to float rounding).
    """
    x = _tensor(x)
    plan = _plan(hidden, out, activation)
    E, ensemble, L, N, dims, eps = plan.E, plan.ensemble, plan.L, plan.N, plan.dims, plan.eps
    Ws, b3, g3, be3, Wo = plan.arrays(hidden, out)
    xshape = x.data.shape
    if not xshape or (ensemble and len(xshape) not in (2, 3)) or (ensemble and len(xshape) == 3 and xshape[0] != E):
        raise ValueError(f"layer_norm_mlp: input shape {xshape} does not fit an ensemble of {E} "
                         f"(expected (B, in) or ({E}, B, in))" if ensemble else
                         f"layer_norm_mlp: input shape {xshape}, expected (..., in)")
    if xshape[-1] != plan.in_dim:
        want = (E, xshape[-1]) if ensemble else (xshape[-1],)
        raise ValueError(f"layer_norm_mlp: layer 0 weight shape {Ws[0].shape[1:] if not ensemble else Ws[0].shape}, "
                         f"expected {want + ('out',)}")
    graph = _grad_enabled() and (x.requires_grad or plan.any_grad)
    if members is None:
        sel, M = None, E
    else:
        chosen = np.asarray(members)
        if chosen.ndim != 1 or chosen.dtype.kind not in "iu":  # (not bools, floats or strings: no silent int())
            raise ValueError(f"layer_norm_mlp: members must be a list of integer member indices, got {members!r}")
        sel = chosen.tolist()
        M = len(sel)
        if not ensemble:
            raise ValueError(f"layer_norm_mlp: members= needs an ensemble (weights (E, in, out)), got weights "
                             f"{Ws[0].shape}")
        if graph:
            raise ValueError("layer_norm_mlp: members= evaluates without a graph (under no_grad, as RLPD's target "
                             "critics), but a gradient was asked for")
        if not sel or not all(0 <= a < b for a, b in zip(sel, sel[1:] + [E])):
            raise ValueError(f"layer_norm_mlp: members {sel} must be sorted, distinct members of an ensemble of {E}")
        if len(xshape) == 3:
            raise ValueError(f"layer_norm_mlp: members need an input (B, in) shared by every member, got {xshape}")
    stacked = ensemble and len(xshape) == 3
    R = xshape[-2] if ensemble else math.prod(xshape[:-1])
    xs = x.data if stacked else x.data.reshape(R, xshape[-1])           # (E, R, K) or (R, K)
    dtype = plan.dtype if x.data.dtype == plan.dtype else np.result_type(x.data, plan.dtype)
    act, use_c, head = plan.act, plan.use_c and dtype == np.float32, plan.head and dtype == np.float32
    # Buffers, each (M, R, D_l): h holds x W (+ b), then xhat in place; y = act(gamma xhat + beta).
    h = [np.empty((M, R, D), dtype) for _, D in dims]
    y = [np.empty((M, R, D), dtype) for _, D in dims]
    rstd = [np.empty((M, R, 1), dtype) for _ in dims]
    q = np.empty((M, R, N), dtype)
    if use_c:
        lib, NULL = kernels.lib(), kernels.ffi().NULL
        c = _pointers(*h, *y, *rstd, *b3, *g3, *be3, Wo if head else None, q if head else None)
        ph, py, pr, pb, pg, pbe = (c[i * L:(i + 1) * L] for i in range(6))
        pWo, pq = c[-2:]
        # each layer's C call after its row range: (bias, gamma, beta, eps, act, xhat, rstd, y, head w, head out)
        tails = [(pb[l], pg[l], pbe[l], eps[l], act, ph[l] if graph else NULL, pr[l], py[l],
                  pWo if head and l == L - 1 else NULL, pq if head and l == L - 1 else NULL) for l in range(L)]
        forward_c = lib.mh_layer_norm_forward

    def forward(m_lo, m_hi):
        for m in range(m_lo, m_hi):
            e = m if sel is None else sel[m]  # the member's weights; its outputs are row block m
            inp = xs[e] if stacked else xs
            for l in range(L):
                D = dims[l][1]
                np.matmul(inp, Ws[l][e], out=h[l][m])                       # (R, D)
                if use_c:
                    tail = tails[l]
                    if e != m:  # the loop reads member k // R's vectors for row k: shift them to member e
                        s = (e - m) * D  # e > m (members sorted, distinct): still inside their arrays
                        tail = tuple(NULL if t is NULL else t + s for t in tail[:3]) + tail[3:8] + \
                            (NULL if tail[8] is NULL else tail[8] + s,) + tail[9:]
                    forward_c(R, D, m * R, (m + 1) * R, ph[l], *tail)
                else:  # autodiff's NumPy reference on this member's rows (xhat in place of h)
                    o, p = slice(m, m + 1), slice(e, e + 1)
                    if b3[l] is not None:
                        h[l][m] += b3[l][e]
                    _layer_norm_rows_numpy(h[l][o], g3[l][p], be3[l][p], eps[l], h[l][o], rstd[l][o], y[l][o], 0, R)
                    if activation == "tanh":
                        np.tanh(y[l][m], out=y[l][m])
                    else:
                        np.maximum(y[l][m], 0, out=y[l][m])
                inp = y[l][m]
            if not head:
                np.matmul(inp, Wo[e], out=q[m])                               # (R, N)
    work = M * R * dims[-1][1] if use_c else 0  # the NumPy references split their own work: no nesting
    split_work(forward, M, work)
    W_out, b_out = out
    if b_out is not None:
        q += (b_out.data if sel is None else b_out.data[sel]).reshape(M, 1, N)
    data = q if ensemble else q.reshape(xshape[:-1] + (N,))          # (E, R, N) or (..., N)
    if not graph:
        return Tensor._make(data, (), None)
    params = [t for (W, b, g, be, _) in hidden for t in (W, b, g, be) if t is not None]
    params += [W_out] + ([b_out] if b_out is not None else [])

    need_W, need_b, need_g, need_be, need_gb = plan.need_W, plan.need_b, plan.need_g, plan.need_be, plan.need_gb
    need_Wo, need_bo = plan.need_Wo, plan.need_bo
    parts = x._parts if x._parts is not None else ((x,), (0, xshape[-1]), (x.requires_grad,))
    need_x = any(parts[2])
    # below[l]: the gradient of layer l's input is needed (by the input x or a layer under l)
    below = [need_x or u for u in plan.under]

    def backward(g):
        gq = np.ascontiguousarray(g.reshape(E, R, N))
        if use_c and not kernels.fits(gq):
            gq = gq.astype(np.float32)
        dy = [np.empty((E, R, D), dtype) for _, D in dims]  # dL/dy of each layer (unused for the top with a head)
        # dL/d(x W + b) of each layer: below the top, in dy's own buffer (the LayerNorm backward
        # reads each dy value before it writes dz there, in C and in NumPy), which the matrix
        # product just wrote and so is still in cache; a fresh array would be fetched first.
        dz = dy[:-1] + [np.empty((E, R, dims[-1][1]), dtype)]
        dW = [_grad_buffer(W, (E, k, D), False) if n else (None, False) for (W, *_), (k, D), n in zip(hidden, dims, need_W)]
        zero = use_c  # the C loops add into dgamma, dbeta, dbias (and the head's dW)
        dg = [_grad_buffer(t, (E, D), zero) if n else (np.zeros((E, D), dtype), False) if nn else (None, False)
              for (_, _, t, _, _), (_, D), n, nn in zip(hidden, dims, need_g, need_gb)]
        dbe = [_grad_buffer(t, (E, D), zero) if n else (np.zeros((E, D), dtype), False) if nn else (None, False)
               for (_, _, _, t, _), (_, D), n, nn in zip(hidden, dims, need_be, need_gb)]
        db = [_grad_buffer(t, (E, D), zero) if n else (None, False) for (_, t, *_), (_, D), n in zip(hidden, dims, need_b)]
        dWo = _grad_buffer(W_out, (E, dims[-1][1], N), head) if need_Wo else (None, False)
        dbo = _grad_buffer(b_out, (E,), True) if head and need_bo else (None, False)  # the head's bias, in C
        dparts = [np.empty((E,) + t.data.shape if not stacked else t.data.shape, dtype) if n else None
                  for t, n in zip(parts[0], parts[2])]
        if use_c:
            c = _pointers(gq, *dz, *dy, *[d[0] for d in dg], *[d[0] for d in dbe], *[d[0] for d in db],
                          dWo[0] if head else None, dbo[0])
            pgq, pdz, pdy = c[0], c[1:1 + L], c[1 + L:1 + 2 * L]
            pdg, pdbe, pdb, pdWo, pdbo = c[1 + 2 * L:1 + 3 * L], c[1 + 3 * L:1 + 4 * L], c[1 + 4 * L:1 + 5 * L], c[-2], c[-1]
            # each layer's C call after its members (g or NULL, head_g, head_w, dhead_w, dhead_b, y, xhat, rstd,
            # gamma, dx, dgamma, dbeta, dbias): from dy, and (the top layer) from the head
            rest = [(py[l], ph[l], pr[l], pg[l], pdz[l], pdg[l], pdbe[l], pdb[l]) for l in range(L)]
            tails = [[(act, pdy[l], NULL, NULL, NULL, NULL) + rest[l],
                      (act, NULL, pgq, pWo, pdWo if need_Wo else NULL, pdbo) + rest[l]] for l in range(L)]
            backward_c = lib.mh_layer_norm_backward

        def ln_backward(l, e, from_head):
            """dz[l][e] (and this member's dgamma, dbeta, dbias) from dy[l][e] or the head."""
            D = dims[l][1]
            if use_c:
                backward_c(R, D, e, e + 1, *tails[l][from_head])
                return
            m = slice(e, e + 1)
            dx, dgam, dbet, dbias = _layer_norm_backward(dy[l][m], y[l][m], h[l][m], rstd[l][m], g3[l][m], activation,
                                                         False, True, need_gb[l], need_b[l])
            dz[l][e] = dx[0]
            for (buf, _), d, n in ((dg[l], dgam, need_g[l]), (dbe[l], dbet, need_be[l]), (db[l], dbias, need_b[l])):
                if n:
                    buf[e] = d[0]

        def members(e_lo, e_hi):
            for e in range(e_lo, e_hi):
                top = y[L - 1][e]
                if head:
                    ln_backward(L - 1, e, True)  # dWo[e] too
                else:
                    if need_Wo:
                        np.matmul(top.T, gq[e], out=dWo[0][e])                # (D, N)
                    np.matmul(gq[e], Wo[e].T, out=dy[L - 1][e])               # (R, D)
                    ln_backward(L - 1, e, False)
                for l in range(L - 1, -1, -1):
                    inp = (xs[e] if stacked else xs) if l == 0 else y[l - 1][e]
                    if need_W[l]:
                        np.matmul(inp.T, dz[l][e], out=dW[l][0][e])           # (k, D)
                    if l > 0 and below[l]:
                        np.matmul(dz[l][e], Ws[l][e].T, out=dy[l - 1][e])     # (R, k)
                        ln_backward(l - 1, e, False)
                if need_x:  # only the columns of the parts that need a gradient
                    for t, (lo, hi), n, d in zip(parts[0], zip(parts[1][:-1], parts[1][1:]), parts[2], dparts):
                        if n:
                            np.matmul(dz[0][e], Ws[0][e][lo:hi].T, out=d[e].reshape(R, hi - lo))
        split_work(members, E, work)
        for t, n, d in zip(parts[0], parts[2], dparts):  # summed over the members in order: the same bits on any thread split
            if n:
                t._accum(d if stacked else (d.sum(axis=0) if E > 1 else d[0]))
        for (W, *_), (buf, own) in zip(hidden, dW):
            if buf is not None and not own:
                W._accum(buf.reshape(W.shape))
        for (_, b, g_, be, _), bufs, needs in zip(hidden, zip(db, dg, dbe), zip(need_b, need_g, need_be)):
            for t, (buf, own), n in zip((b, g_, be), bufs, needs):
                if n and not own:
                    t._accum(buf.reshape(t.shape))
        if dWo[0] is not None and not dWo[1]:
            W_out._accum(dWo[0].reshape(W_out.shape))
        if dbo[0] is not None and not dbo[1]:
            b_out._accum(dbo[0].reshape(b_out.shape))
        elif need_bo and dbo[0] is None:
            _reduce_into(b_out, gq if ensemble else gq[0])
    return Tensor._make(data, (x,) + tuple(params), backward)
