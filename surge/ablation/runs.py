"""One training run per (variant, seed): its config, its folder, training in resumable chunks, the
held-out evaluation, and the result JSON that marks it done.

A run's folder is ``OUT/runs/<variant>/seed<k>-<fingerprint>``, the fingerprint a hash of its whole
training config: another scale, another weight or other data give another folder, so nothing trained
under another config is reused or overwritten. Inside: ``train/`` (the trainer's output: checkpoints,
``train_log.csv``), ``curve.json`` (held-out metrics so far) and, once finished, ``result.json``. A
run is done when ``result.json`` parses, names this fingerprint and holds final metrics; otherwise it
is (re)started, and the trainer resumes from its latest checkpoint.

Seed k sets the model's initialisation and the data order (which scenes each step draws, the loss
patches); every variant of a seed sees the same steps in the same order.

A freshly initialised model may predict a mirrored scene: its point map aligns to the labels only
with a negative scale, and L_glob and L_loc discard such alignments (as MoGe's do), so only a surface
loss would train it; without one (the "none" row) it would not train at all. Which way a model starts
is a coin flip per initialisation (the sign of a few output weights). So before step 0 each run draws
initialisations (attempt 0 is the seed's own, then seeds derived from it) until most of a probe batch
of training scenes aligns with a positive scale; every variant gets the same rule, and the result
records the attempt.

Under ``torchrun`` every process runs the same runs in the same order (the trainer splits each
batch); process 0 evaluates and writes; whether to start another chunk before a deadline is agreed
by all processes.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from surge.data.moge_format import INDEX_FILE

from .scales import Scale
from .variants import Variant, loss_config, model_config

__all__ = ["DataSpec", "Run", "plan_runs", "execute_run", "load_result", "process_group", "RESULT_FORMAT",
           "HELD_OUT_SEED", "RunClock"]

log = logging.getLogger(__name__)

RESULT_FORMAT = "surge-ablation-run/1"
TRAIN_SEED = 0  # the synthetic training scenes: SyntheticDataset(seed=0), scene seeds 0 .. n-1
HELD_OUT_SEED = 1  # the held-out scenes: scene seeds 1_000_003 + i, never drawn in training
_SCENE_STRIDE = 1_000_003  # SyntheticDataset.scene_seed: seed * stride + index


@dataclass(frozen=True)
class DataSpec:
    """Training and held-out data. ``train``: MoGe-format folders to train on (empty: the synthetic
    scenes); ``eval``: benchmark folders to evaluate on (empty: held-out synthetic scenes);
    ``label_type`` of the training folders; ``eval_size``: (H, W) every held-out sample is resampled
    to (default: the scale's training size)."""

    train: tuple[str, ...] = ()
    eval: tuple[str, ...] = ()
    label_type: str = "synthetic"
    eval_size: tuple[int, int] | None = None

    @staticmethod
    def benchmark_folders(root: str | Path) -> list[Path]:
        """``root`` if it is a MoGe-format folder, else its sub-folders that are (sorted)."""
        root = Path(root).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"data folder {root} does not exist")
        if (root / INDEX_FILE).is_file():
            return [root]
        found = sorted(p for p in root.iterdir() if (p / INDEX_FILE).is_file())
        if not found:
            raise FileNotFoundError(f"{root}: neither a MoGe-format folder (no {INDEX_FILE}) nor a folder of them")
        return found

    @classmethod
    def from_folders(cls, train: str | None, eval: str | None, label_type: str = "synthetic",
                     eval_size: tuple[int, int] | None = None) -> "DataSpec":
        train_folders = tuple(str(p) for p in cls.benchmark_folders(train)) if train else ()
        eval_folders = tuple(str(p) for p in cls.benchmark_folders(eval)) if eval else ()
        shared = sorted(set(train_folders) & set(eval_folders))
        if shared:
            raise ValueError(f"the held-out data must not be trained on: {shared[0]} is in both --train-data and --eval-data")
        return cls(train_folders, eval_folders, label_type, eval_size)

    def train_sources(self, scale: Scale) -> list[dict[str, Any]]:
        if not self.train:
            if scale.train_scenes >= _SCENE_STRIDE:
                raise ValueError(f"train_scenes {scale.train_scenes} would reach the held-out scenes (< {_SCENE_STRIDE})")
            return [{"name": "synthetic", "kind": "synthetic", "num_scenes": scale.train_scenes, "seed": TRAIN_SEED}]
        return [{"name": Path(p).name, "kind": "moge", "path": p, "label_type": self.label_type} for p in self.train]

    def eval_sources(self, scale: Scale) -> list[dict[str, Any]]:
        if not self.eval:
            return [{"name": "synthetic-heldout", "kind": "synthetic", "num_scenes": scale.eval_scenes, "seed": HELD_OUT_SEED}]
        return [{"name": Path(p).name, "kind": "moge", "path": p} for p in self.eval]


