"""Space descriptions for actions and observations (shape, dtype, bounds), without gymnasium.

A ``Box`` only describes arrays; it holds no state except its bounds. Sampling takes the caller's
``np.random.Generator`` so that nothing depends on a global random state.
"""
import numpy as np


class Box:
    """The set of arrays of one shape and dtype with ``low <= x <= high`` elementwise.

    Args:
        shape: tuple of ints, e.g. ``(6,)`` or ``(64, 64, 3)``.
        dtype: numpy dtype, e.g. ``np.float32`` or ``np.uint8``.
        low, high: scalars or arrays broadcastable to ``shape`` (``-np.inf`` / ``np.inf`` allowed
            for unbounded float entries).
    """

    def __init__(self, shape, dtype, low, high):
        self.shape = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self.low = np.broadcast_to(np.asarray(low, dtype=self.dtype), self.shape).copy()
        self.high = np.broadcast_to(np.asarray(high, dtype=self.dtype), self.shape).copy()
        if self.dtype.kind == "f" and (np.isnan(self.low).any() or np.isnan(self.high).any()):
            raise ValueError(f"Box low and high must not be NaN, got low={low!r}, high={high!r}")
        if np.any(self.low > self.high):
            raise ValueError(f"Box low must be <= high everywhere, got low={low!r}, high={high!r}")

    def sample(self, rng):
        """A uniform sample from the box (bounded boxes only), of ``shape`` and ``dtype``.

        Args:
            rng: ``np.random.Generator``.
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"Box.sample needs an np.random.Generator, got {type(rng).__name__}")
        if not (np.all(np.isfinite(self.low.astype(np.float64)))
                and np.all(np.isfinite(self.high.astype(np.float64)))):
            raise ValueError("Box.sample needs finite low and high")
        if np.issubdtype(self.dtype, np.integer):
            return rng.integers(self.low, self.high, size=self.shape, endpoint=True).astype(self.dtype)
        return rng.uniform(self.low, self.high, size=self.shape).astype(self.dtype)

    def contains(self, x):
        """True when ``x`` has this box's shape and dtype kind and lies within the bounds."""
        x = np.asarray(x)
        if x.shape != self.shape or x.dtype.kind != self.dtype.kind:
            return False
        return bool(np.all(x >= self.low) and np.all(x <= self.high))

    def __repr__(self):
        lo, hi = self.low.min() if self.low.size else 0, self.high.max() if self.high.size else 0
        return f"Box(shape={self.shape}, dtype={self.dtype.name}, low={lo}, high={hi})"
