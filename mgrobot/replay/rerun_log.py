"""What every Rerun recording of this toolkit shares: opening it, and one episode's 2D view.

An episode sits at one step of the ``episode`` timeline: pre/post images, their masks as
segmentation images, the grasp (closing line at the open fingers' span, to scale, and its centre)
coloured by outcome as the contact sheet draws it, and the label. :func:`episode_views` lays
those out (each stage's image with its mask and grasp in one 2D view); every recording is opened
with its blueprint, so a saved .rrd opens on the same layout as the live viewer.
:func:`log_episodes` logs a batch of episodes as columns, the same values in far fewer chunks.

A recording saved to a file is written under a temporary name in its folder and renamed once
Rerun has flushed it (:func:`recording`), so a failure (a full disk, a folder in the way) is one
line and leaves no partial .rrd. A recording has one sink: that file, a viewer's gRPC URL
(``--connect``, ``--serve``), or a viewer spawned for it.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mgdata.files.atomic import atomic_path
from mgdata.errors import DataError
from mgdata.verbs.inspect import GREEN, RED, pixels_per_metre
from mgdata.episode.records import Episode

from mgrobot.sim.constants import MAX_OPENING

__all__ = ["CENTRE_COLOUR", "OBJECT_CLASS", "close_recording", "depth_image", "episode_views", "grasp_line",
           "log_episode", "log_episodes", "mask_classes", "open_recording", "recording"]

OBJECT_CLASS = 1
CENTRE_COLOUR = (250, 220, 0)


def grasp_line(ep: Episode, half: float) -> np.ndarray:
    """The grasp's closing line in pixels: ``half`` each side of its centre along its angle."""
    g = ep.grasp
    d = np.array([math.cos(g.angle), math.sin(g.angle)]) * half
    c = np.array([g.u, g.v], float)
    return np.stack([c - d, c + d])


def log_episode(rec: rr.RecordingStream, ep: Episode, step: int, prefix: str = "") -> None:
    """One episode at ``step`` of the ``episode`` timeline (2D: images, masks, grasp, label)."""
    rec.set_time("episode", sequence=step)
    color = GREEN if ep.grasp.success else RED
    line = grasp_line(ep, MAX_OPENING / 2 * pixels_per_metre(ep))
    for stage, rgb, mask in (("pre", ep.pre_rgb, ep.pre_mask), ("post", ep.post_rgb, ep.post_mask)):
        rec.log(f"{prefix}{stage}/rgb", rr.Image(rgb))
        rec.log(f"{prefix}{stage}/rgb/mask", rr.SegmentationImage(mask.astype(np.uint8) * OBJECT_CLASS))
        rec.log(f"{prefix}{stage}/rgb/grasp", rr.LineStrips2D([line], colors=[color], radii=1.0))
        rec.log(f"{prefix}{stage}/rgb/centre", rr.Points2D([[ep.grasp.u, ep.grasp.v]], colors=[CENTRE_COLOUR],
                                                           radii=2.0))
    for stage, depth in (("pre", ep.depth), ("post", ep.post_depth)):
        if depth is not None:
            rec.log(f"{prefix}{stage}/depth", depth_image(depth))
    rec.log(f"{prefix}episode", rr.AnyValues(**_record(ep)))
    rec.log(f"{prefix}episode/summary", rr.TextDocument(_summary(ep)))


def depth_image(depth: np.ndarray) -> rr.DepthImage:
    """A sensor depth image (metres, 0 where the sensor returned nothing), its colour range set to the
    valid pixels: ranged from 0, the few centimetres between table and object would be one colour."""
    valid = depth[depth > 0]
    if not valid.size:
        return rr.DepthImage(depth, meter=1.0)
    lo, hi = np.percentile(valid, [0.5, 99.5])
    return rr.DepthImage(depth, meter=1.0, depth_range=(float(lo), float(max(hi, lo + 1e-3))))


def _record(ep: Episode) -> dict:
    g = ep.grasp
    return dict(episode_id=ep.episode_id, label=ep.label, object_id=ep.objects[0].id, reason=g.reason,
                angle_index=g.angle_index, collector=ep.collector, shard=ep.shard)


