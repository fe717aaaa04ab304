"""The object meshes a replay or a view draws: the recording's own attachments first, else the embedded sets.

Recorders hand the simulated models to the MCAP writer (:func:`model_meshes`), which attaches each
distinct mesh once per file (:mod:`mgdata.episode.meshes`). Reading back, :func:`recorded_meshes` gathers
the attachments of the files shown and :func:`scene_meshes` gives every object of the episodes its
mesh: the attached one, or for a file without attachments (older, converted from Zarr, synthetic) the
embedded set's model of that content hash. An object with neither is drawn as its pose axes — with
one warning line when some file carries no meshes, but as an error when every file says it carries
its meshes (then one was lost: the file is damaged). A corrupt attachment is always an error.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from mgdata.errors import DataError
from mgdata.formats import format_of
from mgdata.episode.meshes import Mesh
from mgdata.episode.records import Episode

__all__ = ["RecordedMeshes", "model_meshes", "recorded_meshes", "scene_meshes"]


def model_meshes(models: Iterable) -> dict[str, Mesh]:
    """Content hash → :class:`~mgdata.episode.meshes.Mesh` of :class:`mgrobot.sim.objects.ObjectModel` s,
    for the writer."""
    return {m.mesh_hash: Mesh(m.mesh_hash, m.vertices, m.faces, m.scale, m.color, m.source, m.smooth) for m in models}


@dataclass
class RecordedMeshes:
    """The meshes the recordings carry (hash → mesh) and whether every MCAP file said it carries its own."""

    meshes: dict[str, Mesh] = field(default_factory=dict)
    declared: bool = False
    files: list[str] = field(default_factory=list)


def recorded_meshes(paths: Iterable[str | Path]) -> RecordedMeshes:
    """The mesh attachments of the files among ``paths`` whose format carries meshes (MCAP logs; Zarr
    shards carry none)."""
    out = RecordedMeshes(declared=True)
    for path in map(str, paths):
        fmt = format_of(path)
        if fmt.meshes is None:
            out.declared = False
            continue
        found = fmt.meshes(path)
        out.meshes.update(found.meshes)
        out.declared &= found.declared
        out.files.append(path)
    out.declared &= bool(out.files)
    return out


def scene_meshes(episodes: Iterable[Episode], recorded: RecordedMeshes | None = None,
                 warn: bool = True) -> dict[str, Mesh]:
    """Content hash → mesh for every object of ``episodes`` that has one (see the module docstring);
    ``warn``: the warning line for objects drawn as axes."""
    from mgrobot.sim.objects import object_set

    recorded = recorded or RecordedMeshes()
    wanted = {o.mesh_hash: o for ep in episodes for o in ep.objects}
    out = {k: recorded.meshes[k] for k in wanted if k in recorded.meshes}
    for set_name in {o.set for k, o in wanted.items() if k not in out}:
        try:
            models = object_set(set_name)
        except (DataError, KeyError, ValueError):
            continue  # a mesh folder or synthetic set: only the recording can carry its meshes
        out.update({k: v for k, v in model_meshes(models).items() if k in wanted and k not in out})
    lost = [o for k, o in wanted.items() if k not in out]
    if lost and recorded.declared:
        o = lost[0]
        files = recorded.files[0] if len(recorded.files) == 1 else f"{len(recorded.files)} files"
        raise DataError(f"{files}: object {o.id!r} names mesh {o.mesh_hash[:16]}, which is not attached although "
                        f"the file carries its meshes ({len(lost)} missing): the file is damaged")
    if lost and warn:
        ids = ", ".join(sorted({o.id for o in lost})[:3]) + (" …" if len({o.id for o in lost}) > 3 else "")
        print(f"warning: {len(lost)} object mesh(es) ({ids}) are neither in the recording nor in an embedded set; "
              "drawn as axes", file=sys.stderr)
    return out
