"""The ``surge`` command line: ``surge infer`` (images -> depth, point map, normals, point cloud, mesh)
and ``surge info`` (versions, devices, operator backends).

Subcommands are entries of :data:`COMMANDS`: a :class:`Command` holds the help texts, a function
that adds the subcommand's arguments to its parser, and the function that runs it (returns the exit
code). Errors the user can fix raise :class:`CLIError`: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .inference.checks import FOV_RANGE_DEGREES, MIN_IMAGE_SIDE
from .inference.precision import DECODER_PRECISIONS, DEFAULT_DECODER_PRECISION
from .result_folders import (COMPLETE_MARKER, SOURCE_KEY, CreatedFolders, ResultFolderError, is_complete,
                             plan_result_folders, remove_leftovers_below, source_name, write_atomically)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
# Point maps and normal maps are in OpenCV camera space (RDF); PLY and GLB in the glTF/trimesh
# convention (RUB: +x right, +y up, +z backward), as the released SurGe writes them.
RDF_TO_RUB = np.array([1, -1, -1], dtype=np.float32)


class CLIError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


@dataclass(frozen=True)
class Command:
    help: str
    description: str
    epilog: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {}


def register(name: str, command: Command) -> None:
    COMMANDS[name] = command


# ---------------------------------------------------------------------------------------- infer


def add_infer_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, metavar="IMAGE_OR_DIR",
                        help=f"an image, or a folder searched recursively for {', '.join(IMAGE_SUFFIXES)}")
    parser.add_argument("--checkpoint", type=Path, required=True, metavar="DIR",
                        help="checkpoint folder holding config.json and model.safetensors (SurGe.save_pretrained)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output folder; each image gets its own sub-folder named after it (its file name "
                             "where the stem is taken, e.g. x.jpg beside x.png)")
    parser.add_argument("--tokens", default="max", type=_tokens, metavar="N",
                        help="encoder token budget: an int up to the top of the checkpoint's num_tokens_range "
                             "(the paper's 1024..2802), 'min' or 'max' (that range's ends; default: max). More "
                             "tokens: finer detail, slower. The token grid must hold the decoder's window and fit "
                             "in memory: a wrong budget is refused with the range allowed for the image")
    parser.add_argument("--fov-x", type=_fov_degrees, default=None, metavar="DEG",
                        help="known horizontal field of view in degrees, in (0, 180); default: recovered from the prediction")
    parser.add_argument("--device", default="auto", help="torch device: auto (cuda if present, else cpu), cpu, cuda, cuda:1, ...")
    parser.add_argument("--dtype", default="fp32", choices=("fp32", "bf16", "fp16"),
                        help="encoder precision (autocast; default fp32)")
    parser.add_argument("--decoder-precision", default="auto", choices=("auto", *DECODER_PRECISIONS),
                        help="decoder precision policy (default auto: "
                             + ", ".join(f"{name} on {device}" for device, name in DEFAULT_DECODER_PRECISION.items())
                             + "; docs/cli.md has each policy's measured cost)")
    parser.add_argument("--cuda-graphs", action=argparse.BooleanOptionalAction, default=True,
                        help="on a GPU, replay encoder and decoder as one CUDA graph per token grid (default on; "
                             "the grid snaps to its aspect-ratio bucket; no effect on a CPU)")
    parser.add_argument("--mesh-edge-tolerance", type=_non_negative, default=0.04, metavar="R",
                        help="GLB mesh: drop triangles whose depths differ by more than this ratio (occlusion edges; >= 0)")


def _tokens(value: str) -> int | str:
    if value in ("min", "max"):
        return value
    try:
        tokens = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int, 'min' or 'max', got {value!r}") from None
    if tokens < 1:
        raise argparse.ArgumentTypeError(f"the token budget must be positive, got {tokens}")
    return tokens


def _number(value: str) -> float:
    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {value!r}")
    return number


def _fov_degrees(value: str) -> float:
    degrees, (low, high) = _number(value), FOV_RANGE_DEGREES  # the range infer's fov_x checker enforces
    if not low < degrees < high:
        raise argparse.ArgumentTypeError(f"a field of view must be in ({low:g}, {high:g}) degrees, got {value}")
    return degrees


def _non_negative(value: str) -> float:
    number = _number(value)
    if number < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value}")
    return number


def run_infer(args: argparse.Namespace) -> int:
    images = collect_images(args.input)
    sizes = {path: inspect_image(path) for path in images}
    check_checkpoint_files(args.checkpoint)
    device = resolve_device(args.device)
    base = args.input if args.input.is_dir() else args.input.parent
    created = CreatedFolders()
    ensure_writable(args.out, created)
    # Before planning: a result an interrupted run had set aside comes back first, and staging folders
    # whose writers are gone go whether or not this run gets to its end.
    remove_leftovers_below(args.out)
    try:
        plan = plan_result_folders(images, base, args.out)
        model = load_model(args.checkpoint, device)
        options = infer_options(args)
        check_token_grids(model, sizes, options)
        infer_images(model, plan, base, args, options, created)
    except ResultFolderError as error:
        created.remove_empty()
        raise CLIError(str(error)) from None
    except BaseException:
        created.remove_empty()  # the folders made for results that never came
        raise
    remove_leftovers_below(args.out)  # of earlier runs that were interrupted
    written = sum(is_complete(target) for target in plan.values())
    print(f"wrote {written} result folder(s) to {args.out}")
    return 0


def infer_options(args: argparse.Namespace) -> dict:
    import torch

    return {
        "num_tokens": args.tokens, "fov_x": args.fov_x, "cuda_graphs": args.cuda_graphs,
        "autocast_dtype": {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype],
        "decoder_precision": None if args.decoder_precision == "auto" else args.decoder_precision,
    }


def check_token_grids(model, sizes: dict[Path, tuple[int, int]], options: dict) -> None:
    """Every image's size and token grid, before any work: the first that cannot run is named."""
    for path, (height, width) in sizes.items():
        try:
            model.token_grid_for(height, width, options["num_tokens"], decoder_precision=options["decoder_precision"],
                                 cuda_graphs=options["cuda_graphs"])
        except (ValueError, TypeError) as error:
            raise CLIError(f"{path}: {error}") from None