def _summary(ep: Episode) -> str:
    g = ep.grasp
    return (f"episode {ep.episode_id} · {ep.objects[0].id} · {'success' if g.success else g.reason} · "
            f"pixel ({g.u}, {g.v}) · angle {math.degrees(g.angle):.1f}° (bin {g.angle_index}) · "
            f"width {g.width * 1000:.1f} mm")


def _image_format(image: np.ndarray) -> rr.components.ImageFormat:
    h, w = image.shape[:2]
    return rr.components.ImageFormat(width=w, height=h, color_model="RGB" if image.ndim == 3 else None,
                                     channel_datatype="U8")


def log_episodes(rec: rr.RecordingStream, episodes: list[Episode], start: int) -> None:
    """Episodes at steps ``start``, ``start + 1``, …: what :func:`log_episode` logs, as one column
    per entity (``rr.send_columns``), about five times faster than a row per episode. Episodes whose
    images differ in size go row by row."""
    n = len(episodes)
    if not n:
        return
    if len({(e.pre_rgb.shape, e.post_rgb.shape) for e in episodes}) > 1:
        for k, ep in enumerate(episodes):
            log_episode(rec, ep, start + k)
        return
    index = [rr.TimeColumn("episode", sequence=np.arange(start, start + n))]
    lines = np.stack([grasp_line(e, MAX_OPENING / 2 * pixels_per_metre(e)) for e in episodes])
    colors = [GREEN if e.grasp.success else RED for e in episodes]
    centres = [[e.grasp.u, e.grasp.v] for e in episodes]
    for stage in ("pre", "post"):
        rgb = np.stack([getattr(e, f"{stage}_rgb") for e in episodes]).astype(np.uint8)
        mask = np.stack([getattr(e, f"{stage}_mask") for e in episodes]).astype(np.uint8) * OBJECT_CLASS
        rec.send_columns(f"{stage}/rgb", index, rr.Image.columns(
            buffer=rgb.reshape(n, -1), format=[_image_format(rgb[0])] * n))
        rec.send_columns(f"{stage}/rgb/mask", index, rr.SegmentationImage.columns(
            buffer=mask.reshape(n, -1), format=[_image_format(mask[0])] * n))
        rec.send_columns(f"{stage}/rgb/grasp", index, rr.LineStrips2D.columns(
            strips=lines, colors=colors, radii=[1.0] * n))
        rec.send_columns(f"{stage}/rgb/centre", index, rr.Points2D.columns(
            positions=centres, colors=[CENTRE_COLOUR] * n, radii=[2.0] * n))
    for k, ep in enumerate(episodes):
        for stage, depth in (("pre", ep.depth), ("post", ep.post_depth)):
            if depth is not None:
                rec.set_time("episode", sequence=start + k)
                rec.log(f"{stage}/depth", depth_image(depth))
    records = [_record(e) for e in episodes]
    rec.send_columns("episode", index, rr.AnyValues.columns(**{k: [r[k] for r in records] for k in records[0]}))
    rec.send_columns("episode/summary", index, rr.TextDocument.columns(text=[_summary(e) for e in episodes]))


def episode_views(prefix: str = "", depth: bool = False) -> rrb.Container:
    """Pre and post side by side (each image with its mask and grasp: a 2D view's origin is the
    stage, the overlays are the image's children), with ``depth`` the sensor's depth of each below
    them, and the episode's summary at the bottom."""
    def stage(name: str) -> rrb.Spatial2DView:
        return rrb.Spatial2DView(origin=f"{prefix}{name}", name=name,
                                 contents=["+ $origin/rgb/**"])

    def depth_of(name: str) -> rrb.Spatial2DView:
        return rrb.Spatial2DView(origin=f"{prefix}{name}/depth", name=f"{name} depth")

    rows = [rrb.Horizontal(stage("pre"), stage("post"))]
    if depth:
        rows.append(rrb.Horizontal(depth_of("pre"), depth_of("post")))
    summary = rrb.TextDocumentView(origin=f"{prefix}episode/summary", name="episode")
    return rrb.Vertical(*rows, summary, row_shares=[4, 3, 1] if depth else [4, 1])


def mask_classes() -> rr.AnnotationContext:
    """Mask classes: the table transparent, the object a translucent blue over the image."""
    return rr.AnnotationContext([(0, "table", (0, 0, 0, 0)), (OBJECT_CLASS, "object", (60, 140, 255, 110))])


