"""Builds ``surge_ops._C`` from ``csrc/`` when it can, and says which way it went.

* torch importable, a CUDA build of it, and nvcc found -> compile the CUDA kernels.
* otherwise -> the pure-Python package (Triton and torch backends), with one line saying why.

``SURGE_OPS_FORCE_CUDA=1`` makes a failed precondition an error instead of a fallback;
``SURGE_OPS_NO_CUDA=1`` skips the extension; ``TORCH_CUDA_ARCH_LIST`` picks targets (default 9.0);
``SURGE_OPS_NA2D_STAGES=N`` sets the na2d kernels' pipeline depth (default 3, for tuning).
"""

import glob
import os
import sys

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = os.path.dirname(os.path.abspath(__file__))
COMPILE_COMMAND = "pip install --no-build-isolation ."


def extension_plan():
    """(torch.utils.cpp_extension or None, reason for skipping)."""
    if os.environ.get("SURGE_OPS_NO_CUDA") == "1":
        return None, "SURGE_OPS_NO_CUDA=1 is set"
    try:
        import torch
        from torch.utils import cpp_extension
    except ImportError:
        return None, (
            "torch is not importable in this build environment (pip's isolated build); "
            f"to compile the CUDA kernels run `{COMPILE_COMMAND}` with a CUDA build of torch installed"
        )
    if torch.version.cuda is None:
        return None, f"torch {torch.__version__} is not a CUDA build"
    if cpp_extension.CUDA_HOME is None:
        return None, "nvcc was not found (set CUDA_HOME or put nvcc on PATH)"
    return cpp_extension, None


def extension_modules(cpp_extension):
    os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "9.0")
    sources = sorted(
        os.path.relpath(p, ROOT)
        for pattern in ("csrc/**/*.cpp", "csrc/**/*.cu")
        for p in glob.glob(os.path.join(ROOT, pattern), recursive=True)
    )
    nvcc = ["-O3", "-std=c++17", "-lineinfo", "--expt-relaxed-constexpr"]
    stages = os.environ.get("SURGE_OPS_NA2D_STAGES")
    if stages:  # pipeline depth of the na2d kernels (csrc/na2d/stage.cuh), for tuning
        nvcc.append(f"-DSURGE_NA2D_STAGES={int(stages)}")
    if os.environ.get("SURGE_OPS_PTXAS_VERBOSE") == "1":
        nvcc.append("-Xptxas=-v")  # registers, shared memory and spills of every kernel
    flags = {"cxx": ["-O3", "-std=c++17"], "nvcc": nvcc}
    return [cpp_extension.CUDAExtension("surge_ops._C", sources, include_dirs=[os.path.join(ROOT, "csrc")], extra_compile_args=flags)]


def write_build_info(compiled: bool, reason: str | None) -> None:
    path = os.path.join(ROOT, "surge_ops", "_build_info.py")
    with open(path, "w") as f:
        f.write("# Written by setup.py at build time.\n")
        f.write(f"BUILD_INFO = {{'compiled': {compiled!r}, 'reason': {reason!r}, "
                f"'arch_list': {os.environ.get('TORCH_CUDA_ARCH_LIST')!r}}}\n")


cpp_extension, skip_reason = extension_plan()
cmdclass = {"build_py": build_py}
ext_modules = []
if cpp_extension is None:
    if os.environ.get("SURGE_OPS_FORCE_CUDA") == "1":
        sys.exit(f"surge_ops: SURGE_OPS_FORCE_CUDA=1 but the CUDA extension cannot be built: {skip_reason}")
    print(f"surge_ops: installing without the CUDA extension ({skip_reason}); "
          "the Triton and torch backends are available", file=sys.stderr)
    write_build_info(False, skip_reason)
else:
    print(f"surge_ops: compiling the CUDA extension surge_ops._C for TORCH_CUDA_ARCH_LIST="
          f"{os.environ.get('TORCH_CUDA_ARCH_LIST', '9.0')}", file=sys.stderr)
    ext_modules = extension_modules(cpp_extension)
    cmdclass["build_ext"] = cpp_extension.BuildExtension.with_options(use_ninja=True)
    write_build_info(True, None)

setup(ext_modules=ext_modules, cmdclass=cmdclass)
