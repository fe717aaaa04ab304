"""Collision shapes of mesh files: convex parts that keep an object's concavities.

PhysX collides convex shapes only, and one convex hull of a fork, a mug or a hammer fills the
gaps the fingers should reach into. So a mesh from a folder collides as a set of convex parts:

* ``parts``: the file already holds convex pieces (an OBJ with several ``o``/``g`` groups, as
  V-HACD writes, or a GLB with several geometries); each piece's hull is one part.
* ``coacd``: CoACD (Wei et al. 2022) decomposes the mesh with :data:`COACD_SETTINGS`, chosen by
  measurement on the KIT scans. It costs up to seconds per mesh, so the result is cached on disk,
  keyed by the mesh content, the settings and CoACD's version (:func:`cache_dir`); a folder's
  misses run in parallel worker processes. A mesh convex within 2 % (:func:`is_convex`) is its hull.
* ``auto`` (the default): ``parts`` when the file's pieces are all convex, else ``coacd``.
* ``hull``: the single convex hull (fast, fills every concavity; the behaviour before CoACD).

Parts too small to matter (below :data:`MIN_PART_FRACTION` of the parts' total volume) or
degenerate (flat, no hull) are dropped; a mesh always keeps at least its convex hull.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from mgdata.files.atomic import write_bytes
from mgdata.errors import DataError
from mgdata.machine import cpu_count

from mgrobot.sim.constants import COLLISIONS

__all__ = ["CACHE_FORMAT", "COACD_SETTINGS", "MIN_PART_FRACTION", "cache_dir", "cache_key", "check_collision",
           "clean_parts", "coacd_version", "decompose", "decompose_many", "file_pieces", "is_convex"]

#: CoACD's settings for ``--collision coacd``/``auto``, chosen by measurement on the KIT scans: its
#: defaults take minutes per mesh; threshold 0.05 with 16 hulls cost 2x these in CPU and made
#: collection 0.63x as fast as hull's; these (median 0.6 s a scan; mean surface error 0.9-1.4 mm on
#: a cup, a pitcher and a toy pony, the hull's 1.8-2.6 mm) collect at 0.84-0.94x hull's rate.
COACD_SETTINGS = {"threshold": 0.1, "max_convex_hull": 8, "preprocess_mode": "auto", "preprocess_resolution": 30,
                  "mcts_iterations": 50, "mcts_nodes": 20, "mcts_max_depth": 3, "resolution": 2000, "seed": 0}
#: Parts with less than this fraction of the parts' summed hull volume are dropped (slivers CoACD
#: leaves at seams: no grasp rests on them, and each costs the solver as much as a big one).
MIN_PART_FRACTION = 0.002
#: Bump when the cache file's layout changes: older files are then recomputed, never misread.
CACHE_FORMAT = 2
_CONVEX_TOL = 0.02  # convex: no vertex or face centre deeper than 2 % of its size inside its hull (2 mm on 10 cm)


def coacd_version() -> str:
    """The installed CoACD's version, part of every cache key (a new CoACD may decompose differently)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("coacd")
    except PackageNotFoundError:
        raise DataError("--collision coacd needs the coacd package: pip install coacd "
                        "(or pass --collision hull)") from None


def cache_dir() -> Path:
    """Where decompositions are cached: ``$METAGRASP_CACHE/collision``, else
    ``$XDG_CACHE_HOME/metagrasp/collision`` (``~/.cache/metagrasp/collision``)."""
    root = os.environ.get("METAGRASP_CACHE")
    if root:
        return Path(root).expanduser() / "collision"
    xdg = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(xdg).expanduser() / "metagrasp" / "collision"


