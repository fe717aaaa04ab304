"""``view``'s 3D scene: each episode shows only its own objects, from the first step on."""

import dataclasses

import numpy as np
from rerun.chunk import RrdReader

from mgdata.episode.meshes import Mesh
from mgdata.episode.synthetic import synthetic_episode
from mgrobot.replay.meshes import RecordedMeshes
from mgrobot.replay.view import view

CUBE = Mesh("c" * 64, np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]], np.float32),
            np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]], np.int32))
WEDGE = dataclasses.replace(CUBE, key="w" * 64)


def scales_by_step(path, entity):
    """``episode`` step → the instance scales logged there for ``entity``."""
    out = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if "InstancePoses3D:scales" not in batch.schema.names or "episode" not in batch.schema.names:
            continue
        steps, scales = (batch.column(c).to_pylist() for c in ("episode", "InstancePoses3D:scales"))
        out.update((step, np.array(s)) for step, s in zip(steps, scales))
    return out


def test_a_mesh_first_shown_later_is_hidden_before(tmp_path):
    eps = []
    for i, mesh in enumerate([CUBE, CUBE, WEDGE, CUBE]):
        ep = synthetic_episode(i, size=32)
        eps.append(dataclasses.replace(ep, objects=[dataclasses.replace(ep.objects[0], mesh_hash=mesh.key)]))
    out = tmp_path / "v.rrd"
    assert view(eps, save=str(out), meshes=RecordedMeshes({m.key: m for m in (CUBE, WEDGE)})) == 4
    wedge = scales_by_step(out, f"/scene/objects/{WEDGE.key[:16]}")
    assert sorted(wedge) == [0, 2, 3]
    assert not wedge[0].any() and wedge[2].all() and not wedge[3].any()
    cube = scales_by_step(out, f"/scene/objects/{CUBE.key[:16]}")
    assert cube[0].all() and not cube[2].any() and cube[3].all()
