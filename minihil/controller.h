/* minihil/controller.h: the 1 kHz controllers of HIL-SERL (appendix "Robot Controller").
 *
 * Implemented in controller.c; the NumPy reference is minihil/controller.py, and
 * minihil/_build_controller.py gives cffi these prototypes, read from this file.
 *
 * Conventions: world frame; metres, radians, newtons, N m, seconds, Hz. Twists and wrenches are
 * ordered (linear, angular). Quaternions are w-x-y-z. Matrices are flat row-major doubles.
 * Every buffer is owned by the caller (the Controller object in Python); the functions only read
 * the inputs and write the outputs during the call and keep no pointer afterwards.
 */
#ifndef MINIHIL_CONTROLLER_H
#define MINIHIL_CONTROLLER_H

#include <mujoco/mujoco.h>

#define MH_MAX_ARM 16 /* most arm dofs; per-joint scratch lives on the C stack */
#define MH_N_GAINS 20 /* length of the gains buffer */
#define MH_MAX_ARMS 8 /* most arms in one mh_run_arms loop */

/* gains[MH_N_GAINS], offsets:
 *   [0:6]   kp    stiffness: N/m (x, y, z), then N m/rad (x, y, z)
 *   [6:12]  kd    damping:   N s/m, then N m s/rad
 *   [12:18] delta reference limit: m, then rad (> 0)
 *   [18]    f     control frequency, Hz (1 / timestep)
 *   [19]    pinv damping of the nullspace projector (dimensionless)
 * posture[4 * n], offsets (n = number of arm dofs):
 *   [0:n] q_null rad   [n:2n] kp_null N m/rad   [2n:3n] kd_null N m s/rad   [3n:4n] tau_max N m
 */

/* MuJoCo header version this file was compiled against (compare with mj_version()). */
int mh_header_version(void);

/* Pose error e (6) = (pos - target_pos, log(R R_ref^T)); pos (3) m, mat (9) row-major R,
 * target (7) = pos (3) m, quat (4) w-x-y-z. */
void mh_pose_error(const double pos[3], const double mat[9], const double target[7], double e[6]);

/* Impedance law with reference limiting:
 * F (6) = -kp * clip(e, +-delta) - kd * clip(de, +-2 delta f) + wrench_ff (6). */
void mh_impedance_wrench(const double e[6], const double de[6], const double gains[MH_N_GAINS],
                         const double wrench_ff[6], double F[6]);

/* tau (n) = clip(J^T F + bias + N (kp_null (q_null - q) - kd_null dq), +-tau_max),
 * N = I - J^T (J J^T + damping^2 I)^-1 J. J is 6 x n row-major (rows: linear, angular).
 * Returns 0, or -1 if n is not in 1..MH_MAX_ARM, -2 if J J^T + damping^2 I is not positive definite,
 * -5 if a torque is NaN or inf (tau is then partly written; the caller must not use it). */
int mh_wrench_to_torque(int n, const double* J, const double F[6], const double* bias,
                        const double* q, const double* dq, const double* posture, double damping,
                        double* tau);

/* The 1 kHz loop: n_substeps times { mj_step1; law; d->ctrl[0:n_arm] = tau; mj_step2 }.
 * mode 0 = impedance (spring-damper to target + wrench_ff), 1 = wrench (wrench_ff only).
 * out_wrench (6) and out_tau (n_arm) receive the last tick's command.
 * Returns 0, or a negative code (bad n_arm, site or mode; see mh_wrench_to_torque) before
 * stepping, or as soon as a tick fails. */
int mh_run(const mjModel* m, mjData* d, int site, int n_arm, int mode, int n_substeps,
           const double* gains, const double* posture, const double* target,
           const double* wrench_ff, double* out_wrench, double* out_tau);

/* K arms in one loop: n_substeps times { mj_step1; each arm's law, writing its own actuators;
 * mj_step2 }. arms[5 K] = per arm (site, first dof, first actuator, n, mode); the other buffers
 * hold the arms one after the other (gains 20, target 7, wrench_ff 6, out_wrench 6 per arm;
 * posture 4 n and out_tau n per arm). An arm's qpos addresses must equal its dof addresses.
 * Returns 0, or a negative code (as mh_run; -6 for K outside 1..MH_MAX_ARMS or an arm's dofs or
 * actuators outside the model) before stepping, or as soon as a tick fails. */
int mh_run_arms(const mjModel* m, mjData* d, int K, const int* arms, int n_substeps,
                const double* gains, const double* posture, const double* target,
                const double* wrench_ff, double* out_wrench, double* out_tau);

#endif
