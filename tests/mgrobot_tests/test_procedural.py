"""The procedural object generator: determinism, distinctness, sizes, graspable share, the lazy set,
the ``procedural`` spec in collect and evaluate, and the ``objects`` verb (the sim tests run SAPIEN)."""

from __future__ import annotations

import hashlib
import json
from collections import Counter

import cv2
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from mgdata.errors import DataError
from mgrobot.sim.constants import MAX_OPENING, PROCEDURAL, PROCEDURAL_SIZE
from mgrobot.sim.objects import MAX_MASS, MIN_MASS, make_box, mesh_digest, resolve_objects, resolve_sets
from mgrobot.sim.procedural import (FAMILIES, MAX_DIAGONAL, MAX_EXTENT, MAX_HEIGHT, ProceduralSet, build_object,
                                    graspable, object_from_id, parse_spec)

from helpers import cli, run_python

# sha256 over the "id mesh_hash" lines of objects 0..199 of seed 0 (numpy 2.4.6, scipy 1.17.1, trimesh 5.2.5).
# Collections record these hashes: change it only on purpose, when the generator itself changes.
GOLDEN_200 = "96934ee6584b3e90fa298412f5bd6ac166833725b71aa47ac4f8011fd199add4"


def digest(models) -> str:
    return hashlib.sha256("\n".join(f"{m.id} {m.mesh_hash}" for m in models).encode()).hexdigest()


@pytest.fixture(scope="module")
def thousand():
    return ProceduralSet(PROCEDURAL_SIZE, keep=1000)[:1000]


def test_same_seed_gives_bit_identical_models_in_another_process():
    here = [build_object(0, k) for k in range(0, 2000, 97)]
    code = ("import json; from mgrobot.sim.procedural import build_object; "
            "print(json.dumps([[m.id, m.mesh_hash, m.mass, list(m.color)] for m in "
            "(build_object(0, k) for k in range(0, 2000, 97))]))")
    there = json.loads(run_python("-c", code, check=0).stdout)
    assert there == [[m.id, m.mesh_hash, m.mass, list(m.color)] for m in here]
    for m in here:
        assert m.mesh_hash == mesh_digest(m.vertices, m.faces)
    again = build_object(0, 97)
    assert np.array_equal(again.vertices, here[1].vertices) and np.array_equal(again.faces, here[1].faces)
    assert all(np.array_equal(a, b) for a, b in zip(again.parts, here[1].parts))


def test_golden_hashes_of_the_default_set():
    assert digest(ProceduralSet()[:200]) == GOLDEN_200


def test_object_k_depends_on_seed_and_k_only():
    small, large = ProceduralSet(10), ProceduralSet(5000)
    assert [m.mesh_hash for m in small] == [m.mesh_hash for m in large[:10]]
    other = ProceduralSet(10, seed=1)
    assert not {m.mesh_hash for m in other} & {m.mesh_hash for m in small}
    assert other[3].id.startswith(f"{PROCEDURAL}-s1-00003-") and small[3].id.startswith(f"{PROCEDURAL}-00003-")
    assert object_from_id(other[3].id).mesh_hash == other[3].mesh_hash
    with pytest.raises(DataError, match="not a procedural object id"):
        object_from_id("household-02-mug")


def test_a_thousand_distinct_objects_of_every_family_within_bounds(thousand):
    assert len(ProceduralSet()) == PROCEDURAL_SIZE >= 1000
    assert len({m.id for m in thousand}) == 1000 and len({m.mesh_hash for m in thousand}) == 1000
    families = Counter(m.source.split(":")[1] for m in thousand)
    assert set(families) == set(FAMILIES)
    for m in thousand:
        e = m.extents
        assert m.set == PROCEDURAL and m.id.startswith(f"{PROCEDURAL}-")
        assert max(e[:2]) <= MAX_EXTENT + 1e-6 and e[2] <= MAX_HEIGHT + 1e-6, m
        assert np.linalg.norm(e) <= MAX_DIAGONAL + 1e-5 < 0.4 - 2 * 0.02, m  # fits the workspace at any pose
        assert e.min() >= 0.0014, m
        assert MIN_MASS <= m.mass <= MAX_MASS
        assert 1 <= len(m.parts) <= 40 and max(len(p) for p in m.parts) <= 255  # PhysX's convex mesh limit
        assert min(ConvexHull(p).volume for p in m.parts) > 1e-10, m
        assert m.faces.max() < len(m.vertices)


def test_most_are_graspable_and_the_deliberate_ones_are_not(thousand):
    sample = thousand[:300]
    share = np.mean([graspable(m) for m in sample])
    assert 0.75 <= share <= 0.97, share
    wide = [m for m in thousand if m.source.endswith(":wide")]
    assert wide and not any(graspable(m) for m in wide)
    cards = [m for m in thousand if "-card" in m.id]
    assert cards and not any(graspable(m) for m in cards)  # thinner than the fingertips reach under
    assert graspable(make_box((0.05, 0.03, 0.03)))
    assert not graspable(make_box((0.09, 0.09, 0.05)))  # wider than the opening every way
    assert graspable(make_box((MAX_OPENING - 0.01, 0.2, 0.03)))


