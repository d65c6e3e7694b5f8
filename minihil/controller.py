"""The 1 kHz low-level controllers of HIL-SERL: impedance with reference limiting, and feedforward wrench.

Paper, appendix "Robot Controller": the policy sends setpoints at 10 Hz; a real-time layer at
1000 Hz turns them into joint torques. Two laws (both ending in ``tau = J^T F + bias + nullspace``):

- **impedance** (contact-rich tasks, e.g. insertion): a spring-damper around the reference pose,
  whose error is clipped to ``|e| <= delta`` so that a far-away reference cannot produce a large
  contact force (reference limiting);
- **wrench** (dynamic tasks, e.g. flipping): the commanded feedforward wrench, open loop.

This file holds, top to bottom:
1. the NumPy reference of each law as a small pure function (:func:`impedance_wrench`,
   :func:`wrench_to_torque`), which is what a reader should check against the paper;
2. :class:`ControllerParams`, the gains and limits;
3. :func:`load_extension`, the loader of the C extension, which checks that it was compiled
   against the installed mujoco and from the C files on disk;
4. :class:`Controller`, which runs the loop of ``controller tick + mj_step`` for n substeps,
   either in C (``minihil/controller.c`` through the cffi extension ``minihil._controller``, the
   default) or in Python (``backend="numpy"``).

Frames and units: world frame for every pose, twist and wrench; metres, radians, newtons, N m,
seconds. Twists and wrenches are ordered (linear, angular). Quaternions are w-x-y-z (MuJoCo's).
"""
import ctypes
import glob
import hashlib
import math
import os
import threading
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

from minihil import se3

MODES = ("impedance", "wrench")
MAX_ARM_DOF = 16  # the C code keeps per-joint scratch on the stack (MH_MAX_ARM in controller.h)
N_GAINS = 20      # length of the flat gains buffer shared with C, see pack_gains()

Scalar3 = Union[float, Sequence[float]]


# ---------------------------------------------------------------------------------------------
# ALGO LOGIC: the two laws, as NumPy references (controller.c mirrors them line by line)
# ---------------------------------------------------------------------------------------------
def pose_error(pos, R, pos_ref, quat_ref) -> np.ndarray:
    """Task-space error ``e = measured - reference`` of a pose, world frame.

    pos: (3,) m, R: (3, 3) measured site pose; pos_ref: (3,) m, quat_ref: (4,) w-x-y-z
    ->  e: (6,) = (pos - pos_ref  [m],  log(R R_ref^T)  [rad, rotation vector])

    ``R R_ref^T`` is the rotation that carries the reference orientation onto the measured one,
    written in world coordinates; its log map (angle times axis, angle in [0, pi]) is correct for
    large angles too, unlike the small-angle ``vee(R - R^T)/2``.
    """
    # HIL-SERL appendix, Robot Controller: e = p - p_ref (rotation part as a rotation vector).
    e = np.empty(6)
    e[:3] = np.asarray(pos, np.float64) - np.asarray(pos_ref, np.float64)
    e[3:] = se3.mat_to_rotvec(np.asarray(R, np.float64) @ se3.quat_to_mat(quat_ref).T)
    return e


