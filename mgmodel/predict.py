"""``metagrasp predict``'s work: a checkpoint's best grasp and affordance maps for one image file."""

from __future__ import annotations

import math
import os
from dataclasses import replace

import cv2
import numpy as np
import torch

from mgdata.errors import DataError
from mgdata.files.outputs import claim_output

from mgmodel.checkpoint import load_model
from mgmodel.depth import pad_depth
from mgmodel.infer import draw_affordance, predict, prediction_grid, write_image
from mgmodel.loader import pad_image
from mgmodel.trainer.resources import check_inference_memory

__all__ = ["check_output", "load_depth", "load_image", "predict_file"]


def load_image(path: str):
    """An RGB uint8 image from a PNG/JPEG file (grey or 16-bit files are converted, alpha dropped)."""
    if not os.path.exists(path):
        raise DataError(f"{path}: no such image file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a folder; pass an image file (PNG or JPEG)")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: not a readable image (PNG or JPEG expected)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_depth(path: str) -> np.ndarray:
    """A depth image in metres, float32, 0 where the sensor gave no reading: a ``.npy`` of float metres
    (NaN and negatives read as no reading) or a 16-bit PNG of millimetres (as RGB-D drivers save it)."""
    if not os.path.isfile(path):
        raise DataError(f"{path}: no such depth file")
    if path.lower().endswith(".npy"):
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataError(f"{path}: not a readable .npy depth image ({e})") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise DataError(f"{path}: a .npy depth image must be an H×W float array of metres, got "
                            f"{depth.dtype} {depth.shape}")
        depth = depth.astype(np.float32)
        depth[~(np.isfinite(depth) & (depth > 0))] = 0
        return depth
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        raise DataError(f"{path}: not a depth image (a .npy of float metres, or a single-channel 16-bit PNG of "
                        f"millimetres)")
    return raw.astype(np.float32) / 1000


def check_output(out: str, inputs=(), force: bool = False) -> None:
    """Refuse, before any work, a picture ``out`` that is one of ``inputs``, exists (unless ``force``), is a
    folder, lies in a missing folder or has no image format (:func:`mgdata.files.outputs.claim_output`)."""
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise DataError(f"{out}: the folder {folder} does not exist")
    claim_output(out, inputs, force=force)
    if not cv2.haveImageWriter(out):
        raise DataError(f"{out}: no image format for this name; use a .png or .jpg file name")


