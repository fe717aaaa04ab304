"""Collision shapes of mesh files (mgrobot.sim.collision): file pieces, CoACD and its disk cache, --collision.

Every test points METAGRASP_CACHE at its own tmp folder, so none writes into the real home cache.
The physics test grasps one prong of a fork in real SAPIEN: through the gap with the decomposed
shape, onto the invisible hull with ``hull``.
"""

import math
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mgdata.errors import DataError
from mgrobot.collect import CollectConfig
from mgrobot.errors import FieldError
from mgrobot.sim import collision
from mgrobot.sim.collision import cache_dir, cache_key, clean_parts, is_convex
from mgrobot.sim.objects import load_mesh, load_mesh_folder, resolve_objects

from helpers import KIT, cli

T, GAP, BASE, LENGTH, HEIGHT = 0.012, 0.058, 0.015, 0.095, 0.025  # m: prong width, gap, base, length, height


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("METAGRASP_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "collision"


def fork_mesh() -> trimesh.Trimesh:
    """A U (two prongs of width T, a gap of GAP between them) extruded to HEIGHT: one closed mesh, one group."""
    w = 2 * T + GAP
    outline = np.array([[0, 0], [w, 0], [w, BASE], [w, LENGTH], [w - T, LENGTH], [w - T, BASE], [T, BASE],
                        [T, LENGTH], [0, LENGTH], [0, BASE]])
    tris = [[0, 1, 2], [0, 2, 5], [0, 5, 6], [0, 6, 9], [2, 3, 4], [2, 4, 5], [9, 6, 7], [9, 7, 8]]
    mesh = trimesh.creation.extrude_triangulation(outline, np.array(tris), HEIGHT)
    assert mesh.is_watertight and mesh.volume == pytest.approx((2 * T * (LENGTH - BASE) + w * BASE) * HEIGHT)
    return mesh


def write_groups(path, pieces: list[trimesh.Trimesh]):
    """An OBJ with one ``o`` group per piece, as V-HACD writes its convex pieces."""
    lines, offset = [], 1
    for k, piece in enumerate(pieces):
        lines.append(f"o convex_{k}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in piece.vertices]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in piece.faces]
        offset += len(piece.vertices)
    path.write_text("\n".join(lines) + "\n")
    return path


def fork_pieces() -> list[trimesh.Trimesh]:
    w = 2 * T + GAP
    boxes = [((w, BASE), (w / 2, BASE / 2)), ((T, LENGTH - BASE), (T / 2, (LENGTH + BASE) / 2)),
             ((T, LENGTH - BASE), (w - T / 2, (LENGTH + BASE) / 2))]
    return [trimesh.creation.box([sx, sy, HEIGHT], trimesh.transformations.translation_matrix([x, y, HEIGHT / 2]))
            for (sx, sy), (x, y) in boxes]


def test_a_file_of_convex_pieces_collides_piece_by_piece(tmp_path, own_cache):
    path = write_groups(tmp_path / "vhacd.obj", fork_pieces())
    auto, parts, hull = (load_mesh(path, collision=c) for c in ("auto", "parts", "hull"))
    assert len(auto.parts) == len(parts.parts) == 3 and len(hull.parts) == 1
    sizes = sorted(tuple(np.round(np.ptp(p, axis=0), 4)) for p in auto.parts)
    assert sizes == sorted([(2 * T + GAP, BASE, HEIGHT), (T, LENGTH - BASE, HEIGHT), (T, LENGTH - BASE, HEIGHT)])
    assert not own_cache.exists()  # no CoACD run, nothing cached


def test_parts_refuses_a_file_of_one_mesh(tmp_path):
    path = tmp_path / "fork.obj"
    fork_mesh().export(path)
    with pytest.raises(DataError, match=r"fork\.obj: --collision parts needs a file of several convex pieces"):
        load_mesh(path, collision="parts")
    r = cli("evaluate", "--policy", "random", "--objects", str(tmp_path), "--collision", "parts", "--grasps", "1")
    assert r.returncode != 0 and "--collision parts needs" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_bad_collision_names_are_refused(tmp_path):
    with pytest.raises(DataError, match="--collision 'vhacd'"):
        load_mesh(tmp_path / "none.obj", collision="vhacd")
    with pytest.raises(FieldError, match="collision: 'vhacd' is not one of auto, coacd, parts, hull"):
        CollectConfig(collision="vhacd")
    assert CollectConfig.from_dict({"objects": "train"}).collision == "hull"  # a manifest from before --collision
    r = cli("collect", "--out", str(tmp_path / "c"), "--collision", "vhacd")
    assert r.returncode == 2 and "invalid choice: 'vhacd'" in r.stderr


def test_convexity_sees_a_prisms_inner_walls():
    assert not is_convex(fork_mesh())  # every vertex of a U prism lies on its hull; its inner walls do not
    assert all(is_convex(p) for p in fork_pieces())
    assert is_convex(trimesh.creation.icosphere(subdivisions=2))


def test_coacd_decomposes_once_then_reads_its_cache(tmp_path, own_cache):
    path = tmp_path / "fork.obj"
    fork_mesh().export(path)
    t = time.perf_counter()
    first = load_mesh(path)  # auto: one group, not convex → CoACD
    first_s = time.perf_counter() - t
    assert 3 <= len(first.parts) <= collision.COACD_SETTINGS["max_convex_hull"]
    assert sum(trimesh.convex.convex_hull(p).volume for p in first.parts) < 1.15 * fork_mesh().volume
    cached = list(own_cache.iterdir())
    assert len(cached) == 1 and cached[0].suffix == ".npz"  # one file, and no temporary left beside it
    t = time.perf_counter()
    second = load_mesh(path, collision="coacd")
    assert time.perf_counter() - t < max(0.05, first_s / 5)
    assert all(np.array_equal(a, b) for a, b in zip(first.parts, second.parts, strict=True))

    cached[0].write_bytes(cached[0].read_bytes()[:100])  # cut, as by a full disk; a kill leaves only a temporary
    with pytest.warns(UserWarning, match="collision cache .*unreadable.*decomposing again"):
        third = load_mesh(path)
    assert len(third.parts) == len(first.parts)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_mesh(path)  # rewritten whole


def test_cache_key_and_place():
    v, f = fork_mesh().vertices, fork_mesh().faces
    assert cache_key(v, f) == cache_key(v.copy(), f.copy())
    assert cache_key(v, f) != cache_key(v * 1.001, f)
    assert cache_key(v, f) != cache_key(v, f, {**collision.COACD_SETTINGS, "max_convex_hull": 4})


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    assert cache_dir() == tmp_path / "cache" / "collision"
    monkeypatch.delenv("METAGRASP_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "metagrasp" / "collision"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "metagrasp" / "collision"


def test_tiny_and_flat_parts_are_dropped_and_one_part_is_kept():
    big = trimesh.creation.box([0.05, 0.05, 0.05]).vertices
    tiny = trimesh.creation.box([0.001, 0.001, 0.001]).vertices
    flat = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0.05, 0.05, 0]], float)
    line = np.array([[0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]], float)
    kept = clean_parts([big, tiny, flat, line, big + 0.06], big)
    assert len(kept) == 2 and all(len(p) == 8 for p in kept)
    fallback = clean_parts([flat, line], big + 1.0)
    assert len(fallback) == 1 and np.allclose(fallback[0].mean(0), 1.0)


