"""`surge` CLI end to end on the CPU with a tiny random checkpoint and real PNG/JPEG files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from PIL import Image

from surge import SurGe
from surge.cli import build_parser, grid_triangles, main
from surge.models.configs import tiny_config

EXPECTED_FILES = {"depth_map_colorized.png", "point_map.npy", "point_normals_map.png", "point_cloud.ply", "camera.json"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)  # module-scoped: runs before the per-test seeding, so fix it here
    return SurGe.from_config(tiny_config()).save_pretrained(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture
def images(tmp_path):
    folder = tmp_path / "images"
    (folder / "sub").mkdir(parents=True)
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (36, 50, 3), dtype=np.uint8)).save(folder / "wide.png")
    Image.fromarray(rng.integers(0, 255, (44, 30, 3), dtype=np.uint8)).save(folder / "sub" / "tall.jpg", quality=90)
    return folder


def infer(*args) -> int:
    return main(["infer", *map(str, args), "--tokens", "16", "--device", "cpu"])


def read_ply(path):
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    count = int(lines[2].split()[-1])
    names = [line.split()[-1] for line in lines[3:]]
    types = [line.split()[1] for line in lines[3:]]
    dtype = np.dtype([(n, "<f4" if t == "float" else "u1") for n, t in zip(names, types)])
    assert names == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert len(body) == count * dtype.itemsize
    return np.frombuffer(body, dtype=dtype)


def check_result(folder, height, width):
    names = {p.name for p in folder.iterdir()}
    assert EXPECTED_FILES <= names
    with Image.open(folder / "depth_map_colorized.png") as depth:
        assert depth.size == (width, height) and depth.mode == "RGB"
    with Image.open(folder / "point_normals_map.png") as normals:
        assert normals.size == (width, height)
        normal_rgb = np.asarray(normals)
    points = np.load(folder / "point_map.npy")
    assert points.shape == (height, width, 3) and points.dtype == np.float32
    valid = np.isfinite(points).all(-1)
    assert valid.any()
    assert (points[valid][:, 2] > 0).all()
    cloud = read_ply(folder / "point_cloud.ply")
    assert 0 < len(cloud) <= valid.sum()
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], -1)
    assert np.isfinite(xyz).all() and (cloud["z"] < 0).all()  # RUB frame: in front of the camera is -z
    normal_length = np.linalg.norm(np.stack([cloud["nx"], cloud["ny"], cloud["nz"]], -1), axis=-1)
    np.testing.assert_allclose(normal_length, 1, atol=1e-4)
    assert normal_rgb.shape == (height, width, 3)
    camera = json.loads((folder / "camera.json").read_text())
    assert (camera["width"], camera["height"]) == (width, height)
    assert np.array(camera["intrinsics_normalized"]).shape == (3, 3)
    if "mesh.glb" in names:
        trimesh = pytest.importorskip("trimesh")
        assert len(trimesh.load(folder / "mesh.glb").geometry) == 1
    # The manifest lists what the folder holds; each optional file is either there or said to be missing.
    assert set(camera["files"]) == names
    assert set(camera["files_not_written"]) == {"point_map.exr", "mesh.glb"} - names
    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        pass
    else:
        assert "point_map.exr" in names


def no_partial_leftovers(folder):
    return not [p for p in folder.rglob("*") if ".partial-" in p.name or ".old-" in p.name]


def test_folder_of_images_end_to_end(checkpoint, images, tmp_path, capsys):
    out = tmp_path / "out"
    assert infer(images, "--checkpoint", checkpoint, "--out", out) == 0
    check_result(out / "wide", 36, 50)
    check_result(out / "sub" / "tall", 44, 30)
    assert no_partial_leftovers(out)
    # A second run replaces the results whole.
    before = (out / "wide" / "point_map.npy").stat().st_mtime_ns
    assert infer(images / "wide.png", "--checkpoint", checkpoint, "--out", out, "--fov-x", "55") == 0
    assert (out / "wide" / "point_map.npy").stat().st_mtime_ns != before
    camera = json.loads((out / "wide" / "camera.json").read_text())
    assert camera["fov_x_degrees"] == pytest.approx(55.0, rel=1e-4)
    assert no_partial_leftovers(out)


def assert_one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("surge infer: error:")
    for fragment in fragments:
        assert fragment in err, err


def test_missing_checkpoint(images, tmp_path, capsys):
    out = tmp_path / "out"
    assert infer(images, "--checkpoint", tmp_path / "no_such_ckpt", "--out", out) == 2
    assert_one_line_error(capsys, "checkpoint folder not found", "no_such_ckpt")
    assert not out.exists()


def test_broken_checkpoint_leaves_nothing(checkpoint, images, tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((checkpoint / "config.json").read_text())
    (broken / "model.safetensors").write_bytes((checkpoint / "model.safetensors").read_bytes()[:1000])
    out = tmp_path / "out"
    assert infer(images, "--checkpoint", broken, "--out", out) == 2
    assert_one_line_error(capsys, "model.safetensors", "not a readable safetensors file")
    assert not out.exists()


def test_unreadable_image(checkpoint, images, tmp_path, capsys):
    (images / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    out = tmp_path / "out"
    out.mkdir()
    assert infer(images, "--checkpoint", checkpoint, "--out", out) == 2
    assert_one_line_error(capsys, "cannot read image", "broken.png")
    assert list(out.iterdir()) == []


def test_output_folder_that_cannot_be_created(checkpoint, images, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert infer(images, "--checkpoint", checkpoint, "--out", blocker / "out") == 2
    assert_one_line_error(capsys, "cannot write to the output folder")
    assert blocker.read_text() == "not a folder"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permission bits")
def test_output_folder_without_write_permission(checkpoint, images, tmp_path, capsys):
    out = tmp_path / "readonly"
    out.mkdir()
    out.chmod(0o555)
    try:
        assert infer(images, "--checkpoint", checkpoint, "--out", out) == 2
        assert_one_line_error(capsys, "cannot write to the output folder")
        assert list(out.iterdir()) == []
    finally:
        out.chmod(0o755)


def test_missing_input(checkpoint, tmp_path, capsys):
    assert infer(tmp_path / "nothing.png", "--checkpoint", checkpoint, "--out", tmp_path / "out") == 2
    assert_one_line_error(capsys, "input not found")


def test_info_lists_backends_with_reasons(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "surge_ops backends" in out and "na2d" in out
    assert "available" in out


def test_help_teaches(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["infer", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "--checkpoint" in out and "--tokens" in out
    with pytest.raises(SystemExit) as exit_info:
        main(["infer", "x.png", "--checkpoint", "c", "--out", "o", "--tokens", "many"])
    assert exit_info.value.code == 2
    assert set(build_parser()._subparsers._group_actions[0].choices) >= {"infer", "info"}


def test_mesh_triangles_skip_invalid_pixels_and_depth_jumps():
    valid = np.ones((3, 4), dtype=bool)
    valid[0, 0] = False
    depth = np.ones((3, 4))
    depth[:, 3] = 5.0  # a jump between columns 2 and 3
    faces = grid_triangles(valid, depth, tolerance=0.1)
    # 2x3 blocks: the top-left touches the invalid pixel, the right column spans the jump
    assert len(faces) == 2 * 3
    assert 0 not in faces and not np.isin(faces, [3, 7, 11]).any()
