"""Builds ``surge_ops._C`` from ``csrc/`` when it can, and says which way it went.

* torch importable, a CUDA build of it, and nvcc found -> compile the CUDA kernels.
* otherwise -> the pure-Python package (Triton and torch backends), with one line saying why.

The C++ standard is the one torch's own headers require (``tools/cxx_standard.py``: C++17 for torch 2.13,
C++20 for torch 2.14), for the host compiler and nvcc alike. A compiler that refuses it, or a compilation
that fails, also installs the pure-Python package, with one line saying why.

``SURGE_OPS_FORCE_CUDA=1`` makes a failed precondition or compilation an error instead of a fallback;
``SURGE_OPS_NO_CUDA=1`` skips the extension; ``TORCH_CUDA_ARCH_LIST`` picks targets (default 9.0);
``SURGE_OPS_NA2D_STAGES=N`` sets the na2d kernels' pipeline depth (default 3, for tuning).
The outcome lands in ``surge_ops/_build_info.py`` (``surge_ops.build_info()``) of the installed package.
Before compiling, ``csrc/common/limits.h`` is regenerated from ``surge_ops/_limits.py`` (``tools/gen_limits.py``).
"""

import glob
import os
import shutil
import subprocess
import sys

from setuptools import setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

ROOT = os.path.dirname(os.path.abspath(__file__))
COMPILE_COMMAND = "pip install --no-build-isolation ."
sys.path.insert(0, os.path.join(ROOT, "tools"))
from cxx_standard import compiler_refusal, required_standard  # noqa: E402  (the path above)
import gen_limits  # noqa: E402  (the path above)


def forced() -> bool:
    return os.environ.get("SURGE_OPS_FORCE_CUDA") == "1"


def nvcc_toolkit_root() -> str | None:
    """The CUDA toolkit the ``nvcc`` on PATH belongs to, as nvcc itself reports it (``TOP`` in its
    ``--dryrun`` listing), or None."""
    nvcc = shutil.which("nvcc")
    if nvcc is None:
        return None
    try:
        listing = subprocess.run([nvcc, "--dryrun", "-x", "cu", "-c", os.devnull, "-o", os.devnull],
                                 capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    for line in (listing.stdout + listing.stderr).splitlines():
        if line.startswith("#$ TOP="):
            return os.path.realpath(line.split("=", 1)[1].strip())
    return None


def point_torch_at_the_toolkit() -> None:
    """torch takes CUDA_HOME to be the parent of the folder holding ``nvcc``, which is wrong when that
    nvcc is a wrapper or link outside the toolkit (``/usr/local/bin/nvcc`` running
    ``/usr/local/cuda-13.0/bin/nvcc``): the link then misses ``libcudart``. Unless the user set
    CUDA_HOME or CUDA_PATH, the toolkit nvcc reports is used."""
    if os.environ.get("CUDA_HOME") or os.environ.get("CUDA_PATH"):
        return
    root = nvcc_toolkit_root()
    if root and os.path.isfile(os.path.join(root, "include", "cuda_runtime.h")):
        os.environ["CUDA_HOME"] = root


def extension_plan():
    """(torch.utils.cpp_extension or None, the C++ standard, reason for skipping)."""
    if os.environ.get("SURGE_OPS_NO_CUDA") == "1":
        return None, None, "SURGE_OPS_NO_CUDA=1 is set"
    point_torch_at_the_toolkit()  # before cpp_extension reads CUDA_HOME at its import
    try:
        import torch
        from torch.utils import cpp_extension
    except ImportError:
        return None, None, (
            "torch is not importable in this build environment (pip's isolated build); "
            f"to compile the CUDA kernels run `{COMPILE_COMMAND}` with a CUDA build of torch installed"
        )
    if torch.version.cuda is None:
        return None, None, f"torch {torch.__version__} is not a CUDA build"
    if cpp_extension.CUDA_HOME is None:
        return None, None, "nvcc was not found (set CUDA_HOME or put nvcc on PATH)"
    standard = required_standard(cpp_extension.include_paths())
    refusal = toolchain_refusal(cpp_extension, standard)
    if refusal is not None:
        return None, standard, f"torch {torch.__version__}'s headers require {standard}, but {refusal}"
    return cpp_extension, standard, None


def toolchain_refusal(cpp_extension, standard: str | None) -> str | None:
    """Why nvcc or the host compiler cannot compile ``standard``, or None (also when torch names none)."""
    if standard is None:
        return None
    nvcc = os.path.join(cpp_extension.CUDA_HOME, "bin", "nvcc")
    host = os.environ.get("CXX", "c++").split()
    return compiler_refusal([nvcc], standard) or compiler_refusal(host, standard)


def extension_modules(cpp_extension, standard: str | None):
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "9.0")
    gen_limits.main([])  # csrc/common/limits.h from surge_ops/_limits.py, the one table of the kernels' limits
    sources = sorted(
        os.path.relpath(p, ROOT)
        for pattern in ("csrc/**/*.cpp", "csrc/**/*.cu")
        for p in glob.glob(os.path.join(ROOT, pattern), recursive=True)
    )
    std = [f"-std={standard}"] if standard else []  # none: torch's BuildExtension adds its default
    nvcc = ["-O3", *std, "-lineinfo", "--expt-relaxed-constexpr"]
    stages = os.environ.get("SURGE_OPS_NA2D_STAGES")
    if stages:  # pipeline depth of the na2d kernels (csrc/na2d/stage.cuh), for tuning
        nvcc.append(f"-DSURGE_NA2D_STAGES={int(stages)}")
    if os.environ.get("SURGE_OPS_PTXAS_VERBOSE") == "1":
        nvcc.append("-Xptxas=-v")  # registers, shared memory and spills of every kernel
    flags = {"cxx": ["-O3", *std], "nvcc": nvcc}
    return [cpp_extension.CUDAExtension("surge_ops._C", sources, include_dirs=[os.path.join(ROOT, "csrc")], extra_compile_args=flags)]


