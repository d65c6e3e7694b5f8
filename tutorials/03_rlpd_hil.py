# %% [markdown]
# # Tutorial 03: RLPD with a human in the loop
#
# HIL-SERL's learner is RLPD (paper Section 3.1): soft actor-critic, plus three small changes that
# let it learn from 20 demonstrations -- an ensemble of 10 critics, a target that takes the
# minimum over a random *pair* of them, LayerNorm in the critics -- and batches drawn half from
# the demo buffer and half from the RL buffer. Section 3.4 adds the human: an intervention's
# transitions go to *both* buffers, the policy's own transitions to the RL buffer only.
#
# This tutorial walks through
#
# 1. Eq. (1), the critic target and loss, line by line on a batch of four transitions;
# 2. Eq. (2), the actor loss with the tanh-squashed Gaussian, and the temperature;
# 3. one `RLPDAgent.update`, and what it changes;
# 4. the replay buffers: shared frames, `next_obs` across an episode end, symmetric batches;
# 5. the routing of an intervention;
# 6. a short training run with `python -m minihil.train`, and its learning curves.
#
# The code is in `minihil/rlpd.py`, `minihil/buffers.py` and `minihil/hil.py`. Run this file as a
# plain script or cell by cell. It takes under a minute on a 2-core laptop (25 s, 16 Dec 2026, at
# load 2; several times that on a busy machine); MINIHIL_QUICK=1 shrinks the run to a few seconds.

# %%
import csv
import json
import os
import subprocess
import sys

import numpy as np

import minihil  # noqa: F401  (headless defaults; import before anything that renders)
from minihil import nn, rlpd
from minihil.buffers import ReplayBuffer, sample_symmetric
from minihil.spaces import Box

QUICK = os.environ.get("MINIHIL_QUICK") == "1"
OUT = os.environ.get("MINIHIL_TUTORIAL_OUT", "tutorial_out")
os.makedirs(OUT, exist_ok=True)
rng = np.random.default_rng(0)  # the only source of randomness in this tutorial
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## 1. Eq. (1): the critic target, line by line
#
#     L_Q(phi) = E[ (Q_phi(s, a) - y)^2 ],   y = r + gamma * mask * min_{k in K} Q_target_k(s', a'),
#     a' ~ pi(.|s'),  K = a random subset of 2 of the 10 target critics.
#
# Three details matter:
#
# * `a'` comes from the **current** policy. There is no target policy in SAC or RLPD.
# * `mask` is 0 only when the episode truly *terminated* (here: the task succeeded). At a
#   *time limit* the state still has a future, so `mask` stays 1 and the target bootstraps.
# * The min over a random pair (instead of over all 10) is RLPD's way to stay pessimistic enough
#   to avoid over-estimation without the heavy bias of a min over the whole ensemble.
#
# A small agent (4 critics, 16 hidden units) keeps the numbers readable; every rule is the same.

# %%
D, A, B = 3, 1, 4
config = rlpd.RLPDConfig(num_qs=4, num_min_qs=2, hidden_dims=(16, 16), discount=0.97,
                         batch_size=B, critic_actor_ratio=1)
agent = rlpd.RLPDAgent(D, A, config, np.random.default_rng(1))

batch = dict(obs=rng.standard_normal((B, D)).astype(np.float32),
             action=rng.uniform(-1, 1, (B, A)).astype(np.float32),
             reward=np.array([0.0, 0.0, 1.0, 0.0], np.float32),
             next_obs=rng.standard_normal((B, D)).astype(np.float32),
             # row 2 succeeded (terminated: mask 0); row 3 hit the time limit (mask stays 1)
             mask=np.array([1.0, 1.0, 0.0, 1.0], np.float32))

with nn.no_grad():                                            # targets build no graph
    s_next = nn.Tensor(batch["next_obs"])
    mean, log_std = agent._policy(s_next)                     # pi(.|s'), the CURRENT policy
    eps = rng.standard_normal((B, A)).astype(np.float32)
    a_next, logp_next = rlpd.tanh_gaussian(mean, log_std, eps)              # (B, A), (B,)
    q_target_all = agent._q(agent.target_critic, s_next, a_next).data       # (E, B)
