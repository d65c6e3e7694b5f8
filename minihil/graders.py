"""The graders of the course assignments (``python -m minihil.assignments``; issue 16).

Each assignment is an ``Assignment``: a title, the paper's equation or law it teaches, the one
line its stub raises, its checks (functions below, each a small case with a message that names
the case, the expected and the got value and the equation) and the repository's own tests that
exercise its region (``tests/test_*.py`` node ids, run in-process by pytest). A check computes its
expected value another way than the solution does (a loop, a definition, finite differences, a
property), so the grader is not the solution written twice.

Layer 3, with ``assignments.py``: only that command imports this module. The minihil modules a
check needs are imported inside it, so that ``list`` and ``make`` stay quick.
"""
import contextlib
import dataclasses
import io
import math
import os
import re
import traceback

import numpy as np


class Fail(AssertionError):
    """A check's verdict: the message says which case, expected vs got, and the law."""


class Skip(Exception):
    """A check that cannot run here (e.g. the C kernels are not built); it counts as passed."""


@dataclasses.dataclass
class Assignment:
    name: str
    title: str
    paper: str
    """the paper's equation or law (or the engine's rule) the assignment teaches."""
    kind: str
    """code (write a region), experiment (code + an answer sheet) or bughunt (find a planted bug)."""
    stub: str
    """what the stub's NotImplementedError says to implement (one line)."""
    checks: list
    tests: list = dataclasses.field(default_factory=list)
    needs: tuple = ()
    """assignments whose code these checks run (their stubs make these checks fail too)."""
    answer_sheet: str = ""
    """experiment: the empty answer sheet make writes to assignments/answers/NAME.md."""
    law: str = ""
    """the equation in full; a failed check's message that does not show it gets it appended."""


def close(case, got, expected, law, atol=1e-6, rtol=1e-5):
    """Fail unless got matches expected (shapes too); the message shows the first bad entry."""
    got_a, exp_a = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    if got_a.shape != exp_a.shape:
        raise Fail(f"{case}: expected shape {exp_a.shape}, got {got_a.shape}\n{law}")
    bad = ~np.isclose(got_a, exp_a, atol=atol, rtol=rtol)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise Fail(f"{case}: at index {idx} expected {exp_a[idx]:.6g}, got {got_a[idx]:.6g} "
                   f"({int(bad.sum())} of {bad.size} entries differ; tolerance {atol:g} + {rtol:g} * |expected|)\n{law}")


def expect(condition, message):
    if not condition:
        raise Fail(message)


# ============================================ running ============================================

def _where(err):
    frames = [f for f in traceback.extract_tb(err.__traceback__) if f"{os.sep}minihil{os.sep}" in f.filename]
    return f" at {os.path.relpath(frames[-1].filename)}:{frames[-1].lineno}" if frames else ""


def _describe(err):
    """A line for an unexpected exception: its type, message and the minihil line that raised it."""
    return f"{type(err).__name__}{_where(err)}: {err}"


def with_law(message, law):
    """A failure message ends with the equation it is about (a check's own text may leave it out)."""
    if law and law.split("\n")[0] not in message:
        return f"{message}\n{law}"
    return message


def run_check(fn, name, law=""):
    """-> (ok, label, message) for one check function."""
    label = (fn.__doc__ or fn.__name__).strip().split("\n")[0]
    try:
        fn()
    except Skip as err:
        return True, f"{label} (SKIPPED: {err})", ""
    except NotImplementedError as err:
        text = str(err)
        other = re.match(r"assignment ([\w-]+):", text)
        if other and other.group(1) != name:
            return False, label, f"needs assignment {other.group(1)} first (its stub raised: {text})"
        return False, label, f"not implemented yet: {text}"
    except AssertionError as err:
        return False, label, with_law(str(err) or _describe(err), law)
    except Exception as err:  # a crash in the student's code is a failed check, with its location
        return False, label, with_law(_describe(err), law)
    except SystemExit as err:  # sys.exit() in the student's code must not end the grading as a pass
        return False, label, f"the code called sys.exit({err.code!r}) during this check{_where(err)}; return a value instead"
    return True, label, ""


class _Collect:
    """pytest plugin: the outcome of every test, for the grader's lines."""

    def __init__(self):
        self.outcomes = {}

    def pytest_runtest_logreport(self, report):
        if report.when == "call" or report.outcome != "passed":
            base = report.nodeid.split("[")[0]
            ok, message = self.outcomes.get(base, (True, ""))
            if report.outcome == "failed" and ok:
                crash = getattr(report.longrepr, "reprcrash", None)
                text = crash.message if crash is not None else str(report.longrepr)[-600:]
                ok, message = False, f"{report.nodeid}: {text}"
            self.outcomes[base] = (ok, message)


