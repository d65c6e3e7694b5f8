"""Environment speed: steps per second per task and observation mode, and what the env adds on
top of the physics.

For every step we also time the bare physics of the same step on a copy of the same state:
100 ``mj_step`` calls (0.1 s at 1 kHz) plus the camera renders that step does. The ratio
(time of env.step) / (that bare time) is the cost of the controller, the observations and the
Python around them; the last line prints the largest ratio over tasks and modes (target <= 1.5).

The ratio is total env time / total bare time. On a shared machine it is noisy: another job's
time slice lands on one side of a pair, and the same code measured 1.78 at load 4.4 and
1.24-1.33 at load 2.6 (12 Dec 2026); compare runs taken side by side, at the same load. The
median of the paired per-step ratios is printed as well: it ignores such spikes, but weighs a
cheap free-flight step as much as a costly contact step, so it is not the same quantity.

The bare replay holds the controls of the step's last tick (no controller), so its trajectory
drifts from the env's; it still makes as many contacts and solver iterations per tick as the
env (measured over 300 random steps: insert 0.06 vs 0.05 contacts, flip 1.95 vs 1.83), so it
is not cheaper for that reason.

    python benchmarks/bench_env.py [--steps 300] [--image-size 64] [--seed 0] [--tasks handover]

The two-arm task (handover) runs both arms' controllers in one C loop (``ControllerGroup``) and
renders three cameras (left_wrist, right_wrist, side); its bare physics is the same 100
``mj_step`` calls of the whole two-arm model plus those three renders. Its ratio is printed on a
line of its own (issue 15's target for it: <= 1.3).
"""
import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import dataclasses
import time

import mujoco
import numpy as np

from minihil import cli


@dataclasses.dataclass
class Settings:
    steps: int = 300
    """env steps timed per task and mode"""
    image_size: int = 64
    """camera image side in pixel mode (the paper crops to 128)"""
    seed: int = 0
    """seed of the env resets and the random actions"""
    tasks: str = "all"
    """comma-separated tasks to time (all: every task, the two-arm handover included)"""


def parse_settings() -> Settings:
    return cli.parse_dataclass(Settings, description=__doc__)


def bench(task: str, mode: str, s: Settings):
    """-> (env steps per second, total env / total bare time, median per-step env / bare time)."""
    env = E.make(task, obs=mode, image_size=s.image_size)
    m = env.model
    bare = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    renderer = mujoco.Renderer(m, s.image_size, s.image_size) if mode == "pixels" else None
    rng = np.random.default_rng(s.seed)
    env.reset(seed=s.seed)
    t_env, t_bare = np.zeros(s.steps), np.zeros(s.steps)   # s per step, paired
    for i in range(s.steps):
        action = env.action_space.sample(rng)
        mujoco.mj_getState(m, env.data, state, spec)
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        t_env[i] = time.perf_counter() - t0
        # the same step's bare cost, from the same state (controls as last applied)
        mujoco.mj_setState(m, bare, state, spec)
        t0 = time.perf_counter()
        for _ in range(E.N_SUBSTEPS):
            mujoco.mj_step(m, bare)
        if renderer is not None:
            for cam in env.cameras:
                renderer.update_scene(bare, camera=cam)
                renderer.render()
        t_bare[i] = time.perf_counter() - t0
        if terminated or truncated:
            env.reset()
    env.close()
    if renderer is not None:
        renderer.close()
    return s.steps / t_env.sum(), t_env.sum() / t_bare.sum(), float(np.median(t_env / t_bare))


def main():
    s = parse_settings()
    tasks = E.ALL_TASKS if s.tasks == "all" else tuple(t for t in s.tasks.split(",") if t)
    unknown = [t for t in tasks if t not in E.ALL_TASKS]
    if unknown:
        raise SystemExit(f"--tasks: unknown {unknown}; known: {', '.join(E.ALL_TASKS)} or all")
    print(f"# {s.steps} random-action steps per line; pixels = cameras wrist + side at "
          f"{s.image_size}x{s.image_size} (handover: left_wrist, right_wrist, side); seed {s.seed}")
    ratios, medians = {}, {}
    for task in tasks:
        for mode in ("state", "pixels"):
            rate, ratios[task, mode], medians[task, mode] = bench(task, mode, s)
            print(f"steps/s {task} {mode}: {rate:.0f}")
    for (task, mode), ratio in ratios.items():
        print(f"# env/physics {task} {mode}: {ratio:.2f} (median of per-step ratios "
              f"{medians[task, mode]:.2f})")
    if "handover" in tasks:   # issue 15's target for the two-arm case: <= 1.3
        print(f"two-arm env/physics cost ratio (handover, target <= 1.3): state "
              f"{ratios['handover', 'state']:.2f}, pixels {ratios['handover', 'pixels']:.2f}")
    print(f"env/physics cost ratio: {max(ratios.values()):.2f}")


if __name__ == "__main__":
    main()
