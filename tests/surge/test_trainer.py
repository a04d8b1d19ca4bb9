"""The trainer on the CPU: learning, exact resume, torchrun/gloo equivalence, crash-safe checkpoints, bad data."""

import logging
import os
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


@pytest.fixture(autouse=True)
def one_thread():
    # A tiny model's ops are far too small to share between threads: one thread is many times faster.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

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
    code = main(["eval", "--checkpoint", str(tmp_path / "run"), "--data", str(tmp_path / "data"), "--num-tokens", "12",
                 "--align-resolution", "16", "--min-instance-area", "20", "--output", str(tmp_path / "r.json")])
    assert code == 0
    printed = capsys.readouterr().out
    assert "abs_rel_glob" in printed and "mae_normal" in printed
    import json

    report = json.loads((tmp_path / "r.json").read_text())
    assert set(report) == {"a", "b", "mean"} and report["mean"]["abs_rel_glob"] > 0
    assert main(["eval", "--checkpoint", str(tmp_path / "nothing"), "--data", str(tmp_path / "data")]) == 2
