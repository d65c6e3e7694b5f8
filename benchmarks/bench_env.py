"""Environment speed: steps per second per task and observation mode, and what the env adds on
top of the physics.

For every step we also time the bare physics of the same step on a copy of the same state:
100 ``mj_step`` calls (0.1 s at 1 kHz) plus the camera renders that step does. The ratio
(time of env.step) / (that bare time) is the cost of the controller, the observations and the
Python around them; the last line prints the largest ratio over tasks and modes (target <= 1.5).

    python benchmarks/bench_env.py [--steps 300] [--image-size 64] [--seed 0]
"""
import minihil.env as E  # first: sets MUJOCO_GL=egl before mujoco is imported

import argparse
import dataclasses
import time

import mujoco
import numpy as np


@dataclasses.dataclass
class Settings:
    steps: int = 300
    """env steps timed per task and mode"""
    image_size: int = 64
    """camera image side in pixel mode (the paper crops to 128)"""
    seed: int = 0
    """seed of the env resets and the random actions"""


def parse_settings() -> Settings:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Settings):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=f.type, default=f.default,
                            help=f"(default {f.default})")
    return Settings(**vars(parser.parse_args()))


def bench(task: str, mode: str, s: Settings):
    """-> (env steps per second, env time / bare physics-and-render time)."""
    env = E.make(task, obs=mode, image_size=s.image_size)
    m = env.model
    bare = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    renderer = mujoco.Renderer(m, s.image_size, s.image_size) if mode == "pixels" else None
    rng = np.random.default_rng(s.seed)
    env.reset(seed=s.seed)
    t_env = t_bare = 0.0
    for _ in range(s.steps):
        action = env.action_space.sample(rng)
        mujoco.mj_getState(m, env.data, state, spec)
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        t_env += time.perf_counter() - t0
        # the same step's bare cost, from the same state (controls as last applied)
        mujoco.mj_setState(m, bare, state, spec)
        t0 = time.perf_counter()
        for _ in range(E.N_SUBSTEPS):
            mujoco.mj_step(m, bare)
        if renderer is not None:
            for cam in env.cameras:
                renderer.update_scene(bare, camera=cam)
                renderer.render()
        t_bare += time.perf_counter() - t0
        if terminated or truncated:
            env.reset()
    env.close()
    if renderer is not None:
        renderer.close()
    return s.steps / t_env, t_env / t_bare


def main():
    s = parse_settings()
    print(f"# {s.steps} random-action steps per line; pixels = cameras wrist + side at "
          f"{s.image_size}x{s.image_size}; seed {s.seed}")
    ratios = {}
    for task in E.TASKS:
        for mode in ("state", "pixels"):
            rate, ratios[task, mode] = bench(task, mode, s)
            print(f"steps/s {task} {mode}: {rate:.0f}")
    for (task, mode), ratio in ratios.items():
        print(f"# env/physics {task} {mode}: {ratio:.2f}")
    print(f"env/physics cost ratio: {max(ratios.values()):.2f}")


if __name__ == "__main__":
    main()
