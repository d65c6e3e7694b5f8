# %% [markdown]
# # Tutorial 02: the robot -- controllers, frames, and the two tasks
#
# HIL-SERL's results depend on the robot layer as much as on RL (paper Section 3.3 and the
# appendix "Robot Controller and Proprioceptive Information Representation"):
#
# 1. a **1 kHz impedance controller with reference limiting** keeps contact safe, whatever the
#    10 Hz policy asks for;
# 2. a **feedforward wrench controller** drives the dynamic tasks;
# 3. the policy sees **ego-centric** proprioception (its pose relative to where the episode
#    started) and acts with **twists in its own end-effector frame**, mapped to the base frame
#    with the adjoint.
#
# We look at each, then watch the scripted expert do one episode of each task (`flip`: toss an
# object over in a pan; `insert`: a RAM-stick-like peg into a slot with 1 mm clearance) and save
# GIFs. The code is in `minihil/controller.py` (+ `controller.c`), `minihil/se3.py`,
# `minihil/env.py` and `minihil/human.py`. It takes a few seconds (2 s, 16 Dec 2026, 2 cores).

# %%
import os
import time

import numpy as np

import minihil.env as E  # first: headless rendering is chosen before mujoco is imported
import mujoco
from PIL import Image

from minihil import controller, human, se3

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## 1. The impedance law and its bound
#
#     F = -kp * clip(e, -delta, delta) - kd * clip(de, -2 delta f, 2 delta f) + F_ff,   e = pose - reference
#
# Without the clip, a reference 10 cm inside a table would push with kp * 0.1 = 100 N. With it the
# spring never pushes harder than kp * delta, however far away the reference is; the paper bounds
# the whole law by |F| <= kp * delta + 2 * kd * delta * f (f = 1 kHz). (The paper's de is the rate
# of the clipped error, at most 2 delta f; minihil measures the velocity, so it clips de to that
# too -- a clip of its own that only binds at impacts.) Let us jump the reference by more and more,
# with the arm at rest (de = 0).

# %%
p = controller.ControllerParams()
kp = np.r_[np.full(3, p.kp_pos), np.full(3, p.kp_rot)]
kd = np.r_[np.full(3, p.kd_pos), np.full(3, p.kd_rot)]
delta = np.r_[np.full(3, p.delta_pos), np.full(3, p.delta_rot)]
print(f"kp = {p.kp_pos} N/m, delta = {p.delta_pos} m, so the spring's bound is {p.kp_pos * p.delta_pos:.1f} N")
for jump in (0.001, 0.005, 0.01, 0.05, 0.2):
    e = np.array([0.0, 0.0, jump, 0.0, 0.0, 0.0])   # measured - reference: reference 'jump' below
    F = controller.impedance_wrench(e, np.zeros(6), kp, kd, delta, 1000.0)
    print(f"reference jump {100 * jump:5.1f} cm  ->  F_z = {F[2]:7.2f} N")
bound = p.kp_pos * p.delta_pos + 2 * p.kd_pos * p.delta_pos * 1000.0
print(f"paper's bound with damping: {bound:.0f} N")
# Expected: F_z grows as -1000 * jump up to 1 cm, then stays at -10.00 N.

# %% [markdown]
# The same in simulation: hold the insert task's peg over the slot block and command a reference
# 5 cm *inside* the block. The wrist force/torque sensor reads the contact force once it lands.

# %%
env = E.make("insert")
env.reset(seed=0)
pos, R = env.tcp_pose_world()
beside = np.array(E.SLOT_POS) + [0.0, 0.012, 0.005]          # above the wall next to the opening
env.controller.set_impedance_target(beside, se3.mat_to_quat(R))
env.controller.run(500)
env.controller.set_impedance_target(beside - [0.0, 0.0, 0.05], se3.mat_to_quat(R))
for ms, ticks in ((100, 100), (200, 100), (500, 300)):   # 1 tick = 1 ms
    env.controller.run(ticks)
    mujoco.mj_forward(env.model, env.data)
    f = env._raw_ft()[:3] - env._ft_bias[:3]
    print(f"after {ms} ms: |wrist force| = {np.linalg.norm(f):5.2f} N, "
          f"tip {1000 * (env.tcp_pose_world()[0][2] - E.SLOT_POS[2]):5.2f} mm above the block top")
# Expected: about 10 N (kp * delta), and the tip stays at the block top (0 mm), not inside.

# %% [markdown]
# ## 2. Frames: ego-centric pose and the adjoint
#
# **Ego-centric pose.** At reset the env stores the end-effector frame T_b0. Every step the
# policy sees T_b0^-1 T_bt (`obs["tcp_pose"]`: position, then a quaternion w-x-y-z with w >= 0),
# so "2 cm to my right" looks the same wherever the episode starts (the insert start is
# randomised by +-2 cm, +-3 deg).