def infer_images(model, plan: dict[Path, Path], base: Path, args, options: dict, created: CreatedFolders) -> None:
    from tqdm import tqdm

    missing = MissingFiles()  # one per run: each optional file is warned about once
    with tqdm(plan.items(), desc="surge infer", unit="image", disable=len(plan) < 2) as progress:  # closed before any error
        for done, (path, target) in enumerate(progress):
            infer_image(model, path, source_name(path.relative_to(base)), target, done, args, options, created, missing)


def infer_image(model, path: Path, source: str, target: Path, done: int, args, options: dict,
                created: CreatedFolders, missing: MissingFiles) -> None:
    import torch

    colors, pixels = read_image(path)
    not_written: dict[str, NotWritten] = {}
    try:
        result = model.infer(torch.from_numpy(pixels).permute(2, 0, 1), **options)
        if not bool(result["mask"].any()):
            raise ValueError("the prediction has no valid point (every depth is non-finite or <= 0)")

        def write(folder: Path) -> None:
            not_written.update(write_outputs(folder, colors, result, args.mesh_edge_tolerance, source) or {})

        write_atomically(target, write, created)
    except CLIError:
        raise
    except Exception as error:  # noqa: BLE001 -- one line for the user, whatever the cause
        kept = f"; the {done} result(s) before it are in {args.out}" if done else ""
        raise CLIError(f"{path}: {_one_line(error)}{kept}") from None
    missing.report(not_written, source)


def _one_line(error: BaseException) -> str:
    import torch

    if isinstance(error, torch.OutOfMemoryError):
        return "out of memory (try fewer --tokens, --decoder-precision bf16 or --device cpu)"
    text = " ".join(str(error).split())
    if isinstance(error, (ValueError, TypeError, OSError)):
        return text
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def collect_images(path: Path) -> list[Path]:
    if path.is_dir():
        images = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise CLIError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {path}")
        return images
    if not path.is_file():
        raise CLIError(f"input not found: {path}")
    return [path]


