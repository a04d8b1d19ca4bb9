"""The C++ standard to compile against torch with, read from the guards in torch's own headers.

torch's umbrella headers refuse older compilers with ``#if __cplusplus < 201703L`` / ``#error C++17 or
later ...`` (torch 2.13) or ``< 202002L`` / C++20 (torch 2.14). The guard is the requirement itself, so
reading it follows torch wherever it moves, with no table of torch versions. Both ``setup.py`` and
``tools/compile_check.py`` import this file; it needs nothing but the standard library.
"""

from __future__ import annotations

import os
import re
import subprocess

# The headers every extension source reaches (torch/extension.h includes both).
GUARDED_HEADERS = ("ATen/ATen.h", "torch/all.h")
# `__cplusplus < N` directly followed by an #error: a requirement, not a feature test.
GUARD = re.compile(r"__cplusplus\s*<\s*(\d+)L?\s*\n\s*#\s*error\b")
# The value of __cplusplus each standard defines (ISO C++), oldest first.
STANDARD_VALUES = {"c++11": 201103, "c++14": 201402, "c++17": 201703, "c++20": 202002, "c++23": 202302}


def guard_values(include_dirs: list[str]) -> list[int]:
    """Every ``__cplusplus`` minimum that the guarded headers found in ``include_dirs`` enforce."""
    values = []
    for directory in include_dirs:
        for header in GUARDED_HEADERS:
            path = os.path.join(directory, header)
            if os.path.isfile(path):
                with open(path, encoding="utf-8", errors="replace") as f:
                    values += [int(v) for v in GUARD.findall(f.read())]
    return values


def standard_for(value: int) -> str:
    """The oldest standard whose ``__cplusplus`` is at least ``value`` (a draft value such as 201709
    means the standard it led to)."""
    for name, defined in STANDARD_VALUES.items():
        if defined >= value:
            return name
    raise ValueError(f"__cplusplus >= {value} is newer than every standard known here ({', '.join(STANDARD_VALUES)})")


def required_standard(include_dirs: list[str]) -> str | None:
    """The ``-std=`` value (``"c++17"``, ``"c++20"``) torch's headers in ``include_dirs`` require, or
    None when they carry no guard (then torch's own build logic picks the flag)."""
    values = guard_values(include_dirs)
    return standard_for(max(values)) if values else None


def torch_include_dirs() -> list[str]:
    from torch.utils import cpp_extension

    return cpp_extension.include_paths()


def compiler_refusal(command: list[str], standard: str) -> str | None:
    """None when ``command`` (a C++ compiler or nvcc) accepts ``-std=standard``, else its first error
    line: asked before the build, so a compiler that is too old fails in one line, not in 900."""
    language = ["-x", "cu"] if os.path.basename(command[0]).startswith("nvcc") else ["-x", "c++"]
    try:
        done = subprocess.run([*command, f"-std={standard}", *language, "-E", os.devnull, "-o", os.devnull],
                              capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as error:
        return f"{command[0]} could not be run ({error})"
    if done.returncode == 0:
        return None
    lines = [line.strip() for line in (done.stderr or done.stdout).splitlines() if line.strip()]
    return f"{command[0]} -std={standard}: {lines[0] if lines else f'exit status {done.returncode}'}"
