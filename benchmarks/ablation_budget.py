"""How long ``surge ablate`` takes on an H100, estimated from CPU measurements and committed H100 results.

A small model's training step on a GPU is not bound by arithmetic but by the host: every aten op
costs Python dispatch and a kernel launch whether it multiplies 1 kB or 1 GB. So the estimate is, per
training step,

    host: aten ops x c_op  +  fused custom-op calls x c_custom  +  the CPU's own work (data, sync)
    device: matmul FLOPs / the fp32 matmul rate  +  conv FLOPs / the TF32 rate   (the trainer runs
            the decoder and the losses in fp32 with torch's defaults: cuDNN on TF32, matmuls not)

summed (the losses synchronise with the host several times a step, so the two hardly overlap). The
ops and FLOPs are counted on the CPU over one real training step of each variant (forward, losses,
backward; the optimizer and gradient clipping are one multi-tensor kernel each on a GPU and counted
as such), the CPU's own work is timed. c_op and c_custom are calibrated here, not assumed: the
decoders' forwards at 256 x 256, batch 1, tf32, eager, measured on an H100 (the committed
``decoder_sweep_*`` JSON), minus their FLOPs at the measured TF32 rate, divided by their op counts
(ConvStack-L has no custom op and gives c_op; NAD's remainder over its custom-op calls gives
c_custom). Held-out evaluation: the forward's ops the same way, plus the metrics, which run on the
CPU (timed here per scene).

    python benchmarks/ablation_budget.py                      # the full scale, every variant
    python benchmarks/ablation_budget.py --variants nad vit --cpu-batch 2

CPU times are process times (this process's CPU seconds), which a busy machine inflates less than
wall time; the GPU host's CPU is taken to be as fast as this one.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import bench_decoder  # noqa: E402
from surge.ablation.report import summarize  # noqa: E402
from surge.ablation.runs import DataSpec, plan_runs  # noqa: E402
from surge.ablation.scales import SCALES  # noqa: E402
from surge.ablation.variants import ABLATIONS, VARIANTS  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
CALIBRATION = "decoder_sweep_nvidia-h100-80gb-hbm3_2026-12-14.json"
# On a GPU, AdamW (foreach) and clip_grad_norm_ are a few multi-tensor launches each.
OPTIMIZER_LAUNCHES = 30


class OpCounter(TorchDispatchMode):
    """Counts dispatched aten ops, and the project's fused custom ops (``surge_ops::*``) apart."""

    def __init__(self):
        super().__init__()
        self.ops = 0
        self.custom = 0
        self.paused = False

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not self.paused:
            if func.namespace == "surge_ops":
                self.custom += 1
            else:
                self.ops += 1
        return func(*args, **(kwargs or {}))

    @contextlib.contextmanager
    def pause(self):
        self.paused, before = True, self.paused
        try:
            yield
        finally:
            self.paused = before


def flop_kinds(counter: FlopCounterMode) -> dict[str, int]:
    return bench_decoder.flop_split(counter.get_flop_counts().get("Global", {}))


