"""``SurGe.infer`` over a folder of photos of mixed sizes: what CUDA graphs cost on a first call and
save on every later one.

For each token budget and decoder precision policy, the same list of images (cycling through photo
sizes: 4:3, 3:4, 16:9, 9:16, 3:2, 2:3 and 1:1 at several resolutions) runs through ``infer`` with
``cuda_graphs`` on and then off, call by call, device-synchronised. Per row:

* ``first_ms``: the mean first call of each token grid met (with graphs: two eager warm-ups, the
  captures of encoder + decoder and of the focal / shift solve, one replay; eager: the first eager
  call of that shape, cuDNN and autotuning included);
* ``steady_ms``: the median of the other calls (graphs: replays); ``grids``: distinct token grids
  (bucketed with graphs); ``captures`` and ``capture_s`` (their total time);
* ``held_gib``: memory reserved after the run beyond what it was before (the captures' pool with
  graphs), and ``peak_gib``: the peak allocated during the run.

The model is the paper's (DINOv2-L/14 + the full NAD) with random weights, or ``--weights``; the
times do not depend on the weights. The first images run before any timing so that one-off start-up
(CUDA context, library handles) is not charged to the first grid.

Examples:
  python benchmarks/bench_infer.py                                   # 2802 tokens, bf16 and fp32, 20 images
  python benchmarks/bench_infer.py --tokens 1024 2802 --precisions bf16 tf32 fp32 fp32-strict
  python benchmarks/bench_infer.py --weights checkpoints/surge-large --images 40
  python benchmarks/bench_infer.py --scale tiny --device cpu --images 4 --tokens 36   # smoke test on a CPU
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import time
from typing import Sequence

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from benchmarks import harness  # noqa: E402

NAME = "infer_graphs"
# (height, width): phone and camera photos in both orientations, screenshots, squares
PHOTO_SIZES = ((480, 640), (768, 1024), (640, 480), (1080, 1920), (720, 1280), (1920, 1080), (512, 512),
               (1000, 1500), (600, 400), (1536, 2048), (1024, 768), (1280, 720))


def build_model(args, device: torch.device):
    from surge.models.configs import surge_config, tiny_config
    from surge.models.surge import SurGe

    if args.weights:
        return SurGe.from_pretrained(args.weights, map_location=device).eval().to(device)
    torch.manual_seed(0)
    config = surge_config() if args.scale == "paper" else tiny_config()
    with torch.device(device):
        return SurGe.from_config(config).eval()


def images_for(count: int, device: torch.device, scale: str) -> list[torch.Tensor]:
    divisor = 1 if scale == "paper" else 16  # tiny: small images, the same aspect ratios
    sizes = [PHOTO_SIZES[i % len(PHOTO_SIZES)] for i in range(count)]
    return [torch.rand(3, h // divisor, w // divisor, device=device) for h, w in sizes]


def timed(call, device: torch.device) -> float:
    harness.synchronize(device)
    start = time.perf_counter()
    call()
    harness.synchronize(device)
    return (time.perf_counter() - start) * 1e3


def run_folder(model, images: Sequence[torch.Tensor], tokens: int, precision: str, graphs: bool, device) -> dict:
    cache = model.graph_cache
    cache.clear()
    # the cache's counters run over its lifetime: each row reports what its own folder added
    captures_before, failed_before = cache.captures, set(cache.failures)
    on_gpu = device.type == "cuda"
    if on_gpu:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
        reserved = torch.cuda.memory_reserved()
    options = dict(num_tokens=tokens, decoder_precision=precision, cuda_graphs=graphs)
    seen, first, steady = set(), [], []
    for image in images:
        grid = model.token_grid_for(*image.shape[-2:], tokens, decoder_precision=precision, cuda_graphs=graphs)
        milliseconds = timed(lambda: model.infer(image, **options), device)
        (steady if grid in seen else first).append(milliseconds)
        seen.add(grid)
    failures = [reason for key, reason in cache.failures.items() if key not in failed_before]
    row = {"tokens": tokens, "precision": precision, "cuda_graphs": graphs, "images": len(images), "grids": len(seen),
           "first_ms": statistics.fmean(first), "steady_ms": statistics.median(steady) if steady else float("nan"),
           "total_s": (sum(first) + sum(steady)) / 1e3, "captures": cache.captures - captures_before,
           "capture_s": sum(cache.capture_seconds.get(key, 0.0) for key in cache.keys()),  # all made by this folder
           "capture_failures": len(failures)}
    if on_gpu:
        row["held_gib"] = (torch.cuda.memory_reserved() - reserved) / 2**30
        row["peak_gib"] = torch.cuda.max_memory_allocated() / 2**30
    if failures:
        row["failure"] = failures[0]
    return row


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tokens", type=int, nargs="+", default=[2802], help="token budgets (default 2802)")
    parser.add_argument("--precisions", nargs="+", default=["bf16", "fp32"],
                        choices=["fp32-strict", "fp32", "tf32", "bf16"], help="decoder policies (default bf16 fp32)")
    parser.add_argument("--images", type=int, default=20, help="images in the folder (default 20)")
    parser.add_argument("--scale", choices=("paper", "tiny"), default="paper", help="model size with random weights")
    parser.add_argument("--weights", type=pathlib.Path, help="a checkpoint folder instead of random weights")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", type=pathlib.Path, default=harness.RESULTS, help="results folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    if args.images < 2:
        parser.error(f"--images must be >= 2 (a first call and a later one), got {args.images}")
    return args


def main(argv: Sequence[str] | None = None) -> list[dict]:
    args = parse_args(argv)
    device = torch.device(args.device)
    model = build_model(args, device)
    images = images_for(args.images, device, args.scale)
    for precision in args.precisions:  # start-up (context, handles, kernel loading) outside the rows
        model.infer(images[0], num_tokens=args.tokens[0], decoder_precision=precision, cuda_graphs=False)
    rows = []
    for tokens in args.tokens:
        for precision in args.precisions:
            for graphs in (True, False):
                rows.append(run_folder(model, images, tokens, precision, graphs, device))
                print(harness.markdown_table(rows[-1:]))
    harness.write_results(NAME, rows, device=device, out_dir=args.out,
                          extra={"sizes": [list(s) for s in PHOTO_SIZES], "scale": args.scale,
                                 "weights": str(args.weights) if args.weights else None})
    return rows


if __name__ == "__main__":
    main()
