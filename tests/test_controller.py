"""The 1 kHz controllers (HIL-SERL appendix "Robot Controller"): C against NumPy, the force bound,
contact safety with reference limiting, and the feedforward wrench law.

Physics tests use TEST_ARM_XML below: a 7-dof torque arm over a table whose geometry the test
controls (the table top is the plane z = 0). The C-vs-NumPy loop test also runs on the env's arm
(minihil.env.build_model).
"""
import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported anywhere)
from minihil import controller as C
from minihil import se3

import mujoco
import numpy as np
import pytest

TEST_ARM_XML = """
<mujoco model="test_arm">
  <option timestep="0.001" integrator="implicitfast"/>
  <default>
    <joint damping="0.1" armature="0.05"/>
    <geom type="capsule" size="0.03" density="1000" contype="0" conaffinity="0"/>
    <motor gear="1"/>
  </default>
  <worldbody>
    <geom name="table" type="box" pos="0.55 0 -0.02" size="0.3 0.4 0.02" contype="1" conaffinity="1"/>
    <body name="l1">
      <joint name="j1" axis="0 0 1"/>
      <geom fromto="0 0 0 0 0 0.3"/>
      <body name="l2" pos="0 0 0.3">
        <joint name="j2" axis="0 1 0"/>
        <geom fromto="0 0 0 0 0 0.3"/>
        <body name="l3" pos="0 0 0.3">
          <joint name="j3" axis="0 0 1"/>
          <geom fromto="0 0 0 0 0 0.05" size="0.025"/>
          <body name="l4" pos="0 0 0.05">
            <joint name="j4" axis="0 1 0"/>
            <geom fromto="0 0 0 0 0 0.25" size="0.025"/>
            <body name="l5" pos="0 0 0.25">
              <joint name="j5" axis="0 0 1"/>
              <geom fromto="0 0 0 0 0 0.05" size="0.02"/>
              <body name="l6" pos="0 0 0.05">
                <joint name="j6" axis="0 1 0"/>
                <geom fromto="0 0 0 0 0 0.08" size="0.02"/>
                <body name="l7" pos="0 0 0.08">
                  <joint name="j7" axis="0 0 1"/>
                  <geom name="tip" type="sphere" size="0.02" pos="0 0 0.03" contype="1" conaffinity="1"/>
                  <site name="tcp" pos="0 0 0.05"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="ball" pos="0.9 0.5 0.1">
      <freejoint/>
      <geom type="sphere" size="0.03" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1"/> <motor joint="j2"/> <motor joint="j3"/> <motor joint="j4"/>
    <motor joint="j5"/> <motor joint="j6"/> <motor joint="j7"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0.6 0 1.6 0 0.95 0  0.9 0.5 0.1 1 0 0 0"/>
  </keyframe>
</mujoco>
"""
N_ARM = 7
# C and NumPy compute the same expressions in a different floating-point order (and the
# nullspace term in a different but equal algebraic form): agreement to ~1e-12 is expected.
LAW_TOL = 1e-9
LOOP_TOL = 1e-8   # 200 ticks of physics let rounding differences grow a little
# With objects resting in contact (the flip task's pancake on the pan), MuJoCo's iterative solver
# stops at a tolerance (1e-8 by default): a rounding-level difference can change its iteration
# count, so the states (arm included, through the contact) agree only to about that scale.
CONTACT_TOL = 1e-5


@pytest.fixture(scope="module")
def arm_model():
    return mujoco.MjModel.from_xml_string(TEST_ARM_XML)