def train_config(variant: Variant, seed: int, scale: Scale, data: DataSpec, device: str = "auto") -> dict[str, Any]:
    """The run's training config (everything but ``output_dir``), as ``config_from_dict`` takes it."""
    side = scale.image_side
    height, width = data.eval_size or (side, side)
    return {
        "seed": seed, "steps": scale.steps, "batch_size": scale.batch_size, "checkpoint_every": scale.checkpoint_every,
        "keep_checkpoints": 1, "log_every": scale.log_every, "device": device,
        "model": model_config(variant, scale), "loss": loss_config(variant, scale),
        "data": {"sources": data.train_sources(scale), "image_area": side * side, "num_tokens": scale.num_tokens,
                 "high_res_fraction": 0.0, "aspect_ratio_range": [1.0, 1.0], "size_multiple": 2,
                 "num_workers": scale.num_workers},
        "optim": {"decoder_lr": scale.decoder_lr, "backbone_lr": scale.backbone_lr},
        "schedule": scale.lr_schedule(),
        "eval": {"every": 0, "sources": data.eval_sources(scale), "max_samples": scale.eval_scenes,
                 "align_resolution": scale.eval_align_resolution, "min_instance_area": scale.min_instance_area,
                 "height": height, "width": width},
    }


def fingerprint(config: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:10]


@dataclass(frozen=True)
class Run:
    variant: Variant
    seed: int
    config: dict[str, Any] = field(compare=False)
    fingerprint: str
    folder: Path = field(compare=False)
    eval_steps: tuple[int, ...] = field(compare=False)

    @property
    def name(self) -> str:
        return f"{self.variant.key}/seed{self.seed}"

    @property
    def result_path(self) -> Path:
        return self.folder / "result.json"


def plan_runs(variants: list[Variant], scale: Scale, data: DataSpec, root: Path, device: str = "auto") -> list[Run]:
    """Every (variant, seed) once, seed by seed (an interrupted ablation has every variant's first
    seeds before anyone's last); variants with one config (the NAD + L_pgm row of both ablations) once."""
    runs, seen = [], set()
    for seed in range(scale.seeds):
        for variant in variants:
            config = train_config(variant, seed, scale, data, device)
            key = fingerprint(config)
            if (variant.key, key) in seen:
                continue
            seen.add((variant.key, key))
            folder = Path(root) / "runs" / variant.key / f"seed{seed}-{key}"
            runs.append(Run(variant, seed, config, key, folder, tuple(scale.eval_steps())))
    return runs


# ----------------------------------------------------------------------------------------- results


def load_result(path: Path, expected_fingerprint: str | None = None) -> dict | None:
    """The run's result if ``path`` holds a valid one (for this fingerprint), else None."""
    try:
        result = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(result, dict) or result.get("format") != RESULT_FORMAT:
        return None
    if expected_fingerprint is not None and result.get("fingerprint") != expected_fingerprint:
        return None
    final = result.get("final")
    if not isinstance(final, dict) or not final:
        return None
    if not all(isinstance(m, dict) and m and all(isinstance(v, (int, float)) for v in m.values()) for m in final.values()):
        return None
    return result


