"""What every Rerun recording of this toolkit shares: opening it, and one episode's 2D view.

An episode sits at one step of the ``episode`` timeline: pre/post images, their masks as
segmentation images, the grasp (closing line at the open fingers' span, to scale, and its centre)
coloured by outcome as the contact sheet draws it, and the label.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from mgdata.errors import DataError
from mgdata.inspect import GREEN, RED, pixels_per_metre
from mgdata.records import Episode

from mgrobot.sim.constants import MAX_OPENING

__all__ = ["CENTRE_COLOUR", "OBJECT_CLASS", "close_recording", "log_episode", "open_recording"]

OBJECT_CLASS = 1
CENTRE_COLOUR = (250, 220, 0)


def _grasp_line(ep: Episode, half: float) -> np.ndarray:
    g = ep.grasp
    d = np.array([math.cos(g.angle), math.sin(g.angle)]) * half
    c = np.array([g.u, g.v], float)
    return np.stack([c - d, c + d])


def log_episode(rec: rr.RecordingStream, ep: Episode, step: int, prefix: str = "") -> None:
    """One episode at ``step`` of the ``episode`` timeline (2D: images, masks, grasp, label)."""
    rec.set_time("episode", sequence=step)
    color = GREEN if ep.grasp.success else RED
    line = _grasp_line(ep, MAX_OPENING / 2 * pixels_per_metre(ep))
    for stage, rgb, mask in (("pre", ep.pre_rgb, ep.pre_mask), ("post", ep.post_rgb, ep.post_mask)):
        rec.log(f"{prefix}{stage}/rgb", rr.Image(rgb))
        rec.log(f"{prefix}{stage}/rgb/mask", rr.SegmentationImage(mask.astype(np.uint8) * OBJECT_CLASS))
        rec.log(f"{prefix}{stage}/rgb/grasp", rr.LineStrips2D([line], colors=[color], radii=1.0))
        rec.log(f"{prefix}{stage}/rgb/centre", rr.Points2D([[ep.grasp.u, ep.grasp.v]], colors=[CENTRE_COLOUR],
                                                           radii=2.0))
    if ep.depth is not None:
        rec.log(f"{prefix}pre/depth", rr.DepthImage(ep.depth, meter=1.0))
    g = ep.grasp
    rec.log(f"{prefix}episode", rr.AnyValues(episode_id=ep.episode_id, label=ep.label, object_id=ep.objects[0].id,
                                              reason=g.reason, angle_index=g.angle_index, collector=ep.collector,
                                              shard=ep.shard))
    rec.log(f"{prefix}episode/summary", rr.TextDocument(
        f"episode {ep.episode_id} · {ep.objects[0].id} · {'success' if g.success else g.reason} · "
        f"pixel ({g.u}, {g.v}) · angle {math.degrees(g.angle):.1f}° (bin {g.angle_index}) · "
        f"width {g.width * 1000:.1f} mm"))


def _setup(rec: rr.RecordingStream) -> None:
    """Mask classes: the table transparent, the object a translucent blue over the image."""
    classes = rr.AnnotationContext([(0, "table", (0, 0, 0, 0)), (OBJECT_CLASS, "object", (60, 140, 255, 110))])
    for stage in ("pre", "post"):
        rec.log(f"{stage}/rgb/mask", classes, static=True)


def open_recording(name: str, save: str | None) -> rr.RecordingStream:
    """A recording that streams to ``save`` (.rrd) or to a spawned viewer."""
    rec = rr.RecordingStream(f"metagrasp_{name}")
    if save:
        rec.save(save)
    else:
        try:
            rec.spawn()
        except Exception as e:  # no display / no viewer binary
            raise DataError(f"cannot start the Rerun viewer ({type(e).__name__}); use --save out.rrd") from None
    _setup(rec)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush what was logged and let go of the file or viewer."""
    rec.flush()
    rec.disconnect()
