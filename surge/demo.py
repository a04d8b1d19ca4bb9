"""``python -m surge.demo`` (``make demo``): SurGe end to end in a few minutes, on a CPU if need be.

1. Renders held-out synthetic scenes and writes them as a MoGe-format benchmark folder.
2. Trains a small SurGe (a 4-block ViT encoder and the five-stage NAD with narrow widths) on freshly
   rendered synthetic scenes for a fixed time budget, with the paper's losses for synthetic labels
   (L_glob + L_loc,4 + L_loc,16 + 10 L_pgm; at this image size L_loc,64's patches would hold fewer
   than the points a patch needs, so it is left out).
3. Evaluates the untrained and the trained model on the held-out folder (AbsRel_glob, AbsRel_loc,
   MAE_normal), and writes, for one held-out scene, the predicted depth and normals (PNG), a coloured
   PLY point cloud, and the loss curve, into one folder whose path it prints.

Small models run fastest on one thread (their ops are too small to share), hence ``--threads 1``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from surge.data.moge_format import MoGeBenchmark, write_benchmark
from surge.data.synthetic import render_scene
from surge.train.config import config_from_dict
from surge.train.evaluate import evaluate_model
from surge.train.schedule import LRSchedule
from surge.train.trainer import Trainer

WIDTHS = [64, 32, 32, 16, 16]
MODEL = {
    "encoder": {"type": "DINOv2Encoder", "backbone": {"embed_dim": 96, "depth": 4, "num_heads": 3},
                "intermediate_layers": 2, "dim_out": WIDTHS[0]},
    "points_head": {"type": "NAD", "dim_in": [WIDTHS[0] + 2, 2, 2, 2, 2], "dim_out": [None, None, None, None, 3],
                    "embed_dim": WIDTHS, "depth": 1, "head_dim": 16, "kernel_size": 5},
    "num_tokens_range": [36, 36],
}
NUM_TOKENS = 36  # a 6 x 6 token grid: the decoder's first stage must hold a 5 x 5 window
HELD_OUT_SEED = 10_000


def demo_config(output_dir: Path, steps: int, seed: int) -> dict:
    return {
        "output_dir": str(output_dir / "run"), "seed": seed, "steps": steps, "batch_size": 4,
        "checkpoint_every": 0, "keep_checkpoints": 1, "log_every": 1, "model": MODEL,
        "data": {"sources": [{"name": "synthetic", "num_scenes": 200, "seed": seed}], "image_area": 96 * 96,
                 "num_tokens": NUM_TOKENS, "high_res_fraction": 0.0, "aspect_ratio_range": [0.8, 1.25]},
        "schedule": {"warmup_steps": 10, "backbone_frozen_steps": 20, "backbone_warmup_steps": 10,
                     "timescale": 100, "cooldown_fraction": 0.1},
        "optim": {"decoder_lr": 1e-3, "backbone_lr": 1e-4},
        "loss": {
            "label_weights": {"synthetic": {"glob": 1.0, "loc4": 1.0, "loc16": 1.0, "pgm": 10.0}},
            "terms": {"glob": {"kind": "glob", "align_resolution": 16},
                      "loc4": {"kind": "loc", "level": 4, "align_resolution": 8, "num_patches": 8},
                      "loc16": {"kind": "loc", "level": 16, "align_resolution": 4, "num_patches": 32}},
        },
    }


def train_demo_model(out: Path, seconds: float, seed: int) -> tuple[Trainer, list[dict]]:
    """Times a few steps, then sizes the run (and its schedule, cooldown included) to the budget."""
    trainer = Trainer(config_from_dict(demo_config(out, steps=10_000, seed=seed)))
    start = time.perf_counter()
    rows = trainer.fit(stop_after=3)
    per_step = (time.perf_counter() - start) / 3
    # Those steps had the backbone frozen (no backbone gradients); later ones cost more.
    steps = max(10, int(0.8 * seconds / per_step))
    trainer.config.steps = steps
    trainer.schedule = LRSchedule(trainer.config.schedule, steps)
    print(f"  {per_step:.2f} s per step of {trainer.config.batch_size} images: training {steps} steps")
    rows += trainer.fit()
    trainer.close()
    return trainer, rows


def _colorize_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    import matplotlib

    disparity = np.where(mask, 1 / np.maximum(depth, 1e-6), np.nan)
    low, high = np.nanquantile(disparity, 0.01), np.nanquantile(disparity, 0.99)
    scaled = np.clip((disparity - low) / max(high - low, 1e-12), 0, 1)
    rgb = matplotlib.colormaps["turbo"](np.nan_to_num(scaled))[..., :3]
    return (np.where(mask[..., None], rgb, 0) * 255).astype(np.uint8)


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY with float xyz and uchar rgb (OpenCV camera axes)."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    record = np.empty(len(points), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    record["xyz"], record["rgb"] = points, colors
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(record.tobytes())


def _write_outputs(out: Path, model, sample: dict, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from surge.geometry import normals_to_rgb, point_map_normals

    result = model.infer(sample["image"], num_tokens=NUM_TOKENS)
    depth, mask, points = result["depth"].numpy(), result["mask"].numpy(), result["points"]
    image = (sample["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    Image.fromarray(image).save(out / "input.png")
    Image.fromarray(_colorize_depth(depth, mask)).save(out / "depth.png")
    gt_mask = sample["mask"].numpy()
    Image.fromarray(_colorize_depth(sample["points"][..., 2].nan_to_num(1).numpy(), gt_mask)).save(out / "depth_gt.png")
    normals, normal_mask = point_map_normals(points, result["mask"])
    Image.fromarray(normals_to_rgb(normals, normal_mask).numpy()).save(out / "normals.png")
    gt_normals, gt_normal_mask = point_map_normals(sample["points"], sample["mask"])
    Image.fromarray(normals_to_rgb(gt_normals, gt_normal_mask).numpy()).save(out / "normals_gt.png")
    write_ply(out / "points.ply", points.numpy()[mask], image[mask])

    steps = [r["step"] for r in rows]
    figure, axis = plt.subplots(figsize=(6, 3.5))
    for key, label in (("loss", "total"), ("glob", "L_glob"), ("loc4", "L_loc,4"), ("pgm", "L_pgm")):
        axis.plot(steps, [r[key] for r in rows], label=label, linewidth=1)
    axis.set_xlabel("step")
    axis.set_ylabel("loss (per sample)")
    axis.set_yscale("log")
    axis.legend()
    axis.set_title("SurGe demo training")
    figure.tight_layout()
    figure.savefig(out / "loss_curve.png", dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m surge.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default: demo_out)")
    parser.add_argument("--train-seconds", type=float, default=180.0, help="training time budget (default 180)")
    parser.add_argument("--held-out", type=int, default=8, help="held-out scenes to evaluate on (default 8)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1; see above)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    out = args.out.resolve()
    if (out / "run").exists():
        import shutil

        shutil.rmtree(out / "run")  # a demo starts fresh: no resuming an old run
    out.mkdir(parents=True, exist_ok=True)
    begin = time.perf_counter()

    print(f"[1/3] rendering {args.held_out} held-out scenes into {out / 'heldout'} (MoGe benchmark format)")
    scenes = [render_scene(HELD_OUT_SEED + i, 96, 128) for i in range(args.held_out)]
    held_out = [MoGeBenchmark(write_benchmark(out / "heldout", scenes), name="synthetic-heldout", min_instance_area=40)]

    print(f"[2/3] training a small SurGe for about {args.train_seconds:.0f} s "
          f"on {'the GPU' if torch.cuda.is_available() else 'the CPU'}")
    eval_options = dict(num_tokens=NUM_TOKENS, align_resolution=32, progress=False)
    torch.manual_seed(args.seed)
    trainer, rows = train_demo_model(out, args.train_seconds, args.seed)
    model = trainer.model.eval()
    print("[3/3] evaluating on the held-out scenes")
    from surge.models.surge import SurGe

    torch.manual_seed(args.seed)
    untrained = SurGe.from_config(MODEL).to(next(model.parameters()).device)
    before = evaluate_model(untrained, held_out, **eval_options)["mean"]
    after = evaluate_model(model, held_out, **eval_options)["mean"]
    metrics = {"untrained": before, "trained": after, "steps": trainer.step,
               "first_loss": rows[0]["loss"], "last_loss": float(np.mean([r["loss"] for r in rows[-5:]]))}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    sample = held_out[0].sample(0)
    _write_outputs(out, model.cpu(), sample, rows)

    print(f"\n{'metric':<16}{'untrained':>12}{'trained':>12}")
    for key, unit, scale in (("abs_rel_glob", "%", 100), ("abs_rel_loc", "%", 100), ("mae_normal", "deg", 1)):
        print(f"{key + ' (' + unit + ')':<16}{scale * before.get(key, math.nan):>12.2f}{scale * after.get(key, math.nan):>12.2f}")
    print(f"loss {metrics['first_loss']:.4f} -> {metrics['last_loss']:.4f} over {trainer.step} steps; "
          f"total {time.perf_counter() - begin:.0f} s")
    print(f"\ndemo outputs (input, depth, normals, points.ply, loss_curve.png, metrics.json) in:\n{out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