members = rlpd.sample_min_subset(config.num_qs, config.num_min_qs, rng)     # e.g. [0 2]
q_min = q_target_all[members].min(axis=0)                                   # (B,)
y_by_hand = batch["reward"] + config.discount * batch["mask"] * q_min       # (B,)
y = rlpd.target_q(batch["reward"], batch["mask"], q_target_all[members], config.discount)

print("Q_target(s', a') of every target critic (rows) for every transition (columns):")
print(q_target_all)
print("subset K =", members, " min over K:", q_min)
print("y by hand:      ", y_by_hand)
print("rlpd.target_q:  ", y)
print("row 2 (terminated) is exactly its reward:", y[2] == batch["reward"][2])
assert np.allclose(y, y_by_hand, atol=1e-6)

# %% [markdown]
# Expected output: the two target rows agree; row 2 equals its reward 1.0 (no bootstrap after
# termination) while row 3 (time limit) still adds `0.97 * min Q`.
#
# The loss regresses *every* critic on the same `y`. Each critic has its own weights in every
# layer (another implementation secretly shared the last layer, which collapses the ensemble):

# %%
q = agent._q(agent.critic, nn.Tensor(batch["obs"]), nn.Tensor(batch["action"]))  # (E, B)
loss_q = rlpd.critic_loss(q, y)
print("Q(s, a) per critic:\n", q.data)
print(f"critic loss {loss_q.item():.5f} = mean of (Q - y)^2 = {np.mean((q.data - y) ** 2):.5f}")

# %% [markdown]
# ## 2. Eq. (2): the actor and the temperature
#
#     L_pi(theta) = E_s[ alpha * log pi(a|s) - mean_k Q_k(s, a) ],   a = tanh(mu + sigma * eps)
#
# The action is a differentiable function of the network's outputs (the reparameterisation
# trick), so the gradient of Q flows into the actor. tanh squashes the Gaussian into [-1, 1];
# the density changes by the Jacobian, `log pi(a) = log N(u) - sum log(1 - tanh(u)^2)`, and
# `log(1 - tanh(u)^2)` is computed as `2 (log 2 - u - softplus(-2u))`, which stays finite where
# tanh(u) has rounded to 1.

# %%
s = nn.Tensor(batch["obs"])
mean, log_std = agent._policy(s)
eps = rng.standard_normal((B, A)).astype(np.float32)
a, logp = rlpd.tanh_gaussian(mean, log_std, eps)
q_pi = agent._q(agent.critic, s, a)                                         # (E, B)
loss_pi = rlpd.actor_loss(q_pi, logp, agent.alpha)
by_hand = np.mean(agent.alpha * logp.data - q_pi.data.mean(axis=0))
print(f"actions {a.data.ravel()}, log pi {logp.data}")
print(f"actor loss {loss_pi.item():.6f}, by hand {by_hand:.6f}")

u = 20.0  # far in the tail: naive log(1 - tanh(u)^2) is log(0) in float32
with np.errstate(divide="ignore"):
    naive = np.log(np.float32(1) - np.tanh(np.float32(u)) ** 2)
stable = 2 * (np.log(2) - u - np.logaddexp(0, -2 * u))
print(f"log(1 - tanh(20)^2): naive {naive}, stable {stable:.3f}")

# %% [markdown]
# The temperature alpha weighs entropy against Q. It is tuned so that the policy's entropy
# tracks a target, -|A|/2 here: the loss `alpha * (H - target)` pushes alpha up while the entropy
# H is below the target and down while above. HIL-SERL starts at alpha = 0.01 (RLPD at 1.0): with
# a 0/1 reward the Q-values stay below 1 and a large alpha would drown them in entropy.
#
# Expected output: the actor loss equals the hand computation; the naive correction is `-inf`,
# the stable one about -38.6.

# %%
log_alpha = nn.Parameter(np.array([np.log(0.01)], np.float32))
for entropy in (-2.0, 1.0):  # below / above the target -0.5
    log_alpha.grad = None
    loss_t = rlpd.temperature_loss(log_alpha, np.full(B, -entropy), target_entropy=-0.5)
    loss_t.backward()
    print(f"entropy {entropy:+.1f}: d loss / d log(alpha) = {log_alpha.grad[0]:+.4f} -> alpha goes "
          f"{'up' if log_alpha.grad[0] < 0 else 'down'}")

