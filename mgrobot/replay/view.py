"""``metagrasp view``: a dataset in Rerun, one episode per step. Needs no simulator.

Given the meshes its MCAP files carry, each episode's objects are also drawn in 3D at their recorded
poses (``scene``): every distinct mesh is logged once, statically, and each step sets the poses of
the meshes that episode shows (:class:`rerun.InstancePoses3D`; a mesh the episode does not show gets
one pose scaled to nothing), so a thousand episodes cost a thousand small pose rows, not meshes.
"""

from __future__ import annotations

import itertools
from typing import Iterable

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mgdata.episode.records import Episode

from mgrobot.replay.meshes import RecordedMeshes, scene_meshes
from mgrobot.replay.rerun_log import episode_views, log_episodes, recording
from mgrobot.replay.select import Selection, select

__all__ = ["BATCH", "SCENE", "view", "view_blueprint"]

BATCH = 256  # episodes sent as one column per entity: few large chunks instead of a row each
SCENE = "scene"  # the 3D objects' entity root


def view_blueprint(scene: bool = False, depth: bool = False) -> rrb.Blueprint:
    """Pre and post with their masks and grasp side by side, with ``depth`` their depth below, the
    record at the bottom, paged by ``episode``; with ``scene``, the objects in 3D beside them."""
    views = episode_views(depth=depth)
    if scene:
        views = rrb.Horizontal(views, rrb.Spatial3DView(origin=SCENE, name="objects"), column_shares=[3, 2])
    return rrb.Blueprint(views, rrb.TimePanel(timeline="episode"), collapse_panels=False)


def view(episodes: Iterable[Episode], save: str | None = None, limit: int | None = None,
         meshes: RecordedMeshes | None = None, connect: str | None = None,
         selection: Selection | None = None) -> int:
    """Log the episodes ``selection`` keeps (the first ``limit``) one per timeline step to ``save``
    (.rrd, written whole or not at all), the viewer at the gRPC URL ``connect``, or a spawned viewer;
    returns how many. ``meshes`` (the recordings' own, :func:`~mgrobot.replay.meshes.recorded_meshes`)
    adds the 3D scene."""
    episodes = select(episodes, selection)
    episodes = episodes if not limit else itertools.islice(episodes, limit)
    n = 0
    scene = _Scene() if meshes is not None else None
    first = list(itertools.islice(episodes, BATCH))  # whether the depth views are worth a row
    depth = any(e.depth is not None for e in first)
    episodes = itertools.chain(first, episodes)
    with recording("view", save, view_blueprint(scene is not None, depth), connect) as rec:
        while batch := list(itertools.islice(episodes, BATCH)):
            log_episodes(rec, batch, n)
            if scene is not None:
                scene.log(rec, batch, n, scene_meshes(batch, meshes, warn=False))
            n += len(batch)
    return n


class _Scene:
    """What the 3D scene has logged so far: the meshes (once each) and the ones the last step showed."""

    def __init__(self):
        self.logged: set[str] = set()
        self.shown: set[str] = set()

    def log(self, rec: rr.RecordingStream, batch: list[Episode], start: int, meshes: dict) -> None:
        if not self.logged and batch:
            half = batch[0].workspace_size / 2
            rec.log(SCENE, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log(f"{SCENE}/table", rr.Boxes3D(centers=[[0, 0, -0.005]], half_sizes=[[half, half, 0.005]],
                                                 colors=[(128, 128, 128)]), static=True)
        for step, ep in enumerate(batch, start):
            poses: dict[str, list[np.ndarray]] = {}
            for o in ep.objects:
                if o.mesh_hash in meshes:
                    poses.setdefault(o.mesh_hash, []).append(o.pose)
            rec.set_time("episode", sequence=step)
            for key in poses.keys() - self.logged:
                m = meshes[key]
                rec.log(_path(key), rr.Mesh3D(vertex_positions=m.vertices, triangle_indices=m.faces,
                                              albedo_factor=[int(255 * c) for c in m.color]), static=True)
                if step:  # hidden from the first step on: a static mesh without a pose yet is drawn at the origin
                    rec.set_time("episode", sequence=0)
                    rec.log(_path(key), _HIDDEN)
                    rec.set_time("episode", sequence=step)
                self.logged.add(key)
            for key, at in poses.items():
                p = np.asarray(at, float)
                rec.log(_path(key), rr.InstancePoses3D(translations=p[:, :3], quaternions=p[:, [4, 5, 6, 3]],
                                                       scales=np.ones((len(p), 3))))
            for key in self.shown - poses.keys():
                rec.log(_path(key), _HIDDEN)
            self.shown = set(poses)


_HIDDEN = rr.InstancePoses3D(translations=[[0.0, 0.0, 0.0]], quaternions=[[0, 0, 0, 1.0]], scales=[[0.0, 0.0, 0.0]])


def _path(key: str) -> str:
    return f"{SCENE}/objects/{key[:16]}"
