/* minihil/controller.c: HIL-SERL's 1 kHz impedance and feedforward-wrench controllers, in C.
 *
 * Paper, appendix "Robot Controller": the policy sends setpoints at 10 Hz, and a real-time layer
 * at 1000 Hz turns them into joint torques. Running that layer in Python costs tens of
 * microseconds per tick (more than the physics); here one call runs all ticks of a policy step.
 * Each function mirrors one function of the NumPy reference in minihil/controller.py, line by
 * line, so that the two can be read side by side and a test holds them equal.
 *
 * Units: metres, radians, newtons, N m, seconds, Hz; all vectors in the world frame.
 * Layout: matrices are flat row-major doubles; element (r, c) of an R x C matrix A is A[r*C + c].
 * Ownership: every pointer argument is a buffer owned by the caller (the Python Controller keeps
 * NumPy arrays and passes their memory); nothing is allocated with malloc and no pointer is kept
 * after a call returns. Scratch is on the C stack (at most MH_MAX_ARM joints) or on the mjData
 * stack (the Jacobian, which is 6 x nv), freed before the call returns.
 * Linking: this file calls mj_* functions but the extension is not linked against libmujoco;
 * minihil/controller.py loads the running mujoco's libmujoco globally before importing it.
 */
#include "controller.h"

#include <math.h>

int mh_header_version(void) { return mjVERSION_HEADER; }

static double clip(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* ---- small SO(3) helpers (the same algorithms as minihil/se3.py) -------------------------- */

/* q (4) <- q / |q|, with w >= 0 (q and -q are the same rotation). */
static void quat_normalize(double q[4]) {
  double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  double s = (q[0] < 0 ? -1.0 : 1.0) / n;
  for (int i = 0; i < 4; i++) q[i] *= s;
}

/* R (9, row-major) of a unit quaternion q (4, w-x-y-z). */
static void quat2mat(const double q[4], double R[9]) {
  double w = q[0], x = q[1], y = q[2], z = q[3];
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

/* q (4, w >= 0) of a rotation matrix R (9): Shepperd's method, dividing by the largest of
 * 4w^2, 4x^2, 4y^2, 4z^2 so that it stays accurate near 180 degrees. */
static void mat2quat(const double R[9], double q[4]) {
  double t = R[0] + R[4] + R[8], s;
  if (t >= R[0] && t >= R[4] && t >= R[8]) {
    s = 2.0 * sqrt(1.0 + t); /* 4w */
    q[0] = 0.25 * s; q[1] = (R[7] - R[5]) / s; q[2] = (R[2] - R[6]) / s; q[3] = (R[3] - R[1]) / s;
  } else if (R[0] >= R[4] && R[0] >= R[8]) {
    s = 2.0 * sqrt(1.0 + R[0] - R[4] - R[8]); /* 4x */
    q[0] = (R[7] - R[5]) / s; q[1] = 0.25 * s; q[2] = (R[1] + R[3]) / s; q[3] = (R[2] + R[6]) / s;
  } else if (R[4] >= R[8]) {
    s = 2.0 * sqrt(1.0 + R[4] - R[0] - R[8]); /* 4y */
    q[0] = (R[2] - R[6]) / s; q[1] = (R[1] + R[3]) / s; q[2] = 0.25 * s; q[3] = (R[5] + R[7]) / s;
  } else {
    s = 2.0 * sqrt(1.0 + R[8] - R[0] - R[4]); /* 4z */
    q[0] = (R[3] - R[1]) / s; q[1] = (R[2] + R[6]) / s; q[2] = (R[5] + R[7]) / s; q[3] = 0.25 * s;
  }
  quat_normalize(q);
}

/* Log map: rotation vector r (3) = angle * axis of a unit quaternion q (4, w >= 0);
 * angle = 2 atan2(|v|, w) is accurate at every angle. */
static void quat2rotvec(const double q[4], double r[3]) {
  double s = sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3]); /* sin(angle / 2) */
  double k = s < 1e-9 ? 2.0 / q[0] : 2.0 * atan2(s, q[0]) / s;
  for (int i = 0; i < 3; i++) r[i] = k * q[i + 1];
}

