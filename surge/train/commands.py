"""``surge train``, ``surge eval`` and ``surge ablate``: their arguments and handlers.

``register_commands(register, Command, CLIError)`` adds them to the ``surge`` CLI's registry
(``surge/cli.py`` calls it); ``python -m surge.train`` runs the same commands on their own, which is
also what ``torchrun ... -m surge.train train`` uses.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from surge import validation as check
from surge.ablation import command as ablate_command

__all__ = ["register_commands", "main", "add_train_arguments", "add_eval_arguments", "run_train", "run_eval", "run_ablate"]

TRAIN_DESCRIPTION = (
    "Trains SurGe from a YAML config (every key: docs/training.md). A run whose output folder holds "
    "checkpoints resumes from the newest valid one (damaged ones are skipped, with the reason). The "
    "overrides below replace config keys before the config is checked. Runs on one process, or "
    "data-parallel under torchrun (NCCL on GPUs, gloo on the CPU); the CSV log reports steps/s, images/s "
    "and peak memory per process."
)
TRAIN_EPILOG = """examples:
  surge train --config configs/small.yaml
  torchrun --nproc_per_node=8 -m surge.cli train --config configs/paper.yaml
  surge train --config configs/small.yaml --steps 200 --output-dir runs/try"""

EVAL_DESCRIPTION = (
    "Evaluates a checkpoint on MoGe-format benchmark folders (NYUv2, KITTI, ETH3D, iBims-1, GSO, Sintel, "
    "DDAD, DIODE; layout in docs/training.md). DATA is one benchmark folder (it has .index.txt) or a "
    "folder of them. Prints AbsRel_glob and AbsRel_loc (%), MAE_normal (degrees), depth AbsRel and delta1 "
    "per data set and their mean (metric definitions: docs/metrics.md). --protocol moge (the default) "
    "reproduces MoGe's evaluation code, which computed the published tables; --protocol surge is this "
    "project's own, which also corrects two defects of MoGe's code. The report names its protocol."
)
EVAL_EPILOG = """examples:
  surge eval --checkpoint runs/small --data data/eval --num-tokens 1800
  surge eval --checkpoint runs/small --data data/eval --protocol surge
  surge eval --checkpoint runs/small/checkpoints/step_0010000 --data data/eval/iBims-1 --output ibims.json"""


class _Failure(Exception):
    pass


POSITIVE_INT = check.argument_type(check.integer_at_least, 1)
COUNT = check.argument_type(check.integer_at_least, 0)


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, type=Path, metavar="FILE.yaml", help="training config")
    parser.add_argument("--output-dir", type=check.argument_type(check.string, parse=str), metavar="DIR",
                        help="override the config's output_dir")
    parser.add_argument("--steps", type=POSITIVE_INT, metavar="N", help="override the config's steps (>= 1)")
    parser.add_argument("--batch-size", type=POSITIVE_INT, metavar="N",
                        help="override the config's (global) batch_size (>= 1)")


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, type=Path, metavar="DIR",
                        help="a training output folder (its newest valid checkpoint), a checkpoint folder or a model folder")
    parser.add_argument("--data", required=True, type=Path, metavar="DIR",
                        help="a benchmark folder, or a folder of benchmark folders")
    parser.add_argument("--num-tokens", type=POSITIVE_INT, default=1800, metavar="N",
                        help="encoder token budget (default 1800)")
    parser.add_argument("--max-samples", type=POSITIVE_INT, metavar="N", help="at most N samples per data set")
    parser.add_argument("--align-resolution", type=POSITIVE_INT, default=64, metavar="N",
                        help="alignment grid side (MoGe: 64)")
    parser.add_argument("--protocol", choices=("moge", "surge"), default="moge",
                        help="metric protocol: moge (MoGe's published evaluation, default) or surge (docs/metrics.md)")
    parser.add_argument("--min-instance-area", type=COUNT, default=1000, metavar="PIXELS",
                        help="smallest instance region counted by AbsRel_loc (MoGe: 1000; >= 0)")
    parser.add_argument("--size", type=POSITIVE_INT, nargs=2, metavar=("H", "W"), help="resample every sample to H x W first")
    parser.add_argument("--device", default=None, help="torch device: cpu, cuda, cuda:1, ... (default: cuda if present, else cpu)")
    parser.add_argument("--output", type=Path, metavar="FILE.json", help="also write the report as JSON")


def train_overrides(args: argparse.Namespace) -> dict:
    """The command line's config overrides, applied before the config is checked."""
    given = {"output_dir": args.output_dir, "steps": args.steps, "batch_size": args.batch_size}
    return {key: value for key, value in given.items() if value is not None}