# %% [markdown]
# ## 3. One update
#
# `agent.update(batch)` runs `critic_actor_ratio` critic steps (HIL-SERL's code uses 2 per actor
# step), each followed by a Polyak update `target <- 0.995 target + 0.005 critic`, then one actor
# and one temperature step. It returns flat metrics, and refuses (before touching any weight) a
# step whose loss is NaN or inf, so the loop can keep its last good checkpoint.

# %%
target_before = agent.target_critic.layers[-1].W.data.copy()
critic_before = agent.critic.layers[-1].W.data.copy()
metrics = agent.update(batch)
for k, v in metrics.items():
    print(f"  {k:18s} {v:+.5f}")
moved_critic = np.abs(agent.critic.layers[-1].W.data - critic_before).max()
moved_target = np.abs(agent.target_critic.layers[-1].W.data - target_before).max()
print(f"largest change: critic {moved_critic:.2e}, target {moved_target:.2e} (tau = {config.tau})")

# %% [markdown]
# Expected output: the target critic moved far less than the critic (about tau times as much).
#
# ## 4. The buffers
#
# Both buffers are `ReplayBuffer`s. Observations are dicts; each key has its own preallocated
# array in the space's dtype, so camera images stay `uint8` (one implementation stored them as
# float32: hundreds of KB per transition). Within an episode the next observation of step t is
# the observation of step t+1, so the buffer keeps each *frame* once and two indices per
# transition.

# %%
space = {"tcp_pose": Box((3,), np.float32, -1, 1), "wrist": Box((32, 32, 3), np.uint8, 0, 255)}


def obs_at(t):
    return {"tcp_pose": np.full(3, t, np.float32), "wrist": np.full((32, 32, 3), t, np.uint8)}


demo, rl = ReplayBuffer(1000, space, A), ReplayBuffer(1000, space, A)
for t in range(5):  # a 5-step demo that succeeds at the end: terminated, mask 0
    demo.add(obs_at(t), [0.1], float(t == 4), obs_at(t + 1), mask=float(t != 4), done=float(t == 4))
for t in range(10, 13):  # an RL episode cut by the time limit: mask stays 1, done = 1
    rl.add(obs_at(t), [0.0], 0.0, obs_at(t + 1), mask=1.0, done=float(t == 12))
for t in range(20, 22):  # the next RL episode
    rl.add(obs_at(t), [0.0], 0.0, obs_at(t + 1), mask=1.0, done=0.0)

stored = rl.transitions()
print("RL obs ids     ", stored["obs"]["tcp_pose"][:, 0])
print("RL next_obs ids", stored["next_obs"]["tcp_pose"][:, 0], "(the time-limit step keeps its own next obs: 13)")
print("RL mask", stored["mask"], "done", stored["done"])
print(f"bytes per transition {rl.nbytes_per_transition:.0f}; one obs is "
      f"{12 + 32 * 32 * 3} B, so storing obs and next_obs would take {2 * (12 + 32 * 32 * 3)} B")

batch = sample_symmetric(demo, rl, 8, rng)
print("from_demo:", batch["from_demo"].astype(int), " demo rows:", int(batch["from_demo"].sum()), "of 8")

# %% [markdown]
# Expected output: next_obs ids are obs + 1 everywhere, across the end of the first RL episode;
# about 1.25 frames per transition instead of 2; exactly 4 of the 8 rows come from the demos.
#
# ## 5. Routing an intervention (Section 3.4)
#
# The actor sends each transition with a flag `intervened`: True when the human's action was the
# one executed (and stored). `minihil.hil.route_transition` names the buffers it goes to.

# %%
from minihil.hil import route_batch, route_transition  # noqa: E402

T = 6
intervened = np.array([False, False, True, True, True, False])  # the human took over steps 2-4
episode = dict(obs={k: np.stack([obs_at(100 + t)[k] for t in range(T)]) for k in space},
               next_obs={k: np.stack([obs_at(101 + t)[k] for t in range(T)]) for k in space},
               action=np.zeros((T, A), np.float32), reward=np.zeros(T, np.float32),
               mask=np.ones(T, np.float32), done=np.zeros(T, np.float32), intervened=intervened)
