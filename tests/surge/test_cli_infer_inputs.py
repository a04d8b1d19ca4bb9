"""`surge infer` with every kind of bad input and fault: one line on stderr, a non-zero exit, no
traceback, nothing of the user's lost and no empty folder left; and results that never overwrite
each other, counted as they are on disk."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from PIL import Image

from surge import SurGe, cli
from surge.inference import checks
from surge.models.configs import tiny_config
from surge.models.encoder import token_grid


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return SurGe.from_config(tiny_config()).save_pretrained(tmp_path_factory.mktemp("ckpt") / "tiny")


def save(path, height=30, width=40, mode="RGB"):
    path.parent.mkdir(parents=True, exist_ok=True)
    array = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    Image.fromarray(array).convert(mode).save(path)
    return path


def run(capsys, *args, tokens="16"):
    """(exit code, stdout, stderr) of ``surge infer ARGS --device cpu [--tokens N]``."""
    argv = ["infer", "--device", "cpu", *(["--tokens", tokens] if tokens else []), *map(str, args)]  # ARGS come last: they win
    try:
        code = cli.main(argv)
    except SystemExit as exit_:  # argparse's usage errors
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


def messages(err: str) -> list[str]:
    """stderr without the progress bar's lines and the warnings about optional files this environment
    cannot write (tests/surge/test_cli_outputs.py checks those)."""
    bar = re.compile(r"\| *\d+/\d+ \[")  # tqdm's "| 1/2 [00:01<00:01, ...]"
    return [line for line in err.replace("\r", "\n").splitlines()
            if line.strip() and not bar.search(line) and not line.startswith("surge infer: warning: results are written without")]


def one_line_error(err: str, *fragments: str) -> None:
    lines = messages(err)
    assert len(lines) == 1 and "Traceback" not in err, err
    assert re.match(r"surge( infer)?: error: ", lines[0]), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def result_folders(out) -> list[str]:
    return sorted(str(p.parent.relative_to(out)) for p in out.rglob("camera.json"))


def printed_count(out_text: str) -> int:
    return int(re.search(r"wrote (\d+) result folder", out_text).group(1))


def no_leftovers(out) -> bool:
    return not [p for p in out.rglob("*") if ".partial-" in p.name or ".old-" in p.name]


# ----------------------------------------------------------------------------------- result names


def test_every_input_gets_its_own_folder_and_the_count_is_on_disk(checkpoint, tmp_path, capsys):
    images = tmp_path / "images"
    for name, (h, w) in {"x.jpg": (30, 40), "x.png": (32, 40), "a.png": (34, 40), "a/b.png": (36, 40), "c.png": (38, 40)}.items():
        save(images / name, h, w)
    out = tmp_path / "out"
    code, stdout, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0, err
    expected = {"x.jpg": 30, "x.png": 32, "a.png": 34, "a/b": 36, "c": 38}
    assert result_folders(out) == sorted(expected) and printed_count(stdout) == len(expected)
    for folder, height in expected.items():  # each folder holds its own image's result
        assert json.loads((out / folder / "camera.json").read_text())["height"] == height
    # a second run over the same folder, then one over a.png alone: still one result per input
    assert run(capsys, images, "--checkpoint", checkpoint, "--out", out)[0] == 0
    code, stdout, _ = run(capsys, images / "a.png", "--checkpoint", checkpoint, "--out", out)
    assert code == 0 and printed_count(stdout) == 1
    assert result_folders(out) == sorted(expected) and no_leftovers(out)


def test_a_later_run_never_replaces_another_images_result(checkpoint, tmp_path, capsys):
    rng = np.random.default_rng()
    heights = [int(h) for h in rng.choice(np.arange(24, 60), size=3, replace=False)]  # tells the results apart
    first, second, again = save(tmp_path / "one" / "x.png", heights[0]), save(tmp_path / "two" / "x.jpg", heights[1]), \
        save(tmp_path / "three" / "x.png", heights[2])
    out = tmp_path / "out"
    for image in (first, second):
        code, stdout, err = run(capsys, image, "--checkpoint", checkpoint, "--out", out)
        assert code == 0 and printed_count(stdout) == 1, err
    recorded = {folder: json.loads((out / folder / "camera.json").read_text()) for folder in result_folders(out)}
    assert {folder: (camera["image"], camera["height"]) for folder, camera in recorded.items()} == \
        {"x": ("x.png", heights[0]), "x.jpg": ("x.jpg", heights[1])}
    # the same image name again replaces its own result, and only that
    assert run(capsys, again, "--checkpoint", checkpoint, "--out", out)[0] == 0
    assert json.loads((out / "x" / "camera.json").read_text())["height"] == heights[2]
    assert json.loads((out / "x.jpg" / "camera.json").read_text())["height"] == heights[1]
    # a full-name folder holding another image's result is refused, not replaced
    camera = out / "x.jpg" / "camera.json"
    camera.write_text(json.dumps({**json.loads(camera.read_text()), "image": "elsewhere/x.jpg"}))
    code, _, err = run(capsys, second, "--checkpoint", checkpoint, "--out", out)
    assert code == 2
    one_line_error(err, "x.jpg holds the result of another image (elsewhere/x.jpg)")
    assert json.loads(camera.read_text())["height"] == heights[1]


def test_a_users_folder_in_the_way_is_never_replaced(checkpoint, tmp_path, capsys):
    image = save(tmp_path / "photo.png")
    out = tmp_path / "out"
    (out / "photo").mkdir(parents=True)
    (out / "photo" / "notes.txt").write_text("mine")
    code, stdout, _ = run(capsys, image, "--checkpoint", checkpoint, "--out", out)
    assert code == 0 and result_folders(out) == ["photo.png"] and (out / "photo" / "notes.txt").read_text() == "mine"
    (out / "photo.png" / "notes.txt").write_text("mine too")
    code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", out)
    assert code == 2
    one_line_error(err, "photo.png exists and holds files that are not a surge infer result")
    assert (out / "photo.png" / "notes.txt").read_text() == "mine too"


def test_leftovers_of_an_interrupted_run_are_cleaned_by_the_next(checkpoint, tmp_path, capsys):
    image = save(tmp_path / "photo.png")
    out = tmp_path / "out"
    stale = out / f".photo.partial-{2**22 + 12345}-abcd"  # a pid above Linux's limit: no live process
    stale.mkdir(parents=True)
    (stale / "camera.json").write_text("{}")
    (out / "sub" / ".other.partial-q1w2e3").mkdir(parents=True)  # an older run's naming, another image
    assert run(capsys, image, "--checkpoint", checkpoint, "--out", out)[0] == 0
    assert no_leftovers(out) and result_folders(out) == ["photo"]


WRITER = """
import sys, time
from surge import cli

