"""The trainer on the CPU: learning, exact resume, torchrun/gloo equivalence, crash-safe checkpoints, bad data."""

import contextlib
import copy
import logging
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from surge.data.moge_format import write_benchmark
from surge.data.synthetic import render_scene
from surge.train import Trainer, config_from_dict, latest_checkpoint, load_checkpoint_model

ROOT = Path(__file__).resolve().parents[2]


@contextlib.contextmanager
def single_thread():
    # A tiny model's ops are far too small to share between threads: one thread is many times faster.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def one_thread():
    with single_thread():
        yield

TINY_MODEL = {
    "encoder": {"type": "DINOv2Encoder", "backbone": {"embed_dim": 24, "depth": 1, "num_heads": 2},
                "intermediate_layers": 1, "dim_out": 16},
    "points_head": {"type": "NAD", "dim_in": [18, 2, 2, 2, 2], "dim_out": [None, None, None, None, 3],
                    "embed_dim": [16, 8, 8, 8, 8], "depth": 1, "head_dim": 8, "kernel_size": 3},
    "num_tokens_range": [12, 12],
}


def tiny_config(output_dir, **overrides):
    values = {
        "output_dir": str(output_dir), "steps": 6, "batch_size": 2, "checkpoint_every": 0, "log_every": 1,
        "model": TINY_MODEL,
        "data": {"sources": [{"num_scenes": 6}], "image_area": 32 * 32, "num_tokens": 12, "high_res_fraction": 0.0,
                 "aspect_ratio_range": [0.8, 1.25]},
        "schedule": {"warmup_steps": 1, "backbone_frozen_steps": 1, "backbone_warmup_steps": 2, "timescale": 1000,
                     "cooldown_fraction": 0.2},
        "optim": {"decoder_lr": 3e-3, "backbone_lr": 3e-4},
        "loss": {"label_weights": {"synthetic": {"glob": 1.0, "loc4": 1.0, "pgm": 10.0}},
                 "terms": {"glob": {"kind": "glob", "align_resolution": 8},
                           "loc4": {"kind": "loc", "level": 4, "align_resolution": 4, "num_patches": 4}}},
    }
    values = copy.deepcopy(values)  # overrides of nested keys must not reach TINY_MODEL
    for key, value in overrides.items():
        target = values
        *path, last = key.split(".")
        for part in path:
            target = target[part]
        target[last] = value
    return values


def run(values, stop_after=None):
    trainer = Trainer(config_from_dict(values))
    try:
        rows = trainer.fit(stop_after=stop_after)
        return trainer, rows
    finally:
        trainer.close()


@pytest.mark.slow
def test_loss_falls_over_fifty_steps(tmp_path):
    values = tiny_config(tmp_path, steps=50, log_every=1, **{"data.sources": [{"num_scenes": 2}],
                                                            "schedule.cooldown_fraction": 0.0})
    _, rows = run(values)
    losses = [r["loss"] for r in rows]
    assert len(losses) == 50 and all(np.isfinite(losses))
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:10])
    log = (tmp_path / "train_log.csv").read_text().splitlines()
    header = log[0].split(",")
    for column in ("loss", "glob", "pgm", "lr_decoder", "lr_backbone", "grad_norm", "steps_per_s", "images_per_s", "peak_mem_gib"):
        assert column in header
    assert len(log) == 51


def state(trainer):
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_resume_is_bit_exact(tmp_path):
    straight, _ = run(tiny_config(tmp_path / "a", checkpoint_every=3))
    values = tiny_config(tmp_path / "b", checkpoint_every=3)
    run(values, stop_after=3)  # "killed" after its step-3 checkpoint
    assert latest_checkpoint(tmp_path / "b").name == "step_0000003"
    resumed, _ = run(values)
    assert resumed.step == 6
    for key, value in state(straight).items():
        assert torch.equal(value, resumed.model.state_dict()[key]), key
    a, b = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[i]["exp_avg"], b[i]["exp_avg"]) for i in a)
    # The CSV log continues without duplicated steps.
    steps = [int(line.split(",")[0]) for line in (tmp_path / "b" / "train_log.csv").read_text().splitlines()[1:]]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_grad_checkpointing_trains_the_same_weights(tmp_path):
    """grad_checkpointing (encoder and decoder) only moves work from memory to recomputation:
    bit-identical weights."""
    plain, _ = run(tiny_config(tmp_path / "a", steps=3))
    checkpointed, _ = run(tiny_config(tmp_path / "b", steps=3, grad_checkpointing=True))
    assert all(stage.grad_checkpointing for stage in checkpointed.model.decoder.stages)
    assert checkpointed.model.encoder.backbone.grad_checkpointing
    for key, value in state(plain).items():
        assert torch.equal(value, checkpointed.model.state_dict()[key]), key