def impedance_wrench(e, de, kp, kd, delta, f_ctrl: float, wrench_ff=None) -> np.ndarray:
    """Impedance law with reference limiting: the task-space wrench commanded at one tick.

    e:     (6,) pose error measured - reference (see :func:`pose_error`), m and rad
    de:    (6,) its time derivative: the site twist (v, w) in world frame (reference held fixed
           between policy steps), m/s and rad/s
    kp:    (6,) stiffness, N/m (x3) then N m/rad (x3)
    kd:    (6,) damping, N s/m (x3) then N m s/rad (x3)
    delta: (6,) reference limit, m (x3) then rad (x3)
    f_ctrl: control frequency f, Hz (1000 in the paper)
    wrench_ff: (6,) feedforward wrench (force N, torque N m), or None for zero
    ->  F: (6,) = -kp * clip(e, -delta, delta) - kd * clip(de, -2 delta f, 2 delta f) + F_ff

    The paper writes ``F = kp e + kd de + F_ff``; the spring must pull back, so with
    ``e = measured - reference`` the sign is negative. Clipping e bounds the spring force by
    kp * delta. The paper's bound ``|F_i| <= kp delta + 2 kd delta f`` assumes the damping term's
    de is the finite difference of the clipped error (at most 2 delta per tick); we use the
    measured velocity instead and clip it to +-2 delta f, so the bound holds by construction.
    At 1 kHz with delta = 1 cm that clip is 20 m/s: it never binds in free motion, only at
    impacts.
    """
    # HIL-SERL appendix, Robot Controller: F = kp * e + kd * de + F_ff, with |e| <= delta.
    # BEGIN ASSIGNMENT impedance
    kp, kd, delta = (np.asarray(x, np.float64) for x in (kp, kd, delta))
    e_limited = np.clip(e, -delta, delta)                                # |e| <= delta
    de_limited = np.clip(de, -2.0 * delta * f_ctrl, 2.0 * delta * f_ctrl)
    F = -kp * e_limited - kd * de_limited                                # (6,)
    if wrench_ff is not None:
        F = F + np.asarray(wrench_ff, np.float64)
    return F
    # END ASSIGNMENT impedance


def nullspace_projector(J, damping: float) -> np.ndarray:
    """``N = I - J^T J^+^T`` with the damped pseudo-inverse ``J^+ = J^T (J J^T + damping^2 I)^-1``.

    J: (6, n)  ->  N: (n, n)

    N removes from a joint torque the part that would produce an end-effector wrench, so the
    posture torque cannot fight the task-space law. For a 6-dof arm away from singularities N is
    close to zero (no redundancy); for 7 dofs it keeps the elbow's self-motion.
    """
    # HIL-SERL appendix, Robot Controller: "offset by nullspace torques".
    n = J.shape[1]
    J_pinv = J.T @ np.linalg.inv(J @ J.T + damping**2 * np.eye(6))  # (n, 6)
    return np.eye(n) - J.T @ J_pinv.T                                # (n, n)


def wrench_to_torque(J, F, bias, q, dq, q_null, kp_null, kd_null, tau_max,
                     damping: float = 1e-2) -> np.ndarray:
    """Joint torques realising a task-space wrench, with bias compensation and a posture term.

    J:    (6, n) site Jacobian (rows: linear then angular), world frame
    F:    (6,)   task-space wrench (force N, torque N m), world frame, applied at the site
    bias: (n,)   MuJoCo's qfrc_bias for the arm dofs (Coriolis, centrifugal and gravity), N m
    q, dq: (n,)  joint positions (rad) and velocities (rad/s)
    q_null: (n,) posture the nullspace term pulls towards, rad
    kp_null, kd_null: (n,) posture stiffness (N m/rad) and damping (N m s/rad)
    tau_max: (n,) torque limit per joint, N m (np.inf for none)
    damping: pseudo-inverse damping (dimensionless for a 6 x n Jacobian), see nullspace_projector
    ->  tau: (n,) = clip(J^T F + bias + N (kp_null (q_null - q) - kd_null dq), -tau_max, tau_max)
    """
    # HIL-SERL appendix, Robot Controller: tau = J^T F, plus Coriolis/gravity, plus nullspace torques.
    J = np.asarray(J, np.float64)
    tau_posture = kp_null * (np.asarray(q_null) - q) - kd_null * np.asarray(dq)  # (n,)
    tau = J.T @ F + bias + nullspace_projector(J, damping) @ tau_posture         # (n,)
    return np.clip(tau, -tau_max, tau_max)


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------
@dataclass
class ControllerParams:
    """Gains and limits of the 1 kHz controller (world-frame axes; scalars apply to all 3 axes).

    Defaults suit a ~1-3 kg simulated arm with joint armature around 0.01-0.1 kg m^2; they are
    softer than a real Franka's (SERL used about 2000 N/m and 150 N m/rad).

    Two consequences of reference limiting worth knowing when choosing values:
    - in contact, the spring pushes with at most ``kp_pos * delta_pos`` (10 N by default);
    - in free motion towards a far target, the end effector settles at about
      ``kp_pos * delta_pos / kd_pos`` (0.17 m/s by default), where spring and damper balance.
    Explicit damping is stable while ``kd * dt`` stays well below the (joint-space) inertia it
    acts on: joint armature in the MJCF (as real motors have) keeps the wrist well-behaved.
    """
    mode: str = "impedance"
    """"impedance" (spring-damper to the target, plus feedforward) or "wrench" (feedforward only)."""
    kp_pos: Scalar3 = 1000.0
    """Translational stiffness, N/m."""
    kd_pos: Scalar3 = 60.0
    """Translational damping, N s/m."""
    kp_rot: Scalar3 = 50.0
    """Rotational stiffness, N m/rad."""
    kd_rot: Scalar3 = 2.0
    """Rotational damping, N m s/rad."""
    delta_pos: Scalar3 = 0.01
    """Reference limit on the position error, m (the spring force is at most kp_pos * delta_pos)."""
    delta_rot: Scalar3 = 0.1
    """Reference limit on the rotation error, rad."""
    kp_null: Union[float, Sequence[float]] = 5.0
    """Posture (nullspace) stiffness per joint, N m/rad."""
    kd_null: Union[float, Sequence[float]] = 0.5
    """Posture (nullspace) damping per joint, N m s/rad."""
    q_null: Optional[Sequence[float]] = None
    """Posture for the nullspace term, rad (n_arm,); None: the arm's posture when the Controller is built."""
    tau_max: Union[float, Sequence[float]] = np.inf
    """Torque limit per joint, N m (the actuators' ctrlrange, if limited, also applies)."""
    pinv_damping: float = 1e-2
    """Damping of the pseudo-inverse in the nullspace projector."""