/* ---- the laws ----------------------------------------------------------------------------- */

/* HIL-SERL appendix, Robot Controller: e = p - p_ref; rotation part log(R R_ref^T), rad. */
void mh_pose_error(const double pos[3], const double mat[9], const double target[7], double e[6]) {
  double q_ref[4] = {target[3], target[4], target[5], target[6]}, R_ref[9], R_err[9], q_err[4];
  for (int i = 0; i < 3; i++) e[i] = pos[i] - target[i];
  quat_normalize(q_ref);
  quat2mat(q_ref, R_ref);
  for (int r = 0; r < 3; r++)   /* R_err = R R_ref^T: (r, c) = sum_k R(r, k) R_ref(c, k) */
    for (int c = 0; c < 3; c++)
      R_err[r * 3 + c] = mat[r * 3 + 0] * R_ref[c * 3 + 0] + mat[r * 3 + 1] * R_ref[c * 3 + 1] +
                         mat[r * 3 + 2] * R_ref[c * 3 + 2];
  mat2quat(R_err, q_err);
  quat2rotvec(q_err, e + 3);
}

/* HIL-SERL appendix, Robot Controller: F = kp e + kd de + F_ff with |e| <= delta (restoring
 * sign: e is measured - reference). de is clipped to +-2 delta f, which makes the paper's bound
 * |F_i| <= kp delta + 2 kd delta f (+ |F_ff|) hold by construction; it binds only at impacts. */
void mh_impedance_wrench(const double e[6], const double de[6], const double gains[MH_N_GAINS],
                         const double wrench_ff[6], double F[6]) {
  const double *kp = gains, *kd = gains + 6, *delta = gains + 12, f = gains[18];
  for (int i = 0; i < 6; i++) {
    double e_limited = clip(e[i], -delta[i], delta[i]);
    double de_limited = clip(de[i], -2.0 * delta[i] * f, 2.0 * delta[i] * f);
    F[i] = -kp[i] * e_limited - kd[i] * de_limited + wrench_ff[i];
  }
}

/* In-place Cholesky A = L L^T of a symmetric positive-definite 6 x 6 matrix (lower triangle
 * written into A). Returns 0, or -2 if A is not positive definite. */
static int cholesky6(double A[36]) {
  for (int j = 0; j < 6; j++) {
    double d = A[j * 6 + j];
    for (int k = 0; k < j; k++) d -= A[j * 6 + k] * A[j * 6 + k];
    if (!(d > 0)) return -2;
    A[j * 6 + j] = sqrt(d);
    for (int i = j + 1; i < 6; i++) {
      double s = A[i * 6 + j];
      for (int k = 0; k < j; k++) s -= A[i * 6 + k] * A[j * 6 + k];
      A[i * 6 + j] = s / A[j * 6 + j];
    }
  }
  return 0;
}

/* Solve L L^T x = b in place (b <- x) with the factor from cholesky6. */
static void cholesky6_solve(const double L[36], double b[6]) {
  for (int i = 0; i < 6; i++) {        /* forward: L y = b */
    for (int k = 0; k < i; k++) b[i] -= L[i * 6 + k] * b[k];
    b[i] /= L[i * 6 + i];
  }
  for (int i = 5; i >= 0; i--) {       /* backward: L^T x = y */
    for (int k = i + 1; k < 6; k++) b[i] -= L[k * 6 + i] * b[k];
    b[i] /= L[i * 6 + i];
  }
}

/* HIL-SERL appendix, Robot Controller: tau = J^T F + Coriolis/gravity + nullspace torques.
 * NumPy builds N = I - J^T J^+^T as an n x n matrix; here N tau0 = tau0 - J^T (A^-1 (J tau0))
 * with A = J J^T + damping^2 I (6 x 6), the same product without forming N. */
