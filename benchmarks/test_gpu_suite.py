"""benchmarks/gpu_suite.sh's presets resolve to runs whose every benchmark has its arguments and limit,
and whose scripts take those arguments (checked by parsing them, without a GPU)."""

from __future__ import annotations

import importlib
import pathlib
import shlex
import subprocess

import pytest

SUITE = pathlib.Path(__file__).with_name("gpu_suite.sh")


def resolved(preset: str) -> dict[str, str]:
    done = subprocess.run(["bash", str(SUITE)], env={"PATH": "/usr/bin:/bin", "SUITE_PRESET": preset, "SUITE_DRY_RUN": "1"},
                          capture_output=True, text=True, check=True)
    return dict(line.split("=", 1) for line in done.stdout.splitlines())


@pytest.mark.parametrize("preset", ["tma", "general", "captured", "host", "train", "trainstep", "baseline"])
def test_every_preset_benchmark_has_arguments_its_script_accepts(preset):
    variables = resolved(preset)
    assert variables["SUITE_DEADLINE"] and int(variables["SUITE_DEADLINE"]) <= 580  # inside one 600 s call
    for bench in variables["BENCHES"].split():
        name, _, label = bench.partition("@")
        label = (label or name).upper()
        args = shlex.split(variables[f"BENCH_ARGS_{label}"])
        assert variables[f"LIMIT_BENCH_{label}"], bench
        module = importlib.import_module(f"benchmarks.bench_{name}")
        module.parse_args([*args, "--device", "cpu"])  # the arguments as given; no GPU asked for here


def test_an_unknown_preset_is_refused_by_name():
    done = subprocess.run(["bash", str(SUITE)], env={"PATH": "/usr/bin:/bin", "SUITE_PRESET": "fast"},
                          capture_output=True, text=True)
    assert done.returncode == 2 and "SUITE_PRESET 'fast'" in done.stderr
