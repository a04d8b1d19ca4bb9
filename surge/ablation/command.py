"""``surge ablate`` (and ``python -m surge.train ablate``, ``torchrun ... -m surge.train ablate``)."""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys
import time
from pathlib import Path

from .. import validation as check
from .scales import FULL

__all__ = ["DESCRIPTION", "EPILOG", "AblationError", "add_arguments", "run"]

DESCRIPTION = (
    "Reproduces the paper's ablations: trains every variant of the decoder ablation (NAD, ConvStack-L, "
    "ConvStack, DPT head, ViT head) and of the surface-loss ablation (NAD with no surface loss, L_normal, "
    "L_gm, L_pgm) under one budget (steps, batch, token schedule, learning-rate schedule, data order), "
    "several seeds each; evaluates every run on held-out scenes; writes OUT/report.md (tables of mean and "
    "spread over seeds, the paper's numbers where the data sets match, gaps with verdicts), "
    "OUT/curves_<ablation>.png and OUT/report.json (every run). Each run has its own folder and is done when "
    "its result JSON is valid: rerunning the same command skips finished runs and resumes the others from "
    "their checkpoints, so an interrupted ablation loses nothing finished. Details: docs/ablation.md."
)
EPILOG = """examples:
  surge ablate --smoke --out /tmp/ablate                 # the harness on the CPU in about a minute
  surge ablate --out runs/ablate --time-limit 9          # the full scale; repeat until it says all runs are done
  surge ablate --out runs/ablate --ablation loss --seeds 5
  surge ablate --out runs/ablate --surface-weight gm=0.5 # another L_gm weight: new runs for that row only
  surge ablate --out runs/ablate --train-data data/train --eval-data data/eval   # MoGe-format folders
  torchrun --nproc_per_node=8 -m surge.train ablate --out runs/ablate
  surge ablate --out runs/ablate --report-only           # regenerate the report from the runs' JSON
  surge ablate --out runs/ablate --list                  # which runs are done, started, to do"""


class AblationError(ValueError):
    """A problem with the command's arguments or data; one line, exit code 2."""


_positive = check.argument_type(check.integer_at_least, 1)
_minutes = check.argument_type(check.positive, parse=float)


def _surface_weight(text: str) -> tuple[str, float]:
    term, _, weight = text.partition("=")
    try:
        return term.strip(), float(weight)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected TERM=WEIGHT (e.g. gm=0.5), got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("ablation_out"), metavar="DIR",
                        help="output folder: runs/, report.md, curves_*.png, report.json (default ablation_out)")
    parser.add_argument("--smoke", action="store_true", help="the smoke scale (a tiny model, a few steps: checks the harness)")
    parser.add_argument("--ablation", choices=("decoder", "loss", "all"), default="all", help="which ablation (default all)")
    parser.add_argument("--seeds", type=_positive, metavar="N", help=f"seeds per variant (default: the scale's; full {FULL.seeds})")
    parser.add_argument("--steps", type=_positive, metavar="N", help=f"training steps per run (default: the scale's; full {FULL.steps})")
    parser.add_argument("--batch-size", type=_positive, metavar="N", help=f"global batch (default: the scale's; full {FULL.batch_size})")
    parser.add_argument("--surface-weight", type=_surface_weight, action="append", default=[], metavar="TERM=W",
                        help="weight of a surface loss term (pgm, normal, gm) in the rows that use it; repeatable")
    parser.add_argument("--train-data", metavar="DIR", help="train on a MoGe-format folder (or a folder of them) "
                                                            "instead of the synthetic scenes")
    parser.add_argument("--label-type", choices=("synthetic", "sfm", "lidar"), default="synthetic",
                        help="label type of --train-data (the ablation applies its losses to every type)")
    parser.add_argument("--eval-data", metavar="DIR", help="evaluate on a MoGe-format benchmark folder (or a folder "
                                                           "of them) instead of held-out synthetic scenes")
    parser.add_argument("--eval-size", type=_positive, nargs=2, metavar=("H", "W"),
                        help="resample held-out samples to H x W (default: the training image size)")
    parser.add_argument("--time-limit", type=_minutes, metavar="MINUTES",
                        help="start no training chunk that would end after this many minutes (> 0); rerun to continue")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="default: cuda if present")
    parser.add_argument("--threads", type=_positive, metavar="N", help="torch CPU threads (small models run fastest on 1)")
    parser.add_argument("--report-only", action="store_true", help="only regenerate the report from the runs' JSON")
    parser.add_argument("--list", action="store_true", help="print each planned run's state and folder")