def test_a_mesh_folder_decomposes_its_misses_in_parallel(tmp_path, own_cache):
    folder = tmp_path / "shapes"
    folder.mkdir()
    fork_mesh().export(folder / "fork.obj")
    tall = fork_mesh()
    tall.vertices[:, 2] *= 1.6  # another concave mesh: another cache entry
    tall.export(folder / "tall_fork.stl")
    trimesh.creation.box([0.03, 0.04, 0.05]).export(folder / "box.stl")  # convex: its hull, no CoACD
    name, models = resolve_objects(str(folder))
    assert name == "shapes" and [len(m.parts) > 1 for m in models] == [False, True, True]
    assert len(list(own_cache.glob("*.npz"))) == 2
    hull = resolve_objects(str(folder), collision="hull")[1]
    assert [len(m.parts) for m in hull] == [1, 1, 1]


@pytest.mark.skipif(not KIT.is_dir(), reason="KIT meshes not available here")
def test_kit_scans_load_decomposed(tmp_path, own_cache):
    folder = tmp_path / "kit"
    folder.mkdir()
    for name in ("Fish_800_tex.obj", "Amicelli_800_tex.obj", "Heart1_800_tex.obj"):  # CoACD: < 1 s each
        shutil.copy(KIT / name, folder / name)
    t = time.perf_counter()
    models = load_mesh_folder(folder)
    first_s = time.perf_counter() - t
    assert [m.id for m in models] == ["Amicelli_800_tex", "Fish_800_tex", "Heart1_800_tex"]
    assert [len(m.parts) > 1 for m in models] == [False, True, True]  # a box of sweets is convex, these are not
    assert all(len(m.parts) <= collision.COACD_SETTINGS["max_convex_hull"] for m in models)
    assert len(list(own_cache.iterdir())) == 2
    t = time.perf_counter()
    again = load_mesh_folder(folder)
    assert time.perf_counter() - t < first_s / 5
    assert [len(m.parts) for m in again] == [len(m.parts) for m in models]


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.skipif(not KIT.is_dir(), reason="KIT meshes not available here")
def test_every_kit_scan_loads_and_cooks(own_cache):
    """All 129 scans with the default collision: no error, every part cooked by PhysX. The home cache
    (if it holds these meshes) seeds the test's own, so a warm machine takes seconds, a cold one minutes."""
    from mgrobot.sim.scene import GraspScene

    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "metagrasp" / "collision"
    own_cache.mkdir(parents=True)
    for cached in home.glob("*.npz"):
        shutil.copy(cached, own_cache / cached.name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        models = load_mesh_folder(KIT)
    assert len(models) == 129
    scene = GraspScene()
    for m in models:
        assert 1 <= len(m.parts) <= collision.COACD_SETTINGS["max_convex_hull"]
        scene.add_object(m)  # raises where a part fails to cook


@pytest.mark.sim
def test_a_grasp_through_the_gap_of_a_fork_needs_the_decomposition(tmp_path):
    from mgrobot.sim.camera import world_to_pixel
    from mgrobot.sim.gripper import Gripper
    from mgrobot.sim.layouts import place_object
    from mgrobot.sim.scene import GraspScene

    path = tmp_path / "fork.obj"
    fork_mesh().export(path)
    scene = GraspScene()
    gripper = Gripper(scene)
    outcomes = {}
    for mode in ("auto", "hull"):
        model = load_mesh(path, collision=mode)
        obj = scene.set_object(model)
        place_object(scene, obj, np.random.default_rng(0), xy=(0.0, 0.0), yaw=0.0)
        pose = obj.entity.get_pose().to_transformation_matrix()
        # one prong's middle; the fingers close across it, one of them lands in the gap beside it
        point = pose[:3, :3] @ [T / 2, (BASE + LENGTH) / 2 - 0.015, HEIGHT / 2] + pose[:3, 3]
        across = pose[:3, :3] @ [1.0, 0.0, 0.0]
        u, v = world_to_pixel(scene.camera_record(), point)
        scene.render(obj)
        outcomes[mode] = gripper.execute_grasp(int(round(u)), int(round(v)), math.atan2(-across[1], across[0]),
                                               track=obj)
    assert outcomes["auto"].success, outcomes["auto"].reason
    assert outcomes["auto"].width == pytest.approx(T, abs=0.002)  # it holds the prong, not the whole fork
    assert not outcomes["hull"].success and outcomes["hull"].reason == "blocked"