def home_data(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    return data


def ptr(ffi, a):
    return ffi.from_buffer("double[]", a)


# ---------------------------------------------------------------------------------------------
# The laws: C against NumPy on random inputs
# ---------------------------------------------------------------------------------------------
def test_pose_error_c_matches_numpy_including_large_angles():
    ext = C.load_extension()
    rng = np.random.default_rng(0)
    for i in range(200):
        pos, pos_ref = rng.normal(size=3), rng.normal(size=3)
        R = se3.quat_to_mat(rng.normal(size=4))
        # half the cases near 180 degrees, where a small-angle error formula breaks
        angle = rng.uniform(0, np.pi) if i % 2 else rng.uniform(np.pi - 1e-3, np.pi)
        axis = rng.normal(size=3)
        q_ref = se3.mat_to_quat(se3.rotvec_to_mat(-angle * axis / np.linalg.norm(axis)).T @ R)
        q_ref = q_ref * rng.uniform(0.5, 2.0)  # unnormalised targets are normalised by both
        e_np = C.pose_error(pos, R, pos_ref, q_ref)
        e_c = np.zeros(6)
        ext.lib.mh_pose_error(ptr(ext.ffi, pos), ptr(ext.ffi, R.ravel().copy()),
                              ptr(ext.ffi, np.concatenate([pos_ref, q_ref])), ptr(ext.ffi, e_c))
        np.testing.assert_allclose(e_c, e_np, atol=LAW_TOL)
        assert np.isclose(np.linalg.norm(e_np[3:]), angle, atol=1e-6)


def test_impedance_and_torque_laws_c_match_numpy():
    ext = C.load_extension()
    ffi, lib = ext.ffi, ext.lib
    rng = np.random.default_rng(1)
    for n in (6, 7, 3):
        for _ in range(100):
            params = C.ControllerParams(kp_pos=rng.uniform(10, 2000, 3), kd_pos=rng.uniform(1, 100),
                                        kp_rot=rng.uniform(1, 200), kd_rot=rng.uniform(0.1, 10, 3),
                                        delta_pos=rng.uniform(0.001, 0.05), delta_rot=rng.uniform(0.01, 0.5),
                                        pinv_damping=rng.uniform(1e-3, 0.1))
            gains = C.pack_gains(params, 1000.0)
            e, de, ff = rng.normal(size=6) * 0.1, rng.normal(size=6) * 30, rng.normal(size=6)
            F_np = C.impedance_wrench(e, de, gains[0:6], gains[6:12], gains[12:18], gains[18], ff)
            F_c = np.zeros(6)
            lib.mh_impedance_wrench(ptr(ffi, e), ptr(ffi, de), ptr(ffi, gains), ptr(ffi, ff), ptr(ffi, F_c))
            np.testing.assert_allclose(F_c, F_np, rtol=1e-12, atol=LAW_TOL)

            J = rng.normal(size=(6, n)) * 0.5
            bias, q, dq, q_null = (rng.normal(size=n) for _ in range(4))
            kp_null, kd_null = rng.uniform(0, 20, n), rng.uniform(0, 2, n)
            tau_max = np.where(rng.uniform(size=n) < 0.3, rng.uniform(0.1, 1.0, n), np.inf)
            tau_np = C.wrench_to_torque(J, F_np, bias, q, dq, q_null, kp_null, kd_null, tau_max,
                                        params.pinv_damping)
            tau_c = np.zeros(n)
            posture = np.concatenate([q_null, kp_null, kd_null, tau_max])
            rc = lib.mh_wrench_to_torque(n, ptr(ffi, J.ravel().copy()), ptr(ffi, F_np), ptr(ffi, bias),
                                         ptr(ffi, q), ptr(ffi, dq), ptr(ffi, posture),
                                         params.pinv_damping, ptr(ffi, tau_c))
            assert rc == 0
            np.testing.assert_allclose(tau_c, tau_np, rtol=1e-9, atol=LAW_TOL)


def test_nullspace_term_produces_no_wrench_for_a_redundant_arm():
    rng = np.random.default_rng(2)
    J = rng.normal(size=(6, 7))
    N = C.nullspace_projector(J, damping=1e-6)
    tau0 = rng.normal(size=7)
    # J^+^T N tau0 is the task-space wrench the posture torque would produce: none
    J_pinv = np.linalg.pinv(J)
    assert np.abs(J_pinv.T @ (N @ tau0)).max() < 1e-8
    assert np.abs(N @ tau0).max() > 1e-2  # ...but a 7-dof arm keeps one dof of self-motion


# ---------------------------------------------------------------------------------------------
# The paper's force bound |F_i| <= kp delta + 2 kd delta f
# ---------------------------------------------------------------------------------------------
def test_force_bound_holds_by_construction_for_any_error():
    rng = np.random.default_rng(3)
    kp, kd = np.full(6, 1000.0), np.full(6, 60.0)
    delta = np.array([0.01] * 3 + [0.1] * 3)
    f = 1000.0
    bound = kp * delta + 2 * kd * delta * f
    for _ in range(1000):
        e = rng.normal(size=6) * 10.0 ** rng.uniform(-4, 2)   # up to 100 m / 100 rad
        de = rng.normal(size=6) * 10.0 ** rng.uniform(-2, 4)  # up to 10 km/s
        F = C.impedance_wrench(e, de, kp, kd, delta, f)
        assert np.all(np.abs(F) <= bound * (1 + 1e-12))
    # the spring part alone saturates at kp * delta for a far reference at rest
    F = C.impedance_wrench(np.full(6, 5.0), np.zeros(6), kp, kd, delta, f)
    np.testing.assert_allclose(F, -kp * delta)


@pytest.mark.parametrize("backend", ["c", "numpy"])
def test_force_bound_in_simulation_under_a_large_reference_jump(arm_model, backend):
    data = home_data(arm_model)
    params = C.ControllerParams()
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM, params, backend=backend)
    pos0, quat0 = ctrl.target()
    # jump 1 m and 120 degrees away: without the limit the spring alone would push 1000 N
    ctrl.set_impedance_target(pos0 + [0.6, -0.5, 0.6], se3.quat_multiply(se3.rotvec_to_quat([0, 2.1, 0]), quat0))
    g = C.pack_gains(params, 1.0 / arm_model.opt.timestep)
    bound = g[0:6] * g[12:18] + 2 * g[6:12] * g[12:18] * g[18]
    peak = np.zeros(6)
    for _ in range(300):
        ctrl.run(1)
        peak = np.maximum(peak, np.abs(ctrl.last_wrench()))
    assert np.all(peak <= bound * (1 + 1e-12)), (peak, bound)
    assert peak[:3].max() >= 0.99 * g[0] * g[12]  # the spring did saturate: the check is not vacuous


