"""Replay storage: the demo buffer and the RL buffer of HIL-SERL Section 3.2 (Fig. 2).

HIL-SERL keeps two buffers of the same kind: the *demo buffer* (the 20-30 offline demonstrations
plus every human intervention) and the *RL buffer* (everything the actor executed). The learner
builds each batch from half of each (`sample_symmetric`, RLPD's symmetric sampling).

How one buffer stores transitions
---------------------------------
A transition is ``(obs, action, reward, next_obs, mask, done)``. Within an episode the next
observation of step t is the observation of step t+1, so storing both would keep every frame
twice (for 128x128 images that doubles the memory). Instead the buffer keeps a ring of
*frames* (one preallocated array per observation key, in the space's own dtype: images stay
``uint8``) and, per transition, the index of its observation frame and of its next-observation
frame::

    frames:      f0   f1   f2   f3 | f4   f5   f6          (episode 1 ends at f3)
    transition:  0: (f0 -> f1)   1: (f1 -> f2)   2: (f2 -> f3)   3: (f4 -> f5) ...

When a new transition's ``obs`` is bitwise equal to the previous transition's ``next_obs`` (the
episode goes on) its frame is reused, so an episode of L steps costs L + 1 frames, not 2 L. The
check is on the data itself, so correctness never depends on the caller's episode bookkeeping.

Both rings are first-in first-out. When the frame ring wraps and is about to overwrite a frame
that the oldest transitions still point to, those transitions are dropped first. The frame ring
holds ``frame_capacity`` frames (default ``capacity + capacity // 4 + 2``), which is enough for
``capacity`` transitions whenever episodes average at least 4 steps; with shorter episodes the
buffer simply holds fewer transitions (``len(buffer)`` always says how many).

``mask`` and ``done`` are kept apart (see STYLE.md): ``mask`` is 0 only on a true termination
(the target does not bootstrap), ``done`` is 1 whenever the episode ended, including a time
limit, where ``mask`` stays 1 and the target still bootstraps.

Tasks with a gripper add integer columns per transition (``extras``, e.g. the grasp critic's
``grasp_action`` and ``gripper_changed``, ``minihil.dqn.GRASP_COLUMNS``): stored, sampled, saved
and loaded like ``reward``, in their own integer dtype.

The learner thread samples while the actor thread adds; a lock guards every method that reads or
writes the arrays (a race between add and sample was a known bug in another implementation).
"""
import json
import threading

import numpy as np

from minihil.npzfile import read_npz

FORMAT_VERSION = 1
ACTION_LIMIT = 1.0   # every task's action space is [-1, 1]^A: what the env executes (it clips)
REWARD_LIMIT = 1e6   # |reward| above this is a bug or an attack (the tasks' rewards are 0/1, the
                     # grasp penalty small); 1e30 would overflow the critic's squared error


def _default_frame_capacity(capacity):
    return capacity + capacity // 4 + 2