def run_tests(nodeids, root, name=""):
    """Run repository tests in this process. -> [(ok, label, message)], one per test function."""
    if not nodeids:
        return []
    if not os.path.isdir(os.path.join(root, "tests")):
        return [(True, f"repository test {n} (SKIPPED: no tests/ folder here)", "") for n in nodeids]
    import pytest
    collect = _Collect()
    args = [os.path.join(root, n) for n in nodeids] + [
        "-q", "-p", "no:cacheprovider", "-o", "addopts=", "--rootdir", root, "-W", "ignore::DeprecationWarning"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        pytest.main(args, plugins=[collect])
    results = []
    for n in nodeids:
        ok, message = collect.outcomes.get(n, (False, f"{n}: was not collected (renamed or deleted?)\n"
                                                      f"{out.getvalue()[-800:]}"))
        other = re.search(r"NotImplementedError: assignment ([\w-]+):", message)
        if other and other.group(1) != name:
            message = f"needs assignment {other.group(1)} first (its stub raised): {message}"
        results.append((ok, f"repository test {n}", message))
    return results


def run_checks(assignment, root):
    return ([run_check(fn, assignment.name, assignment.law) for fn in assignment.checks]
            + run_tests(assignment.tests, root, assignment.name))


# ====================================== matmul-backward ==========================================

MATMUL_LAW = "matmul's backward: for C = A @ B and G = dL/dC, dL/dA = G @ B^T and dL/dB = A^T @ G (summed over any broadcast axis)"


def _t(rng, *shape):
    from minihil import nn
    return nn.Tensor(rng.standard_normal(shape), requires_grad=True)  # float64: kept as float64


def _matmul_case(case, sa, sb):
    from minihil import nn
    rng = np.random.default_rng(0)
    a, b = _t(rng, *sa), _t(rng, *sb)
    out = nn.matmul(a, b)
    g = rng.standard_normal(out.shape)
    g0 = g.copy()
    out.backward(g)
    expect(a.grad is not None and b.grad is not None, f"{case}: A.grad or B.grad is None after backward\n{MATMUL_LAW}")
    ga, gb = g @ np.swapaxes(b.data, -1, -2), np.swapaxes(a.data, -1, -2) @ g
    while ga.ndim > a.ndim:
        ga = ga.sum(0)
    while gb.ndim > b.ndim:
        gb = gb.sum(0)
    close(f"{case}: dL/dA", a.grad, ga, MATMUL_LAW)
    close(f"{case}: dL/dB", b.grad, gb, MATMUL_LAW)
    expect(np.array_equal(g, g0), f"{case}: backward modified the upstream gradient G in place; "
                                  f"never write into g (it may be shared with other inputs)")


def matmul_plain():
    """2-D: (3, 4) @ (4, 5)"""
    _matmul_case("(3, 4) @ (4, 5)", (3, 4), (4, 5))


def matmul_stacked():
    """stacked, as in the critic ensemble: (E, B, in) @ (E, in, out)"""
    _matmul_case("(4, 3, 5) @ (4, 5, 2)", (4, 3, 5), (4, 5, 2))


def matmul_shared_weight():
    """a matrix shared by every member: (E, B, in) @ (in, out), dL/dB summed over members"""
    _matmul_case("(4, 3, 5) @ (5, 2)", (4, 3, 5), (5, 2))


def matmul_shared_input():
    """an input shared by every member: (B, in) @ (E, in, out), dL/dA summed over members"""
    _matmul_case("(3, 5) @ (4, 5, 2)", (3, 5), (4, 5, 2))


def matmul_accumulates():
    """gradients accumulate (+=): A used twice, L = sum(A @ B + A @ C)"""
    from minihil import nn
    rng = np.random.default_rng(1)
    a, b, c = _t(rng, 3, 4), _t(rng, 4, 2), _t(rng, 4, 2)
    (nn.matmul(a, b) + nn.matmul(a, c)).sum().backward()
    close("A used twice: dL/dA", a.grad, np.ones((3, 2)) @ (b.data + c.data).T,
          "a node used twice gets the sum of both paths' gradients: accumulate with +=, never overwrite\n" + MATMUL_LAW)


def matmul_only_needed():
    """only inputs that require a gradient get one (a constant B keeps grad None)"""
    from minihil import nn
    rng = np.random.default_rng(2)
    a, b = _t(rng, 3, 4), nn.Tensor(rng.standard_normal((4, 2)))
    nn.matmul(a, b).sum().backward()
    expect(b.grad is None, "a constant B (requires_grad=False) got a gradient; use need_b")
    close("dL/dA with a constant B", a.grad, np.ones((3, 2)) @ b.data.T, MATMUL_LAW)


def matmul_gradcheck_linear():
    """gradcheck of nn.linear with ensemble weights (float64 finite differences)"""
    from minihil import nn
    rng = np.random.default_rng(3)
    x, W, b = _t(rng, 4, 3), _t(rng, 2, 3, 5), _t(rng, 2, 1, 5)
    try:
        nn.gradcheck(lambda x, W, b: nn.linear(x, W, b), [x, W, b])
    except nn.GradcheckError as err:
        raise Fail(f"linear (4, 3) x (2, 3, 5) + (2, 1, 5): {err}\n{MATMUL_LAW}") from None


# ===================================== layernorm-backward ========================================

LN_LAW = ("LayerNorm's backward, per row with gz = g * act'(z), gh = gz * gamma: dgamma = sum_rows gz * xhat, "
          "dbeta = sum_rows gz,\n  dx = (gh - mean(gh) - xhat * mean(gh * xhat)) / sqrt(var + eps)")


def _ln_gradcheck(case, sx, sg, activation=None):
    from minihil import nn
    rng = np.random.default_rng(4)
    x = _t(rng, *sx)
    gamma = nn.Tensor(1.0 + 0.3 * rng.standard_normal(sg), requires_grad=True)
    beta = _t(rng, *sg)
    try:
        nn.gradcheck(lambda x, g, b: nn.layer_norm(x, g, b, activation=activation), [x, gamma, beta])
    except nn.GradcheckError as err:
        raise Fail(f"{case}: {err} (input 0 is x, 1 gamma, 2 beta)\n{LN_LAW}") from None


def ln_shared():
    """gradcheck: x (6, 5) with one gamma, beta (5,)"""
    _ln_gradcheck("x (6, 5), gamma (5,)", (6, 5), (5,))


def ln_members():
    """gradcheck: per member, x (3, 4, 5) with gamma, beta (3, 1, 5)"""
    _ln_gradcheck("x (3, 4, 5), gamma (3, 1, 5)", (3, 4, 5), (3, 1, 5))


def ln_activations():
    """gradcheck: LayerNorm followed by tanh and by relu (the fused node)"""
    _ln_gradcheck("x (6, 5), tanh", (6, 5), (5,), "tanh")
    _ln_gradcheck("x (3, 4, 5), relu", (3, 4, 5), (3, 1, 5), "relu")


def ln_matches_c():
    """your NumPy backward equals the C kernel's on float32 (the path training uses)"""
    from minihil import kernels, nn
    if not kernels.available():
        raise Skip("the C kernels are not built here (pip install -e .)")
    rng = np.random.default_rng(5)
    grads = []
    for use in (True, False):
        previous = kernels.use_c(use)
        try:
            x = nn.Tensor(rng.standard_normal((3, 8, 16)).astype(np.float32) if not grads else x0, requires_grad=True)
            x0 = x.data.copy()
            gamma = nn.Tensor(np.linspace(0.5, 1.5, 48, dtype=np.float32).reshape(3, 1, 16), requires_grad=True)
            beta = nn.Tensor(np.zeros((3, 1, 16), np.float32), requires_grad=True)
            y = nn.layer_norm(x, gamma, beta, activation="tanh")
            (y * nn.Tensor(np.cos(np.arange(y.data.size, dtype=np.float32)).reshape(y.shape))).sum().backward()
            grads.append((x.grad.copy(), gamma.grad.copy(), beta.grad.copy()))
        finally:
            kernels.use_c(previous)
    for what, c, mine in zip(("dx", "dgamma", "dbeta"), *grads):
        close(f"float32 x (3, 8, 16), tanh: {what}, C kernel (expected) vs your NumPy", mine, c, LN_LAW, atol=1e-5, rtol=1e-4)


# ======================================== rlpd-target ============================================

EQ1 = ("HIL-SERL Eq. (1)'s target y = r + gamma * E_{a'~pi} Q_target(s', a'), as RLPD implements it:\n"
       "  y = r + gamma * mask * min_{k in K} Q_target_k(s', a'), K a random subset of num_min_qs of the num_qs critics")


def subset_properties():
    """sample_min_subset: num_min_qs distinct members in range, sorted, int"""
    from minihil import rlpd
    rng = np.random.default_rng(0)
    for E, M in ((10, 2), (4, 4), (5, 1)):
        for _ in range(50):
            k = np.asarray(rlpd.sample_min_subset(E, M, rng))
            expect(k.shape == (M,) and k.dtype.kind == "i", f"sample_min_subset({E}, {M}): expected {M} integers, got {k!r}")
            expect(len(set(k.tolist())) == M, f"sample_min_subset({E}, {M}): members repeat in {k} (draw without replacement)")
            expect(k.min() >= 0 and k.max() < E, f"sample_min_subset({E}, {M}): {k} is outside range({E})")
            expect(np.all(np.diff(k) > 0), f"sample_min_subset({E}, {M}): {k} is not sorted")


def subset_uniform():
    """sample_min_subset: every member equally likely (20,000 draws of 2 of 10)"""
    from minihil import rlpd
    rng = np.random.default_rng(1)
    counts = np.zeros(10)
    for _ in range(20000):
        counts[rlpd.sample_min_subset(10, 2, rng)] += 1
    freq = counts / 20000
    worst = int(np.argmax(np.abs(freq - 0.2)))
    expect(np.all(np.abs(freq - 0.2) < 0.02), f"critic {worst} entered {freq[worst]:.3f} of the subsets, expected 0.2 "
                                              f"(every critic with probability num_min_qs / num_qs)")


def subset_seeded():
    """sample_min_subset: the draws come from rng alone (the same seed, the same subsets)"""
    from minihil import rlpd
    a = [rlpd.sample_min_subset(10, 2, np.random.default_rng(7)).tolist() for _ in range(3)]
    expect(a[0] == a[1] == a[2], f"three generators seeded 7 gave {a}; use only the rng argument (no global random state)")


def target_loop():
    """target_q: equals a loop over the batch (min over the subset, mask, gamma)"""
    from minihil import rlpd
    rng = np.random.default_rng(2)
    M, B, gamma = 3, 9, 0.97
    next_q = rng.standard_normal((M, B))
    reward, mask = rng.random(B), (rng.random(B) < 0.6).astype(float)
    y = rlpd.target_q(reward, mask, next_q, gamma)
    expected = [reward[i] + gamma * mask[i] * min(next_q[m, i] for m in range(M)) for i in range(B)]
    close("target_q, 3 target critics, batch 9", y, expected, EQ1)
    expect(np.asarray(y).dtype == np.float32, f"target_q returns {np.asarray(y).dtype}, expected float32 (the critics' dtype)")


def target_masks():
    """target_q: termination (mask 0) gives y = r; a time limit (mask 1) bootstraps"""
    from minihil import rlpd
    y = rlpd.target_q(np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([[5.0, 5.0], [3.0, 3.0]]), 0.9)
    close("row 0 terminated (mask 0), row 1 cut by the time limit (mask 1)", y, [1.0, 0.9 * 3.0], EQ1)


def target_entropy_backup():
    """target_q with backup_entropy: the soft value min Q - alpha log pi(a'|s')"""
    from minihil import rlpd
    rng = np.random.default_rng(3)
    next_q, logp = rng.standard_normal((2, 4)), rng.standard_normal(4)
    reward, mask = np.zeros(4), np.ones(4)
    y = rlpd.target_q(reward, mask, next_q, 0.5, logp, 0.2, backup_entropy=True)
    close("backup_entropy=True, alpha 0.2", y, 0.5 * (next_q.min(0) - 0.2 * logp),
          EQ1 + "\n  with SAC's entropy backup: min Q - alpha log pi(a'|s')")
    y = rlpd.target_q(reward, mask, next_q, 0.5, logp, 0.2, backup_entropy=False)
    close("backup_entropy=False (RLPD's default): next_logp is ignored", y, 0.5 * next_q.min(0), EQ1)


# ======================================== rlpd-actor =============================================

EQ2 = ("HIL-SERL Eq. (2) L_pi = -E_s[ E_{a~pi} Q(s, a) + alpha H(pi(.|s)) ], as RLPD implements it:\n"
       "  L_pi = mean_B[ alpha * log pi(a|s) - mean_E Q_E(s, a) ] (-log pi estimates H; the mean over the E critics)")
TEMP = "SAC's temperature loss: L(alpha) = alpha * (H - target_entropy), H = -mean(log pi) held constant"


def actor_value_and_grad():
    """actor_loss: its value and dL/dQ = -1/(E B), dL/dlogp = alpha / B"""
    from minihil import nn, rlpd
    rng = np.random.default_rng(0)
    E, B, alpha = 3, 5, 0.2
    q, logp = _t(rng, E, B), _t(rng, B)
    loss = rlpd.actor_loss(q, logp, alpha)
    expected = np.mean([alpha * logp.data[i] - np.mean(q.data[:, i]) for i in range(B)])
    close("actor_loss, 3 critics, batch 5", loss.data, expected, EQ2)
    loss.backward()
    expect(q.grad is not None and logp.grad is not None, "actor_loss must be built from the Tensors q and logp, so that "
                                                          "gradients reach the actor (got no gradient)")
    close("dL/dQ", q.grad, np.full((E, B), -1.0 / (E * B)), EQ2 + "\n  (the mean over critics, not the min)")
    close("dL/dlogp", logp.grad, np.full(B, alpha / B), EQ2)


def temperature_value():
    """temperature_loss: alpha * (H - target) with H = -mean(log pi)"""
    from minihil import nn, rlpd
    log_alpha = nn.Parameter(np.array([math.log(0.05)], np.float32))
    logp = np.array([0.5, -1.0, 2.0, 0.1])
    loss = rlpd.temperature_loss(log_alpha, logp, -0.5)
    close("alpha 0.05, mean log pi 0.4, target -0.5", np.asarray(loss.data).reshape(()), 0.05 * (-0.4 + 0.5), TEMP, atol=1e-7)


def temperature_direction():
    """temperature_loss: alpha rises while the entropy is below the target, falls while above"""
    from minihil import nn, rlpd
    for entropy, sign, word in ((-2.0, -1, "rise"), (1.0, 1, "fall")):
        log_alpha = nn.Parameter(np.array([math.log(0.01)], np.float32))
        rlpd.temperature_loss(log_alpha, np.full(8, -entropy), -0.5).backward()
        g = None if log_alpha.grad is None else float(log_alpha.grad[0])
        expect(g is not None, "temperature_loss gives log_alpha no gradient: build it from nn.exp(log_alpha)")
        close(f"entropy {entropy:+.1f}, target -0.5: d loss / d log(alpha) (alpha must {word})", g,
              0.01 * (entropy + 0.5), TEMP + "\n  its gradient in log(alpha) is alpha * (H - target)", atol=1e-7)


# ======================================== tanh-gaussian ==========================================

TANH = ("HIL-SERL Eq. (2)'s policy, tanh-squashed: a = tanh(u), u = mean + exp(log_std) * eps;\n"
        "  log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)],\n"
        "  with log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) (finite for large |u|)")


def _reference_logp(mean, log_std, eps):
    u = mean + np.exp(log_std) * eps
    log_normal = -0.5 * eps ** 2 - 0.5 * np.log(2 * np.pi) - log_std
    return u, (log_normal - 2.0 * (np.log(2.0) - u - np.logaddexp(0.0, -2.0 * u))).sum(-1)


def tanh_action_and_logp():
    """the action tanh(mean + std eps) and log pi by the change of variables"""
    from minihil import nn, rlpd
    rng = np.random.default_rng(0)
    mean, log_std, eps = rng.standard_normal((6, 3)), 0.3 * rng.standard_normal((6, 3)), rng.standard_normal((6, 3))
    a, logp = rlpd.tanh_gaussian(nn.Tensor(mean), nn.Tensor(log_std), eps)
    u = mean + np.exp(log_std) * eps
    close("a for batch 6, 3 action dims", a.data, np.tanh(u), TANH)
    std = np.exp(log_std)
    naive = (np.log(np.exp(-0.5 * ((u - mean) / std) ** 2) / (std * np.sqrt(2 * np.pi))) - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    close("log pi(a) (B,) against the density of u divided by |da/du|", logp.data, naive, TANH, atol=1e-6)


def tanh_tails():
    """log pi stays finite and right where tanh(u) rounds to +-1 (|u| = 20)"""
    from minihil import nn, rlpd
    mean, log_std, eps = np.array([[20.0, -20.0]], np.float32), np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32)
    _, logp = rlpd.tanh_gaussian(nn.Tensor(mean), nn.Tensor(log_std), eps)
    _, expected = _reference_logp(mean.astype(float), log_std.astype(float), eps.astype(float))
    expect(np.all(np.isfinite(logp.data)), f"u = +-20: log pi = {logp.data} (not finite); log(1 - tanh(u)^2) must not "
                                           f"take log(0)\n{TANH}")
    close("u = (20, -20) in float32", logp.data, expected, TANH, atol=1e-3, rtol=1e-5)


def tanh_gradcheck():
    """gradients reach mean and log_std (the reparameterisation trick): gradcheck"""
    from minihil import nn, rlpd
    rng = np.random.default_rng(1)
    mean, log_std, eps = _t(rng, 4, 2), nn.Tensor(0.2 * rng.standard_normal((4, 2)), requires_grad=True), rng.standard_normal((4, 2))

    def both(m, s):
        a, logp = rlpd.tanh_gaussian(m, s, eps)
        return a.sum(axis=-1) + logp
    try:
        nn.gradcheck(both, [mean, log_std])
    except nn.GradcheckError as err:
        raise Fail(f"sum(a) + log pi as a function of (mean, log_std): {err}\n{TANH}") from None


# ===================================== symmetric-sampling ========================================

SYM = "RLPD / HIL-SERL Sec. 3.1 (symmetric sampling): every batch is B/2 rows from the demo buffer, then B/2 from the RL buffer"


def _buffers(n_demo=6, n_rl=40, extras=None):
    from minihil.buffers import ReplayBuffer
    from minihil.spaces import Box
    space = {"x": Box((2,), np.float32, -1e9, 1e9)}
    demo, rl = ReplayBuffer(100, space, 1, extras=extras), ReplayBuffer(100, space, 1, extras=extras)
    for buf, n, sign in ((demo, n_demo, 1.0), (rl, n_rl, -1.0)):
        for t in range(n):  # obs id: +t in the demo buffer, -(t + 1) in the RL one; reward = action = id / 100
            i = sign * (t + (sign < 0))
            kw = {"grasp_action": np.int64(t % 3), "gripper_changed": bool(t % 2)} if extras else {}
            buf.add({"x": np.array([i, 0], np.float32)}, [i / 100], i / 100, {"x": np.array([i, 1], np.float32)},
                    mask=1.0, done=float(t == n - 1), **kw)
    return demo, rl


def sym_halves():
    """the first B/2 rows come from the demo buffer, the last B/2 from the RL buffer"""
    from minihil.buffers import sample_symmetric
    demo, rl = _buffers()
    batch = sample_symmetric(demo, rl, 16, np.random.default_rng(0))
    ids = batch["obs"]["x"][:, 0]
    expect(ids.shape == (16,), f"batch of 16: obs['x'] has shape {batch['obs']['x'].shape}, expected (16, 2)\n{SYM}")
    expect(np.all(ids[:8] >= 0) and np.all(ids[8:] < 0), f"batch 16: rows' buffer (demo ids >= 0, RL ids < 0): {ids}\n{SYM}")
    expect(np.array_equal(batch.get("from_demo"), np.arange(16) < 8),
           f"from_demo should be 8 True then 8 False, got {batch.get('from_demo')}\n{SYM}")


def sym_rows_aligned():
    """every field is concatenated the same way (obs, next_obs, action, reward, mask, done of one row agree)"""
    from minihil.buffers import sample_symmetric
    demo, rl = _buffers()
    batch = sample_symmetric(demo, rl, 12, np.random.default_rng(1))
    ids = batch["obs"]["x"][:, 0]
    close("next_obs['x'][:, 0] of each row", batch["next_obs"]["x"][:, 0], ids, SYM + "\n  (rows of one transition stay together)")
    close("action of each row", batch["action"][:, 0], ids / 100, SYM)
    close("reward of each row", batch["reward"], ids / 100, SYM)
    for field in ("mask", "done"):
        expect(field in batch and len(batch[field]) == 12, f"batch lacks {field!r} (or it has the wrong length)")


def sym_seeded_and_uniform():
    """the rows come from rng alone, uniformly over each buffer"""
    from minihil.buffers import sample_symmetric
    demo, rl = _buffers()
    a = sample_symmetric(demo, rl, 8, np.random.default_rng(3))["obs"]["x"]
    b = sample_symmetric(demo, rl, 8, np.random.default_rng(3))["obs"]["x"]
    expect(np.array_equal(a, b), "two generators with the same seed gave different batches; sample with the rng argument")
    rng = np.random.default_rng(4)
    seen = np.concatenate([sample_symmetric(demo, rl, 20, rng)["obs"]["x"][:, 0] for _ in range(200)])
    demo_ids, counts = np.unique(seen[seen >= 0], return_counts=True)
    expect(len(demo_ids) == 6, f"2,000 demo rows drew only demo transitions {demo_ids} of 0-5; sample the whole buffer")
    expect(counts.min() > 0.7 * counts.mean(), f"demo transitions drawn {counts} times: not uniform")
    expect(len(np.unique(seen[seen < 0])) == 40, "the RL half did not reach every RL transition in 2,000 rows")


def sym_extras():
    """a gripper task's integer columns (grasp_action, gripper_changed) are carried too"""
    from minihil import dqn
    from minihil.buffers import sample_symmetric
    demo, rl = _buffers(extras=dqn.GRASP_COLUMNS)
    batch = sample_symmetric(demo, rl, 10, np.random.default_rng(5))
    for k in dqn.GRASP_COLUMNS:
        expect(k in batch and len(batch[k]) == 10, f"the batch lacks the extra column {k!r} of the buffers ({sorted(batch)})")
    t = np.where(batch["obs"]["x"][:, 0] >= 0, batch["obs"]["x"][:, 0], -batch["obs"]["x"][:, 0] - 1)
    close("grasp_action of each row (t % 3)", batch["grasp_action"], t % 3, SYM)


# ==================================== intervention-routing =======================================

ROUTE = "HIL-SERL Sec. 3.4: intervention transitions go to the demo AND the RL buffer; the policy's own to the RL buffer only"


def route_rule():
    """route_transition: who acted decides the buffers"""
    from minihil.hil import route_transition
    for flag, expected in ((True, {"demo", "rl"}), (False, {"rl"})):
        got = route_transition(None, flag)
        expect(isinstance(got, tuple) and set(got) == expected and len(got) == len(expected),
               f"route_transition(None, intervened={flag}): expected the buffer names {sorted(expected)} as a tuple, got {got!r}\n{ROUTE}")


def route_episode():
    """route_batch: an episode with a takeover at steps 2-4 fills the buffers as the paper says"""
    from minihil.buffers import ReplayBuffer
    from minihil.hil import route_batch
    from minihil.spaces import Box
    space = {"x": Box((1,), np.float32, -1e9, 1e9)}
    demo, rl = ReplayBuffer(50, space, 1), ReplayBuffer(50, space, 1)
    T = 7
    intervened = np.array([0, 0, 1, 1, 1, 0, 0], bool)
    batch = dict(obs={"x": np.arange(T, dtype=np.float32)[:, None]}, next_obs={"x": np.arange(1, T + 1, dtype=np.float32)[:, None]},
                 action=np.zeros((T, 1), np.float32), reward=np.zeros(T, np.float32), mask=np.ones(T, np.float32),
                 done=np.zeros(T, np.float32), intervened=intervened)
    added = route_batch(batch, {"demo": demo, "rl": rl})
    expect(added == {"demo": 3, "rl": 7}, f"7 steps, the human at steps 2-4: expected added {{'demo': 3, 'rl': 7}}, got {added}\n{ROUTE}")
    close("obs ids in the demo buffer", np.sort(demo.transitions()["obs"]["x"][:, 0]), [2, 3, 4], ROUTE)
    close("obs ids in the RL buffer", np.sort(rl.transitions()["obs"]["x"][:, 0]), np.arange(T), ROUTE)


# ========================================== impedance ============================================

IMP = ("HIL-SERL appendix (Robot Controller): F = kp e + kd de + F_ff with |e| <= delta, bounded by kp delta + 2 kd delta f;\n"
       "  minihil's form (assignments/impedance.md): F = -kp * clip(e, -delta, delta) - kd * clip(de, -2 delta f, 2 delta f) + F_ff,\n"
       "  the de clip being minihil's, so |F_i| <= kp_i delta_i + 2 kd_i delta_i f + |F_ff_i|")
GAINS = dict(kp=np.r_[np.full(3, 1000.0), np.full(3, 50.0)], kd=np.r_[np.full(3, 60.0), np.full(3, 2.0)],
             delta=np.r_[np.full(3, 0.01), np.full(3, 0.05)], f_ctrl=1000.0)


def _F(e, de, ff=None):
    from minihil import controller
    g = GAINS
    return controller.impedance_wrench(np.asarray(e, float), np.asarray(de, float), g["kp"], g["kd"], g["delta"], g["f_ctrl"], ff)


def imp_spring():
    """a small error: the spring pulls back, F = -kp e"""
    e = np.array([0.002, -0.001, 0.003, 0.01, -0.02, 0.0])
    close("e of a few mm and mrad, de = 0", _F(e, np.zeros(6)), -GAINS["kp"] * e, IMP + "\n  (e = measured - reference: the sign is negative)")


def imp_reference_limit():
    """reference limiting: a reference 1 mm - 20 cm away pushes with at most kp * delta"""
    for jump in (0.001, 0.005, 0.01, 0.05, 0.2):
        e = np.array([0.0, 0.0, jump, 0.0, 0.0, 0.0])
        close(f"reference {100 * jump:g} cm below the tool, at rest: F_z", _F(e, np.zeros(6))[2], -1000.0 * min(jump, 0.01), IMP)


def imp_damping_and_ff():
    """damping -kd de (clipped at 2 delta f) and the feedforward wrench"""
    de = np.array([0.1, 0.0, -0.2, 0.5, 0.0, 0.0])
    close("de of 0.1-0.5 m/s, e = 0", _F(np.zeros(6), de), -GAINS["kd"] * de, IMP)
    close("an impact at 50 m/s (beyond 2 delta f = 20 m/s)", _F(np.zeros(6), [50.0, 0, 0, 0, 0, 0])[0], -60.0 * 20.0, IMP)
    ff = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    close("F_ff added, e = de = 0", _F(np.zeros(6), np.zeros(6), ff), ff, IMP)


def imp_bound():
    """the force bound holds for 10,000 random errors up to 1 m and velocities up to 100 m/s"""
    rng = np.random.default_rng(0)
    g = GAINS
    bound = g["kp"] * g["delta"] + 2 * g["kd"] * g["delta"] * g["f_ctrl"]
    for i in range(10000):
        e, de = rng.uniform(-1, 1, 6) * rng.choice([1e-3, 1.0]), rng.uniform(-100, 100, 6)
        F = _F(e, de)
        if np.any(np.abs(F) > bound * (1 + 1e-9)):
            k = int(np.argmax(np.abs(F) / bound))
            raise Fail(f"case {i}: e = {np.round(e, 4)}, de = {np.round(de, 2)}: |F_{k}| = {abs(F[k]):.1f} exceeds "
                       f"the bound {bound[k]:.1f}\n{IMP}")


# ========================================= se3-adjoint ===========================================

ADJ = ("HIL-SERL appendix: V_s = [Ad_T] V_b; for (v, w)-ordered twists [Ad_T] = [[R, [p] R], [0, R]] "
       "(the paper's [[R, 0], [[p] R, R]] is the (w, v) order)")


def _poses(n, seed):
    from minihil import se3
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.standard_normal(4)
        out.append(se3.pose_to_matrix(rng.uniform(-0.5, 0.5, 3), q / np.linalg.norm(q)))
    return out, rng


def adj_definition():
    """[Ad_T V] = T [V] T^-1 for 10 random poses and twists (the definition)"""
    from minihil import se3
    poses, rng = _poses(10, 0)
    for i, T in enumerate(poses):
        V = rng.standard_normal(6)
        close(f"pose {i}: the twist matrix of Ad_T V", se3.twist_matrix(se3.adjoint(T) @ V),
              T @ se3.twist_matrix(V) @ np.linalg.inv(T), ADJ, atol=1e-9)


def adj_same_motion():
    """the same motion: T exp([V_b] dt) == exp([Ad_T V_b] dt) T"""
    from minihil import se3
    poses, rng = _poses(10, 1)
    for i, T in enumerate(poses):
        V = rng.standard_normal(6)
        close(f"pose {i}, dt 0.1: pose after the base-frame twist", se3.twist_exp(se3.adjoint(T) @ V, 0.1) @ T,
              se3.integrate_body_twist(T, V, 0.1), ADJ, atol=1e-9)


def adj_pure_rotation():
    """turning the tool about its own axis leaves the tool tip where it is"""
    from minihil import se3
    poses, _ = _poses(5, 2)
    for i, T in enumerate(poses):
        V_b = np.array([0, 0, 0, 0, 0, 0.5])
        moved = (se3.twist_exp(se3.adjoint(T) @ V_b, 0.1) @ T)[:3, 3] - T[:3, 3]
        close(f"pose {i}: the tip's displacement (m) after 0.1 s of 0.5 rad/s about the tool axis", moved, np.zeros(3), ADJ, atol=1e-9)


def adj_composition():
    """Ad(T1 T2) = Ad(T1) Ad(T2) and Ad(T^-1) = Ad(T)^-1"""
    from minihil import se3
    (T1, T2), _ = _poses(2, 3)
    close("Ad(T1 T2)", se3.adjoint(T1 @ T2), se3.adjoint(T1) @ se3.adjoint(T2), ADJ, atol=1e-9)
    close("Ad(T^-1)", se3.adjoint(np.linalg.inv(T1)), np.linalg.inv(se3.adjoint(T1)), ADJ, atol=1e-9)


# ========================================== double-dqn ===========================================

EQ3 = "HIL-SERL Eq. (3): y = r + gamma * mask * Q_target(s', argmax_a' Q_online(s', a'))  (double DQN)"


def dqn_by_hand():
    """double DQN where the two networks disagree on the argmax (tutorial 05's batch)"""
    from minihil import dqn
    reward, mask = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 1.0])
    online = np.array([[0.2, 0.5, 0.1], [0.9, 0.1, 0.0], [0.0, 0.1, 0.3]])
    target = np.array([[0.6, 0.3, 0.2], [0.1, 0.8, 0.0], [0.0, 0.1, 0.4]])
    expected = [reward[i] + 0.98 * mask[i] * target[i, int(np.argmax(online[i]))] for i in range(3)]
    y = dqn.dqn_target(reward, mask, online, target, 0.98, double=True)
    close("double=True: pick with the online net, value with the target net", y, expected, EQ3)
    expect(np.asarray(y).dtype == np.float32, f"dqn_target returns {np.asarray(y).dtype}, expected float32")
    close("double=False (plain DQN): max over the target net", dqn.dqn_target(reward, mask, online, target, 0.98, double=False),
          [reward[i] + 0.98 * mask[i] * target[i].max() for i in range(3)], "plain DQN: y = r + gamma * mask * max_a' Q_target(s', a')")


