"""Time one RLPD-sized critic update and one actor update of minihil.nn, next to PyTorch.

    python benchmarks/bench_nn.py [--iters 1] [--rounds 60] [--seed 0] [--threads N]

Networks (the RLPD / HIL-SERL state-based sizes):
- critic: an ensemble of 10 independent critics, Q(s, a) = MLP(concat(s, a)), input 64 + 6,
  two hidden layers of 256, each Linear -> LayerNorm -> tanh, output 1. Batch 256. Loss: mean
  squared error against a fixed target y (the target is computed without a graph and is not
  part of the timed update, in both frameworks alike). Adam (lr 3e-4) on the critic.
- actor: MLP(s) 64 -> 256 -> 256 (LayerNorm, tanh) -> mean and log-std (6 each), a tanh-squashed
  Gaussian sample a = tanh(mu + std * noise), loss = mean(alpha * log pi(a|s) - mean_k Q_k(s, a)),
  backward through the critic ensemble into the action; Adam on the actor only. The critic's
  parameters are frozen (requires_grad off) during the actor loss in both frameworks, as
  minihil/rlpd.py does, so neither computes critic weight gradients it would throw away.

Both frameworks start from the same weights and the same noise; the first losses are compared to
check that they compute the same thing. Timings: warm-up, then `rounds` rounds that alternate
NumPy and PyTorch (`iters` updates each, so both see the same load on a shared machine), and the
median over all updates; also the median over rounds of each round's own ratio. Both run on the same
number of threads (NumPy's BLAS pool, read with threadpoolctl; torch.set_num_threads to match).
The last line is `numpy/torch time ratio: X.XX` for critic + actor update time; the line
before gives the same ratio of process CPU times, which a loaded machine disturbs far less (with
--threads 1 it is each framework's own work).
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from minihil import nn  # noqa: E402

E, OBS, ACT, HID, BATCH = 10, 64, 6, 256, 256
LR, ALPHA, LOG_STD_MIN, LOG_STD_MAX = 3e-4, 0.01, -10.0, 2.0


# ----------------------------------------------------------------------------------- NumPy side

class NumpySAC:
    def __init__(self, rng):
        self.critic = nn.EnsembleMLP(E, [OBS + ACT, HID, HID, 1], rng, activation="tanh")
        self.actor = nn.MLP([OBS, HID, HID, 2 * ACT], rng, activation="tanh")
        self.critic_opt = nn.Adam(self.critic.parameters(), lr=LR)
        self.actor_opt = nn.Adam(self.actor.parameters(), lr=LR)

    def critic_update(self, obs, act, y):
        self.critic_opt.zero_grad()
        q = self.critic(nn.concat([obs, act], axis=-1))  # (E, B, 1)
        loss = nn.square(q - y).mean()
        loss.backward()
        self.critic_opt.step()
        return loss.item()

    def actor_update(self, obs, noise):
        self.actor_opt.zero_grad()
        out = self.actor(obs)  # (B, 2 * ACT)
        mu, log_std = out[:, :ACT], out[:, ACT:]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (nn.tanh(log_std) + 1.0)
        u = mu + nn.exp(log_std) * noise  # (B, ACT)
        a = nn.tanh(u)
        logp = (-0.5 * noise ** 2 - 0.5 * np.log(2 * np.pi) - log_std
                - nn.log(1.0 - nn.square(a) + 1e-6)).sum(axis=-1)  # (B,)
        for p in self.critic.parameters():
            p.requires_grad = False
        q = self.critic(nn.concat([obs, a], axis=-1)).mean(axis=0)[:, 0]  # (B,)
        for p in self.critic.parameters():
            p.requires_grad = True
        loss = (ALPHA * logp - q).mean()
        loss.backward()
        self.actor_opt.step()
        return loss.item()


# ----------------------------------------------------------------------------------- torch side

def build_torch(np_sac, threads):
    import torch
    import torch.nn.functional as F
    torch.set_num_threads(threads)

    def params(module):
        return {k: torch.nn.Parameter(torch.tensor(p.data)) for k, p in module.named_parameters().items()}

    class TorchSAC:
        def __init__(self):
            self.c, self.a = params(np_sac.critic), params(np_sac.actor)
            self.critic_opt = torch.optim.Adam(list(self.c.values()), lr=LR)
            self.actor_opt = torch.optim.Adam(list(self.a.values()), lr=LR)

        @staticmethod
        def mlp(p, x, n_layers):
            for k in range(n_layers):
                W, b = p[f"layers.{k}.W"], p[f"layers.{k}.b"]
                x = (torch.matmul(x, W) + b) if W.dim() == 2 or x.dim() == 2 else torch.baddbmm(b, x, W)
                if k < n_layers - 1:
                    gamma, beta = p[f"norms.{k}.gamma"], p[f"norms.{k}.beta"]
                    if gamma.dim() == 1:
                        x = F.layer_norm(x, (x.shape[-1],), gamma, beta)
                    else:  # per-member scale and shift (E, 1, D)
                        x = F.layer_norm(x, (x.shape[-1],)) * gamma + beta
                    x = torch.tanh(x)
            return x

        def critic_update(self, obs, act, y):
            self.critic_opt.zero_grad(set_to_none=True)
            q = self.mlp(self.c, torch.cat([obs, act], dim=-1), 3)
            loss = ((q - y) ** 2).mean()
            loss.backward()
            self.critic_opt.step()
            return loss.item()

        def actor_update(self, obs, noise):
            self.actor_opt.zero_grad(set_to_none=True)
            out = self.mlp(self.a, obs, 3)
            mu, log_std = out[:, :ACT], out[:, ACT:]
            log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1.0)
            a = torch.tanh(mu + log_std.exp() * noise)
            logp = (-0.5 * noise ** 2 - 0.5 * np.log(2 * np.pi) - log_std
                    - torch.log(1.0 - a ** 2 + 1e-6)).sum(-1)
            for p in self.c.values():
                p.requires_grad_(False)
            q = self.mlp(self.c, torch.cat([obs, a], dim=-1), 3).mean(0)[:, 0]
            for p in self.c.values():
                p.requires_grad_(True)
            loss = (ALPHA * logp - q).mean()
            loss.backward()
            self.actor_opt.step()
            return loss.item()
    return TorchSAC()


# ----------------------------------------------------------------------------------- timing

def blas_threads():
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    pools = [p for p in threadpool_info() if p["user_api"] == "blas"]
    return pools[0]["num_threads"] if pools else None


def nn_threads():
    from minihil import optim
    return optim.THREADS


CPU_TIMES = {}  # job -> process CPU times of its updates (filled by time_updates)


def time_updates(fn, n, key=None):
    """Wall times of n calls of fn; with a key, their process CPU times go to CPU_TIMES[key]."""
    times = []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t0)
        if key is not None:
            CPU_TIMES.setdefault(key, []).append(time.process_time() - c0)
    return times


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iters", type=int, default=1, help="updates per round and framework")
    parser.add_argument("--rounds", type=int, default=60, help="alternating rounds (NumPy, torch)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None,
                        help="threads for both frameworks (NumPy's BLAS via threadpoolctl, minihil's "
                             "elementwise threads, torch); default: NumPy's BLAS pool as it is")
    args = parser.parse_args()
    if args.threads is not None:
        from threadpoolctl import threadpool_limits
        from minihil import optim
        threadpool_limits(args.threads, user_api="blas")
        optim.THREADS = args.threads

    rng = np.random.default_rng(args.seed)
    obs = rng.standard_normal((BATCH, OBS)).astype(np.float32)
    act = rng.uniform(-1, 1, (BATCH, ACT)).astype(np.float32)
    y = rng.standard_normal((BATCH, 1)).astype(np.float32)
    noise = rng.standard_normal((BATCH, ACT)).astype(np.float32)
    sac = NumpySAC(rng)

    threads = blas_threads()
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"numpy {np.__version__}, BLAS threads: {threads if threads else 'unknown (no threadpoolctl)'}; "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE')}")
    print(f"critic: {E} x MLP[{OBS}+{ACT}, {HID}, {HID}, 1] LayerNorm+tanh, batch {BATCH}, Adam; "
          f"actor: MLP[{OBS}, {HID}, {HID}, 2x{ACT}] LayerNorm+tanh, tanh-Gaussian, Adam")

    np_obs, np_act, np_y, np_noise = (nn.Tensor(v) for v in (obs, act, y, noise))
    try:
        import torch
    except ImportError:
        torch = None
    ts = None
    if torch is not None:
        ts = build_torch(sac, threads or os.cpu_count())
        t_obs, t_act, t_y, t_noise = (torch.tensor(v) for v in (obs, act, y, noise))
        print(f"torch {torch.__version__}, threads: {torch.get_num_threads()}; "
          f"minihil elementwise threads: {nn_threads()}")
        lc_np, lc_t = sac.critic_update(np_obs, np_act, np_y), ts.critic_update(t_obs, t_act, t_y)
        la_np, la_t = sac.actor_update(np_obs, np_noise), ts.actor_update(t_obs, t_noise)
        print(f"same computation check: critic loss numpy {lc_np:.6f} torch {lc_t:.6f}; "
              f"actor loss numpy {la_np:.6f} torch {la_t:.6f}")

    def np_critic():
        sac.critic_update(np_obs, np_act, np_y)

    def np_actor():
        sac.actor_update(np_obs, np_noise)

    jobs = {("numpy", "critic"): np_critic, ("numpy", "actor"): np_actor}
    if ts is not None:
        jobs[("torch", "critic")] = lambda: ts.critic_update(t_obs, t_act, t_y)
        jobs[("torch", "actor")] = lambda: ts.actor_update(t_obs, t_noise)
    times = {k: [] for k in jobs}
    for fn in jobs.values():
        time_updates(fn, 5)  # warm-up
    for _ in range(args.rounds):
        for k, fn in jobs.items():
            times[k] += time_updates(fn, args.iters, key=k)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())} "
          f"(other work on the machine slows both frameworks; compare the ratio)")
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    for (fw, what), ms in med.items():
        print(f"{fw:5s} {what:6s} update: {ms:7.2f} ms (median of {len(times[(fw, what)])})")
    np_total = med[("numpy", "critic")] + med[("numpy", "actor")]
    if ts is None:
        print(f"numpy critic+actor: {np_total:.2f} ms; torch is not installed, no ratio")
        return
    t_total = med[("torch", "critic")] + med[("torch", "actor")]
    n = len(times[("numpy", "critic")])
    per_round = [(times[("numpy", "critic")][r] + times[("numpy", "actor")][r])
                 / (times[("torch", "critic")][r] + times[("torch", "actor")][r]) for r in range(n)]
    print(f"median of per-update paired ratios (critic+actor): {np.median(per_round):.2f}")
    print(f"critic ratio {med[('numpy', 'critic')] / med[('torch', 'critic')]:.2f}, "
          f"actor ratio {med[('numpy', 'actor')] / med[('torch', 'actor')]:.2f}")
    cpu = {k: 1e3 * float(np.median(v)) for k, v in CPU_TIMES.items()}
    np_cpu, t_cpu = (cpu[(fw, "critic")] + cpu[(fw, "actor")] for fw in ("numpy", "torch"))
    print(f"process CPU time per critic+actor update: numpy {np_cpu:.2f} ms, torch {t_cpu:.2f} ms, "
          f"ratio {np_cpu / t_cpu:.2f} (steadier than wall time on a loaded machine with --threads 1)")
    print(f"numpy/torch time ratio: {np_total / t_total:.2f}")


if __name__ == "__main__":
    main()
