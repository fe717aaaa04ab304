"""Synthetic episodes (a box drawn on a grey table) for tests, benchmarks and fixtures.

They obey every rule of a real episode, so the formats can be exercised without the simulator.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mgdata.episode.records import Camera, Episode, Grasp, SceneObject, Trajectory, angle_of_index

__all__ = ["default_camera", "synthetic_episode"]


def default_camera(size: int = 224) -> Camera:
    f = size / 2 / math.tan(math.radians(16))
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # as mgrobot's camera: u → world +x, v → world −y, looking down
    T[2, 3] = 0.75
    return Camera(K, T, size, size)


def _draw(rng: np.random.Generator, size: int, realistic: bool = False) -> tuple[np.ndarray, np.ndarray]:
    if realistic:  # smooth shading like a render: compresses as real images do
        ramp = np.linspace(110, 140, size, dtype=np.float32)
        rgb = np.repeat((ramp[:, None] + ramp[None, :] / 4)[..., None], 3, axis=2).astype(np.uint8)
    else:  # pixel noise: the worst case for the compressors
        rgb = np.full((size, size, 3), 128, np.uint8)
        rgb += rng.integers(0, 3, rgb.shape, dtype=np.uint8)
    c = rng.uniform(0.3 * size, 0.7 * size, 2)
    wh = rng.uniform(0.08 * size, 0.25 * size, 2)
    box = cv2.boxPoints(((float(c[0]), float(c[1])), (float(wh[0]), float(wh[1])), float(rng.uniform(0, 180))))
    mask = np.zeros((size, size), np.uint8)
    cv2.fillPoly(mask, [box.astype(np.int32)], 1)
    color = tuple(int(x) for x in rng.integers(20, 235, 3))
    cv2.fillPoly(rgb, [box.astype(np.int32)], color)
    return rgb, mask.astype(bool)


def synthetic_episode(episode_id: int, seed: int = 0, size: int = 224, depth: bool = False,
                      shard: str = "synthetic-0", traj_len: int = 8, realistic: bool = False) -> Episode:
    """A valid, deterministic episode: same (episode_id, seed) → same arrays. ``depth``: with a pre and a
    post depth of their own (drawn last, so the other arrays are those of an episode without)."""
    rng = np.random.default_rng([seed, episode_id])
    pre_rgb, pre_mask = _draw(rng, size, realistic)
    post_rgb, post_mask = _draw(rng, size, realistic)
    vs, us = np.nonzero(pre_mask)
    k = int(rng.integers(len(us)))
    ai = int(rng.integers(16))
    success = bool(rng.random() < 0.5)
    t = np.arange(traj_len, dtype=np.int64) * 10_000_000
    pose = np.zeros((traj_len, 7))
    pose[:, 2] = np.linspace(0.3, 0.05, traj_len)
    pose[:, 3] = 1.0
    return Episode(
        episode_id=episode_id, shard=shard, seed=seed, collector="synthetic",
        stamp_ns=1_700_000_000_000_000_000 + episode_id,
        objects=[SceneObject(f"box-{episode_id % 7}", "synthetic", f"{episode_id % 7:016x}", 1.0,
                             np.array([rng.uniform(-.1, .1), rng.uniform(-.1, .1), 0.02, 1, 0, 0, 0]))],
        camera=default_camera(size),
        grasp=Grasp(int(us[k]), int(vs[k]), ai, angle_of_index(ai), np.array([0.01, -0.02, 0.02]), 0.05,
                    float(rng.uniform(0.01, 0.08)) if success else 0.085, success, "ok" if success else "empty"),
        pre_rgb=pre_rgb, pre_mask=pre_mask, post_rgb=post_rgb, post_mask=post_mask,
        depth=rng.uniform(0.7, 0.75, (size, size)).astype(np.float32) if depth else None,
        trajectory=Trajectory(t, pose, np.linspace(0.085, 0.03, traj_len)),
        post_depth=rng.uniform(0.7, 0.75, (size, size)).astype(np.float32) if depth else None,
    )