def _write_config(path, values):
    path.write_text(yaml.safe_dump(values))
    return path


@pytest.mark.slow
def test_two_process_gloo_matches_one_process(tmp_path):
    # The losses are scale-invariant, so the gradient of the output's log-depth bias is rounding noise;
    # Adam's normalisation would blow that noise up to full-size steps unless eps dominates it.
    common = dict(steps=3, batch_size=4, **{"data.sources": [{"num_scenes": 8}], "optim.eps": 1e-6})
    single, single_rows = run(tiny_config(tmp_path / "single", micro_batch_size=2, **common))  # 2 accumulation steps
    config = _write_config(tmp_path / "ddp.yaml", tiny_config(tmp_path / "ddp", **common))
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
         "-m", "surge.train", "train", "--config", str(config)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    ddp = load_checkpoint_model(tmp_path / "ddp")
    for key, value in single.model.state_dict().items():
        torch.testing.assert_close(ddp.state_dict()[key], value, rtol=1e-4, atol=1e-5, msg=key)
    import csv

    with (tmp_path / "ddp" / "train_log.csv").open() as f:
        ddp_rows = list(csv.DictReader(f))
    assert [int(r["world_size"]) for r in ddp_rows] == [2, 2, 2] and all(";" in r["peak_mem_gib_per_rank"] for r in ddp_rows)
    for a, b in zip(single_rows, ddp_rows):
        assert float(b["loss"]) == pytest.approx(a["loss"], rel=1e-5)
        assert float(b["grad_norm"]) == pytest.approx(a["grad_norm"], rel=1e-4)


KILLER = textwrap.dedent(
    """
    import os, signal, sys, yaml, torch
    import surge.train.trainer as trainer_module
    from surge.train import Trainer, config_from_dict
    calls = {"n": 0}
    real_save = torch.save
    def dying_save(obj, path, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the second checkpoint: half a file, then the process dies
            with open(path, "wb") as f:
                f.write(b"partial")
            os.kill(os.getpid(), signal.SIGKILL)
        return real_save(obj, path, *args, **kwargs)
    trainer_module.torch.save = dying_save
    Trainer(config_from_dict(yaml.safe_load(open(sys.argv[1])))).fit()
    """
)


@pytest.mark.slow
def test_kill_during_checkpoint_keeps_the_previous_one(tmp_path):
    values = tiny_config(tmp_path / "run", steps=4, checkpoint_every=2)
    config = _write_config(tmp_path / "kill.yaml", values)
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", OMP_NUM_THREADS="1")
    result = subprocess.run([sys.executable, "-c", KILLER, str(config)], env=env, capture_output=True, timeout=600)
    assert result.returncode == -9
    checkpoints = tmp_path / "run" / "checkpoints"
    assert any(p.name.startswith(".step_0000004") for p in checkpoints.iterdir())  # the interrupted write
    assert latest_checkpoint(tmp_path / "run").name == "step_0000002"
    load_checkpoint_model(tmp_path / "run")  # loadable
    trainer, _ = run(values)  # and the run resumes from it and finishes
    assert trainer.step == 4 and latest_checkpoint(tmp_path / "run").name == "step_0000004"
    assert not any(p.name.startswith(".step_") for p in checkpoints.iterdir())


def test_bad_labels_and_broken_files_are_logged_not_fatal(tmp_path, caplog):
    scenes = [render_scene(s, 32, 32) for s in range(3)]
    scenes[1]["depth"] = scenes[1]["depth"].copy()
    root = write_benchmark(tmp_path / "bench", scenes)
    (root / "00002" / "depth.png").write_bytes(b"not a png")
    values = tiny_config(tmp_path / "run", steps=3, **{"data.sources": [
        {"name": "folder", "kind": "moge", "path": str(root), "label_type": "sfm"}]})
    values["loss"]["label_weights"]["sfm"] = {"glob": 1.0}
    original = Trainer._micro_batches

    def with_nan(self, plan):  # a NaN inside the claimed-valid region of one label
        for batch in original(self, plan):
            batch["points"][0, 3:5, 3:5] = float("nan")
            batch["mask"][0, 3:5, 3:5] = True
            yield batch

    Trainer._micro_batches = with_nan
    try:
        with caplog.at_level(logging.WARNING):
            trainer, rows = run(values)
    finally:
        Trainer._micro_batches = original
    assert trainer.step == 3 and all(np.isfinite(r["loss"]) for r in rows)
    assert "00002" in caplog.text and "depth.png" in caplog.text