def ensure_writable(folder: Path, created: CreatedFolders) -> None:
    """Fails before any work if the output folder cannot be created or written."""
    try:
        created.make(folder)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        created.remove_empty()
        raise CLIError(f"cannot write to the output folder {folder}: {error.strerror or error}") from None


def check_checkpoint_files(checkpoint: Path) -> None:
    from .models.surge import CONFIG_NAME, WEIGHTS_NAME

    if not checkpoint.is_dir():
        raise CLIError(f"checkpoint folder not found: {checkpoint}")
    for name in (CONFIG_NAME, WEIGHTS_NAME):
        if not (checkpoint / name).is_file():
            raise CLIError(f"checkpoint {checkpoint} has no {name} (expected {CONFIG_NAME} and {WEIGHTS_NAME})")


# EXIF orientations 5-8 turn the image by 90 degrees: height and width swap.
_TRANSPOSING_ORIENTATIONS = {5, 6, 7, 8}


def inspect_image(path: Path) -> tuple[int, int]:
    """(height, width) as the image will be read (EXIF orientation applied); CLIError if it is unreadable."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            image.verify()  # must come first: a verified image cannot be read further
        with Image.open(path) as image:
            width, height = image.size
            if image.getexif().get(0x0112) in _TRANSPOSING_ORIENTATIONS:
                width, height = height, width
    except Exception as error:  # PIL raises many types for broken files
        raise CLIError(f"cannot read image {path}: {_one_line(error)}") from None
    if min(height, width) < MIN_IMAGE_SIDE:
        raise CLIError(f"{path}: the image is {height} x {width} pixels; each side must be >= {MIN_IMAGE_SIDE}")
    return height, width


def read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 RGB [H, W, 3] for the outputs' colours, RGB [H, W, 3] for the model: uint8, or float32 in
    [0, 1] for 16-bit and float images), EXIF orientation applied. Grey images become RGB."""
    from PIL import Image, ImageOps

    try:
        with Image.open(path) as image:
            image = ImageOps.exif_transpose(image)
            if image.mode not in _WIDE_MODES:
                rgb = np.asarray(image.convert("RGB")).copy()
                return rgb, rgb
            values = np.asarray(image).astype(np.float32)
    except Exception as error:
        raise CLIError(f"cannot read image {path}: {_one_line(error)}") from None
    scale = 1.0 if image.mode == "F" else 65535.0
    if not (np.isfinite(values).all() and values.min() >= 0 and values.max() <= scale):
        raise CLIError(f"{path}: a {image.mode}-mode image must hold values in [0, {scale:g}], "
                       f"got {np.nanmin(values):g} .. {np.nanmax(values):g}")
    grey = np.repeat(values[..., None] / scale, 3, axis=-1)
    return (grey * 255).round().astype(np.uint8), grey


# Pillow modes that convert("RGB") would clip or zero: 16-bit and 32-bit integer grey (read as 16-bit
# values), and float grey (values in [0, 1]).
_WIDE_MODES = {"I;16", "I;16L", "I;16B", "I;16N", "I", "F"}


def resolve_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise CLIError(f"unknown device {name!r}: {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {name}: torch sees no CUDA device (try --device cpu)")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise CLIError(f"--device {name}: torch sees {torch.cuda.device_count()} CUDA device(s) (cuda:0 ..)")
    if device.type not in ("cpu", "cuda"):
        raise CLIError(f"--device {name}: surge infer runs on cpu or cuda")
    return device


def load_model(checkpoint: Path, device):
    from .models import CheckpointError, SurGe

    try:
        return SurGe.from_pretrained(checkpoint).eval().to(device)
    except CheckpointError as error:
        raise CLIError(str(error)) from None