def predict_file(image_path: str, checkpoint: str, out: str, grid: bool = False, size_mismatch: str = "refuse",
                 device: str = "auto", force: bool = False, tta: str = "none", depth: str | None = None) -> dict:
    """Load, check the size, predict, write the picture; the grasp in the original image's pixels.

    The trained size is the shards' image size the checkpoint records (the network's input may be
    larger: ``--image-size`` pads, and so does this, the same way). ``size_mismatch``: an image
    of another size is refused (default: the network's pixel scale is only right at the trained
    resolution), resized to the trained size (``resize``: the grasp pixel and angle are mapped
    back to the original image, the maps are drawn resized back), or run as it is (``native``:
    fully convolutional; right only when the mm per pixel is the same). ``out`` is checked
    (:func:`check_output`) before the model is loaded and written atomically; an image whose inference
    cannot fit in the free memory is refused before it runs. ``tta``: as :func:`mgmodel.infer.predict`.
    ``depth``: the depth image file (:func:`load_depth`) a checkpoint that sees depth needs, of the
    image's size; refused for a colour-only checkpoint, which would not read it.
    """
    image = load_image(image_path)
    depth_image = None if depth is None else load_depth(depth)
    if depth_image is not None and depth_image.shape != image.shape[:2]:
        raise DataError(f"{depth}: the depth image is {depth_image.shape[1]}x{depth_image.shape[0]}, the colour "
                        f"image {image.shape[1]}x{image.shape[0]}; they must be the same size")
    if device == "cuda" and not torch.cuda.is_available():
        raise DataError("device: cuda asked for, but torch sees no CUDA device; use --device cpu or auto")
    check_output(out, (image_path, checkpoint, *([depth] if depth is not None else [])), force)
    dev = "cuda" if device in ("auto", "cuda") and torch.cuda.is_available() else "cpu"
    model, ckpt = load_model(checkpoint, dev)
    seen = ckpt["model_config"].input
    if seen != "rgb" and depth_image is None:
        raise DataError(f"{checkpoint}: the network sees {seen!r} and needs the depth image; pass --depth FILE")
    if seen == "rgb" and depth_image is not None:
        raise DataError(f"{checkpoint}: the network sees colour only (input 'rgb') and would ignore --depth; "
                        f"leave it out, or use a checkpoint trained with --input rgbd or depth")
    size = ckpt["model_config"].input_size
    th, tw = (ckpt.get("data") or {}).get("image_size") or (size, size)
    h, w = image.shape[:2]
    sx = sy = 1.0
    top = left = 0
    net_image = image
    if (h, w) != (th, tw) and size_mismatch == "refuse":
        raise DataError(f"{image_path}: image is {w}x{h}, the network was trained on {tw}x{th} images; "
                        f"pass --size-mismatch resize (or native) to run anyway")
    if (h, w) != (th, tw) and size_mismatch == "resize":
        net_image = cv2.resize(image, (tw, th), interpolation=cv2.INTER_AREA)
        if depth_image is not None:  # nearest: a hole stays a hole, never blends into its neighbours
            depth_image = cv2.resize(depth_image, (tw, th), interpolation=cv2.INTER_NEAREST)
        sx, sy = w / tw, h / th
    if net_image.shape[:2] == (th, tw) and (th, tw) != (size, size):
        top, left = (size - th) // 2, (size - tw) // 2
        net_image = pad_image(net_image, size, (top, left))
        if depth_image is not None:
            depth_image = pad_depth(depth_image, size, (top, left))
    check_inference_memory(model, *net_image.shape[:2], torch.device(dev), tta=tta,
                           fix="pass --size-mismatch resize or give a smaller image")
    pred = predict(model, net_image, return_maps=True, tta=tta, depth=depth_image)
    nh, nw = net_image.shape[:2] if (top, left) == (0, 0) else (th, tw)
    if (top, left) != (0, 0):  # the best grasp inside the camera's image, not on the padding
        g = pred.maps[:, 0, top:top + nh, left:left + nw]
        k, vv, uu = np.unravel_index(int(np.argmax(g)), g.shape)
        pred = replace(pred, u=int(uu) + left, v=int(vv) + top, angle_index=int(k),
                       angle=float(k * 2 * math.pi / len(pred.maps)), score=float(g[k, vv, uu]))
    u = int(min(w - 1, max(0, round((pred.u - left + 0.5) * sx - 0.5))))
    v = int(min(h - 1, max(0, round((pred.v - top + 0.5) * sy - 0.5))))
    angle = math.atan2(math.sin(pred.angle) * sy, math.cos(pred.angle) * sx) % (2 * math.pi)
    if grid:
        picture = prediction_grid(net_image, pred)
    else:
        maps = pred.maps[pred.angle_index][:, top:top + nh, left:left + nw]
        if maps.shape[1:] != (h, w):
            maps = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in maps])
        picture = _side_by_side(image, maps, (u, v, angle),
                                f"u={u} v={v} k={pred.angle_index} ({math.degrees(angle):.1f} deg) p={pred.score:.3f}")
    write_image(out, picture)
    return {"u": u, "v": v, "angle_index": pred.angle_index, "angle_deg": math.degrees(angle), "score": pred.score,
            "image_size": [w, h], "network_size": [size, size], "resized": (sx, sy) != (1.0, 1.0)}


def _side_by_side(image, maps, grasp, caption: str, min_side: int = 224):
    """The input and its affordance maps (paper colours, grasp drawn) side by side, enlarged
    (nearest) to at least ``min_side`` px so a 64² image stays legible, with a caption strip."""
    f = max(1, math.ceil(min_side / min(image.shape[:2])))
    big = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST)
    big_maps = np.stack([cv2.resize(m, None, fx=f, fy=f, interpolation=cv2.INTER_NEAREST) for m in maps])
    u, v, angle = grasp
    overlay = draw_affordance(big, big_maps, (u * f + (f - 1) // 2, v * f + (f - 1) // 2, angle))
    h, w = big.shape[:2]
    out = np.full((h + 22, 2 * w + 4, 3), 255, np.uint8)
    out[:h, :w], out[:h, w + 4:] = big, overlay
    cv2.putText(out, caption, (4, h + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return out