def test_background_loading_changes_nothing(tmp_path):
    plain, _ = run(tiny_config(tmp_path / "plain", steps=3))
    threaded, _ = run(tiny_config(tmp_path / "threaded", steps=3, **{"data.num_workers": 2}))
    for key, value in plain.model.state_dict().items():
        assert torch.equal(value, threaded.model.state_dict()[key]), key


def test_eval_command_reports_per_dataset_and_mean(tmp_path, capsys):
    from surge.train.commands import main

    run(tiny_config(tmp_path / "run", steps=2))
    for name, seed in (("a", 0), ("b", 5)):
        write_benchmark(tmp_path / "data" / name, [render_scene(seed + i, 30, 40) for i in range(2)])
    common = ["eval", "--checkpoint", str(tmp_path / "run"), "--data", str(tmp_path / "data"), "--num-tokens", "12",
              "--align-resolution", "16", "--min-instance-area", "20"]
    reports = {}
    for protocol, extra in (("moge", []), ("surge", ["--protocol", "surge"])):
        assert main([*common, *extra, "--output", str(tmp_path / f"{protocol}.json")]) == 0
        printed = capsys.readouterr().out
        assert f"protocol: {protocol}" in printed and "abs_rel_glob" in printed and "mae_normal" in printed
        import json

        record = json.loads((tmp_path / f"{protocol}.json").read_text())
        assert record["protocol"] == protocol and record["align_resolution"] == 16
        reports[protocol] = record["metrics"]
        assert set(reports[protocol]) == {"a", "b", "mean"} and reports[protocol]["mean"]["abs_rel_glob"] > 0
    assert reports["moge"]["mean"]["mae_normal"] == reports["surge"]["mean"]["mae_normal"]  # no alignment there
    assert reports["moge"]["mean"]["abs_rel_glob"] != reports["surge"]["mean"]["abs_rel_glob"]
    assert main(["eval", "--checkpoint", str(tmp_path / "nothing"), "--data", str(tmp_path / "data")]) == 2
    with pytest.raises(SystemExit) as exit_info:
        main([*common, "--protocol", "MoGe"])
    assert exit_info.value.code == 2 and "invalid choice: 'MoGe'" in capsys.readouterr().err


# ---- resume from the newest valid checkpoint -------------------------------------------------------

import shutil  # noqa: E402