# ---------------------------------------------------------------------------------------------
# The loop: C against NumPy, and behaviour in simulation
# ---------------------------------------------------------------------------------------------
def run_both_backends(model, make_data, site, n_arm, params, target_offset, wrench, n=100):
    states = {}
    for backend in ("numpy", "c"):
        data = make_data()
        ctrl = C.Controller(model, data, site, n_arm, params, backend=backend)
        pos0, quat0 = ctrl.target()
        ctrl.set_impedance_target(pos0 + target_offset[:3],
                                  se3.quat_multiply(se3.rotvec_to_quat(target_offset[3:]), quat0))
        ctrl.set_wrench(wrench)
        ctrl.run(n)
        ctrl.run(n)  # a second call continues where the first stopped
        states[backend] = (data.qpos.copy(), data.qvel.copy(), data.time, ctrl.last_wrench(),
                           ctrl.last_torque(), data.ctrl.copy())
    return states


def assert_same_state(states, tol=LOOP_TOL):
    for name, a, b in zip(("qpos", "qvel", "time", "wrench", "tau", "ctrl"), states["numpy"], states["c"]):
        scale = 1.0 if name in ("qpos", "time") else 100.0  # velocities and forces are larger numbers
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=tol * scale, err_msg=name)


@pytest.mark.parametrize("mode", ["impedance", "wrench"])
def test_c_loop_matches_numpy_loop_on_test_arm(arm_model, mode):
    rng = np.random.default_rng(4)
    params = C.ControllerParams(mode=mode, tau_max=rng.uniform(5, 50, N_ARM))
    offset = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.3, 0.3, 3)])
    wrench = rng.normal(size=6) * [5, 5, 5, 0.3, 0.3, 0.3]
    states = run_both_backends(arm_model, lambda: home_data(arm_model), "tcp", N_ARM, params, offset, wrench)
    assert_same_state(states)
    assert np.abs(states["c"][1]).max() > 1e-3  # the arm moved


@pytest.mark.parametrize("task", ["insert", "flip"])
def test_c_loop_matches_numpy_loop_on_env_arm(task):
    from minihil import env  # the env exists now: a broken import must fail, not skip

    model = env.build_model(task)
    rng = np.random.default_rng(5)
    offset = np.concatenate([rng.uniform(-0.03, 0.03, 3), rng.uniform(-0.2, 0.2, 3)])
    wrench = rng.normal(size=6) * [5, 5, 5, 0.3, 0.3, 0.3]
    states = run_both_backends(model, lambda: home_data(model), "tcp", 7, C.ControllerParams(), offset, wrench)
    assert_same_state(states, tol=CONTACT_TOL if task == "flip" else LOOP_TOL)


