"""MoGe's evaluation benchmark folder format: how NYUv2, KITTI, ETH3D, iBims-1, GSO, Sintel, DDAD and
DIODE are distributed for zero-shot evaluation, and how the synthetic benchmark is written.

Layout of a benchmark folder::

    ROOT/
      .index.txt            one sample folder per line, relative to ROOT
      <sample>/image.jpg    RGB image
      <sample>/depth.png    16-bit depth: 0 unknown, 65535 infinite, 1..65534 log-spaced between the
                            PNG text fields ``near`` and ``far`` (optional legacy field ``unit`` scales)
      <sample>/meta.json    {"intrinsics": 3x3 normalised (fx, cx in image widths; fy, cy in heights)}
      <sample>/segmentation.png   optional: uint8/uint16 instance ids, PNG text field ``labels`` =
                            JSON {name: id}

Points are the depth unprojected with the intrinsics; valid pixels are those with finite depth (and,
as MoGe's loader, depth at most ``drop_max_depth`` times the 1% depth quantile). Instance regions named
undefined, unannotated, background or sky are dropped, as are those smaller than ``min_instance_area``
pixels; at most ``max_instances`` of the largest are kept. Samples are read at their stored resolution
(MoGe's loader additionally re-renders each view to a fixed size with a centred principal point;
our model takes any size, and the metrics need no centred principal point).

Bad data never crashes deep inside: a missing or unreadable file raises ``SampleError`` naming the
file, and ``MoGeBenchmark`` either raises it or logs and skips the sample (``on_error``).
"""

from __future__ import annotations

import io
import json
import logging
import math
from pathlib import Path

import numpy as np
from PIL import Image, PngImagePlugin

__all__ = [
    "SampleError",
    "write_depth",
    "read_depth",
    "write_sample",
    "read_sample",
    "write_benchmark",
    "MoGeBenchmark",
]

log = logging.getLogger(__name__)

INDEX_FILE = ".index.txt"
IGNORED_LABELS = ("undefined", "unannotated", "background", "sky")


class SampleError(ValueError):
    """A benchmark sample that cannot be read; the message names the file and what is wrong."""


def write_depth(path: Path, depth: np.ndarray, max_range: float = 1e5) -> None:
    """Writes a float depth map (NaN unknown, inf infinite) as MoGe's log-encoded 16-bit PNG."""
    depth = np.asarray(depth, dtype=np.float32)
    finite = np.isfinite(depth) & (depth > 0)
    if not finite.any():
        raise ValueError(f"depth for {path} has no finite positive value")
    near = max(float(depth[finite].min()), 1e-5)
    far = max(near * 1.1, min(float(depth[finite].max()), near * max_range))
    clipped = np.clip(np.where(finite, depth, near), near, far)
    code = 1 + np.round(np.log(clipped / near) / math.log(far / near) * 65533).astype(np.uint16)
    code[~finite] = 0
    code[np.isinf(depth) & (depth > 0)] = 65535
    info = PngImagePlugin.PngInfo()
    info.add_text("near", repr(near))
    info.add_text("far", repr(far))
    Image.fromarray(code).save(path, pnginfo=info, compress_level=7)


def read_depth(path: Path) -> np.ndarray:
    """Reads a MoGe depth PNG to float32 (NaN unknown, inf infinite)."""
    image = _open_image(path)
    if "near" not in image.info or "far" not in image.info:
        raise SampleError(f"{path}: depth PNG lacks its 'near'/'far' text fields")
    try:
        near, far = float(image.info["near"]), float(image.info["far"])
        unit = float(image.info.get("unit", 1.0))
    except ValueError as error:
        raise SampleError(f"{path}: 'near'/'far'/'unit' must be numbers ({error})") from error
    code = np.array(image)
    if code.dtype != np.uint16 or code.ndim != 2:
        raise SampleError(f"{path}: expected a 16-bit single-channel PNG, got {code.dtype} {code.shape}")
    depth = near ** (1 - (code.astype(np.float32) - 1) / 65533) * far ** ((code.astype(np.float32) - 1) / 65533)
    depth = (depth * unit).astype(np.float32)
    depth[code == 0] = np.nan
    depth[code == 65535] = np.inf
    return depth


