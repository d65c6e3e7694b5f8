"""Time one RLPDAgent.update (critic_actor_ratio critic steps + one actor/temperature step).

    python benchmarks/bench_rlpd.py [--iters 20] [--blas-threads 1] [--with-plain] [--only NAME] [--beside-env]

For each configuration it prints the median wall time of one ``update`` call and -- measured in
the same run, interleaved, so that both see the same machine load -- the time of the bare NumPy
matrix products such an update cannot avoid (the "BLAS floor": forward, weight-gradient and
input-gradient GEMMs of the critics, the target critics' subset, the actor, and for the pixel
configuration the encoder's spatial embedding, bottleneck and proprio layers). ``update/floor``
is the cost of everything else. "cpu" is the process CPU time (user + system) of one call: with
one BLAS thread and MINIHIL_THREADS=1 it is the work itself, and on a loaded machine it is far
steadier than wall time, so the CPU ratio is the one to compare across runs.
``--with-plain`` also times, interleaved, the plain path: the NumPy references instead of the C
loops (MINIHIL_KERNELS=numpy) and unfused Linear -> LayerNorm -> tanh nodes. ``--blas-threads``
sets OPENBLAS_NUM_THREADS (and OMP/MKL) before NumPy loads; 1 is what ``minihil.train`` uses.
The load average before and after is printed: the machine is shared. ``--beside-env`` runs an
actor's work in a second process during the timing (flip from pixels with random actions, the
cameras and the backbone's codes, ``BESIDE_ENV`` below) and prints its steps/s at the end: what the
learner's update costs while an actor shares the machine, as with ``train --processes``.

Configurations: the RLPD defaults (10 critics, ratio 2), the official HIL-SERL code's 2 critics
(the pixel default), cheaper variants (ratio 1, hidden 128), and "pixels": 2 critics, ratio 2, a
PixelEncoder over two 16x16x32 code maps (wrist, side; cropped on every call) and 13 proprio
values, as ``python -m minihil.train --task flip`` trains it; batch 256 everywhere.

Profile of one update, fifth round (2026-12-16 16:08 UTC, load 4.9 from the lead's learning runs;
1 BLAS thread, MINIHIL_THREADS=1, obs 40, act 3; each part timed with time.thread_time around
every call of it, 3 x 30 updates; CPU times, the shares are what to read):
    2 critics, ratio 2 (13.1 ms): GEMMs 8.1 ms (62 %), the C LayerNorm forward 1.4 (11 %; 24
    member-layer passes) and backward 0.52 (4 %; 14), Adam with the target critics' Polyak step in
    its pass 0.36 and its finiteness check 0.11 (4 % together), and everything else -- Python
    bookkeeping and the small NumPy ops of the losses, the tanh-Gaussian, the target and the
    metrics -- about 2.6 ms (20 %). (Fourth round, 13:05 UTC at load 6: 17.6 ms, of which the
    LayerNorm forward 2.0, backward 0.9, Adam, check and Polyak 0.84, everything else 4.6.)
    10 critics, ratio 2 (41.1 ms): GEMMs 28.2 (68 %), LayerNorm forward 4.2 (10 %) and backward
    2.8 (7 %), Adam with Polyak 2.0 and its check 0.4 (6 %), the rest 3.5 (9 %).
    The same 2-critic update with 8-wide layers takes 1.97 ms in all (2.95 ms in the third
    round): the fixed Python cost. At 256-wide layers that cost about doubles, because the
    matrix products push the interpreter's own data out of the caches: tanh_gaussian and its
    backward on (256, 3) arrays take 88 us CPU alone, 125 us right after one (256, 256) GEMM and
    414 us after sixteen (8 MB touched) -- so each small node costs several times its cost in a
    small benchmark, and on a loaded machine (whose other processes share the L3) more.
    One C LayerNorm forward over a (256, 256) member-layer, alone in a C loop: 80 us with the
    first exp-based tanh, 61 us with the rational tanh of the fourth round, 49 us in the fifth
    (the tanh on |x|, two rows' sums at once), 34 us without activation; the backward 30 us (35
    with the critics' head) -- and about 1.3-1.7 times that inside an update.
    Graph: 36 nodes with a backward and 22 without per update (ratio 2); each critic, target
    critic and actor network is one node (fused.layer_norm_mlp), and the policy's pass over s'
    serves both critic steps. BLAS calls per update: 159 np.matmul with 10 critics and 47 with
    2 (the floor below makes 216 and 64: no matrix-vector products for the critics' 1-unit
    output, computed in the C LayerNorm pass, one policy pass over s' of 512 rows, and only 3 of
    43 input columns in the actor step's backward through the critics). 0 page faults
    (optim.retain_freed_memory).
    History: main at 130dc99 had 20,800 page faults and 37 ms of system time per 10-critic
    update and LayerNorm as 7 + 11 NumPy passes; the first round of issue 13 moved LayerNorm,
    Adam, Polyak and the pixel crop to C; the second fused each MLP into one node (162 instead of
    216 GEMM calls with 10 critics); the third cut Python calls per update from 4,195 to 3,081 (2
    critics; cProfile); the fourth made the tanh rational; the fifth is in README. The pixel
    update before the first round: np.take of the code crop 12 %,
    the uint8 -> float decode 11 %, the embedding's 32-channel small GEMMs ~15 %. See README,
    "Learner speed (issue 13)".
"""
import argparse
import os
import sys
import time


