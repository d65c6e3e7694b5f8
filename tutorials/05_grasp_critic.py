# %% [markdown]
# # Tutorial 05: the grasp critic (HIL-SERL Section 3.3, Eq. 3)
#
# A gripper's action is discrete: open, stay, or close. HIL-SERL does not squeeze it into RLPD's
# Gaussian policy; it solves a *second* MDP on the same observations, with DQN: a critic with one
# Q-value per discrete action, a target network, and the argmax for acting. The robot gets the
# concatenation: RLPD's 6-D twist, then the grasp critic's gripper command.
#
# This tutorial walks through
#
# 1. the discrete action set: 3 actions for one gripper, the product 3^2 = 9 for two;
# 2. Eq. (3) by hand on a batch of three transitions;
# 3. why *double* DQN: the max of noisy estimates is biased upwards;
# 4. the gripper penalty, paid only on real toggles and only by the grasp critic;
# 5. one update of the combined agent, and a short run on `pick_insert`.
#
# The code is in `minihil/dqn.py` (the equations and the agent) and `minihil/pick_insert.py` (the
# gripper and the task). It takes about a minute on a 2-core laptop (43 s, 16 Dec 2026, at load 2;
# 65 s earlier at load 1 on older code); MINIHIL_QUICK=1 shrinks the run to a few seconds.

# %%
import json
import os
import subprocess
import sys

import numpy as np

import minihil  # noqa: F401  (headless defaults; import before anything that renders)
from minihil import dqn, rlpd

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)
rng = np.random.default_rng(0)  # the only source of randomness in this tutorial
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## 1. The discrete action set
#
# One gripper: index 0 = open, 1 = stay, 2 = close; the env receives -1, 0, +1 in its last action
# entry (and thresholds it at +-0.5, so a continuous policy can drive the same env). Two grippers:
# every pair, 9 joint actions, the first gripper the most significant digit in base 3.

# %%
pairs = dqn.index_to_gripper_actions(np.arange(9), n_grippers=2)
for k, (g1, g2) in enumerate(pairs):
    print(k, dqn.GRIPPER_ACTIONS[g1], dqn.GRIPPER_ACTIONS[g2], dqn.index_to_commands(np.array(k), 2))
assert dqn.gripper_actions_to_index(pairs).tolist() == list(range(9))   # and back
print("the env's entry 0.7 is index", dqn.commands_to_index(np.array([0.7])), "(close)")

# %% [markdown]
# ## 2. Eq. (3) by hand
#
#     L(theta) = E[ (r + gamma * Q_theta'(s', argmax_a' Q_theta(s', a')) - Q_theta(s, a))^2 ]
#
# The *online* network theta picks the next action, the *target* network theta' (a Polyak average
# of theta) values it. `mask` is 0 only on a true termination; a time limit bootstraps.
# Three transitions, K = 3 actions; in the first two rows the two networks disagree on the argmax.

# %%
reward = np.array([0.0, 1.0, 0.0])
mask = np.array([1.0, 0.0, 1.0])        # row 1 ended the episode (success): no bootstrap
q_online = np.array([[0.2, 0.5, 0.1],   # online argmax: 1
                     [0.9, 0.1, 0.0],   # online argmax: 0
                     [0.0, 0.1, 0.3]])  # online argmax: 2
q_target = np.array([[0.6, 0.3, 0.2],   # target argmax: 0
                     [0.1, 0.8, 0.0],   # target argmax: 1
                     [0.0, 0.1, 0.4]])  # target argmax: 2
gamma = 0.98
by_hand = np.array([0.0 + gamma * 1 * q_target[0, 1],      # argmax online = 1, valued by target: 0.3
                    1.0 + gamma * 0 * q_target[1, 0],      # terminal: the reward alone
                    0.0 + gamma * 1 * q_target[2, 2]])     # both agree: 0.4
y = dqn.dqn_target(reward, mask, q_online, q_target, gamma, double=True)
print("double DQN target:", y, " by hand:", by_hand)
assert np.allclose(y, by_hand)
y_plain = dqn.dqn_target(reward, mask, q_online, q_target, gamma, double=False)
print("plain DQN target: ", y_plain, " (max over the target network: 0.6 in row 0)")
# Expected: double [0.294 1. 0.392], plain [0.588 1. 0.392]

# %% [markdown]
# The loss then regresses Q_theta(s, a) of the *executed* action onto y (a gather, then a mean
# squared error). Its gradient is checked against finite differences in tests/test_dqn.py.

# %%
from minihil import nn  # noqa: E402
q_now = nn.Tensor(np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5], [0.0, 0.0, 0.0]]), requires_grad=True)
loss = dqn.dqn_loss(q_now, np.array([2, 0, 1]), y)
loss.backward()
print("loss", float(loss.data), "(by hand:", np.mean((np.array([0.3, 0.5, 0.0]) - y) ** 2), ")")
print("dL/dQ (only the executed actions get a gradient):\n", q_now.grad)

# %% [markdown]
# ## 3. Why double DQN
#
# Suppose every action is truly worth 0 but each network's estimate carries independent noise of
# std 0.1. Plain DQN takes the max of noisy numbers: its expectation is above 0 (for 3 actions,
# about 0.85 std), and through bootstrapping the bias compounds over the horizon. Double DQN picks
# with one network's noise and values with the other's: an unbiased 0 on average.

