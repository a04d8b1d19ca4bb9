"""How much each difference between the metric protocols moves the numbers (docs/metrics.md's table).

Starting from ``"moge"`` (MoGe's evaluation), each row switches one field of the protocol to this
project's choice and reports the relative change of every metric it touches, over synthetic scenes
with holes; ``grid`` also reports the share of grid cells whose pixel differs and, for the training
losses, the change of L_glob and L_loc at their default grids. Predictions are the labels under a
smooth distortion, a scale, a shift and pixel noise; ``objective`` uses them rounded to bf16 (ties),
``denominators`` scenes scaled to ``--small-scale`` of their size, ``delta1`` ones with the nearest
``--behind`` fraction of their depths predicted just behind the camera.

Examples:
  python benchmarks/protocol_differences.py                       # 3 scenes at 240x320 and 480x640
  python benchmarks/protocol_differences.py --sizes 480x640 --scenes 5 --output table.md
Runs on the CPU (minutes: every alignment is 64 x 64 anchors of 64 x 64 points).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import statistics
import sys

import torch
from tqdm import tqdm

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from surge.data.synthetic import render_scene  # noqa: E402
from surge.geometry.grids import grid_sources  # noqa: E402
from surge.losses import DEFAULT_TERMS, focal_from_intrinsics, global_point_loss, local_point_loss  # noqa: E402
from surge.metrics import PROTOCOLS, evaluate_sample  # noqa: E402

MOGE, SURGE = PROTOCOLS["moge"], PROTOCOLS["surge"]
METRICS = ("abs_rel_glob", "abs_rel_loc", "depth_abs_rel", "depth_delta1", "points_delta1")
# One row per difference: the moge protocol with that one field switched to surge's, and what it touches.
SWITCHES = {
    "grid": ({"grid": SURGE.grid}, METRICS),
    "instances": ({"instances_on_global_grid": SURGE.instances_on_global_grid}, ("abs_rel_loc",)),
    "denominators": ({"relative_eps": SURGE.relative_eps}, ("abs_rel_glob", "depth_abs_rel")),
    "delta1": ({"behind_camera_is_outlier": SURGE.behind_camera_is_outlier}, ("depth_delta1",)),
    "objective": ({"objective": SURGE.objective}, ("abs_rel_glob", "abs_rel_loc", "depth_abs_rel")),
}


def parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like HxW (e.g. 480x640), got {text!r}") from None
    return height, width


def scene(seed: int, size: tuple[int, int], holes: float):
    s = render_scene(seed, *size)
    g = torch.Generator().manual_seed(seed)
    mask = torch.from_numpy(s["mask"]) & (torch.rand(size, generator=g) > holes)
    gt = torch.where(mask[..., None], torch.from_numpy(s["points"]).double(), 1.0)
    return gt, mask, torch.from_numpy(s["instances"]).long(), torch.from_numpy(s["intrinsics"]).double(), g


def prediction(gt: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    height, width = gt.shape[:2]
    ii, jj = torch.meshgrid(torch.linspace(0, math.pi, height, dtype=torch.float64),
                            torch.linspace(0, math.pi, width, dtype=torch.float64), indexing="ij")
    distortion = 1 + 0.05 * torch.sin(ii + 2 * jj)[..., None]
    noise = 0.01 * torch.randn(gt.shape, generator=g, dtype=torch.float64)
    return 0.8 * gt * distortion * (1 + noise) + torch.tensor([0.05, -0.1, 0.3], dtype=torch.float64)


def relative_change(switched: dict, moge: dict, names) -> dict[str, float]:
    return {name: abs(switched[name] / moge[name] - 1) for name in names
            if name in moge and not math.isnan(moge[name]) and moge[name] != 0}


def behind_the_camera(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, fraction: float) -> torch.Tensor:
    """``pred`` with the nearest ``fraction`` of valid depths put just behind the camera (few and
    near enough that the robust alignment leaves them there)."""
    depth = torch.where(mask, gt[..., 2], math.inf)
    nearest = depth <= torch.quantile(gt[..., 2][mask], fraction)
    pred = pred.clone()
    pred[..., 2] = torch.where(nearest, -0.01 * pred[..., 2].abs(), pred[..., 2])
    return pred


def loss_changes(gt, mask, intrinsics, pred) -> dict[str, float]:
    """Relative change of L_glob and L_loc (default grids) from MoGe's grid rule to ours."""
    batch = [t[None] for t in (pred, gt, mask)]
    focal = focal_from_intrinsics(intrinsics[None])
    changes = {}
    values = {}
    for rule in ("moge", "surge"):
        glob, scale = global_point_loss(*batch, align_resolution=DEFAULT_TERMS["glob"].align_resolution, protocol=rule)
        values[rule, "L_glob"] = float(glob[0])
        for name in ("loc4", "loc16", "loc64"):
            term = DEFAULT_TERMS[name]
            loc = local_point_loss(*batch, focal, scale, level=term.level, align_resolution=term.align_resolution,
                                   num_patches=term.num_patches, generators=[torch.Generator().manual_seed(0)], protocol=rule)
            values[rule, f"L_{name}"] = float(loc[0])
    for (rule, name), value in values.items():
        if rule == "moge" and value:
            changes[name] = abs(values["surge", name] / value - 1)
    return changes