int mh_wrench_to_torque(int n, const double* J, const double F[6], const double* bias,
                        const double* q, const double* dq, const double* posture, double damping,
                        double* tau) {
  if (n < 1 || n > MH_MAX_ARM) return -1;
  const double *q_null = posture, *kp_null = posture + n, *kd_null = posture + 2 * n,
               *tau_max = posture + 3 * n;
  double tau0[MH_MAX_ARM], A[36], y[6];
  for (int i = 0; i < n; i++) tau0[i] = kp_null[i] * (q_null[i] - q[i]) - kd_null[i] * dq[i];
  for (int r = 0; r < 6; r++) {        /* A = J J^T + damping^2 I, y = J tau0 */
    for (int c = 0; c < 6; c++) {
      double s = r == c ? damping * damping : 0.0;
      for (int k = 0; k < n; k++) s += J[r * n + k] * J[c * n + k];
      A[r * 6 + c] = s;
    }
    y[r] = 0.0;
    for (int k = 0; k < n; k++) y[r] += J[r * n + k] * tau0[k];
  }
  int rc = cholesky6(A);
  if (rc) return rc;
  cholesky6_solve(A, y);               /* y <- A^-1 J tau0 */
  for (int i = 0; i < n; i++) {        /* tau = J^T F + bias + tau0 - J^T y, then the limits */
    double t = bias[i] + tau0[i];
    for (int r = 0; r < 6; r++) t += J[r * n + i] * (F[r] - y[r]);
    tau[i] = clip(t, -tau_max[i], tau_max[i]);
    if (!isfinite(tau[i])) return -5; /* never hand MuJoCo a NaN/inf torque */
  }
  return 0;
}

/* ---- the 1 kHz loop ----------------------------------------------------------------------- */

/* One arm's law at one tick, after mj_step1: the arm is dofs dof0..dof0+n-1 (qpos addresses the
 * same, checked in controller.py), driven by actuators act0..act0+n-1 (gear-1 motors). Reads the
 * Jacobian of `site` (its arm's columns), the site pose and the arm's q, dq, qfrc_bias; writes
 * d->ctrl[act0 .. act0+n-1], out_wrench (6) and out_tau (n). Scratch `jac` (6 x nv) is the
 * caller's (on the mjData stack). Returns 0 or a negative code of mh_wrench_to_torque. */
static int arm_tick(const mjModel* m, mjData* d, mjtNum* jac, int site, int dof0, int act0, int n,
                    int mode, const double* gains, const double* posture, const double* target,
                    const double* wrench_ff, double* out_wrench, double* out_tau) {
  const int nv = m->nv;
  double J[6 * MH_MAX_ARM], de[6], e[6], F[6];
  mj_jacSite(m, d, jac, jac + 3 * nv, site); /* rows 0-2: jacp (3 x nv), rows 3-5: jacr */
  for (int r = 0; r < 6; r++)                /* J (6 x n): the arm's columns */
    for (int c = 0; c < n; c++) J[r * n + c] = jac[r * nv + dof0 + c];
  const double *qpos = d->qpos + dof0, *qvel = d->qvel + dof0;
  if (mode == 0) {
    for (int r = 0; r < 6; r++) {            /* de = J dq, the site twist */
      de[r] = 0.0;
      for (int c = 0; c < n; c++) de[r] += J[r * n + c] * qvel[c];
    }
    mh_pose_error(d->site_xpos + 3 * site, d->site_xmat + 9 * site, target, e);
    mh_impedance_wrench(e, de, gains, wrench_ff, F);
  } else {
    for (int r = 0; r < 6; r++) F[r] = wrench_ff[r];
  }
  int rc = mh_wrench_to_torque(n, J, F, d->qfrc_bias + dof0, qpos, qvel, posture, gains[19],
                               out_tau);
  if (rc) return rc;
  for (int i = 0; i < n; i++) d->ctrl[act0 + i] = out_tau[i];
  for (int r = 0; r < 6; r++) out_wrench[r] = F[r];
  return 0;
}