def cache_key(vertices: np.ndarray, faces: np.ndarray, settings: dict | None = None) -> str:
    """sha256 of the mesh's float64 vertex and int64 face bytes, the settings and CoACD's version."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    meta = {"settings": settings or COACD_SETTINGS, "coacd": coacd_version(), "format": CACHE_FORMAT}
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


def _cache_path(key: str) -> Path:
    return cache_dir() / f"{key}.npz"


def _read_cache(key: str) -> tuple[np.ndarray, ...] | None:
    """The cached parts, or None on a miss; a corrupt file is reported and treated as a miss."""
    path = _cache_path(key)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            points, counts = np.asarray(data["points"], np.float64), np.asarray(data["counts"], np.int64)
        if (points.ndim != 2 or points.shape[1] != 3 or counts.ndim != 1 or len(counts) == 0
                or (counts < 4).any() or counts.sum() != len(points) or not np.isfinite(points).all()):
            raise ValueError("inconsistent arrays")
    except Exception as e:  # a truncated or foreign file: zipfile, ValueError, KeyError, OSError ...
        warnings.warn(f"collision cache {path}: unreadable ({type(e).__name__}: {e}); decomposing again",
                      stacklevel=3)
        return None
    return tuple(np.split(points, np.cumsum(counts)[:-1]))


def _write_cache(key: str, parts: Sequence[np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, points=np.vstack(parts).astype(np.float64), counts=np.array([len(p) for p in parts], np.int64))
    write_bytes(_cache_path(key), buf.getvalue())


def _run_coacd(vertices: np.ndarray, faces: np.ndarray, settings: dict) -> tuple[np.ndarray, ...]:
    """CoACD on one mesh, its console log silenced; a failure falls back to the convex hull with a warning."""
    import coacd

    coacd.set_log_level("error")
    try:
        result = coacd.run_coacd(coacd.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int32)),
                                 **settings)
        parts = tuple(np.asarray(v, np.float64) for v, _ in result if len(v) >= 4)
    except Exception as e:  # CoACD raises RuntimeError and friends on meshes its remesher cannot take
        warnings.warn(f"CoACD failed ({type(e).__name__}: {e}); using the convex hull", stacklevel=2)
        parts = ()
    return parts or (np.asarray(trimesh.convex.convex_hull(vertices).vertices, np.float64),)


def _job(vertices: np.ndarray, faces: np.ndarray, settings: dict, key: str) -> tuple[np.ndarray, ...]:
    """One cache miss, in a worker process: repair, decompose, then cache at once (a kill keeps what finished)."""
    parts = _run_coacd(*_prepared(vertices, faces), settings)
    _write_cache(key, parts)
    return parts


def _prepared(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh CoACD sees: vertices merged by position (texture seams split scans into open patches),
    holes filled, faces wound outward (many scans are closed but inside out). A mesh that stays open
    is remeshed by CoACD's own manifold preprocess, which costs ~10x more."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)
    trimesh.repair.fix_winding(mesh)
    trimesh.repair.fill_holes(mesh)
    if mesh.is_watertight and mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def decompose(vertices: np.ndarray, faces: np.ndarray, settings: dict | None = None) -> tuple[np.ndarray, ...]:
    """CoACD's convex parts of one mesh (vertex arrays in the mesh's own units), from the cache when there."""
    return decompose_many([(vertices, faces)], settings, progress=False)[0]


def decompose_many(meshes: Sequence[tuple[np.ndarray, np.ndarray]], settings: dict | None = None,
                   workers: int | None = None, progress: bool = True) -> list[tuple[np.ndarray, ...]]:
    """:func:`decompose` of every (vertices, faces): cache hits read, misses decomposed in ``workers``
    processes (default :func:`mgdata.machine.cpu_count`) with a progress bar on stderr."""
    settings = dict(settings or COACD_SETTINGS)
    keys = [cache_key(v, f, settings) for v, f in meshes]
    results: list[tuple[np.ndarray, ...] | None] = [_read_cache(k) for k in keys]
    misses = [i for i, r in enumerate(results) if r is None]
    workers = max(1, min(workers or cpu_count(), len(misses)))
    if len(misses) == 1 or (misses and workers == 1):
        for i in misses:
            results[i] = _job(*meshes[i], settings, keys[i])
    elif misses:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from mgdata.progress import track

        # spawn: the caller may hold a SAPIEN/Vulkan context, which a forked child must not inherit
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(_job, *meshes[i], settings, keys[i]): i for i in misses}
            for fut in track(as_completed(futures), "decomposing meshes (CoACD)", "mesh", total=len(misses),
                             enabled=progress):
                results[futures[fut]] = fut.result()
    return results


def _obj_groups(path: Path) -> list[trimesh.Trimesh]:
    """Each ``o``/``g`` group of an OBJ file as a mesh of the faces it holds (faces before any group form one)."""
    verts: list[list[float]] = []
    groups: list[list[list[int]]] = [[]]
    with open(path, errors="replace") as f:
        for line in f:
            head, _, rest = line.strip().partition(" ")
            if head == "v":
                verts.append([float(x) for x in rest.split()[:3]])
            elif head in ("o", "g"):
                if groups[-1]:
                    groups.append([])
            elif head == "f":
                idx = [int(tok.split("/")[0]) for tok in rest.split()]
                idx = [k - 1 if k > 0 else len(verts) + k for k in idx]
                groups[-1].extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    v = np.asarray(verts, np.float64).reshape(-1, 3)
    pieces = []
    for g in groups:
        if g:
            used, faces = np.unique(np.asarray(g), return_inverse=True)
            pieces.append(trimesh.Trimesh(v[used], faces.reshape(-1, 3), process=False))
    return pieces


def file_pieces(path: str | Path) -> list[trimesh.Trimesh]:
    """The separate pieces a mesh file holds (OBJ ``o``/``g`` groups, GLB geometries), in the file's
    units; one entry (or none) when the file is a single mesh."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            with open(path, "rb") as f:  # most files hold one mesh: count group lines before parsing
                groups = len(re.findall(rb"^[og][ \t]", f.read(), re.MULTILINE))
            return _obj_groups(path) if groups >= 2 else []
        if suffix == ".glb":
            scene = trimesh.load(path, force="scene", process=False)
            return [m for m in scene.dump() if len(m.faces)]
    except (ValueError, IndexError, OSError) as e:
        raise DataError(f"{path}: cannot read its pieces ({type(e).__name__}: {e})") from None
    return []