def write_outputs(folder, *args):
    (folder / "point_map.npy").write_bytes(b"half")
    print(folder.name, flush=True)
    time.sleep(120)

cli.write_outputs = write_outputs
cli.main(sys.argv[1:])
"""


def test_a_killed_writers_staging_folder_is_kept_while_it_runs_and_removed_after(checkpoint, tmp_path, capsys, monkeypatch):
    """A real `surge infer` process, killed while it writes: its hidden staging folder stays while the
    process lives, whatever another run does, and the next run removes it even if that run fails."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    import surge

    first, second = save(tmp_path / "in" / "first.png"), save(tmp_path / "in2" / "second.png")
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(surge.__file__).parents[1]), os.environ.get("PYTHONPATH", "")])}
    writer = subprocess.Popen([sys.executable, "-c", WRITER, "infer", str(first), "--checkpoint", str(checkpoint), "--out",
                               str(out), "--tokens", "16", "--device", "cpu"], stdout=subprocess.PIPE, text=True, env=env)
    try:
        staging = out / writer.stdout.readline().strip()
        assert staging.name.startswith(".first.partial-") and (staging / "point_map.npy").is_file()
        assert run(capsys, second, "--checkpoint", checkpoint, "--out", out)[0] == 0
        assert staging.is_dir() and result_folders(out) == ["second"]  # its writer lives
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait(timeout=60)
        writer.stdout.close()
    assert staging.is_dir()  # nothing of a killed process cleans up after it

    def failing_infer(self, image, **options):
        raise RuntimeError("a fault after the start")

    monkeypatch.setattr(SurGe, "infer", failing_infer)
    code, _, err = run(capsys, first, "--checkpoint", checkpoint, "--out", out)
    assert code == 2 and "a fault after the start" in err
    assert no_leftovers(out) and result_folders(out) == ["second"]