def test_step1_then_step2_is_exactly_mj_step(arm_model):
    # the loop's tick splits mj_step around the control law; physics must not change by that
    a, b = home_data(arm_model), home_data(arm_model)
    a.ctrl[:] = b.ctrl[:] = np.linspace(-2.0, 2.0, arm_model.nu)
    for _ in range(200):
        mujoco.mj_step(arm_model, a)
        mujoco.mj_step1(arm_model, b)
        mujoco.mj_step2(arm_model, b)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.qvel, b.qvel)


def tip_table_normal_force(model, data):
    """Sum of normal contact forces between the tip and the table, N."""
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "tip")
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")
    total, f6 = 0.0, np.zeros(6)
    for i in range(data.ncon):
        con = data.contact[i]
        if {con.geom1, con.geom2} == {tip, table}:
            mujoco.mj_contactForce(model, data, i, f6)
            total += f6[0]
    return total


def press_into_table(model, delta_pos):
    """Bring the site just above the table quickly, then command a target 30 cm inside it with
    reference limit delta_pos, and return (contact normal force N, site height m) at rest."""
    data = home_data(model)
    q_home = data.qpos[:N_ARM].copy()
    ctrl = C.Controller(model, data, "tcp", N_ARM, C.ControllerParams(delta_pos=0.1, q_null=q_home))
    pos0, quat0 = ctrl.target()
    ctrl.set_impedance_target([pos0[0], pos0[1], 0.01], quat0)
    ctrl.run(1000)
    # Reference limiting also caps the approach speed at about kp delta / kd (0.17 m/s for the
    # defaults), which is why the approach above uses a larger delta.
    params = C.ControllerParams(delta_pos=delta_pos, q_null=q_home)
    ctrl.set_params(params)
    ctrl.set_impedance_target([pos0[0], pos0[1], -0.3], quat0)
    ctrl.run(1000)
    mujoco.mj_forward(model, data)
    return tip_table_normal_force(model, data), data.site_xpos[ctrl.site_id][2], params


@pytest.mark.parametrize("delta_pos", [0.01, 0.02])
def test_target_deep_inside_the_table_keeps_contact_force_bounded(arm_model, delta_pos):
    force, site_z, params = press_into_table(arm_model, delta_pos)
    limit = params.kp_pos * delta_pos
    # At rest on the table the error is clipped: the spring pushes with kp * delta (10 or 20 N),
    # not kp * 0.3 m = 300 N. Gravity is compensated, so the contact carries the spring force.
    assert 0.8 * limit < force < 1.2 * limit, (force, limit)
    assert site_z == pytest.approx(0.0, abs=3e-3)  # the site is at the bottom of the tip sphere


def test_without_reference_limiting_the_same_target_pushes_far_harder(arm_model):
    # the counterfactual of the test above: the same target with a 1 m limit
    force, _, params = press_into_table(arm_model, 1.0)
    assert force > 0.5 * params.kp_pos * 0.3, force


@pytest.mark.parametrize("direction", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, -1], [-0.6, 0.8, 0]])
def test_wrench_mode_accelerates_the_end_effector_in_the_commanded_direction(arm_model, direction):
    data = home_data(arm_model)
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM, C.ControllerParams(mode="wrench"))
    pos0, _ = ctrl.target()
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    ctrl.set_wrench(np.concatenate([5.0 * u, np.zeros(3)]))
    ctrl.run(40)
    mujoco.mj_forward(arm_model, data)
    moved = data.site_xpos[ctrl.site_id] - pos0
    # The end effector's acceleration is Lambda^-1 F (Lambda: the task-space inertia), which is
    # positive definite but not isotropic: the motion leans towards F, not exactly along it.
    assert moved @ u > 1e-3
    assert moved @ u > 0.7 * np.linalg.norm(moved), moved


def test_wrench_mode_torque_turns_the_end_effector(arm_model):
    data = home_data(arm_model)
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM, C.ControllerParams(mode="wrench"))
    _, quat0 = ctrl.target()
    ctrl.set_wrench([0, 0, 0, 0, 0, 0.2])  # about world z
    ctrl.run(40)
    mujoco.mj_forward(arm_model, data)
    turned = se3.quat_to_rotvec(se3.quat_multiply(ctrl.site_pose()[1], se3.quat_conjugate(quat0)))
    assert turned[2] > 1e-3 and turned[2] > 0.7 * np.linalg.norm(turned), turned