# Accepted ranges of every gain and limit: (low, high, low inclusive?). Values outside them are
# refused (ValueError), so that the torques computed from them stay finite: the largest force the
# law can command is kp*delta + 2 kd delta f + |F_ff| <= 1e7 + 2e9 + 1e6 N, far below overflow.
# They are wide (a real Franka uses kp_pos ~ 2000 N/m); the point is to refuse typos and inf.
PARAM_RANGES = {
    "kp_pos": (0.0, 1e6, True), "kd_pos": (0.0, 1e5, True),         # N/m, N s/m
    "kp_rot": (0.0, 1e5, True), "kd_rot": (0.0, 1e4, True),         # N m/rad, N m s/rad
    "delta_pos": (0.0, 10.0, False), "delta_rot": (0.0, np.pi, False),   # m, rad (> 0)
    "kp_null": (0.0, 1e5, True), "kd_null": (0.0, 1e4, True),       # N m/rad, N m s/rad
    "q_null": (-1e3, 1e3, True),                                    # rad
    "tau_max": (0.0, np.inf, False),                                # N m (> 0; inf: no limit)
    "pinv_damping": (0.0, 1e3, False),                              # (> 0)
}
MAX_POSITION = 1e6  # m: a reference position further than 1000 km from the origin is refused
MAX_WRENCH = 1e6    # N and N m: a larger feedforward wrench is refused (a 1e308 one overflows)
MAX_SUBSTEPS = 2**31 - 1  # ticks per run() call (a C int)


def _is_real_array(x) -> bool:
    """True when x converts to an array of real numbers (bool, complex, str, objects refused)."""
    try:
        a = np.asarray(x)
    except (ValueError, TypeError):
        return False
    return a.dtype.kind in "fiu"


def _axes(x, n: int, name: str) -> np.ndarray:
    """A gain or limit as a float64 (n,) array: a number (for every axis) or n numbers, inside
    PARAM_RANGES[name]; TypeError for non-numbers, ValueError for a wrong length or range."""
    if not _is_real_array(x):
        raise TypeError(f"ControllerParams.{name} must be a real number or {n} real numbers, got {x!r}")
    a = np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)) if np.ndim(x) == 0 else np.asarray(x, np.float64)
    if a.shape != (n,) or np.any(np.isnan(a)):
        raise ValueError(f"ControllerParams.{name} must be a number or {n} numbers, got {x!r}")
    lo, hi, closed = PARAM_RANGES[name]
    if np.any(a > hi) or np.any(a < lo) or (not closed and np.any(a == lo)):
        raise ValueError(f"ControllerParams.{name} must lie in {'[' if closed else '('}{lo}, {hi}], "
                         f"got {x!r}")
    return a.copy()


