"""Fuzz suite: tables of malformed inputs for every public boundary, each of which must be refused
with the documented error type (TypeError for a wrong type, ValueError for a wrong value or a bad
file, RuntimeError for a closed env or a concurrent Controller.run), or, where the doc says the
value is made safe (a 1e200 quaternion), must leave finite torques.

Seeded and bounded: the tables are built from fixed lists plus draws from
``np.random.default_rng(SEED)``, so every run tries the same inputs. The cases that could crash
the interpreter (names and objects that reach MuJoCo's or minihil's C code: env.make's cameras,
the Controller) run in two child processes, and the test checks that each child exits normally
(a negative return code is a signal: -11 is a segmentation fault). The number of inputs tried is
printed at the end of the pytest run (tests/conftest.py); this file's tables alone hold more than
500. The loaders' tables (damaged, truncated, poisoned files) are in tests/test_fuzz_files.py.
"""
import json
import os
import subprocess
import sys
import threading

import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import numpy as np
import pytest

from minihil import nn
from minihil.controller import Controller, ControllerParams

SEED = 0
MIN_CASES = 500
HERE = os.path.dirname(os.path.abspath(__file__))

BAD_INTS = [None, 1.5, "3", b"3", True, np.float64(2.0), [3], np.nan, 1j, object()]


def _case(label, fn, exc, match=None):
    """One malformed input: fn() must raise exc (a type or tuple) whose message matches match;
    exc=None: fn() must not raise and must return True (a value the doc says is made safe)."""
    return (label, fn, exc, match)


def _run(case):
    """None if the case behaved as documented, else a one-line description of what happened."""
    import re
    label, fn, exc, match = case
    try:
        out = fn()
    except Exception as e:  # noqa: BLE001 -- the point is to see which error it was
        if exc is None:
            return f"{label}: raised {type(e).__name__}: {e}, expected it to be made safe"
        if not isinstance(e, exc):
            return f"{label}: raised {type(e).__name__}: {e}, expected {exc}"
        if match is not None and not re.search(match, str(e)):
            return f"{label}: message {str(e)!r} does not match {match!r}"
        return None
    if exc is None:
        return None if out is True else f"{label}: returned {out!r}, expected True"
    return f"{label}: accepted (returned {type(out).__name__}), expected {exc}"


def _check(cases, record_property):
    failures = [f for f in map(_run, cases) if f is not None]
    record_property("fuzz_cases", len(cases))
    assert not failures, f"{len(failures)} of {len(cases)} cases:\n" + "\n".join(failures)


# ============================== env.make (in a child process) ==================================

def env_make_cases():
    T, V = TypeError, ValueError
    cases = []
    for task in [None, 1, 1.5, b"flip", ["flip"], ("insert",), {"flip": 1}, np.array("flip")]:
        cases.append(_case(f"make(task={task!r})", lambda task=task: E.make(task), T, "task"))
    for task in ["", "FLIP", "stack", "flip ", "pick_insert_typo"]:
        cases.append(_case(f"make(task={task!r})", lambda task=task: E.make(task), V, "known tasks"))
    for obs in [None, 1, "rgb", ["state"], "", "STATE", b"pixels"]:
        cases.append(_case(f"make(obs={obs!r})", lambda obs=obs: E.make("flip", obs=obs), V, "obs"))
    for size in BAD_INTS:
        cases.append(_case(f"make(image_size={size!r})",
                           lambda size=size: E.make("flip", obs="pixels", image_size=size), T, "image_size"))
    for size in [0, 7, -1, 481, 10**9, -10**20]:
        cases.append(_case(f"make(image_size={size!r})",
                           lambda size=size: E.make("flip", obs="pixels", image_size=size), V, "image_size"))
    for steps in BAD_INTS:
        cases.append(_case(f"make(max_steps={steps!r})", lambda s=steps: E.make("insert", max_steps=s), T, "max_steps"))
    for steps in [0, -1, 10**10]:
        cases.append(_case(f"make(max_steps={steps!r})", lambda s=steps: E.make("insert", max_steps=s), V, "max_steps"))
    for seed in [s for s in BAD_INTS if s is not None] + [np.bool_(True)]:
        cases.append(_case(f"make(seed={seed!r})", lambda s=seed: E.make("insert", seed=s), T, "seed"))
    for seed in [-1, 2**64, -(2**70)]:
        cases.append(_case(f"make(seed={seed!r})", lambda s=seed: E.make("insert", seed=s), V, "seed"))
    for cams in [[None], (None,), ["wrist", None], "wrist", b"wrist", [1], [b"wrist"], [["wrist"]],
                 {"wrist"}, 5, np.array(["wrist"]), [np.nan]]:
        for task in E.TASKS:
            cases.append(_case(f"make({task}, cameras={cams!r})",
                               lambda c=cams, t=task: E.make(t, obs="pixels", cameras=c), T, "cameras"))
    for cams in [["top"], [], ["wrist", "wrist"], ["Wrist"], [""], ["wrist", "nope"]]:
        for task in E.TASKS:
            cases.append(_case(f"make({task}, cameras={cams!r})",
                               lambda c=cams, t=task: E.make(t, obs="pixels", cameras=c), V, "cameras"))
    cases.append(_case("make(flip, cameras=['wrist2'])",  # insert's second view: flip has none
                       lambda: E.make("flip", obs="pixels", cameras=["wrist2"]), V, "cameras"))
    for backend in ["cuda", "", "C", None, 1]:
        cases.append(_case(f"make(backend={backend!r})", lambda b=backend: E.make("insert", backend=b),
                           (TypeError, ValueError), "backend"))
    return cases


