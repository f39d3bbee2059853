"""Build torchvol and its C++ extension ``torchvol._C``.

Install with torch already present (the extension compiles against it):

    pip install torch==2.13.0 setuptools wheel ninja
    pip install --no-build-isolation -e ".[test]"

The extension is optional: when it cannot be compiled (no compiler, or
``TORCHVOL_BUILD_EXTENSION=0``) the package installs without it and falls back
to its pure-torch paths; ``torchvol.has_extension()`` tells which you have.
"""
import os
import sys
import warnings
from glob import glob

from setuptools import find_packages, setup

try:
    import torch
    from torch.utils.cpp_extension import BuildExtension, CppExtension
except ImportError:  # torch missing from the build environment
    sys.exit(
        "torchvol: torch must be installed before building (pip install torch==2.13.0), and pip "
        "must see it: use `pip install --no-build-isolation -e .`"
    )


HERE = os.path.dirname(os.path.abspath(__file__))


class OptionalBuildExtension(BuildExtension):
    """Builds ``torchvol._C`` when it can; warns and goes on without it when it cannot."""

    def finalize_options(self):
        super().finalize_options()
        # Object files in one folder of the checkout: pip's editable installs otherwise compile in
        # a fresh temporary folder each time, so a second `pip install -e` (the README's test
        # command after its fit command) rebuilt every file; ninja now recompiles only what changed.
        self.build_temp = os.path.join(HERE, "build", f"temp-{sys.implementation.cache_tag}")

    def run(self):
        try:
            super().run()
        except Exception as error:  # noqa: BLE001 - any failure means "no extension"
            warnings.warn(f"torchvol: C++ extension not built ({error}); using the torch paths")

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as error:  # noqa: BLE001
            warnings.warn(f"torchvol: C++ extension not built ({error}); using the torch paths")


# at::parallel_for is a header template: without OpenMP flags in the extension's own
# build it silently runs serially (torch's thread count would not apply to our ops).
OPENMP = ["-fopenmp"] if sys.platform.startswith("linux") and torch.backends.openmp.is_available() else []

FIT = ["kornia", "imageio", "tqdm", "matplotlib"]

build_extension = os.environ.get("TORCHVOL_BUILD_EXTENSION", "1") != "0"
ext_modules = []
if build_extension:
    ext_modules.append(
        CppExtension(
            "torchvol._C",
            sorted(glob("cpp_ext/*.cpp")),
            # -fno-trapping-math: selects between floating-point values may be if-converted,
            # so that branch-free loops vectorise (composite.cpp); values are unchanged.
            extra_compile_args=["-O3", "-std=c++17", "-fno-trapping-math", "-ffp-contract=off"] + OPENMP,
            extra_link_args=OPENMP,
        )
    )

setup(
    name="torchvol",
    version="0.1.0",
    description="Differentiable volume rendering of the radiative transfer equation in PyTorch",
    packages=find_packages(include=["torchvol", "torchvol.*"]),
    python_requires=">=3.9",
    install_requires=["torch>=2.4", "numpy"],
    extras_require={
        # `torchvol fit / render / demo-data`: image files, SSIM, the progress bar, curves.png.
        "fit": FIT,
        "examples": FIT,
        "test": ["pytest"] + FIT,
        # Independent reference renderer for the single-scattering tests, pinned: the tests rely on
        # its scalar_rgb variant and its sampler's seeding (tests/mitsuba_reference.py).
        "mitsuba": ["mitsuba==3.9.1"],
        "bench": FIT,
    },
    entry_points={"console_scripts": ["torchvol = torchvol.fit.cli:main"]},
    ext_modules=ext_modules,
    cmdclass={"build_ext": OptionalBuildExtension.with_options(use_ninja=True)},
    zip_safe=False,
)