def dqn_bias():
    """on pure noise (every action worth 0) double DQN is unbiased, plain DQN is not"""
    from minihil import dqn
    rng = np.random.default_rng(0)
    n = 100_000
    online, target = 0.1 * rng.standard_normal((n, 3)), 0.1 * rng.standard_normal((n, 3))
    zeros, ones = np.zeros(n), np.ones(n)
    plain = float(np.mean(dqn.dqn_target(zeros, ones, online, target, 1.0, double=False)))
    double = float(np.mean(dqn.dqn_target(zeros, ones, online, target, 1.0, double=True)))
    expect(abs(double) < 0.003, f"mean double-DQN target on noise: expected about 0, got {double:+.4f}\n{EQ3}")
    expect(0.075 < plain < 0.095, f"mean plain-DQN target on noise of std 0.1 over 3 actions: expected about +0.085 "
                                  f"(the max of 3 noisy estimates), got {plain:+.4f}")


# ======================================= reward-threshold ========================================

THRESH = ("HIL-SERL Sec. 3.5: the classifier's reward is 1 where p(success) >= threshold (and ends the episode); "
          "a false positive rewards, and ends, an episode that did not succeed")
THRESHOLDS = (0.3, 0.5, 0.75, 0.9, 0.99)
EPISODE_SEEDS = range(1000, 1010)
SHEET_KEYS = [f"fp_episodes_{t}" for t in THRESHOLDS] + ["missed_successes_0.99", "successes", "chosen_threshold"]


