"""The quality cost of each decoder precision policy of ``SurGe.infer``, measured on a trained model.

Trains the small SurGe of ``make demo`` (``surge/demo.py``: a 4-block ViT and the five-stage NAD,
narrow widths) on the CPU for a time budget, or loads one (``--weights``), renders held-out synthetic
scenes (seeds the training never sees) and runs ``infer`` on them under every policy of DESIGN
section 6. Each policy's metrics (``surge.metrics``: AbsRel_glob, AbsRel_loc, MAE_normal) are set
against fp32-strict's:

* ``delta``: the change of the mean over the scenes; ``paired_se``: the standard error of the per-scene
  differences; ``worst``: the largest per-scene change.
* ``resolution``: the smaller of two things the metric cannot tell apart: the standard error of
  fp32-strict's own mean over the scenes (how far the metric moves when the held-out set is drawn
  again), and the unit the paper reports it in (0.01 % for AbsRel, 0.1 degrees for MAE_normal: a
  smaller change moves no reported digit by one). A policy is *below what the metrics resolve* when
  ``|delta| < resolution`` for every metric. (A paired test is no resolution: on 32 scenes it tells
  even torch's default fp32, TF32 convolutions, from fp32-strict.)
* ``points_rel_l2``: relative L2 of its points against fp32-strict's (mean and worst scene).

How each policy runs here (a CPU has no TF32):

* ``fp32-strict``: plain fp32, the reference.
* ``bf16``: the decoder under bf16 autocast, exactly as ``infer`` runs it (CPU bf16 rounding is real).
* ``tf32``, emulated: the operands of every decoder Linear and convolution and of both attention
  products (q k^T and P v) rounded to TF32 (10 mantissa bits, to nearest, ties away: ``cvt.rna``, as
  cuBLAS and our CUDA attention do), products and sums in fp32. The attention runs the unfused torch
  path (LayerNorm, RoPE, ``surge_ops.na2d``) so that its operands can be rounded.
* ``fp32``, emulated: the same rounding on the convolutions only (torch's default: cuDNN TF32).
* ``fp32-strict (unfused)``: the unfused path without rounding: what the emulation's path alone changes.

The default ``decoder_precision`` for CUDA is the fastest policy below the resolution, in the order
the committed H100 measurement gives (NAD decoder, 512 x 512, compiled: bf16 8.84 ms, tf32 11.44,
fp32 18.43, fp32-strict 21.48; ``benchmarks/results/decoder_policies_nvidia-h100-80gb-hbm3_2026-12-14``);
for the CPU it is the fastest of the policies timed here. A second table shows what the token-grid
buckets of ``cuda_graphs`` change: exact grid against bucketed grid, fp32-strict, on other held-out
scenes whose sizes (``BUCKET_SIZES``) the buckets move to another grid, at the trained budget and a
larger one.

Examples:
  python benchmarks/decoder_precision_quality.py                                  # train 600 s, 32 scenes
  python benchmarks/decoder_precision_quality.py --train-seconds 60 --scenes 8    # a quick look
  python benchmarks/decoder_precision_quality.py --save-model runs/precision_model
  python benchmarks/decoder_precision_quality.py --weights runs/precision_model   # re-evaluate saved weights
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib
import json
import math
import pathlib
import platform
import statistics
import sys
import tempfile
import time
from typing import Iterator, Sequence
from unittest import mock

import torch
from torch import Tensor, nn

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from benchmarks import harness  # noqa: E402

NAME = "decoder_precision_quality"
METRICS = ("abs_rel_glob", "abs_rel_loc", "mae_normal")
# Fastest first: the NAD decoder at 512 x 512 on an H100, compiled (ms), decoder_policies_*_2026-12-14.
H100_DECODER_MS = {"bf16": 8.844, "tf32": 11.44, "fp32": 18.43, "fp32-strict": 21.48}
# Held-out sizes within the demo's training aspect ratios (0.8 .. 1.25) and its 96 x 128 scenes.
SCENE_SIZES = ((96, 128), (96, 120), (104, 104), (120, 96), (100, 112))
# Sizes whose bucket moves the token grid at 36 and at 144 tokens (the bucketing table's scenes).
BUCKET_SIZES = ((96, 132), (94, 128), (96, 98), (98, 96), (100, 102), (102, 100))
# The paper's reporting units (AbsRel in % with two decimals, MAE_normal in degrees with one).
REPORTED_UNIT = {"abs_rel_glob": 1e-4, "abs_rel_loc": 1e-4, "mae_normal": 0.1}
HELD_OUT_SEED = 20_000
TRAINING_RECORD = "training.json"  # beside a saved model: how it was trained  # the demo trains on seeds below 200 and evaluates from 10_000

# ------------------------------------------------------------------------------------ TF32 emulation


def round_to_tf32(tensor: Tensor) -> Tensor:
    """fp32 values rounded to TF32's 10 mantissa bits (to nearest, ties away from zero), kept in fp32."""
    bits = tensor.float().contiguous().view(torch.int32)
    return ((bits + 0x1000) & ~0x1FFF).view(torch.float32)


