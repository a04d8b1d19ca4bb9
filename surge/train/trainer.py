"""The SurGe trainer: one process or ``torchrun`` data parallelism, exact resume, logs.

One optimizer step consumes ``batch_size`` samples in total: each of the w processes takes B / w of
them in micro-batches of ``micro_batch_size`` and accumulates gradients; a micro-batch's loss is
``sum of per-sample losses * w / B``, so after DDP's average over processes every gradient is the
mean over the global batch whatever w and the micro-batch size are (one process with the same global
batch gives the same parameters, to rounding). Then clipping (``optim.grad_clip``), AdamW, and the
schedule's rates for the next step. A step whose prediction or gradient is not finite is skipped on
every process (logged), never applied.

Precision: the DINOv2 backbone runs under bf16 autocast on a GPU (``backbone_precision``), the
decoder, the output remapping and the losses in fp32. While the backbone is frozen (the schedule's
first steps) it computes no gradients; DDP is rebuilt once when it unfreezes.

Checkpoints (``output_dir/checkpoints/step_XXXXXXX``) hold the model in the released format
(``model/config.json`` + ``model/model.safetensors``), ``trainer_state.pt`` (optimizer, next step,
RNG states, the config) and ``manifest.json`` (every file's size and SHA-256). Each is written into a
hidden staging folder and committed with one rename (``surge.atomic.write_folder``), then the
``latest`` pointer file is replaced atomically: a crash at any point leaves every committed checkpoint
intact. Starting a run whose output folder has checkpoints resumes from the newest *valid* one: its
files match their manifest, its trainer state and weights load and fit the model; checkpoints that
fail are skipped with a warning saying why. A checkpoint of another model config or global batch size
is an error naming the key, never resumed from.

Logs (process 0): ``output_dir/train_log.csv`` (loss terms, rates, gradient norm, steps/s, images/s,
peak memory per process), ``eval_log.csv`` for held-out metrics, TensorBoard events when
``torch.utils.tensorboard`` imports, and a tqdm progress bar.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import logging
import math
import os
import random
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from surge import atomic
from surge import validation as check
from surge.losses import LossSet
from surge.models.surge import CheckpointError

from .config import TRAINING_BLOCK_MAX_WIDTH, ConfigError, TrainConfig, config_to_dict
from .data import build_source, load_micro_batch, plan_step
from .schedule import LRSchedule, is_backbone_parameter, parameter_groups

__all__ = ["Trainer", "latest_checkpoint", "load_checkpoint_model", "checkpoint_problem", "CheckpointMissing"]

log = logging.getLogger(__name__)

STATE_FILE = "trainer_state.pt"
MODEL_DIR = "model"
LATEST = "latest"
MANIFEST = "manifest.json"
CHECKPOINT_PREFIX = "step_"
STATE_KEYS = ("step", "optimizer", "batch_size", "config", "rng")


class CheckpointMissing(FileNotFoundError):
    """No valid checkpoint where one was expected."""


class RunMismatch(CheckpointError):
    """A checkpoint of another run (model config, global batch): resuming would not continue it."""


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def write_manifest(folder: Path) -> None:
    """``manifest.json``: the size and SHA-256 of every other file of a checkpoint folder."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)
    entries = {p.relative_to(folder).as_posix(): {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files}
    (folder / MANIFEST).write_text(json.dumps({"files": entries}, indent=1) + "\n")


def checkpoint_problem(folder: Path) -> str | None:
    """Why a checkpoint folder is not whole (None: its files are there and match its manifest). Folders
    written before manifests existed are judged by their files alone."""
    for name in (STATE_FILE, f"{MODEL_DIR}/config.json", f"{MODEL_DIR}/model.safetensors"):
        if not (folder / name).is_file():
            return f"{name} is missing"
    if not (folder / MANIFEST).is_file():
        return None
    try:
        entries = json.loads((folder / MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        return f"{MANIFEST} is unreadable ({error})"
    for name, expected in entries.items():
        path = folder / name
        if not path.is_file():
            return f"{name} is missing (listed in {MANIFEST})"
        if path.stat().st_size != expected.get("bytes"):
            return f"{name} has {path.stat().st_size} bytes, {MANIFEST} says {expected.get('bytes')} (truncated?)"
        if _sha256(path) != expected.get("sha256"):
            return f"{name} does not match its SHA-256 in {MANIFEST} (corrupt)"
    return None


def step_of(folder: Path) -> int | None:
    """The step of a checkpoint folder name (``step_0001000`` -> 1000), None for other names."""
    digits = folder.name.removeprefix(CHECKPOINT_PREFIX)
    return int(digits) if folder.name.startswith(CHECKPOINT_PREFIX) and digits.isdigit() else None


def checkpoint_folders(output_dir: str | Path) -> list[Path]:
    """The committed checkpoint folders of a run, newest first."""
    root = Path(output_dir) / "checkpoints"
    folders = [p for p in root.iterdir() if p.is_dir() and step_of(p) is not None] if root.is_dir() else []
    return sorted(folders, key=step_of, reverse=True)


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    """The newest checkpoint whose files are whole (see :func:`checkpoint_problem`), else None; each
    newer one that is not is logged with the reason."""
    for folder in checkpoint_folders(output_dir):
        problem = checkpoint_problem(folder)
        if problem is None:
            return folder
        log.warning("skipping checkpoint %s: %s", folder, problem)
    return None


def load_checkpoint_model(path: str | Path, map_location="cpu"):
    """The SurGe model of a trainer checkpoint folder (or of a plain released-format model folder)."""
    from surge.models.surge import SurGe

    path = Path(path)
    if (path / "checkpoints").is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointMissing(f"{path / 'checkpoints'} holds no valid checkpoint")
        path = found
    model_dir = path / MODEL_DIR if (path / MODEL_DIR).is_dir() else path
    return SurGe.from_pretrained(model_dir, map_location=map_location)


def first_difference(saved, current, prefix: str) -> tuple[str, object, object] | None:
    """The first dotted key where two JSON-like values differ: (key, saved value, current value)."""
    if isinstance(saved, dict) and isinstance(current, dict):
        for key in sorted(set(saved) | set(current)):
            found = first_difference(saved.get(key), current.get(key), f"{prefix}.{key}")
            if found:
                return found
        return None
    if isinstance(saved, list) and isinstance(current, list) and len(saved) == len(current):
        for i, (a, b) in enumerate(zip(saved, current)):
            found = first_difference(a, b, f"{prefix}[{i}]")
            if found:
                return found
        return None
    return None if saved == current else (prefix, saved, current)


def _json_like(value):
    return json.loads(json.dumps(value))


class _Distributed:
    """The process group, if ``torchrun`` started us (NCCL on GPUs, gloo on the CPU). One that exists
    already (a caller that trains several runs in one process keeps its own) is used, not destroyed."""

    def __init__(self, device_kind: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if device_kind == "auto":
            device_kind = "cuda" if torch.cuda.is_available() else "cpu"
        if device_kind == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device is 'cuda', but torch sees no CUDA device (use 'auto' or 'cpu')")
        self.device = torch.device(f"cuda:{self.local_rank}" if device_kind == "cuda" else "cpu")
        if device_kind == "cuda":
            torch.cuda.set_device(self.device)
        self.active = self.world > 1
        self.owns_group = self.active and not dist.is_initialized()
        if self.owns_group:
            dist.init_process_group("nccl" if device_kind == "cuda" else "gloo")

    def all_true(self, flag: bool) -> bool:
        if not self.active:
            return flag
        value = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(value, op=dist.ReduceOp.MIN)
        return bool(value.item() > 0)

    def gather(self, value):
        if not self.active:
            return [value]
        out = [None] * self.world
        dist.all_gather_object(out, value)
        return out

    def barrier(self):
        if self.active:
            dist.barrier()

    def close(self):
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()


def _peak_memory_gib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, KiB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**30


class Trainer:
    def __init__(self, config: TrainConfig):
        from surge.models.surge import SurGe

        if not isinstance(config, TrainConfig):
            raise check.InvalidType("config", "must be a TrainConfig (load_config, config_from_dict)", config)
        self.config = config.validate()
        self.dist = _Distributed(config.device)
        self.device = self.dist.device
        self.output_dir = Path(config.output_dir)
        self.is_main = self.dist.rank == 0
        world, batch = self.dist.world, config.batch_size
        if batch % world:
            raise ConfigError(f"batch_size must be divisible by the number of processes ({world}), got {batch}")
        self.local_batch = batch // world
        self.micro = config.micro_batch_size or self.local_batch
        if self.local_batch % self.micro:
            raise ConfigError(
                f"micro_batch_size must divide the per-process batch {self.local_batch} "
                f"(batch_size {batch} / {world} processes), got {self.micro}"
            )
        torch.manual_seed(config.seed)
        self.model = SurGe.from_config(config.model).to(self.device)
        precision = config.backbone_precision
        if precision == "auto":
            precision = "bf16" if self.device.type == "cuda" else "fp32"
        self.model.encoder.autocast_dtype = "bfloat16" if precision == "bf16" else None
        self.model.set_grad_checkpointing(config.grad_checkpointing)
        head = self.model.points_head
        is_nad = hasattr(head, "set_execution")
        width = config.fused_block_max_width
        if width is None:
            width = TRAINING_BLOCK_MAX_WIDTH if is_nad else 0
        if width:
            if not is_nad:
                raise ConfigError(f"fused_block_max_width applies to the NAD decoder; this model's is "
                                  f"{type(head).__name__} (leave it unset or set it to 0)")
            head.set_execution(dataclasses.replace(head.execution, block_max_width=width))
        fused = config.optim.fused
        self.optimizer = torch.optim.AdamW(
            parameter_groups(self.model, config.optim), betas=tuple(config.optim.betas), eps=config.optim.eps,
            weight_decay=config.optim.weight_decay, fused=self.device.type == "cuda" if fused is None else fused,
        )
        self.schedule = LRSchedule(config.schedule, config.steps)
        self.losses = LossSet(label_weights=config.loss.effective_label_weights(), terms=config.loss.effective_terms(),
                              protocol=config.loss.protocol)
        self.sources = [_source(f"data.sources[{i}]", s) for i, s in enumerate(config.data.sources)]
        self.step = 0
        self._wrapped = None
        self._frozen = None
        self._tensorboard = None
        self._loader = None
        self._pending: tuple[int, object] | None = None
        if config.data.num_workers > 0:
            from concurrent.futures import ThreadPoolExecutor

            self._loader = ThreadPoolExecutor(config.data.num_workers, thread_name_prefix="surge-data")
        self._resume()

    # ------------------------------------------------------------------------------ checkpoints

    def _resume(self) -> None:
        """Restores the newest valid checkpoint of ``output_dir`` (see the module docstring)."""
        root = self.output_dir / "checkpoints"
        if self.is_main and root.is_dir():
            for stale in [*root.glob(f".{CHECKPOINT_PREFIX}*"), *root.glob(f".{LATEST}.*.tmp")]:  # interrupted writes
                if stale.is_dir():
                    shutil.rmtree(stale, ignore_errors=True)
                else:
                    stale.unlink(missing_ok=True)
        folders = checkpoint_folders(self.output_dir)
        skipped = []
        for folder in folders:
            try:
                problem = checkpoint_problem(folder)
                if problem is None:
                    state = self._read_state(folder)
                    self._check_same_run(folder, state)  # another run's checkpoint is an error, not skipped
                    weights = self._read_weights(folder)
            except RunMismatch:
                raise
            except CheckpointError as error:
                problem = str(error)
            if problem is not None:
                skipped.append(f"{folder.name}: {problem}")
                if self.is_main:
                    log.warning("skipping checkpoint %s: %s", folder, problem)
                continue
            self._restore(folder, state, weights)
            if self.is_main:
                log.info("resumed from %s at step %d%s", folder, self.step,
                         f" (skipped {len(skipped)} newer: {'; '.join(skipped)})" if skipped else "")
            return
        if folders:
            raise CheckpointError(
                f"{root}: no valid checkpoint to resume from ({'; '.join(skipped)}); move these folders "
                "away to start afresh"
            )

    def _read_state(self, folder: Path) -> dict:
        """A checkpoint's trainer state; CheckpointError naming the file and the key."""
        path = folder / STATE_FILE
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as error:  # torch.load raises many types for a truncated or foreign file
            raise CheckpointError(f"{path}: not a readable trainer state (truncated or corrupt?): {error}") from error
        missing = [key for key in STATE_KEYS if not isinstance(state, dict) or key not in state]
        if missing:
            raise CheckpointError(f"{path}: missing key {missing[0]!r} (a trainer state holds {', '.join(STATE_KEYS)})")
        if state["step"] != step_of(folder):
            raise CheckpointError(f"{path}: holds step {state['step']!r}, its folder is {folder.name}")
        return state

    def _read_weights(self, folder: Path) -> dict:
        """A checkpoint's model weights, checked against the model; CheckpointError naming the file and key."""
        from surge.models.surge import WEIGHTS_NAME, check_state_dict, read_weights

        path = folder / MODEL_DIR / WEIGHTS_NAME
        weights = read_weights(path, "cpu")
        check_state_dict(self.model, weights, path, strict=True)
        return weights

    def _check_same_run(self, folder: Path, state: dict) -> None:
        """Refuses a checkpoint of another model or global batch: resuming it would not continue that run."""
        path = folder / STATE_FILE
        if state["batch_size"] != self.config.batch_size:
            raise RunMismatch(
                f"{path}: saved with batch_size {state['batch_size']}, this config has {self.config.batch_size}; "
                "resuming with another global batch would not continue the same run (use another output_dir)"
            )
        saved_model = _json_like(state["config"].get("model") if isinstance(state["config"], dict) else None)
        change = first_difference(saved_model, _json_like(self.config.model), "model")
        if change is not None:
            key, saved, current = change
            raise RunMismatch(
                f"{path}: saved with {key} = {saved!r}, this config has {current!r}; resuming would load the "
                "weights into another model (use another output_dir, or the saved model config)"
            )

    def _restore(self, folder: Path, state: dict, weights: dict) -> None:
        self.model.load_state_dict({k: v.to(self.device) for k, v in weights.items()})
        try:
            self.optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, RuntimeError) as error:
            raise CheckpointError(f"{folder / STATE_FILE}: key 'optimizer' does not fit this model's optimizer: {error}") from error
        self.step = state["step"]
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        if self.device.type == "cuda" and rng.get("cuda") is not None:
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])

    def save_checkpoint(self) -> Path | None:
        """Writes the checkpoint for the current step (process 0) as one atomic folder commit; prunes old ones."""
        self.dist.barrier()
        final = None
        if self.is_main:
            root = self.output_dir / "checkpoints"
            final = root / f"{CHECKPOINT_PREFIX}{self.step:07d}"
            state = {
                "step": self.step,
                "optimizer": self.optimizer.state_dict(),
                "batch_size": self.config.batch_size,
                "world_size": self.dist.world,
                "config": config_to_dict(self.config),
                "rng": {
                    "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
                    "numpy": np.random.get_state(),
                    "python": random.getstate(),
                },
            }

            def write(staging: Path) -> None:
                self.model.save_pretrained(staging / MODEL_DIR)
                torch.save(state, staging / STATE_FILE)
                write_manifest(staging)

            atomic.write_folder(final, write)
            atomic.write_text(root / LATEST, final.name + "\n")
            self._prune()
        self.dist.barrier()
        return final

    def _prune(self) -> None:
        """Keeps the newest ``keep_checkpoints`` up to this step (newer ones, skipped at resume, stay
        until this run overwrites them)."""
        keep = self.config.keep_checkpoints
        reached = [p for p in checkpoint_folders(self.output_dir) if step_of(p) <= self.step]
        for old in reached[keep:] if keep > 0 else []:
            shutil.rmtree(old, ignore_errors=True)

    # ----------------------------------------------------------------------------------- model

    def _training_module(self) -> nn.Module:
        """The module to call: rebuilt (DDP) when the backbone freezes or thaws."""
        frozen = self.schedule.backbone_frozen(self.step)
        if frozen != self._frozen:
            for name, parameter in self.model.named_parameters():
                if is_backbone_parameter(name):
                    parameter.requires_grad_(not frozen)
            self._frozen = frozen
            if self.dist.active:
                from torch.nn.parallel import DistributedDataParallel

                ids = [self.device.index] if self.device.type == "cuda" else None
                self._wrapped = DistributedDataParallel(self.model, device_ids=ids, broadcast_buffers=False)
            else:
                self._wrapped = self.model
        return self._wrapped

    # ------------------------------------------------------------------------------------ train

    def _plan(self, step: int):
        c = self.config
        return plan_step(c.data, [len(s) for s in self.sources], c.seed, step, c.steps, c.batch_size,
                         self.schedule.cooldown_start)

    def _micro_batches(self, plan):
        start = self.dist.rank * self.local_batch
        for offset in range(0, self.local_batch, self.micro):
            slots = range(start + offset, start + offset + self.micro)
            yield load_micro_batch(plan, self.sources, slots, self.config.seed)

    def _batches_for(self, plan) -> list[dict]:
        """This process's micro-batches of a step; with ``data.num_workers`` the next step's are
        loaded in background threads while this one computes (the content depends only on the plan)."""
        if self._pending is not None and self._pending[0] == plan.step:
            batches = self._pending[1].result()
        else:
            batches = list(self._micro_batches(plan))
        self._pending = None
        if self._loader is not None and plan.step + 1 < self.config.steps:
            upcoming = self._plan(plan.step + 1)
            self._pending = (upcoming.step, self._loader.submit(lambda: list(self._micro_batches(upcoming))))
        return batches

    def _generators(self, seeds: list[int]) -> list[torch.Generator]:
        return [torch.Generator(device=self.device).manual_seed(s) for s in seeds]

    def train_step(self) -> dict[str, float] | None:
        """One optimizer step; returns its log values, or None when it was skipped."""
        config = self.config
        module = self._training_module()
        module.train()
        rates = self.schedule.apply(self.optimizer, self.step)
        plan = self._plan(self.step)
        batches = self._batches_for(plan)
        scale = self.dist.world / config.batch_size
        sums = dict.fromkeys(["loss", *self.losses.terms], 0.0)  # the same keys on every process
        ok = True
        for index, batch in enumerate(batches):
            last = index == len(batches) - 1
            sync = contextlib.nullcontext() if last or not self.dist.active else module.no_sync()
            with sync:
                image = batch["image"].to(self.device, non_blocking=True)
                gt = batch["points"].to(self.device, non_blocking=True)
                mask = batch["mask"].to(self.device, non_blocking=True)
                intrinsics = batch["intrinsics"].to(self.device, non_blocking=True)
                pred = module(image, num_tokens=plan.num_tokens)["points"]
                ok = self.dist.all_true(ok and bool(torch.isfinite(pred).all()))
                if not ok:
                    break
                per_sample, values = self.losses(pred, gt, mask, intrinsics, batch["label_types"], self._generators(batch["seeds"]))
                (per_sample.sum() * scale).backward()
            sums["loss"] += float(per_sample.detach().sum())
            for name, value in values.items():
                sums[name] += float(value.sum())
        parameters = [p for p in self.model.parameters() if p.grad is not None]
        grad_norm = float("nan")
        if ok:
            grad_norm = float(torch.nn.utils.clip_grad_norm_(parameters, config.optim.grad_clip or math.inf))
            ok = math.isfinite(grad_norm)  # identical on every process: gradients are all-reduced
        if ok:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        if not ok:
            if self.is_main:
                log.warning("step %d skipped: non-finite prediction or gradient", plan.step)
            return None
        local = {k: v / self.local_batch for k, v in sums.items()}
        gathered = self.dist.gather(local)
        means = {k: sum(g[k] for g in gathered) / len(gathered) for k in local}
        return {
            **means, "grad_norm": grad_norm, "lr_decoder": rates.get("decoder", 0.0), "lr_backbone": rates.get("backbone", 0.0),
            "height": plan.height, "width": plan.width, "num_tokens": plan.num_tokens,
        }

    def fit(self, stop_after: int | None = None) -> list[dict]:
        """Trains to ``config.steps`` (or until ``stop_after`` steps of this call); returns the logged rows."""
        from tqdm import tqdm

        check.optional(check.integer_at_least, "stop_after", stop_after, 1)

        config = self.config
        if self.is_main:
            self.output_dir.mkdir(parents=True, exist_ok=True)
            atomic.write_text(self.output_dir / "config.json", json.dumps(config_to_dict(config), indent=2))
        end = config.steps if stop_after is None else min(config.steps, self.step + stop_after)
        logger = _CsvLog(self.output_dir / "train_log.csv", self.step) if self.is_main else None
        bar = tqdm(total=config.steps, initial=self.step, disable=not self.is_main, desc="train", dynamic_ncols=True)
        rows, window, window_start, window_images = [], [], time.perf_counter(), 0
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        while self.step < end:
            values = self.train_step()
            window_images += config.batch_size
            if values is not None:
                window.append(values)
            done = self.step
            if done % config.log_every == 0 or done == end:
                elapsed = time.perf_counter() - window_start
                steps = max(len(window), 1)
                memory = self.dist.gather(_peak_memory_gib(self.device))
                if window:
                    row = {"step": done, **{k: float(np.mean([w[k] for w in window if k in w])) for k in window[-1]}}
                    row.update(steps_per_s=steps / elapsed, images_per_s=window_images / elapsed,
                               peak_mem_gib=max(memory), peak_mem_gib_per_rank=";".join(f"{m:.3f}" for m in memory),
                               world_size=self.dist.world)
                    rows.append(row)
                    if logger is not None:
                        logger.write(row)
                        self._tensorboard_write(row)
                        bar.set_postfix(loss=f"{row['loss']:.4f}", it_s=f"{row['steps_per_s']:.2f}")
                window, window_start, window_images = [], time.perf_counter(), 0
            bar.update(1)
            if config.checkpoint_every and done % config.checkpoint_every == 0 and done < config.steps:
                self.save_checkpoint()
            if config.eval.every and done % config.eval.every == 0:
                self.evaluate()
        bar.close()
        if self.step >= config.steps:
            self.save_checkpoint()
        return rows

    def evaluate(self) -> dict | None:
        """Held-out metrics on ``eval.sources`` (process 0), appended to ``eval_log.csv``."""
        from .evaluate import evaluate_model, sources_for_eval

        report = None
        if self.is_main and self.config.eval.sources:
            e = self.config.eval
            datasets = sources_for_eval(e.sources, min_instance_area=e.min_instance_area)
            report = evaluate_model(self.model, datasets, num_tokens=self.config.data.num_tokens, max_samples=e.max_samples,
                                    align_resolution=e.align_resolution, size=(e.height, e.width) if e.height and e.width else None,
                                    protocol=e.protocol)
            flat = {"step": self.step, "protocol": e.protocol, **{f"{d}/{k}": v for d, m in report.items() for k, v in m.items()}}
            _CsvLog(self.output_dir / "eval_log.csv", None).write(flat)
        self.dist.barrier()
        return report

    def _tensorboard_write(self, row: dict) -> None:
        if self._tensorboard is None:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tensorboard = SummaryWriter(str(self.output_dir / "tensorboard"))
            except ImportError:
                log.info("TensorBoard logging skipped: torch.utils.tensorboard needs the tensorboard package")
                self._tensorboard = False
        if self._tensorboard:
            for key, value in row.items():
                if isinstance(value, (int, float)) and key != "step":
                    self._tensorboard.add_scalar(key, value, row["step"])

    def close(self) -> None:
        if self._loader is not None:
            self._loader.shutdown(wait=True, cancel_futures=True)
        if self._tensorboard:
            self._tensorboard.close()
        self.dist.close()


def _source(where: str, source):
    try:
        return build_source(source)
    except check.InvalidArgument as error:
        raise ConfigError(str(error.within(where))) from None


class _CsvLog:
    """Appends rows; on resume, first drops rows past the resumed step (the interrupted run's tail)."""

    def __init__(self, path: Path, resumed_step: int | None):
        self.path = path
        self.fields: list[str] | None = None
        if path.is_file():
            with path.open(newline="") as f:
                reader = csv.DictReader(f)
                self.fields = reader.fieldnames
                rows = [r for r in reader if resumed_step is None or int(r["step"]) <= resumed_step]
            if resumed_step is not None:
                self._rewrite(rows)

    def _rewrite(self, rows):
        with self.path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fields)
            writer.writeheader()
            writer.writerows(rows)

    def write(self, row: dict) -> None:
        if self.fields is None or any(k not in self.fields for k in row):
            old = []
            if self.path.is_file():
                with self.path.open(newline="") as f:
                    old = list(csv.DictReader(f))
            self.fields = list(dict.fromkeys([*(self.fields or []), *row]))
            self._rewrite(old)
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow(row)


def train(config: TrainConfig, stop_after: int | None = None) -> list[dict]:
    trainer = Trainer(config)
    try:
        return trainer.fit(stop_after=stop_after)
    finally:
        trainer.close()