def _args():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--obs-dim", type=int, default=40)
    parser.add_argument("--act-dim", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--blas-threads", type=int, default=1, help="BLAS threads (minihil.train uses 1)")
    parser.add_argument("--with-plain", action="store_true", help="also time the plain path (NumPy, unfused)")
    parser.add_argument("--only", default=None, help="run only configurations whose name contains this")
    parser.add_argument("--beside-env", action="store_true",
                        help="time the updates while a second process steps and renders flip from pixels (an "
                             "actor's work: env, cameras, backbone codes) with random actions, as --processes runs them")
    return parser.parse_args()


ARGS = _args() if __name__ == "__main__" else None
if ARGS is not None:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = str(ARGS.blas_threads)

import numpy as np  # noqa: E402  (after the thread setting)

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from minihil import kernels, rlpd, vision  # noqa: E402
from minihil.spaces import Box  # noqa: E402


def _bmm(a, b):
    """Stacked matmul as one 2-D BLAS call per member (NumPy's stacked matmul can be slower)."""
    E = a.shape[0] if a.ndim == 3 else b.shape[0]
    return [np.matmul(a[e] if a.ndim == 3 else a, b[e] if b.ndim == 3 else b) for e in range(E)]


def floor_fn(cfg, D, A, rng, pixel=None):
    """A closure doing only the GEMMs of one update with plain NumPy (float32). pixel: None, or
    dict(cameras, C, P, F, bottleneck, proprio_in, proprio_dim) for the encoder's products."""
    E, H, B, M = cfg.num_qs, cfg.hidden_dims[0], cfg.batch_size, cfg.num_min_qs
    f32 = np.float32
    W1, W2, W3 = (rng.standard_normal(s).astype(f32) for s in ((E, D + A, H), (E, H, H), (E, H, 1)))
    x = rng.standard_normal((B, D + A)).astype(f32)
    h = rng.standard_normal((E, B, H)).astype(f32)
    g3 = rng.standard_normal((E, B, 1)).astype(f32)
    aW1, aW2, aW3 = (rng.standard_normal(s).astype(f32) for s in ((D, H), (H, H), (H, 2 * A)))
    s = rng.standard_normal((B, D)).astype(f32)
    hb = rng.standard_normal((B, H)).astype(f32)
    hT = np.swapaxes(h, 1, 2)
    W2T, W3T, W1T = (np.swapaxes(w, 1, 2) for w in (W2, W3, W1))
    if pixel:
        C, P, F, K = pixel["C"], pixel["P"], pixel["F"], pixel["bottleneck"]
        emb_x = rng.standard_normal((C, B, P)).astype(f32)
        emb_K = rng.standard_normal((C, P, F)).astype(f32)
        emb_xT = np.swapaxes(emb_x, 1, 2)
        Wb = rng.standard_normal((C * F, K)).astype(f32)
        eb = rng.standard_normal((B, C * F)).astype(f32)
        gb = rng.standard_normal((B, K)).astype(f32)
        gF = rng.standard_normal((C, B, F)).astype(f32)
        pr = rng.standard_normal((B, pixel["proprio_in"])).astype(f32)
        Wp = rng.standard_normal((pixel["proprio_in"], pixel["proprio_dim"])).astype(f32)
        gp = rng.standard_normal((B, pixel["proprio_dim"])).astype(f32)

    def encoder_fwd():
        if pixel:
            for _ in range(pixel["cameras"]):
                _bmm(emb_x, emb_K)                    # spatial embedding, one GEMM per channel
                eb @ Wb                               # bottleneck
            pr @ Wp                                   # proprio

    def encoder_bwd():
        if pixel:
            for _ in range(pixel["cameras"]):
                eb.T @ gb                             # d bottleneck W
                gb @ Wb.T                             # d embedding output
                _bmm(emb_xT, gF)                      # dK
            pr.T @ gp

    def critic_fwd(members=None):
        w1, w2, w3 = (W1, W2, W3) if members is None else (W1[members], W2[members], W3[members])
        return _bmm(np.stack(_bmm(np.stack(_bmm(x, w1)), w2)), w3)

    def run():
        for _ in range(cfg.critic_actor_ratio):
            encoder_fwd()                             # features of s' (no graph)
            s @ aW1 @ aW2 @ aW3                       # pi(s') for a'
            critic_fwd(np.arange(M))                  # the target subset
            encoder_fwd()                             # features of s
            critic_fwd()                              # Q(s, a)
            _bmm(hT, g3)                              # dW3
            gh = np.stack(_bmm(g3, W3T))              # dh2
            _bmm(hT, gh)                              # dW2
            gh = np.stack(_bmm(gh, W2T))              # dh1
            _bmm(x.T, gh)                             # dW1
            if pixel:
                _bmm(gh, W1T)                         # d features, into the encoder
                encoder_bwd()
        encoder_fwd()                                 # features of s (no graph)
        s @ aW1 @ aW2 @ aW3                           # actor forward
        critic_fwd()                                  # Q(s, pi(s))
        gh = np.stack(_bmm(g3, W3T))                  # dQ/da back through the critics
        gh = np.stack(_bmm(gh, W2T))
        _bmm(gh, W1T)
        hb.T @ hb; hb @ aW2.T; s.T @ hb; hb.T @ hb[:, :2 * A]  # actor backward (dW and dh)
    return run


def _state_case(cfg, D, A, rng):
    agent = rlpd.RLPDAgent(D, A, cfg, rng)
    n = agent.rows_per_update
    batch = dict(obs=rng.standard_normal((n, D)).astype(np.float32),
                 action=rng.uniform(-1, 1, (n, A)).astype(np.float32),
                 reward=(rng.random(n) < 0.1).astype(np.float32),
                 next_obs=rng.standard_normal((n, D)).astype(np.float32),
                 mask=np.ones(n, np.float32))
    return agent, batch, floor_fn(cfg, D, A, rng)


def _pixel_case(cfg, A, rng, seed):
    """2 cameras of backbone codes (C, 16, 16) + 13 proprio values, as flip from pixels."""
    bb = vision.load_backbone()
    space = {"wrist": Box(bb.code_shape, np.uint8, 0, 255), "side": Box(bb.code_shape, np.uint8, 0, 255),
             "tcp_pose": Box((7,), np.float32, -np.inf, np.inf), "tcp_vel": Box((6,), np.float32, -np.inf, np.inf)}
    enc = vision.PixelEncoder(space, rng, backbone=bb, augment_rng=np.random.default_rng(seed + 1))
    agent = rlpd.RLPDAgent(enc.feature_dim, A, cfg, rng, encoder=enc)
    n = agent.rows_per_update

    def obs():
        return {"wrist": rng.integers(0, 256, (n,) + bb.code_shape, dtype=np.uint8),
                "side": rng.integers(0, 256, (n,) + bb.code_shape, dtype=np.uint8),
                "tcp_pose": rng.standard_normal((n, 7)).astype(np.float32),
                "tcp_vel": rng.standard_normal((n, 6)).astype(np.float32)}
    batch = dict(obs=obs(), next_obs=obs(), action=rng.uniform(-1, 1, (n, A)).astype(np.float32),
                 reward=(rng.random(n) < 0.1).astype(np.float32), mask=np.ones(n, np.float32))
    C, h, w = bb.code_shape
    pixel = dict(cameras=2, C=C, P=h * w, F=enc.embeddings[0].shape[2], bottleneck=enc.bottlenecks[0].W.shape[1],
                 proprio_in=enc.proprio_in, proprio_dim=enc.proprio_dense.W.shape[1])
    return agent, batch, floor_fn(cfg, enc.feature_dim, A, rng, pixel)


def _plain(agent):
    """Switch an agent to the plain path: unfused nodes (the C loops are switched per call)."""
    for mlp in (agent.actor, agent.critic, agent.target_critic):
        mlp.fused = False
    return agent


def _timed(fn):
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


# The actor's work for --beside-env: until killed, step flip from pixels with random actions.
BESIDE_ENV = """
import time, numpy as np
from minihil import env as E, vision
env = vision.CachedFeaturesEnv(E.make("flip", obs="pixels"))
rng = np.random.default_rng(0)
env.reset(seed=0)
print("ready", flush=True)
t0, n = time.perf_counter(), 0
try:
    while True:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        n += 1
        if term or trunc:
            env.reset(seed=n)
except KeyboardInterrupt:
    print(f"beside-env: {n / (time.perf_counter() - t0):.1f} env steps/s", flush=True)
"""


def start_beside_env():
    """The --beside-env process, started and ready (its env built); stop it with stop_beside_env."""
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", BESIDE_ENV], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", "")))
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        raise RuntimeError("--beside-env: the env process did not start (see its error above)")
    return proc


