"""SE(3) helpers (HIL-SERL appendix: ego-centric proprioception and the body-twist adjoint)."""
import minihil  # noqa: F401  (sets MUJOCO_GL before mujoco is imported anywhere)
from minihil import se3

import numpy as np
import pytest


def random_pose(rng):
    pos = rng.uniform(-1.0, 1.0, 3)
    quat = se3.quat_normalize(rng.normal(size=4))
    return se3.pose_to_matrix(pos, quat)


def wrong_order_adjoint(T):
    """The paper's (w, v)-ordered matrix [[R, 0], [[p]R, R]] misapplied to (v, w) twists."""
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, :3] = se3.skew(p) @ R
    Ad[3:, 3:] = R
    return Ad


def spatial_twist_by_finite_difference(T, V_b, h=1e-6):
    """Integrate the body twist for +-h and read the base-frame twist off (T(h) T(-h)^-1 - I) / 2h."""
    T_plus = se3.integrate_body_twist(T, V_b, h)
    T_minus = se3.integrate_body_twist(T, V_b, -h)
    M = (T_plus - T_minus) @ se3.inverse(T) / (2 * h)  # ~ [V_s], an se(3) matrix
    return np.concatenate([M[:3, 3], [M[2, 1], M[0, 2], M[1, 0]]])


def test_quaternion_matches_mujoco():
    import mujoco

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = se3.quat_normalize(rng.normal(size=4))
        R_mj = np.zeros(9)
        mujoco.mju_quat2Mat(R_mj, q)
        np.testing.assert_allclose(se3.quat_to_mat(q), R_mj.reshape(3, 3), atol=1e-12)
        np.testing.assert_allclose(se3.mat_to_quat(R_mj.reshape(3, 3)), q, atol=1e-12)
        # Hamilton product in the same convention as mju_mulQuat
        p = se3.quat_normalize(rng.normal(size=4))
        pq = np.zeros(4)
        mujoco.mju_mulQuat(pq, p, q)
        np.testing.assert_allclose(se3.quat_multiply(p, q), pq, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-4, 0.5, 2.0, np.pi - 1e-6, np.pi])
def test_rotvec_log_exp_round_trip_at_every_angle(angle):
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = angle * axis
    R = se3.rotvec_to_mat(r)
    r_back = se3.mat_to_rotvec(R)
    if angle > np.pi - 1e-5:  # at pi, r and -r are the same rotation
        assert np.isclose(np.linalg.norm(r_back), angle, atol=1e-6)
        np.testing.assert_allclose(se3.rotvec_to_mat(r_back), R, atol=1e-9)
    else:
        np.testing.assert_allclose(r_back, r, atol=1e-9)
    np.testing.assert_allclose(se3.quat_to_mat(se3.rotvec_to_quat(r)), R, atol=1e-12)


def test_relative_transform_is_pose_in_initial_frame():
    rng = np.random.default_rng(2)
    T_b0, T_bt = random_pose(rng), random_pose(rng)
    T_rel = se3.relative_transform(T_b0, T_bt)
    np.testing.assert_allclose(T_b0 @ T_rel, T_bt, atol=1e-12)           # T_b0 T_{b0 bt} = T_bt
    np.testing.assert_allclose(se3.relative_transform(T_b0, T_b0), np.eye(4), atol=1e-12)
    # ego-centric: moving both poses by the same base motion changes nothing
    T_move = random_pose(rng)
    np.testing.assert_allclose(se3.relative_transform(T_move @ T_b0, T_move @ T_bt), T_rel, atol=1e-12)
    # the (pos, quat) version agrees
    pos, quat = se3.relative_pose(*se3.matrix_to_pose(T_b0), *se3.matrix_to_pose(T_bt))
    np.testing.assert_allclose(se3.pose_to_matrix(pos, quat), T_rel, atol=1e-12)


def test_adjoint_maps_body_twist_to_base_twist_by_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(10):
        T = random_pose(rng)
        V_b = rng.normal(size=6)
        V_s = spatial_twist_by_finite_difference(T, V_b)
        np.testing.assert_allclose(se3.adjoint(T) @ V_b, V_s, atol=1e-6)
        # the same motion: T exp([V_b] dt) == exp([Ad V_b] dt) T
        np.testing.assert_allclose(se3.integrate_body_twist(T, V_b, 0.1),
                                   se3.twist_exp(se3.adjoint(T) @ V_b, 0.1) @ T, atol=1e-12)


def test_the_check_catches_the_wrong_block_order():
    rng = np.random.default_rng(4)
    T = random_pose(rng)
    V_b = rng.normal(size=6)
    V_s = spatial_twist_by_finite_difference(T, V_b)
    assert np.abs(wrong_order_adjoint(T) @ V_b - V_s).max() > 1e-2


def test_twist_exp_matches_series_and_pure_cases():
    rng = np.random.default_rng(5)
    V = rng.normal(size=6)
    # matrix exponential by a long Taylor series of [V] dt
    M = se3.twist_matrix(V) * 0.3
    expm, term = np.eye(4), np.eye(4)
    for k in range(1, 30):
        term = term @ M / k
        expm = expm + term
    np.testing.assert_allclose(se3.twist_exp(V, 0.3), expm, atol=1e-12)
    # pure translation moves by v dt; tiny rotations use the series branch without a jump
    T = se3.twist_exp([0.1, -0.2, 0.3, 0, 0, 0], 2.0)
    np.testing.assert_allclose(T[:3, 3], [0.2, -0.4, 0.6], atol=1e-15)
    np.testing.assert_allclose(se3.twist_exp([1, 0, 0, 0, 0, 1e-10], 1.0),
                               se3.twist_exp([1, 0, 0, 0, 0, 1e-8], 1.0), atol=1e-7)


def test_body_twist_moves_along_end_effector_axes():
    # 90 degrees about z: body x is world y, so a body +x velocity moves the point along world +y
    T = se3.pose_to_matrix([1.0, 2.0, 3.0], se3.rotvec_to_quat([0, 0, np.pi / 2]))
    T_next = se3.integrate_body_twist(T, [0.1, 0, 0, 0, 0, 0], 1.0)
    np.testing.assert_allclose(T_next[:3, 3], [1.0, 2.1, 3.0], atol=1e-12)


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="shape"):
        se3.adjoint(np.eye(3))
    with pytest.raises(ValueError, match="nonzero"):
        se3.quat_normalize([0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        se3.pose_to_matrix([0, np.nan, 0], [1, 0, 0, 0])
