"""Procedural synthetic scenes with exact labels: the embedded default training and evaluation data.

Each scene is ray cast in numpy: rooms (floor, walls, ceiling) or open ground under a sky, boxes,
spheres, tables and chairs standing on thin legs, poles and hanging wires, each with its own texture
(solid, checker, stripes, wavy noise) under a directional light. Cameras get a random field of view
(45-95 degrees horizontally), pitch and roll; the caller picks the image size, so any aspect ratio.

A rendered scene is a dict of numpy arrays:

* ``image`` uint8 ``[H, W, 3]``
* ``points`` float32 ``[H, W, 3]``: camera-space points (OpenCV axes: x right, y down, z forward),
  exact ray hits, so ``depth_to_points(depth, intrinsics)`` reproduces them
* ``depth`` float32 ``[H, W]`` (inf where the ray hits nothing)
* ``mask`` bool ``[H, W]``: a surface was hit (sky is invalid)
* ``instances`` int32 ``[H, W]``: the id (1, 2, ...) of the surface hit; 0 exactly where ``mask``
  is False, so the instance masks partition the valid pixels
* ``intrinsics`` float32 ``[3, 3]``: normalised (fx, cx in image widths; fy, cy in image heights)

Everything follows from ``(seed, height, width)``: the same arguments give the same scene, and the
layout (not the sampling) is shared between sizes of one seed. So a rendered scene can be kept and
reused: inside ``with render_cache(max_bytes):`` every ``SyntheticDataset`` of the process keeps its
renders in memory (least recently used dropped first), which makes a training run that draws from a
few hundred scenes at a few image sizes, or many runs over the same scenes, stop paying for ray
casting after the first draw.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

__all__ = ["render_scene", "render_cache", "SyntheticDataset", "LABEL_TYPE"]

LABEL_TYPE = "synthetic"
_MAX_DEPTH = 200.0


@dataclass
class _Surface:
    """What a primitive reports per ray: hit depth (inf on a miss) and the unit normal there."""

    t: np.ndarray
    normal: np.ndarray


def _plane(origin_dirs: np.ndarray, point, normal, bounds=None) -> _Surface:
    """Plane through ``point`` with ``normal``; ``bounds``: optional (axis_u, axis_v, half_u, half_v)."""
    normal = np.asarray(normal, float)
    denom = origin_dirs @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (np.asarray(point, float) @ normal) / denom
    t = np.where((t > 1e-6) & np.isfinite(t), t, np.inf)
    if bounds is not None:
        axis_u, axis_v, half_u, half_v = bounds
        rel = origin_dirs * np.where(np.isfinite(t), t, 0)[:, None] - point
        inside = (np.abs(rel @ axis_u) <= half_u) & (np.abs(rel @ axis_v) <= half_v)
        t = np.where(inside, t, np.inf)
    return _Surface(t, np.broadcast_to(normal, origin_dirs.shape))


def _box(dirs: np.ndarray, center, half, yaw: float) -> _Surface:
    """Box with half extents ``half`` turned by ``yaw`` about the vertical (y) axis: slab test."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])  # world -> box frame
    d = dirs @ rot.T
    o = -rot @ np.asarray(center, float)
    half = np.asarray(half, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    t_near, t_far = np.minimum(t1, t2), np.maximum(t1, t2)
    t_near = np.nan_to_num(t_near, nan=-np.inf)
    t_far = np.nan_to_num(t_far, nan=np.inf)
    enter, axis = t_near.max(1), t_near.argmax(1)
    leave = t_far.min(1)
    hit = (enter <= leave) & (enter > 1e-6)
    local_normal = np.zeros_like(d)
    rows = np.arange(len(d))
    local_normal[rows, axis] = -np.sign(d[rows, axis])
    return _Surface(np.where(hit, enter, np.inf), local_normal @ rot)


def _sphere(dirs: np.ndarray, center, radius: float) -> _Surface:
    center = np.asarray(center, float)
    b = dirs @ center
    a = (dirs * dirs).sum(1)
    disc = b * b - a * (center @ center - radius * radius)
    root = np.sqrt(np.maximum(disc, 0))
    t = (b - root) / a
    t = np.where((disc >= 0) & (t > 1e-6), t, np.inf)
    hit_point = dirs * np.where(np.isfinite(t), t, 0)[:, None]
    return _Surface(t, (hit_point - center) / radius)


def _cylinder(dirs: np.ndarray, start, end, radius: float) -> _Surface:
    """Open cylinder (no caps) around the segment start-end: poles, legs, wires."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    length = np.linalg.norm(axis)
    axis = axis / length
    # Ray p = t d from the origin; components perpendicular to the axis.
    d_perp = dirs - np.outer(dirs @ axis, axis)
    o = -start
    o_perp = o - (o @ axis) * axis
    a = (d_perp * d_perp).sum(1)
    b = d_perp @ o_perp
    c = o_perp @ o_perp - radius * radius
    disc = b * b - a * c
    root = np.sqrt(np.maximum(disc, 0))
    best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for t in ((-b - root) / a, (-b + root) / a):
            along = (dirs * t[:, None] - start) @ axis
            ok = (disc >= 0) & (t > 1e-6) & (along >= 0) & (along <= length) & np.isfinite(t)
            best = np.where(ok & (t < best), t, best)
    hit = dirs * np.where(np.isfinite(best), best, 0)[:, None]
    radial = hit - start
    radial = radial - np.outer(radial @ axis, axis)
    return _Surface(best, radial / radius)


def _texture(kind: int, base: np.ndarray, second: np.ndarray, points: np.ndarray, frequency: float, phase: np.ndarray):
    p = points * frequency + phase
    if kind == 0:
        weight = np.zeros(len(points))
    elif kind == 1:  # checker
        weight = (np.floor(p).sum(1) % 2).astype(float)
    elif kind == 2:  # stripes
        weight = 0.5 + 0.5 * np.sin(2 * math.pi * p[:, 0] + 3 * p[:, 1])
    else:  # wavy noise
        weight = 0.5 + 0.25 * (np.sin(p[:, 0] * 2.1 + np.sin(p[:, 1] * 1.7)) + np.sin(p[:, 2] * 2.9 + p[:, 0]))
    return base * (1 - weight[:, None]) + second * weight[:, None]


class _SceneBuilder:
    """Collects primitives as (kind, args, material) and casts rays through them."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.primitives: list[tuple] = []

    def add(self, fn, *args):
        rng = self.rng
        material = (
            int(rng.integers(0, 4)),
            rng.uniform(0.15, 0.95, 3),
            rng.uniform(0.05, 0.9, 3),
            float(rng.uniform(0.5, 4.0)),
            rng.uniform(0, 10, 3),
        )
        self.primitives.append((fn, args, material))

    def build_room_or_ground(self, camera_height: float) -> float:
        rng = self.rng
        floor_y = camera_height
        depth = float(rng.uniform(4, 12))
        self.add(_plane, (0, floor_y, 0), (0, -1, 0))
        if rng.random() < 0.6:  # indoor: walls and a ceiling close the view
            half_width = float(rng.uniform(2, 5))
            self.add(_plane, (0, 0, depth), (0, 0, -1))
            self.add(_plane, (-half_width, 0, 0), (1, 0, 0))
            self.add(_plane, (half_width, 0, 0), (-1, 0, 0))
            self.add(_plane, (0, floor_y - rng.uniform(2.4, 3.5), 0), (0, 1, 0))
        else:  # outdoor: open ground, a far wall segment sometimes, sky elsewhere (invalid)
            if rng.random() < 0.5:
                self.add(_plane, (rng.uniform(-3, 3), floor_y - 2, depth * 2), (0, 0, -1), ((1, 0, 0), (0, 1, 0), 6.0, 2.0))
        return depth

    def scatter_objects(self, floor_y: float, depth: float):
        rng = self.rng

        def spot():
            return float(rng.uniform(-2.5, 2.5)), float(rng.uniform(1.8, max(2.0, depth - 0.8)))

        for _ in range(int(rng.integers(1, 5))):
            x, z = spot()
            half = rng.uniform(0.15, 0.8, 3)
            self.add(_box, (x, floor_y - half[1], z), half, float(rng.uniform(0, math.pi)))
        for _ in range(int(rng.integers(0, 3))):
            x, z = spot()
            r = float(rng.uniform(0.15, 0.6))
            self.add(_sphere, (x, floor_y - r - rng.uniform(0, 0.8), z), r)
        for _ in range(int(rng.integers(0, 3))):
            self._table(*spot(), floor_y)
        for _ in range(int(rng.integers(0, 4))):
            x, z = spot()
            self.add(_cylinder, (x, floor_y, z), (x, floor_y - rng.uniform(1.5, 3.5), z), float(rng.uniform(0.015, 0.06)))
        for _ in range(int(rng.integers(0, 3))):
            y = floor_y - float(rng.uniform(1.2, 2.6))
            z0, z1 = float(rng.uniform(2, depth)), float(rng.uniform(2, depth))
            self.add(_cylinder, (-4.0, y, z0), (4.0, y + rng.uniform(-0.4, 0.4), z1), float(rng.uniform(0.006, 0.02)))

    def _table(self, x: float, z: float, floor_y: float):
        """A seat or table top on four thin legs: fine structures in front of the floor."""
        rng = self.rng
        height = float(rng.uniform(0.4, 0.9))
        hx, hz = float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.2, 0.6))
        thickness = float(rng.uniform(0.02, 0.05))
        top_y = floor_y - height
        self.add(_box, (x, top_y, z), (hx, thickness, hz), 0.0)
        radius = float(rng.uniform(0.012, 0.03))
        for sx in (-1, 1):
            for sz in (-1, 1):
                lx, lz = x + sx * (hx - 2 * radius), z + sz * (hz - 2 * radius)
                self.add(_cylinder, (lx, floor_y, lz), (lx, top_y + thickness, lz), radius)

    def cast(self, dirs_world: np.ndarray):
        """Nearest hit per ray: depth (the ray parameter), id (0: none), normal and material index."""
        best_t = np.full(len(dirs_world), np.inf)
        best_id = np.zeros(len(dirs_world), dtype=np.int32)
        best_normal = np.zeros_like(dirs_world)
        for index, (fn, args, _) in enumerate(self.primitives):
            surface = fn(dirs_world, *args)
            closer = surface.t < best_t
            best_t = np.where(closer, surface.t, best_t)
            best_id = np.where(closer, index + 1, best_id)
            best_normal = np.where(closer[:, None], surface.normal, best_normal)
        return best_t, best_id, best_normal