def _round_inputs(module: nn.Module, args: tuple) -> tuple:
    return tuple(round_to_tf32(a) if isinstance(a, Tensor) and a.is_floating_point() else a for a in args)


@contextlib.contextmanager
def emulated_tf32(model: nn.Module, *, linears: bool, attention: bool) -> Iterator[nn.Module]:
    """A copy of ``model`` whose decoder computes as under TF32: convolutions always, Linear layers and
    the attention products where asked. Weights are rounded once; inputs on every call."""
    kinds = (nn.Conv2d, nn.ConvTranspose2d) + ((nn.Linear,) if linears else ())
    emulated = copy.deepcopy(model)
    decoder = emulated.points_head
    with torch.no_grad():
        for module in decoder.modules():
            if isinstance(module, kinds):
                module.weight.copy_(round_to_tf32(module.weight))
                module.register_forward_pre_hook(_round_inputs)
    if not attention:
        yield emulated
        return
    import surge_ops

    reference = importlib.import_module("surge_ops.na.reference")  # the rank-generic reference na2d runs
    plain_na2d, plain_weights = surge_ops.na2d, reference.softmax_weights

    def na2d(q, k, v, *args, **kwargs):  # q k^T and P v read q, k, v rounded (LayerNorm and RoPE stay fp32)
        return plain_na2d(round_to_tf32(q), round_to_tf32(k), round_to_tf32(v), *args, **kwargs)

    def softmax_weights(*args, **kwargs):  # and P rounded before P v
        grouped, probs, lse = plain_weights(*args, **kwargs)
        return grouped, round_to_tf32(probs), lse

    decoder.set_attention(fused=False, backend="torch")
    with mock.patch.object(surge_ops, "na2d", na2d), mock.patch.object(reference, "softmax_weights", softmax_weights):
        yield emulated


# ------------------------------------------------------------------------------------------- model


def trained_model(args) -> tuple[nn.Module, dict]:
    from surge.models.surge import SurGe

    if args.weights:
        record = args.weights / TRAINING_RECORD
        info = json.loads(record.read_text()) if record.is_file() else {}
        return SurGe.from_pretrained(args.weights).eval(), {**info, "weights": args.weights.name}
    from surge.demo import train_demo_model

    with tempfile.TemporaryDirectory() as scratch:
        torch.manual_seed(args.seed)
        trainer, rows = train_demo_model(pathlib.Path(scratch), args.train_seconds, args.seed)
        model = trainer.model.eval()
        trainer.close()
    info = {"trained_steps": trainer.step, "train_seconds": args.train_seconds, "seed": args.seed,
            "first_loss": rows[0]["loss"], "last_loss": statistics.fmean(r["loss"] for r in rows[-5:])}
    if args.save_model:
        model.save_pretrained(args.save_model)
        (args.save_model / TRAINING_RECORD).write_text(json.dumps(info, indent=1) + "\n")
    return model, info


def held_out_scenes(count: int, directory: pathlib.Path, sizes=SCENE_SIZES, first_seed: int = HELD_OUT_SEED) -> list[dict]:
    """Synthetic scenes in the MoGe benchmark format (instances included), read back as samples."""
    from surge.data.moge_format import MoGeBenchmark, write_benchmark
    from surge.data.synthetic import render_scene

    scenes = [render_scene(first_seed + i, *sizes[i % len(sizes)]) for i in range(count)]
    benchmark = MoGeBenchmark(write_benchmark(directory, scenes), name="synthetic-heldout", min_instance_area=40)
    return [benchmark.sample(i) for i in range(len(benchmark))]


