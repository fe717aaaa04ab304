"""Embedded object sets and the mesh-folder loader; no simulator."""

import hashlib
import warnings

import numpy as np
import pytest
import trimesh

from mgdata.errors import DataError
from mgrobot.sim.objects import MIN_MASS, SET_NAMES, load_mesh, load_mesh_folder, mesh_digest, object_set


@pytest.mark.parametrize("name,count", [("train", 35), ("household", 16), ("adversarial", 8), ("blocks", 8)])
def test_sets_have_their_sizes_and_sane_objects(name, count):
    models = object_set(name)
    assert len(models) == count
    assert len({m.id for m in models}) == count and len({m.mesh_hash for m in models}) == count
    for m in models:
        assert m.set == name and m.id.startswith(f"{name}-")
        assert m.mass >= MIN_MASS
        assert 0.005 < m.extents.min() and m.extents.max() < 0.25
        assert m.mesh_hash == mesh_digest(m.vertices, m.faces)
    def narrowest(part):  # smallest horizontal extent of a convex part over 36 yaw angles
        a = np.linspace(0, np.pi, 36, endpoint=False)
        proj = part[:, 0][:, None] * np.cos(a) + part[:, 1][:, None] * np.sin(a)
        return (proj.max(0) - proj.min(0)).min()

    graspable = [m for m in models if min(narrowest(p) for p in m.parts) < 0.085]
    assert len(graspable) >= 0.8 * count  # most fit the 85 mm gripper one way or another


# sha256 over the "id mesh_hash mass colour" lines of each embedded set (made with numpy 2.4.6, trimesh 5.2.5,
# scipy 1.17.1). The sets are generated, not stored: a library change that moves one vertex, mass or colour
# silently changes every dataset collected from them. Change these only on purpose (set_digest prints them).
GOLDEN = {
    "train": "9944a8e9a9f4555d820810257d9ab5996640b04d009ea2fa4b8bdff39929d9d1",
    "household": "e4520b28ec172e491a4e50e4f0cb345e046cf2ffcf85e1d106235e47c5b46adf",
    "adversarial": "efb62c67617b814b6ed35da8242997af767bd671d22962ab9488c6b22c0e1e2c",
    "blocks": "cbea86eafa9ffbb8105e95a087ca1ad2d3d3af104751c961cac5a8a3d8da8f8d",
}


def set_digest(name: str) -> str:
    lines = "".join(f"{m.id} {m.mesh_hash} {m.mass:.6f} {' '.join(f'{c:.6f}' for c in m.color)}\n"
                    for m in object_set(name))
    return hashlib.sha256(lines.encode()).hexdigest()


@pytest.mark.parametrize("name", SET_NAMES)
def test_embedded_sets_keep_their_content(name):
    assert set(GOLDEN) == set(SET_NAMES), "a set without a pinned digest"
    assert set_digest(name) == GOLDEN[name], f"object set {name!r} differs from the pinned one"


def test_sets_are_reproducible_and_disjoint():
    assert [m.mesh_hash for m in object_set("train")] == [m.mesh_hash for m in object_set("train")]
    hashes = [m.mesh_hash for name in SET_NAMES for m in object_set(name)]
    assert len(hashes) == len(set(hashes))
    families = {name: {m.id.split("-", 2)[2] for m in object_set(name)} for name in SET_NAMES}
    assert not families["train"] & families["household"]
    assert not families["train"] & families["adversarial"]


def test_non_convex_objects_keep_their_concavities():
    """The union of convex parts has less volume than its hull (a single hull would fill the gaps)."""
    for m in object_set("adversarial"):
        assert len(m.parts) >= 2
        parts_volume = sum(trimesh.convex.convex_hull(p).volume for p in m.parts)
        hull_volume = trimesh.convex.convex_hull(np.vstack(m.parts)).volume
        assert parts_volume < 0.9 * hull_volume, m.id


def test_unknown_set_is_one_line_error():
    with pytest.raises(DataError, match="unknown object set 'toys'"):
        object_set("toys")


def _box_file(path, scale=1.0):
    trimesh.creation.box([0.04, 0.06, 0.03]).apply_scale(scale).export(path)
    return path


def test_loader_reads_metres_and_rejects_broken_files(tmp_path):
    _box_file(tmp_path / "a.stl")
    _box_file(tmp_path / "b.obj")
    _box_file(tmp_path / "c.glb")
    (tmp_path / "broken.obj").write_text("v 1 2\nf 1 2 3\n")
    (tmp_path / "notes.txt").write_text("ignored")
    with pytest.raises(DataError, match="broken.obj"):
        load_mesh_folder(tmp_path)
    with pytest.warns(UserWarning, match="broken.obj: skipped"):
        models = load_mesh_folder(tmp_path, skip_bad=True)
    assert [m.id for m in models] == ["a", "b", "c"]
    assert np.allclose(sorted(models[0].extents), [0.03, 0.04, 0.06], atol=1e-6)
    assert models[0].set == tmp_path.name and models[0].scale == 1.0


def test_loader_millimetre_meshes_are_scaled_with_a_warning(tmp_path):
    path = _box_file(tmp_path / "mm.stl", scale=1000.0)
    with pytest.warns(UserWarning, match="millimetres"):
        m = load_mesh(path)
    assert m.scale == 0.001 and np.allclose(sorted(m.extents), [0.03, 0.04, 0.06], atol=1e-6)
    with pytest.raises(DataError, match="mm.stl: .*too large"):
        load_mesh(path, units="m")


def test_loader_empty_and_degenerate(tmp_path):
    (tmp_path / "empty.stl").write_bytes(b"\0" * 84)
    with pytest.raises(DataError, match="empty.stl: empty mesh"):
        load_mesh(tmp_path / "empty.stl")
    flat = trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]], [[0, 1, 2], [1, 3, 2]])
    flat.export(tmp_path / "flat.obj")
    with pytest.raises(DataError, match="flat.obj: degenerate"):
        load_mesh(tmp_path / "flat.obj")
    with pytest.raises(DataError, match="not a folder"):
        load_mesh_folder(tmp_path / "missing")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert load_mesh(tmp_path / "flat.obj", skip_bad=True) is None
