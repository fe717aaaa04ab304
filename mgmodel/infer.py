"""16-rotation inference (paper eq. 1–2, §III-D) and affordance pictures.

Sign convention, shared with :mod:`mgdata.episode.labels`: image coordinates x right, y down; a grasp of
angle θ closes along (cos θ, sin θ), θ measured from +x towards +y (clockwise on screen). The
network only sees horizontal grasps, so for orientation k (θ_k = k·π/8) the input is rotated by
−θ_k, which turns direction θ_k onto +x; that is ``cv2.getRotationMatrix2D(c, +degrees(θ_k))``,
the same turn the data pipeline gives a training sample of angle θ_k. Concretely the rotated
image is ``I_k(q) = I(c + R(θ_k)(q − c))`` about the image centre c = ((W−1)/2, (H−1)/2), and
the output maps are turned back with R(−θ_k), so ``maps[k]`` is in the input frame and its
graspable channel at (v, u) scores "grasp at pixel (u, v), closing along θ_k".

With ``tta="flip"`` every rotated image also goes through upside down (flipped along its rows,
which keeps the closing direction horizontal) and the two softmax maps are averaged, flipped
back: the flip the training augmentation applies, used at inference to steady the argmax against
isolated spurious peaks (measured on the KIT scans: docs/DESIGN.md §6, README Evaluation).

A network that sees depth (``config.input`` "rgbd" or "depth", :mod:`mgmodel.depth`) takes the raw
depth image beside the colour one (metres, 0 where the sensor gave no reading): it goes through
:func:`mgmodel.depth.height_image`, the preprocessing the loader applies in training, then turns
with the colour, the area rotated in at height 0 (the table).

All 16 orientations go through the network as one batch; rotation uses ``affine_grid`` +
``grid_sample`` on that batch (bilinear), on whatever device the model is on. Area rotated in
from outside the image is filled with the table grey, as in training; input-frame pixels that the
orientation k never saw (its corners) get maps of 0 in every channel, so they are never chosen.
A network with ``edge_px`` (MAG: its 1/8-resolution cell) also gets maps of 0 within that many
px of the edge of the image and of each rotated input, where its coarse maps come from padding;
the official MAG release masks the same band before it picks (``visualize.m``, ``validMask``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mgdata.errors import DataError
from mgdata.files.atomic import write_png
from mgdata.episode.labels import TABLE_GREY
from mgdata.episode.records import N_ANGLES

from mgmodel.choices import TTA
from mgmodel.depth import compose, height_image
from mgmodel.inputs import INPUT_LAYOUTS

GREEN, RED, BLUE = (0, 255, 0), (255, 0, 0), (0, 0, 255)  # RGB: graspable, ungraspable, background


@dataclass
class Prediction:
    """The best grasp: pixel (u, v) = (column, row) in the input image, closing along
    ``angle`` = ``angle_index``·2π/n; ``score`` its graspable probability; ``maps`` (n, 3, H, W)
    float32 probabilities in the input frame, or None when not asked for."""

    u: int
    v: int
    angle_index: int
    angle: float
    score: float
    maps: np.ndarray | None


def angles_for(n_angles: int = N_ANGLES) -> np.ndarray:
    return np.arange(n_angles) * (2 * math.pi / n_angles)


def _theta(angles: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``affine_grid`` matrices sampling at c + R(a)(q − c), in its normalised coordinates.

    Pixel offsets from the centre are diag(W/2, H/2) times normalised ones (align_corners=False),
    so the pixel-space rotation R becomes D⁻¹ R D; for square images that is R itself.
    """
    c, s = torch.cos(angles), torch.sin(angles)
    theta = torch.zeros(len(angles), 2, 3, dtype=angles.dtype, device=angles.device)
    theta[:, 0, 0] = c
    theta[:, 0, 1] = -s * (h / w)
    theta[:, 1, 0] = s * (w / h)
    theta[:, 1, 1] = c
    return theta


def rotate(x: torch.Tensor, angles: torch.Tensor, fill: torch.Tensor | float | None = None) -> torch.Tensor:
    """Sample each x[i] at c + R(angles[i])(q − c): a direction at angles[i] ends up along +x.

    ``fill`` (broadcastable to (C, 1, 1)) is the value of area coming from outside the image; it
    is exact under bilinear interpolation because grid_sample's zero padding is applied to x − fill.
    """
    b, _, h, w = x.shape
    grid = F.affine_grid(_theta(angles.to(x.dtype), h, w), [b, 1, h, w], align_corners=False)
    if fill is None:
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    fill = torch.as_tensor(fill, dtype=x.dtype, device=x.device).reshape(-1, 1, 1)
    return F.grid_sample(x - fill, grid, mode="bilinear", padding_mode="zeros", align_corners=False) + fill


