"""SE(3) geometry for HIL-SERL's ego-centric proprioception and body-frame actions.

Paper, appendix "Robot Controller and Proprioceptive Information Representation":
- the proprioceptive pose is expressed in the frame of the episode's first end-effector pose,
  ``T_{b0 bt} = T_{b0}^{-1} T_{bt}``;
- the policy's twist is expressed in the current end-effector frame {b_t} and mapped to the base
  frame {s} with the adjoint of ``T_{bt}``.

Conventions (the same as MuJoCo):
- quaternions are ``(w, x, y, z)``, unit norm; functions that return one return it with ``w >= 0``;
- rotation matrices are ``(3, 3)``, homogeneous transforms ``(4, 4)`` with ``T[:3, :3] = R``,
  ``T[:3, 3] = p``: ``T_ab`` maps coordinates in frame {b} to coordinates in frame {a};
- twists and wrenches are ordered **(linear, angular)**: ``V = (v, w)``, ``F = (f, tau)``.
  The paper writes its adjoint for (w, v)-ordered twists; see :func:`adjoint`.

Everything is float64 NumPy and works on single poses (no batching), for clarity.
"""
import numpy as np

_EPS = 1e-12


def _as_vector(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite array of shape ({n},), got shape {a.shape}: {x!r}")
    return a


def _as_matrix(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n, n) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite array of shape ({n}, {n}), got shape {a.shape}")
    return a


# ---------------------------------------------------------------------------------------------
# Rotations: quaternions, matrices, rotation vectors
# ---------------------------------------------------------------------------------------------
def skew(w) -> np.ndarray:
    """The cross-product matrix ``[w]`` with ``[w] @ x == np.cross(w, x)``.

    w: (3,)  ->  (3, 3)
    """
    # HIL-SERL appendix: [p]x, the skew-symmetric matrix in the adjoint.
    w = _as_vector(w, 3, "w")
    return np.array([[0.0, -w[2], w[1]],
                     [w[2], 0.0, -w[0]],
                     [-w[1], w[0], 0.0]])


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion with ``w >= 0`` (q and -q are the same rotation).

    q: (4,) w-x-y-z, nonzero  ->  (4,)
    """
    q = _as_vector(q, 4, "quat")
    scale = np.max(np.abs(q))
    if scale > 1e150 or 0 < scale < 1e-150:  # |q|^2 would overflow (or underflow): rescale first
        q = q / scale
    n = np.linalg.norm(q)
    if not n >= _EPS:
        raise ValueError(f"quat must be finite and nonzero (w, x, y, z), got {q!r}")
    q = q / n
    return -q if q[0] < 0 else q


def quat_conjugate(q) -> np.ndarray:
    """Inverse rotation of a unit quaternion.  q: (4,)  ->  (4,)"""
    q = _as_vector(q, 4, "quat")
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (rotate by b, then by a), matching ``mju_mulQuat``.

    a, b: (4,) w-x-y-z  ->  (4,)
    """
    a = _as_vector(a, 4, "a")
    b = _as_vector(b, 4, "b")
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def quat_to_mat(q) -> np.ndarray:
    """Rotation matrix of a quaternion (normalised first).  q: (4,) w-x-y-z  ->  R: (3, 3)"""
    w, x, y, z = quat_normalize(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(R) -> np.ndarray:
    """Quaternion of a rotation matrix, ``w >= 0``; stable at every angle (Shepperd's method).

    R: (3, 3) orthonormal  ->  q: (4,) w-x-y-z

    The C controller (``mh_mat2quat`` in controller.c) uses the same branches, so the two agree to
    rounding.
    """
    R = _as_matrix(R, 3, "R")
    t = R[0, 0] + R[1, 1] + R[2, 2]
    # Divide by the largest of 4w^2, 4x^2, 4y^2, 4z^2 to avoid cancellation near 180 degrees.
    if t >= max(R[0, 0], R[1, 1], R[2, 2]):
        s = 2.0 * np.sqrt(1.0 + t)  # s = 4w
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])  # s = 4x
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])  # s = 4y
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])  # s = 4z
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def quat_to_rotvec(q) -> np.ndarray:
    """Log map of SO(3) on quaternions: the rotation vector ``angle * axis``, angle in [0, pi].

    q: (4,) w-x-y-z  ->  (3,) rad

    Uses ``angle = 2 atan2(|v|, w)`` (after choosing ``w >= 0``), which is accurate at every
    angle, unlike ``acos(w)`` near 0 or ``asin(|v|)`` near pi.
    """
    w, x, y, z = quat_normalize(q)
    v = np.array([x, y, z])
    s = np.linalg.norm(v)  # sin(angle / 2)
    if s < 1e-9:
        return 2.0 * v / w  # first-order series: angle ~ 2 s, and w ~ 1
    return (2.0 * np.arctan2(s, w) / s) * v


