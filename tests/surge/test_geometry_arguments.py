"""The public geometry functions (``surge.depth_to_points``, ``point_map_normals``,
``recover_focal_shift``), argument by argument and class by class (type, dtype, shape, range): every
bad argument is refused by name, and valid ones give the answer of an independent computation."""

from __future__ import annotations

import math

import pytest
import torch

from surge import depth_to_points, point_map_normals, recover_focal_shift
from surge.validation import InvalidArgument


def random_size() -> tuple[int, int]:
    return tuple(int(v) for v in torch.randint(2, 24, (2,)))


def intrinsics(fx: float, fy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, 0.5], [0.0, fy, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_depth_to_points_unprojects_every_pixel_centre():
    height, width = random_size()
    fx, fy = (float(v) for v in torch.rand(2) + 0.5)
    depth = torch.rand(height, width, dtype=torch.float64) + 1
    points = depth_to_points(depth, intrinsics(fx, fy))
    i, j = int(torch.randint(0, height, ())), int(torch.randint(0, width, ()))
    z = depth[i, j].item()
    expected = [((j + 0.5) / width - 0.5) / fx * z, ((i + 0.5) / height - 0.5) / fy * z, z]
    assert points[i, j].tolist() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("kind, call, error, message", [
    ("type", lambda d, K: depth_to_points(d.numpy(), K), TypeError, r"depth must be a torch.Tensor \[..., H, W\] \(convert it with torch.from_numpy\)"),
    ("type", lambda d, K: depth_to_points(d, K.tolist()), TypeError, r"intrinsics must be a torch.Tensor \[..., 3, 3\]"),
    ("dtype", lambda d, K: depth_to_points(d.int(), K), TypeError, r"depth must be a floating-point tensor .*, got dtype torch.int32"),
    ("dtype", lambda d, K: depth_to_points(d, K.long()), TypeError, r"intrinsics must be a floating-point tensor"),
    ("shape", lambda d, K: depth_to_points(d[0], K), ValueError, r"depth must be \[..., H, W\], got shape \(\d+,\)"),
    ("shape", lambda d, K: depth_to_points(d, K[:2]), ValueError, r"intrinsics must be \[..., 3, 3\], got shape \(2, 3\)"),
    ("shape", lambda d, K: depth_to_points(d.expand(2, *d.shape), K.expand(3, 3, 3)), ValueError,
     r"intrinsics must have leading dims that broadcast with the depth's \(2,\), got shape \(3, 3, 3\)"),
])
def test_depth_to_points_refuses_by_name(kind, call, error, message):
    depth = torch.rand(*random_size(), dtype=torch.float64) + 1
    with pytest.raises(error, match=message) as caught:
        call(depth, intrinsics(1.0, 1.0))
    assert isinstance(caught.value, InvalidArgument)


def plane(height: int, width: int, tilt: float) -> torch.Tensor:
    """The point map of a tilted plane z = 2 + tilt * y seen by a pinhole camera of focal 1."""
    u = (torch.arange(width, dtype=torch.float64) + 0.5) / width - 0.5
    v = (torch.arange(height, dtype=torch.float64) + 0.5) / height - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    z = 2 / (1 - tilt * vv)
    return torch.stack([uu * z, vv * z, z], dim=-1)


def test_point_map_normals_of_a_plane_are_its_normal():
    height, width = random_size()
    tilt = float(torch.rand(()) * 0.5)
    normals, mask = point_map_normals(plane(height, width, tilt))
    expected = torch.tensor([0.0, tilt, -1.0], dtype=torch.float64) / math.hypot(tilt, 1)  # towards the camera
    assert bool(mask.all())
    torch.testing.assert_close(normals, expected.expand_as(normals), rtol=0, atol=1e-9)


@pytest.mark.parametrize("kind, call, error, message", [
    ("type", lambda p: point_map_normals(p.numpy()), TypeError, r"points must be a torch.Tensor \[..., H, W, 3\]"),
    ("dtype", lambda p: point_map_normals(p.int()), TypeError, r"points must be a floating-point tensor"),
    ("shape", lambda p: point_map_normals(p[..., :2]), ValueError, r"points must be \[..., H, W, 3\] \(x, y, z last\), got shape"),
    ("shape", lambda p: point_map_normals(p[0]), ValueError, r"points must be \[..., H, W, 3\], got shape \(\d+, 3\)"),
    ("dtype", lambda p: point_map_normals(p, torch.ones(p.shape[:-1])), TypeError, r"mask must be None or a bool tensor, got dtype torch.float32"),
    ("shape", lambda p: point_map_normals(p, torch.ones(1, 1, dtype=torch.bool)), ValueError,
     r"mask must have the shape of points without its last dim, \(\d+, \d+\), got shape \(1, 1\)"),
    ("range", lambda p: point_map_normals(p, eps=-1e-3), ValueError, r"eps must be a finite number >= 0, got -0.001"),
    ("range", lambda p: point_map_normals(p, eps=math.nan), ValueError, r"eps must be a finite number >= 0, got nan"),
])
def test_point_map_normals_refuses_by_name(kind, call, error, message):
    height, width = random_size()
    with pytest.raises(error, match=message) as caught:
        call(plane(height + 1, width + 1, 0.2))  # at least 3 x 3, so that p[0] is 2-D and the mask (1, 1) differs
    assert isinstance(caught.value, InvalidArgument)


def test_recover_focal_shift_finds_a_pinhole_maps_focal_and_shift():
    height, width = (int(v) for v in torch.randint(16, 40, (2,)))
    focal, shift = float(torch.rand(()) + 0.5), float(torch.rand(()) - 0.5)
    u = (torch.arange(width, dtype=torch.float64) + 0.5) / width * 2 - 1
    v = (torch.arange(height, dtype=torch.float64) + 0.5) / height * 2 - 1
    diagonal = math.hypot(width, height)
    vv, uu = torch.meshgrid(v * height / diagonal, u * width / diagonal, indexing="ij")  # MoGe's view plane
    z = 3 + torch.rand(height, width, dtype=torch.float64)
    points = torch.stack([uu * z / focal, vv * z / focal, z - shift], dim=-1)  # a map shifted by -shift in z
    found_focal, found_shift = recover_focal_shift(points)
    assert (found_focal.item(), found_shift.item()) == pytest.approx((focal, shift), rel=1e-3, abs=1e-3)


@pytest.mark.parametrize("kind, call, error, message", [
    ("type", lambda p: recover_focal_shift(p.numpy()), TypeError, r"points must be a torch.Tensor \[..., H, W, 3\]"),
    ("dtype", lambda p: recover_focal_shift(p.long()), TypeError, r"points must be a floating-point tensor"),
    ("shape", lambda p: recover_focal_shift(p[..., :2]), ValueError, r"points must be \[..., H, W, 3\] \(x, y, z last\)"),
    ("shape", lambda p: recover_focal_shift(p[:1, :1]), ValueError, r"points must be \[..., H, W, 3\] with H and W >= 2, got shape \(1, 1, 3\)"),
    ("dtype", lambda p: recover_focal_shift(p, mask=torch.ones(p.shape[:-1], dtype=torch.uint8)), TypeError, r"mask must be None or a bool tensor"),
    ("shape", lambda p: recover_focal_shift(p, mask=torch.ones(p.shape, dtype=torch.bool)), ValueError, r"mask must have the shape of points"),
    ("range", lambda p: recover_focal_shift(p, focal=torch.tensor(-float(torch.rand(())) - 0.1)), ValueError,
     r"focal must be None or positive finite values .*, got -\d"),
    ("range", lambda p: recover_focal_shift(p, focal=0.0), ValueError, r"focal must be None or positive finite values"),
    ("range", lambda p: recover_focal_shift(p, focal=math.inf), ValueError, r"focal must be None or positive finite values"),
    ("shape", lambda p: recover_focal_shift(p.expand(2, *p.shape), focal=torch.ones(3)), ValueError, r"focal must broadcast to the batch \(2,\)"),
    ("range", lambda p: recover_focal_shift(p, downsample_size=(1, 64)), ValueError, r"downsample_size\[0\] must be an int >= 2, got 1"),
    ("type", lambda p: recover_focal_shift(p, downsample_size=64), TypeError, r"downsample_size must be a list of 2"),
    ("range", lambda p: recover_focal_shift(p, iterations=0), ValueError, r"iterations must be an int >= 1, got 0"),
])
def test_recover_focal_shift_refuses_by_name(kind, call, error, message):
    height, width = random_size()
    with pytest.raises(error, match=message) as caught:
        call(plane(height, width, 0.3).float())
    assert isinstance(caught.value, InvalidArgument)