def _write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(handle, "w") as f:
        json.dump(value, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)


def _train_curve(log_path: Path) -> list[dict[str, float]]:
    if not log_path.is_file():
        return []
    keep = ("step", "loss", "glob", "loc4", "loc16", "loc64", "pgm", "normal", "gm", "grad_norm", "lr_decoder", "steps_per_s")
    rows = []
    with log_path.open(newline="") as f:
        for row in csv.DictReader(f):
            rows.append({k: float(row[k]) for k in keep if row.get(k) not in (None, "")})
    return rows


class RunClock:
    """What the process has measured, to decide whether the next chunk fits before a deadline."""

    def __init__(self, deadline: float | None):
        self.deadline = deadline
        self.step_seconds: dict[str, float] = {}
        self.eval_seconds = 0.0

    def fits(self, variant: str, steps: int, evaluates: bool) -> bool:
        if self.deadline is None:
            return True
        per_step = self.step_seconds.get(variant, max(self.step_seconds.values(), default=0.0))
        needed = per_step * steps + (self.eval_seconds if evaluates else 0.0)
        return time.time() + needed <= self.deadline


def _chunk_ends(run: Run, start: int, checkpoint_every: int) -> list[int]:
    steps = run.config["steps"]
    ends = set(run.eval_steps) | set(range(checkpoint_every, steps + 1, checkpoint_every)) | {steps}
    return sorted(e for e in ends if e > start)


@contextlib.contextmanager
def process_group(device: str):
    """Under ``torchrun``, one process group for every run of the call: each run's trainer uses it and
    leaves it (tearing a group down and building another in one process can hang). A no-op alone."""
    from surge.train.trainer import _Distributed  # the trainer's own rules for the group and the device

    group = _Distributed(device)
    try:
        yield group
    finally:
        group.close()


def execute_run(run: Run, clock: RunClock, progress: Callable[[str], None] = print) -> dict | None:
    """Trains and evaluates ``run`` to the end, resuming whatever it finds; returns its result, or None
    when the deadline stopped it (its checkpoints stay for the next call)."""
    from surge.train.config import config_from_dict
    from surge.train.trainer import Trainer

    config = config_from_dict({**run.config, "output_dir": str(run.folder / "train")})
    trainer = Trainer(config)
    try:
        return _train_and_evaluate(run, trainer, clock, progress)
    finally:
        trainer.close()


PROBE_SCENES = 8
MAX_INIT_ATTEMPTS = 16


def _init_seed(seed: int, attempt: int) -> int:
    return seed if attempt == 0 else int(hashlib.sha256(f"{seed}/{attempt}".encode()).hexdigest()[:12], 16)


def choose_initialisation(trainer) -> int:
    """Replaces the trainer's fresh model by the first initialisation whose prediction aligns with a
    positive scale on most probe scenes (see the module docstring); returns its attempt number. The
    global RNG is left as the trainer had it."""
    from surge.losses import global_point_loss
    from surge.models.surge import SurGe

    config, device = trainer.config, trainer.device
    source = trainer.sources[0]
    side = round(config.data.image_area ** 0.5)
    samples = [source.sample(i, side, side) for i in range(min(PROBE_SCENES, len(source)))]
    samples = [s for s in samples if s is not None]
    image = torch.stack([s["image"] for s in samples]).to(device)
    gt, mask = torch.stack([s["points"] for s in samples]).to(device), torch.stack([s["mask"] for s in samples]).to(device)
    glob = next(t for t in trainer.losses.terms.values() if t.kind == "glob")
    rng = torch.get_rng_state()
    cuda_rng = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    try:
        for attempt in range(MAX_INIT_ATTEMPTS):
            if attempt:
                torch.manual_seed(_init_seed(config.seed, attempt))
                trainer.model.load_state_dict(SurGe.from_config(config.model).state_dict())
            with torch.no_grad():
                pred = trainer.model(image, num_tokens=config.data.num_tokens)["points"].float()
            _, scale = global_point_loss(pred, gt, mask, align_resolution=glob.align_resolution, trunc=glob.trunc)
            if float((scale > 0).float().mean()) >= 0.5:
                return attempt
        log.warning("no initialisation of %d aligned with a positive scale; training the last", MAX_INIT_ATTEMPTS)
        return attempt
    finally:
        torch.set_rng_state(rng)
        if cuda_rng is not None:
            torch.cuda.set_rng_state_all(cuda_rng)


