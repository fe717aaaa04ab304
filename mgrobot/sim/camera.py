"""The top-down camera's geometry over its recorded model alone (:class:`mgdata.episode.records.Camera`).

One set of functions for the scene, which records its camera with every picture, and for a policy,
which gets only that record (the calibration a robot has): pixel ↔ world, the size of a pixel on the
table, and the height over the table of what each pixel sees. No SAPIEN here.

Frames: world z up, table top at z = 0. ``world_T_camera`` is camera→world in the OpenCV convention
(x right, y down, z forward) and ``K`` puts integer pixel indices at pixel centres.
"""

from __future__ import annotations

import functools

import numpy as np

from mgdata.episode.records import Camera

__all__ = ["TOP_DOWN", "height_map", "metres_per_pixel", "pixel_to_world", "world_to_pixel"]

#: (w, x, y, z) of a SAPIEN camera (looking along its +x, +z up) turned to look straight down, image-up = world +y.
TOP_DOWN = (0.5, -0.5, 0.5, 0.5)


def pixel_to_world(camera: Camera, u: float, v: float, depth: float | None = None) -> np.ndarray:
    """World point seen at pixel (u, v): at ``depth`` (m along the optical axis) or, without one,
    where the ray meets the table plane z = 0."""
    ray = camera.world_T_camera[:3, :3] @ (np.linalg.inv(camera.K) @ np.array([u, v, 1.0]))
    t = camera.world_T_camera[:3, 3]
    if depth is None:
        depth = -t[2] / ray[2]  # the camera-frame ray has z = 1, so its scale is the optical-axis depth
    return t + ray * float(depth)


def world_to_pixel(camera: Camera, point) -> tuple[float, float]:
    """Pixel (u, v), sub-pixel, at which ``point`` (world) is seen."""
    cam = np.linalg.inv(camera.world_T_camera) @ np.append(np.asarray(point, float), 1.0)
    uvw = camera.K @ cam[:3]
    return float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])


def metres_per_pixel(camera: Camera) -> float:
    """Size of one pixel on the table plane, seen from the camera's height."""
    return float(camera.world_T_camera[2, 3] / camera.K[0, 0])


def height_map(camera: Camera, depth: np.ndarray) -> np.ndarray:
    """Height over the table (m, float32) of what each pixel sees, from its depth along the optical
    axis; exact for a top-down or a tilted camera, since a ray's world z is linear in (u, v)."""
    a, b, c = camera.world_T_camera[2, :3] @ np.linalg.inv(camera.K)
    height = float(camera.world_T_camera[2, 3])
    if a == 0 and b == 0 and c == -1:  # exactly top-down, as configured: one float32 subtraction, the same bits
        return (height - depth).astype(np.float32)
    return (height + depth * _ray_z(float(a), float(b), float(c), *depth.shape)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _ray_z(a: float, b: float, c: float, rows: int, cols: int) -> np.ndarray:
    """World z of each pixel's ray at unit optical-axis depth (read only: kept for the next image of the
    same camera pose, ≈ 0.3 ms at 224² to remake)."""
    ray_z = a * np.arange(cols)[None, :] + b * np.arange(rows)[:, None] + c
    ray_z.flags.writeable = False
    return ray_z
