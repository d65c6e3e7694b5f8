# %% [markdown]
# # Tutorial 01: reverse-mode autodiff, by hand and with `minihil.nn`
#
# Every network in HIL-SERL (the ensemble of critics, the actor, the grasp critic, the reward
# classifier) is trained by gradient descent, so the first thing minihil needs is a way to get
# gradients. `minihil/autodiff.py` (the engine) is a small reverse-mode autodiff over NumPy
# arrays, and `minihil/nn.py` builds the layers (Linear, LayerNorm, MLP, ...) on it; `nn` also
# re-exports the engine, so this tutorial writes `nn.Tensor`, `nn.tanh`, `nn.gradcheck` throughout:
#
# * every operation computes its output *and* remembers a `backward(g)` function that, given the
#   gradient `g = dL/d(output)`, adds `dL/d(input) = g * d(output)/d(input)` into each input;
# * `loss.backward()` visits the graph from the loss back to the leaves in reverse topological
#   order (an iterative sort, so deep graphs do not hit Python's recursion limit) and calls each
#   node's `backward` once, after all of its consumers have contributed to its gradient.
#
# Run this file as a plain script (`python tutorials/01_autodiff.py`) or cell by cell in an editor
# that understands `# %%` cells. It takes about a second on a 2-core laptop (0.8 s, 16 Dec 2026, at
# load 2; 0.4 s with MINIHIL_QUICK=1, which shrinks it further).

# %%
import os

import numpy as np

import minihil  # noqa: F401  (sets up headless defaults; import it before anything that renders)
from minihil import nn

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
rng = np.random.default_rng(0)  # the only source of randomness in this tutorial

# %% [markdown]
# ## 1. A tiny graph, by hand
#
# Take f(a, b) = (a * b + a) * tanh(b) at a = 2, b = 0.5. Name the intermediate values:
#
#     c = a * b        dc/da = b,   dc/db = a
#     d = c + a        dd/dc = 1,   dd/da = 1
#     e = tanh(b)      de/db = 1 - e^2
#     f = d * e        df/dd = e,   df/de = d
#
# Walking backwards from df/df = 1 and adding up every path (the chain rule):
#
#     df/dd = e,  df/de = d
#     df/dc = df/dd * 1
#     df/da = df/dc * b + df/dd * 1        (a is used twice: its two contributions add up)
#     df/db = df/dc * a + df/de * (1 - e^2)

# %%
a_val, b_val = 2.0, 0.5
c = a_val * b_val
d = c + a_val
e = np.tanh(b_val)
f = d * e
df_dd, df_de = e, d
df_dc = df_dd
df_da = df_dc * b_val + df_dd
df_db = df_dc * a_val + df_de * (1 - e ** 2)
print(f"by hand:   f = {f:.6f}, df/da = {df_da:.6f}, df/db = {df_db:.6f}")

# The same graph with minihil.nn. float64 arrays keep float64 (the default dtype is float32).
a = nn.Tensor(np.array(a_val), requires_grad=True)
b = nn.Tensor(np.array(b_val), requires_grad=True)
f_t = (a * b + a) * nn.tanh(b)
f_t.backward()
print(f"minihil:   f = {f_t.item():.6f}, df/da = {a.grad.item():.6f}, df/db = {b.grad.item():.6f}")
assert np.isclose(a.grad, df_da) and np.isclose(b.grad, df_db)
# Expected output: the two lines agree (f = 1.386351, df/da = 0.693176, df/db = 3.283578).

# %% [markdown]
# ## 2. Checking a gradient with finite differences
#
# A backward function can be wrong in ways that still train "a bit". The cure is to compare it
# with the centered difference (L(x + eps) - L(x - eps)) / (2 eps), whose error is about
# eps^2 * L''' in exact arithmetic. In float64 with eps = 1e-6 the agreement is typically 1e-9
# or better. `nn.gradcheck(fn, inputs)` does this for every input element (it weights the outputs
# with a fixed random vector so that every output matters) and raises `GradcheckError` if any
# element disagrees beyond `atol + rtol * |numeric|`.

# %%
def f_fn(a, b):
    return (a * b + a) * nn.tanh(b)


x = nn.Tensor(rng.standard_normal(5), requires_grad=True)
y = nn.Tensor(rng.standard_normal(5), requires_grad=True)
print("gradcheck of f on vectors:", nn.gradcheck(f_fn, [x, y]))


# A deliberately wrong op: forward x^2, backward claims 3x. The checker must catch it, or it
# checks nothing.
def bad_square(x):
    return nn.Tensor._make(x.data ** 2, (x,), lambda g: x._accum(g * 3 * x.data))


try:
    nn.gradcheck(bad_square, [x])
    raise AssertionError("the wrong gradient was not caught")
except nn.GradcheckError as err:
    print("caught, as it should be:", err)
# Expected output: "gradcheck of f on vectors: True", then a message naming an element of
# input 0 where backward gives 3x and finite differences give 2x.

# %% [markdown]
# How small should `eps` be? The centered difference has two errors that pull opposite ways:
# truncation, about eps^2 * |L'''|, shrinks with eps; rounding, about 1e-16 * |L| / eps (float64
# keeps 16 digits of L(x + eps) and L(x - eps), and their difference is divided by 2 eps), grows
# as eps shrinks. The sweep below prints the largest gap between backward and finite differences
# over every element of `x` and `y`, and whether `nn.gradcheck` (atol 1e-5, rtol 1e-4) passes.


