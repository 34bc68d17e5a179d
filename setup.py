"""Builds the optional native CPU kernels (torchspline/csrc) with torch's cpp_extension.

Everything else about the package is in pyproject.toml. The extension is compiled against the torch
that is already installed, so install with ``pip install --no-build-isolation .`` (scripts/setup_env.sh
does): an isolated build environment would download another torch. If torch is not importable at
build time, or the compiler fails, the package installs without the extension and runs on the pure
torch kernels (importing it warns once, saying why).
"""

from __future__ import annotations

import os
import sys

from setuptools import setup

SOURCES = [
    "torchspline/csrc/ops.cpp",
    "torchspline/csrc/knot_ops.cpp",
    "torchspline/csrc/normal_equations.cpp",
    "torchspline/csrc/residual_kernels.cpp",
    "torchspline/csrc/bindings.cpp",
]
# -O3 for the per-query loops; -fno-math-errno lets sqrt compile to an instruction and sin/cos to one
# sincos call; -fopenmp because at::parallel_for is a header template over torch's OpenMP pool (without
# it the loops run on one thread); -march=native since the build is always on the machine that runs it
# (TORCHSPLINE_PORTABLE=1 leaves it out). No -ffast-math: NaN and infinity propagate as in the torch kernels.
FLAGS = ["-O3", "-fno-math-errno", "-fopenmp"] + ([] if os.environ.get("TORCHSPLINE_PORTABLE") else ["-march=native"])
SANITIZE = os.environ.get("TORCHSPLINE_SANITIZE")


def _libmvec() -> bool:
    """Whether to link glibc's vector math library (sin/cos of 8 query lanes per call, lanes.h): with
    -march=native on Linux, where the linker finds libmvec.so (glibc's development files)."""
    if os.environ.get("TORCHSPLINE_PORTABLE") or not sys.platform.startswith("linux"):
        return False
    import shutil
    import subprocess

    compiler = shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")
    if compiler is None:
        return False
    try:
        found = subprocess.run(
            [compiler, "-print-file-name=libmvec.so"], capture_output=True, text=True, timeout=30
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return False
    return os.path.isabs(found) and os.path.exists(found)  # e.g. "address,undefined": an instrumented build for tests


def _extensions():
    if os.environ.get("TORCHSPLINE_NO_NATIVE"):
        return [], {}
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except Exception as error:  # no torch in the build environment (an isolated pip build)
        print(f"torchspline: not building the native kernels (torch is not importable here: {error})", file=sys.stderr)
        return [], {}

    class OptionalBuild(BuildExtension):
        """A failed build (no compiler, a compiler error) leaves the pure-torch package installed
        instead of failing the install; the package says why when it is imported."""

        def run(self):
            try:
                super().run()
            except Exception as error:  # torch checks the compiler before building, so catch here
                print(
                    f"torchspline: building the native kernels failed ({type(error).__name__}: {error}); "
                    "installing without them (the torch kernels are used)",
                    file=sys.stderr,
                )
                self.extensions = []  # nothing for the (editable) wheel to collect

    compile_flags, link_flags = list(FLAGS), ["-fopenmp"]
    if _libmvec():
        compile_flags.append("-DTORCHSPLINE_LIBMVEC")
        link_flags.append("-lmvec")
    if SANITIZE:
        compile_flags = ["-O1", "-g", "-fopenmp", "-fno-omit-frame-pointer", f"-fsanitize={SANITIZE}"]
        link_flags = ["-fopenmp", f"-fsanitize={SANITIZE}"]
    ext = CppExtension(
        "torchspline._native_ops",
        SOURCES,
        extra_compile_args=compile_flags,
        extra_link_args=link_flags,
        depends=[
            "torchspline/csrc/common.h",
            "torchspline/csrc/groups.h",
            "torchspline/csrc/lanes.h",
            "torchspline/csrc/lie_kernel.h",
            "torchspline/csrc/normal_accumulate.h",
            "torchspline/csrc/parallel.h",
        ],
    )
    return [ext], {"build_ext": OptionalBuild}


ext_modules, cmdclass = _extensions()
setup(ext_modules=ext_modules, cmdclass=cmdclass)
