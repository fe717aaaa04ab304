"""A top-down depth image of a mask with a structured-light sensor's holes, without a simulator: what
tests and the loader benchmark give synthetic episodes (:mod:`mgdata.episode.synthetic`) for depth.

The object stands ``height`` above a table ``table`` metres from the camera (depth along the optical
axis, float32 metres, 0 where the sensor gives no reading). Holes: most pixels of the object's edge
(grazing surfaces and the projector's shadow) and a few square dropout patches anywhere.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["depth_of"]


def depth_of(mask: np.ndarray, rng: np.random.Generator, height: float = 0.04, table: float = 0.75,
             patches: int = 3, patch: int = 4, edge_loss: float = 0.6) -> np.ndarray:
    """H×W float32 depth (m) of the objects of ``mask`` on the table, with holes: each edge pixel lost
    with probability ``edge_loss``, then ``patches`` squares of ``patch`` px lost."""
    m = mask.astype(np.uint8)
    d = np.where(m > 0, table - height, table).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    edge = cv2.dilate(m, kernel) != cv2.erode(m, kernel)
    d[edge & (rng.random(m.shape) < edge_loss)] = 0
    for _ in range(patches):
        y, x = rng.integers(0, m.shape[0] - patch, 2)
        d[y:y + patch, x:x + patch] = 0
    return d