@lru_cache(maxsize=8)
def _grid(n_angles: int, h: int, w: int, device: str, back: bool) -> torch.Tensor:
    """The sampling grid of the n orientations (or of their inverses), computed once per size.
    Made outside inference mode, so the cached tensor is usable from ordinary code too."""
    with torch.inference_mode(False):
        angles = torch.as_tensor(angles_for(n_angles), dtype=torch.float32, device=device)
        theta = _theta(-angles if back else angles, h, w)
        return F.affine_grid(theta, [n_angles, 1, h, w], align_corners=False)


@lru_cache(maxsize=8)
def _inside(n_angles: int, h: int, w: int, edge: int, device: str) -> torch.Tensor:
    """(n, 1, H, W) 1 where a pixel lies at least ``edge`` px inside both the input image and the
    orientation's rotated input, else 0: a coarse network's maps there come from its padding."""
    with torch.inference_mode(False):
        band = torch.zeros(n_angles, 1, h, w, device=device)
        band[..., edge:h - edge, edge:w - edge] = 1
        seen = F.grid_sample(band, _grid(n_angles, h, w, device, True), align_corners=False) > 0.999
        return (seen & (band > 0)).float()


def image_tensor(image: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """H×W×3 uint8 RGB → (1, 3, H, W) float in [0, 1], the networks' input."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        raise ValueError(f"image: expected an H×W×3 uint8 array, got {getattr(image, 'dtype', type(image))} "
                         f"{getattr(image, 'shape', '')}")
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    return t.permute(2, 0, 1).unsqueeze(0).float().div_(255)


def network_input(image: np.ndarray, depth: np.ndarray | None, input: str = "rgb",
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """(1, C, H, W): the colour image in [0, 1] and/or the heights of the raw ``depth`` (m), as ``input`` says."""
    if input != "rgb":
        if depth is None:
            raise DataError(f"the network sees {input!r} and needs the depth image; none was given")
        if np.shape(depth) != image.shape[:2]:
            raise DataError(f"depth: a {np.shape(depth)} image beside a {image.shape[:2]} colour image; "
                            f"they must be the same size")
    rgb = image_tensor(image, device)
    heights = None if input == "rgb" else torch.from_numpy(height_image(depth)).to(device).unsqueeze(0)
    return compose(rgb, heights, input)


def rotated_batch(image: np.ndarray, n_angles: int = N_ANGLES, device: torch.device | str = "cpu",
                  fill=TABLE_GREY, depth: np.ndarray | None = None, input: str = "rgb") -> torch.Tensor:
    """The n network inputs of one image, (n, C, H, W): :func:`network_input` of ``image`` (and ``depth``)
    turned by −k·2π/n for orientation k; the area rotated in is the table (``fill``: its 0–255 colour,
    None black; height 0; :class:`mgmodel.inputs.InputLayout`)."""
    x = network_input(image, depth, input, device)
    grid = _grid(n_angles, x.shape[2], x.shape[3], str(x.device), False)
    f = torch.tensor(INPUT_LAYOUTS[input].fill(fill), dtype=torch.float32, device=x.device).view(1, -1, 1, 1)
    return F.grid_sample((x - f).expand(n_angles, -1, -1, -1), grid, align_corners=False).add_(f)


def _device(model: torch.nn.Module) -> torch.device:
    p = next(model.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


@torch.inference_mode()
def predict(model: torch.nn.Module, image: np.ndarray, n_angles: int = N_ANGLES, return_maps: bool = True,
            batch_size: int | None = None, fill=TABLE_GREY, exclude: np.ndarray | None = None,
            tta: str = "none", depth: np.ndarray | None = None) -> Prediction:
    """Best grasp over n orientations and all pixels (paper eq. 1), one forward of n images.

    ``batch_size`` splits the n rotations into several forwards (memory); None = one batch.
    With ``return_maps=False`` only the graspable channel is turned back, and ``maps`` is None.
    ``exclude``, a bool (n, H, W) array, marks grasps that may not be chosen (a policy's memory of
    grasps that just failed); when it excludes everything the plain best grasp is returned.
    ``tta``: "none" or "flip" (module docstring; twice the forwards). ``depth``: the raw depth image
    (m, 0 = no reading) a network that sees depth needs; a colour-only network leaves it unread.
    The model runs in eval mode (batch norm on running statistics) and gets its mode back after.
    """
    if tta not in TTA:
        raise ValueError(f"tta: {tta!r} is not one of {', '.join(TTA)}")
    was_training = model.training
    model.eval()
    try:
        device = _device(model)
        x = rotated_batch(image, n_angles, device, fill, depth,
                          getattr(getattr(model, "config", None), "input", "rgb"))
        step = batch_size or n_angles

        def maps(inputs: torch.Tensor) -> torch.Tensor:
            logits = model(inputs) if step >= n_angles else \
                torch.cat([model(inputs[i:i + step]) for i in range(0, n_angles, step)])
            return torch.softmax(logits.float(), dim=1)

        probs = maps(x)
        if tta == "flip":
            probs = probs.add_(maps(x.flip(2)).flip(2)).mul_(0.5)
        grid = _grid(n_angles, x.shape[2], x.shape[3], str(x.device), True)
        back = F.grid_sample(probs if return_maps else probs[:, :1], grid, align_corners=False)
        edge = getattr(model, "edge_px", 0)
        if edge:
            back = back * _inside(n_angles, x.shape[2], x.shape[3], edge, str(x.device))
        g = back[:, 0]
        if exclude is not None:
            if exclude.shape != tuple(g.shape):
                raise ValueError(f"exclude: expected a {tuple(g.shape)} bool array, got {exclude.shape}")
            if not exclude.all():
                g = g.masked_fill(torch.from_numpy(np.ascontiguousarray(exclude, bool)).to(g.device), -1.0)
        best = int(torch.argmax(g))
        h, w = g.shape[-2:]
        k, v, u = best // (h * w), (best // w) % h, best % w
        return Prediction(u=u, v=v, angle_index=k, angle=float(angles_for(n_angles)[k]), score=float(back[k, 0, v, u]),
                          maps=back.cpu().numpy() if return_maps else None)
    finally:
        model.train(was_training)


def _grasp_uva(grasp) -> tuple[int, int, float]:
    if isinstance(grasp, Prediction):
        return grasp.u, grasp.v, grasp.angle
    u, v, angle = grasp
    return int(u), int(v), float(angle)


def draw_affordance(image: np.ndarray, maps_k: np.ndarray, grasp=None, alpha: float = 0.55,
                    length_px: int | None = None) -> np.ndarray:
    """The paper's picture: green graspable, red ungraspable, blue background over the image,
    plus the grasp (a :class:`Prediction` or (u, v, angle)) as its closing line and centre.

    ``length_px`` is the drawn closing line (default H/6; the gripper's opening in pixels is the
    honest choice when known: 85 mm at 2 mm/px is 42 px). Returns H×W×3 uint8 RGB.
    """
    if maps_k.ndim != 3 or maps_k.shape[0] != 3 or maps_k.shape[1:] != image.shape[:2]:
        raise ValueError(f"maps_k: expected (3, {image.shape[0]}, {image.shape[1]}), got {maps_k.shape}")
    colours = np.array([GREEN, RED, BLUE], np.float32)
    overlay = np.einsum("chw,cd->hwd", np.clip(maps_k, 0, 1).astype(np.float32), colours)
    out = np.clip((1 - alpha) * image.astype(np.float32) + alpha * overlay, 0, 255).astype(np.uint8)
    if grasp is not None:
        u, v, angle = _grasp_uva(grasp)
        half = (length_px or max(8, image.shape[0] // 6)) / 2
        du, dv = half * math.cos(angle), half * math.sin(angle)
        p1 = (int(round(u - du)), int(round(v - dv)))
        p2 = (int(round(u + du)), int(round(v + dv)))
        cv2.line(out, p1, p2, (0, 0, 0), 4, cv2.LINE_AA)
        cv2.line(out, p1, p2, (255, 255, 0), 2, cv2.LINE_AA)
        cv2.circle(out, (u, v), 4, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(out, (u, v), 2, (255, 255, 255), -1, cv2.LINE_AA)
    return out


def prediction_grid(image: np.ndarray, pred: Prediction, cols: int = 4, length_px: int | None = None) -> np.ndarray:
    """All n maps as tiles, each with its own best grasp; the chosen orientation framed in yellow."""
    if pred.maps is None:
        raise ValueError("prediction has no maps: call predict(..., return_maps=True)")
    n = len(pred.maps)
    h, w = image.shape[:2]
    rows = -(-n // cols)
    grid = np.full((rows * (h + 4), cols * (w + 4), 3), 255, np.uint8)
    for k in range(n):
        g = pred.maps[k, 0]
        v, u = np.unravel_index(int(np.argmax(g)), g.shape)
        tile = draw_affordance(image, pred.maps[k], (u, v, k * 2 * math.pi / n), length_px=length_px)
        text = f"k={k} {math.degrees(k * 2 * math.pi / n):.1f} p={g[v, u]:.2f}"
        cv2.putText(tile, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        r, c = divmod(k, cols)
        y0, x0 = r * (h + 4), c * (w + 4)
        if k == pred.angle_index:
            grid[y0:y0 + h + 4, x0:x0 + w + 4] = (255, 220, 0)
        grid[y0 + 2:y0 + 2 + h, x0 + 2:x0 + 2 + w] = tile
    return grid


def write_image(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB picture atomically (:func:`mgdata.files.atomic.write_png`: the format from the extension)."""
    path = Path(path)
    if not cv2.haveImageWriter(str(path)):
        raise DataError(f"{path}: no image format for this name; use a .png or .jpg file name")
    write_png(path, rgb)
    return path


def save_prediction_grid(path: str | Path, image: np.ndarray, pred: Prediction, cols: int = 4,
                         length_px: int | None = None) -> Path:
    """Write :func:`prediction_grid` as a PNG (what ``metagrasp predict`` shows the user)."""
    return write_image(path, prediction_grid(image, pred, cols, length_px))