def stop_beside_env(proc):
    import signal
    proc.send_signal(signal.SIGINT)
    print(proc.communicate(timeout=30)[0].strip())


def main():
    args = ARGS
    D, A = args.obs_dim, args.act_dim
    configs = {
        "RLPD default (10 critics, ratio 2)": rlpd.RLPDConfig(),
        "official HIL-SERL (2 critics, ratio 2)": rlpd.RLPDConfig(num_qs=2),
        "pixels (2 critics, ratio 2, encoder)": rlpd.RLPDConfig(num_qs=2),
        "10 critics, ratio 1": rlpd.RLPDConfig(critic_actor_ratio=1),
        "2 critics, ratio 1": rlpd.RLPDConfig(num_qs=2, critic_actor_ratio=1),
        "2 critics, ratio 1, hidden 128": rlpd.RLPDConfig(num_qs=2, critic_actor_ratio=1, hidden_dims=(128, 128)),
        "10 critics, ratio 1, hidden 128": rlpd.RLPDConfig(critic_actor_ratio=1, hidden_dims=(128, 128)),
    }
    load0 = os.getloadavg()
    print(f"obs_dim {D}, act_dim {A}, batch 256, hidden 256x256 unless noted, seed {args.seed}, "
          f"BLAS threads {args.blas_threads}, MINIHIL_THREADS {os.environ.get('MINIHIL_THREADS', 'default')}, "
          f"C kernels {'on' if kernels.available() else 'OFF'}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
          f"load {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}" + (", beside an env process" if args.beside_env else ""))
    beside = start_beside_env() if args.beside_env else None
    try:
        run_configs(args, configs, D, A)
    finally:
        if beside is not None:
            stop_beside_env(beside)
    load1 = os.getloadavg()
    print(f"load after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}, {time.strftime('%H:%M UTC', time.gmtime())}")


