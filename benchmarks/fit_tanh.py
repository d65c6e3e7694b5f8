"""Fit the rational tanh of minihil/kernels.c (mh_tanh): tanh(x) ~ x P(x^2) / Q(x^2) on [0, 9].

    python benchmarks/fit_tanh.py [--degrees 4 4]

P and Q are polynomials in s = x^2 of the given degrees, Q(0) = 1. The fit minimises the largest
relative error of x P / Q against tanh over a dense grid, in float64: a linearised least-squares
problem (x P(s) - tanh(x) Q(s), weighted by 1 / (tanh(x) Q_previous(s)), so that its residual
is the relative error), reweighted each round by the last round's error (Lawson's iteration,
which moves a least-squares fit toward the minimax one). It prints the coefficients as float32
literals for kernels.c, the fit's relative error, and the float32 evaluation's largest error
against np.tanh on [-12, 12] (what tests/test_kernels.py holds the C loop to).
Beyond |x| = 9, tanh(x) rounds to +-1 in float32 (1 - tanh(9) = 3.0e-8, about half a float step
below 1): kernels.c clamps x to [-9, 9] and the result to [-1, 1] (the fitted function rounds
above 1 at 9, so that every |x| >= 9 gives +-1).
"""
import argparse

import numpy as np

C = 9.0  # the end of the fitted interval


def fit(m, n, rounds=60):
    """(max relative error, P's coefficients, Q's coefficients), lowest degree first, in s = x^2."""
    x = np.unique(np.concatenate([np.linspace(0, C, 40001)[1:], np.geomspace(1e-6, 0.5, 2000)]))
    f = np.tanh(x) / x                                   # = P(s) / Q(s) when the fit is exact
    u = (x / C) ** 2                                     # s scaled to [0, 1] for a well-posed solve
    w, q_prev, best = np.ones_like(x), np.ones_like(x), None
    for _ in range(rounds):
        # unknowns a_0..a_m and b_1..b_n:  sum_k a_k u^k - f sum_k b_k u^k = f
        A = np.hstack([u[:, None] ** np.arange(m + 1), -f[:, None] * u[:, None] ** np.arange(1, n + 1)])
        sw = np.sqrt(w) / (f * q_prev)
        coef = np.linalg.lstsq(A * sw[:, None], f * sw, rcond=None)[0]
        a, b = coef[:m + 1], np.concatenate([[1.0], coef[m + 1:]])
        q_prev = np.polyval(b[::-1], u)
        err = np.polyval(a[::-1], u) / q_prev / f - 1.0
        if best is None or np.abs(err).max() < best[0]:
            best = (np.abs(err).max(), a, b)
        w = np.maximum(w * np.abs(err) / np.sum(w * np.abs(err)), 1e-12)
    e, a, b = best
    return e, a / C ** (2 * np.arange(m + 1)), b / C ** (2 * np.arange(n + 1))


def tanh_float32(x, a, b):
    """kernels.c's mh_tanh in float32 with NumPy (the same operations in the same order)."""
    x = x.astype(np.float32)
    c = np.float32(C)
    xc = np.minimum(np.maximum(x, -c), c)
    s = xc * xc
    p, q = np.full_like(s, a[-1]), np.full_like(s, b[-1])
    for k in a[-2::-1]:
        p = p * s + k
    for k in b[-2::-1]:
        q = q * s + k
    return np.minimum(np.maximum(xc * p / q, np.float32(-1)), np.float32(1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", type=int, nargs=2, default=(4, 4), help="degrees of P and Q in x^2")
    args = parser.parse_args()
    e, a, b = fit(*args.degrees)
    a32, b32 = a.astype(np.float32), b.astype(np.float32)
    print(f"P (s^0 first): {', '.join(f'{float(v):.8g}f' for v in a32)}")
    print(f"Q (s^0 first): {', '.join(f'{float(v):.8g}f' for v in b32)}")
    print(f"relative error of the fit (float64): {e:.2e}")
    x = np.concatenate([np.linspace(-12, 12, 2_400_001), np.geomspace(1e-30, 1, 10_001)]).astype(np.float32)
    y, ref = tanh_float32(x, a32, b32), np.tanh(x)
    err = np.abs(y.astype(np.float64) - ref)
    print(f"float32 evaluation against np.tanh: max abs error {err.max():.2e}, "
          f"max {np.max(err / np.spacing(np.abs(ref))):.1f} float steps")


if __name__ == "__main__":
    main()
