"""`surge infer`'s optional result files (point_map.exr, mesh.glb): written where a package can, else
left out with one warning per run naming the file and the command that brings its writer, and listed
in camera.json either way. A valid image never fails because of them.

Environments are simulated through ``sys.modules`` (None: not installed; a stand-in module: an
OpenCV without an EXR codec, a broken OpenEXR), so every case runs whatever is installed; the cases
that need the real packages skip without them (CI installs them at their newest releases)."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
import types

import numpy as np
import pytest
import torch
from PIL import Image

from surge import SurGe, cli
from surge.models.configs import tiny_config
from surge.result_folders import RESULT_FILES

REQUIRED = {"depth_map_colorized.png", "point_map.npy", "point_normals_map.png", "point_cloud.ply", "camera.json"}
OPTIONAL = {"point_map.exr", "mesh.glb"}
NO_CODEC = "OpenCV(5.1.0) /io/opencv/modules/imgcodecs/src/loadsave.cpp:1091: error: (-2:Unspecified error) could " \
           "not find a writer for the specified extension in function 'imwrite_'"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return SurGe.from_config(tiny_config()).save_pretrained(tmp_path_factory.mktemp("ckpt") / "tiny")


@pytest.fixture
def images(tmp_path):
    """Three images of random sizes (one in a sub-folder): a warning must come once, not per image."""
    folder = tmp_path / "images"
    rng = np.random.default_rng(int(torch.randint(0, 2**31, ())))
    for name in ("a.png", "b.jpg", "sub/c.png"):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        height, width = (int(v) for v in rng.integers(28, 41, 2))  # aspect ratios 0.7..1.43: 16 tokens hold the window
        Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(folder / name)
    return folder


def installed(module: str) -> bool:
    return sys.modules.get(module, True) is not None and importlib.util.find_spec(module) is not None


def absent(monkeypatch, *modules: str) -> None:
    for module in modules:
        monkeypatch.setitem(sys.modules, module, None)  # `import module` raises ImportError


def opencv(monkeypatch, codec: bool) -> list[tuple]:
    """A stand-in cv2 of version 5.1.0: without an EXR codec it raises what OpenCV 5.1's wheels raise
    (after leaving a file behind, which the writer must remove); with one it writes the bytes it got.
    Returns the imwrite calls."""
    calls = []
    module = types.ModuleType("cv2")
    module.__version__ = "5.1.0"
    module.error = type("error", (Exception,), {})
    module.IMWRITE_EXR_TYPE, module.IMWRITE_EXR_TYPE_FLOAT = 48, 2

    def imwrite(path, array, params):
        calls.append((path, array.copy(), list(params)))
        with open(path, "wb") as handle:
            handle.write(array.tobytes())
        if not codec:
            raise module.error(NO_CODEC)
        return True

    module.imwrite = imwrite
    monkeypatch.setitem(sys.modules, "cv2", module)
    return calls


def run(capsys, *args, extra=()):
    code = cli.main(["infer", *map(str, args), "--tokens", "16", "--device", "cpu", *extra])
    out, err = capsys.readouterr()
    return code, out, err


def warnings_in(err: str) -> list[str]:
    return [line.strip() for line in err.replace("\r", "\n").splitlines() if "surge infer: warning:" in line]


def result_folders(out):
    return sorted(p.parent for p in out.rglob("camera.json"))


def check_results(out, count: int, missing: dict[str, str]) -> list[dict]:
    """Every result folder holds the required files and exactly the optional ones not in ``missing``
    (name -> the reason its manifest gives); its camera.json lists what it holds. Returns the manifests."""
    folders = result_folders(out)
    assert len(folders) == count
    cameras = []
    for folder in folders:
        names = {p.name for p in folder.iterdir()}
        assert names == REQUIRED | (OPTIONAL - set(missing)) and names <= RESULT_FILES
        camera = json.loads((folder / "camera.json").read_text())
        assert camera["files"] == sorted(names)
        assert camera["files_not_written"] == missing
        cameras.append(camera)
    return cameras


def glb_state(monkeypatch) -> dict[str, str]:
    """What the EXR cases expect of mesh.glb: trimesh as it is here, or absent."""
    if installed("trimesh"):
        return {}
    absent(monkeypatch, "trimesh")
    return {"mesh.glb": "trimesh is not installed (pip install trimesh)"}


def test_opencv_without_an_exr_codec_and_no_openexr_leaves_the_exr_out_with_one_warning(checkpoint, images, tmp_path,
                                                                                         capsys, monkeypatch):
    absent(monkeypatch, "OpenEXR")
    calls = opencv(monkeypatch, codec=False)
    glb = glb_state(monkeypatch)
    out = tmp_path / "out"
    code, stdout, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0 and "wrote 3 result folder(s)" in stdout, err
    reason = "OpenEXR is not installed; OpenCV 5.1.0 has no working EXR codec"
    check_results(out, 3, {"point_map.exr": f"{reason} (pip install openexr)", **glb})
    exr_warnings = [w for w in warnings_in(err) if "point_map.exr" in w]
    assert exr_warnings == [f"surge infer: warning: results are written without point_map.exr ({reason}); to write it: "
                            "pip install openexr"]
    assert len(calls) == 3 and "surge infer: error" not in err  # tried for each image, said once


def test_neither_openexr_nor_opencv(checkpoint, images, tmp_path, capsys, monkeypatch):
    absent(monkeypatch, "OpenEXR", "cv2")
    glb = glb_state(monkeypatch)
    out = tmp_path / "out"
    for _ in range(2):  # a second run into the same folder warns again: once per run, not per process
        code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
        assert code == 0, err
        reason = "OpenEXR is not installed; OpenCV is not installed"
        check_results(out, 3, {"point_map.exr": f"{reason} (pip install openexr)", **glb})
        assert [w for w in warnings_in(err) if "point_map.exr" in w] == [
            f"surge infer: warning: results are written without point_map.exr ({reason}); to write it: pip install openexr"]


def test_trimesh_missing_leaves_the_mesh_out_with_one_warning(checkpoint, images, tmp_path, capsys, monkeypatch):
    absent(monkeypatch, "trimesh", "OpenEXR")
    opencv(monkeypatch, codec=True)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0, err
    check_results(out, 3, {"mesh.glb": "trimesh is not installed (pip install trimesh)"})
    assert warnings_in(err) == ["surge infer: warning: results are written without mesh.glb (trimesh is not installed); "
                                "to write it: pip install trimesh"]


def test_opencv_with_a_working_codec_writes_xyz_as_rgb(checkpoint, images, tmp_path, capsys, monkeypatch):
    absent(monkeypatch, "OpenEXR")
    calls = opencv(monkeypatch, codec=True)
    glb = glb_state(monkeypatch)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0 and not [w for w in warnings_in(err) if "point_map.exr" in w], err
    check_results(out, 3, glb)
    assert len(calls) == 3 and all(params == [48, 2] and array.dtype == np.float32 for _, array, params in calls)
    staged = {path.rsplit("/", 2)[-2]: array for path, array, _ in calls}  # the staging folder's name -> what imwrite got
    for folder in result_folders(out):
        (array,) = [array for name, array in staged.items() if name.startswith(f".{folder.name}.partial-")]
        np.testing.assert_array_equal(array[..., ::-1], np.load(folder / "point_map.npy"))  # OpenCV takes BGR: z, y, x
        assert (folder / "point_map.exr").read_bytes() == array.tobytes()


def test_a_broken_openexr_falls_back_and_says_why(checkpoint, images, tmp_path, capsys, monkeypatch):
    module = types.ModuleType("OpenEXR")
    module.ZIP_COMPRESSION, module.scanlineimage = 3, 0

    def file(*args):
        raise TypeError("File(): incompatible constructor arguments")

    module.File = file
    monkeypatch.setitem(sys.modules, "OpenEXR", module)
    absent(monkeypatch, "cv2")
    glb = glb_state(monkeypatch)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0, err
    reason = json.loads((result_folders(out)[0] / "camera.json").read_text())["files_not_written"].get("point_map.exr", "")
    assert re.fullmatch(r"OpenEXR (\S+|of unknown version) could not write it \(File\(\): incompatible constructor "
                        r"arguments\); OpenCV is not installed \(pip install openexr\)", reason), reason
    check_results(out, 3, {"point_map.exr": reason, **glb})
    assert len([w for w in warnings_in(err) if "point_map.exr" in w]) == 1


def test_a_mesh_without_triangles_is_noted_per_image(checkpoint, images, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "trimesh", types.ModuleType("trimesh"))  # never reached: nothing to mesh
    monkeypatch.setattr(cli, "grid_triangles", lambda valid, depth, tolerance: np.zeros((0, 3), dtype=np.int64))
    absent(monkeypatch, "OpenEXR", "cv2")
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out, extra=["--mesh-edge-tolerance", "0.5"])
    assert code == 0, err
    reason = "every 2x2 block is invalid or spans a depth jump above --mesh-edge-tolerance 0.5"
    check_results(out, 3, {"mesh.glb": reason, "point_map.exr": "OpenEXR is not installed; OpenCV is not installed "
                                                                 "(pip install openexr)"})
    notes = sorted(line.strip() for line in err.replace("\r", "\n").splitlines() if "surge infer: note:" in line)
    assert notes == [f"surge infer: note: no mesh.glb for {name}: {reason}" for name in ("a.png", "b.jpg", "sub/c.png")]


def test_with_openexr_the_exr_reads_back_equal_to_point_map_npy(checkpoint, images, tmp_path, capsys, monkeypatch):
    OpenEXR = pytest.importorskip("OpenEXR")
    absent(monkeypatch, "cv2")  # only OpenEXR can have written it
    glb = glb_state(monkeypatch)
    out = tmp_path / "out"
    code, _, err = run(capsys, images, "--checkpoint", checkpoint, "--out", out)
    assert code == 0 and not [w for w in warnings_in(err) if "point_map.exr" in w], err
    check_results(out, 3, glb)
    for folder in result_folders(out):
        with OpenEXR.File(str(folder / "point_map.exr"), separate_channels=True) as exr:
            channels = exr.channels()
            read = np.stack([channels[name].pixels for name in "RGB"], axis=-1)
        stored = np.load(folder / "point_map.npy")
        assert read.dtype == np.float32 and np.isnan(stored).any() == np.isnan(read).any()
        np.testing.assert_array_equal(read, stored)  # NaN where invalid, at the same pixels


def test_write_exr_with_openexr_keeps_every_float32_value(tmp_path):
    """Random values over float32's whole range, with NaN and infinities: lossless, R G B = x y z."""
    OpenEXR = pytest.importorskip("OpenEXR")
    height, width = (int(v) for v in torch.randint(1, 40, (2,)))
    bits = torch.randint(0, 2**32, (height, width, 3), dtype=torch.int64).numpy().astype(np.uint32)
    points = bits.view(np.float32).copy()
    points.flat[: min(points.size, 3)] = [np.nan, np.inf, -np.inf][: min(points.size, 3)]
    assert cli.write_exr(tmp_path / "p.exr", points).startswith("OpenEXR ")
    with OpenEXR.File(str(tmp_path / "p.exr"), separate_channels=True) as exr:
        read = np.stack([exr.channels()[name].pixels for name in "RGB"], axis=-1)
    np.testing.assert_array_equal(read, points)  # NaN at the same places, every other value exact


