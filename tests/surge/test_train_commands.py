"""`surge train` and `surge eval` (and `python -m surge.train`): every bad flag, config or checkpoint
gives one line on stderr naming what to fix and exit code 2, never a traceback; overrides are honoured."""

from __future__ import annotations

import pytest
import torch
import yaml

from surge.cli import main as surge_main
from surge.data.moge_format import write_benchmark
from surge.data.synthetic import render_scene
from surge.train.commands import main as train_main

from .test_trainer import one_thread, run, single_thread, tiny_config  # noqa: F401  (one_thread: autouse)


def write_config(tmp_path, **overrides):
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(tiny_config(tmp_path / "run", **overrides)))
    return path


def failure(capsys, main, argv) -> str:
    """Runs a command that must fail: exit code 2, no traceback; returns stderr."""
    try:
        code = main(argv)
    except SystemExit as exit_info:  # argparse's own usage errors
        code = exit_info.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("main", [surge_main, train_main], ids=["surge", "python -m surge.train"])
@pytest.mark.parametrize("flags, message", [
    (["--steps", "0"], "argument --steps: must be an int >= 1, got 0"),
    (["--steps", "-5"], "argument --steps: must be an int >= 1, got -5"),
    (["--steps", "ten"], "argument --steps: must be an int, got 'ten'"),
    (["--batch-size", "0"], "argument --batch-size: must be an int >= 1, got 0"),
    (["--batch-size", "-2"], "argument --batch-size: must be an int >= 1, got -2"),
    (["--output-dir", ""], "argument --output-dir: must be a non-empty string, got ''"),
])
def test_bad_train_flags_are_refused(tmp_path, capsys, main, flags, message):
    err = failure(capsys, main, ["train", "--config", str(write_config(tmp_path)), *flags])
    assert message in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("overrides, message", [
    ({"optim.decoder_lr": -3e-4}, "optim.decoder_lr must be a finite number > 0, got -0.0003"),
    ({"data.image_area": 0}, "data.image_area must be an int >= 1, got 0"),
    ({"data.aspect_ratio_range": [0, 2]}, r"data.aspect_ratio_range[0] must be a finite number > 0, got 0"),
    ({"model.points_head.depth": "three"}, "model.points_head.depth must be an int, got 'three'"),
])
def test_bad_configs_are_one_line_errors(tmp_path, capsys, overrides, message):
    err = failure(capsys, surge_main, ["train", "--config", str(write_config(tmp_path, **overrides))])
    assert err.startswith("surge train: error: ") and err.count("\n") == 1 and message in err and "config.yaml" in err


def test_a_missing_config_file_is_a_one_line_error(tmp_path, capsys):
    err = failure(capsys, surge_main, ["train", "--config", str(tmp_path / "none.yaml")])
    assert "none.yaml does not exist" in err and err.count("\n") == 1


def test_overrides_are_honoured_and_checked_with_the_config(tmp_path, capsys):
    config = write_config(tmp_path, steps=5, batch_size=2, micro_batch_size=2)
    assert surge_main(["train", "--config", str(config), "--steps", "1", "--output-dir", str(tmp_path / "short")]) == 0
    assert "finished at step 1" in capsys.readouterr().out
    assert (tmp_path / "short" / "checkpoints" / "step_0000001").is_dir() and not (tmp_path / "run").exists()
    err = failure(capsys, surge_main, ["train", "--config", str(config), "--batch-size", "3"])
    assert "with batch_size=3: micro_batch_size must divide batch_size = 3" in err


def test_resuming_another_run_is_a_one_line_error(tmp_path, capsys):
    run(tiny_config(tmp_path / "run", steps=2))
    capsys.readouterr()  # the first run's progress bar
    config = write_config(tmp_path, steps=4, batch_size=4)
    err = failure(capsys, surge_main, ["train", "--config", str(config)])
    assert "saved with batch_size 2, this config has 4" in err and err.count("\n") == 1


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("trained")
    with single_thread():
        run(tiny_config(root / "run", steps=1))
    write_benchmark(root / "data" / "a", [render_scene(0, 30, 40)])
    return root


@pytest.mark.parametrize("flags, message", [
    (["--num-tokens", "0"], "argument --num-tokens: must be an int >= 1, got 0"),
    (["--max-samples", "0"], "argument --max-samples: must be an int >= 1, got 0"),
    (["--align-resolution", "-1"], "argument --align-resolution: must be an int >= 1, got -1"),
    (["--min-instance-area", "-1"], "argument --min-instance-area: must be an int >= 0, got -1"),
    (["--size", "0", "40"], "argument --size: must be an int >= 1, got 0"),
    (["--size", "30", "x"], "argument --size: must be an int, got 'x'"),
    (["--device", "tpu:0"], "--device 'tpu:0' is not a torch device"),
    pytest.param(["--device", "cuda"], "--device cuda: torch sees no CUDA device",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present")),
    (["--output", "missing/report.json"], "its folder missing does not exist"),
    (["--output", "."], "is a folder; give a file name"),
])
def test_bad_eval_flags_are_refused_before_any_work(trained, capsys, monkeypatch, flags, message):
    monkeypatch.chdir(trained)
    err = failure(capsys, surge_main, ["eval", "--checkpoint", "run", "--data", "data", *flags])
    assert message in err


def test_eval_with_a_missing_checkpoint_or_data_is_a_one_line_error(trained, capsys):
    err = failure(capsys, surge_main, ["eval", "--checkpoint", str(trained / "nothing"), "--data", str(trained / "data")])
    assert err.startswith("surge eval: error: ") and err.count("\n") == 1
    err = failure(capsys, surge_main, ["eval", "--checkpoint", str(trained / "run"), "--data", str(trained / "none")])
    assert "data folder" in err and "does not exist" in err and err.count("\n") == 1
