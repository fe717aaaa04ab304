"""Weighted, masked softmax cross-entropy (paper eq. 8–9; official ``losses.py``).

Per pixel: ``w · −log clip(softmax(logits)[target], 0.001, 0.999)``, where ``w`` is the data
pipeline's weight (120 graspable / 120 ungraspable / 0.1 background / 0 unlabeled, see
:mod:`mgdata.episode.labels`) times the model's ``class_scale`` of the target class (MAG without
background loss: 0 for background).

The clip is the official release's: it bounds the loss of a confidently wrong pixel at
−log 0.001 ≈ 6.9 and stops pushing pixels that are already right with p > 0.999 (their gradient
is exactly 0). It is applied to the log-probability, which is the same function with a stable
gradient.

Normalisations (``reduction``):

- ``"official"`` (default): the sum over pixels divided by B·H·W·3, i.e. the official mean over
  B×H×W×3 of the one-hot-masked tensor, and the paper's 1/(3HW). Its scale depends on image
  size, not on how many pixels are labeled; that is what lr 1e-3 was tuned for.
- ``"labeled"``: divided by the number of pixels with weight > 0; a size-independent scale.
- ``"weight"``: divided by the sum of the weights; a weighted mean of the per-pixel CE.
- ``"sum"``: no division.

Pixels whose target is 255 (unlabeled) never contribute, whatever their weight says.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from mgdata.episode.labels import UNLABELED

from mgmodel.choices import REDUCTIONS

CLIP = (1e-3, 0.999)


def affordance_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
                    class_scale: tuple[float, float, float] | torch.Tensor | None = None,
                    reduction: str = "official", clip: tuple[float, float] | None = CLIP) -> torch.Tensor:
    """logits (B, 3, H, W) float; target (B, H, W) int64 with 255 unlabeled; weight (B, H, W) float."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction {reduction!r} is not one of {', '.join(REDUCTIONS)}")
    if logits.ndim != 4 or target.shape != logits.shape[:1] + logits.shape[2:] or weight.shape != target.shape:
        raise ValueError(f"shapes: logits {tuple(logits.shape)}, target {tuple(target.shape)}, "
                         f"weight {tuple(weight.shape)}; expected (B, C, H, W), (B, H, W), (B, H, W)")
    labeled = target != UNLABELED
    index = torch.where(labeled, target, torch.zeros_like(target))
    logp = F.log_softmax(logits.float(), dim=1).gather(1, index.unsqueeze(1)).squeeze(1)
    if clip is not None:
        logp = logp.clamp(math.log(clip[0]), math.log(clip[1]))
    w = torch.where(labeled, weight.float(), torch.zeros_like(weight, dtype=torch.float32))
    if class_scale is not None:
        scale = torch.as_tensor(class_scale, dtype=w.dtype, device=w.device)
        w = w * scale[index]
    total = -(w * logp).sum()
    if reduction == "official":
        return total / (logits.shape[1] * target.numel())
    if reduction == "labeled":
        return total / (w > 0).sum().clamp_min(1)
    if reduction == "weight":
        return total / w.sum().clamp_min(torch.finfo(w.dtype).tiny)
    return total


def model_loss(model: torch.nn.Module, logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
               reduction: str = "official", clip: tuple[float, float] | None = CLIP) -> torch.Tensor:
    """:func:`affordance_loss` with the model's own ``config.class_scale`` (MAG's background switch)."""
    scale = getattr(getattr(model, "config", None), "class_scale", None)
    return affordance_loss(logits, target, weight, scale, reduction, clip)