def write_outputs(folder: Path, image: np.ndarray, result: dict, mesh_edge_tolerance: float,
                  source: str | None = None) -> dict[str, NotWritten]:
    """The result files of one image into ``folder``; returns the optional ones it could not write, by
    name. camera.json (written last) records ``source``, the image's path relative to the input folder,
    so that a later run never replaces it with another image's result, and which files the folder holds."""
    from PIL import Image

    from .geometry import intrinsics_to_fov, normals_to_rgb, point_map_normals

    points, depth, mask = result["points"], result["depth"], result["mask"]
    normals, normal_mask = point_map_normals(points, mask)
    points_np = points.float().cpu().numpy()
    depth_np, mask_np = depth.float().cpu().numpy(), mask.cpu().numpy()
    normals_np, normal_mask_np = normals.float().cpu().numpy(), normal_mask.cpu().numpy()
    if image.shape[:2] != points_np.shape[:2]:
        image = np.asarray(Image.fromarray(image).resize(points_np.shape[1::-1], Image.BILINEAR))

    masked_points = np.where(mask_np[..., None], points_np, np.nan).astype(np.float32)
    keep = mask_np & normal_mask_np
    writes = {
        "point_map.npy": lambda path: np.save(path, masked_points),
        "point_map.exr": lambda path: write_exr(path, masked_points),
        "depth_map_colorized.png": lambda path: Image.fromarray(colorize_depth(depth_np, mask_np)).save(path),
        "point_normals_map.png": lambda path: Image.fromarray(normals_to_rgb(normals, normal_mask).cpu().numpy()).save(path),
        "point_cloud.ply": lambda path: write_ply(path, points_np[keep] * RDF_TO_RUB, normals_np[keep] * RDF_TO_RUB, image[keep]),
        "mesh.glb": lambda path: write_glb(path, points_np, depth_np, keep, image, normals_np, mesh_edge_tolerance),
    }
    written, not_written = [], {}
    for name, write in writes.items():
        try:
            write(folder / name)
        except NotWritten as why:  # only the optional writers raise it: a result never fails for them
            not_written[name] = why
        else:
            written.append(name)

    K = result["intrinsics"].double().cpu()
    fov_x, fov_y = (np.degrees(v.item()) for v in intrinsics_to_fov(K))
    height, width = depth_np.shape
    camera = {
        **({SOURCE_KEY: source} if source is not None else {}),
        "width": width, "height": height, "fov_x_degrees": round(fov_x, 4), "fov_y_degrees": round(fov_y, 4),
        "intrinsics_normalized": K.tolist(),
        "intrinsics_pixels": pixel_intrinsics(K.numpy(), width, height).tolist(),
        "frames": {"point_map": "OpenCV (x right, y down, z forward)", "point_cloud.ply, mesh.glb": "x right, y up, z backward"},
        "files": sorted([*written, COMPLETE_MARKER]),
        "files_not_written": {name: why.describe() for name, why in sorted(not_written.items())},
    }
    (folder / COMPLETE_MARKER).write_text(json.dumps(camera, indent=2) + "\n")
    return not_written


