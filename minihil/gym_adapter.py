"""minihil's tasks as Gymnasium environments (optional: ``pip install -e '.[gym]'``).

minihil itself never imports gymnasium; this module does, and only this module. Importing it
registers the tasks::

    import gymnasium
    import minihil.gym_adapter  # noqa: F401  (registers minihil/Flip-v0 and minihil/Insert-v0)

    env = gymnasium.make("minihil/Insert-v0")                  # state observations
    env = gymnasium.make("minihil/Flip-v0", obs="pixels", image_size=64, render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

(or, without the import, ``gymnasium.make("minihil.gym_adapter:minihil/Insert-v0")``).
Keyword arguments are those of ``minihil.env.make`` (obs, image_size, cameras, backend,
max_steps), plus ``render_mode`` (None or "rgb_array": ``render()`` gives the 240 x 320 side
view). Episodes end as in minihil: terminated on success (or a dropped object on flip),
truncated after ``max_steps`` (100), so no extra TimeLimit wrapper is registered.

Observation spaces. minihil's own spaces leave most vectors unbounded (-inf, inf). Here every
entry gets finite bounds: exact ones where the value is bounded by construction (quaternions and
rotation axes in [-1, 1], images in [0, 255]), and, for positions, velocities, joint angles and
wrist forces, a physical envelope that the simulated arm stays well inside (``ENVELOPES``: the
arm reaches about 1.3 m, its joints are limited to +-2.9 rad, its actuators to 150 N m). A value
outside its bounds (which would mean the simulation blew up) is clipped to them, and the keys
clipped are listed in ``info["obs_clipped"]``, so that it is never silent.
"""
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from minihil import env as envs

ENV_IDS = {"minihil/Flip-v0": "flip", "minihil/Insert-v0": "insert"}

# Bounds per observation entry, as (low, high) per slice of the vector (units as in minihil.env).
ENVELOPES = {
    # position (m; relative to the episode's first pose, within twice the reach), quaternion
    "tcp_pose": [(3, -3.0, 3.0), (4, -1.0, 1.0)],
    # twist: v (m/s), w (rad/s)
    "tcp_vel": [(3, -50.0, 50.0), (3, -500.0, 500.0)],
    "q": [(envs.N_ARM, -2 * np.pi, 2 * np.pi)],          # rad (joint limits are +-2.9)
    "dq": [(envs.N_ARM, -500.0, 500.0)],                 # rad/s
    "tcp_force": [(3, -1e4, 1e4)],                       # N
    "tcp_torque": [(3, -1e3, 1e3)],                      # N m
    # object position in the tcp frame (m; it may fall to the floor), then two unit axes
    "object_pose": [(3, -10.0, 10.0), (6, -1.0, 1.0)],
    # seated pose in the tcp frame: position (m), quaternion
    "target_pose": [(3, -3.0, 3.0), (4, -1.0, 1.0)],
}


def _bounds(key, box):
    """(low, high) float arrays of one observation entry: the envelope where minihil's box is
    unbounded, minihil's own bounds otherwise."""
    low, high = box.low.astype(np.float64), box.high.astype(np.float64)
    if np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        return low, high
    if key not in ENVELOPES:
        raise ValueError(f"gym_adapter: observation {key!r} has no finite bounds; add it to ENVELOPES")
    env_low = np.concatenate([np.full(n, lo) for n, lo, _ in ENVELOPES[key]])
    env_high = np.concatenate([np.full(n, hi) for n, _, hi in ENVELOPES[key]])
    if env_low.shape != box.shape:
        raise ValueError(f"gym_adapter: ENVELOPES[{key!r}] has {env_low.size} entries, the observation {box.shape}")
    return np.where(np.isfinite(low), low, env_low), np.where(np.isfinite(high), high, env_high)


class MinihilEnv(gym.Env):
    """A ``gymnasium.Env`` around ``minihil.env.make(task, **options)``.

    The minihil env (``self.env``) keeps its own seeded generator: ``reset(seed=s)`` reseeds it
    exactly as ``minihil.env.Env.reset(seed=s)`` does, so the same seed gives the same episode in
    both APIs. Not thread-safe (as the env it wraps).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(envs.CONTROL_HZ)}

    def __init__(self, task="insert", render_mode=None, **options):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = envs.make(task, **options)
        self.render_mode = render_mode
        a = self.env.action_space
        self.action_space = spaces.Box(a.low, a.high, a.shape, a.dtype)
        boxes = {}
        for key, box in self.env.observation_space.items():
            low, high = _bounds(key, box)
            boxes[key] = spaces.Box(low.astype(box.dtype), high.astype(box.dtype), box.shape, box.dtype)
        self.observation_space = spaces.Dict(boxes)

    def _clip(self, obs, info):
        """obs with every entry inside its bounds; the keys that needed it in info["obs_clipped"]."""
        clipped = []
        for key, value in obs.items():
            box = self.observation_space[key]
            if np.any(value < box.low) or np.any(value > box.high):
                obs[key] = np.clip(value, box.low, box.high).astype(box.dtype)
                clipped.append(key)
        if clipped:
            info["obs_clipped"] = clipped
        return obs, info

    def reset(self, *, seed=None, options=None):
        """(obs, info); seed reseeds the env (None: continue its generator). options: unused."""
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed)
        return self._clip(obs, dict(info))

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs, info = self._clip(obs, dict(info))
        return obs, reward, terminated, truncated, info

    def render(self):
        """The side view (240, 320, 3) uint8 with render_mode="rgb_array", else None."""
        if self.render_mode == "rgb_array":
            return self.env.render()
        return None

    def close(self):
        self.env.close()


class _RegisteredEnv(MinihilEnv):
    """The env of one registered id: its task is the id's, a ``task=`` keyword cannot change it
    (``gymnasium.make("minihil/Insert-v0", task="flip")`` would otherwise give a flip env)."""
    TASK = ""

    def __init__(self, render_mode=None, **options):
        if "task" in options:
            env_id = next(i for i, t in ENV_IDS.items() if t == self.TASK)
            raise ValueError(f"{env_id} is the {self.TASK} task; task={options['task']!r} cannot change it "
                             f"(use the id of the task you want: {', '.join(ENV_IDS)})")
        super().__init__(self.TASK, render_mode, **options)


class FlipEnv(_RegisteredEnv):
    TASK = "flip"


class InsertEnv(_RegisteredEnv):
    TASK = "insert"


def register():
    """Register every id of ENV_IDS with gymnasium (done once, when this module is imported)."""
    classes = {cls.TASK: cls for cls in (FlipEnv, InsertEnv)}  # a new id in ENV_IDS needs its class here
    for env_id, task in ENV_IDS.items():
        cls = classes[task]
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"minihil.gym_adapter:{cls.__name__}")


register()