@pytest.mark.parametrize("mode", ["impedance", "wrench"])
def test_bias_compensation_keeps_the_arm_from_falling(arm_model, mode):
    data = home_data(arm_model)
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM, C.ControllerParams(mode=mode))
    pos0, _ = ctrl.target()
    ctrl.run(500)
    mujoco.mj_forward(arm_model, data)
    assert np.linalg.norm(data.site_xpos[ctrl.site_id] - pos0) < 1e-4


def test_impedance_tracks_a_rotated_and_shifted_target(arm_model):
    data = home_data(arm_model)
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM)
    pos0, quat0 = ctrl.target()
    pos_ref = pos0 + [0.03, -0.02, 0.02]
    quat_ref = se3.quat_multiply(se3.rotvec_to_quat([0.2, -0.1, 0.4]), quat0)
    ctrl.set_impedance_target(pos_ref, quat_ref)
    ctrl.run(2000)
    mujoco.mj_forward(arm_model, data)
    pos, quat = ctrl.site_pose()
    assert np.linalg.norm(pos - pos_ref) < 1e-3
    assert np.linalg.norm(se3.quat_to_rotvec(se3.quat_multiply(quat, se3.quat_conjugate(quat_ref)))) < 1e-2


# ---------------------------------------------------------------------------------------------
# Bad input and the extension loader
# ---------------------------------------------------------------------------------------------
def test_bad_inputs_raise_value_error(arm_model):
    data = home_data(arm_model)
    with pytest.raises(ValueError, match="no site named 'nope'.*tcp"):
        C.Controller(arm_model, data, "nope", N_ARM)
    with pytest.raises(ValueError, match="n_arm"):
        C.Controller(arm_model, data, "tcp", 8)
    with pytest.raises(ValueError, match="mode"):
        C.Controller(arm_model, data, "tcp", N_ARM, C.ControllerParams(mode="position"))
    with pytest.raises(ValueError, match="backend"):
        C.Controller(arm_model, data, "tcp", N_ARM, backend="fortran")
    with pytest.raises(ValueError, match="kp_pos"):
        C.Controller(arm_model, data, "tcp", N_ARM, C.ControllerParams(kp_pos=[1.0, 2.0]))
    ctrl = C.Controller(arm_model, data, "tcp", N_ARM)
    before = ctrl.target()
    with pytest.raises(ValueError, match="quat"):
        ctrl.set_impedance_target([0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        ctrl.set_impedance_target([0, np.nan, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="nonzero"):
        ctrl.set_impedance_target([0, 0, 0], [0, 0, 0, 0])
    with pytest.raises(ValueError, match="set_wrench"):
        ctrl.set_wrench([0, 0, np.inf, 0, 0, 0])
    with pytest.raises(ValueError, match="n_substeps"):
        ctrl.run(-1)
    for a, b in zip(before, ctrl.target()):  # nothing was lost
        np.testing.assert_array_equal(a, b)


def test_a_failing_c_loop_says_why(arm_model):
    ctrl = C.Controller(arm_model, home_data(arm_model), "tcp", N_ARM)
    ctrl._mode = 7  # bypasses set_params' check, as a corrupted call would
    with pytest.raises(RuntimeError, match="code -4: mode must be"):
        ctrl.run(1)


def test_actuators_that_are_not_unit_torque_motors_are_rejected():
    xml = TEST_ARM_XML.replace('<motor joint="j4"/>', '<motor joint="j4" gear="2"/>')
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match="actuator 3.*gear"):
        C.Controller(model, mujoco.MjData(model), "tcp", N_ARM, backend="numpy")


def test_extension_was_built_from_these_sources():
    ext = C.load_extension()
    import os
    from minihil import _build_controller

    folder = os.path.dirname(C.__file__)
    built = ext.ffi.string(ext.lib.mh_source_hash()).decode()
    assert built == C._source_hash(folder) == _build_controller.source_hash(folder)


def test_the_cffi_declarations_are_the_headers_prototypes():
    import os
    import re
    from cffi import FFI
    from minihil import _build_controller as B

    for name, cdef in (("controller.h", B.CDEF), ("kernels.h", B.KERNELS_CDEF)):
        assert "/*" not in cdef and "#include" not in cdef and "#ifndef" not in cdef
        with open(os.path.join(os.path.dirname(C.__file__), name)) as f:
            header = f.read()
        declared = set(re.findall(r"\b(mh_\w+)\(", re.sub(r"/\*.*?\*/", "", header, flags=re.S)))
        assert declared and declared <= set(re.findall(r"\b(mh_\w+)\(", cdef)), name
        ffi = FFI()
        ffi.cdef(cdef)  # cffi parses it (integer #defines such as MH_N_GAINS included)
    assert "#define MH_N_GAINS 20" in B.CDEF


def test_missing_or_stale_extension_says_how_to_rebuild(monkeypatch):
    monkeypatch.setattr(C, "_extension", None)
    monkeypatch.setattr(C, "_source_hash", lambda folder: "edited")
    with pytest.raises(ImportError, match=r"older minihil/controller.c.*pip install -e \."):
        C.load_extension()
    monkeypatch.undo()
    monkeypatch.setattr(C, "_extension", None)
    monkeypatch.setattr(mujoco, "mj_version", lambda: 1)
    with pytest.raises(ImportError, match=r"compiled against MuJoCo \d+ but MuJoCo 1 .*pip install -e \."):
        C.load_extension()
    monkeypatch.undo()
    monkeypatch.setattr(C, "_extension", None)
    import sys
    monkeypatch.setitem(sys.modules, "minihil._controller", None)  # makes the import fail
    monkeypatch.delattr(minihil, "_controller", raising=False)
    with pytest.raises(ImportError, match=r"missing.*pip install -e \."):
        C.load_extension()


def test_unchecked_setters_store_exactly_what_the_checked_ones_do(arm_model):
    """The env's fast path (no input checks) must not change a single bit of the reference."""
    rng = np.random.default_rng(3)
    checked = C.Controller(arm_model, home_data(arm_model), "tcp", N_ARM)
    fast = C.Controller(arm_model, home_data(arm_model), "tcp", N_ARM)
    for _ in range(50):
        pos, quat, wrench = rng.normal(size=3), rng.normal(size=4), rng.normal(size=6)
        checked.set_impedance_target(pos, quat)
        fast.set_impedance_target_unchecked(pos, quat)
        checked.set_wrench(wrench)
        fast.set_wrench_unchecked(wrench)
        assert checked._target.tobytes() == fast._target.tobytes()
        assert checked._wrench_ff.tobytes() == fast._wrench_ff.tobytes()
    assert fast._target[3] >= 0.0
    # a zero (or NaN) quaternion is still refused, and the old reference kept
    before = fast.target()
    for bad in (np.zeros(4), np.full(4, np.nan)):
        with pytest.raises(ValueError):
            fast.set_impedance_target_unchecked(np.zeros(3), bad)
    for a, b in zip(before, fast.target()):
        np.testing.assert_array_equal(a, b)


def test_c_refuses_to_write_a_non_finite_torque():
    """mh_wrench_to_torque returns -5 (and Controller.run raises) instead of handing MuJoCo a NaN:
    the last line of defence behind the setters' checks."""
    ext = C.load_extension()
    ffi, lib = ext.ffi, ext.lib
    n = 7
    J = np.random.default_rng(3).normal(size=(6, n))
    zeros, posture = np.zeros(n), np.concatenate([np.zeros(n), np.ones(n), np.ones(n), np.full(n, np.inf)])
    for bad in (np.nan, np.inf, -np.inf):
        F, tau = np.zeros(6), np.zeros(n)
        F[2] = bad
        rc = lib.mh_wrench_to_torque(n, ptr(ffi, J.ravel().copy()), ptr(ffi, F), ptr(ffi, zeros),
                                     ptr(ffi, zeros), ptr(ffi, zeros), ptr(ffi, posture), 1e-2, ptr(ffi, tau))
        assert rc == -5, bad
    F = np.zeros(6)
    rc = lib.mh_wrench_to_torque(n, ptr(ffi, J.ravel().copy()), ptr(ffi, F), ptr(ffi, zeros), ptr(ffi, zeros),
                                 ptr(ffi, zeros), ptr(ffi, posture), 1e-2, ptr(ffi, np.zeros(n)))
    assert rc == 0   # the check is not always on
    assert "NaN or inf" in C.MH_RUN_ERRORS[-5]


def test_a_non_finite_target_is_refused_with_its_values_shown():
    # (the message used to show only the shapes, which were right: (3,) and (4,))
    from minihil import env as E
    env = E.make("insert")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"got pos \[nan, 0.0, 0.0\] and quat \[1.0, 0.0, 0.0, inf\]"):
        env.controller.set_impedance_target([np.nan, 0, 0], [1, 0, 0, np.inf])