cpp_extension, cxx_standard, skip_reason = extension_plan()
BUILD_INFO = {"compiled": cpp_extension is not None, "reason": skip_reason, "cxx_standard": cxx_standard}
STD_FLAG = f"-std={cxx_standard}" if cxx_standard else "torch's default -std"


def install_without_extension(reason: str) -> None:
    if forced():
        sys.exit(f"surge_ops: SURGE_OPS_FORCE_CUDA=1 but the CUDA extension cannot be built: {reason}")
    print(f"surge_ops: installing without the CUDA extension ({reason}); "
          "the Triton and torch backends are available", file=sys.stderr)
    BUILD_INFO.update(compiled=False, reason=reason)


def write_build_info(command) -> None:
    """Into the package the install will import: the source tree for editable and in-place builds (a
    wheel built later from the same tree leaves theirs alone), else the build directory."""
    in_place = getattr(command, "editable_mode", False) or getattr(command, "inplace", False)
    package = os.path.join(ROOT if in_place else command.build_lib, "surge_ops")
    os.makedirs(package, exist_ok=True)
    with open(os.path.join(package, "_build_info.py"), "w") as f:
        f.write("# Written by setup.py at build time.\n")
        f.write(f"BUILD_INFO = {dict(BUILD_INFO, arch_list=os.environ.get('TORCH_CUDA_ARCH_LIST'))!r}\n")


class BuildPyWithInfo(build_py):
    def run(self):
        super().run()
        write_build_info(self)


def falling_back(build_extension):
    """``build_extension`` whose failure installs the package without ``surge_ops._C``, saying why."""

    class BuildOrFallBack(build_extension):
        def run(self):
            try:
                super().run()
            # ninja, distutils and a missing tool each fail with an exception type of their own.
            except Exception as error:  # noqa: BLE001
                import torch

                message = (str(error).strip().splitlines() or [type(error).__name__])[0]
                install_without_extension(
                    f"compiling surge_ops._C with {STD_FLAG} against torch {torch.__version__} failed: "
                    f"{message} (the compiler's messages are above)")
                self.extensions = []  # nothing built: nothing for the wheel or the editable install to copy
            write_build_info(self)

    return BuildOrFallBack


ext_modules = []
if cpp_extension is None:
    install_without_extension(skip_reason)
    build_extension = build_ext
else:
    print(f"surge_ops: compiling the CUDA extension surge_ops._C for TORCH_CUDA_ARCH_LIST="
          f"{os.environ.get('TORCH_CUDA_ARCH_LIST', '9.0')} with {STD_FLAG}",
          file=sys.stderr)
    ext_modules = extension_modules(cpp_extension, cxx_standard)
    build_extension = cpp_extension.BuildExtension.with_options(use_ninja=True)

setup(ext_modules=ext_modules, cmdclass={"build_py": BuildPyWithInfo, "build_ext": falling_back(build_extension)})