def pack_gains(params: ControllerParams, f_ctrl: float) -> np.ndarray:
    """The flat gains buffer read by controller.c (float64, length 20, offsets):

    [0:6] kp (pos x3, rot x3)   [6:12] kd   [12:18] delta   [18] f_ctrl (Hz)   [19] pinv_damping
    """
    g = np.empty(N_GAINS)
    g[0:3], g[3:6] = _axes(params.kp_pos, 3, "kp_pos"), _axes(params.kp_rot, 3, "kp_rot")
    g[6:9], g[9:12] = _axes(params.kd_pos, 3, "kd_pos"), _axes(params.kd_rot, 3, "kd_rot")
    g[12:15], g[15:18] = _axes(params.delta_pos, 3, "delta_pos"), _axes(params.delta_rot, 3, "delta_rot")
    g[18] = f_ctrl
    g[19] = _axes(params.pinv_damping, 1, "pinv_damping")[0]
    return g


# ---------------------------------------------------------------------------------------------
# The C extension: load libmujoco globally, then minihil._controller, and check versions
# ---------------------------------------------------------------------------------------------
# Return codes of mh_run / mh_wrench_to_torque (controller.h), as messages.
MH_RUN_ERRORS = {-1: f"n_arm must be in 1..min(nv, nu, {MAX_ARM_DOF})",
                 -2: "J J^T + damping^2 I is not positive definite (a NaN in the state or Jacobian?)",
                 -3: "the site id is out of range", -4: "mode must be 0 (impedance) or 1 (wrench)",
                 -5: "a torque came out NaN or inf (the state of the simulation is not finite?); "
                     "nothing was written to data.ctrl at that tick"}
REBUILD_HINT = ("rebuild it with `pip install -e .` from the minihil repository (or "
                "`pip install -e . --no-build-isolation` when cffi, setuptools and mujoco are "
                "already installed), or use Controller(..., backend=\"numpy\")")
_extension = None


