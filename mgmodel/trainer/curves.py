"""``curves.png``: a run's ``metrics.jsonl`` drawn as loss, per-class accuracy and grasp-point precision."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from mgdata.files.atomic import atomic_path

__all__ = ["write_curves"]


def write_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Loss (per step and smoothed, train and validation), per-class accuracy and grasp-point
    precision (aligned and 16-rotation) against the step, as one PNG."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    train, val = [], []
    for line in Path(metrics_path).read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        (train if rec.get("kind") == "train" else val).append(rec)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    if train:
        s = np.array([r["step"] for r in train])
        y = np.array([r["loss"] for r in train])
        ax.plot(s, y, lw=0.5, alpha=0.35, color="C0", label="train (per step)")
        k = max(1, len(y) // 50)
        if k > 1:
            ax.plot(s[k - 1:], np.convolve(y, np.ones(k) / k, "valid"), color="C0", label=f"train (mean of {k})")
    if val:
        ax.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", color="C3", label="validation")
    ax.set(xlabel="step", ylabel="loss", title="loss", yscale="log" if train and min(y) > 0 else "linear")
    ax.legend(fontsize=8)
    steps = [r["step"] for r in val]
    for name, colour in (("graspable", "g"), ("ungraspable", "r"), ("background", "b")):
        axes[1].plot(steps, [r.get(f"acc_{name}") for r in val], "o-", color=colour, label=name)
    axes[1].set(xlabel="step", ylabel="pixel accuracy", title="held-out objects: per-class accuracy",
                ylim=(-0.02, 1.02))
    axes[1].legend(fontsize=8)
    prefixes = ("grasp_point_precision", "rot_point", "rot_precision")
    keys = [k for k in (val[-1] if val else {}) if k.startswith(prefixes)]
    for key in keys:
        axes[2].plot(steps, [r.get(key) for r in val], "o-", label=key)
    axes[2].set(xlabel="step", ylabel="fraction of positive samples", title="held-out objects: grasp point",
                ylim=(-0.02, 1.02))
    if keys:
        axes[2].legend(fontsize=7)
    for a in axes:
        a.grid(alpha=0.3)
    fig.tight_layout()
    png_path = Path(png_path)
    try:
        with atomic_path(png_path) as tmp:
            fig.savefig(tmp, dpi=90)
    finally:
        plt.close(fig)
    return png_path