def threshold_code():
    """RewardClassifier.reward: 1.0 where p >= threshold (batched and single), else 0.0"""
    from minihil import reward
    clf = reward.RewardClassifier.__new__(reward.RewardClassifier)  # the rule alone: no backbone needed
    clf.threshold = 0.75
    p = np.array([0.1, 0.7499, 0.75, 0.9, 1.0], np.float32)
    clf.predict_proba = lambda obs: p
    got = clf.reward({})
    close("probabilities (0.1, 0.7499, 0.75, 0.9, 1.0), threshold 0.75", got, [0, 0, 1, 1, 1], THRESH + " (>= : 0.75 is a success)")
    expect(np.asarray(got).dtype == np.float32, f"a batch's rewards should be float32, got {np.asarray(got).dtype}")
    clf.predict_proba = lambda obs: 0.8
    one = clf.reward({})
    expect(isinstance(one, float) and one == 1.0, f"one observation (p = 0.8): expected the float 1.0, got {one!r}")


def threshold_episodes():
    """The experiment: the shipped insert classifier along 10 episodes of the default scripted expert
    (env seeds 1000-1009, expert rng default_rng(0), 64x64 images of its views).
    -> [(p (T,) the classifier's success probability after each step, truth (T,) the simulator's success)]."""
    from minihil import env as envs
    from minihil import human, reward
    clf = reward.load_classifier("insert")
    env = envs.make("insert", obs="pixels", image_size=clf.backbone.image_size, cameras=list(clf.views))
    expert = human.make_expert("insert", rng=np.random.default_rng(0))
    episodes = []
    try:
        for seed in EPISODE_SEEDS:
            obs, _ = env.reset(seed=seed)
            expert.reset()
            frames, truth = {v: [] for v in clf.views}, []
            for _ in range(env.max_steps):
                obs, _, terminated, truncated, info = env.step(expert.act(env, obs))
                for v in clf.views:
                    frames[v].append(obs[v])
                truth.append(bool(info["success"]))
                if terminated or truncated:
                    break
            episodes.append((clf.predict_proba({v: np.stack(f) for v, f in frames.items()}), np.array(truth)))
    finally:
        env.close()
    return episodes