def run_train(args: argparse.Namespace) -> int:
    from surge.models.surge import CheckpointError

    from .config import ConfigError, load_config
    from .trainer import train

    try:
        config = load_config(args.config, train_overrides(args))
        rows = train(config)
    except (ConfigError, CheckpointError, check.InvalidArgument) as error:
        raise _Failure(str(error)) from None
    except FileNotFoundError as error:  # a data source folder that is not there (named by its reader)
        raise _Failure(str(error)) from None
    if rows:
        print(f"finished at step {rows[-1]['step']}; logs and checkpoints in {config.output_dir}")
    return 0


def resolve_device(name: str | None):
    import torch

    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as error:
        raise _Failure(f"--device {name!r} is not a torch device (cpu, cuda, cuda:1, ...): {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise _Failure(f"--device {name}: torch sees no CUDA device (try --device cpu)")
    return device


def writable_output(path: Path | None) -> None:
    """Fails before an evaluation that could take hours if its report could not be written afterwards."""
    if path is None:
        return
    if path.is_dir():
        raise _Failure(f"--output {path} is a folder; give a file name such as report.json")
    if not path.parent.is_dir():
        raise _Failure(f"--output {path}: its folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise _Failure(f"--output {path}: cannot write into {path.parent}")


def run_eval(args: argparse.Namespace) -> int:
    from surge.metrics import MetricAccumulator
    from surge.models.surge import CheckpointError

    from .evaluate import evaluate_model, find_benchmarks
    from .trainer import CheckpointMissing, load_checkpoint_model

    device = resolve_device(args.device)
    writable_output(args.output)
    try:
        model = load_checkpoint_model(args.checkpoint, map_location=device)
        datasets = find_benchmarks(args.data, min_instance_area=args.min_instance_area)
    except (CheckpointError, CheckpointMissing, FileNotFoundError, ValueError) as error:
        raise _Failure(str(error)) from None
    report = evaluate_model(model, datasets, num_tokens=args.num_tokens, max_samples=args.max_samples,
                            align_resolution=args.align_resolution, size=tuple(args.size) if args.size else None,
                            protocol=args.protocol)
    print(f"protocol: {args.protocol}, alignment grid {args.align_resolution} x {args.align_resolution}")
    print(MetricAccumulator.format(report))
    skipped = {d.name: d.skipped for d in datasets if d.skipped}
    if skipped:
        print(f"skipped unreadable samples: {json.dumps(skipped)}")
    if args.output:
        from surge.atomic import write_text

        record = {"protocol": args.protocol, "align_resolution": args.align_resolution, "metrics": report}
        write_text(args.output, json.dumps(record, indent=2))
        print(f"wrote {args.output}")
    return 0


def run_ablate(args: argparse.Namespace) -> int:
    try:
        return ablate_command.run(args)
    except ablate_command.AblationError as error:
        raise _Failure(str(error)) from None


def _reporting(run, error_type):
    def wrapped(args):
        try:
            return run(args)
        except _Failure as failure:
            raise error_type(str(failure)) from None

    return wrapped


def register_commands(register, command_type, error_type) -> None:
    """Adds ``train``, ``eval`` and ``ablate`` to a ``surge`` CLI registry (``register(name, Command(...))``)."""
    register("train", command_type(help="train SurGe from a YAML config", description=TRAIN_DESCRIPTION,
                                   epilog=TRAIN_EPILOG, add_arguments=add_train_arguments,
                                   run=_reporting(run_train, error_type)))
    register("eval", command_type(help="evaluate a checkpoint on benchmark folders", description=EVAL_DESCRIPTION,
                                  epilog=EVAL_EPILOG, add_arguments=add_eval_arguments,
                                  run=_reporting(run_eval, error_type)))
    register("ablate", command_type(help="train and evaluate the paper's decoder and surface-loss ablations",
                                    description=ablate_command.DESCRIPTION, epilog=ablate_command.EPILOG,
                                    add_arguments=ablate_command.add_arguments, run=_reporting(run_ablate, error_type)))


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="python -m surge.train", description="SurGe training and evaluation")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name, add, run, description, epilog in (
        ("train", add_train_arguments, run_train, TRAIN_DESCRIPTION, TRAIN_EPILOG),
        ("eval", add_eval_arguments, run_eval, EVAL_DESCRIPTION, EVAL_EPILOG),
        ("ablate", ablate_command.add_arguments, run_ablate, ablate_command.DESCRIPTION, ablate_command.EPILOG),
    ):
        sub = subparsers.add_parser(name, description=description, epilog=epilog,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        add(sub)
        sub.set_defaults(run=run)
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except _Failure as failure:
        print(f"{parser.prog} {args.command}: error: {failure}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