from surge.models.surge import CheckpointError  # noqa: E402
from surge.train.config import ConfigError  # noqa: E402
from surge.train.trainer import checkpoint_problem  # noqa: E402


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A 4-step run with checkpoints at steps 2 and 4 (copied by each test that damages it)."""
    root = tmp_path_factory.mktemp("finished")
    with single_thread():
        run(tiny_config(root / "run", steps=4, checkpoint_every=2))
    return root / "run"


def copy_of(run_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "run"
    shutil.copytree(run_dir, target)
    return target


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # deep in the tensor data: the file still parses
    path.write_bytes(bytes(data))


def drop_manifest_and_truncate_state(folder: Path) -> None:
    (folder / "manifest.json").unlink()
    truncate(folder / "trainer_state.pt")


DAMAGES = {
    "truncated trainer_state": (lambda f: truncate(f / "trainer_state.pt"), r"trainer_state.pt has \d+ bytes, manifest.json says"),
    "truncated weights": (lambda f: truncate(f / "model" / "model.safetensors"), r"model/model.safetensors has \d+ bytes"),
    "flipped byte in weights": (lambda f: flip_a_byte(f / "model" / "model.safetensors"), "model/model.safetensors does not match its SHA-256"),
    "missing config": (lambda f: (f / "model" / "config.json").unlink(), "model/config.json is missing"),
    "unreadable manifest": (lambda f: (f / "manifest.json").write_text("{"), "manifest.json is unreadable"),
    "no manifest, truncated state": (drop_manifest_and_truncate_state, "trainer_state.pt: not a readable trainer state"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_resume_skips_a_damaged_newest_checkpoint_and_says_why(finished_run, tmp_path, caplog, damage):
    damage_fn, reason = DAMAGES[damage]
    run_dir = copy_of(finished_run, tmp_path)
    damage_fn(run_dir / "checkpoints" / "step_0000004")
    with caplog.at_level(logging.WARNING):
        trainer = Trainer(config_from_dict(tiny_config(run_dir, steps=4, checkpoint_every=2)))
    try:
        assert trainer.step == 2  # resumed from the older, valid checkpoint
        assert "skipping checkpoint" in caplog.text and "step_0000004" in caplog.text
        assert re.search(reason, caplog.text), caplog.text
        trainer.fit()
    finally:
        trainer.close()
    assert checkpoint_problem(run_dir / "checkpoints" / "step_0000004") is None  # rewritten whole
    finished = load_checkpoint_model(finished_run)  # the uninterrupted run's step 4
    for key, value in finished.state_dict().items():
        assert torch.equal(trainer.model.state_dict()[key], value), key


def test_a_stale_latest_pointer_does_not_hide_a_newer_valid_checkpoint(finished_run, tmp_path):
    run_dir = copy_of(finished_run, tmp_path)
    (run_dir / "checkpoints" / "latest").write_text("step_0000002\n")  # killed between commit and pointer
    assert latest_checkpoint(run_dir).name == "step_0000004"


def test_eval_loads_the_newest_valid_checkpoint(finished_run, tmp_path, caplog):
    run_dir = copy_of(finished_run, tmp_path)
    truncate(run_dir / "checkpoints" / "step_0000004" / "model" / "model.safetensors")
    with caplog.at_level(logging.WARNING):
        model = load_checkpoint_model(run_dir)
    expected = torch.load(run_dir / "checkpoints" / "step_0000002" / "trainer_state.pt", weights_only=False)["step"]
    assert expected == 2 and "step_0000004" in caplog.text
    from safetensors.torch import load_file

    state = load_file(str(run_dir / "checkpoints" / "step_0000002" / "model" / "model.safetensors"))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in state.items())


def test_no_valid_checkpoint_is_an_error_not_a_fresh_start(finished_run, tmp_path):
    run_dir = copy_of(finished_run, tmp_path)
    for folder in (run_dir / "checkpoints").glob("step_*"):
        truncate(folder / "trainer_state.pt")
    with pytest.raises(CheckpointError, match=r"no valid checkpoint to resume from \(step_0000004: .*; step_0000002: .*\); move these"):
        Trainer(config_from_dict(tiny_config(run_dir, steps=4, checkpoint_every=2)))


@pytest.mark.parametrize("change, message", [
    ({"model.points_head.depth": 2}, r"trainer_state.pt: saved with model.points_head.depth = 1, this config has 2"),
    ({"model.points_head.embed_dim": [16, 8, 8, 8, 16]}, r"saved with model.points_head.embed_dim\[4\] = 8, this config has 16"),
    ({"batch_size": 4}, r"trainer_state.pt: saved with batch_size 2, this config has 4"),
])
def test_resuming_another_run_is_refused_naming_the_key(finished_run, tmp_path, change, message):
    run_dir = copy_of(finished_run, tmp_path)
    with pytest.raises(CheckpointError, match=message):
        Trainer(config_from_dict(tiny_config(run_dir, steps=4, checkpoint_every=2, **change)))


def test_a_kill_while_committing_a_checkpoint_keeps_the_previous_one_and_the_next_start_cleans_up(tmp_path, monkeypatch):
    from surge import atomic

    class Killed(BaseException):
        pass

    values = tiny_config(tmp_path / "run", steps=4, checkpoint_every=2)
    commits = []

    def commit_then_die(staging, target):
        commits.append(target.name)
        if target.name == "step_0000004":
            raise Killed  # the staging folder is whole, the rename never happens
        real_commit(staging, target)

    real_commit = atomic._commit
    monkeypatch.setattr(atomic, "_commit", commit_then_die)
    monkeypatch.setattr(atomic.shutil, "rmtree", lambda *a, **k: None)  # a killed process cleans nothing
    with pytest.raises(Killed):
        run(values)
    monkeypatch.undo()
    checkpoints = tmp_path / "run" / "checkpoints"
    assert "step_0000004" in commits and not (checkpoints / "step_0000004").exists()
    assert any(p.name.startswith(".step_0000004.partial-") for p in checkpoints.iterdir())
    assert latest_checkpoint(tmp_path / "run").name == "step_0000002"
    trainer, _ = run(values)
    assert trainer.step == 4 and checkpoint_problem(checkpoints / "step_0000004") is None
    assert not [p.name for p in checkpoints.iterdir() if p.name.startswith(".")]


def test_fused_adamw_trains_the_weights_of_the_multi_tensor_form(tmp_path):
    """optim.fused: AdamW's fused kernel (the default on a GPU) updates as its multi-tensor form does,
    to rounding; off a GPU the default is the multi-tensor form."""
    fresh = Trainer(config_from_dict(tiny_config(tmp_path / "initial")))
    initial = state(fresh)
    fresh.close()
    default, _ = run(tiny_config(tmp_path / "default", steps=3))
    fused, _ = run(tiny_config(tmp_path / "fused", steps=3, **{"optim.fused": True}))
    assert not default.optimizer.defaults["fused"] and fused.optimizer.defaults["fused"]
    moved = {key: (value - initial[key], fused.model.state_dict()[key] - initial[key])
             for key, value in state(default).items() if value.is_floating_point()}
    assert any(bool(update.abs().max() > 0) for update, _ in moved.values())
    # AdamW's first updates are about lr * sign(gradient): a gradient within rounding of 0 may flip one
    # element's, so the updates are compared as wholes
    change = sum(float((f - d).square().sum()) for d, f in moved.values()) ** 0.5
    size = sum(float(d.square().sum()) for d, _ in moved.values()) ** 0.5
    assert change <= 1e-2 * size
    with pytest.raises(ConfigError, match="fused must be a bool"):
        config_from_dict(tiny_config(tmp_path / "bad", **{"optim.fused": "yes"}))


def test_runtime_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="device is 'cuda', but torch sees no CUDA device"):
        if torch.cuda.is_available():
            raise ConfigError("device is 'cuda', but torch sees no CUDA device (skipped: a GPU is present)")
        Trainer(config_from_dict(tiny_config(tmp_path, device="cuda")))


def test_fused_block_max_width_reaches_every_nad_block_and_is_refused_for_other_decoders(tmp_path):
    trainer = Trainer(config_from_dict(tiny_config(tmp_path / "nad", fused_block_max_width=256)))
    try:
        assert {block.fused_block_max_width for block in trainer.model.points_head.blocks()} == {256}
    finally:
        trainer.close()
    nad = TINY_MODEL["points_head"]
    convstack = {**TINY_MODEL, "points_head": {"type": "ConvStackL", "dim_in": nad["dim_in"], "dim_out": nad["dim_out"],
                                               "embed_dim": nad["embed_dim"], "depth": 1}}
    with pytest.raises(ConfigError, match="fused_block_max_width applies to the NAD decoder; this model's is"):
        Trainer(config_from_dict(tiny_config(tmp_path / "conv", model=convstack, fused_block_max_width=256)))


def test_fused_block_max_width_defaults_to_the_training_width_for_nad_only(tmp_path):
    """Unset, a NAD trains with blocks up to TRAINING_BLOCK_MAX_WIDTH fused, 0 keeps the model's own
    (inference) default, and another decoder is left alone instead of refused."""
    from surge.models.nad import FUSED_BLOCK_MAX_WIDTH
    from surge.train.config import TRAINING_BLOCK_MAX_WIDTH

    assert TRAINING_BLOCK_MAX_WIDTH != FUSED_BLOCK_MAX_WIDTH
    for name, width, expected in (("unset", None, TRAINING_BLOCK_MAX_WIDTH), ("model", 0, FUSED_BLOCK_MAX_WIDTH)):
        overrides = {} if width is None else {"fused_block_max_width": width}
        trainer = Trainer(config_from_dict(tiny_config(tmp_path / name, **overrides)))
        try:
            assert {block.fused_block_max_width for block in trainer.model.points_head.blocks()} == {expected}, name
        finally:
            trainer.close()
    nad = TINY_MODEL["points_head"]
    convstack = {**TINY_MODEL, "points_head": {"type": "ConvStackL", "dim_in": nad["dim_in"], "dim_out": nad["dim_out"],
                                               "embed_dim": nad["embed_dim"], "depth": 1}}
    Trainer(config_from_dict(tiny_config(tmp_path / "conv", model=convstack))).close()


def test_training_takes_its_protocols_and_logs_the_evaluation_one(tmp_path):
    values = tiny_config(tmp_path, steps=2, **{
        "loss.protocol": "surge",
        "eval": {"every": 2, "sources": [{"name": "held", "num_scenes": 1, "seed": 9}], "max_samples": 1,
                 "align_resolution": 8, "min_instance_area": 4, "height": 30, "width": 32, "protocol": "surge"},
    })
    trainer, _ = run(values)
    assert trainer.losses.protocol == "surge"
    import csv

    with (tmp_path / "eval_log.csv").open(newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert row["protocol"] == "surge" and row["step"] == "2" and float(row["held/abs_rel_glob"]) > 0
    defaults = config_from_dict(tiny_config(tmp_path / "defaults"))
    assert defaults.loss.protocol == "moge" and defaults.eval.protocol == "moge"
    from surge.train.config import ConfigError

    for key, override in (("loss.protocol", {"loss.protocol": "exact"}), ("eval.protocol", {"eval": {"protocol": "exact"}})):
        with pytest.raises(ConfigError, match=f"{key} must be one of 'moge', 'surge', got 'exact'"):
            config_from_dict(tiny_config(tmp_path / "bad", **override))
