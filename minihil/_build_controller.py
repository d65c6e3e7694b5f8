"""cffi (API mode) builders of ``minihil._controller`` (minihil/controller.c) and of
``minihil._kernels`` (minihil/kernels.c, the learner's LayerNorm and Adam loops).

Run by setuptools at install time (``cffi_modules`` in setup.py): ``pip install -e .`` from the
repository builds ``minihil/_controller*.so`` in place. That is the one way to build it (a second
build by hand could leave two differently named copies, and Python would pick one by suffix).

How it is put together, and why:
- It compiles against the C headers that the mujoco wheel ships (``mujoco/include``), so the
  build needs mujoco installed (pyproject.toml lists it as a build requirement).
- It does **not** link libmujoco: the mj_* symbols stay undefined in the shared object. With
  ``pip install -e .`` the build runs in a temporary isolated environment whose mujoco disappears
  afterwards, so linking (or an rpath) into it would leave a broken extension. Instead
  ``minihil.controller.load_extension`` loads the *running* mujoco's ``libmujoco.so.*`` with
  ``RTLD_GLOBAL`` before importing the extension, and checks ``mh_header_version()`` (the
  ``mjVERSION_HEADER`` compiled in) against ``mujoco.mj_version()``, and ``mh_source_hash()``
  against the C files on disk (an editable install whose controller.c was edited must be rebuilt).
- The learner's kernels are a second, separate module (``kernels_builder``), built by the same
  install step: they need neither MuJoCo nor its library, so that the autodiff engine (layer 0)
  can load them without loading MuJoCo. ``-fopenmp-simd`` lets the compiler vectorise the row
  sums (``#pragma omp simd reduction``) without ``-ffast-math``'s license to reorder everything
  else; no OpenMP runtime is linked. ``-fno-math-errno`` lets ``sqrtf`` be one vector
  instruction (it never sees a negative number here), and ``-fno-trapping-math`` lets the tanh
  loop compute both of its branches and select (no floating-point trap is ever enabled); neither
  changes how any operation rounds. ``minihil.autodiff`` falls back to its NumPy reference when
  the module is missing or was built from other sources.
"""
import hashlib
import os
import re
import sys

from cffi import FFI

HERE = os.path.dirname(os.path.abspath(__file__))


def header_cdef(name: str, prelude: str = "") -> str:
    """cffi's declarations of ``minihil/<name>``, read from the header itself, so that each
    prototype is written once: the header without its comments, its include guard and its
    ``#include`` lines (cffi's cdef takes declarations and integer ``#define``s only), after
    ``prelude`` (declarations the header gets from the files it includes)."""
    with open(os.path.join(HERE, name)) as f:
        text = f.read()
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    text = re.sub(r"//[^\n]*", "", text)
    keep = [line for line in text.splitlines()
            if not line.lstrip().startswith("#") or re.match(r"\s*#define\s+\w+\s+\d+\s*$", line)]
    return prelude + "\n".join(keep)


# controller.h includes mujoco.h; the prototypes need only the two structs' names from it.
CDEF = header_cdef("controller.h", "typedef struct mjModel_ mjModel;\ntypedef struct mjData_ mjData;\n"
                                   "const char* mh_source_hash(void);\n")


def source_hash(folder: str = HERE, names=("controller.h", "controller.c")) -> str:
    """sha256 of controller.c and controller.h (or of ``names``): compiled into the extension, and
    compared at import with the files on disk, so an edited C file is never silently ignored."""
    h = hashlib.sha256()
    for name in names:
        with open(os.path.join(folder, name), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def _mujoco_include_dir() -> str:
    import mujoco  # noqa: needs the wheel at build time for its headers only

    include = os.path.join(os.path.dirname(mujoco.__file__), "include")
    if not os.path.exists(os.path.join(include, "mujoco", "mujoco.h")):
        raise RuntimeError(f"mujoco's C headers were not found under {include}; install the mujoco "
                           f"wheel (pip install 'mujoco>=4.0.1,<4.1') and rebuild")
    return include


# On macOS a shared object must say that undefined symbols are resolved when it is loaded.
_link_args = ["-undefined", "dynamic_lookup"] if sys.platform == "darwin" else []

ffibuilder = FFI()
ffibuilder.cdef(CDEF)
ffibuilder.set_source(
    "minihil._controller",
    '#include "controller.h"\n'
    f'const char* mh_source_hash(void) {{ return "{source_hash()}"; }}\n',
    sources=[os.path.relpath(os.path.join(HERE, "controller.c"))],
    include_dirs=[HERE, _mujoco_include_dir()],
    extra_compile_args=["-O2", "-std=c99"],
    extra_link_args=_link_args,
    libraries=[] if sys.platform == "win32" else ["m"],  # sqrt, atan2
)

KERNELS_CDEF = header_cdef("kernels.h")
KERNEL_SOURCES = ("kernels.h", "kernels.c")

kernels_builder = FFI()
kernels_builder.cdef(KERNELS_CDEF)
kernels_builder.set_source(
    "minihil._kernels",
    '#include "kernels.h"\n'
    f'const char* mh_kernels_source_hash(void) {{ return "{source_hash(names=KERNEL_SOURCES)}"; }}\n',
    sources=[os.path.relpath(os.path.join(HERE, "kernels.c"))],
    include_dirs=[HERE],
    extra_compile_args=["-O3", "-std=c99", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math"] if sys.platform != "win32" else ["/O2"],
    libraries=[] if sys.platform == "win32" else ["m"],  # sqrtf
)