def pixel_intrinsics(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Normalised intrinsics (pixel j's centre at u = (j + 0.5) / W) -> OpenCV pixel intrinsics (centre at j)."""
    scaled = K * np.array([[width], [height], [1.0]])
    scaled[0, 2] -= 0.5
    scaled[1, 2] -= 0.5
    return scaled


def colorize_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """uint8 RGB of inverse depth between its 0.1% and 99% quantiles (turbo); black where invalid."""
    valid = mask & np.isfinite(depth) & (depth > 0)
    out = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if not valid.any():
        return out
    disparity = 1.0 / depth[valid]
    low, high = np.quantile(disparity, 0.001), np.quantile(disparity, 0.99)
    scaled = np.clip((disparity - low) / max(high - low, 1e-12), 0, 1)
    out[valid] = (colormap(scaled) * 255).astype(np.uint8)
    return out


def colormap(values: np.ndarray) -> np.ndarray:
    """[N] in [0, 1] -> [N, 3] RGB in [0, 1]: matplotlib's turbo, or a dark-blue-to-yellow ramp without matplotlib."""
    try:
        import matplotlib

        return matplotlib.colormaps["turbo"](values)[..., :3]
    except ImportError:
        anchors = np.array([[0.05, 0.03, 0.35], [0.1, 0.45, 0.85], [0.2, 0.8, 0.5], [0.95, 0.85, 0.15], [0.85, 0.15, 0.05]])
        positions = np.linspace(0, 1, len(anchors))
        return np.stack([np.interp(values, positions, anchors[:, c]) for c in range(3)], axis=-1)


# ------------------------------------------------------------------------- optional result files


class NotWritten(Exception):
    """An optional result file that is left out of a result: why, and the one command that would let it
    be written (None where no package would: the data gave nothing to write)."""

    def __init__(self, reason: str, install: str | None = None):
        super().__init__(reason)
        self.reason, self.install = reason, install

    def describe(self) -> str:
        return f"{self.reason} ({self.install})" if self.install else self.reason


class MissingFiles:
    """What a run tells about the optional files it leaves out: one warning per file and run, at the
    first image that lacks it (a folder of images would otherwise repeat it for each); a file the data
    left nothing to write for (a mesh without a triangle) is noted for each image."""

    def __init__(self):
        self.warned: set[str] = set()

    def report(self, not_written: dict[str, NotWritten], source: str) -> None:
        for name, why in not_written.items():
            if why.install is None:
                _message(f"surge infer: note: no {name} for {source}: {why.reason}")
            elif name not in self.warned:
                self.warned.add(name)
                _message(f"surge infer: warning: results are written without {name} ({why.reason}); to write it: "
                         f"{why.install}")


def _message(text: str) -> None:
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)  # keeps a running progress bar whole


EXR_INSTALL = "pip install openexr"
GLB_INSTALL = "pip install trimesh"


def write_exr(path: Path, points: np.ndarray) -> str:
    """float32 XYZ as an OpenEXR image (R = x, G = y, B = z; lossless): through the OpenEXR bindings,
    else through OpenCV where its build has a working EXR codec (OpenCV 5's wheels have none); else
    NotWritten, naming what each lacks. Returns which of them wrote it."""
    failures = []
    for writer in (_exr_by_openexr, _exr_by_opencv):
        try:
            return writer(path, points)
        except _Unusable as why:
            path.unlink(missing_ok=True)  # a writer that failed half-way leaves no broken file behind
            failures.append(str(why))
    raise NotWritten("; ".join(failures), EXR_INSTALL)


class _Unusable(Exception):
    """One way of writing a file that does not work here (its reason is the message)."""


def _optional_import(module: str, package: str):
    """The module, or _Unusable saying that it is missing or broken (a broken install must not fail a result)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise _Unusable(f"{package} is not installed") from None
    except Exception as error:  # noqa: BLE001
        raise _Unusable(f"{package} fails to import ({_one_line(error)})") from None


def _exr_by_openexr(path: Path, points: np.ndarray) -> str:
    OpenEXR = _optional_import("OpenEXR", "OpenEXR")
    version = f"OpenEXR {_distribution_version('openexr')}"
    channels = {name: np.ascontiguousarray(points[..., axis]) for axis, name in enumerate("RGB")}
    try:
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, channels) as exr:
            exr.write(str(path))
    except Exception as error:  # noqa: BLE001 -- an API change of a new release skips the file, never the result
        raise _Unusable(f"{version} could not write it ({_one_line(error)})") from None
    return version


def _exr_by_opencv(path: Path, points: np.ndarray) -> str:
    # OpenCV 4 keeps its EXR codec off unless this is set before the codec is first used.
    os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    cv2 = _optional_import("cv2", "OpenCV")
    version = getattr(cv2, "__version__", "of unknown version")
    try:
        # OpenCV stores channels as BGR: reversed, R holds x.
        written = cv2.imwrite(str(path), points[..., ::-1].copy(), [cv2.IMWRITE_EXR_TYPE, cv2.IMWRITE_EXR_TYPE_FLOAT])
    except Exception:  # noqa: BLE001 -- cv2.error "could not find a writer for the specified extension"
        written = False
    if not written:
        raise _Unusable(f"OpenCV {version} has no working EXR codec")
    return f"OpenCV {version}"


def _distribution_version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "of unknown version"


def write_ply(path: Path, points: np.ndarray, normals: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, float nx ny nz, uchar red green blue per vertex."""
    vertex = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    data = np.empty(len(points), dtype=vertex)
    for i, axis in enumerate("xyz"):
        data[axis] = points[:, i]
        data["n" + axis] = normals[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        data[channel] = colors[:, i]
    properties = "".join(
        f"property {'float' if vertex[name].kind == 'f' else 'uchar'} {name}\n" for name in vertex.names
    )
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(data)}\n{properties}end_header\n"
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(data.tobytes())


def grid_triangles(valid: np.ndarray, depth: np.ndarray, tolerance: float) -> np.ndarray:
    """[T, 3] pixel indices: two triangles per 2x2 block of valid pixels without a depth jump."""
    height, width = valid.shape
    index = np.arange(height * width).reshape(height, width)
    corners = [index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]]
    block_valid = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
    safe = np.where(valid, depth, 1.0)
    block = np.stack([safe[:-1, :-1], safe[:-1, 1:], safe[1:, :-1], safe[1:, 1:]])
    block_valid &= block.max(0) <= block.min(0) * (1 + tolerance)
    top_left, top_right, bottom_left, bottom_right = (c[block_valid] for c in corners)
    first = np.stack([top_left, bottom_left, top_right], axis=-1)
    second = np.stack([top_right, bottom_left, bottom_right], axis=-1)
    return np.concatenate([first, second])


