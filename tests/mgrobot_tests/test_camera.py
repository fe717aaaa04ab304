"""The camera geometry over a recorded camera alone: pixels to the world and back, pixel size and
heights, for a top-down and a tilted camera, without SAPIEN (a policy on a robot has only the record)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mgdata.episode.records import Camera
from mgrobot.sim.camera import height_map, metres_per_pixel, pixel_to_world, world_to_pixel

SIZE = 64
F = SIZE / 2 / math.tan(math.radians(16))  # the scene's fovy of 32°


def _camera(height: float = 0.75, tilt_deg: float = 0.0, axis_deg: float = 0.0) -> Camera:
    """A camera at ``height`` over the origin looking down (OpenCV axes: x right = world +x, y down =
    world −y), tilted ``tilt_deg`` about the horizontal axis at ``axis_deg``."""
    down = np.diag([1.0, -1.0, -1.0])
    a = math.radians(axis_deg)
    tilt = Rotation.from_rotvec(math.radians(tilt_deg) * np.array([math.cos(a), math.sin(a), 0.0])).as_matrix()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = tilt @ down, [0.0, 0.0, height]
    K = np.array([[F, 0, (SIZE - 1) / 2], [0, F, (SIZE - 1) / 2], [0, 0, 1.0]])
    return Camera(K, pose, SIZE, SIZE)


@pytest.mark.parametrize("tilt", [0.0, 4.0])
def test_a_pixel_goes_to_the_table_and_back(tilt):
    cam = _camera(tilt_deg=tilt, axis_deg=30.0)
    for u, v in [(0, 0), (10, 50), (SIZE - 1, 31)]:
        on_table = pixel_to_world(cam, u, v)
        assert on_table[2] == pytest.approx(0.0, abs=1e-12)
        assert np.allclose(world_to_pixel(cam, on_table), (u, v), atol=1e-9)
    point = np.array([0.05, -0.03, 0.02])  # 2 cm over the table: seen at its depth along the optical axis
    u, v = world_to_pixel(cam, point)
    depth = (np.linalg.inv(cam.world_T_camera) @ np.append(point, 1.0))[2]
    assert np.allclose(pixel_to_world(cam, u, v, depth), point, atol=1e-12)


def test_top_down_image_axes_and_pixel_size():
    cam = _camera()
    centre = pixel_to_world(cam, (SIZE - 1) / 2, (SIZE - 1) / 2)
    assert np.allclose(centre, 0.0, atol=1e-12)
    right, down = pixel_to_world(cam, SIZE - 1, (SIZE - 1) / 2), pixel_to_world(cam, (SIZE - 1) / 2, SIZE - 1)
    assert right[0] > 0 and abs(right[1]) < 1e-12 and down[1] < 0 and abs(down[0]) < 1e-12  # u → +x, v → −y
    step = pixel_to_world(cam, 11, 20) - pixel_to_world(cam, 10, 20)
    assert metres_per_pixel(cam) == pytest.approx(np.linalg.norm(step), rel=1e-12)
    assert metres_per_pixel(_camera(height=1.5)) == pytest.approx(2 * metres_per_pixel(cam))


@pytest.mark.parametrize("tilt", [0.0, 3.0])
def test_height_map_is_the_height_of_what_each_pixel_sees(tilt):
    """A flat box top 3 cm up under a (tilted) camera: its depth image turned back into heights."""
    cam = _camera(height=0.76, tilt_deg=tilt, axis_deg=120.0)
    rng = np.random.default_rng(0)
    depth = np.empty((SIZE, SIZE), np.float32)
    truth = np.zeros((SIZE, SIZE))
    R, t = cam.world_T_camera[:3, :3], cam.world_T_camera[:3, 3]
    for v in range(SIZE):
        for u in range(SIZE):
            ray = R @ np.linalg.solve(cam.K, [u, v, 1.0])
            z = 0.03 if 20 <= u < 40 and 24 <= v < 44 else 0.0
            truth[v, u] = z
            depth[v, u] = (z - t[2]) / ray[2]
    heights = height_map(cam, depth)
    assert heights.dtype == np.float32 and heights.shape == depth.shape
    assert np.abs(heights - truth).max() < 2e-6
    if tilt:  # what the top-down shortcut (camera height less depth) gets wrong through a tilt
        assert np.abs(cam.world_T_camera[2, 3] - depth - truth).max() > 1e-4
    some = rng.integers(0, SIZE, (5, 2))
    for u, v in some:
        assert pixel_to_world(cam, u, v, float(depth[v, u]))[2] == pytest.approx(heights[v, u], abs=2e-6)


def test_the_geometry_needs_no_simulator():
    code = "import sys, mgrobot.sim.camera, mgrobot.policy.base; print('sapien' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