@pytest.mark.parametrize("fault", [KeyboardInterrupt, MemoryError])
def test_a_fault_while_writing_leaves_no_partial_folder(checkpoint, tmp_path, capsys, monkeypatch, fault):
    images = tmp_path / "images"
    save(images / "a.png"), save(images / "sub" / "b.png")
    written = []

    def write_outputs(folder, *args):
        if written:
            raise fault()
        written.append(folder)
        (folder / "camera.json").write_text("{}")

    monkeypatch.setattr(cli, "write_outputs", write_outputs)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == (130 if fault is KeyboardInterrupt else 2)
    assert len(messages(err)) == 1 and "Traceback" not in err
    assert result_folders(out) == ["a"] and no_leftovers(out)
    assert not (out / "sub").exists()  # made for b's result, left empty: removed
    if fault is MemoryError:
        one_line_error(err, "b.png: MemoryError; the 1 result(s) before it are in")


def test_an_error_in_the_middle_names_the_image_and_keeps_earlier_results(checkpoint, tmp_path, capsys, monkeypatch):
    images = tmp_path / "images"
    save(images / "a.png"), save(images / "b.png"), save(images / "c.png")
    real_infer, calls = SurGe.infer, []

    def infer(self, image, **options):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("CUDA error: an illegal memory access\nwas encountered")
        return real_infer(self, image, **options)

    monkeypatch.setattr(SurGe, "infer", infer)
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", tmp_path / "out")
    assert code == 2
    one_line_error(err, "b.png: RuntimeError: CUDA error: an illegal memory access was encountered",
                   "the 1 result(s) before it are in")
    assert result_folders(tmp_path / "out") == ["a"]


# ---------------------------------------------------------------------------------- image files


@pytest.mark.parametrize("height, width, fragment", [
    (1, 1, "the image is 1 x 1 pixels; each side must be >= 2"),
    (1, 400, "the image is 1 x 400 pixels"),
    (2, 400, "num_tokens=16 gives a 0 x 56 token grid"),
])
def test_images_too_small_or_elongated_are_refused_before_any_work(checkpoint, tmp_path, capsys, height, width, fragment):
    images = tmp_path / "images"
    save(images / "fine.png"), save(images / "odd.png", height, width)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 2
    one_line_error(err, "odd.png", fragment)
    assert not out.exists()


@pytest.mark.parametrize("content, fragment", [(b"", "cannot read image"), (b"\x89PNG\r\n\x1a\n broken", "cannot read image"),
                                               (b"GIF89a" + bytes(40), "cannot read image")])
def test_unreadable_files_are_refused(checkpoint, tmp_path, capsys, content, fragment):
    (tmp_path / "bad.png").write_bytes(content)
    code, _, err = run(capsys, tmp_path / "bad.png", "--checkpoint", checkpoint, "--out", tmp_path / "out")
    assert code == 2
    one_line_error(err, fragment, "bad.png")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("setup, fragment", [
    (lambda root: root.mkdir(), "no images"),
    (lambda root: (root.mkdir(), (root / "notes.txt").write_text("x")), "no images"),
    (lambda root: None, "input not found"),
])
def test_inputs_without_images(checkpoint, tmp_path, capsys, setup, fragment):
    setup(tmp_path / "input")
    code, _, err = run(capsys, tmp_path / "input", "--checkpoint", checkpoint, "--out", tmp_path / "out")
    assert code == 2
    one_line_error(err, fragment)


def captured_inputs(monkeypatch) -> list[torch.Tensor]:
    seen, real_infer = [], SurGe.infer

    def infer(self, image, **options):
        seen.append(image)
        return real_infer(self, image, **options)

    monkeypatch.setattr(SurGe, "infer", infer)
    return seen


