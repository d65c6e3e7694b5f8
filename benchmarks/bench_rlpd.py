"""Time one RLPDAgent.update (critic_actor_ratio critic steps + one actor/temperature step).

    python benchmarks/bench_rlpd.py [--iters 20] [--obs-dim 40] [--act-dim 3] [--seed 0]

For each configuration it prints the median wall time of one ``update`` call, and -- measured in
the same run, interleaved -- the time of the bare NumPy matmuls that such an update cannot avoid
(the "BLAS floor": forward, weight-gradient and input-gradient GEMMs of the critics, the two
target critics, the actor). ``update / floor`` is then the cost of everything else: autodiff
bookkeeping, LayerNorm, tanh, Adam, Polyak. The machine is shared and noisy: read the ratio.
"cpu" is the process CPU time of one update summed over BLAS threads (at most 2x wall here);
"min" is the least disturbed of the timed updates, the best guess for an idle machine.

Configurations: the RLPD defaults (10 critics, ratio 2), the official HIL-SERL code's 2 critics,
then cheaper variants (ratio 1, hidden 128) for tight wall-clock budgets; batch 256.
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from minihil import rlpd  # noqa: E402


def _bmm(a, b):
    """Stacked matmul as one 2-D BLAS call per member (NumPy's stacked matmul can be slower)."""
    E = a.shape[0] if a.ndim == 3 else b.shape[0]
    return [np.matmul(a[e] if a.ndim == 3 else a, b[e] if b.ndim == 3 else b) for e in range(E)]


def floor_fn(cfg, D, A, rng):
    """A closure doing only the GEMMs of one update with plain NumPy (float32)."""
    E, H, B, M = cfg.num_qs, cfg.hidden_dims[0], cfg.batch_size, cfg.num_min_qs
    f32 = np.float32
    W1, W2, W3 = (rng.standard_normal(s).astype(f32) for s in ((E, D + A, H), (E, H, H), (E, H, 1)))
    x = rng.standard_normal((B, D + A)).astype(f32)
    h = rng.standard_normal((E, B, H)).astype(f32)
    g3 = rng.standard_normal((E, B, 1)).astype(f32)
    aW1, aW2, aW3 = (rng.standard_normal(s).astype(f32) for s in ((D, H), (H, H), (H, 2 * A)))
    s = rng.standard_normal((B, D)).astype(f32)
    hb = rng.standard_normal((B, H)).astype(f32)

    def critic_fwd(members=None):
        w1, w2, w3 = (W1, W2, W3) if members is None else (W1[members], W2[members], W3[members])
        return _bmm(np.stack(_bmm(np.stack(_bmm(x, w1)), w2)), w3)

    hT = np.swapaxes(h, 1, 2)
    W2T, W3T, W1T = (np.swapaxes(w, 1, 2) for w in (W2, W3, W1))

    def run():
        for _ in range(cfg.critic_actor_ratio):
            s @ aW1 @ aW2 @ aW3                       # pi(s') for a'
            critic_fwd(np.arange(M))                  # the target subset
            critic_fwd()                              # Q(s, a)
            _bmm(hT, g3)                              # dW3
            gh = np.stack(_bmm(g3, W3T))              # dh2
            _bmm(hT, gh)                              # dW2
            gh = np.stack(_bmm(gh, W2T))              # dh1
            _bmm(x.T, gh)                             # dW1
        s @ aW1 @ aW2 @ aW3                           # actor forward
        critic_fwd()                                  # Q(s, pi(s))
        gh = np.stack(_bmm(g3, W3T))                  # dQ/da back through the critics
        gh = np.stack(_bmm(gh, W2T))
        _bmm(gh, W1T)
        hb.T @ hb; hb @ aW2.T; s.T @ hb; hb.T @ hb[:, :2 * A]  # actor backward (dW and dh)
    return run


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--obs-dim", type=int, default=40)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    D, A = args.obs_dim, args.act_dim
    configs = {
        "RLPD default (10 critics, ratio 2)": rlpd.RLPDConfig(),
        "official HIL-SERL (2 critics, ratio 2)": rlpd.RLPDConfig(num_qs=2),
        "10 critics, ratio 1": rlpd.RLPDConfig(critic_actor_ratio=1),
        "2 critics, ratio 1": rlpd.RLPDConfig(num_qs=2, critic_actor_ratio=1),
        "2 critics, ratio 1, hidden 128": rlpd.RLPDConfig(num_qs=2, critic_actor_ratio=1, hidden_dims=(128, 128)),
        "10 critics, ratio 1, hidden 128": rlpd.RLPDConfig(critic_actor_ratio=1, hidden_dims=(128, 128)),
    }
    print(f"obs_dim {D}, act_dim {A}, batch 256, hidden 256x256 unless noted, seed {args.seed}, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    for name, cfg in configs.items():
        rng = np.random.default_rng(args.seed)
        agent = rlpd.RLPDAgent(D, A, cfg, rng)
        n = agent.rows_per_update
        batch = dict(obs=rng.standard_normal((n, D)).astype(np.float32),
                     action=rng.uniform(-1, 1, (n, A)).astype(np.float32),
                     reward=(rng.random(n) < 0.1).astype(np.float32),
                     next_obs=rng.standard_normal((n, D)).astype(np.float32),
                     mask=np.ones(n, np.float32))
        floor = floor_fn(cfg, D, A, rng)
        agent.update(batch)
        floor()
        t_update, t_floor, cpu_update = [], [], []
        for _ in range(args.iters):  # interleaved, so both see the same machine load
            t, c = time.perf_counter(), time.process_time()
            agent.update(batch)
            t_update.append(time.perf_counter() - t)
            cpu_update.append(time.process_time() - c)
            t = time.perf_counter()
            floor()
            t_floor.append(time.perf_counter() - t)
        u, f, c = (1e3 * np.median(x) for x in (t_update, t_floor, cpu_update))
        u_min, f_min = 1e3 * min(t_update), 1e3 * min(t_floor)
        print(f"{name:40s} update median {u:6.1f} ms, min {u_min:6.1f} ms (cpu {c:6.1f} ms)   "
              f"BLAS floor median {f:6.1f}, min {f_min:6.1f} ms   update/floor {u / f:4.2f}")


if __name__ == "__main__":
    main()