def _plan(args):
    from .runs import DataSpec, plan_runs
    from .scales import SCALES
    from .variants import ABLATIONS, with_surface_weights

    try:
        scale = SCALES["smoke" if args.smoke else "full"].with_overrides(
            seeds=args.seeds, steps=args.steps, batch_size=args.batch_size)
        names = list(ABLATIONS) if args.ablation == "all" else [args.ablation]
        ablations = [with_surface_weights(ABLATIONS[name], dict(args.surface_weight)) for name in names]
        data = DataSpec.from_folders(args.train_data, args.eval_data, args.label_type,
                                     tuple(args.eval_size) if args.eval_size else None)
    except (ValueError, FileNotFoundError) as error:
        raise AblationError(str(error)) from None
    variants = list(dict.fromkeys(row.variant for ablation in ablations for row in ablation.rows))
    return scale, ablations, plan_runs(variants, scale, data, args.out, args.device)


def _state(run) -> str:
    from .runs import load_result

    if load_result(run.result_path, run.fingerprint) is not None:
        return "done"
    return "started" if (run.folder / "train" / "checkpoints").is_dir() else "to do"


def _calls(out: Path) -> list[dict]:
    path = out / "calls.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _final_line(result: dict) -> str:
    metrics = result["final"].get("mean", {})
    return (f"AbsRel_loc {100 * metrics.get('abs_rel_loc', float('nan')):.2f} %, "
            f"MAE_normal {metrics.get('mae_normal', float('nan')):.2f} deg, "
            f"AbsRel_glob {100 * metrics.get('abs_rel_glob', float('nan')):.2f} %")


def _invocation() -> list[str]:
    """The command line as it was typed: ``python -m surge.train ...`` rather than the path of a
    ``__main__.py``, ``surge ...`` for the console script."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        return ["python", "-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]]
    return [Path(sys.argv[0]).name, *sys.argv[1:]]


def _record_call(out: Path, begin: float, finished: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    call = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "command": shlex.join(_invocation()),
            "wall_seconds": time.time() - begin, "finished": finished}
    with (out / "calls.jsonl").open("a") as f:
        f.write(json.dumps(call) + "\n")


def _train(args, ablations, runs, todo, clock, say, tally: dict) -> bool:
    """Trains the unfinished runs in order, counting them in ``tally["finished"]`` as they finish (an
    interruption keeps the count); True when the time limit stopped the call."""
    from surge.data.synthetic import render_cache

    from . import runs as runs_module
    from .report import write_report

    with render_cache(), runs_module.process_group(args.device):
        for index, one in enumerate(todo, 1):
            say(f"[{index}/{len(todo)}] {one.name}")
            start = time.time()
            result = runs_module.execute_run(one, clock, progress=say)
            if result is None:
                return True
            tally["finished"] += 1
            if "final" in result:  # process 0's result; the others only know the run is done
                say(f"  done in {time.time() - start:.0f} s: {_final_line(result)}")
                write_report(args.out, ablations, runs, _calls(args.out), plots=False)
    return False


def run(args: argparse.Namespace) -> int:
    begin = time.time()
    scale, ablations, runs = _plan(args)
    from .report import write_report
    from .runs import RunClock, load_result

    if args.list:
        for i, one in enumerate(runs, 1):
            print(f"{i:>3} {_state(one):<8} {one.name:<24} {one.folder}")
        return 0
    if args.report_only:
        print(f"wrote {write_report(args.out, ablations, runs, _calls(args.out))}")
        return 0
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    is_main = int(os.environ.get("RANK", "0")) == 0  # under torchrun, process 0 reports and writes

    def say(line: str) -> None:
        if is_main:
            print(line, flush=True)

    todo = [one for one in runs if load_result(one.result_path, one.fingerprint) is None]
    say(f"ablate ({scale.name} scale): {len(runs)} runs, {len(runs) - len(todo)} done, {len(todo)} to train; "
        f"{scale.steps} steps of batch {scale.batch_size} each; output in {args.out}")
    clock = RunClock(begin + 60 * args.time_limit if args.time_limit is not None else None)
    tally = {"finished": 0}
    try:
        stopped = _train(args, ablations, runs, todo, clock, say, tally)
    finally:
        if is_main:
            _record_call(args.out, begin, tally["finished"])
    if is_main:
        path = write_report(args.out, ablations, runs, _calls(args.out))
        left = len(todo) - tally["finished"]
        status = f"{left} runs left: run the same command again to continue" if stopped or left else "all runs done"
        print(f"report: {path} ({status}; {time.time() - begin:.0f} s this call)")
    return 0