def measure(sizes, scenes: int, holes: float, small_scale: float, behind: float, resolution: int = 64, seed: int = 0,
            progress: bool = False):
    """``{row: {quantity: [relative changes over scenes and sizes]}}``."""
    rows: dict[str, dict[str, list[float]]] = {name: {} for name in ("cells", *SWITCHES, "losses")}

    def add(row, changes):
        for name, value in changes.items():
            rows[row].setdefault(name, []).append(value)

    work = [(size, index) for size in sizes for index in range(seed, seed + scenes)]
    for size, index in tqdm(work, desc="scenes", disable=not progress):
        gt, mask, instances, intrinsics, g = scene(index, size, holes)
        pred = prediction(gt, g)
        (a, va), (b, vb) = (grid_sources(mask, (resolution, resolution), rule) for rule in ("moge", "surge"))
        add("cells", {f"{size[0]}x{size[1]}": float(((va != vb) | (va & (a != b))).double().mean())})
        plain = (pred, gt)
        inputs = {
            "grid": plain, "instances": plain, "objective": (pred.to(torch.bfloat16).double(), gt),
            "denominators": (pred * small_scale, gt * small_scale), "delta1": (behind_the_camera(pred, gt, mask, behind), gt),
        }
        baselines = {}  # rows on the same input share MoGe's values
        for row, (switch, names) in SWITCHES.items():
            p, t = inputs[row]
            if id(p) not in baselines:
                baselines[id(p)] = evaluate_sample(p, t, mask, instances, resolution, MOGE)
            moge = baselines[id(p)]
            switched = evaluate_sample(p, t, mask, instances, resolution, dataclasses.replace(MOGE, name=row, **switch))
            add(row, relative_change(switched, moge, names))
        add("losses", loss_changes(gt, mask, intrinsics, pred))
    return rows


def table(rows) -> str:
    """Markdown: per row and quantity the high median and the largest value over scenes and sizes."""
    lines = ["| difference | quantity | median | max |", "| --- | --- | --- | --- |"]
    for row, quantities in rows.items():
        for name, values in quantities.items():
            lines.append(f"| {row} | {name} | {statistics.median_high(values):.1e} | {max(values):.1e} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__[__doc__.index("Examples:"):],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=parse_size, nargs="+", default=[(240, 320), (480, 640)], metavar="HxW")
    parser.add_argument("--scenes", type=int, default=3, help="synthetic scenes per size (default 3)")
    parser.add_argument("--holes", type=float, default=0.2, help="fraction of valid pixels dropped at random (0.2)")
    parser.add_argument("--small-scale", type=float, default=1e-3, help="scene scale for the denominators row (1e-3)")
    parser.add_argument("--behind", type=float, default=0.04, help="share of depths behind the camera (0.04)")
    parser.add_argument("--resolution", type=int, default=64, help="metric alignment grid side (MoGe: 64)")
    parser.add_argument("--output", type=pathlib.Path, metavar="FILE.md", help="also write the table here")
    args = parser.parse_args(argv)
    text = table(measure(args.sizes, args.scenes, args.holes, args.small_scale, args.behind, args.resolution, progress=True))
    print(text)
    if args.output:
        args.output.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