/* One tick = mj_step1 (positions, velocities, qfrc_bias of the current state), the law, the
 * torques into d->ctrl, then mj_step2 (actuation, constraints, integration): together the same
 * physics as mj_step, with the control computed from the state it acts on. The arm is dofs
 * 0..n_arm-1, driven by actuators 0..n_arm-1 (gear-1 motors), checked in controller.py. */
int mh_run(const mjModel* m, mjData* d, int site, int n_arm, int mode, int n_substeps,
           const double* gains, const double* posture, const double* target,
           const double* wrench_ff, double* out_wrench, double* out_tau) {
  if (n_arm < 1 || n_arm > MH_MAX_ARM || n_arm > m->nv || n_arm > m->nu) return -1;
  if (site < 0 || site >= m->nsite) return -3;
  if (mode != 0 && mode != 1) return -4;
  for (int k = 0; k < n_substeps; k++) {
    mj_step1(m, d);
    mj_markStack(d);
    mjtNum* jac = mj_stackAllocNum(d, 6 * m->nv);
    int rc = arm_tick(m, d, jac, site, 0, 0, n_arm, mode, gains, posture, target, wrench_ff,
                      out_wrench, out_tau);
    mj_freeStack(d);
    if (rc) return rc;
    mj_step2(m, d);
  }
  return 0;
}

/* K arms on one mjData, one loop: each tick is mj_step1, every arm's law (arm_tick, in the order
 * given; the laws only read the state and each writes its own actuators, so the order does not
 * change the result), then mj_step2. Buffers hold the arms one after the other:
 *   arms[5 K]     per arm: site id, first dof (= first qpos address), first actuator, n, mode
 *   gains[20 K], target[7 K], wrench_ff[6 K], out_wrench[6 K]: arm k at k * 20, k * 7, k * 6
 *   posture[4 sum(n)], out_tau[sum(n)]: arm k at 4 (n_0 + ... + n_{k-1}), (n_0 + ... + n_{k-1})
 * Returns 0, -1/-3/-4 (a bad n, site or mode in arms; -6: K out of 1..MH_MAX_ARMS, or an arm's
 * dofs or actuators outside the model) before stepping, or a tick's code as soon as it fails. */
int mh_run_arms(const mjModel* m, mjData* d, int K, const int* arms, int n_substeps,
                const double* gains, const double* posture, const double* target,
                const double* wrench_ff, double* out_wrench, double* out_tau) {
  if (K < 1 || K > MH_MAX_ARMS) return -6;
  for (int a = 0; a < K; a++) {
    const int *arm = arms + 5 * a, site = arm[0], dof0 = arm[1], act0 = arm[2], n = arm[3];
    if (n < 1 || n > MH_MAX_ARM) return -1;
    if (site < 0 || site >= m->nsite) return -3;
    if (arm[4] != 0 && arm[4] != 1) return -4;
    if (dof0 < 0 || dof0 + n > m->nv || dof0 + n > m->nq || act0 < 0 || act0 + n > m->nu) return -6;
  }
  for (int k = 0; k < n_substeps; k++) {
    mj_step1(m, d);
    mj_markStack(d);
    mjtNum* jac = mj_stackAllocNum(d, 6 * m->nv);
    int rc = 0, off = 0;                     /* off: the arm's first joint in posture / out_tau */
    for (int a = 0; a < K && !rc; a++) {
      const int* arm = arms + 5 * a;
      rc = arm_tick(m, d, jac, arm[0], arm[1], arm[2], arm[3], arm[4], gains + 20 * a,
                    posture + 4 * off, target + 7 * a, wrench_ff + 6 * a, out_wrench + 6 * a,
                    out_tau + off);
      off += arm[3];
    }
    mj_freeStack(d);
    if (rc) return rc;
    mj_step2(m, d);
  }
  return 0;
}