def _source_hash(folder: str) -> str:
    """sha256 of controller.h + controller.c (the same as _build_controller.source_hash, which
    compiles it into the extension; kept here so that importing needs no cffi builder)."""
    h = hashlib.sha256()
    for name in ("controller.h", "controller.c"):
        with open(os.path.join(folder, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def load_extension():
    """Import the compiled controller (``minihil._controller``) or raise ImportError saying how to build it.

    The extension is built without linking libmujoco (its mj_* symbols are left undefined), so
    that it never points into a temporary build environment. Here we make the running mujoco's
    own library globally visible first (the same file the mujoco package already loaded, so one
    copy of MuJoCo lives in the process), and then check that the headers it was compiled against
    match that library, and that controller.c/.h on disk are the ones it was compiled from.
    """
    global _extension
    if _extension is not None:
        return _extension
    import mujoco

    libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
    if libs:
        ctypes.CDLL(libs[0], mode=ctypes.RTLD_GLOBAL)
    # (on other systems the symbols must already be visible, e.g. by linking at build time)
    try:
        from minihil import _controller
    except ImportError as exc:
        raise ImportError(f"minihil's C controller (minihil._controller) is missing or cannot be "
                          f"loaded ({exc}); {REBUILD_HINT}.") from exc
    built, running = _controller.lib.mh_header_version(), mujoco.mj_version()
    if built != running:
        raise ImportError(f"minihil's C controller was compiled against MuJoCo {built} but MuJoCo "
                          f"{running} is installed; {REBUILD_HINT}.")
    here = os.path.dirname(os.path.abspath(__file__))
    if os.path.exists(os.path.join(here, "controller.c")):
        if _controller.ffi.string(_controller.lib.mh_source_hash()).decode() != _source_hash(here):
            raise ImportError(f"minihil's C controller was compiled from an older "
                              f"minihil/controller.c or controller.h; {REBUILD_HINT}.")
    _extension = _controller
    return _extension


# ---------------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------------
class Controller:
    """The 1 kHz loop: each tick reads the arm's state, computes torques, and steps MuJoCo.

    Parameters
    ----------
    model, data: mujoco.MjModel / mujoco.MjData. Physics must run at the control rate
        (``model.opt.timestep`` is the tick: 0.001 s for the paper's 1 kHz).
    site: name of the end-effector site (the point and frame that the laws control).
    n_arm: the arm is the first n_arm dofs (hinge or slide joints, ``qposadr == dofadr == i``),
        driven by the first n_arm actuators, torque motors with gear 1 on those joints, in order.
        Other dofs (free objects, grippers) must come after.
    params: ControllerParams (defaults if None).
    backend: "c" (default; minihil/controller.c, fast) or "numpy" (the same loop in Python,
        for tests and teaching).

    Usage (policy at 10 Hz, physics at 1 kHz)::

        ctrl = Controller(model, data, "tcp", n_arm=7)
        ctrl.set_impedance_target(pos, quat)   # world frame, w-x-y-z
        ctrl.run(100)                          # 100 ticks = 0.1 s

    Each tick is ``mj_step1`` (kinematics, Jacobian inputs and qfrc_bias of the *current*
    state), the control law writing ``data.ctrl[:n_arm]``, then ``mj_step2`` (actuation,
    constraints, integration): together exactly one ``mj_step`` with the control computed from
    the state it acts on. After :meth:`run`, ``data.qpos/qvel/time`` are new but derived
    quantities (site_xpos, sensordata, ...) still describe the state before the last
    integration; call ``mujoco.mj_forward`` (or ``mj_kinematics``) before reading them.

    Thread safety: a Controller is not thread-safe. The C backend releases the GIL while it runs
    (cffi does so for every call), so other Python threads keep running; none of them may touch
    this model/data meanwhile. A second ``run`` on the same Controller while one is running
    raises RuntimeError instead of racing it (a non-blocking lock); two Controllers on one MjData,
    or a setter called during ``run``, are not detected. MuJoCo errors raised inside the C loop
    (e.g. mjData's arena too small) abort the process instead of raising.

    Bad arguments raise before anything reaches C: TypeError for a wrong type (model not an
    MjModel, data not an MjData of that model, site not a str, n_arm not an int, params not a
    ControllerParams), ValueError for a wrong value (an unknown site, an n_arm the model cannot
    drive, a gain outside PARAM_RANGES, a non-finite or absurd setpoint).
    """

    def __init__(self, model, data, site: str, n_arm: int, params: Optional[ControllerParams] = None,
                 backend: str = "c"):
        import mujoco

        if not isinstance(model, mujoco.MjModel):
            raise TypeError(f"Controller: model must be a mujoco.MjModel, got {type(model).__name__}")
        if not isinstance(data, mujoco.MjData):
            raise TypeError(f"Controller: data must be a mujoco.MjData, got {type(data).__name__}")
        if data.model._address != model._address and _sizes(data.model) != _sizes(model):
            # (C would index data's arrays with model's sizes: a crash, not an error)
            raise ValueError("Controller: data was made for another model (mujoco.MjData(model) is needed)")
        if not isinstance(site, str):
            raise TypeError(f"Controller: site must be a site name (str), got {type(site).__name__} {site!r}")
        if isinstance(n_arm, (bool, np.bool_)) or not isinstance(n_arm, (int, np.integer)):
            raise TypeError(f"Controller: n_arm must be an int, got {type(n_arm).__name__} {n_arm!r}")
        if params is not None and not isinstance(params, ControllerParams):
            raise TypeError(f"Controller: params must be a ControllerParams or None, got {type(params).__name__}")
        if not isinstance(backend, str) or backend not in ("c", "numpy"):
            raise ValueError(f"Controller: backend must be 'c' or 'numpy', got {backend!r}")
        if not (math.isfinite(model.opt.timestep) and model.opt.timestep > 0):
            raise ValueError(f"Controller: model.opt.timestep must be finite and > 0, got {model.opt.timestep}")
        self._lock = threading.Lock()        # held by run(): a second concurrent run is refused
        self.model, self.data = model, data
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
            raise ValueError(f"Controller: no site named {site!r}; the model has sites {names}")
        _check_arm(model, int(n_arm))
        self.n_arm = int(n_arm)
        self.backend = backend
        self._lib = load_extension().lib if backend == "c" else None
        n = self.n_arm
        # Buffers shared with C (float64, owned here; C only reads/writes them during run()):
        self._target = np.zeros(7)           # reference pose: pos (3) m, quat (4) w-x-y-z
        self._wrench_ff = np.zeros(6)        # feedforward wrench, world frame: force N, torque N m
        self._posture = np.zeros(4 * n)      # [q_null | kp_null | kd_null | tau_max], n each
        self._gains = np.zeros(N_GAINS)      # see pack_gains
        self._out_wrench = np.zeros(6)       # task-space wrench of the last tick
        self._out_tau = np.zeros(n)          # torque written to data.ctrl at the last tick
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self.set_params(params if params is not None else ControllerParams())
        self.hold_current_pose()
        if self._lib is not None:
            ffi = load_extension().ffi
            self._m_ptr = ffi.cast("const mjModel *", model._address)
            self._d_ptr = ffi.cast("mjData *", data._address)
            self._c_bufs = tuple(ffi.from_buffer("double[]", a) for a in (
                self._gains, self._posture, self._target, self._wrench_ff, self._out_wrench,
                self._out_tau))

    # -- setpoints (10 Hz, from the policy) ---------------------------------------------------
    def set_params(self, params: ControllerParams) -> None:
        """Change gains, limits, posture or mode (takes effect at the next tick). Every value is
        checked against PARAM_RANGES first; on a bad one nothing changes."""
        if not isinstance(params, ControllerParams):
            raise TypeError(f"set_params: params must be a ControllerParams, got {type(params).__name__}")
        if not isinstance(params.mode, str) or params.mode not in MODES:
            raise ValueError(f"ControllerParams.mode must be one of {MODES}, got {params.mode!r}")
        n = self.n_arm
        q_null = self.data.qpos[:n].copy() if params.q_null is None else _axes(params.q_null, n, "q_null")
        tau_max = _axes(params.tau_max, n, "tau_max")
        gains = pack_gains(params, 1.0 / self.model.opt.timestep)
        self._posture[:] = np.concatenate([q_null, _axes(params.kp_null, n, "kp_null"),
                                           _axes(params.kd_null, n, "kd_null"), tau_max])
        self._gains[:] = gains
        self.params = params
        self._mode = MODES.index(params.mode)

    def set_impedance_target(self, pos, quat) -> None:
        """Reference pose of the site, world frame: pos (3,) m, quat (4,) w-x-y-z (normalised here,
        at any scale: a 1e200 quaternion is the same rotation as the unit one). TypeError for
        non-numbers; ValueError for a wrong shape, NaN/inf, |pos| > MAX_POSITION or a zero quat."""
        if not (_is_real_array(pos) and _is_real_array(quat)):
            raise TypeError(f"set_impedance_target expects real numbers, got {type(pos).__name__} "
                            f"and {type(quat).__name__}")
        pos = np.asarray(pos, np.float64)
        quat = np.asarray(quat, np.float64)
        if pos.shape != (3,) or quat.shape != (4,) or not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            raise ValueError(f"set_impedance_target expects finite pos (3,) and quat (4,) w-x-y-z, "
                             f"got pos {pos.tolist() if pos.size <= 8 else pos.shape} and quat "
                             f"{quat.tolist() if quat.size <= 8 else quat.shape}")
        if np.any(np.abs(pos) > MAX_POSITION):
            raise ValueError(f"set_impedance_target: |pos| must be <= {MAX_POSITION} m, got {pos}")
        quat = se3.quat_normalize(quat)  # may raise: write nothing before this
        self._target[:3] = pos
        self._target[3:] = quat

    def set_wrench(self, wrench) -> None:
        """Feedforward wrench at the site, world frame: (force (3) N, torque (3) N m).

        In "wrench" mode this is the whole task-space command; in "impedance" mode it is added to
        the spring-damper (F_ff of the paper). A wrench given in the end-effector frame {b} becomes
        (R f, R tau) in the world frame (same point, rotated axes).
        """
        if not _is_real_array(wrench):
            raise TypeError(f"set_wrench expects real numbers (force, torque), got {type(wrench).__name__}")
        w = np.asarray(wrench, np.float64)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"set_wrench expects a finite (6,) array (force, torque), got shape {w.shape}")
        if np.any(np.abs(w) > MAX_WRENCH):
            raise ValueError(f"set_wrench: every entry must be within +-{MAX_WRENCH} N (N m), got {w}")
        self._wrench_ff[:] = w

    # Fast paths for the environment's own 10 Hz calls. The checks above (asarray, shapes,
    # isfinite) cost more than the assignment itself, and Env.step already validated the user's
    # action, from which it computes pos/quat/wrench with finite arithmetic. These two skip the
    # checks but store exactly the same numbers as the checked setters.
    def set_impedance_target_unchecked(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """:meth:`set_impedance_target` for trusted float64 arrays pos (3,), quat (4,): no shape
        or finiteness checks, the same normalisation (a zero or NaN quat still raises)."""
        n = math.sqrt(quat @ quat)     # == np.linalg.norm(quat), the same rounding
        if not 1e-150 < n < 1e150:  # zero, NaN, or about to over/underflow: the checked path
            self.set_impedance_target(pos, quat)   # raises the checked setter's ValueError
            return
        self._target[:3] = pos
        self._target[3:] = quat
        self._target[3:] /= n
        if self._target[3] < 0:        # w >= 0, as se3.quat_normalize
            self._target[3:] *= -1.0

    def set_wrench_unchecked(self, wrench: np.ndarray) -> None:
        """:meth:`set_wrench` for a trusted float64 (6,) array: no checks."""
        self._wrench_ff[:] = wrench

    def hold_current_pose(self) -> None:
        """Target = the site's current pose (kinematics recomputed from qpos), and zero wrench."""
        import mujoco

        mujoco.mj_kinematics(self.model, self.data)
        pos, quat = self.site_pose()
        self._target[:3], self._target[3:] = pos, quat
        self._wrench_ff[:] = 0.0

    # -- read-outs ----------------------------------------------------------------------------
    def site_pose(self):
        """(pos (3,) m, quat (4,) w-x-y-z) of the site from data's current kinematics (copies)."""
        R = self.data.site_xmat[self.site_id].reshape(3, 3)
        return self.data.site_xpos[self.site_id].copy(), se3.mat_to_quat(R)

    def target(self):
        """The current reference (pos (3,), quat (4,)), copies."""
        return self._target[:3].copy(), self._target[3:].copy()

    def last_wrench(self) -> np.ndarray:
        """Task-space wrench (6,) commanded at the last tick (world frame; before bias and nullspace)."""
        return self._out_wrench.copy()

    def last_torque(self) -> np.ndarray:
        """Joint torques (n_arm,) written to data.ctrl at the last tick, N m."""
        return self._out_tau.copy()

    # -- the 1 kHz loop -----------------------------------------------------------------------
    def run(self, n_substeps: int) -> None:
        """Run n_substeps ticks of (control law + one physics step); 100 ticks = one 10 Hz policy step.

        n_substeps: int in 0..MAX_SUBSTEPS (TypeError/ValueError otherwise). RuntimeError when
        another thread is running this Controller (it is not thread-safe; see the class), or when
        a tick fails (MH_RUN_ERRORS: e.g. a non-finite torque, which is never written to ctrl).
        """
        if isinstance(n_substeps, (bool, np.bool_)) or not isinstance(n_substeps, (int, np.integer)):
            raise TypeError(f"run: n_substeps must be an int, got {type(n_substeps).__name__} {n_substeps!r}")
        if not 0 <= n_substeps <= MAX_SUBSTEPS:
            raise ValueError(f"run: n_substeps must be in 0..{MAX_SUBSTEPS}, got {n_substeps}")
        if not self._lock.acquire(blocking=False):
            raise RuntimeError("Controller.run: this Controller is already running in another thread; "
                               "a Controller (and its MjData) is not thread-safe: give each thread its own "
                               "model, data and Controller, or serialise the calls")
        try:
            if self._lib is not None:
                rc = self._lib.mh_run(self._m_ptr, self._d_ptr, self.site_id, self.n_arm, self._mode,
                                      int(n_substeps), *self._c_bufs)
                if rc != 0:
                    raise RuntimeError(f"mh_run failed with code {rc}: {MH_RUN_ERRORS.get(rc, 'unknown code')}")
                return
            for _ in range(n_substeps):
                self._tick_numpy()
        finally:
            self._lock.release()

    def _tick_numpy(self) -> None:
        import mujoco

        m, d, n, s = self.model, self.data, self.n_arm, self.site_id
        mujoco.mj_step1(m, d)  # position and velocity stages: site pose, cdof, qfrc_bias at (q, dq)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, s)
        J = np.concatenate([self._jacp[:, :n], self._jacr[:, :n]])  # (6, n)
        q, dq = d.qpos[:n], d.qvel[:n]
        g, post = self._gains, self._posture
        if self._mode == 0:
            e = pose_error(d.site_xpos[s], d.site_xmat[s].reshape(3, 3), self._target[:3], self._target[3:])
            F = impedance_wrench(e, J @ dq, g[0:6], g[6:12], g[12:18], g[18], self._wrench_ff)
        else:
            F = self._wrench_ff.copy()
        tau = wrench_to_torque(J, F, d.qfrc_bias[:n], q, dq, post[0:n], post[n:2 * n],
                               post[2 * n:3 * n], post[3 * n:4 * n], g[19])
        if not np.all(np.isfinite(tau)):   # as mh_run's -5: never hand MuJoCo a NaN torque
            raise RuntimeError(f"mh_run failed with code -5: {MH_RUN_ERRORS[-5]}")
        d.ctrl[:n] = tau
        self._out_wrench[:] = F
        self._out_tau[:] = tau
        mujoco.mj_step2(m, d)  # actuation, constraints, integration


def _sizes(model) -> tuple:
    """The sizes that fix the layout of an MjData: two models with equal sizes share a layout."""
    return tuple(int(getattr(model, k)) for k in ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom",
                                                  "nsite", "ncam", "nsensordata", "nbuffer", "narena"))


def _check_arm(model, n_arm: int) -> None:
    """ValueError unless the first n_arm dofs are 1-dof joints driven by gear-1 torque motors, in order."""
    import mujoco

    if not 1 <= n_arm <= min(model.nv, model.nu, MAX_ARM_DOF):
        raise ValueError(f"Controller: n_arm must be in 1..min(nv={model.nv}, nu={model.nu}, "
                         f"{MAX_ARM_DOF}), got {n_arm}")
    for i in range(n_arm):
        j = model.actuator_trnid[i, 0]
        problems = []
        if int(model.actuator_trntype[i]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            problems.append("it does not act on a joint")
        elif int(model.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            problems.append("its joint is not a hinge or slide")
        elif model.jnt_dofadr[j] != i or model.jnt_qposadr[j] != i:
            problems.append(f"its joint has dof {model.jnt_dofadr[j]}, expected {i}")
        if model.actuator_gear[i, 0] != 1.0 or model.actuator_gainprm[i, 0] != 1.0:
            problems.append("gear and gain must be 1")
        if int(model.actuator_biastype[i]) != int(mujoco.mjtBias.mjBIAS_NONE) or int(model.actuator_dyntype[i]) != int(mujoco.mjtDyn.mjDYN_NONE):
            problems.append("it must be a plain motor (no bias, no dynamics)")
        if problems:
            raise ValueError(f"Controller: actuator {i} must be a torque motor (gear 1) on arm dof {i}, "
                             f"but {'; '.join(problems)}")