def rotvec_to_quat(r) -> np.ndarray:
    """Exp map of SO(3): rotation vector (3,) rad  ->  quaternion (4,) w-x-y-z."""
    r = _as_vector(r, 3, "rotvec")
    angle = np.linalg.norm(r)
    if angle < 1e-9:
        return quat_normalize(np.array([1.0, 0.5 * r[0], 0.5 * r[1], 0.5 * r[2]]))
    return quat_normalize(np.concatenate([[np.cos(0.5 * angle)], np.sin(0.5 * angle) * r / angle]))


def mat_to_rotvec(R) -> np.ndarray:
    """Log map of SO(3) on matrices.  R: (3, 3)  ->  (3,) rad, angle in [0, pi]."""
    return quat_to_rotvec(mat_to_quat(R))


def rotvec_to_mat(r) -> np.ndarray:
    """Exp map of SO(3) (Rodrigues).  r: (3,) rad  ->  R: (3, 3)"""
    r = _as_vector(r, 3, "rotvec")
    angle = np.linalg.norm(r)
    K = skew(r)
    if angle < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(angle) / angle) * K + ((1 - np.cos(angle)) / angle**2) * K @ K


# ---------------------------------------------------------------------------------------------
# Homogeneous transforms
# ---------------------------------------------------------------------------------------------
def pose_to_matrix(pos, quat) -> np.ndarray:
    """``T = [[R, p], [0, 1]]`` from a position and a quaternion (paper's T_ab definition).

    pos: (3,) m, quat: (4,) w-x-y-z  ->  T: (4, 4)
    """
    # HIL-SERL appendix: T_ab = [[R_ab, p_ab], [0_{1x3}, 1]].
    T = np.eye(4)
    T[:3, :3] = quat_to_mat(quat)
    T[:3, 3] = _as_vector(pos, 3, "pos")
    return T


def matrix_to_pose(T):
    """Inverse of :func:`pose_to_matrix`.  T: (4, 4)  ->  (pos (3,), quat (4,) with w >= 0)"""
    T = _as_matrix(T, 4, "T")
    return T[:3, 3].copy(), mat_to_quat(T[:3, :3])


def inverse(T) -> np.ndarray:
    """``T^{-1} = [[R^T, -R^T p], [0, 1]]`` without a general matrix inverse.  (4, 4) -> (4, 4)"""
    T = _as_matrix(T, 4, "T")
    R, p = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ p
    return Ti


def relative_transform(T_b0, T_bt) -> np.ndarray:
    """Pose of {b_t} seen from {b_0}: ``T_{b0 bt} = T_{b0}^{-1} T_{bt}``.

    T_b0, T_bt: (4, 4), both expressed in the base frame {s}  ->  (4, 4)

    This is the ego-centric proprioception of the paper: the policy sees where the end effector
    is relative to where the episode started, so it does not overfit to global positions.
    """
    # HIL-SERL appendix (Proprioceptive Information Representation): T_{b0 bt} = T_{b0}^{-1} T_{bt}.
    return inverse(T_b0) @ _as_matrix(T_bt, 4, "T_bt")


