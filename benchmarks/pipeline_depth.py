"""The na2d kernels' pipeline depth against their time, in one command.

The CUDA kernels stream key rows through ``SURGE_NA2D_STAGES`` shared-memory stages (csrc/na2d/stage.cuh),
a build-time constant. For each depth this builds the extension in its own copy of the source tree
(``SURGE_OPS_NA2D_STAGES=N python setup.py build_ext --inplace``), runs ``bench_na2d.py`` on the CUDA
kernels with that build, and prints one table: device time per (stage, dtype, pass) for every depth,
beside the floor.

Examples (on a GPU machine with nvcc):
  python benchmarks/pipeline_depth.py                              # depths 3 4 5 6, stages 128^2-512^2
  python benchmarks/pipeline_depth.py --depths 3 5 -- --stages 512 --dtypes bf16 --passes fwd

Arguments after ``--`` go to bench_na2d.py (default: ``--stages 128 256 512 --dtypes bf16 fp32
--passes fwd fwd+bwd --iters 20``; ``--impls cuda-kernels --no-fused --out ...`` are always added).
Each depth's JSON lands in ``OUT/depth-N/``, the table in ``OUT/pipeline_depth.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.harness import markdown_table  # noqa: E402

DEFAULT_BENCH_ARGS = ["--stages", "128", "256", "512", "--dtypes", "bf16", "fp32", "--passes", "fwd", "fwd+bwd",
                      "--iters", "20"]
# Not copied into a depth's tree: build outputs (each depth builds its own) and results.
IGNORED = shutil.ignore_patterns(".git", "build", "gpu_out", "*.so", "__pycache__", "*.egg-info", ".whl")


def summary(rows_by_depth: dict[int, list[dict]]) -> list[dict]:
    """One row per (stage, dtype, pass): the floor, then the device time (ms) at each depth and the best depth."""
    table: dict[tuple, dict] = {}
    for depth, rows in sorted(rows_by_depth.items()):
        for row in rows:
            if row.get("gpu_ms") is None:
                continue
            key = (row["stage"], row["dtype"], row["pass"])
            entry = table.setdefault(key, {"stage": row["stage"], "dtype": row["dtype"], "pass": row["pass"],
                                           "floor_ms": row.get("floor_ms")})
            entry[f"depth {depth} ms"] = row["gpu_ms"]
    for entry in table.values():
        times = {int(k.split()[1]): v for k, v in entry.items() if k.startswith("depth ")}
        entry["best depth"] = min(times, key=times.get)
    return list(table.values())


def header(env: dict, argv: list[str]) -> str:
    """Title and provenance of the table: card, date, this script's command, commit, versions."""
    command = " ".join(["python3", "benchmarks/pipeline_depth.py", *argv])
    return (f"# na2d pipeline depth on {env['card']} ({env['date']}; CUDA kernels, device time)\n\n"
            f"`{command}` at commit {env['commit']}, torch {env['torch']}, driver {env['driver']}.\n")


def run_depth(depth: int, work: pathlib.Path, out: pathlib.Path, bench_args: list[str]) -> dict:
    """bench_na2d's result (env and rows) for the kernels built at ``depth``."""
    tree = work / f"depth-{depth}"
    shutil.copytree(ROOT, tree, ignore=IGNORED)
    env = dict(os.environ, SURGE_OPS_NA2D_STAGES=str(depth))
    print(f"depth {depth}: building ...", flush=True)
    build = subprocess.run([sys.executable, "setup.py", "build_ext", "--inplace"], cwd=tree, env=env,
                           capture_output=True, text=True)
    if build.returncode:
        raise SystemExit(f"depth {depth}: the build failed:\n{build.stdout[-3000:]}\n{build.stderr[-3000:]}")
    results = out / f"depth-{depth}"
    env["PYTHONPATH"] = os.pathsep.join([str(tree), *filter(None, [os.environ.get("PYTHONPATH")])])
    # the copy has no .git: the rows name the commit (and dirty state) of the tree it was copied from
    env.update(GIT_DIR=str(ROOT / ".git"), GIT_WORK_TREE=str(ROOT))
    print(f"depth {depth}: timing ...", flush=True)
    subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_na2d.py"), "--impls", "cuda-kernels",
                    "--no-fused", "--out", str(results), *bench_args], cwd=tree, env=env, check=True)
    (result,) = results.glob("bench_na2d_*.json")
    return json.loads(result.read_text())


def main(argv=None) -> pathlib.Path:
    argv = sys.argv[1:] if argv is None else argv
    ours, bench_args = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, None)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--depths", type=int, nargs="+", default=[3, 4, 5, 6],
                        help="pipeline depths to build and time, each 2..8 (default: 3 4 5 6)")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "gpu_out" / "pipeline_depth",
                        help="results folder (default: gpu_out/pipeline_depth)")
    args = parser.parse_args(ours)
    bad = [d for d in args.depths if not 2 <= d <= 8]
    if bad:
        parser.error(f"--depths: {bad} outside 2..8 (csrc/na2d/stage.cuh's bound)")
    if shutil.which("nvcc") is None:
        raise SystemExit("pipeline_depth: needs nvcc and a CUDA build of torch (each depth is a build)")
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="pipeline_depth_") as work:
        results = {depth: run_depth(depth, pathlib.Path(work), args.out, bench_args or DEFAULT_BENCH_ARGS)
                   for depth in args.depths}
    table = markdown_table(summary({depth: result["rows"] for depth, result in results.items()}))
    path = args.out / "pipeline_depth.md"
    path.write_text(header(next(iter(results.values()))["env"], argv) + f"\n{table}\n")
    print(table)
    return path


if __name__ == "__main__":
    main()