# ----------------------------------------------------------------------------------------- measure


def predict(model, scenes: Sequence[dict], num_tokens: int, precision: str, bucketed: bool = False) -> list[Tensor]:
    from surge.inference import GraphCache, capture_eagerly

    previous = model.graph_cache
    if bucketed:  # what cuda_graphs runs on a GPU, run eagerly here: the bucketed grid
        model.graph_cache = GraphCache(capture=capture_eagerly, devices=("cpu",))
    try:
        return [model.infer(s["image"], num_tokens=num_tokens, decoder_precision=precision, cuda_graphs=bucketed)["points"]
                for s in scenes]
    finally:
        model.graph_cache = previous


def scene_metrics(points: Sequence[Tensor], scenes: Sequence[dict], align_resolution: int) -> list[dict]:
    from surge.metrics import evaluate_sample

    return [evaluate_sample(p, s["points"], s["mask"], s.get("instances"), align_resolution) for p, s in zip(points, scenes)]


def _finite(values: Sequence[float]) -> list[float]:
    return [v for v in values if math.isfinite(v)]


def standard_error(values: Sequence[float]) -> float:
    values = _finite(values)
    return statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else math.nan


def compare(name: str, metrics: list[dict], reference: list[dict], points: list[Tensor], reference_points: list[Tensor]) -> dict:
    """One row: each metric's mean, its change against the reference, and whether the change is below
    the reference's standard error over the scenes."""
    row: dict = {"policy": name}
    below = True
    for metric in METRICS:
        ours, ref = [m[metric] for m in metrics], [m[metric] for m in reference]
        pairs = [(a, b) for a, b in zip(ours, ref) if math.isfinite(a) and math.isfinite(b)]
        differences = [a - b for a, b in pairs]
        delta = statistics.fmean(differences) if differences else math.nan
        resolution = min(standard_error([b for _, b in pairs]), REPORTED_UNIT[metric])
        row.update({metric: statistics.fmean(a for a, _ in pairs) if pairs else math.nan, f"{metric}_delta": delta,
                    f"{metric}_paired_se": standard_error(differences),
                    f"{metric}_worst": max(differences, key=abs, default=math.nan), f"{metric}_resolution": resolution})
        below &= abs(delta) < resolution
    relative = [float((p - r).norm() / r.norm()) for p, r in zip(points, reference_points)]
    row.update({"points_rel_l2": statistics.fmean(relative), "points_rel_l2_worst": max(relative),
                "below_resolution": below})
    return row


def quality_rows(model, scenes, args) -> tuple[list[dict], dict[str, list[dict]]]:
    runs: dict[str, tuple[list[Tensor], list[dict]]] = {}

    def run(name: str, runner, precision: str) -> None:
        points = predict(runner, scenes, args.tokens, precision)
        runs[name] = (points, scene_metrics(points, scenes, args.align_resolution))
        print(f"  {name}: done")

    run("fp32-strict", model, "fp32-strict")
    run("bf16", model, "bf16")
    with emulated_tf32(model, linears=True, attention=True) as emulated:
        run("tf32 (emulated)", emulated, "fp32-strict")
    with emulated_tf32(model, linears=False, attention=False) as emulated:
        run("fp32 (emulated)", emulated, "fp32-strict")
    unfused = copy.deepcopy(model)
    unfused.points_head.set_attention(fused=False, backend="torch")
    run("fp32-strict (unfused)", unfused, "fp32-strict")
    reference_points, reference = runs["fp32-strict"]
    rows = [{"policy": "fp32-strict", **{m: statistics.fmean(_finite([r[m] for r in reference])) for m in METRICS},
             **{f"{m}_resolution": min(standard_error([r[m] for r in reference]), REPORTED_UNIT[m]) for m in METRICS},
             **{f"{m}_standard_error": standard_error([r[m] for r in reference]) for m in METRICS}}]
    rows += [compare(name, metrics, reference, points, reference_points)
             for name, (points, metrics) in runs.items() if name != "fp32-strict"]
    return rows, {name: metrics for name, (_, metrics) in runs.items()}


