"""minihil's RLPD update against Stable-Baselines3's SAC update, timed interleaved in one run.

The comparable configuration (issue 13): 2 critics of 256x256, one critic step and one actor step
per update (critic:actor ratio 1), batch 256, obs 40, action 3. minihil's is
``bench_rlpd.py``'s "2 critics, ratio 1" (LayerNorm + tanh critics, as RLPD); SB3's is
``SAC("MlpPolicy", net_arch=[256, 256]).train(gradient_steps=1, batch_size=256)`` (ReLU critics
without LayerNorm, its entropy-coefficient step and Polyak update included) on a replay buffer of
random transitions. Both run on the threads given by ``--threads`` (minihil's train uses 1).
stable-baselines3 and torch are installed for this benchmark only, never as minihil's
dependencies::

    pip install torch==2.13.0 stable-baselines3
    python benchmarks/bench_sb3.py [--iters 60] [--threads 1] [--seed 0]
"""
import argparse
import os
import sys
import time

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--iters", type=int, default=60)
parser.add_argument("--threads", type=int, default=1)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "MINIHIL_THREADS"):
    os.environ[_var] = str(args.threads)

import numpy as np  # noqa: E402

try:
    import gymnasium  # noqa: E402
    import torch  # noqa: E402
    from stable_baselines3 import SAC  # noqa: E402
except ImportError as e:
    sys.exit(f"bench_sb3 needs torch and stable-baselines3 ({e}): pip install torch==2.13.0 stable-baselines3")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_rlpd import _state_case  # noqa: E402  (minihil's agent and batch, as bench_rlpd times them)

from minihil import rlpd  # noqa: E402

D, A, B = 40, 3, 256
torch.set_num_threads(args.threads)
rng = np.random.default_rng(args.seed)
agent, batch, _ = _state_case(rlpd.RLPDConfig(num_qs=2, critic_actor_ratio=1), D, A, rng)


class Box(gymnasium.Env):
    """An env with the benchmark's spaces; SB3 only needs them to build its networks."""
    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (D,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (A,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(D, np.float32), {}

    def step(self, action):
        return np.zeros(D, np.float32), 0.0, False, False, {}


sac = SAC("MlpPolicy", Box(), policy_kwargs=dict(net_arch=[256, 256]), batch_size=B,
          buffer_size=10_000, learning_starts=0, seed=args.seed, device="cpu", verbose=0)
for _ in range(2_000):  # random transitions in SB3's own buffer
    o, o2 = rng.standard_normal(D).astype(np.float32), rng.standard_normal(D).astype(np.float32)
    sac.replay_buffer.add(o[None], o2[None], rng.uniform(-1, 1, (1, A)).astype(np.float32),
                          np.array([float(rng.random() < 0.1)]), np.array([False]), [{}])
sac._setup_learn(total_timesteps=1)  # (sets the logger and the progress SB3's train() reads)

runs = {"minihil": lambda: agent.update(batch), "sb3": lambda: sac.train(gradient_steps=1, batch_size=B)}
times = {k: [] for k in runs}
for fn in runs.values():  # warm-up
    for _ in range(5):
        fn()
load0 = os.getloadavg()
for _ in range(args.iters):  # interleaved: both see the same machine
    for name, fn in runs.items():
        t = time.perf_counter()
        fn()
        times[name].append(time.perf_counter() - t)
med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
print(f"threads {args.threads}, seed {args.seed}, {args.iters} interleaved updates each, "
      f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}, "
      f"torch {torch.__version__}")
for name in runs:
    print(f"{name:8s} update {med[name]:7.2f} ms (median of {args.iters})")
print(f"minihil/sb3 time ratio: {med['minihil'] / med['sb3']:.2f}")