# ============================ Controller (in a child process) ==================================

def _arm():
    import mujoco
    model = E.build_model("insert")
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    return model, data


def controller_cases():
    import mujoco
    T, V, R = TypeError, ValueError, RuntimeError
    model, data = _arm()
    other = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/>"
                                           "</body></worldbody></mujoco>")
    other_data = mujoco.MjData(other)
    cases = []
    for m in [None, 1, "model", data, other_data, np.zeros(3)]:
        cases.append(_case(f"Controller(model={type(m).__name__})", lambda m=m: Controller(m, data, "tcp", 7), T, "model"))
    for d in [None, 1, model, "data", np.zeros(3)]:
        cases.append(_case(f"Controller(data={type(d).__name__})", lambda d=d: Controller(model, d, "tcp", 7), T, "data"))
    cases.append(_case("Controller(data of another model)", lambda: Controller(model, other_data, "tcp", 7), V, "another model"))
    for site in [None, 1, b"tcp", ["tcp"], np.nan, object()]:
        cases.append(_case(f"Controller(site={site!r})", lambda s=site: Controller(model, data, s, 7), T, "site"))
    for site in ["", "TCP", "nosite", "tcp "]:
        cases.append(_case(f"Controller(site={site!r})", lambda s=site: Controller(model, data, s, 7), V, "site"))
    for n in BAD_INTS + [np.bool_(True)]:
        cases.append(_case(f"Controller(n_arm={n!r})", lambda n=n: Controller(model, data, "tcp", n), T, "n_arm"))
    for n in [0, -1, 8, 17, 2**40, -(2**63)]:
        cases.append(_case(f"Controller(n_arm={n!r})", lambda n=n: Controller(model, data, "tcp", n), V, "n_arm"))
    for p in ["params", 1, {"kp_pos": 1.0}, [1.0]]:
        cases.append(_case(f"Controller(params={p!r})", lambda p=p: Controller(model, data, "tcp", 7, p), T, "params"))
    for b in ["cuda", None, 1, "C"]:
        cases.append(_case(f"Controller(backend={b!r})", lambda b=b: Controller(model, data, "tcp", 7, backend=b), V, "backend"))
    # every gain and limit: non-finite, negative, absurd, wrong length, wrong type
    fields = ["kp_pos", "kd_pos", "kp_rot", "kd_rot", "delta_pos", "delta_rot", "kp_null", "kd_null",
              "q_null", "tau_max", "pinv_damping"]
    for field in fields:
        values = [(np.nan, V), (-np.inf, V), ([1.0, 2.0], V), ("1", T), (1j, T), ([np.nan] * 7, V),
                  ([[1.0]] * 7, V), (None if field != "q_null" else "x", T)]
        if field != "tau_max":      # tau_max may be inf (no limit), or as large as one likes
            values += [(np.inf, V), (1e200, V), (1e308, V)]
        if field != "q_null":       # a posture may be negative
            values.append((-1.0, V))
        if field in ("delta_pos", "delta_rot", "tau_max", "pinv_damping"):
            values.append((0.0, V))
        for value, exc in values:
            cases.append(_case(f"ControllerParams({field}={value!r})",
                               lambda f=field, v=value: Controller(model, data, "tcp", 7, ControllerParams(**{f: v})),
                               exc, field))
    for mode in ["position", "", None, 0, "Impedance"]:
        cases.append(_case(f"ControllerParams(mode={mode!r})",
                           lambda m=mode: Controller(model, data, "tcp", 7, ControllerParams(mode=m)), V, "mode"))
    ctrl = Controller(model, data, "tcp", 7)
    target = ctrl.target()
    for params in ["p", None, 3]:
        cases.append(_case(f"set_params({params!r})", lambda p=params: ctrl.set_params(p), T, "params"))
    rng = np.random.default_rng(SEED)
    bad_vectors = [(None, T), ("abc", T), (np.zeros(3, complex), T), (np.zeros(3, bool), T),
                   (np.zeros(3, object), T), ([[0.0] * 3], V), (np.zeros(2), V), (np.zeros(5), V)]
    for value, exc in bad_vectors:
        cases.append(_case(f"set_impedance_target(pos={value!r})"[:60],
                           lambda v=value: ctrl.set_impedance_target(v, [1, 0, 0, 0]), exc, "set_impedance_target"))
    for _ in range(12):   # NaN/inf/absurd at a random entry of pos or quat
        pos, quat = np.full(3, 0.3), np.array([1.0, 0, 0, 0])
        where = pos if rng.random() < 0.5 else quat
        where[rng.integers(where.size)] = rng.choice([np.nan, np.inf, -np.inf])
        cases.append(_case(f"set_impedance_target({pos}, {quat})",
                           lambda p=pos, q=quat: ctrl.set_impedance_target(p, q), V, "finite"))
    cases.append(_case("set_impedance_target(pos=1e200)", lambda: ctrl.set_impedance_target([1e200, 0, 0], [1, 0, 0, 0]), V, "pos"))
    cases.append(_case("set_impedance_target(quat=0)", lambda: ctrl.set_impedance_target([0.5, 0, 0.2], [0, 0, 0, 0]), V, "quat"))
    for value, exc in bad_vectors[:5] + [(np.zeros(5), V), (np.zeros((6, 1)), V), ([1e308] * 6, V),
                                          ([0, 0, 0, 0, 0, 1e7], V), ([-1e300] + [0] * 5, V)]:
        cases.append(_case(f"set_wrench({value!r})"[:60], lambda v=value: ctrl.set_wrench(v), exc, "set_wrench"))
    for _ in range(10):
        w = np.zeros(6)
        w[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
        cases.append(_case(f"set_wrench({w})", lambda w=w: ctrl.set_wrench(w), V, "finite"))
    for n in BAD_INTS + [np.bool_(False)]:
        cases.append(_case(f"run({n!r})", lambda n=n: ctrl.run(n), T, "n_substeps"))
    for n in [-1, 2**31, -(2**40), 10**30]:
        cases.append(_case(f"run({n!r})", lambda n=n: ctrl.run(n), V, "n_substeps"))

    def unchanged():
        pos, quat = ctrl.target()
        return bool(np.array_equal(pos, target[0]) and np.array_equal(quat, target[1]))
    cases.append(_case("after the refused setters, the target is unchanged", unchanged, None))

    # made safe, not refused: a quaternion of any scale is the same rotation
    def huge_quaternion(scale):
        c = Controller(model, data, "tcp", 7)
        pos, _ = c.target()
        c.set_impedance_target(pos, np.array([1.0, 0.02, 0.0, 0.0]) * scale)
        c.run(20)
        return bool(np.all(np.isfinite(c.last_torque())) and np.all(np.isfinite(data.qpos))
                    and abs(np.linalg.norm(c.target()[1]) - 1) < 1e-12)
    for scale in [1e200, 1e-200, 1e300, -1e250]:
        cases.append(_case(f"quaternion x {scale:g}: finite torques", lambda s=scale: huge_quaternion(s), None))

    # made safe, not refused: the largest accepted gains still give finite torques
    def stiffest():
        c = Controller(model, data, "tcp", 7, ControllerParams(kp_pos=1e6, kd_pos=1e5, kp_rot=1e5, kd_rot=1e4,
                                                               delta_pos=10.0, delta_rot=np.pi))
        pos, quat = c.target()
        c.set_impedance_target(pos + 1e5, quat)
        c.set_wrench([1e6] * 6)
        mujoco.mj_resetDataKeyframe(model, data, 0)
        try:
            c.run(5)
        except RuntimeError as e:      # a NaN state is refused by name, never handed to MuJoCo
            return "non-finite" in str(e) or "NaN" in str(e)
        return bool(np.all(np.isfinite(c.last_torque())))
    cases.append(_case("largest gains, wrench and target: torques finite", stiffest, None))

    # two threads calling run on one Controller: the second is refused, nothing crashes
    def concurrent(backend):
        m, d = _arm()
        c = Controller(m, d, "tcp", 7, backend=backend)
        errors, barrier = [], threading.Barrier(2)

        def work():
            barrier.wait()
            for _ in range(40 if backend == "c" else 2):
                try:
                    c.run(200 if backend == "c" else 20)
                except RuntimeError as e:
                    errors.append(str(e))
        threads = [threading.Thread(target=work) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        c.run(1)   # still usable afterwards
        return all("already running" in e for e in errors)
    for backend in ("c", "numpy"):
        cases.append(_case(f"two threads run one Controller ({backend})", lambda b=backend: concurrent(b), None))

    def while_running():   # deterministic: another thread holds the run lock, as during a run
        held = Controller(model, data, "tcp", 7)
        held._lock.acquire()
        try:
            held.run(1)
        finally:
            held._lock.release()
    cases.append(_case("run while another run holds the Controller", while_running, RuntimeError, "already running"))
    return cases


def _child_main(which):
    """Run one table in this process and print {"n", "failures"} as JSON (the parent's check)."""
    cases = {"env_make": env_make_cases, "controller": controller_cases}[which]()
    failures = [f for f in map(_run, cases) if f is not None]
    print(json.dumps({"n": len(cases), "failures": failures}))


def _in_child(which, record_property):
    code = f"import sys; sys.path.insert(0, {HERE!r}); import test_fuzz; test_fuzz._child_main({which!r})"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode >= 0, (f"the {which} fuzz child was killed by signal {-proc.returncode} "
                                  f"(-11: a segmentation fault):\n{proc.stderr[-2000:]}")
    assert proc.returncode == 0, f"the {which} fuzz child failed:\n{proc.stderr[-3000:]}"
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    record_property("fuzz_cases", result["n"])
    assert not result["failures"], f"{len(result['failures'])} of {result['n']} cases:\n" + "\n".join(result["failures"])


def test_env_make_in_a_child_process(record_property):
    _in_child("env_make", record_property)


def test_controller_in_a_child_process(record_property):
    _in_child("controller", record_property)


# ================================ env.reset / step / render ====================================

@pytest.fixture(scope="module", params=E.TASKS)
def env(request):
    e = E.make(request.param)
    e.reset(seed=0)
    yield e
    e.close()


def step_cases(env):
    T, V = TypeError, ValueError
    A = env.action_space.shape[0]
    rng = np.random.default_rng(SEED)
    cases = []
    for a in [np.zeros(A, complex), np.full(A, 1j), ["0"] * A, "0" * A, [True] * A, np.ones(A, bool),
              np.zeros(A, object), None, {"a": 1}, object(), [None] * A, np.zeros(A, "datetime64[s]"),
              [b"0"] * A, np.array(["nan"] * A), [1, "2"] + [0] * (A - 2)]:
        cases.append(_case(f"step({type(a).__name__} {np.asarray(a, dtype=object).ravel()[:2]!r})",
                           lambda a=a: env.step(a), T, "real numbers"))
    for shape in [(), (1,), (A - 1,), (A + 1,), (A, 1), (1, A), (2, A), (0,), (A, A), (A * 2,)]:
        cases.append(_case(f"step(zeros{shape})", lambda s=shape: env.step(np.zeros(s)), V, "shape"))
    cases.append(_case("step(ragged list)", lambda: env.step([[0.0], [0.0, 1.0]]), (ValueError, TypeError)))
    for _ in range(40):   # NaN / inf at random entries, in random dtypes
        a = rng.uniform(-1, 1, A).astype(rng.choice([np.float64, np.float32, np.float16]))
        k = rng.integers(1, A + 1)
        a[rng.choice(A, k, replace=False)] = rng.choice([np.nan, np.inf, -np.inf], k)
        cases.append(_case(f"step({a})", lambda a=a: env.step(a), V, "finite"))
    for seed in [-1, 2**64]:
        cases.append(_case(f"reset(seed={seed!r})", lambda s=seed: env.reset(seed=s), V, "seed"))
    for seed in [s for s in BAD_INTS if s is not None]:
        cases.append(_case(f"reset(seed={seed!r})", lambda s=seed: env.reset(seed=s), T, "seed"))
    for w in [0, -1, 641, 10**6]:
        cases.append(_case(f"render(width={w})", lambda w=w: env.render(width=w), V, "width"))
    for h in [0, 481, -5]:
        cases.append(_case(f"render(height={h})", lambda h=h: env.render(height=h), V, "height"))
    for w in [None, 32.0, "320", True]:
        cases.append(_case(f"render(width={w!r})", lambda w=w: env.render(width=w), T, "width"))
    for cam in [None, 1, "top", b"side", ["side"], ""]:
        cases.append(_case(f"render(camera={cam!r})", lambda c=cam: env.render(camera=c), V, "camera"))
    return cases


def test_env_step_reset_render_refuse_malformed_input(env, record_property):
    obs_before = env.reset(seed=1)[0]
    _check(step_cases(env), record_property)
    # nothing changed the episode: the same seed still gives the same first step
    env.reset(seed=1)
    a = np.full(env.action_space.shape, 0.2)
    first = env.step(a)[0]
    np.testing.assert_array_equal(env.reset(seed=1)[0]["tcp_pose"], obs_before["tcp_pose"])
    np.testing.assert_array_equal(env.step(a)[0]["tcp_pose"], first["tcp_pose"])


@pytest.mark.parametrize("task", E.TASKS)
def test_a_closed_env_refuses_every_use(task, record_property):
    e = E.make(task, obs="pixels", image_size=16, cameras=["wrist"])
    e.reset(seed=0)
    e.close()
    e.close()   # closing twice is allowed
    A = e.action_space.shape
    cases = [_case("step after close", lambda: e.step(np.zeros(A)), RuntimeError, "closed"),
             _case("reset after close", lambda: e.reset(seed=0), RuntimeError, "closed"),
             _case("reset() after close", lambda: e.reset(), RuntimeError, "closed"),
             _case("render after close", lambda: e.render(), RuntimeError, "closed"),
             _case("expert_state after close", lambda: e.expert_state(), RuntimeError, "closed")]
    _check(cases, record_property)


# ======================================= nn layers, Adam =======================================

def _rng():
    return np.random.default_rng(SEED)


def layer_cases():
    T, V = TypeError, ValueError
    bad_dims = [(0, V), (-1, V), (2**21, V), (1.5, T), ("3", T), (None, T), (True, T), (np.nan, T), (3j, T)]
    cases = []
    for value, exc in bad_dims:
        cases += [
            _case(f"Linear(in_f={value!r})", lambda v=value: nn.Linear(v, 3, _rng()), exc, "in_f"),
            _case(f"Linear(out_f={value!r})", lambda v=value: nn.Linear(3, v, _rng()), exc, "out_f"),
            _case(f"EnsembleLinear(E={value!r})", lambda v=value: nn.EnsembleLinear(v, 3, 3, _rng()), exc, "E"),
            _case(f"LayerNorm(dim={value!r})", lambda v=value: nn.LayerNorm(v), exc, "dim"),
            *([] if value is None else  # (None: no ensemble, the default)
              [_case(f"LayerNorm(ensemble={value!r})", lambda v=value: nn.LayerNorm(4, ensemble=v), exc, "ensemble")]),
            _case(f"Conv2d(k={value!r})", lambda v=value: nn.Conv2d(3, 4, v, rng=_rng()), exc, "k"),
            _case(f"Conv2d(stride={value!r})", lambda v=value: nn.Conv2d(3, 4, 3, stride=v, rng=_rng()), exc, "stride"),
            _case(f"GroupNorm(channels={value!r})", lambda v=value: nn.GroupNorm(1, v), exc, "channels"),
            _case(f"MLP([3, {value!r}, 1])", lambda v=value: nn.MLP([3, v, 1], _rng()), exc, "sizes"),
            _case(f"EnsembleMLP(E={value!r})", lambda v=value: nn.EnsembleMLP(v, [3, 4, 1], _rng()), exc, "E"),
        ]
    cases.append(_case("Linear(2**15, 2**15): too many weights", lambda: nn.Linear(2**15, 2**15, _rng()), V, "weights"))
    for sizes in [[], [3], "ab", None, 3, b"xy"]:
        cases.append(_case(f"MLP({sizes!r})", lambda s=sizes: nn.MLP(s, _rng()), V, "sizes"))
    for act in ["gelu", 1, ["tanh"], "TANH"]:
        cases.append(_case(f"MLP(activation={act!r})", lambda a=act: nn.MLP([2, 3, 1], _rng(), activation=a), V, "activation"))
    for eps in [0, -1e-5, np.nan, np.inf, "1e-5", None, 2.0]:
        cases.append(_case(f"LayerNorm(eps={eps!r})", lambda e=eps: nn.LayerNorm(4, eps=e), V, "eps"))
    for pad in [-1, 1.5, None, "1"]:
        cases.append(_case(f"Conv2d(padding={pad!r})", lambda p=pad: nn.Conv2d(3, 4, 3, padding=p, rng=_rng()), V, "padding"))
    cases.append(_case("GroupNorm(3 groups, 4 channels)", lambda: nn.GroupNorm(3, 4), V, "multiple"))
    for rng in [None, 0, np.random.RandomState(0)]:
        cases.append(_case(f"Linear(rng={type(rng).__name__})", lambda r=rng: nn.Linear(2, 2, r), V, "Generator"))
    layer = nn.Linear(3, 2, _rng())
    for x in [np.zeros((4, 2)), np.zeros((4, 5)), np.zeros(7)]:
        cases.append(_case(f"Linear(3, 2)(x of shape {x.shape})", lambda x=x: layer(nn.Tensor(x)), V))
    return cases


def adam_cases():
    V = ValueError
    p = nn.Linear(3, 2, _rng()).parameters()
    cases = []
    for lr in [0, -1e-3, np.nan, np.inf, 2.0, "1e-3", None, True, 1e-3j, [1e-3]]:
        cases.append(_case(f"Adam(lr={lr!r})", lambda lr=lr: nn.Adam(nn.Linear(3, 2, _rng()).parameters(), lr=lr), V, "lr"))
    for betas in [(1.0, 0.9), (0.9, 1.0), (-0.1, 0.9), (0.9,), "ab", None, (np.nan, 0.9), (0.9, np.inf),
                  (0.9, 0.999, 0.5), (True, 0.9), 0.9]:
        cases.append(_case(f"Adam(betas={betas!r})", lambda b=betas: nn.Adam(nn.Linear(3, 2, _rng()).parameters(), betas=b), V, "betas"))
    for eps in [0, -1e-8, np.nan, np.inf, "1e-8", None, 1.0]:
        cases.append(_case(f"Adam(eps={eps!r})", lambda e=eps: nn.Adam(nn.Linear(3, 2, _rng()).parameters(), eps=e), V, "eps"))
    cases.append(_case("Adam([])", lambda: nn.Adam([]), V, "empty"))
    opt = nn.Adam(p)
    good = opt.state_dict()
    n = good["m"].size
    for state in [{}, {"m": good["m"]}, dict(good, m=np.zeros(n + 1, np.float32)),
                  dict(good, v=np.full(n, np.nan, np.float32)), dict(good, m=np.full(n, np.inf, np.float32)),
                  dict(good, v=-np.ones(n, np.float32)), dict(good, t=np.array(-1)), dict(good, t=np.array(1.5)),
                  dict(good, t=np.array([1, 2])), dict(good, m=np.array(["x"] * n))]:
        cases.append(_case(f"Adam.load_state_dict({sorted(state)})", lambda s=state: opt.load_state_dict(s), V, "Adam"))
    for tau in [-0.1, 1.5, np.nan, "0.5", None]:
        cases.append(_case(f"polyak_update(tau={tau!r})",
                           lambda t=tau: nn.polyak_update(nn.Linear(3, 2, _rng()), nn.Linear(3, 2, _rng()), t), V, "tau"))
    return cases


def test_nn_layers_refuse_bad_shapes(record_property):
    _check(layer_cases(), record_property)


def test_adam_refuses_bad_hyperparameters(record_property):
    _check(adam_cases(), record_property)


# ============================================ count ============================================

def test_the_suite_tries_at_least_500_malformed_inputs():
    """Counts the tables of this file (tests/test_fuzz_files.py adds the loaders' several hundred;
    the summary line at the end of the pytest run counts every table that ran) and prints it."""
    flip, insert = E.make("flip"), E.make("insert")
    n = (len(env_make_cases()) + len(controller_cases()) + len(step_cases(flip)) + len(step_cases(insert))
         + 2 * 5 + len(layer_cases()) + len(adam_cases()))
    flip.close()
    insert.close()
    print(f"\nfuzz: {n} malformed inputs in the tables of tests/test_fuzz.py")
    assert n >= MIN_CASES