def _camera(rng: np.random.Generator, height: int, width: int):
    fov_x = math.radians(rng.uniform(45, 95))
    fx = 0.5 / math.tan(fov_x / 2)  # in image widths
    fy = fx * width / height  # square pixels
    intrinsics = np.array([[fx, 0, 0.5], [0, fy, 0.5], [0, 0, 1]], dtype=np.float64)
    pitch, roll = math.radians(rng.uniform(-12, 12)), math.radians(rng.uniform(-6, 6))
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    rot_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rot_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return intrinsics, rot_pitch @ rot_roll  # camera -> world


MIN_SIDE = 4  # the smallest image side a scene renders at


def render_scene(seed: int, height: int = 128, width: int = 128) -> dict[str, np.ndarray]:
    """Render scene ``seed`` at ``height x width``; see the module docstring for the outputs."""
    if not (isinstance(height, int) and isinstance(width, int)) or height < MIN_SIDE or width < MIN_SIDE:
        raise ValueError(f"height and width must be ints >= {MIN_SIDE}, got {height!r} x {width!r}")
    rng = np.random.default_rng(seed)
    intrinsics, cam_to_world = _camera(rng, height, width)
    builder = _SceneBuilder(rng)
    camera_height = float(rng.uniform(0.8, 1.8))
    depth_extent = builder.build_room_or_ground(camera_height)
    builder.scatter_objects(camera_height, depth_extent)
    light = rng.normal(size=3)
    light[1] = -abs(light[1]) - 0.5  # from above (y is down)
    light /= np.linalg.norm(light)
    sky_top, sky_bottom = rng.uniform(0.3, 0.7, 3), rng.uniform(0.6, 1.0, 3)

    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    dirs_cam = np.stack([(uu - 0.5) / intrinsics[0, 0], (vv - 0.5) / intrinsics[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    dirs_world = dirs_cam @ cam_to_world.T
    t, ids, normals = builder.cast(dirs_world)
    valid = np.isfinite(t) & (t < _MAX_DEPTH)
    ids = np.where(valid, ids, 0)

    # Shading: per-material texture in world coordinates, Lambert light plus ambient.
    hit_world = dirs_world * np.where(valid, t, 0)[:, None]
    facing = np.where(((normals * dirs_world).sum(1) > 0)[:, None], -normals, normals)
    color = np.zeros_like(dirs_world)
    for index, (_, _, material) in enumerate(builder.primitives):
        sel = ids == index + 1
        if sel.any():
            kind, base, second, frequency, phase = material
            color[sel] = _texture(kind, base, second, hit_world[sel], frequency, phase)
    shade = 0.35 + 0.65 * np.clip(facing @ light, 0, None)
    sky = sky_top + (sky_bottom - sky_top) * np.clip(vv.reshape(-1), 0, 1)[:, None]
    image = np.where(valid[:, None], color * shade[:, None], sky)
    image = image + rng.normal(0, 0.01, image.shape)

    depth = np.where(valid, t, np.inf)
    points = dirs_cam * np.where(valid, t, np.nan)[:, None]
    return {
        "image": (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(height, width, 3),
        "points": points.astype(np.float32).reshape(height, width, 3),
        "depth": depth.astype(np.float32).reshape(height, width),
        "mask": valid.reshape(height, width),
        "instances": _compact_ids(ids).reshape(height, width),
        "intrinsics": intrinsics.astype(np.float32),
    }


def _compact_ids(ids: np.ndarray) -> np.ndarray:
    """Renumbers the visible surfaces 1..n in order of first appearance (0 stays 0)."""
    present = [i for i in np.unique(ids) if i != 0]
    table = np.zeros(ids.max() + 1, dtype=np.int32)
    table[present] = np.arange(1, len(present) + 1, dtype=np.int32)
    return table[ids]


class _RenderCache:
    """Rendered scenes by ``(seed, height, width)``, bounded in bytes; thread-safe (the trainer's
    loader threads share it). Callers get copies: nothing they do reaches the stored arrays."""

    def __init__(self):
        self.max_bytes = 0
        self._scenes: OrderedDict[tuple[int, int, int], dict[str, np.ndarray]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def render(self, seed: int, height: int, width: int) -> dict[str, np.ndarray]:
        if self.max_bytes <= 0:
            return render_scene(seed, height, width)
        key = (seed, height, width)
        with self._lock:
            scene = self._scenes.get(key)
            if scene is not None:
                self._scenes.move_to_end(key)
        if scene is None:
            scene = render_scene(seed, height, width)
            self._store(key, scene)
        return {name: array.copy() for name, array in scene.items()}

    def _store(self, key, scene) -> None:
        size = sum(array.nbytes for array in scene.values())
        with self._lock:
            if key in self._scenes or size > self.max_bytes:
                return
            self._scenes[key] = scene
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, dropped = self._scenes.popitem(last=False)
                self._bytes -= sum(array.nbytes for array in dropped.values())

    def clear(self) -> None:
        with self._lock:
            self._scenes.clear()
            self._bytes = 0


_CACHE = _RenderCache()


@contextlib.contextmanager
def render_cache(max_bytes: int = 2 * 2**30):
    """Within the block, ``SyntheticDataset.sample`` keeps up to ``max_bytes`` of rendered scenes in
    memory and reuses them (the renders are deterministic, so the samples are the same). A 128 x 128
    scene takes 0.4 MB. Restores the previous setting, and empties the cache, on exit."""
    if not isinstance(max_bytes, int) or isinstance(max_bytes, bool) or max_bytes < 0:
        raise ValueError(f"max_bytes must be an int >= 0, got {max_bytes!r}")
    previous = _CACHE.max_bytes
    _CACHE.max_bytes = max_bytes
    try:
        yield
    finally:
        _CACHE.max_bytes = previous
        if previous == 0:
            _CACHE.clear()


class SyntheticDataset:
    """``num_scenes`` procedural scenes; scene ``i`` is ``render_scene(seed * 1_000_003 + i, ...)``.

    ``sample(i, height, width)`` renders at any size (the trainer's token-budget schedule picks one
    per batch); ``dataset[i]`` uses the default ``size``. Samples are dicts of torch tensors: ``image``
    float ``[3, H, W]`` in [0, 1], ``points`` ``[H, W, 3]`` (NaN where invalid), ``mask``,
    ``instances``, ``intrinsics`` and ``label_type``.
    """

    label_type = LABEL_TYPE
    name = "synthetic"

    def __init__(self, num_scenes: int, seed: int = 0, size: tuple[int, int] = (128, 128)):
        if num_scenes < 1:
            raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
        self.num_scenes, self.seed, self.size = int(num_scenes), int(seed), tuple(size)

    def __len__(self) -> int:
        return self.num_scenes

    def scene_seed(self, index: int) -> int:
        return self.seed * 1_000_003 + int(index)

    def sample(self, index: int, height: int | None = None, width: int | None = None) -> dict:
        import torch

        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene index {index} out of range for {self.num_scenes} scenes")
        h, w = (height or self.size[0]), (width or self.size[1])
        scene = _CACHE.render(self.scene_seed(index), h, w)
        return {
            "image": torch.from_numpy(scene["image"]).permute(2, 0, 1).float() / 255,
            "points": torch.from_numpy(scene["points"]),
            "mask": torch.from_numpy(scene["mask"]),
            "instances": torch.from_numpy(scene["instances"]).long(),
            "intrinsics": torch.from_numpy(scene["intrinsics"]),
            "label_type": self.label_type,
        }

    def __getitem__(self, index: int) -> dict:
        return self.sample(index)