# %%
def largest_gap(eps):
    """max |backward - centered difference| over every element of x and y, at this eps."""
    w = np.random.default_rng(0).standard_normal(5)
    out = f_fn(x, y)
    x.grad = y.grad = None
    out.backward(w)
    gap = 0.0
    for t in (x, y):
        grad = t.grad.copy()
        for k in range(t.data.size):
            x0 = t.data[k]
            t.data[k] = x0 + eps
            up = float(np.sum(w * f_fn(x, y).data))
            t.data[k] = x0 - eps
            down = float(np.sum(w * f_fn(x, y).data))
            t.data[k] = x0
            gap = max(gap, abs(grad[k] - (up - down) / (2 * eps)))
    return gap


print("   eps    largest gap   gradcheck")
for eps in [1e-1, 1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12, 1e-14]:
    try:
        verdict = nn.gradcheck(f_fn, [x, y], eps=eps) and "passes"
    except nn.GradcheckError:
        verdict = "FAILS"
    print(f"{eps:8.0e}  {largest_gap(eps):11.1e}   {verdict}")
# Expected output: a U shape. The gap is 6e-4 at eps = 1e-1 (gradcheck fails), shrinks by 100x
# for each 10x smaller eps down to about 1e-10 near eps = 1e-6 (gradcheck's default), then grows
# again: 5e-7 at 1e-10 (passes), 1e-4 at 1e-12 and 6e-3 at 1e-14 (both fail).

# %% [markdown]
# ## 3. A small MLP fitted to a toy function
#
# `nn.MLP([1, 64, 64, 1], rng)` stacks Linear -> LayerNorm -> tanh twice and ends with a plain
# Linear: the same block the HIL-SERL critics and actor use (with 256 units). We fit
# y = sin(x) on [-3, 3] with Adam and the mean squared error.

# %%
mlp = nn.MLP([1, 64, 64, 1], rng)
opt = nn.Adam(mlp.parameters(), lr=3e-3)
x_train = rng.uniform(-3, 3, size=(256, 1)).astype(np.float32)
y_train = np.sin(x_train)
steps = 300 if QUICK else 1500
for step in range(steps + 1):
    opt.zero_grad()
    loss = nn.square(mlp(x_train) - y_train).mean()
    loss.backward()
    opt.step()
    if step % (steps // 5) == 0:
        print(f"step {step:5d}  mse {loss.item():.5f}")
x_test = np.linspace(-3, 3, 7, dtype=np.float32)[:, None]
with nn.no_grad():  # no graph is needed to evaluate
    pred = mlp(x_test).data
print("x      :", np.round(x_test[:, 0], 2))
print("sin(x) :", np.round(np.sin(x_test[:, 0]), 2))
print("MLP(x) :", np.round(pred[:, 0], 2))
assert loss.item() < 0.02, "the MLP should fit sin(x) to a small error"
# Expected output: the mse falls from about 0.5 to below 0.01 (below 0.02 with MINIHIL_QUICK=1),
# and the last two rows agree to about 0.1.

# %% [markdown]
# ## 4. The ensemble layer: E independent networks in one stacked matmul
#
# RLPD (and so HIL-SERL) trains an ensemble of critics. `nn.EnsembleLinear(E, in, out, rng)`
# holds weights of shape (E, in, out) and biases (E, 1, out): one full layer per member, computed
# as one stacked matmul. `nn.EnsembleMLP` builds every layer that way, the output layer included
# (some implementations secretly shared the last layer between critics). Two checks:
#
# 1. the members compute different functions of the same input;
# 2. a loss that depends on member 0 only gives gradient to member 0's slice of every weight.

# %%
E = 3
ens = nn.EnsembleMLP(E, [2, 16, 16, 1], rng)
for name, p in ens.named_parameters().items():
    print(f"{name:15s} shape {p.shape}")
xs = rng.standard_normal((4, 2)).astype(np.float32)
q = ens(xs)  # (E, B, 1): the same batch seen by every member
print("outputs of the 3 members for the first input:", np.round(q.data[:, 0, 0], 3))

q[0].sum().backward()  # a loss of member 0 alone
for name, p in ens.named_parameters().items():
    print(f"{name:15s} |grad| per member: {np.round(np.abs(p.grad).reshape(E, -1).sum(1), 3)}")
    assert np.all(p.grad[1:] == 0) and np.any(p.grad[0] != 0)
# Expected output: three different outputs; every gradient is non-zero for member 0 and exactly
# zero for members 1 and 2.

# %% [markdown]
# ## Questions for the reader
#
# 1. In section 1, `a` is used twice. Where in `minihil/autodiff.py` do its two contributions
#    get added up, and why must that code never modify the incoming gradient array in place?
#    (Hint: `Tensor._accum`, and what `add`'s backward passes to both of its inputs.)
# 2. In the sweep of section 2, which error term (truncation or rounding) makes gradcheck fail at
#    eps = 1e-1, and which at 1e-12? From the two error formulas, at which eps are they equal, and
#    is that where the sweep's gap is smallest? Why must gradcheck run in float64 (at which eps
#    would the two errors balance in float32, which keeps about 7 digits)?
# 3. Fit the MLP of section 3 with `layer_norm=False` and with `activation="relu"`. How do the
#    curves of the mse change?
# 4. Why is the ensemble in section 4 computed as one stacked matmul of shape (E, B, in) x
#    (E, in, out) rather than a Python loop over E separate MLPs? What would a loop cost?