def threshold_counts(episodes, t):
    """At threshold t: (episodes the classifier would have ended on a false success -- p >= t before
    the simulator's first success, or anywhere in a failed episode --, real successes it never rewards)."""
    fp = missed = 0
    for p, truth in episodes:
        first = int(np.argmax(truth)) if truth.any() else len(truth)
        fp += bool(np.any(p[:first] >= t))
        missed += bool(truth.any() and not np.any(p[truth] >= t))
    return fp, missed


def threshold_experiment():
    """the sheet's numbers, measured: {fp_episodes_T for each threshold, missed_successes_0.99, successes}"""
    episodes = _episodes()
    out = {"successes": sum(bool(t.any()) for _, t in episodes)}
    for t in THRESHOLDS:
        out[f"fp_episodes_{t}"] = threshold_counts(episodes, t)[0]
    out["missed_successes_0.99"] = threshold_counts(episodes, 0.99)[1]
    return out


_experiment = {}


def _episodes():
    if "episodes" not in _experiment:
        _experiment["episodes"] = threshold_episodes()
    return _experiment["episodes"]


def read_sheet(root, name="reward-threshold"):
    """{key: float} and the explanation text of an answer sheet; Fail when a number is missing."""
    path = os.path.join(root, "assignments", "answers", f"{name}.md")
    if not os.path.exists(path):
        raise Fail(f"{path} is missing: copy the answer sheet's template from the handout assignments/{name}.md")
    with open(path, encoding="utf-8") as f:
        text = f.read()
    answers, explanation = text.split("## Explanation", 1) if "## Explanation" in text else (text, "")
    where = os.path.relpath(path, root)
    pairs = re.findall(r"^\s*([\w.]+)\s*=\s*(\S+)\s*$", answers, flags=re.M)  # numbers above the explanation only
    twice = sorted({k for k, _ in pairs if k in SHEET_KEYS and sum(k == j for j, _ in pairs) > 1})
    if twice:
        raise Fail(f"{where}: {', '.join(twice)} answered more than once; keep one line each")
    values = dict(pairs)
    missing = [k for k in SHEET_KEYS if k not in values or values[k] == "?"]
    if missing:
        raise Fail(f"{where}: fill in {', '.join(missing)} (lines `name = number`, above '## Explanation')")
    try:
        numbers = {k: float(values[k]) for k in SHEET_KEYS}
    except ValueError as err:
        raise Fail(f"{where}: every answer must be a number ({err})") from None
    odd = [f"{k} = {values[k]}" for k in SHEET_KEYS if not math.isfinite(numbers[k])]
    if odd:
        raise Fail(f"{where}: every answer must be a finite number, not {', '.join(odd)}")
    explanation = re.sub(r"<!--.*?-->", "", explanation, flags=re.S)
    return numbers, explanation