def test_16_bit_and_float_images_keep_their_range(checkpoint, tmp_path, capsys, monkeypatch):
    rng = np.random.default_rng(3)
    grey16 = rng.integers(0, 65536, (30, 40)).astype(np.uint16)
    Image.fromarray(grey16).save(tmp_path / "deep.png")
    grey_float = rng.random((30, 40)).astype(np.float32)
    Image.fromarray(grey_float).save(tmp_path / "float.tif")
    seen = captured_inputs(monkeypatch)
    for name, expected in (("deep.png", grey16 / 65535), ("float.tif", grey_float)):
        code, _, err = run(capsys, tmp_path / name, "--checkpoint", checkpoint, "--out", tmp_path / "out")
        assert code == 0, err
        np.testing.assert_allclose(seen[-1].numpy(), np.broadcast_to(expected, (3, 30, 40)), rtol=0, atol=1e-7)
    Image.fromarray(grey_float * 3).save(tmp_path / "hot.tif")
    code, _, err = run(capsys, tmp_path / "hot.tif", "--checkpoint", checkpoint, "--out", tmp_path / "out")
    assert code == 2
    one_line_error(err, "hot.tif: a F-mode image must hold values in [0, 1]")


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "CMYK", "1"])
def test_other_8_bit_modes_run_as_rgb(checkpoint, tmp_path, capsys, monkeypatch, mode):
    path = save(tmp_path / ("image.jpg" if mode == "CMYK" else "image.png"), mode=mode)
    seen = captured_inputs(monkeypatch)
    code, _, err = run(capsys, path, "--checkpoint", checkpoint, "--out", tmp_path / "out")
    assert code == 0, err
    with Image.open(path) as image:
        expected = np.asarray(image.convert("RGB")).transpose(2, 0, 1)
    assert seen[-1].dtype == torch.uint8 and np.array_equal(seen[-1].numpy(), expected)


def test_exif_rotation_is_applied_before_the_size_checks(checkpoint, tmp_path, capsys):
    path = tmp_path / "turned.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees on display
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(path, exif=exif)
    assert cli.inspect_image(path) == (40, 30)
    assert run(capsys, path, "--checkpoint", checkpoint, "--out", tmp_path / "out")[0] == 0
    assert json.loads((tmp_path / "out" / "turned" / "camera.json").read_text())["height"] == 40


# ---------------------------------------------------------------------------------------- flags


@pytest.mark.parametrize("flags, fragment", [
    (["--fov-x", "-30"], "argument --fov-x: a field of view must be in (0, 180) degrees, got -30"),
    (["--fov-x", "0"], "(0, 180)"), (["--fov-x", "180"], "(0, 180)"), (["--fov-x", "400"], "(0, 180)"),
    (["--fov-x", "nan"], "expected a finite number"), (["--fov-x", "abc"], "expected a number, got 'abc'"),
    (["--tokens", "0"], "the token budget must be positive"), (["--tokens", "1.5"], "expected an int, 'min' or 'max'"),
    (["--tokens", "many"], "expected an int, 'min' or 'max'"),
    (["--mesh-edge-tolerance", "-1"], "expected a number >= 0"), (["--mesh-edge-tolerance", "inf"], "finite"),
    (["--dtype", "fp64"], "invalid choice: 'fp64'"), (["--decoder-precision", "fp16"], "invalid choice: 'fp16'"),
    (["--cuda-graphs", "no"], "unrecognized arguments: no"),
])
def test_bad_flag_values_are_one_line_usage_errors(checkpoint, tmp_path, capsys, flags, fragment):
    image = save(tmp_path / "photo.png")
    code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", tmp_path / "out", *flags, tokens=None)
    assert code == 2
    one_line_error(err, fragment, "(see 'surge infer --help')")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("tokens, memory, fragment", [
    ("1", 2**30, "num_tokens=1 gives a 0 x 1 token grid"),
    ("36", 400_000, "num_tokens=36 needs more memory than this device has"),  # 20 tokens fit, 36 do not
])
def test_token_budgets_the_model_cannot_run_name_the_allowed_range(checkpoint, tmp_path, capsys, monkeypatch, tokens,
                                                                  memory, fragment):
    monkeypatch.setattr(checks, "memory_bytes", lambda device: memory)
    image = save(tmp_path / "photo.png")
    code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", tmp_path / "out", tokens=tokens)
    assert code == 2
    smallest = next(n for n in range(1, 100) if min(token_grid(n, 40 / 30)) >= 3)
    one_line_error(err, "photo.png", fragment, f"num_tokens must be in {smallest}..")
    assert not (tmp_path / "out").exists()


