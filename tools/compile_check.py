"""Compile every csrc/ source for sm_90 and sm_80 (no link) against the installed torch's headers, with the
C++ standard those headers require: catches C++/CUDA errors on machines without a GPU."""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from concurrent.futures import ThreadPoolExecutor

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))
from cxx_standard import compiler_refusal, required_standard  # noqa: E402  (the path above)


def main() -> int:
    nvcc = shutil.which("nvcc")
    if nvcc is None:
        print("compile-check: nvcc not found, skipped")
        return 0
    import torch
    import torch.utils.cpp_extension as ext

    standard = required_standard(ext.include_paths())
    print(f"compile-check: torch {torch.__version__}, -std={standard or '(nvcc default)'} as torch's headers require")
    refusal = standard and compiler_refusal([nvcc], standard)
    if refusal:
        print(f"compile-check: FAILED, torch's headers require {standard} but {refusal}")
        return 1
    includes = [str(ROOT / "csrc"), sysconfig.get_paths()["include"], *ext.include_paths()]
    abi = int(torch._C._GLIBCXX_USE_CXX11_ABI)
    std = [f"-std={standard}"] if standard else []
    flags = [*std, "-O1", "--expt-relaxed-constexpr", "-DTORCH_EXTENSION_NAME=_C", f"-D_GLIBCXX_USE_CXX11_ABI={abi}"]
    # sm_90 is what `pip install` builds by default; sm_80 must keep compiling.
    arches = os.environ.get("SURGE_OPS_CHECK_ARCHES", "90,80").split(",")
    sources = sorted([*ROOT.glob("csrc/**/*.cu"), *ROOT.glob("csrc/**/*.cpp")])
    jobs = [(src, arch) for src in sources for arch in (arches if src.suffix == ".cu" else ["host"])]

    with tempfile.TemporaryDirectory() as tmp:
        def compile_one(job):
            src, arch = job
            target = [] if arch == "host" else [f"-gencode=arch=compute_{arch},code=sm_{arch}"]
            obj = os.path.join(tmp, f"{src.stem}_{arch}.o")
            cmd = [nvcc, *flags, *target, *[f"-I{p}" for p in includes], "-c", str(src), "-o", obj]
            return job, subprocess.run(cmd, capture_output=True, text=True)

        failures = 0
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            for (src, arch), done in pool.map(compile_one, jobs):
                print(f"compile-check: {src.relative_to(ROOT)} [{arch}] {'ok' if done.returncode == 0 else 'FAILED'}", flush=True)
                if done.returncode:
                    failures += 1
                    print(done.stderr[-4000:])
    print(f"compile-check: {len(jobs)} compilations of {len(sources)} sources, {failures} failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