class ReplayBuffer:
    """A first-in first-out store of transitions with dict observations.

    Args:
        capacity: the most transitions kept.
        observation_space: ``{key: Box}``; each Box gives ``.shape`` and ``.dtype`` of that entry.
        action_dim: size A of the (continuous) action vector stored per transition.
        frame_capacity: frames kept (see the module docstring); default ``capacity + capacity//4 + 2``.
        extras: ``{name: integer dtype}`` of extra per-transition columns (None: none); ``add`` and
            ``add_batch`` then need each of them as a keyword argument, and ``sample`` returns them.
        extras_rule: None, or ``rule(action (N, A), {name: (N,) array}) -> str | None``, the
            extra columns' own law (e.g. the grasp index in range and equal to the action's gripper
            entries, ``wiring.grasp_rule``): the problem of the first bad row as text, else None.
            ``add``, ``add_batch`` and ``load`` refuse what it refuses.

    Every way in (``add``, ``add_batch``, ``load``) refuses the same values: NaN/inf, an action
    entry outside [-1, 1], ``|reward| > REWARD_LIMIT``, a mask or done other than 0/1, an extra
    value outside its dtype or refused by ``extras_rule``.

    ``sample`` returns ``dict(obs={key: (n, *shape)}, action=(n, A) float32, reward=(n,) float32,
    next_obs={key: (n, *shape)}, mask=(n,) float32, done=(n,) float32)``.
    """

    def __init__(self, capacity, observation_space, action_dim, frame_capacity=None, extras=None,
                 extras_rule=None):
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"ReplayBuffer: capacity must be >= 1, got {capacity}")
        if not isinstance(observation_space, dict) or not observation_space:
            raise ValueError("ReplayBuffer: observation_space must be a non-empty dict {key: Box}, "
                             f"got {type(observation_space).__name__}")
        frame_capacity = _default_frame_capacity(capacity) if frame_capacity is None else int(frame_capacity)
        if frame_capacity < 2:
            raise ValueError(f"ReplayBuffer: frame_capacity must be >= 2, got {frame_capacity}")
        self.capacity = capacity
        self.frame_capacity = frame_capacity
        self.action_dim = int(action_dim)
        self.keys = sorted(observation_space)
        self.shapes = {k: tuple(int(s) for s in observation_space[k].shape) for k in self.keys}
        self.dtypes = {k: np.dtype(observation_space[k].dtype) for k in self.keys}

        # Frames: one preallocated array per key, in the space's dtype (uint8 images stay uint8).
        self._frames = {k: np.zeros((frame_capacity, *self.shapes[k]), self.dtypes[k]) for k in self.keys}
        # Transitions: indices into the frame ring plus the per-step scalars.
        self._obs_idx = np.zeros(capacity, np.int64)
        self._next_idx = np.zeros(capacity, np.int64)
        self._action = np.zeros((capacity, self.action_dim), np.float32)
        self._reward = np.zeros(capacity, np.float32)
        self._mask = np.zeros(capacity, np.float32)
        self._done = np.zeros(capacity, np.float32)
        self.extras = {k: np.dtype(v) for k, v in sorted((extras or {}).items())}
        for k, dt in self.extras.items():
            if dt.kind not in "iub":
                raise ValueError(f"ReplayBuffer: extra column {k!r} must have an integer or bool dtype, got {dt}")
        self._extra = {k: np.zeros(capacity, dt) for k, dt in self.extras.items()}
        if extras_rule is not None and not callable(extras_rule):
            raise ValueError(f"ReplayBuffer: extras_rule must be callable or None, got {type(extras_rule).__name__}")
        self.extras_rule = extras_rule

        self._tail = 0           # slot of the oldest live transition
        self._size = 0           # live transitions
        self._frame_head = 0     # next frame slot to write
        self._last_next = -1     # frame of the newest transition's next_obs (-1: none)
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- sizes
    def __len__(self):
        with self._lock:
            return self._size

    @property
    def nbytes(self):
        """Bytes allocated by the arrays (frames and per-transition columns)."""
        frames = sum(a.nbytes for a in self._frames.values())
        columns = sum(a.nbytes for a in (self._obs_idx, self._next_idx, self._action,
                                         self._reward, self._mask, self._done, *self._extra.values()))
        return frames + columns

    @property
    def nbytes_per_transition(self):
        """Allocated bytes divided by capacity (frames for obs shared with next_obs)."""
        return self.nbytes / self.capacity

    # ---------------------------------------------------------------- adding
    def _check_obs(self, obs, name):
        """Validate one observation dict; return it as {key: array of the space's dtype}."""
        if not isinstance(obs, dict):
            raise ValueError(f"ReplayBuffer.add: {name} must be a dict with keys {self.keys}, "
                             f"got {type(obs).__name__}")
        if sorted(obs) != self.keys:
            raise ValueError(f"ReplayBuffer.add: {name} has keys {sorted(obs)}, expected {self.keys}")
        out = {}
        for k in self.keys:
            x = np.asarray(obs[k])
            want = self.dtypes[k]
            if x.shape != self.shapes[k]:
                raise ValueError(f"ReplayBuffer.add: {name}[{k!r}] has shape {x.shape}, "
                                 f"expected {self.shapes[k]}")
            if want.kind == "f":
                if x.dtype.kind not in "fiu":
                    raise ValueError(f"ReplayBuffer.add: {name}[{k!r}] has dtype {x.dtype}, expected {want}")
                if not np.all(np.isfinite(x)):
                    raise ValueError(f"ReplayBuffer.add: {name}[{k!r}] contains NaN or inf")
            elif x.dtype != want:
                # Integer data (images) must arrive in its own dtype: a float image here would
                # mean someone normalised it already, and casting would silently truncate it.
                raise ValueError(f"ReplayBuffer.add: {name}[{k!r}] has dtype {x.dtype}, expected {want}")
            out[k] = x.astype(want, copy=False)
        return out

    def _check_step(self, action, reward, mask, done):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (self.action_dim,):
            raise ValueError(f"ReplayBuffer.add: action has shape {action.shape}, expected ({self.action_dim},)")
        if not np.all(np.isfinite(action)):
            raise ValueError("ReplayBuffer.add: action contains NaN or inf")
        if np.any(np.abs(action) > ACTION_LIMIT):
            raise ValueError(f"ReplayBuffer.add: action {np.round(action, 3).tolist()} has entries outside "
                             f"[-{ACTION_LIMIT:g}, {ACTION_LIMIT:g}] (store what the env executes: the clipped action)")
        values = {}
        for name, v in (("reward", reward), ("mask", mask), ("done", done)):
            v = np.asarray(v, dtype=np.float64)
            if v.shape != ():
                raise ValueError(f"ReplayBuffer.add: {name} must be a scalar, got shape {v.shape}")
            if not np.isfinite(v):
                raise ValueError(f"ReplayBuffer.add: {name} is {float(v)}, expected a finite number")
            values[name] = float(v)
        for name in ("mask", "done"):
            if values[name] not in (0.0, 1.0):
                raise ValueError(f"ReplayBuffer.add: {name} must be 0 or 1, got {values[name]}")
        if abs(values["reward"]) > REWARD_LIMIT:
            raise ValueError(f"ReplayBuffer.add: reward is {values['reward']:g}, expected |reward| <= {REWARD_LIMIT:g}")
        return action, values["reward"], values["mask"], values["done"]

    def _write_frame(self, obs):
        """Write one frame at the head of the frame ring; drop transitions that still use it."""
        f = self._frame_head
        # FIFO: the transitions that point at the oldest frame are the oldest transitions.
        while self._size > 0 and (self._obs_idx[self._tail] == f or self._next_idx[self._tail] == f):
            self._tail = (self._tail + 1) % self.capacity
            self._size -= 1
        if self._last_next == f:
            self._last_next = -1
        for k in self.keys:
            self._frames[k][f] = obs[k]
        self._frame_head = (f + 1) % self.frame_capacity
        return f

    def _same_as_last_next(self, obs):
        if self._last_next < 0:
            return False
        return all(np.array_equal(self._frames[k][self._last_next], obs[k]) for k in self.keys)

    def _check_extras(self, extra, row=None):
        """The extra columns of one transition, checked: {name: int}."""
        where = "" if row is None else f" (row {row})"
        if set(extra) != set(self.extras):
            raise ValueError(f"ReplayBuffer.add: extra columns {sorted(extra)} given{where}, this buffer "
                             f"stores {sorted(self.extras)}")
        out = {}
        for k, v in extra.items():
            v = np.asarray(v)
            if v.shape != () or v.dtype.kind not in "iub":
                raise ValueError(f"ReplayBuffer.add: {k}{where} must be one integer, got {v!r}")
            dt = self.extras[k]
            if dt.kind != "b" and not np.iinfo(dt).min <= int(v) <= np.iinfo(dt).max:
                raise ValueError(f"ReplayBuffer.add: {k}{where} is {int(v)}, outside its column's {dt} range")
            if dt.kind == "b" and int(v) not in (0, 1):
                raise ValueError(f"ReplayBuffer.add: {k}{where} is {int(v)}, expected a bool (0 or 1)")
            out[k] = v
        return out

    def _check_rule(self, action, extra, where):
        """``extras_rule`` on (N, A) actions and their (N,) extra columns; ValueError if it objects."""
        if self.extras_rule is None or not len(action):
            return
        problem = self.extras_rule(np.asarray(action), {k: np.asarray(v) for k, v in extra.items()})
        if problem:
            raise ValueError(f"ReplayBuffer.{where}: {problem}")

    def add(self, obs, action, reward, next_obs, mask, done, **extra):
        """Store one transition.

        Args:
            obs, next_obs: dicts ``{key: array of shape space[key].shape}``.
            action: (A,) float.  reward: float.
            mask: 0 on a true termination (no bootstrap), else 1 (a time limit keeps mask=1).
            done: 1 when the episode ended for any reason (termination or time limit), else 0.
        Raises ValueError (and stores nothing) on a wrong key, shape, dtype, NaN or inf.
        """
        obs = self._check_obs(obs, "obs")
        next_obs = self._check_obs(next_obs, "next_obs")
        action, reward, mask, done = self._check_step(action, reward, mask, done)
        extra = self._check_extras(extra)
        self._check_rule(action[None], {k: np.asarray(v)[None] for k, v in extra.items()}, "add")
        with self._lock:
            self._add_checked(obs, action, reward, next_obs, mask, done, extra)

    def _add_checked(self, obs, action, reward, next_obs, mask, done, extra=None):
        if self._size == self.capacity:  # transition ring full: drop the oldest
            self._tail = (self._tail + 1) % self.capacity
            self._size -= 1
        if self._same_as_last_next(obs):
            o = self._last_next          # the episode goes on: share the frame
        else:
            o = self._write_frame(obs)   # a new episode (or a gap): write obs as its own frame
        n = self._write_frame(next_obs)  # o is the newest frame but one, so this never overwrites it
        slot = (self._tail + self._size) % self.capacity
        self._obs_idx[slot] = o
        self._next_idx[slot] = n
        self._action[slot] = action
        self._reward[slot] = reward
        self._mask[slot] = mask
        self._done[slot] = done
        for k, v in (extra or {}).items():
            self._extra[k][slot] = v
        self._size += 1
        self._last_next = n

    def add_batch(self, obs, action, reward, next_obs, mask, done, **extra):
        """Store N transitions in order (e.g. one message from the actor).

        Args: ``obs``/``next_obs`` dicts of (N, *shape) arrays, ``action`` (N, A), ``reward``,
        ``mask``, ``done`` (N,). The whole batch is validated before anything is stored.
        """
        rows = self.check_batch(obs, action, reward, next_obs, mask, done, **extra)
        with self._lock:
            for o, a, r, m, d, o2, e in rows:
                self._add_checked(o, a, r, o2, m, d, e)

    def check_batch(self, obs, action, reward, next_obs, mask, done, **extra) -> list:
        """``add_batch``'s checks alone (ValueError naming what is wrong); stores nothing, reads
        only the buffer's layout, so any thread may call it. Returns the checked rows."""
        action = np.asarray(action)
        if action.ndim != 2:
            raise ValueError(f"ReplayBuffer.add_batch: action must be (N, {self.action_dim}), got {action.shape}")
        n = action.shape[0]
        for name, d in (("obs", obs), ("next_obs", next_obs)):
            if not isinstance(d, dict):
                raise ValueError(f"ReplayBuffer.add_batch: {name} must be a dict of (N, ...) arrays")
            for k, v in d.items():
                if np.shape(v)[:1] != (n,):
                    raise ValueError(f"ReplayBuffer.add_batch: {name}[{k!r}] has {np.shape(v)[:1]} rows, "
                                     f"expected {n} (the number of actions)")
        for name, v in (("reward", reward), ("mask", mask), ("done", done)):
            if np.shape(v) != (n,):
                raise ValueError(f"ReplayBuffer.add_batch: {name} has shape {np.shape(v)}, expected ({n},)")
        rows = []
        for i in range(n):  # validate everything first, so a bad row stores nothing
            o = self._check_obs({k: v[i] for k, v in obs.items()}, f"obs (row {i})")
            o2 = self._check_obs({k: v[i] for k, v in next_obs.items()}, f"next_obs (row {i})")
            for k, v in extra.items():
                if np.shape(v) != (n,):
                    raise ValueError(f"ReplayBuffer.add_batch: {k} has shape {np.shape(v)}, expected ({n},)")
            e = self._check_extras({k: np.asarray(v)[i] for k, v in extra.items()}, row=i)
            rows.append((o, *self._check_step(action[i], reward[i], mask[i], done[i]), o2, e))
        if rows:
            self._check_rule(np.stack([r[1] for r in rows]),
                             {k: np.array([r[-1][k] for r in rows]) for k in extra}, "add_batch")
        return rows

    # ---------------------------------------------------------------- reading
    def _gather(self, slots):
        o, n = self._obs_idx[slots], self._next_idx[slots]
        return dict(obs={k: self._frames[k][o] for k in self.keys},
                    action=self._action[slots].copy(),
                    reward=self._reward[slots].copy(),
                    next_obs={k: self._frames[k][n] for k in self.keys},
                    mask=self._mask[slots].copy(),
                    done=self._done[slots].copy(),
                    **{k: v[slots].copy() for k, v in self._extra.items()})

    def sample(self, n, rng):
        """Draw n transitions uniformly with replacement, using ``rng`` (np.random.Generator).

        Returns ``dict(obs={k: (n, *shape)}, action (n, A), reward (n,), next_obs={...}, mask (n,),
        done (n,))``; arrays are copies, safe to use after the buffer changes.
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"ReplayBuffer.sample: rng must be a np.random.Generator, got {type(rng).__name__}")
        with self._lock:
            if self._size == 0:
                raise ValueError("ReplayBuffer.sample: the buffer is empty")
            slots = (self._tail + rng.integers(0, self._size, size=int(n))) % self.capacity  # (n,)
            return self._gather(slots)

    def transitions(self):
        """Every live transition, oldest first, in the format of ``sample`` (used by BC)."""
        with self._lock:
            slots = (self._tail + np.arange(self._size)) % self.capacity
            return self._gather(slots)

    # ---------------------------------------------------------------- files
    def _check_values(self, path, data, n):
        """``add``'s range checks on a file's columns (a checkpoint or demo file edited, or written by
        something else): ValueError naming the file, the column and the first bad row."""
        def first(bad):
            rows = np.flatnonzero(bad.reshape(n, -1).any(axis=1)) if n else []
            return int(rows[0]) if len(rows) else None

        checks = [("action", ~np.isfinite(data["action"]) | (np.abs(data["action"]) > ACTION_LIMIT),
                   f"entries in [-{ACTION_LIMIT:g}, {ACTION_LIMIT:g}]"),
                  ("reward", ~np.isfinite(data["reward"]) | (np.abs(data["reward"]) > REWARD_LIMIT),
                   f"finite with |reward| <= {REWARD_LIMIT:g}"),
                  ("mask", (data["mask"] != 0) & (data["mask"] != 1), "0 or 1"),
                  ("done", (data["done"] != 0) & (data["done"] != 1), "0 or 1")]
        for name, bad, expected in checks:
            row = first(bad)
            if row is not None:
                v = data[name][row]
                shown = f"{float(v):g}" if np.ndim(v) == 0 else str([float(f"{x:.4g}") for x in v])
                raise ValueError(f"ReplayBuffer.load: {path}: {name} of row {row} is {shown}, expected {expected}; "
                                 f"the file was damaged or edited")
        try:
            self._check_rule(data["action"], {k: data[f"extra/{k}"] for k in self.extras}, "load")
        except ValueError as e:
            raise ValueError(f"ReplayBuffer.load: {path}: {str(e).split(': ', 1)[1]}; the file was damaged or edited") from None

    def _meta(self):
        return dict(format="minihil.ReplayBuffer", version=FORMAT_VERSION, keys=self.keys,
                    shapes={k: list(self.shapes[k]) for k in self.keys},
                    dtypes={k: self.dtypes[k].str for k in self.keys},
                    action_dim=self.action_dim, extras={k: v.str for k, v in self.extras.items()})

    def save(self, path):
        """Write the live transitions to ``path`` (.npz, no pickle; metadata as a JSON string).

        Only live data is written, compacted: frames used by live transitions, in order.
        """
        with self._lock:
            slots = (self._tail + np.arange(self._size)) % self.capacity
            o, n = self._obs_idx[slots], self._next_idx[slots]
            used = np.unique(np.concatenate([o, n]))                    # sorted frame ids in use
            # Keep the frames in ring age order so that reloading preserves FIFO order.
            age = (used - self._frame_head) % self.frame_capacity
            used = used[np.argsort(age, kind="stable")]
            remap = np.full(self.frame_capacity, -1, np.int64)
            remap[used] = np.arange(used.size)
            arrays = {f"frames/{k}": self._frames[k][used] for k in self.keys}
            arrays.update(obs_idx=remap[o], next_idx=remap[n], action=self._action[slots],
                          reward=self._reward[slots], mask=self._mask[slots], done=self._done[slots],
                          **{f"extra/{k}": v[slots] for k, v in self._extra.items()})
            meta = self._meta()
        arrays["meta"] = np.array([json.dumps(meta)])
        with open(path, "wb") as f:  # exactly this path (np.savez on a name would append ".npz")
            np.savez(f, **arrays)

    def load(self, path):
        """Replace this buffer's contents with those saved in ``path`` by ``save``.

        The saved observation keys, shapes, dtypes and action size must match this buffer's; the
        saved transitions must fit (``capacity`` and ``frame_capacity``). On any mismatch a
        ValueError says what differs and the buffer is left unchanged.
        """
        # Every file problem (missing, empty, truncated, absurd shapes, objects, NaN/inf) is a
        # ValueError naming the file, raised before anything here changes (npzfile.read_npz).
        data = read_npz(path, "ReplayBuffer.load: replay buffer",
                        expect={"meta": (None, "U")})
        try:
            meta = json.loads(str(data.pop("meta").reshape(-1)[0]))
            if not isinstance(meta, dict):
                raise ValueError(f"a JSON {type(meta).__name__}, expected an object")
        except (ValueError, IndexError) as e:
            raise ValueError(f"ReplayBuffer.load: {path} has no valid 'meta' entry ({e}); "
                             f"not a saved ReplayBuffer") from None
        needed = ["obs_idx", "next_idx", "action", "reward", "mask", "done"] + [f"extra/{k}" for k in self.extras]
        missing = [name for name in needed + [f"frames/{k}" for k in self.keys] if name not in data]
        if missing:
            raise ValueError(f"ReplayBuffer.load: {path} lacks the entries {missing}")
        mine = self._meta()
        meta.setdefault("extras", {})  # files from before the extra columns have none
        if type(meta.get("version")) is not int or not 1 <= meta["version"] <= FORMAT_VERSION:
            raise ValueError(f"ReplayBuffer.load: {path} has format version {meta.get('version')!r}; "
                             f"this minihil reads versions 1 to {FORMAT_VERSION}")
        for field in ("format", "keys", "shapes", "dtypes", "action_dim", "extras"):
            if meta.get(field) != mine[field]:
                raise ValueError(f"ReplayBuffer.load: {path} has {field}={meta.get(field)!r}, "
                                 f"this buffer has {mine[field]!r}")
        n_trans, n_frames = data["action"].shape[0], data[f"frames/{self.keys[0]}"].shape[0]
        if n_trans > self.capacity or n_frames > self.frame_capacity:
            raise ValueError(f"ReplayBuffer.load: {path} holds {n_trans} transitions / {n_frames} frames, "
                             f"more than this buffer's capacity {self.capacity} / {self.frame_capacity}")
        # Check every array against the metadata before copying, so a damaged file changes nothing.
        want = {f"frames/{k}": ((n_frames, *self.shapes[k]), self.dtypes[k]) for k in self.keys}
        want.update(obs_idx=((n_trans,), None), next_idx=((n_trans,), None),
                    action=((n_trans, self.action_dim), None), reward=((n_trans,), None),
                    mask=((n_trans,), None), done=((n_trans,), None),
                    **{f"extra/{k}": ((n_trans,), dt) for k, dt in self.extras.items()})
        for name, (shape, dtype) in want.items():
            if data[name].shape != shape or (dtype is not None and data[name].dtype != dtype):
                raise ValueError(f"ReplayBuffer.load: {path}: {name} has shape {data[name].shape} and dtype "
                                 f"{data[name].dtype}, expected shape {shape}" + (f" and dtype {dtype}" if dtype else ""))
        for name in ("obs_idx", "next_idx"):
            if n_trans and (data[name].min() < 0 or data[name].max() >= n_frames):
                raise ValueError(f"ReplayBuffer.load: {path}: {name} points outside the {n_frames} saved frames")
        self._check_values(path, data, n_trans)
        with self._lock:
            for k in self.keys:
                self._frames[k][:n_frames] = data[f"frames/{k}"]
            self._obs_idx[:n_trans] = data["obs_idx"]
            self._next_idx[:n_trans] = data["next_idx"]
            self._action[:n_trans] = data["action"]
            self._reward[:n_trans] = data["reward"]
            self._mask[:n_trans] = data["mask"]
            self._done[:n_trans] = data["done"]
            for k in self.extras:
                self._extra[k][:n_trans] = data[f"extra/{k}"]
            self._tail, self._size = 0, n_trans
            self._frame_head = n_frames % self.frame_capacity
            self._last_next = int(data["next_idx"][-1]) if n_trans else -1


# RLPD (Ball et al. 2023) / HIL-SERL Section 3.1: "samples equally between prior data and
# on-policy data" -- symmetric sampling, half of every batch from each buffer.
def sample_symmetric(demo, rl, batch_size, rng):
    """Half of the batch from the demo buffer, half from the RL buffer.

    Args:
        demo, rl: ReplayBuffers with the same observation keys and action size.
        batch_size: B, must be even.
        rng: np.random.Generator.
    Returns the ``sample`` dict with B rows -- the first B/2 from ``demo``, the last B/2 from
    ``rl`` -- and ``from_demo``: (B,) bool, True for rows drawn from the demo buffer.
    """
    batch_size = int(batch_size)
    if batch_size < 2 or batch_size % 2:
        raise ValueError(f"sample_symmetric: batch_size must be even and >= 2, got {batch_size}")
    if demo.keys != rl.keys or demo.action_dim != rl.action_dim or demo.extras != rl.extras:
        raise ValueError(f"sample_symmetric: buffers differ (keys {demo.keys} vs {rl.keys}, "
                         f"action_dim {demo.action_dim} vs {rl.action_dim})")
    for name, buf in (("demo", demo), ("rl", rl)):
        if len(buf) == 0:
            raise ValueError(f"sample_symmetric: the {name} buffer is empty")
    # BEGIN ASSIGNMENT symmetric-sampling
    half = batch_size // 2
    a, b = demo.sample(half, rng), rl.sample(half, rng)
    batch = {}
    for field in ("obs", "next_obs"):
        batch[field] = {k: np.concatenate([a[field][k], b[field][k]]) for k in a[field]}
    for field in ("action", "reward", "mask", "done", *demo.extras):
        batch[field] = np.concatenate([a[field], b[field]])
    batch["from_demo"] = np.arange(batch_size) < half  # (B,)
    return batch
    # END ASSIGNMENT symmetric-sampling