def test_the_set_is_lazy_and_its_memo_bounded():
    s = ProceduralSet(1_000_000, seed=7, keep=8)
    assert len(s) == 1_000_000 and not s._memo
    first = s[999_999]
    assert s[-1] is first and first.id.startswith(f"{PROCEDURAL}-s7-999999-")
    for k in range(20):
        s[k]
    assert len(s._memo) == 8
    with pytest.raises(IndexError):
        s[1_000_000]


@pytest.mark.parametrize("spec,says", [("procedural:0", "expected 1..1000000"), ("procedural:x", "whole numbers"),
                                       ("procedural:-3", "whole numbers"), ("procedural:5:1:2", "procedural:N:SEED"),
                                       ("procedural:", "whole numbers")])
def test_bad_specs_are_clear_errors(spec, says):
    with pytest.raises(DataError, match=says):
        resolve_objects(spec)


def test_specs_resolve_to_sets_named_procedural():
    assert parse_spec("procedural") == (PROCEDURAL_SIZE, 0) and parse_spec("procedural:50:3") == (50, 3)
    assert parse_spec("household") is None and parse_spec("./procedural_meshes") is None
    name, models = resolve_objects("procedural:50")
    assert name == PROCEDURAL and len(models) == 50 and models[0].set == PROCEDURAL
    sets = resolve_sets(["procedural", f"procedural:{PROCEDURAL_SIZE}:0", "procedural:50", "blocks"])
    assert [(n, len(m)) for n, m in sets] == [("procedural", PROCEDURAL_SIZE), ("procedural:50", 50), ("blocks", 8)]


def test_cli_bad_spec_is_one_line():
    for args in (["objects", "procedural:0"], ["collect", "--objects", "procedural:x", "--out", "unused"]):
        r = cli(*args, check=None)
        assert r.returncode != 0 and r.stdout == ""
        assert len(r.stderr.strip().splitlines()) == 1 and "procedural:" in r.stderr, r.stderr


@pytest.mark.sim
def test_objects_verb_lists_and_draws(tmp_path, capsys):
    from metagrasp.cli import main

    sheet = tmp_path / "objects.png"
    assert main(["objects", "procedural:9", "--limit", "4", "--sheet", str(sheet)]) == 0
    out, err = capsys.readouterr()
    rows = out.strip().splitlines()
    assert len(rows) == 5 and rows[1].split()[0] == build_object(0, 0).id and "4 of 9 objects" in err
    img = cv2.imread(str(sheet))
    assert img.shape == (2 * (192 + 30), 2 * 192, 3)
    for k in range(4):  # each tile shows an object in its own colour on the grey ground
        y, x = divmod(k, 2)
        tile = img[y * 222: y * 222 + 192, x * 192: (x + 1) * 192].reshape(-1, 3).astype(int)
        colour = np.array(build_object(0, k).color[:3][::-1]) * 255
        assert (np.abs(tile - tile[0]).sum(1) > 60).mean() > 0.02
        assert np.abs(tile - colour).sum(1).min() < 120
    assert main(["objects", "procedural:9", "--sheet", str(sheet)]) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.sim
def test_scene_keeps_a_bounded_body_cache(monkeypatch):
    import mgrobot.sim.scene as scene_module
    from mgrobot.sim.scene import GraspScene, SceneConfig

    monkeypatch.setattr(scene_module, "BODY_CACHE", 8)
    scene = GraspScene(SceneConfig(image_size=32))
    models = ProceduralSet(30)
    held = scene.add_object(models[0])
    for m in models[1:]:
        obj = scene.add_object(m)
        scene.remove_object(obj)
    assert len(scene._cache) <= 9 and held in scene.objects and scene._cache[models[0].id] is held
    assert scene.add_object(models[0]) is held


@pytest.mark.sim
def test_a_small_real_collection_of_procedural_objects(tmp_path):
    from mgdata.zarr import ZarrShard
    from mgrobot.collect import CollectConfig, collect

    out = tmp_path / "run"
    collect(CollectConfig(objects="procedural:50", samples=8, workers=1, image_size=64, block=4, out=str(out)),
            show_progress=False)
    shard = ZarrShard(out / "shard-000.zarr")
    episodes = [shard.episode(i) for i in range(len(shard))]
    assert len(episodes) == 8
    models = {m.id: m for m in ProceduralSet(50)}
    for ep in episodes:
        for o in ep.objects:
            assert o.set == PROCEDURAL and models[o.id].mesh_hash == o.mesh_hash
    assert len({ep.objects[0].id for ep in episodes}) >= 5  # a new object nearly every trial
