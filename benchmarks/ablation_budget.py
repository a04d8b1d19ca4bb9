"""How long ``surge ablate`` takes on an H100, estimated from CPU measurements and committed H100 results.

A small model's training step on a GPU is not bound by arithmetic but by the host: every aten op
costs Python dispatch and a kernel launch whether it multiplies 1 kB or 1 GB. So the estimate is, per
training step,

    host: aten ops x c_op  +  fused custom-op calls x c_custom  +  the CPU's own work (data, sync)
    device: matmul FLOPs / the fp32 matmul rate  +  conv FLOPs / the TF32 rate   (the trainer runs
            the decoder and the losses in fp32 with torch's defaults: cuDNN on TF32, matmuls not)

summed (the losses synchronise with the host several times a step, so the two hardly overlap). The
ops and FLOPs are counted on the CPU over one real training step of each variant (forward, losses,
backward; the optimizer and gradient clipping are a few multi-tensor kernels on a GPU and counted as
such) at batches 1 and 2 and extrapolated to the scale's batch (the counts are linear in it: the
losses loop over samples); the CPU's own work (loading a batch) is timed the same way. c_op and c_custom are calibrated here, not assumed: the
decoders' forwards at 256 x 256, batch 1, tf32, eager, measured on an H100 (the committed
``decoder_sweep_*`` JSON), minus their FLOPs at the measured TF32 rate, divided by their op counts
(ConvStack-L has no custom op and gives c_op; NAD's remainder over its custom-op calls gives
c_custom). Held-out evaluation: the forward's ops the same way, plus the metrics, which run on the
CPU (timed here per scene).

    python benchmarks/ablation_budget.py                      # the full scale, every variant
    python benchmarks/ablation_budget.py --variants nad vit --out budget.json

CPU times are process times (this process's CPU seconds), which a busy machine inflates less than
wall time; the GPU host's CPU is taken to be as fast as this one.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import shlex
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
from surge.ablation.runs import DataSpec, plan_runs  # noqa: E402
from surge.ablation.scales import SCALES  # noqa: E402
from surge.ablation.variants import ABLATIONS, VARIANTS  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
CALIBRATION = "decoder_sweep_nvidia-h100-80gb-hbm3_2026-12-14.json"
POLICIES = "decoder_policies_nvidia-h100-80gb-hbm3_2026-12-14.json"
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


def _trainer(run, batch: int):
    from surge.train.config import config_from_dict
    from surge.train.trainer import Trainer

    config = dict(run.config, output_dir=tempfile.mkdtemp(prefix="ablation-budget-"), batch_size=batch)
    trainer = Trainer(config_from_dict(config))
    trainer.step = trainer.config.schedule.backbone_frozen_steps  # past the frozen phase: the backbone trains too
    return trainer


def measure_step(run, batch: int) -> dict:
    """At ``batch``: the aten and custom ops and FLOPs of a training step (forward, losses, backward),
    the CPU seconds of the step and of loading its batch from the warm render cache."""
    trainer = _trainer(run, batch)
    try:
        trainer.train_step()  # warm-up (allocations, the first renders)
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
        start = time.process_time()
        trainer.train_step()
        cpu_step = time.process_time() - start
        plan = trainer._plan(trainer.step - 1)
        list(trainer._micro_batches(plan))  # this step's scenes are in the render cache now
        start = time.process_time()
        list(trainer._micro_batches(plan))  # the host's data work for a batch, on this thread alone
        data = time.process_time() - start
        measured = {"ops": ops.ops, "custom": ops.custom, **flop_kinds(flops), "data_cpu_s": data, "cpu_step_s": cpu_step,
                    "parameters": {n: sum(p.numel() for p in getattr(trainer.model, n).parameters())
                                   for n in ("encoder", "points_head")}}
        measured.update(measure_eval(trainer, run))
        return measured
    finally:
        trainer.close()


def at_batch(small: dict, large: dict, b_small: int, b_large: int, batch: int) -> dict:
    """Per-step counts are linear in the batch (the losses loop over samples): extrapolate two batches."""
    slope = {k: (large[k] - small[k]) / (b_large - b_small) for k in ("ops", "custom", "matmul", "conv", "data_cpu_s")}
    return {k: small[k] + slope[k] * (batch - b_small) for k in slope}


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
    host = (m["ops"] + OPTIMIZER_LAUNCHES) * calibration["c_op"] + m["custom"] * calibration["c_custom"] + m["data_cpu_s"]
    device = m["matmul"] / rates["float32"] + m["conv"] / rates["tf32"]
    return host + device


def estimate(variants, scale, calibration: dict, rates: dict, batches=(1, 2)) -> list[dict]:
    runs = {run.variant.key: run for run in plan_runs(variants, scale.with_overrides(seeds=1), DataSpec(), Path(tempfile.gettempdir()))}
    rows = []
    for key, run in runs.items():
        small, large = (measure_step(run, b) for b in batches)
        m = at_batch(small, large, *batches, scale.batch_size)
        step = gpu_step_seconds(m, calibration, rates)
        eval_scene = large["eval_ops"] * calibration["c_op"] + large["eval_custom"] * calibration["c_custom"] + large["eval_metrics_cpu_s"]
        evals = len(scale.eval_steps()) * scale.eval_scenes * eval_scene
        rows.append({
            "variant": key, "decoder M params": large["parameters"]["points_head"] / 1e6,
            "step GFLOP (matmul / conv)": f"{m['matmul'] / 1e9:.1f} / {m['conv'] / 1e9:.1f}",
            "ops a step (aten / custom)": f"{m['ops']:.0f} / {m['custom']:.0f}",
            f"CPU s a step (batch {batches[1]})": large["cpu_step_s"],
            "H100 s a step (est.)": step, "metrics CPU s a scene": large["eval_metrics_cpu_s"],
            "eval s a run (est.)": evals, "H100 s a run (est.)": scale.steps * step + evals,
        })
        print(f"  {key}: {step:.3f} s a step, {scale.steps * step + evals:.0f} s a run (est.)", flush=True)
    return rows


def budget_markdown(result: dict) -> str:
    """The estimate as a page: calibration, one row a variant, the total."""
    from benchmarks.harness import markdown_table

    c, rates = result["calibration"], result["rates"]
    return "\n".join([
        f"# `surge ablate` {result['scale']} scale: H100 time estimated from CPU counts ({result['date']})", "",
        f"`{result['command']}`. CPU times are process times on this machine; the H100 constants come from "
        f"`{c['from']}` (per-op host cost, TF32 rate) and the fp32 matmul rate of `{POLICIES}`. How the "
        "estimate is made: this script's docstring and docs/ablation.md.", "",
        f"Calibration: c_op {1e6 * c['c_op']:.1f} us, c_custom {1e6 * c['c_custom']:.1f} us; fp32 matmul "
        f"{rates['float32'] / 1e12:.0f}, TF32 {rates['tf32'] / 1e12:.0f} TFLOP/s.", "",
        markdown_table(result["rows"]), "",
        f"{result['scale']} scale: {result['steps']} steps of batch {result['batch_size']}, {result['seeds']} seeds, "
        f"{result['variants']} distinct variants: **{result['total_s'] / 60:.1f} min** of training and evaluation; each "
        "call adds about half a minute of start-up (imports, CUDA, the first renders of the training scenes) and, "
        "without the compiled extension, Triton's first tuning of the NAD kernels.", "",
    ])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", choices=sorted(SCALES), default="full")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=sorted(VARIANTS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, metavar="FILE.json", help="also write the estimate as JSON and, beside it, markdown")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from surge.data.synthetic import render_cache

    scale = SCALES[args.scale]
    path = RESULTS / CALIBRATION
    ceilings = json.loads(path.read_text())["ceilings"]
    policies = json.loads((RESULTS / POLICIES).read_text())["ceilings"]
    rates = {"float32": policies["float32_tflops"] * 1e12, "tf32": ceilings["tf32_tflops"] * 1e12}
    calibration = calibrate(path)
    with render_cache():  # as surge ablate trains: a scene is rendered once
        rows = estimate([VARIANTS[k] for k in args.variants], scale, calibration, rates)
    per_run = {r["variant"]: r["H100 s a run (est.)"] for r in rows}
    planned = {row.variant.key for a in ABLATIONS.values() for row in a.rows}
    result = {"scale": scale.name, "date": datetime.date.today().isoformat(), "steps": scale.steps,
              "batch_size": scale.batch_size, "seeds": scale.seeds, "variants": len(planned & set(per_run)),
              "command": shlex.join(["python", "benchmarks/ablation_budget.py", *(argv if argv is not None else sys.argv[1:])]),
              "calibration": calibration, "rates": rates, "rows": rows,
              "total_s": scale.seeds * sum(per_run[k] for k in planned if k in per_run)}
    text = budget_markdown(result)
    print(text)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
        args.out.with_suffix(".md").write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