def test_the_installed_opencv_either_writes_an_exr_or_says_it_cannot(tmp_path, monkeypatch):
    """The real OpenCV where it is installed (CI: its newest release): whatever its codecs, writing an
    EXR through it ends in a file or in the reason, never in another error."""
    pytest.importorskip("cv2")
    absent(monkeypatch, "OpenEXR")
    points = torch.randn(int(torch.randint(2, 30, ())), int(torch.randint(2, 30, ())), 3).numpy()
    try:
        writer = cli.write_exr(tmp_path / "p.exr", points)
    except cli.NotWritten as why:
        assert re.fullmatch(r"OpenEXR is not installed; OpenCV \S+ has no working EXR codec", why.reason)
        assert why.install == "pip install openexr" and not (tmp_path / "p.exr").exists()
    else:
        assert writer.startswith("OpenCV ") and (tmp_path / "p.exr").stat().st_size > 0


def test_info_says_what_writes_each_optional_file(capsys, monkeypatch):
    absent(monkeypatch, "OpenEXR", "trimesh")
    opencv(monkeypatch, codec=False)
    assert cli.main(["info"]) == 0
    lines = [line.strip() for line in capsys.readouterr().out.splitlines()]
    assert "point_map.exr not written: OpenEXR is not installed; OpenCV 5.1.0 has no working EXR codec " \
           "(pip install openexr)" in lines
    assert "mesh.glb      not written: trimesh is not installed (pip install trimesh)" in lines
    opencv(monkeypatch, codec=True)
    assert cli.main(["info"]) == 0
    assert "point_map.exr written by OpenCV 5.1.0" in [line.strip() for line in capsys.readouterr().out.splitlines()]