def write_glb(path: Path, points, depth, valid, image, normals, tolerance: float) -> None:
    """A vertex-coloured triangle mesh of the point map, where trimesh is installed (else NotWritten)."""
    try:
        trimesh = _optional_import("trimesh", "trimesh")
    except _Unusable as why:
        raise NotWritten(str(why), GLB_INSTALL) from None
    faces = grid_triangles(valid, depth, tolerance)
    if len(faces) == 0:
        raise NotWritten(f"every 2x2 block is invalid or spans a depth jump above --mesh-edge-tolerance {tolerance}")
    used, faces = np.unique(faces, return_inverse=True)
    try:
        mesh = trimesh.Trimesh(
            vertices=points.reshape(-1, 3)[used] * RDF_TO_RUB, faces=faces.reshape(-1, 3),
            vertex_colors=image.reshape(-1, 3)[used], vertex_normals=normals.reshape(-1, 3)[used] * RDF_TO_RUB,
            process=False,
        )
        mesh.export(path)
    except Exception as error:  # noqa: BLE001 -- an API change of a new release skips the file, never the result
        path.unlink(missing_ok=True)
        raise NotWritten(f"trimesh {getattr(trimesh, '__version__', 'of unknown version')} could not write it "
                         f"({_one_line(error)})", "pip install --upgrade trimesh") from None


INFER = Command(
    help="predict depth, a point map, normals, a point cloud and a mesh for images",
    description="Runs a SurGe checkpoint on one image or a folder of images. Per image it writes a folder with "
                "depth_map_colorized.png, point_map.npy (float32 H x W x 3, NaN where invalid), point_map.exr "
                "(with OpenEXR: pip install openexr; or an OpenCV with an EXR codec), point_normals_map.png, "
                "point_cloud.ply (binary, with normals and colours), mesh.glb (with trimesh: pip install trimesh) "
                "and camera.json (intrinsics, field of view, the files written). An optional file that cannot "
                "be written here is left out with one warning per run.",
    epilog=textwrap.dedent("""\
        examples:
          surge infer photo.jpg --checkpoint checkpoints/surge-large --out results
          surge infer photos/ --checkpoint ckpt --out results --tokens 1024 --dtype bf16
          surge infer street.png --checkpoint ckpt --out results --fov-x 60 --device cpu
          surge infer photos/ --checkpoint ckpt --out results --decoder-precision fp32 --no-cuda-graphs

        Depth and points are relative (scale-invariant); camera.json holds normalised intrinsics
        (fx, cx in image widths; fy, cy in image heights). Images: 8-bit, 16-bit or float (0..1)
        grey, RGB or RGBA, each side >= 2 pixels. A result folder appears only once it is complete and
        never replaces another image's result; every image, the token budget and the output folder
        are checked before any work, and a problem is one line on stderr with exit code 2."""),
    add_arguments=add_infer_arguments,
    run=run_infer,
)
register("infer", INFER)