def calibrate(path: Path) -> dict:
    """c_op and c_custom (seconds) from the committed H100 decoder forwards and their op counts here."""
    rows = json.loads(path.read_text())["rows"]
    tf32 = json.loads(path.read_text())["ceilings"]["tf32_tflops"] * 1e12

    def measured(decoder: str) -> float:
        return next(r["ms"] for r in rows if r["mode"] == "decoder" and r["decoder"] == decoder and r["policy"] == "tf32"
                    and r["size"] == 256 and r["batch"] == 1 and r["backend"] in ("cuda", "-")) / 1e3

    counts = {}
    for decoder in ("convstack-l", "nad"):
        with torch.device("meta"):
            torch.manual_seed(0)
            module = bench_decoder.build_decoder(decoder, bench_decoder.SCALES["paper"])
            inputs = bench_decoder.decoder_inputs(1, 256 // bench_decoder.UPSAMPLING, bench_decoder.SCALES["paper"], "meta")
        ops, flops = OpCounter(), FlopCounterMode(display=False)
        with torch.no_grad(), flops, ops:
            bench_decoder.run_decoder(module, inputs)
        counts[decoder] = {"ops": ops.ops, "custom": ops.custom, "flops": sum(flop_kinds(flops).values()),
                           "seconds": measured(decoder)}
    conv = counts["convstack-l"]
    c_op = (conv["seconds"] - conv["flops"] / tf32) / conv["ops"]
    nad = counts["nad"]
    c_custom = (nad["seconds"] - nad["flops"] / tf32 - nad["ops"] * c_op) / max(nad["custom"], 1)
    return {"c_op": c_op, "c_custom": max(c_custom, c_op), "from": path.name, "counts": counts}


def _trainer(run, batch: int | None):
    from surge.train.config import config_from_dict
    from surge.train.trainer import Trainer

    config = dict(run.config, output_dir=tempfile.mkdtemp(prefix="ablation-budget-"))
    if batch:
        config["batch_size"] = batch
    return Trainer(config_from_dict(config))


def measure_step(run, cpu_batch: int | None) -> dict:
    """Ops and FLOPs of one training step at the run's batch; CPU seconds of a step at ``cpu_batch``."""
    trainer = _trainer(run, None)
    try:
        trainer.train_step()  # the backbone's frozen phase is cheaper: count a step after it
        trainer.step = trainer.config.schedule.backbone_frozen_steps
        ops, flops = OpCounter(), FlopCounterMode(display=False)
        step_optimizer, clip = trainer.optimizer.step, torch.nn.utils.clip_grad_norm_

        def paused(fn):
            def call(*args, **kwargs):
                with ops.pause():
                    return fn(*args, **kwargs)
            return call

        trainer.optimizer.step, torch.nn.utils.clip_grad_norm_ = paused(step_optimizer), paused(clip)
        try:
            with flops, ops:
                trainer.train_step()
        finally:
            trainer.optimizer.step, torch.nn.utils.clip_grad_norm_ = step_optimizer, clip
        data_start = time.process_time()
        trainer._batches_for(trainer._plan(trainer.step))  # the render cache is warm: the host's data work
        data_seconds = time.process_time() - data_start
        counted = {"ops": ops.ops + OPTIMIZER_LAUNCHES, "custom": ops.custom, **flop_kinds(flops),
                   "data_cpu_s": data_seconds, "batch": trainer.config.batch_size}
        counted["parameters"] = {n: sum(p.numel() for p in getattr(trainer.model, n).parameters()) for n in ("encoder", "points_head")}
    finally:
        trainer.close()
    small = _trainer(run, cpu_batch) if cpu_batch else _trainer(run, None)
    try:
        small.step = small.config.schedule.backbone_frozen_steps
        small.train_step()
        start = time.process_time()
        small.train_step()
        counted["cpu_step_s"] = time.process_time() - start
        counted["cpu_batch"] = small.config.batch_size
        counted.update(measure_eval(small, run))
    finally:
        small.close()
    return counted


def measure_eval(trainer, run) -> dict:
    """Per held-out scene: the forward's ops (counted) and the metrics' CPU seconds (timed)."""
    from surge.metrics import evaluate_sample
    from surge.train.evaluate import sources_for_eval

    e = trainer.config.eval
    data = sources_for_eval(e.sources, min_instance_area=e.min_instance_area)[0]
    sample = data.sample(0, e.height, e.width)
    ops = OpCounter()
    trainer.model.eval()
    with torch.no_grad(), ops:
        pred = trainer.model(sample["image"][None], num_tokens=trainer.config.data.num_tokens)["points"][0]
    start = time.process_time()
    evaluate_sample(pred, sample["points"], sample["mask"], sample.get("instances"), e.align_resolution)
    return {"eval_ops": ops.ops, "eval_custom": ops.custom, "eval_metrics_cpu_s": time.process_time() - start}


def gpu_step_seconds(m: dict, calibration: dict, rates: dict) -> float:
    host = m["ops"] * calibration["c_op"] + m["custom"] * calibration["c_custom"] + m["data_cpu_s"]
    device = m["matmul"] / rates["float32"] + m["conv"] / rates["tf32"]
    return host + device


def estimate(variants, scale, cpu_batch: int | None, calibration: dict, rates: dict) -> list[dict]:
    runs = {run.variant.key: run for run in plan_runs(variants, scale.with_overrides(seeds=1), DataSpec(), Path(tempfile.gettempdir()))}
    rows = []
    for key, run in runs.items():
        m = measure_step(run, cpu_batch)
        step = gpu_step_seconds(m, calibration, rates)
        eval_scene = m["eval_ops"] * calibration["c_op"] + m["eval_custom"] * calibration["c_custom"] + m["eval_metrics_cpu_s"]
        evals = len(scale.eval_steps()) * scale.eval_scenes * eval_scene
        rows.append({
            "variant": key, "decoder M params": m["parameters"]["points_head"] / 1e6,
            "step GFLOP (matmul / conv)": f"{m['matmul'] / 1e9:.1f} / {m['conv'] / 1e9:.1f}",
            "aten ops / custom ops a step": f"{m['ops']} / {m['custom']}",
            f"CPU s a step (batch {m['cpu_batch']})": m["cpu_step_s"],
            "H100 s a step (est.)": step, "eval s a run (est.)": evals,
            "H100 s a run (est.)": scale.steps * step + evals,
        })
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=sorted(SCALES), default="full")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=sorted(VARIANTS))
    parser.add_argument("--cpu-batch", type=int, default=None, help="batch of the timed CPU step (default: the scale's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, help="also write the rows and the estimate as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from benchmarks.harness import markdown_table

    scale = SCALES[args.scale]
    path = RESULTS / CALIBRATION
    ceilings = json.loads(path.read_text())["ceilings"]
    policies = json.loads((RESULTS / "decoder_policies_nvidia-h100-80gb-hbm3_2026-12-14.json").read_text())["ceilings"]
    rates = {"float32": policies["float32_tflops"] * 1e12, "tf32": ceilings["tf32_tflops"] * 1e12}
    calibration = calibrate(path)
    rows = estimate([VARIANTS[k] for k in args.variants], scale, args.cpu_batch, calibration, rates)
    per_run = {r["variant"]: r["H100 s a run (est.)"] for r in rows}
    planned = {v.key for a in ABLATIONS.values() for v in (row.variant for row in a.rows)}
    total = scale.seeds * sum(per_run[k] for k in planned if k in per_run)
    print(f"calibration ({calibration['from']}): c_op {1e6 * calibration['c_op']:.1f} us, "
          f"c_custom {1e6 * calibration['c_custom']:.1f} us; fp32 matmul {rates['float32'] / 1e12:.0f}, "
          f"TF32 {rates['tf32'] / 1e12:.0f} TFLOP/s")
    print(markdown_table(rows))
    print(f"\n{scale.name} scale: {scale.steps} steps of batch {scale.batch_size}, {scale.seeds} seeds, "
          f"{len(planned)} distinct variants: {total / 60:.1f} min of training and evaluation"
          + ("" if planned <= set(per_run) else " (for the variants measured)"))
    if args.out:
        args.out.write_text(json.dumps({"calibration": calibration, "rates": rates, "rows": rows, "total_s": total,
                                        "scale": scale.name, "summary": summarize(list(per_run.values()))}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