for t in range(T):
    print(f"step {t}: {'human ' if intervened[t] else 'policy'} -> {route_transition(None, intervened[t])}")
before = {"demo": len(demo), "rl": len(rl)}
added = route_batch(episode, {"demo": demo, "rl": rl})
print("added:", added, "| demo", before["demo"], "->", len(demo), "| rl", before["rl"], "->", len(rl))

# %% [markdown]
# Expected output: 3 transitions to the demo buffer, all 6 to the RL buffer.
#
# Question: the paper warns against long interventions that carry the robot all the way to
# success (they inflate Q early in training). Looking at Eq. (1), why would a demo buffer full of
# successes reached "by the human" raise the critics' values at states the policy itself cannot
# yet leave?
#
# ## 6. A short training run
#
# `python -m minihil.train` puts the pieces together: demonstrations from the scripted expert,
# the actor with the scripted human, the learner with RLPD and symmetric batches, evaluation on
# unseen seeds. Here: the insertion task from state observations, with a small budget (the paper
# budget is 32,000 transitions; see the README for full runs and their figures).

# %%
run_dir = os.path.abspath(os.path.join(OUT, "rlpd_insert_run"))
if QUICK:  # seconds: tiny networks, a few hundred steps, 2 evaluation episodes
    args = ["--steps", "300", "--demos", "2", "--eval-trials", "2", "--num-qs", "2", "--hidden", "32",
            "--batch-size", "32", "--log-every", "100", "--no-gif"]
else:      # under a minute on 2 cores with train's default (--preset laptop: 2 critics of 256x256, 0.5 updates per transition)
    args = ["--steps", "3000", "--eval-trials", "20", "--log-every", "500"]
cmd = [sys.executable, "-m", "minihil.train", "--task", "insert", "--obs", "state", "--seed", "0",
       "--out", run_dir, "--overwrite", *args]  # --overwrite: a rerun replaces the tutorial's own run
print(" ".join(cmd[1:]), flush=True)
# The run prints its own progress lines (with an ETA) as it goes; nothing is captured here.
result = subprocess.run(cmd)
if result.returncode != 0:
    raise SystemExit(f"training failed with exit code {result.returncode} (its messages are above)")

with open(os.path.join(run_dir, "eval.json")) as f:
    summary = json.load(f)
with open(os.path.join(run_dir, "metrics.csv")) as f:
    rows = list(csv.DictReader(f))
print(f"{len(rows)} training episodes; columns: {', '.join(rows[0]) if rows else '-'}")
print(f"evaluation: success rate {summary['success_rate']:.2f} over {summary['eval_trials']} trials, "
      f"{summary['env_transitions']} online transitions")
print("learning curves:", os.path.join(run_dir, "learning_curves.png"))

# %% [markdown]
# Expected output: a progress line per `log-every` steps and a `learning_curves.png` with the
# running success rate, cycle time and intervention rate. With MINIHIL_QUICK=1 the policy has had
# a few hundred updates and will rarely succeed. Without MINIHIL_QUICK, 3,000 transitions (a
# tenth of the paper's budget, half of train's default) take under a minute and evaluate at
# 0.9-1.0 (seed 0: 1.00 over 20 trials, 24 s of training, 16 Dec 2026 at load 2; 0.90 earlier
# that day at load 30 with 257 s); the 20-episode training success passes 0.5 after 2,000-2,500
# transitions. The default 6,000 reach 0.99-1.00 on seeds 0-2 (README "Defaults").
#
# Questions for the reader:
#
# 1. Run the same command with `--num-qs 10 --num-min-qs 10` (the min over all ten critics) and
#    with `--num-qs 10` (a random pair, RLPD's). What happens to `q/mean` in the progress lines
#    early in training, and why does RLPD prefer a random pair?
# 2. Run the same budget with `--human none`. How do the intervention-rate and success curves
#    change?
# 3. `critic_actor_ratio` trades compute for sample efficiency. Time one `agent.update` at ratio
#    1 and 2 (`benchmarks/bench_rlpd.py`): which part of the update dominates?