def _open_image(path: Path) -> Image.Image:
    """Opens and decodes an image file; a missing or corrupt file is a ``SampleError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise SampleError(f"{path}: file is missing")
    try:
        image = Image.open(io.BytesIO(path.read_bytes()))
        image.load()
    except Exception as error:  # PIL raises several types for truncated or foreign data
        raise SampleError(f"{path}: cannot decode image ({error})") from error
    return image


def _read_meta(path: Path) -> np.ndarray:
    if not path.is_file():
        raise SampleError(f"{path}: file is missing")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
        intrinsics = np.array(meta["intrinsics"], dtype=np.float32)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SampleError(f"{path}: not valid JSON ({error})") from error
    except (KeyError, TypeError, ValueError) as error:
        raise SampleError(f"{path}: needs 'intrinsics', a 3x3 list of numbers ({error!r})") from error
    if intrinsics.shape != (3, 3) or not np.isfinite(intrinsics).all() or intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
        raise SampleError(f"{path}: 'intrinsics' must be a finite 3x3 matrix with positive focal lengths")
    return intrinsics


def _unproject(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    height, width = depth.shape
    u = (np.arange(width, dtype=np.float32) + 0.5) / width
    v = (np.arange(height, dtype=np.float32) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    x = (uu - intrinsics[0, 2]) / intrinsics[0, 0]
    y = (vv - intrinsics[1, 2]) / intrinsics[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1).astype(np.float32)


def write_sample(
    folder: Path,
    image: np.ndarray,
    depth: np.ndarray,
    intrinsics: np.ndarray,
    instances: np.ndarray | None = None,
    labels: dict[str, int] | None = None,
) -> None:
    """Writes one sample folder. ``instances``: int ids (0 = none); ``labels`` defaults to instance_<id>."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(folder / "image.jpg", quality=95)
    write_depth(folder / "depth.png", depth)
    (folder / "meta.json").write_text(json.dumps({"intrinsics": np.asarray(intrinsics, float).tolist()}))
    if instances is not None:
        ids = np.asarray(instances)
        dtype = np.uint8 if ids.max() < 256 else np.uint16
        if labels is None:
            labels = {f"instance_{i}": int(i) for i in np.unique(ids) if i != 0}
        info = PngImagePlugin.PngInfo()
        info.add_text("labels", json.dumps(labels, separators=(",", ":")))
        Image.fromarray(ids.astype(dtype)).save(folder / "segmentation.png", pnginfo=info, compress_level=7)


def read_sample(
    folder: Path,
    *,
    drop_max_depth: float = 1000.0,
    min_instance_area: int = 1000,
    max_instances: int = 100,
    include_instances: bool = True,
) -> dict[str, np.ndarray]:
    """Reads one sample folder: ``image`` uint8 [H, W, 3], ``depth``, ``mask``, ``points``,
    ``intrinsics`` and (when ``segmentation.png`` exists) ``instances`` int32 [H, W] (0 = none)."""
    folder = Path(folder)
    rgb = np.array(_open_image(folder / "image.jpg").convert("RGB"))
    depth = read_depth(folder / "depth.png")
    if depth.shape != rgb.shape[:2]:
        raise SampleError(f"{folder / 'depth.png'}: size {depth.shape} differs from image.jpg's {rgb.shape[:2]}")
    intrinsics = _read_meta(folder / "meta.json")
    mask = np.isfinite(depth) & (depth > 0)
    if mask.any():
        mask &= depth <= np.quantile(depth[mask], 0.01) * drop_max_depth
    sample = {
        "image": rgb,
        "depth": np.where(mask, depth, np.nan).astype(np.float32),
        "mask": mask,
        "points": np.where(mask[..., None], _unproject(np.where(mask, depth, 1.0), intrinsics), np.nan),
        "intrinsics": intrinsics,
    }
    segmentation = folder / "segmentation.png"
    if include_instances and segmentation.exists():
        sample["instances"] = _read_instances(segmentation, mask, min_instance_area, max_instances)
    return sample


def _read_instances(path: Path, mask: np.ndarray, min_area: int, max_count: int) -> np.ndarray:
    image = _open_image(path)
    try:
        labels = json.loads(image.info["labels"]) if "labels" in image.info else None
    except json.JSONDecodeError as error:
        raise SampleError(f"{path}: its 'labels' text field is not JSON ({error})") from error
    ids = np.array(image).astype(np.int64)
    if ids.shape != mask.shape:
        raise SampleError(f"{path}: size {ids.shape} differs from the depth map's {mask.shape}")
    if labels is None:
        labels = {str(i): int(i) for i in np.unique(ids) if i != 0}
    keep = {name: int(i) for name, i in labels.items() if name not in IGNORED_LABELS}
    areas = {i: int(((ids == i) & mask).sum()) for i in keep.values()}
    chosen = sorted((i for i in keep.values() if areas[i] >= min_area), key=lambda i: -areas[i])[:max_count]
    out = np.zeros(ids.shape, dtype=np.int32)
    for new_id, i in enumerate(chosen, start=1):
        out[ids == i] = new_id
    return out