def run_configs(args, configs, D, A):
    for name, cfg in configs.items():
        if args.only and args.only not in name:
            continue
        rng = np.random.default_rng(args.seed)
        agent, batch, floor = (_pixel_case(cfg, A, rng, args.seed) if name.startswith("pixels")
                               else _state_case(cfg, D, A, rng))
        plain = None
        if args.with_plain:
            rng = np.random.default_rng(args.seed)
            plain = _plain((_pixel_case(cfg, A, rng, args.seed) if name.startswith("pixels")
                            else _state_case(cfg, D, A, rng))[0])

        def plain_update():
            previous = kernels.use_c(False)
            try:
                plain.update(batch)
            finally:
                kernels.use_c(previous)
        runs = {"update": lambda: agent.update(batch), "floor": floor}
        if plain is not None:
            runs["plain"] = plain_update
        for fn in runs.values():
            fn()  # warm up
        wall, cpu = {k: [] for k in runs}, {k: [] for k in runs}
        for _ in range(args.iters):  # interleaved, so all see the same machine load
            for k, fn in runs.items():
                w, c = _timed(fn)
                wall[k].append(1e3 * w)
                cpu[k].append(1e3 * c)
        med = {k: float(np.median(v)) for k, v in wall.items()}
        cmed = {k: float(np.median(v)) for k, v in cpu.items()}
        line = (f"{name:40s} update {med['update']:6.1f} ms (min {min(wall['update']):6.1f}, cpu {cmed['update']:6.1f})  "
                f"floor {med['floor']:6.1f} ms (min {min(wall['floor']):6.1f}, cpu {cmed['floor']:6.1f})  "
                f"update/floor {med['update'] / med['floor']:4.2f} (cpu {cmed['update'] / cmed['floor']:4.2f})")
        if plain is not None:
            line += (f"  plain {med['plain']:6.1f} ms (cpu {cmed['plain']:6.1f}) "
                     f"plain/floor {med['plain'] / med['floor']:4.2f} (cpu {cmed['plain'] / cmed['floor']:4.2f})")
        print(line, flush=True)


if __name__ == "__main__":
    main()
