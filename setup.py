"""minihil: a small, readable reference implementation of HIL-SERL.

The C controller (minihil/controller.c) is compiled at install time by cffi in API mode;
see minihil/_build_controller.py.
"""
from setuptools import find_packages, setup

setup(
    name="minihil",
    version="0.1.0",
    description="A small, readable reference implementation of HIL-SERL (Luo et al. 2024)",
    python_requires=">=3.10",
    packages=find_packages(include=["minihil", "minihil.*"]),
    package_data={"minihil": ["controller.c", "controller.h", "kernels.c", "kernels.h", "weights/*.npz"]},
    install_requires=[
        "numpy>=1.24",
        "cffi>=1.15",
        # The C extension is compiled against this mujoco's headers; minihil checks the
        # version at import and says how to rebuild when it differs.
        "mujoco>=4.0.1,<4.1",
        "pillow>=9.0",
    ],
    # gym: the optional Gymnasium adapter (minihil/gym_adapter.py); minihil never imports it.
    # spacemouse: the paper's input device, for --human spacemouse (raw HID through hidapi).
    # ray: actor and learner as Ray actors on many machines (minihil/ray_roles.py; tested with 2.61).
    extras_require={"test": ["pytest>=7"], "gym": ["gymnasium>=1.0"],
                    "spacemouse": ["pyspacemouse>=1.0"], "ray": ["ray>=2.9"]},
    setup_requires=["cffi>=1.15"],
    cffi_modules=["minihil/_build_controller.py:ffibuilder", "minihil/_build_controller.py:kernels_builder"],
)
