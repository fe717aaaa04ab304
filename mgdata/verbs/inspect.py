"""Dataset statistics and contact sheets: what a person checks before training on a dataset."""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field


import cv2
import numpy as np

from mgdata.episode.records import Episode

__all__ = ["GREEN", "RED", "Stats", "contact_sheet", "draw_grasp", "pixels_per_metre", "tile"]

GREEN, RED = (40, 200, 40), (220, 40, 40)


@dataclass
class Stats:
    """Running totals over episodes, filled one :meth:`add` at a time (a dataset never has to fit in memory)."""

    episodes: int = 0
    positives: int = 0
    image_sizes: collections.Counter = field(default_factory=collections.Counter)
    per_object: dict[str, list[int]] = field(default_factory=lambda: collections.defaultdict(lambda: [0, 0]))
    reasons: collections.Counter = field(default_factory=collections.Counter)
    collectors: collections.Counter = field(default_factory=collections.Counter)
    sensors: collections.Counter = field(default_factory=collections.Counter)  # the camera presets recorded
    ids: set[int] = field(default_factory=set)
    duplicate_ids: int = 0

    def add(self, ep: Episode) -> None:
        self.episodes += 1
        self.positives += ep.label
        self.image_sizes[(ep.camera.width, ep.camera.height)] += 1
        self.per_object[ep.objects[0].id][1 - ep.label] += 1
        self.reasons[ep.grasp.reason] += 1
        self.collectors[ep.collector] += 1
        self.sensors[ep.sensor["name"] + (" with depth" if ep.depth is not None else "")] += 1
        if ep.episode_id in self.ids:
            self.duplicate_ids += 1
        self.ids.add(ep.episode_id)

    @property
    def negatives(self) -> int:
        return self.episodes - self.positives

    def as_dict(self) -> dict:
        return {
            "episodes": self.episodes, "positives": self.positives, "negatives": self.negatives,
            "image_sizes": {f"{w}x{h}": n for (w, h), n in self.image_sizes.items()},
            "collectors": dict(self.collectors), "sensors": dict(self.sensors), "reasons": dict(self.reasons),
            "duplicate_ids": self.duplicate_ids,
            "per_object": {k: {"positives": p, "negatives": n} for k, (p, n) in sorted(self.per_object.items())},
        }

    def report(self) -> str:
        share = self.positives / self.episodes if self.episodes else 0.0
        sizes = ", ".join(f"{w}x{h} ({n})" for (w, h), n in self.image_sizes.items()) or "-"
        lines = [
            f"episodes      {self.episodes}",
            f"positives     {self.positives} ({share:.1%})",
            f"negatives     {self.negatives}",
            f"image size    {sizes}",
            f"collectors    {', '.join(f'{k} ({v})' for k, v in self.collectors.items()) or '-'}",
            f"sensors       {', '.join(f'{k} ({v})' for k, v in self.sensors.items()) or '-'}",
            f"reasons       {', '.join(f'{k} ({v})' for k, v in self.reasons.most_common()) or '-'}",
            f"objects       {len(self.per_object)}",
        ]
        if self.duplicate_ids:
            lines.append(f"DUPLICATE ids {self.duplicate_ids}")
        width = max((len(k) for k in self.per_object), default=6)
        lines.append(f"  {'object':<{width}}  pos  neg")
        for k, (p, n) in sorted(self.per_object.items()):
            lines.append(f"  {k:<{width}}  {p:>3}  {n:>3}")
        return "\n".join(lines)


def draw_grasp(rgb: np.ndarray, u: int, v: int, angle: float, label: int, half_width: float = 12.0) -> np.ndarray:
    """The grasp as the paper draws it: closing line through the centre, coloured by outcome."""
    img = np.ascontiguousarray(rgb).copy()
    dx, dy = math.cos(angle) * half_width, math.sin(angle) * half_width
    color = GREEN if label else RED
    p1 = (int(round(u - dx)), int(round(v - dy)))
    p2 = (int(round(u + dx)), int(round(v + dy)))
    cv2.line(img, p1, p2, color, 2, cv2.LINE_AA)
    for p in (p1, p2):
        cv2.circle(img, p, 2, color, -1, cv2.LINE_AA)
    cv2.circle(img, (int(u), int(v)), 3, (250, 220, 0), -1, cv2.LINE_AA)
    return img


def pixels_per_metre(ep: Episode) -> float:
    """Scale on the table plane, from the top-down camera's focal length and height."""
    height = float(ep.camera.world_T_camera[2, 3])
    return float(ep.camera.K[0, 0]) / height if height > 0 else ep.camera.width / ep.workspace_size


def tile(ep: Episode, with_mask: bool = True, window: int = 112, opening: float = 0.085, cell: int = 160) -> np.ndarray:
    """One ``cell``² cell of a contact sheet: a window around the grasp of the training sample,
    with the open fingers' span drawn to scale, the mask outline and a two-line caption (drawn at
    the cell's size, so it stays legible and inside the cell)."""
    s = ep.sample() if ep.trainable else ep.sample_pre()
    img = draw_grasp(s.rgb, s.u, s.v, s.angle, s.label, half_width=opening / 2 * pixels_per_metre(ep))
    if with_mask:
        contours, _ = cv2.findContours(s.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, (255, 255, 255), 1)
    h, w = img.shape[:2]
    if window < min(h, w):
        x0 = int(np.clip(s.u - window // 2, 0, w - window))
        y0 = int(np.clip(s.v - window // 2, 0, h - window))
        img = np.ascontiguousarray(img[y0:y0 + window, x0:x0 + window])
    img = cv2.resize(img, (cell, cell), interpolation=cv2.INTER_LINEAR)
    lines = (f"#{ep.episode_id} {'ok' if s.label else ep.grasp.reason}", ep.objects[0].id)
    for k, text in enumerate(lines):
        while len(text) > 1 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.38, 1)[0][0] > cell - 6:
            text = text[:-1]  # Hershey fonts have no ellipsis: cut to the cell
        y = 13 + 13 * k
        cv2.putText(img, text, (3, y), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 2, cv2.LINE_AA)
        cv2.putText(img, text, (3, y), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def contact_sheet(episodes: list[Episode], columns: int = 8, cell: int = 160) -> np.ndarray:
    """RGB grid of the episodes' training samples, grasp drawn (green success, red failure)."""
    if not episodes:
        return np.full((cell, cell, 3), 255, np.uint8)
    rows = math.ceil(len(episodes) / columns)
    sheet = np.full((rows * cell, columns * cell, 3), 255, np.uint8)
    for k, ep in enumerate(episodes):
        img = tile(ep, cell=cell)
        r, c = divmod(k, columns)
        sheet[r * cell:(r + 1) * cell, c * cell:(c + 1) * cell] = img
    return sheet