def sheet_numbers(root):
    def check():
        """your answer sheet's counts match the experiment (rerun here, a few seconds)"""
        numbers, _ = read_sheet(root)
        measured = threshold_experiment()
        wrong = [f"{k}: yours {numbers[k]:g}, measured {measured[k]}" for k in measured if abs(numbers[k] - measured[k]) > 0.5]
        if wrong:
            raise Fail("counts that differ from the experiment (" + threshold_episodes.__doc__.split("\n")[0] + "):\n  "
                       + "\n  ".join(wrong) + f"\n{THRESH}")
    return check


def sheet_threshold(root):
    def check():
        """your chosen threshold ends no episode on a false success and misses no success"""
        numbers, _ = read_sheet(root)
        t = numbers["chosen_threshold"]
        expect(0.5 <= t < 1.0, f"chosen_threshold = {t:g}: pick one in [0.5, 1)")
        fp, missed = threshold_counts(_episodes(), t)
        expect(fp == 0, f"chosen_threshold = {t:g}: the classifier ends {fp} of the 10 episodes on a false success\n{THRESH}")
        expect(missed == 0, f"chosen_threshold = {t:g}: the classifier never rewards {missed} real success(es); "
                            f"such an episode runs on to the time limit without its reward")
    return check


def sheet_explanation(root):
    def check():
        """your written explanation: at least 80 words, on false positives and what they do to RL"""
        _, text = read_sheet(root)
        words = re.findall(r"[A-Za-z']+", text)
        expect(len(words) >= 80, f"the explanation under '## Explanation' has {len(words)} words; write at least 80")
        low = text.lower()
        for needed, why in (("false positive", "name the failure the threshold guards against"),
                            ("policy", "say what the policy learns from a false positive"),
                            ("threshold", "say how the threshold trades the two errors")):
            expect(needed in low, f"the explanation does not mention '{needed}': {why}")
    return check