def write_benchmark(root: Path, samples, names: list[str] | None = None) -> Path:
    """Writes an iterable of samples (dicts with image, depth, intrinsics, optional instances) as a
    benchmark folder with its ``.index.txt``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    written = []
    for index, sample in enumerate(samples):
        name = names[index] if names is not None else f"{index:05d}"
        write_sample(root / name, sample["image"], sample["depth"], sample["intrinsics"], sample.get("instances"))
        written.append(name)
    (root / INDEX_FILE).write_text("\n".join(written) + "\n", encoding="utf-8")
    return root


class MoGeBenchmark:
    """One benchmark folder as a sequence of samples (dicts of torch tensors, as ``SyntheticDataset``).

    ``on_error="skip"`` logs a warning naming the broken file and moves on; ``"raise"`` raises the
    ``SampleError``. ``label_type`` tags samples for training (synthetic, sfm or lidar).
    """

    def __init__(
        self,
        root: Path,
        *,
        split: str = INDEX_FILE,
        on_error: str = "raise",
        label_type: str = "synthetic",
        name: str | None = None,
        **read_options,
    ):
        self.root = Path(root)
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        index = self.root / split
        if not self.root.is_dir():
            raise FileNotFoundError(f"benchmark folder {self.root} does not exist")
        if not index.is_file():
            raise FileNotFoundError(f"{index}: missing; a benchmark folder lists its samples in {split}")
        self.names = [line.strip() for line in index.read_text(encoding="utf-8").splitlines() if line.strip()]
        if not self.names:
            raise SampleError(f"{index}: lists no samples")
        self.on_error, self.label_type = on_error, label_type
        self.name = name or self.root.name
        self.read_options = read_options
        self.skipped: list[str] = []

    def __len__(self) -> int:
        return len(self.names)

    def read(self, index: int) -> dict[str, np.ndarray] | None:
        """The raw numpy sample, or None when it is broken and ``on_error="skip"``."""
        try:
            return read_sample(self.root / self.names[index], **self.read_options)
        except SampleError as error:
            if self.on_error == "raise":
                raise
            log.warning("skipping sample %s: %s", self.names[index], error)
            self.skipped.append(self.names[index])
            return None

    def sample(self, index: int, height: int | None = None, width: int | None = None) -> dict | None:
        """Torch sample, optionally resampled to ``height x width`` (normalised intrinsics are unchanged
        by resizing; points are picked, never interpolated)."""
        import torch

        raw = self.read(index)
        if raw is None:
            return None
        out = {
            "image": torch.from_numpy(raw["image"]).permute(2, 0, 1).float() / 255,
            "points": torch.from_numpy(np.ascontiguousarray(raw["points"])).float(),
            "mask": torch.from_numpy(raw["mask"]),
            "intrinsics": torch.from_numpy(raw["intrinsics"]),
            "label_type": self.label_type,
        }
        if "instances" in raw:
            out["instances"] = torch.from_numpy(raw["instances"]).long()
        if height is not None and width is not None and (height, width) != tuple(raw["mask"].shape):
            out = _resize_sample(out, height, width)
        return out

    def __getitem__(self, index: int) -> dict | None:
        return self.sample(index)

    def __iter__(self):
        for index in range(len(self)):
            sample = self.sample(index)
            if sample is not None:
                yield sample


def _resize_sample(sample: dict, height: int, width: int) -> dict:
    import torch
    import torch.nn.functional as F

    from surge.geometry.grids import masked_nearest_resize

    image = F.interpolate(sample["image"][None], (height, width), mode="bilinear", align_corners=False, antialias=True)[0]
    maps = [sample["points"].nan_to_num(1.0)]
    if "instances" in sample:
        maps.append(sample["instances"])
    resized, mask = masked_nearest_resize(*maps, mask=sample["mask"], size=(height, width))
    out = dict(sample, image=image, points=torch.where(mask[..., None], resized[0], torch.nan), mask=mask)
    if "instances" in sample:
        out["instances"] = torch.where(mask, resized[1], 0)
    return out
