"""The Python face of minihil/kernels.c: loads the compiled ``minihil._kernels`` (cffi, built by
``pip install -e .`` through minihil/_build_controller.py) and says whether it can be used.

The engine (``autodiff.layer_norm``) and the optimiser (``optim.Adam``) call these C loops for
float32 arrays when ``available()``; otherwise, and always for float64 (gradient checks), they
run their NumPy references, which compute the same equations in a different order of float
additions (agreement to about 1e-6 relative; tests/test_kernels.py holds one against the other).

``MINIHIL_KERNELS=numpy`` in the environment switches the C loops off (to compare, or to read
the NumPy reference in a debugger); ``use_c(False)`` does the same inside a process.
"""
import hashlib
import os
import warnings

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
_SOURCES = ("kernels.h", "kernels.c")  # the same files _build_controller hashes into the module
_state = {"lib": None, "ffi": None, "checked": False, "enabled": os.environ.get("MINIHIL_KERNELS", "c") != "numpy"}


def _source_hash():
    h = hashlib.sha256()
    for name in _SOURCES:
        with open(os.path.join(_HERE, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _load():
    """Import minihil._kernels once; warn (and use NumPy) when it is missing or stale."""
    _state["checked"] = True
    try:
        from minihil import _kernels
    except ImportError as exc:
        warnings.warn(f"minihil's C kernels (minihil._kernels) are not built ({exc}); the learner runs its "
                      f"slower NumPy reference. Build them with `pip install -e .` in the minihil repository.",
                      RuntimeWarning, stacklevel=3)
        return
    if os.path.exists(os.path.join(_HERE, "kernels.c")):
        built = _kernels.ffi.string(_kernels.lib.mh_kernels_source_hash()).decode()
        if built != _source_hash():
            warnings.warn("minihil's C kernels were compiled from an older minihil/kernels.c or kernels.h; "
                          "the learner runs its NumPy reference until you rebuild with `pip install -e .`.",
                          RuntimeWarning, stacklevel=3)
            return
    _state["lib"], _state["ffi"] = _kernels.lib, _kernels.ffi


def available():
    """True when the C loops are built, up to date, and not switched off."""
    if not _state["enabled"]:
        return False
    if not _state["checked"]:
        _load()
    return _state["lib"] is not None


def use_c(enabled):
    """Switch the C loops on or off in this process; returns the previous setting."""
    previous, _state["enabled"] = _state["enabled"], bool(enabled)
    return previous


def with_c_and_reference(fn):
    """(fn() with the C loops, fn() with the NumPy references): how a test holds one against the
    other. The previous setting is restored."""
    previous = use_c(True)
    try:
        fast = fn()
        use_c(False)
        return fast, fn()
    finally:
        use_c(previous)


def lib():
    """The cffi lib of minihil._kernels (call only when ``available()``)."""
    return _state["lib"]


def ffi():
    """The cffi FFI of minihil._kernels (call only when ``available()``)."""
    return _state["ffi"]


def ptr(a):
    """A float* to a C-contiguous float32 array (or NULL for None), for passing to lib()."""
    if a is None:
        return _state["ffi"].NULL
    assert a.dtype == np.float32 and a.flags.c_contiguous, (a.dtype, a.flags)
    return _state["ffi"].from_buffer("float[]", a)


def fits(*arrays):
    """Whether every array (None is skipped) is C-contiguous float32, as the C loops need."""
    for a in arrays:  # a plain loop: this is asked on every fused node's call
        if a is not None and (a.dtype != np.float32 or not a.flags.c_contiguous):
            return False
    return True