def _setup(rec: rr.RecordingStream) -> None:
    for stage in ("pre", "post"):
        rec.log(f"{stage}/rgb/mask", mask_classes(), static=True)


def open_recording(name: str, save: str | None, blueprint: rrb.Blueprint | None = None,
                   connect: str | None = None) -> rr.RecordingStream:
    """A recording that streams to one sink: ``save`` (.rrd), the viewer or proxy at the gRPC URL
    ``connect``, else a spawned viewer; ``blueprint`` is its default layout."""
    if save and connect:
        raise ValueError("one sink: a file or a viewer URL, not both")
    rec = rr.RecordingStream(f"metagrasp_{name}")
    if save:
        rec.save(save, default_blueprint=blueprint)
    elif connect:
        rec.connect_grpc(connect, default_blueprint=blueprint)
    else:
        try:
            rec.spawn(default_blueprint=blueprint)
        except Exception as e:  # no display / no viewer binary
            raise DataError(f"cannot start the Rerun viewer ({type(e).__name__}); use --save out.rrd, --connect "
                            "or --serve") from None
    _setup(rec)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush what was logged and let go of the file or viewer."""
    rec.flush()
    rec.disconnect()


def _check_footer(path: Path) -> None:
    """A whole recording ends with a footer, which Rerun's reader finds without scanning the file."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(str(path))
    if any("no footer" in str(w.message) for w in caught):
        raise RuntimeError("the file ends before its footer")


@contextmanager
def _piped(path: Path) -> Iterator[str]:
    """A pipe for Rerun's file sink, copied to ``path`` by a thread with Python's own file I/O.

    Rerun's file writer meets a full disk badly (rerun-sdk 0.46, measured on a small tmpfs): it
    may keep a truncated file and say so only in its log, or deadlock its flush and the process's
    exit. Writing into a pipe that is always drained, it never meets the disk; the copy does, and
    its first OSError is raised when the block ends (the pipe is drained to the end regardless).
    """
    folder = tempfile.mkdtemp(prefix="metagrasp-rrd-")
    pipe = os.path.join(folder, "recording.rrd")
    os.mkfifo(pipe)
    failures: list[OSError] = []

    def copy() -> None:
        try:
            with open(pipe, "rb") as src:
                try:
                    dst = open(path, "wb")
                except OSError as e:
                    failures.append(e)
                    dst = None
                while chunk := src.read(1 << 20):
                    if dst is not None and not failures:
                        try:
                            dst.write(chunk)
                        except OSError as e:
                            failures.append(e)
                if dst is not None:
                    try:
                        dst.close()
                    except OSError as e:
                        failures.append(e)
        except OSError as e:
            failures.append(e)

    thread = threading.Thread(target=copy, name="metagrasp-rrd-copy", daemon=True)
    thread.start()
    try:
        yield pipe
    finally:
        thread.join(timeout=60)  # the caller closed the recording: the end of the pipe is there
        if thread.is_alive():  # Rerun never opened the pipe: an empty writer ends the copy
            try:
                os.close(os.open(pipe, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
            thread.join(timeout=10)
        shutil.rmtree(folder, ignore_errors=True)
    if failures:
        raise failures[0]


@contextmanager
def recording(name: str, save: str | Path | None, blueprint: rrb.Blueprint | None = None,
              connect: str | None = None) -> Iterator[rr.RecordingStream]:
    """:func:`open_recording` … :func:`close_recording` around the block; a file ``save`` appears only
    whole: a full disk is an ``OSError`` naming it, Rerun's own failure a one-line :class:`DataError`."""
    if not save:
        rec = open_recording(name, None, blueprint, connect)
        yield rec
        close_recording(rec)
        return
    save = Path(save)
    with atomic_path(save) as tmp:
        try:
            with _piped(tmp) as pipe:
                rec = open_recording(name, pipe, blueprint)
                try:
                    yield rec
                except BaseException:
                    with suppress(Exception):
                        close_recording(rec)
                    raise
                close_recording(rec)
            _check_footer(tmp)
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(save)) from None
        except RuntimeError as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
            raise DataError(f"{save}: Rerun could not write the recording ({first}); nothing was kept") from None