def _hull(points: np.ndarray):
    """scipy's (qhull's) convex hull: volume and facet equations without trimesh's mesh bookkeeping
    (10x faster; a folder of cached meshes loads in milliseconds each)."""
    from scipy.spatial import ConvexHull

    return ConvexHull(np.asarray(points, np.float64))


def is_convex(mesh: trimesh.Trimesh) -> bool:
    """Whether the mesh is its own convex hull: every vertex and every face centre lies on the hull's
    boundary within 2 % of its size (a dent no finger uses). Face centres matter: a U-shaped prism
    has all its vertices on its hull, but not its inner walls."""
    points = np.vstack([mesh.vertices, mesh.triangles_center]) if len(mesh.faces) else np.asarray(mesh.vertices)
    try:
        hull = _hull(mesh.vertices)  # the same hull as with the face centres, which lie inside it
    except Exception:  # qhull refuses flat or too few points
        return False
    depth = -(points @ hull.equations[:, :3].T + hull.equations[:, 3]).max(axis=1)  # distance inside the boundary
    return bool(hull.volume > 0 and depth.max() <= _CONVEX_TOL * float(np.ptp(points, axis=0).max()))


def clean_parts(parts: Sequence[np.ndarray], fallback: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each part reduced to its hull's vertices; degenerate parts (no hull) and parts under
    :data:`MIN_PART_FRACTION` of the total volume dropped; ``fallback``'s hull when none is left."""
    hulls = []
    for p in parts:
        p = np.asarray(p, np.float64)
        try:
            h = _hull(p)
        except Exception:  # qhull: flat or collinear points
            continue
        if len(h.vertices) >= 4 and h.volume > 0:
            hulls.append((p[h.vertices], h.volume))
    total = sum(v for _, v in hulls)
    kept = tuple(p for p, v in hulls if v >= MIN_PART_FRACTION * total)
    return kept or (np.asarray(fallback, np.float64)[_hull(fallback).vertices],)


def check_collision(collision: str) -> str:
    """``collision`` if it is one of :data:`~mgrobot.sim.constants.COLLISIONS`, else a one-line error."""
    if collision not in COLLISIONS:
        raise DataError(f"--collision {collision!r}: expected one of {', '.join(COLLISIONS)}")
    return collision
