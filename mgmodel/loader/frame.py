"""The network's input frame: images padded to ``--image-size`` and cut to ``--crop`` windows.

Padding puts a shard's image centred on a larger square of table (table grey, background class),
as the official release pads its 200² crop to 288²; a crop window keeps its grasp inside.
"""

from __future__ import annotations

import numpy as np
import torch

from mgdata.episode.labels import TABLE_GREY
from mgdata.episode.records import TrainingSample

__all__ = ["crop_batch", "pad_image", "pad_sample"]


def crop_batch(x: torch.Tensor, cls: torch.Tensor, weight: torch.Tensor, centre: torch.Tensor,
               size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each sample's ``size``² window, placed at random (torch's global generator, so a resumed run
    draws the same windows) with its grasp centre (u, v) at least size/4 from the window's edges
    where the image allows. The label is a 7-pixel segment and the network fully convolutional, so
    a window around it trains the same maps at a fraction of the pixels; the identity when
    ``size`` covers the image."""
    b, _, h, w = x.shape
    if size >= h and size >= w:
        return x, cls, weight
    sh, sw, margin = min(size, h), min(size, w), size // 4
    u, v = centre[:, 0].cpu(), centre[:, 1].cpu()
    starts = []
    for pos, side, n in ((v, sh, h), (u, sw, w)):
        lo = (pos - (side - 1 - margin)).clamp(0, n - side)
        hi = (pos - margin).clamp(0, n - side).maximum(lo)
        starts.append(lo + (torch.rand(b) * (hi - lo + 1).double()).long().minimum(hi - lo))
    y0, x0 = (t.tolist() for t in starts)
    pick = [(slice(y0[i], y0[i] + sh), slice(x0[i], x0[i] + sw)) for i in range(b)]
    return (torch.stack([x[i, :, r, c] for i, (r, c) in enumerate(pick)]),
            torch.stack([cls[i, r, c] for i, (r, c) in enumerate(pick)]),
            torch.stack([weight[i, r, c] for i, (r, c) in enumerate(pick)]))


def pad_image(rgb: np.ndarray, size: int, pad: tuple[int, int]) -> np.ndarray:
    """An H×W×3 image at (top, left) = ``pad`` on a ``size``² table-grey canvas."""
    h, w = rgb.shape[:2]
    top, left = pad
    out = np.empty((size, size, 3), np.uint8)
    out[:] = TABLE_GREY
    out[top:top + h, left:left + w] = rgb
    return out


def pad_sample(s, size: int, pad: tuple[int, int]):
    """A TrainingSample padded as :func:`pad_image` (the identity when it fits already)."""
    h, w = s.mask.shape
    if (h, w) == (size, size):
        return s
    top, left = pad
    rgb = pad_image(s.rgb, size, pad)
    mask = np.zeros((size, size), bool)
    mask[top:top + h, left:left + w] = s.mask
    return TrainingSample(rgb, mask, s.u + left, s.v + top, s.angle, s.label)