def untrained_metrics(model, scenes, args) -> dict[str, float]:
    """The same metrics for the model's architecture with fresh weights: how far training got."""
    from surge.models.surge import SurGe

    torch.manual_seed(args.seed)
    fresh = SurGe.from_config(model.config).eval()
    metrics = scene_metrics(predict(fresh, scenes, args.tokens, "fp32-strict"), scenes, args.align_resolution)
    return {m: statistics.fmean(_finite([r[m] for r in metrics])) for m in METRICS}


def bucket_rows(model, scenes, args) -> list[dict]:
    """Exact token grid against the bucketed one (fp32-strict), at each budget of --bucket-tokens."""
    from surge.inference.buckets import bucket_aspect_ratio
    from surge.models.encoder import token_grid

    rows = []
    for tokens in args.bucket_tokens:
        changed = sum(token_grid(tokens, w / h) != token_grid(tokens, bucket_aspect_ratio(w / h))
                      for h, w in (s["mask"].shape for s in scenes))
        exact = predict(model, scenes, tokens, "fp32-strict")
        bucketed = predict(model, scenes, tokens, "fp32-strict", bucketed=True)
        row = compare(f"bucketed grid, {tokens} tokens", scene_metrics(bucketed, scenes, args.align_resolution),
                      scene_metrics(exact, scenes, args.align_resolution), bucketed, exact)
        rows.append({"num_tokens": tokens, "scenes_with_another_grid": changed, **row})
    return rows


def timing_rows(model, scene: dict, args) -> list[dict]:
    """infer's time per policy on this CPU (fp32, tf32 and fp32-strict are the same computation here),
    the policies' calls interleaved so that a change in the machine's load reaches both alike."""
    policies = ("fp32", "bf16")
    times: dict[str, list[float]] = {p: [] for p in policies}
    for repeat in range(args.repeats + 1):
        for precision in policies:
            start = time.perf_counter()
            model.infer(scene["image"], num_tokens=args.tokens, decoder_precision=precision)
            if repeat:  # the first round warms up
                times[precision].append(time.perf_counter() - start)
    return [{"policy": p, "infer_ms": 1e3 * statistics.median(times[p]), "calls": args.repeats,
             "threads": torch.get_num_threads()} for p in policies]


def acceptable(rows: list[dict]) -> set[str]:
    """The policies whose measured cost is below the resolution (fp32-strict, the reference, always)."""
    return {row["policy"].split(" ")[0] for row in rows if row.get("below_resolution")} | {"fp32-strict"}


def default_policy(rows: list[dict], speed_order: Sequence[str], exact: Sequence[str] = ()) -> str:
    """The first of ``speed_order`` (fastest first) whose cost is below the resolution; ``exact`` names
    policies that compute fp32-strict's numbers on the device in question."""
    below = acceptable(rows) | set(exact)
    return next(name for name in speed_order if name in below)


# ------------------------------------------------------------------------------------------ report


def summary_table(rows: list[dict]) -> str:
    """Means in % (AbsRel) and degrees (normals), each change beside the resolution."""
    scale = {"abs_rel_glob": 100, "abs_rel_loc": 100, "mae_normal": 1}
    table = []
    for row in rows:
        entry = {"policy": row["policy"]}
        for metric in METRICS:
            entry[metric] = scale[metric] * row[metric]
            if f"{metric}_delta" in row:
                entry[f"{metric} change"] = scale[metric] * row[f"{metric}_delta"]
                entry[f"{metric} paired se"] = scale[metric] * row[f"{metric}_paired_se"]
            else:
                entry[f"{metric} se"] = scale[metric] * row[f"{metric}_standard_error"]
            entry[f"{metric} resolution"] = scale[metric] * row[f"{metric}_resolution"]
        if "points_rel_l2" in row:
            entry.update(points_rel_l2=row["points_rel_l2"], below_resolution=row["below_resolution"])
        table.append(entry)
    return harness.markdown_table(table)


def cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-seconds", type=float, default=600.0, help="training budget (default 600)")
    parser.add_argument("--weights", type=pathlib.Path, help="evaluate this checkpoint folder instead of training")
    parser.add_argument("--save-model", type=pathlib.Path, help="save the trained model here (SurGe.save_pretrained)")
    parser.add_argument("--scenes", type=int, default=32, help="held-out scenes (default 32)")
    parser.add_argument("--tokens", type=int, default=36, help="token budget (default 36, the demo's)")
    parser.add_argument("--bucket-tokens", type=int, nargs="*", default=[36, 144],
                        help="budgets of the bucketing table (default 36 144; none: skip it)")
    parser.add_argument("--align-resolution", type=int, default=32, help="metrics' alignment grid (default 32, the demo's)")
    parser.add_argument("--repeats", type=int, default=20, help="timed infer calls per policy (default 20)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1, the demo's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, default=harness.RESULTS, help="results folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    if args.scenes < 2:
        parser.error(f"--scenes must be >= 2 (a standard error needs two scenes), got {args.scenes}")
    if args.weights is None and not args.train_seconds > 0:
        parser.error(f"--train-seconds must be > 0, got {args.train_seconds}")
    return args


def main(argv: Sequence[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"[1/4] {'loading ' + str(args.weights) if args.weights else f'training the demo model for {args.train_seconds:.0f} s'}")
    model, model_info = trained_model(args)
    with tempfile.TemporaryDirectory() as scratch:
        print(f"[2/4] rendering {args.scenes} held-out scenes")
        scenes = held_out_scenes(args.scenes, pathlib.Path(scratch) / "heldout")
        model_info["untrained"] = untrained_metrics(model, scenes, args)
        print("[3/4] every policy on them")
        rows, per_scene = quality_rows(model, scenes, args)
        bucket_scenes = held_out_scenes(args.scenes, pathlib.Path(scratch) / "buckets", BUCKET_SIZES, HELD_OUT_SEED + args.scenes)
        buckets = bucket_rows(model, bucket_scenes, args)
        print("[4/4] timing on this CPU")
        timing = timing_rows(model, scenes[0], args)
    cuda_default = default_policy(rows, sorted(H100_DECODER_MS, key=H100_DECODER_MS.get))
    cpu_order = [r["policy"] for r in sorted(timing, key=lambda r: r["infer_ms"])]
    cpu_default = default_policy(rows, cpu_order, exact=["fp32"])  # no TF32 on a CPU: fp32 is exact there
    decision = {"cuda": cuda_default, "cpu": cpu_default}
    sections = {
        "Summary (AbsRel in %, MAE_normal in degrees)": summary_table(rows),
        "Defaults": f"fastest policy below the resolution: CUDA `{cuda_default}` (H100 order: "
                    + ", ".join(f"{k} {v} ms" for k, v in sorted(H100_DECODER_MS.items(), key=lambda kv: kv[1]))
                    + f"), CPU `{cpu_default}` (order measured here: {', '.join(cpu_order)}).",
        "What the token-grid buckets change (fp32-strict, exact grid against bucketed grid)": harness.markdown_table(buckets),
        "infer time on this CPU": harness.markdown_table(timing),
        "Model": harness.markdown_table([{**{k: v for k, v in model_info.items() if k != "untrained"},
                                          **{f"untrained {m}": v for m, v in model_info["untrained"].items()},
                                          "cpu": cpu_name(), "threads": args.threads, "scenes": args.scenes,
                                          "num_tokens": args.tokens, "sizes": " ".join(f"{h}x{w}" for h, w in SCENE_SIZES)}]),
    }
    extra = {"model": model_info, "cpu": cpu_name(), "defaults": decision, "buckets": buckets, "timing": timing,
             "per_scene": per_scene}
    path = harness.write_results(NAME, rows, device="cpu", extra=extra, out_dir=args.out, sections=sections)
    print(sections["Summary (AbsRel in %, MAE_normal in degrees)"])
    print(sections["Defaults"])
    print(f"results: {path} and {path.with_suffix('.md')}")
    return {"rows": rows, "defaults": decision, "buckets": buckets, "timing": timing}


if __name__ == "__main__":
    main()
