"""What an evaluation measures, on the held-out objects (``split_by_object``: no object of a
validation sample is in any training sample):

- on the aligned label maps (each validation sample rotated so its grasp closes along +x, the
  way the network is trained, no augmentation): ``val_loss`` (the training loss), per-class
  pixel accuracy (``acc_graspable`` … over labeled pixels), and ``grasp_point_precision``: over
  the positive samples, the fraction whose most graspable pixel lies on the 7-pixel positive
  segment. The angle is implicit here: only the labeled orientation is scored, so this asks
  "is the best pixel at the right angle a right pixel?". ``grasp_point_precision_r{R}`` allows R px;
- the real thing, full 16-rotation inference (:func:`mgmodel.infer.predict`) on the first
  ``predict_episodes`` positive validation samples (unrotated image, as a robot sees it; fixed
  per seed): ``rot_point_r{R}``, the fraction whose chosen (u, v) lies within R px (Euclidean) of
  the labeled positive segment (the 7 grasp centres through the labeled (u, v), orthogonal to the
  closing direction), and ``rot_precision_r{R}``, the fraction where also the chosen angle bin
  k matches the label's bin modulo 8 (k and k+8 are the same parallel-jaw grasp with the fingers
  swapped); ``rot_precision_exact_r{R}`` requires k itself.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import DataLoader

from mgmodel.infer import predict
from mgmodel.loader import TrainingData
from mgmodel.loss import CLIP, affordance_loss
from mgmodel.metrics import AffordanceMetrics, grasp_point_hits
from mgmodel.trainer.config import TrainConfig
from mgmodel.trainer.distributed import seeded_generator

__all__ = ["better", "evaluate", "grasp_score", "rotation_check", "run_loss", "segment_distance"]


def run_loss(model: torch.nn.Module, logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
             cfg: TrainConfig) -> torch.Tensor:
    """The model's loss (its class_scale: MAG's background switch) with the run's reduction and clip."""
    return affordance_loss(logits, target, weight, model.config.class_scale, cfg.reduction, CLIP if cfg.clip else None)


def better(metrics: dict, best: dict | None, key: str) -> bool:
    """Higher grasp-point precision within R px wins (the exact pixel is too noisy a criterion
    for a 1-px-wide segment), ties broken by the lower validation loss."""
    def score(value, val_loss):
        return (value if value == value else -1.0, -val_loss)
    return best is None or score(metrics[key], metrics["val_loss"]) > score(best.get("value", -1.0), best["val_loss"])


@torch.no_grad()
def evaluate(model: torch.nn.Module, data: TrainingData, cfg: TrainConfig, device: torch.device,
             amp: torch.dtype | None = None) -> dict:
    """Validation loss, per-class accuracy and grasp-point precision (module docstring)."""
    was = model.training
    model.eval()
    meter = AffordanceMetrics()
    hits_r = counted_r = 0
    loss_sum, n = 0.0, 0
    loader = DataLoader(data.val, batch_size=None, num_workers=cfg.workers, generator=seeded_generator(cfg.seed, 1))
    try:
        for items in loader:
            x, target, weight = data.batch_to(items, device)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                logits = model(x)
            logits = logits.float()
            loss_sum += float(run_loss(model, logits, target, weight, cfg)) * len(x)
            n += len(x)
            meter.update(logits, target)
            h, c = grasp_point_hits(logits, target, cfg.radius)
            hits_r, counted_r = hits_r + h, counted_r + c
        out = {"val_loss": loss_sum / n if n else float("nan"), **meter.compute(),
               f"grasp_point_precision_r{cfg.radius}": hits_r / counted_r if counted_r else float("nan"),
               "val_items": n, "val_positives": counted_r}
        inputs = data.predict_inputs(cfg.predict_episodes, cfg.seed)
        out.update(rotation_check(model, [s for s, _ in inputs], cfg.radius, depths=[d for _, d in inputs]))
    finally:
        model.train(was)
    return out


def segment_distance(u: float, v: float, cu: float, cv: float, angle: float, half: int = 3) -> float:
    """Euclidean distance from (u, v) to the labeled segment: the 2·half+1 grasp centres through
    (cu, cv), orthogonal to the closing direction (cos angle, sin angle)."""
    du, dv = -math.sin(angle), math.cos(angle)
    t = max(-half, min(half, (u - cu) * du + (v - cv) * dv))
    return math.hypot(u - (cu + t * du), v - (cv + t * dv))


def grasp_score(u: int, v: int, k: int, sample, radius: int = 3, half: int = 3,
                n_angles: int = 16) -> tuple[bool, bool, bool]:
    """A predicted grasp (u, v, bin k) against a positive sample's label: (within ``radius`` px of
    its segment, and also the same bin modulo n/2, and also the very same bin)."""
    k_true = int(round(sample.angle / (2 * math.pi / n_angles))) % n_angles
    near = segment_distance(u, v, sample.u, sample.v, sample.angle, half) <= radius
    return near, near and (k - k_true) % (n_angles // 2) == 0, near and k == k_true


def rotation_check(model: torch.nn.Module, samples: list, radius: int = 3, half: int = 3,
                   n_angles: int = 16, depths: list | None = None) -> dict:
    """16-rotation inference on positive samples (``TrainingSample``, label 1, unrotated); ``depths``:
    each sample's raw depth, for a network that sees depth."""
    depths = depths or [None] * len(samples)
    scores = np.array([grasp_score(p.u, p.v, p.angle_index, s, radius, half, n_angles)
                       for s, d in zip(samples, depths)
                       for p in [predict(model, s.rgb, n_angles=n_angles, return_maps=False, depth=d)]],
                      bool).reshape(-1, 3)
    rates = scores.mean(0) if len(scores) else [float("nan")] * 3
    return {f"rot_point_r{radius}": float(rates[0]), f"rot_precision_r{radius}": float(rates[1]),
            f"rot_precision_exact_r{radius}": float(rates[2]), "rot_samples": len(samples)}
