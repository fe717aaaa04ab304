"""What the network sees of a depth image: one function, :func:`height_image`, used by the loader
and by inference alike, so training and deployment see the same thing.

Input: depth in metres along the optical axis of the top-down camera, 0 (or not finite) where the
sensor gave no reading, as every RGB-D driver reports it. Output: float32 height above the table in
metres, every pixel filled:

- the table's distance is the median of the valid depth (the table is most of a top-down view of a
  tabletop, even of a pile), so the channel is relative to the scene itself, as GG-CNN centres its
  depth on the image's mean (Morrison, Corke & Leitner 2018, "Closing the loop for robotic
  grasping", RSS; ``ggcnn/ggcnn.py``, ``process_depth_image`` and ``predict``) — no calibration,
  and the same heights at another camera height;
- holes are inpainted from their surroundings with OpenCV's Navier–Stokes inpainting, radius 1, as
  GG-CNN does (``cv2.inpaint(..., 1, cv2.INPAINT_NS)``), at half resolution for speed as Dex-Net's
  ``DepthImage.inpaint(rescale_factor=0.5)`` does (Mahler et al. 2017, Dex-Net 2.0; autolab_core);
  only the missing pixels take the filled values. A hole then reads as its neighbourhood (the table
  beside an object's edge, the object inside its outline) instead of as a spike to the camera.
  No validity channel: the sensor's holes are where surfaces slope or shadow, which the heights
  around them already say;
- an image with no valid pixel at all is flat table (0 everywhere).

Units stay metres; the network scales them (:data:`mgmodel.inputs.HEIGHT_SCALE_M`). Padding to
``--image-size`` and the area a rotation brings in are the table, height 0 (:mod:`mgmodel.inputs`).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from mgdata.errors import DataError

from mgmodel.inputs import INPUT_LAYOUTS

__all__ = ["compose", "fill_values", "height_image", "pad_depth", "table_distance"]


def table_distance(depth: np.ndarray) -> float | None:
    """The median of the valid depth (m), over every other pixel of every other row (a quarter of the
    cost, the same table): the table's distance from the camera; None without valid depth."""
    d = np.asarray(depth, np.float32)
    for grid in (d[::2, ::2], d):
        seen = grid[np.isfinite(grid) & (grid > 0)]
        if len(seen):
            return float(np.median(seen))
    return None


def height_image(depth: np.ndarray) -> np.ndarray:
    """H×W float32 heights above the table (m) of a raw depth image (m, 0 = no reading), holes filled
    (module docstring)."""
    d = np.asarray(depth, np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth: expected an H×W array, got shape {d.shape}")
    invalid = ~(np.isfinite(d) & (d > 0))
    table = table_distance(d)
    if table is None:
        return np.zeros(d.shape, np.float32)
    height = np.where(invalid, np.float32(0), np.float32(table) - d).astype(np.float32)
    if not invalid.any():
        return height
    h, w = d.shape
    small = cv2.resize(height, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_NEAREST)
    holes = cv2.resize(invalid.view(np.uint8), ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_NEAREST)
    padded = cv2.copyMakeBorder(small, 1, 1, 1, 1, cv2.BORDER_REPLICATE)  # cv2.inpaint is odd at the border
    mask = cv2.copyMakeBorder(holes, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    filled = cv2.inpaint(padded, mask, 1, cv2.INPAINT_NS)[1:-1, 1:-1]
    full = cv2.resize(filled, (w, h), interpolation=cv2.INTER_NEAREST)
    np.copyto(height, full, where=invalid)
    return height


def pad_depth(depth: np.ndarray, size: int, pad: tuple[int, int]) -> np.ndarray:
    """A raw depth image at (top, left) = ``pad`` on a ``size``² canvas of table: the table's distance
    (:func:`table_distance`), so the padding reads as height 0, as the loader pads its heights."""
    h, w = depth.shape
    top, left = pad
    out = np.full((size, size), table_distance(depth) or 0.0, np.float32)
    out[top:top + h, left:left + w] = depth
    return out


def fill_values(input: str) -> tuple[float, ...]:
    """Per input channel, the value of area outside the image (padding, rotation): table grey, height 0."""
    return INPUT_LAYOUTS[input].fill()


def compose(rgb: torch.Tensor | None, heights: torch.Tensor | None, input: str) -> torch.Tensor:
    """The network's input batch for ``input``: (B, 3, H, W) colour in [0, 1] and/or (B, H, W) heights (m)."""
    if input != "rgb" and heights is None:
        raise DataError(f"input {input!r}: the network sees depth, and none was given")
    if input == "rgb":
        return rgb
    if input == "depth":
        return heights.unsqueeze(1)
    return torch.cat([rgb, heights.unsqueeze(1).to(rgb.dtype)], 1)
