"""Geometry shared by the model, inference, losses and metrics (camera conventions in camera.py)."""

from .camera import (
    IllPosedMapWarning,
    depth_to_points,
    focal_to_intrinsics,
    fov_x_to_focal,
    intrinsics_from_focal_center,
    intrinsics_to_fov,
    normalized_view_plane_uv,
    pixel_center_uv,
    points_to_depth,
    recover_focal_shift,
)
from .normals import normals_to_rgb, point_map_normals
from .alignment import align_depth_affine, align_points_scale, align_points_scale_xyz_shift, align_points_scale_z_shift
from .grids import grid_sources, masked_nearest_resize