# ========================================== bug hunts ============================================

ENS = "RLPD: the critics are an ensemble of independent networks; no weight (the output layer included) is shared"


def ens_step_moves_only_its_member():
    """a step on critic 0's loss alone leaves the other critics' Q-values unchanged"""
    from minihil import nn
    rng = np.random.default_rng(0)
    ens = nn.EnsembleMLP(4, [3, 16, 16, 1], rng)
    x = rng.standard_normal((8, 3)).astype(np.float32)
    with nn.no_grad():
        before = ens(x).data.copy()
    opt = nn.Adam(ens.parameters(), lr=1e-2)
    opt.zero_grad()
    ens(x)[0].sum().backward()
    opt.step()
    with nn.no_grad():
        after = ens(x).data
    moved = np.abs(after - before).max(axis=(1, 2))
    expect(moved[0] > 0, "critic 0 did not move after a step on its own loss")
    expect(np.all(moved[1:] == 0), f"after one Adam step on critic 0's loss, critics 1-3 moved by {moved[1:]} "
                                   f"(expected exactly 0)\n{ENS}")


def ens_rlpd_gradient():
    """in RLPDAgent, critic 1's loss gives gradient to critic 1's weights only"""
    from minihil import nn, rlpd
    agent = rlpd.RLPDAgent(5, 2, rlpd.RLPDConfig(num_qs=3, hidden_dims=(16, 16)), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    q = agent._q(agent.critic, nn.Tensor(rng.standard_normal((4, 5))), nn.Tensor(rng.standard_normal((4, 2))))
    for p in agent.critic.parameters():
        p.grad = None
    q[1].sum().backward()
    for name, p in agent.critic.named_parameters().items():
        g = np.zeros(p.shape) if p.grad is None else p.grad
        if p.shape[0] != 3:
            raise Fail(f"critic parameter {name} has shape {p.shape} and got gradient {np.abs(g).sum():.3g} from critic 1's "
                       f"loss: with no member axis it is used by all 3 critics\n{ENS}")
        expect(np.all(np.delete(g, 1, axis=0) == 0), f"{name}: critic 1's loss reached other critics' slices\n{ENS}")


# ========================================== the list =============================================

def _all():
    A = Assignment
    sheet = ("# Answer sheet: reward-threshold\n\nReplace every ? by your number (see assignments/reward-threshold.md).\n\n"
             + "\n".join(f"{k} = ?" for k in SHEET_KEYS)
             + "\n\n## Explanation\n\n<!-- At least 80 words: what a false positive does to the policy, what a high threshold "
               "costs, and why you chose your threshold. -->\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    items = [
        A("matmul-backward", "the backward of matmul (and so of every linear layer)", "the chain rule for C = A @ B", "code",
          "add dL/dA = g @ B^T and dL/dB = A^T @ g into a and b (summed over broadcast axes)",
          [matmul_plain, matmul_stacked, matmul_shared_weight, matmul_shared_input, matmul_accumulates, matmul_only_needed,
           matmul_gradcheck_linear],
          ["tests/test_autodiff.py::test_matmul_gradcheck_plain_stacked_and_broadcast", "tests/test_autodiff.py::test_linear_gradcheck",
           "tests/test_nn_modules.py::test_ensemble_linear_gradcheck_shared_and_stacked_input"], law=MATMUL_LAW),
        A("layernorm-backward", "the backward of LayerNorm (the NumPy reference of the C kernel)", "LayerNorm (Ba et al.), RLPD's critic change",
          "code", "write dgamma, dbeta and the rows' dx of the LayerNorm backward",
          [ln_shared, ln_members, ln_activations, ln_matches_c],
          ["tests/test_autodiff.py::test_layer_norm_gradcheck",
           "tests/test_autodiff.py::test_fused_layer_norm_activation_gradcheck_and_matches_separate_ops",
           "tests/test_nn_modules.py::test_layer_norm_module_gradcheck_shared_and_per_member"], needs=("matmul-backward",), law=LN_LAW),
        A("rlpd-target", "Eq. (1)'s target with RLPD's random-subset minimum", "HIL-SERL Eq. (1)", "code",
          "draw the target critics' subset and compute y = r + gamma * mask * min over it",
          [subset_properties, subset_uniform, subset_seeded, target_loop, target_masks, target_entropy_backup],
          ["tests/test_rlpd.py::test_target_matches_brute_force_loop", "tests/test_rlpd.py::test_mask_zero_on_termination_and_one_on_time_limit",
           "tests/test_rlpd.py::test_subset_draw_distinct_uniform_and_deterministic",
           "tests/test_rlpd.py::test_agent_target_uses_the_drawn_subset_and_the_current_policy"],
          needs=("matmul-backward", "tanh-gaussian"), law=EQ1),
        A("rlpd-actor", "Eq. (2)'s actor loss and the temperature loss", "HIL-SERL Eq. (2), SAC's temperature", "code",
          "write the actor loss mean(alpha * logp - mean_E Q) and the temperature loss alpha * (H - target)",
          [actor_value_and_grad, temperature_value, temperature_direction],
          ["tests/test_rlpd.py::test_losses_match_their_formulas", "tests/test_rlpd.py::test_actor_moves_toward_higher_q_on_a_one_dimensional_bandit"],
          needs=("matmul-backward", "tanh-gaussian", "rlpd-target"), law=EQ2 + "\n" + TEMP),
        A("tanh-gaussian", "the tanh-squashed Gaussian policy and its log-probability", "HIL-SERL Eq. (2)'s policy (change of variables)",
          "code", "sample a = tanh(mean + std * eps) and its log pi with the stable tanh correction",
          [tanh_action_and_logp, tanh_tails, tanh_gradcheck],
          ["tests/test_rlpd.py::test_tanh_gaussian_logp_matches_change_of_variables_and_stays_finite",
           "tests/test_rlpd.py::test_tanh_gaussian_gradient_check"], law=TANH),
        A("symmetric-sampling", "symmetric sampling: half of every batch from the demos", "HIL-SERL Sec. 3.1 / RLPD", "code",
          "draw B/2 rows from each buffer and concatenate every field, demo rows first",
          [sym_halves, sym_rows_aligned, sym_seeded_and_uniform, sym_extras],
          ["tests/test_buffers.py::test_symmetric_sampling_takes_exactly_half_from_each"], law=SYM),
        A("intervention-routing", "routing interventions to the demo and RL buffers", "HIL-SERL Sec. 3.4", "code",
          "return the names of the buffers a transition goes to",
          [route_rule, route_episode],
          ["tests/test_hil.py::test_route_transition_follows_the_paper",
           "tests/test_hil.py::test_route_batch_sends_interventions_to_both_buffers_and_policy_steps_to_rl_only",
           "tests/test_hil.py::test_learner_ingest_fills_the_demo_buffer_with_exactly_the_interventions"], law=ROUTE),
        A("impedance", "the impedance law with reference limiting, and its force bound", "HIL-SERL appendix, Robot Controller", "code",
          "return F = -kp * clip(e) - kd * clip(de) + F_ff (the NumPy reference of controller.c)",
          [imp_spring, imp_reference_limit, imp_damping_and_ff, imp_bound],
          ["tests/test_controller.py::test_impedance_and_torque_laws_c_match_numpy",
           "tests/test_controller.py::test_force_bound_holds_by_construction_for_any_error",
           "tests/test_controller.py::test_c_loop_matches_numpy_loop_on_test_arm"], law=IMP),
        A("se3-adjoint", "the adjoint of a pose, for (v, w) twists", "HIL-SERL appendix, proprioception and actions", "code",
          "build the 6x6 adjoint [[R, [p] R], [0, R]] of T for (v, w) twists",
          [adj_definition, adj_same_motion, adj_pure_rotation, adj_composition],
          ["tests/test_se3.py::test_adjoint_maps_body_twist_to_base_twist_by_finite_differences",
           "tests/test_se3.py::test_the_check_catches_the_wrong_block_order"], law=ADJ),
        A("double-dqn", "Eq. (3)'s double-DQN target of the grasp critic", "HIL-SERL Eq. (3)", "code",
          "compute y = r + gamma * mask * Q_target(s', argmax Q_online(s', .)) (and plain DQN's max)",
          [dqn_by_hand, dqn_bias],
          ["tests/test_dqn.py::test_double_dqn_target_against_brute_force_where_argmax_differ",
           "tests/test_dqn.py::test_grasp_agent_learns_a_one_step_bandit"],
          needs=("matmul-backward", "tanh-gaussian", "rlpd-target", "rlpd-actor"), law=EQ3),
        A("reward-threshold", "the reward classifier's threshold against false positives (an experiment)", "HIL-SERL Sec. 3.5",
          "experiment", "return 1.0 where predict_proba(obs) >= self.threshold, else 0.0",
          [threshold_code, sheet_numbers(root), sheet_threshold(root), sheet_explanation(root)],
          ["tests/test_classifier.py::test_probabilities_reward_threshold_and_single_observations"],
          answer_sheet=sheet, law=THRESH),
        A("bughunt-ensemble", "bug hunt: a critic ensemble that is not what it seems", "RLPD's ensemble (HIL-SERL Sec. 3.1)", "bughunt",
          "", [ens_step_moves_only_its_member, ens_rlpd_gradient],
          ["tests/test_rlpd.py::test_ensemble_members_are_independent",
           "tests/test_nn_modules.py::test_ensemble_mlp_gradcheck_and_members_are_independent"],
          needs=("matmul-backward",), law=ENS),
        A("bughunt-adjoint", "bug hunt: end-effector twists that go astray", "HIL-SERL appendix, the adjoint", "bughunt",
          "", [adj_definition, adj_same_motion, adj_pure_rotation],
          ["tests/test_se3.py::test_adjoint_maps_body_twist_to_base_twist_by_finite_differences"], law=ADJ),
    ]
    return {a.name: a for a in items}


ASSIGNMENTS = _all()


def main(argv=None):
    """``python -m minihil.graders NAME ROOT RESULT``: grade one assignment of the code at ROOT and
    write its outcomes to RESULT (JSON). ``assignments.check`` runs this in a fresh process per
    assignment, so student code that exits, hangs or changes module state cannot end, stall or
    fake the grading of the others; the result file appears only when every check has run."""
    import argparse
    import json
    parser = argparse.ArgumentParser(prog="python -m minihil.graders",
                                     description="grade one assignment in this process (assignments.check runs it)")
    parser.add_argument("name", choices=sorted(ASSIGNMENTS), metavar="NAME", help="the assignment")
    parser.add_argument("root", help="the folder whose minihil is graded (it must be the one imported)")
    parser.add_argument("result", help="where to write the outcomes (JSON), once every check has run")
    args = parser.parse_args(argv)
    name, root, result = args.name, args.root, args.result
    outcomes = run_checks(ASSIGNMENTS[name], root)
    with open(result + ".part", "w", encoding="utf-8") as f:
        json.dump([[bool(ok), str(label), str(message)] for ok, label, message in outcomes], f)
    os.replace(result + ".part", result)


if __name__ == "__main__":
    main()