# %%
n, K, sigma = 100_000, 3, 0.1
online = sigma * rng.standard_normal((n, K))
target = sigma * rng.standard_normal((n, K))
zeros, ones = np.zeros(n), np.ones(n)
bias_plain = dqn.dqn_target(zeros, ones, online, target, 1.0, double=False).mean()
bias_double = dqn.dqn_target(zeros, ones, online, target, 1.0, double=True).mean()
print(f"mean target, true value 0: plain {bias_plain:+.4f}, double {bias_double:+.4f}")
assert bias_plain > 0.07 and abs(bias_double) < 0.005
# Expected: plain about +0.085, double about 0.000

# %% [markdown]
# ## 4. The gripper penalty: only on real toggles, only for the grasp critic
#
# The paper adds "a small negative penalty for gripper actions" so that the critic does not
# chatter. It is paid when the executed command *changed* the gripper's state -- a close on a
# closed gripper, or stay, costs nothing -- and it enters the grasp critic's reward only; RLPD
# keeps the task's reward. The env says what the gripper did in `info["gripper_changed"]`, and
# the actor stores it with each transition.

# %%
from minihil import env as envs  # noqa: E402
env = envs.make("pick_insert")
env.reset(seed=0)
changed = []
for g in (1.0, 1.0, 0.0, -1.0, -1.0):                  # close, close, stay, open, open
    _, r, _, _, info = env.step(np.r_[np.zeros(6), g])
    changed.append(info["gripper_changed"])
print("gripper_changed:", changed)
assert changed == [True, False, False, True, False]
task_reward = np.zeros(5, np.float32)
print("grasp critic's reward:", dqn.grasp_reward(task_reward, changed, penalty=-0.02),
      " RLPD's reward:", task_reward)

# %% [markdown]
# ## 5. One update of the combined agent, then a short run
#
# `dqn.GraspAgent` holds RLPD (on the first 6 action entries) and the grasp critic (on the stored
# `grasp_action` column), on the same batch: RLPD's update, then one DQN step per RLPD critic step,
# each followed by the target's Polyak update with the critics' tau. The actor holds a
# `dqn.GraspPolicy`: RLPD's policy network plus a copy of the grasp critic.

# %%
D, A, B = 5, 6, 8
agent = dqn.GraspAgent(rlpd.RLPDAgent(D, A, rlpd.RLPDConfig(num_qs=2, hidden_dims=(16, 16), batch_size=B), rng),
                       dqn.GraspConfig(hidden_dims=(16, 16)), rng)
batch = dict(obs=rng.standard_normal((2 * B, D)).astype(np.float32),
             action=rng.uniform(-1, 1, (2 * B, A + 1)).astype(np.float32),
             reward=np.zeros(2 * B, np.float32), next_obs=rng.standard_normal((2 * B, D)).astype(np.float32),
             mask=np.ones(2 * B, np.float32), grasp_action=rng.integers(0, 3, 2 * B),
             gripper_changed=rng.random(2 * B) < 0.3)
stats = agent.update(batch)
print({k: round(v, 4) for k, v in stats.items() if k in ("loss/critic", "loss/grasp", "grasp/q_mean")})
print("action for one observation (twist, then the gripper):", agent.act(batch["obs"][:1], rng, True))

# %% [markdown]
# A short run of the whole system on `pick_insert` from state (the scripted human intervenes; the
# gripper is learnt by the grasp critic). The full budget is 50,000 transitions (the paper's); see
# README "Figures" for what has been measured. `--no-grasp-critic` runs the ablation: the gripper
# becomes a seventh continuous RLPD dimension.
#
# Expected result: 3,000 transitions are 6% of the budget, so the policy has not learnt the task:
# the training success of the progress lines stays about 0.05 (the scripted human's corrections
# finish a few episodes), and the evaluation gives 0.00 over 20 trials (seed 0, 39 s of training,
# 16 Dec 2026, load 2). The run shows the pieces working together (the grasp settings and the
# `loss/grasp` column), not a learnt policy; the README's full runs reach 0.74-1.00 on seeds 0-2.

# %%
steps = 150 if QUICK else 3000
run_dir = os.path.join(OUT, "pick_insert_run")
cmd = [sys.executable, "-m", "minihil.train", "--task", "pick_insert", "--obs", "state", "--steps", str(steps),
       "--demos", "2" if QUICK else "20", "--num-qs", "2", "--hidden", "32" if QUICK else "256",
       "--batch-size", "32" if QUICK else "256", "--eval-trials", "2" if QUICK else "20",
       "--learning-starts", "50", "--no-gif", "--out", run_dir, "--overwrite"]
print("$", " ".join(cmd[1:]))
subprocess.run(cmd, check=True)
with open(os.path.join(run_dir, "config.json")) as f:
    print("grasp critic settings:", json.load(f)["grasp"])
with open(os.path.join(run_dir, "eval.json")) as f:
    print("evaluation:", {k: v for k, v in json.load(f).items() if k in ("success_rate", "env_transitions")})

# %% [markdown]
# ## Questions
#
# 1. In section 2, change `q_online[0]` so that both networks agree in row 0. Which rows of the
#    plain and double targets are now equal, and why?
# 2. In section 3, raise K to 9 (two grippers). How does the plain target's bias change? What does
#    that suggest for a two-arm task?
# 3. Why must the penalty be paid only when the gripper's state changes? Think of a policy that
#    outputs "close" on every step of a carry.
# 4. By default the actor takes the grasp critic's plain argmax, as the official code does;
#    `--grasp-epsilon 0.1` explores epsilon-greedily instead. What happens to a carried part when
#    the random action is "open"? Where, then, does the grasp critic see its other actions?