def _agree(trainer, flag: bool) -> bool:
    return all(trainer.dist.gather(flag))


def _train_and_evaluate(run: Run, trainer, clock: RunClock, progress) -> dict | None:
    curve_path = run.folder / "curve.json"
    state = {"eval": {}, "train_seconds": 0.0, "eval_seconds": 0.0}
    if curve_path.is_file() and trainer.step > 0:  # at step 0 nothing of an earlier attempt counts
        try:
            state.update(json.loads(curve_path.read_text()))
        except ValueError:
            log.warning("%s: unreadable; its held-out points are evaluated again", curve_path)
    # Points past the checkpoint the trainer resumed from belong to steps that run again.
    state["eval"] = {s: m for s, m in state["eval"].items() if int(s) <= trainer.step}
    steps = run.config["steps"]
    if trainer.step > 0:
        progress(f"  {run.name}: resuming at step {trainer.step} of {steps}")
    else:  # a fresh model: no checkpoint yet
        state["init_attempt"] = choose_initialisation(trainer)

    def evaluate() -> None:
        start = time.perf_counter()
        report = trainer.evaluate()
        seconds = time.perf_counter() - start
        clock.eval_seconds = max(clock.eval_seconds, seconds)
        state["eval"][str(trainer.step)] = report  # None on the other processes: process 0 evaluates
        state["eval_seconds"] += seconds
        if trainer.is_main:
            _write_json(curve_path, state)

    while True:
        if trainer.step in run.eval_steps and str(trainer.step) not in state["eval"]:
            evaluate()
        if trainer.step >= steps:
            break
        end = _chunk_ends(run, trainer.step, trainer.config.checkpoint_every)[0]
        if not _agree(trainer, clock.fits(run.variant.key, end - trainer.step, end in run.eval_steps)):
            progress(f"  {run.name}: stopped at step {trainer.step} of {steps} (time limit); the next call resumes it")
            return None
        start, first = time.perf_counter(), trainer.step
        trainer.fit(stop_after=end - trainer.step)
        seconds = time.perf_counter() - start
        clock.step_seconds[run.variant.key] = seconds / max(trainer.step - first, 1)
        state["train_seconds"] += seconds
        if trainer.is_main:
            _write_json(curve_path, state)

    result = None
    if trainer.is_main:
        parameters = {name: sum(p.numel() for p in getattr(trainer.model, name).parameters())
                      for name in ("encoder", "points_head")}
        device = trainer.device
        result = {
            "format": RESULT_FORMAT,
            "variant": dataclasses.asdict(run.variant),
            "seed": run.seed,
            "fingerprint": run.fingerprint,
            "config": run.config,
            "parameters": parameters,
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "world_size": trainer.dist.world,
            "init_attempt": state.get("init_attempt", 0),
            "train_seconds": state["train_seconds"],
            "eval_seconds": state["eval_seconds"],
            "final": state["eval"][str(steps)],
            "curve": {
                "train": _train_curve(run.folder / "train" / "train_log.csv"),
                "eval": [{"step": int(s), "metrics": m} for s, m in sorted(state["eval"].items(), key=lambda kv: int(kv[0]))],
            },
        }
        _write_json(run.result_path, result)
    trainer.dist.barrier()
    return result if trainer.is_main else {"fingerprint": run.fingerprint}