def test_a_token_budget_above_the_checkpoints_range_is_refused_before_any_work(checkpoint, tmp_path, capsys):
    tokens = int(torch.randint(37, 10**7, ()))  # the tiny checkpoint's num_tokens_range is 16..36
    image = save(tmp_path / "photo.png")
    code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", tmp_path / "out", tokens=str(tokens))
    assert code == 2
    one_line_error(err, "photo.png", f"num_tokens={tokens} is above the model's num_tokens_range 16..36",
                   "num_tokens must be <= 36 ('max')", "For a 30 x 40 image it would take at least")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("device, fragment", [("gpu0", "unknown device 'gpu0'"), ("meta", "runs on cpu or cuda"),
                                              ("cuda:7", "CUDA")])
def test_devices_that_cannot_run_are_refused(checkpoint, tmp_path, capsys, device, fragment):
    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    image = save(tmp_path / "photo.png")
    code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", tmp_path / "out", "--device", device)
    assert code == 2
    one_line_error(err, fragment)


@pytest.mark.parametrize("make, fragment", [
    (lambda ckpt, tmp: tmp / "missing", "checkpoint folder not found"),
    (lambda ckpt, tmp: (tmp / "file").write_text("x") and tmp / "file", "checkpoint folder not found"),
    (lambda ckpt, tmp: ((tmp / "half").mkdir(), (tmp / "half" / "config.json").write_text((ckpt / "config.json").read_text()))
     and tmp / "half", "has no model.safetensors"),
])
def test_checkpoint_folders_that_cannot_load(checkpoint, tmp_path, capsys, make, fragment):
    image = save(tmp_path / "photo.png")
    code, _, err = run(capsys, image, "--checkpoint", make(checkpoint, tmp_path), "--out", tmp_path / "out")
    assert code == 2
    one_line_error(err, fragment)
    assert not (tmp_path / "out").exists()


def test_cuda_graphs_and_decoder_precision_flags_on_the_cpu(checkpoint, tmp_path, capsys):
    image = save(tmp_path / "photo.png")
    maps = {}
    for flags in (["--cuda-graphs"], ["--no-cuda-graphs"], ["--decoder-precision", "fp32-strict"],
                  ["--decoder-precision", "bf16"]):
        out = tmp_path / "_".join(flags).strip("-")
        code, _, err = run(capsys, image, "--checkpoint", checkpoint, "--out", out, *flags)
        assert code == 0, err
        maps[flags[-1]] = np.load(out / "photo" / "point_map.npy")
    assert np.array_equal(maps["--cuda-graphs"], maps["--no-cuda-graphs"], equal_nan=True)  # no-op on a CPU
    assert np.array_equal(maps["--cuda-graphs"], maps["fp32-strict"], equal_nan=True)  # the CPU default: fp32
    assert not np.array_equal(maps["bf16"], maps["fp32-strict"], equal_nan=True)


def test_help_documents_every_infer_flag(capsys):
    with pytest.raises(SystemExit):
        cli.main(["infer", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--tokens", "--fov-x", "--device", "--dtype", "--decoder-precision", "--cuda-graphs", "--no-cuda-graphs",
                 "--mesh-edge-tolerance", "(0, 180)", "fp32-strict", "examples:"):
        assert flag in text


def test_usage_error_of_the_root_command_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["nonsense"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("surge: error:") and "(see 'surge --help')" in err
