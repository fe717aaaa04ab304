"""Training and evaluation metrics on label maps (0 graspable, 1 ungraspable, 2 background, 255 unlabeled).

Both work on batches and return counts, not ratios, so a training loop can add them up over an
epoch (or over DDP ranks with one all-reduce) and divide once: :class:`AffordanceMetrics`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mgdata.episode.labels import UNLABELED

CLASS_NAMES = ("graspable", "ungraspable", "background")


def class_counts(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-class (correct, total) over labeled pixels: how many pixels of true class c the argmax
    also calls c. logits (B, 3, H, W), target (B, H, W) int with 255 unlabeled."""
    n = logits.shape[1]
    pred = logits.argmax(1)
    labeled = target != UNLABELED
    t = target[labeled].long()
    total = torch.bincount(t, minlength=n)[:n]
    correct = torch.bincount(t[pred[labeled] == t], minlength=n)[:n]
    return correct, total


def grasp_point_hits(logits: torch.Tensor, target: torch.Tensor, radius: int = 0) -> tuple[int, int]:
    """(hits, counted): per sample, is the most graspable pixel on (within ``radius`` px, in the
    max-norm, of) a graspable-labeled pixel? Samples with no graspable pixel are not counted
    (a failed grasp's label has none), so hits / counted is a precision over positive samples."""
    b = logits.shape[0]
    positive = (target == 0).float().unsqueeze(1)
    if radius > 0:
        positive = F.max_pool2d(positive, 2 * radius + 1, stride=1, padding=radius)
    flat = logits.float().softmax(1)[:, 0].reshape(b, -1).argmax(1)
    on = positive.reshape(b, -1).gather(1, flat.unsqueeze(1)).squeeze(1) > 0
    has = (target == 0).reshape(b, -1).any(1)
    return int((on & has).sum()), int(has.sum())


class AffordanceMetrics:
    """Accumulates :func:`class_counts` and :func:`grasp_point_hits` over batches."""

    def __init__(self, n_classes: int = 3, radius: int = 0):
        self.radius = radius
        self.correct = torch.zeros(n_classes, dtype=torch.long)
        self.total = torch.zeros(n_classes, dtype=torch.long)
        self.hits = self.counted = 0

    @torch.no_grad()
    def update(self, logits: torch.Tensor, target: torch.Tensor) -> None:
        c, t = class_counts(logits, target)
        self.correct += c.cpu()
        self.total += t.cpu()
        h, n = grasp_point_hits(logits, target, self.radius)
        self.hits += h
        self.counted += n

    def compute(self) -> dict[str, float]:
        """Per-class accuracy, their mean, overall labeled-pixel accuracy and grasp-point precision;
        NaN where nothing was counted (rather than a flattering 0 or 1)."""
        nan = float("nan")
        out = {f"acc_{name}": (c / t if t else nan) for name, c, t in
               zip(CLASS_NAMES, self.correct.tolist(), self.total.tolist())}
        present = [v for v in out.values() if v == v]
        out["acc_mean_class"] = sum(present) / len(present) if present else nan
        tot = int(self.total.sum())
        out["acc_pixels"] = int(self.correct.sum()) / tot if tot else nan
        out["grasp_point_precision"] = self.hits / self.counted if self.counted else nan
        return out