# %%
obs, _ = env.reset(seed=1)
print("tcp_pose at reset:", obs["tcp_pose"])          # expected: [0 0 0 1 0 0 0]
T_b0 = se3.pose_to_matrix(*env.controller.site_pose())
for _ in range(3):
    obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))   # +x of the tcp frame, 1 cm/step
T_bt = se3.pose_to_matrix(*env.controller.site_pose())
print("tcp_pose after 3 steps of +x:", obs["tcp_pose"])
print("se3.relative_transform position:", se3.relative_transform(T_b0, T_bt)[:3, 3])
print("the same motion in the world frame:", T_bt[:3, 3] - T_b0[:3, 3])
# Expected: about +2.5 cm along x in the tcp frame, which is -x in the world (the tool points down).

# %% [markdown]
# **Adjoint.** A twist V_b = (v, w) in the end-effector frame {b} is the same motion as the
# base-frame twist V_s = [Ad_T] V_b with
#
#     [Ad_T] = [[R, [p] R],
#               [0,     R]]      for (v, w)-ordered twists (T = T_sb = (R, p)).
#
# The paper writes [[R, 0], [[p] R, R]]: that is the same map for twists ordered (w, v); using it
# on (v, w) twists is a bug found in another implementation. Check it: turn the tool about its own
# axis (a pure body rotation). The tool tip does not move, yet v_s is not zero -- v_s is the
# velocity of the body point that sits at the base origin.

# %%
V_b = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])       # 0.5 rad/s about the tool axis
V_s = se3.adjoint(T_bt) @ V_b
print("V_s = Ad V_b =", V_s)
dt = 0.1
after_body = se3.integrate_body_twist(T_bt, V_b, dt)   # T exp([V_b] dt)
after_base = se3.twist_exp(V_s, dt) @ T_bt             # exp([V_s] dt) T
print("tip moved by (m):", after_body[:3, 3] - T_bt[:3, 3])
print("max |difference| of the two integrations:", np.abs(after_body - after_base).max())
# Expected: the tip moves by ~0, and the two integrations agree to ~1e-16.

# %% [markdown]
# The insert env integrates its action exactly this way into the impedance reference, then the
# controller tracks it. The flip env instead sends the action as a feedforward wrench (F_x, F_z,
# tau_y) in the pan's frame, rotated to the world frame: (R f, R tau). A weak spring (100 N/m)
# brings the pan home between tosses; the toss itself (up to 60 N) dominates it.
#
# ## 3. One scripted episode of each task, as GIFs
#
# The scripted "human" reads privileged state (`env.expert_state()`, never shown to policies) and
# is imperfect on purpose: it hesitates, and misjudges by a millimetre or throws a little too hard.

# %%
for task in E.TASKS:
    env = E.make(task)
    expert = human.make_expert(task, rng=np.random.default_rng(0))
    obs, _ = env.reset(seed=3 if task == "flip" else 0)
    expert.reset()
    frames = [env.render(160, 120) if QUICK else env.render()]
    t0 = time.perf_counter()
    for t in range(env.max_steps):
        obs, reward, terminated, truncated, info = env.step(expert.act(env, obs))
        frames.append(env.render(160, 120) if QUICK else env.render())
        if terminated or truncated:
            break
    path = os.path.join(OUT, f"02_{task}.gif")
    Image.fromarray(frames[0]).save(path, save_all=True, duration=100, loop=0,
                                    append_images=[Image.fromarray(f) for f in frames[1:]])
    print(f"{task}: success={info['success']} after {t + 1} steps ({(t + 1) * env.dt:.1f} s of robot "
          f"time, {time.perf_counter() - t0:.2f} s wall with rendering) -> {path}")
    env.close()
# Expected: both succeed (flip in ~1-2 s of robot time, insert in ~3-5 s).

# %% [markdown]
# ## Questions
#
# 1. Section 1: with kd = 60 N s/m and delta = 1 cm, the paper's bound is 1210 N, far above what
#    we measured. Which term makes it so loose, and when could that term reach its bound?
# 2. Swap the adjoint's blocks to the paper's (w, v) form and apply it to our (v, w) twist above.
#    What does the "pure rotation" now do to the tool tip?
# 3. The flip task's wrench is open loop: the policy must learn what a 60 N toss does. Why is an
#    impedance controller the wrong choice for a toss? (Hint: what does it do when the pan leaves
#    the reference?)
# 4. Run `python benchmarks/bench_env.py`: how much of a step is the physics, and how much is
#    minihil? What would a Python loop around 100 substeps cost instead?