# ----------------------------------------------------------------------------------------- info


def run_info(args: argparse.Namespace) -> int:
    import torch

    import surge_ops

    from . import __version__

    print(f"surge {__version__}  (python {platform.python_version()}, {platform.platform()})")
    for name in ("torch", "triton", "natten", "numpy", "safetensors", "PIL", "OpenEXR", "cv2", "trimesh", "matplotlib"):
        print(f"  {name:12s} {_version(name)}")
    print("optional result files of surge infer:")
    for name, writer in optional_writers().items():
        print(f"  {name:13s} {writer}")
    print("devices:")
    print("  cpu")
    if torch.cuda.is_available():
        for index in range(torch.cuda.device_count()):
            props = torch.cuda.get_device_properties(index)
            print(f"  cuda:{index}  {props.name}, sm_{props.major}{props.minor}, {props.total_memory / 2**30:.0f} GiB")
    else:
        print(f"  cuda: none (torch {torch.__version__}, CUDA build: {torch.version.cuda or 'no'})")
    print(f"surge_ops build: {surge_ops.build_info()}")
    print("surge_ops backends (first available one is picked automatically):")
    for op, backends in surge_ops.backends().items():
        print(f"  {op}:")
        for backend, reason in backends.items():
            print(f"    {backend:8s} {'available' if reason is None else 'unavailable: ' + reason}")
    return 0


def optional_writers() -> dict[str, str]:
    """Each optional result file: what writes it here, or why nothing does and the command that would.
    EXR is probed by writing one, since an installed OpenCV may lack the codec."""
    writers = {}
    with tempfile.TemporaryDirectory() as folder:
        try:
            writers["point_map.exr"] = f"written by {write_exr(Path(folder) / 'probe.exr', np.zeros((2, 2, 3), np.float32))}"
        except NotWritten as why:
            writers["point_map.exr"] = f"not written: {why.describe()}"
    try:
        trimesh = _optional_import("trimesh", "trimesh")
        writers["mesh.glb"] = f"written by trimesh {getattr(trimesh, '__version__', 'of unknown version')}"
    except _Unusable as why:
        writers["mesh.glb"] = f"not written: {why} ({GLB_INSTALL})"
    return writers


def _version(module: str) -> str:
    try:
        imported = __import__(module)
    except ImportError:
        return "not installed"
    except Exception as error:  # a broken install should not break `surge info`
        return f"fails to import ({type(error).__name__}: {error})"
    return str(getattr(imported, "__version__", "installed"))


INFO = Command(
    help="print versions, devices and which operator backends can run here",
    description="Prints the versions of surge and its dependencies, the devices torch sees, and for every "
                "surge_ops operator each backend (cuda, triton, natten, torch) with the reason it cannot run.",
    epilog="example:\n  surge info",
    add_arguments=lambda parser: None,
    run=run_info,
)
register("info", INFO)

from surge.train.commands import register_commands  # noqa: E402  (train, eval)

register_commands(register, Command, CLIError)


# ----------------------------------------------------------------------------------------- main


class OneLineErrorParser(argparse.ArgumentParser):
    """Usage mistakes as one line on stderr (exit code 2), like every other error of the CLI."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="surge",
        description="SurGe: monocular point maps with the Neighborhood Attention Decoder.",
        epilog="run 'surge COMMAND --help' for a command's options and examples",
    )
    subparsers = parser.add_subparsers(dest="command_name", metavar="COMMAND", required=True,
                                       parser_class=OneLineErrorParser)
    for name, command in COMMANDS.items():
        sub = subparsers.add_parser(name, help=command.help, description=command.description, epilog=command.epilog,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        command.add_arguments(sub)
        sub.set_defaults(command=command, command_parser=sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    if unknown:  # reported by the subcommand, whose --help lists what it takes
        args.command_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    try:
        return args.command.run(args) or 0
    except CLIError as error:
        print(f"surge {args.command_name}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"surge {args.command_name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