def relative_pose(pos0, quat0, pos, quat):
    """:func:`relative_transform` on (position, quaternion) pairs.

    pos0, pos: (3,) m; quat0, quat: (4,) w-x-y-z, all in the base frame
    ->  (pos_rel (3,) m in {b0}, quat_rel (4,) w-x-y-z with w >= 0)
    """
    # HIL-SERL appendix (Proprioceptive Information Representation): T_{b0 bt} = T_{b0}^{-1} T_{bt}.
    return matrix_to_pose(relative_transform(pose_to_matrix(pos0, quat0), pose_to_matrix(pos, quat)))


# ---------------------------------------------------------------------------------------------
# Twists
# ---------------------------------------------------------------------------------------------
def adjoint(T) -> np.ndarray:
    """Adjoint ``[Ad_T]`` mapping a body twist to the base frame, for **(v, w)**-ordered twists.

    T: (4, 4) = T_{s b}  ->  Ad: (6, 6) with ``V_s = Ad @ V_b``, V = (v, w):

        Ad = [[R, [p] R],
              [0,     R]]

    The paper writes ``[[R, 0], [[p] R, R]]``, which is the same map for twists ordered (w, v);
    using that block order on (v, w) twists is a known bug in another implementation.

    Meaning of the result: ``w_s = R w_b`` is the angular velocity in base coordinates, and
    ``v_s = R v_b + p x (R w_b)`` is the velocity of the (imaginary) point of the moving body that
    is at the base origin, *not* the velocity of the end-effector point (that one is ``R v_b``).
    ``exp([V_s] dt) T == T exp([V_b] dt)`` (see :func:`twist_exp`).
    """
    # HIL-SERL appendix: V' = [Ad] V, [Ad] = [[R, 0], [[p]R, R]] for (w, v); here (v, w) order.
    # BEGIN ASSIGNMENT se3-adjoint
    T = _as_matrix(T, 4, "T")
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(p) @ R
    Ad[3:, 3:] = R
    return Ad
    # END ASSIGNMENT se3-adjoint


def twist_matrix(V) -> np.ndarray:
    """The se(3) matrix ``[V] = [[[w], v], [0, 0]]`` of a (v, w) twist.  (6,) -> (4, 4)"""
    V = _as_vector(V, 6, "twist")
    M = np.zeros((4, 4))
    M[:3, :3] = skew(V[3:])
    M[:3, 3] = V[:3]
    return M


def twist_exp(V, dt: float = 1.0) -> np.ndarray:
    """Exp map of SE(3): the rigid motion after following the constant twist V for dt seconds.

    V: (6,) = (v m/s, w rad/s), dt: s  ->  T: (4, 4) = expm([V] dt)

    Closed form: R = exp([w dt]), p = G v dt with
    G = I + (1 - cos t)/t^2 [u] + (t - sin t)/t^3 [u]^2, u = w dt, t = |u|.
    """
    V = _as_vector(V, 6, "twist") * float(dt)
    v, u = V[:3], V[3:]
    t = np.linalg.norm(u)
    K = skew(u)
    if t < 1e-9:
        G = np.eye(3) + 0.5 * K + (1.0 / 6.0) * K @ K
    else:
        G = np.eye(3) + ((1 - np.cos(t)) / t**2) * K + ((t - np.sin(t)) / t**3) * K @ K
    T = np.eye(4)
    T[:3, :3] = rotvec_to_mat(u)
    T[:3, 3] = G @ v
    return T


def integrate_body_twist(T, V_b, dt: float) -> np.ndarray:
    """Pose after moving with the body-frame twist V_b for dt: ``T exp([V_b] dt)``.

    T: (4, 4) = T_{s b}, V_b: (6,) (v, w) in {b}, dt: s  ->  (4, 4)

    This is how a policy's end-effector-frame twist action becomes the next impedance target.
    Equivalent to ``twist_exp(adjoint(T) @ V_b, dt) @ T`` (the same motion written in {s}).
    """
    # HIL-SERL appendix: the twist action is expressed in the current end-effector frame {b_t}.
    return _as_matrix(T, 4, "T") @ twist_exp(V_b, dt)
