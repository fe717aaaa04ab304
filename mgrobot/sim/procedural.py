"""A seeded generator of thousands of distinct objects: ``--objects procedural[:N[:SEED]]``.

The embedded sets are a few dozen primitives; what a network learns from them does not carry over
to real shapes. This generator follows Tobin et al. 2018 (random unions of convex primitives) and
adds the families real households have and primitives lack: handled objects (mugs, pans, hammers,
spatulas, drills), thin flat objects, rings and hooks, long slender tools, soft-looking blobs, and
a share of deliberately ungraspable ones (wider than the 85 mm opening everywhere, or flatter than
the fingertips can reach under). The families and ranges are this module's own, wider than the
development evaluation sets'.

Every object is a union of convex parts, so collisions are exact with no decomposition. Object k
depends only on ``(seed, k)``: :class:`ProceduralSet` is a lazy sequence that builds a model when
it is indexed (and keeps a bounded number), so a collector worker starts in milliseconds however
large the set. Part points are rounded to 1 µm before their hulls are taken, so a last-bit
difference in a machine's trigonometry cannot change a mesh: the same (seed, k) gives the same
float32 vertices, faces and :attr:`~mgrobot.sim.objects.ObjectModel.mesh_hash` everywhere.
"""

from __future__ import annotations

import math
import re
from collections import OrderedDict
from collections.abc import Sequence
from functools import lru_cache

import cv2
import numpy as np
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError

from mgrobot.sim.constants import MAX_OPENING, PROCEDURAL, PROCEDURAL_SIZE
from mgrobot.sim.objects import (MAX_MASS, MIN_MASS, ObjectModel, box, capsule, frustum, hsv_to_rgb, lying_cylinder,
                                 ngon, prism, ring)

__all__ = ["DEFAULT_SEED", "FAMILIES", "MAX_DIAGONAL", "MAX_EXTENT", "MAX_HEIGHT", "MAX_SIZE", "ProceduralSet",
           "build_object", "graspable", "object_from_id", "object_id", "parse_spec"]

DEFAULT_SEED = 0
MAX_SIZE = 1_000_000
MAX_EXTENT = 0.28  # m, longest horizontal side: the 0.4 m workspace less its 2 cm margins, with room to spare
MAX_HEIGHT = 0.20  # m; the camera is 0.75 m up and the gripper starts 3 cm above the highest point
MAX_DIAGONAL = 0.34  # m: an object fits the workspace (less its margins) however it comes to rest
QUANTUM = 1e-6  # m: part points are rounded to this grid before their hulls are taken
_SALT = 0x6D67_7072  # keeps the objects' random streams apart from the collector's [seed, id, attempt]

#: Family → share of the set. ``tobin``: random unions of 2–6 convex primitives; ``wide``: too wide to grasp.
FAMILIES = {"tobin": 24, "primitive": 10, "mug": 7, "pan": 5, "hammer": 6, "spatula": 5, "drill": 5, "flat": 9,
            "ring": 6, "hook": 5, "slender": 8, "blob": 7, "wide": 3}
_NAMES = tuple(FAMILIES)
_WEIGHTS = np.array([FAMILIES[n] for n in _NAMES], float) / sum(FAMILIES.values())


def parse_spec(spec: str) -> tuple[int, int] | None:
    """(size, seed) of ``procedural``, ``procedural:N`` or ``procedural:N:SEED``; None for any other spec."""
    if spec != PROCEDURAL and not spec.startswith(PROCEDURAL + ":"):
        return None
    fields = spec.split(":")[1:]
    usage = "expected procedural, procedural:N or procedural:N:SEED"
    if len(fields) > 2:
        raise DataError(f"objects {spec!r}: {usage}")
    if not all(re.fullmatch(r"\d+", f) for f in fields):
        raise DataError(f"objects {spec!r}: N and SEED must be non-negative whole numbers ({usage})")
    size = int(fields[0]) if fields else PROCEDURAL_SIZE
    seed = int(fields[1]) if len(fields) > 1 else DEFAULT_SEED
    if not 1 <= size <= MAX_SIZE:
        raise DataError(f"objects {spec!r}: N = {size} objects, expected 1..{MAX_SIZE}")
    return size, seed


class ProceduralSet(Sequence):
    """Objects ``0 .. size-1`` of the generator with ``seed``, built on demand and memoised (``keep`` at most)."""

    def __init__(self, size: int = PROCEDURAL_SIZE, seed: int = DEFAULT_SEED, keep: int = 256):
        if not 1 <= size <= MAX_SIZE:
            raise DataError(f"procedural set size {size}: expected 1..{MAX_SIZE}")
        if seed < 0:
            raise DataError(f"procedural set seed {seed}: must be non-negative")
        self.size, self.seed, self.keep = int(size), int(seed), int(keep)
        self._memo: OrderedDict[int, ObjectModel] = OrderedDict()

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(self.size))]
        k = int(k)
        if k < 0:
            k += self.size
        if not 0 <= k < self.size:
            raise IndexError(f"procedural object {k}: the set has {self.size}")
        model = self._memo.get(k)
        if model is None:
            model = self._memo[k] = build_object(self.seed, k)
            while len(self._memo) > self.keep:
                self._memo.popitem(last=False)
        else:
            self._memo.move_to_end(k)
        return model

    def __repr__(self) -> str:
        return f"ProceduralSet(size={self.size}, seed={self.seed})"


def object_id(seed: int, k: int, kind: str) -> str:
    """``procedural-K-kind`` (seed 0) or ``procedural-sSEED-K-kind``: the seed is in the id so ids never collide."""
    return f"{PROCEDURAL}-{k:05d}-{kind}" if seed == DEFAULT_SEED else f"{PROCEDURAL}-s{seed}-{k:05d}-{kind}"


def object_from_id(obj_id: str) -> ObjectModel:
    """Rebuild a generated object from its id alone (``procedural[-sSEED]-K-kind``), e.g. to draw a recording."""
    m = re.fullmatch(rf"{PROCEDURAL}(?:-s(\d+))?-(\d+)-[a-z_]+", obj_id)
    if m is None:
        raise DataError(f"{obj_id!r} is not a procedural object id")
    model = build_object(int(m.group(1) or DEFAULT_SEED), int(m.group(2)))
    if model.id != obj_id:
        raise DataError(f"{obj_id!r}: object {m.group(2)} of that seed is {model.id!r}")
    return model


def build_object(seed: int, k: int) -> ObjectModel:
    """Object ``k`` of the generator with ``seed``: a function of (seed, k) alone."""
    rng = np.random.default_rng([int(seed), int(k), _SALT])
    family = _NAMES[int(rng.choice(len(_NAMES), p=_WEIGHTS))]
    kind, parts, density = _MAKERS[family](rng)
    return _assemble(object_id(seed, k, kind), family, parts, density, rng, smooth=family == "blob")


# ---------------------------------------------------------------- assembling


def _assemble(obj_id: str, family: str, parts: list[np.ndarray], density: float, rng: np.random.Generator,
              smooth: bool) -> ObjectModel:
    """Centre the parts on their bounding box, shrink what would not fit the workspace, take each part's hull."""
    pts = np.vstack(parts)
    lo, hi = pts.min(0), pts.max(0)
    ext = hi - lo
    shrink = min(1.0, MAX_EXTENT / max(ext[0], ext[1]), MAX_HEIGHT / ext[2], MAX_DIAGONAL / float(np.linalg.norm(ext)))
    mid = (lo + hi) / 2
    verts, faces, hulls, volume, offset = [], [], [], 0.0, 0
    for p in parts:
        q = np.round((p - mid) * shrink / QUANTUM) * QUANTUM
        v, f, vol = _hull(q)
        verts.append(v)
        faces.append(f + offset)
        hulls.append(v)
        volume += vol
        offset += len(v)
    mass = float(np.clip(density * volume, MIN_MASS, MAX_MASS))
    sat, val = (0.35, 0.6) if smooth else (0.5, 0.9)
    rgb = hsv_to_rgb(float(rng.uniform(0, 1)), float(rng.uniform(sat, sat + 0.4)), float(rng.uniform(val, 0.95)))
    return ObjectModel(obj_id, PROCEDURAL, np.vstack(verts), np.vstack(faces), tuple(hulls), mass, (*rgb, 1.0),
                       smooth=smooth, source=f"{PROCEDURAL}:{family}")


def _hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(vertices, outward-wound triangles, volume) of the convex hull; vertices keep their input order."""
    h = ConvexHull(points)
    index = np.full(len(points), -1, np.int64)
    index[h.vertices] = np.arange(len(h.vertices))
    tri = h.simplices
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), h.equations[:, :3]) < 0
    tri = np.where(flip[:, None], tri[:, [0, 2, 1]], tri)
    return points[h.vertices], index[tri], float(h.volume)


# ---------------------------------------------------------------- building blocks


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


@lru_cache(maxsize=None)
def _unit_sphere(subdivisions: int) -> np.ndarray:
    pts = trimesh.creation.icosphere(subdivisions=subdivisions).vertices
    return np.array(pts, float, copy=True)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def _yaw(points: np.ndarray, angle: float, at=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + at


def _ellipsoid(a: float, b: float, c: float, subdivisions: int = 2) -> np.ndarray:
    return _unit_sphere(subdivisions) * [a, b, c]


def _tube(path: np.ndarray, r: float, z: float = 0.0, sides: int = 10) -> list[np.ndarray]:
    """A round bar of radius ``r`` along a polyline in the plane z = ``z``: one convex piece per segment."""
    t = np.arange(sides) * 2 * math.pi / sides
    parts = []
    for p0, p1 in zip(path[:-1], path[1:]):
        if np.linalg.norm(p1 - p0) < 1e-4:
            continue
        d = (p1 - p0) / np.linalg.norm(p1 - p0)
        n = np.array([-d[1], d[0], 0.0])
        circle = r * (np.cos(t)[:, None] * n + np.sin(t)[:, None] * [0, 0, 1])
        parts.append(np.vstack([circle + [*p0, z], circle + [*p1, z]]))
    return parts


def _arc(radius: float, a0: float, a1: float, n: int, centre=(0.0, 0.0)) -> np.ndarray:
    a = np.linspace(a0, a1, n + 1)
    return np.c_[np.cos(a), np.sin(a)] * radius + centre


def _primitive(rng: np.random.Generator, s: float) -> np.ndarray:
    """One convex primitive of characteristic size ``s``, centred at the origin, axis-aligned."""
    kind = int(rng.integers(6))
    d = [s * _u(rng, 0.3, 1.0) for _ in range(3)]
    if kind == 0:
        return box(*d)
    if kind == 1:
        return frustum(d[0] / 2, d[0] / 2 * _u(rng, 0.5, 1.0), d[2], -d[2] / 2, n=16)
    if kind == 2:
        return _ellipsoid(d[0] / 2, d[1] / 2, d[2] / 2, 1)
    if kind == 3:
        return prism(ngon(d[0] / 2, int(rng.integers(3, 8)), _u(rng, 0, math.pi)), d[2], -d[2] / 2)
    if kind == 4:
        return capsule(d[1] / 4, d[0])
    return rng.uniform(-0.5, 0.5, (int(rng.integers(6, 14)), 3)) * d  # a random convex polytope


# ---------------------------------------------------------------- families: (kind, parts, density kg/m³)


def _tobin(rng):
    s = _u(rng, 0.03, 0.10)
    parts = [_primitive(rng, s) @ _rotation(rng)]
    for _ in range(int(rng.integers(1, 6))):
        host = parts[int(rng.integers(len(parts)))]
        centre = (host.max(0) + host.min(0)) / 2
        anchor = host[int(rng.integers(len(host)))]
        parts.append(_primitive(rng, s) @ _rotation(rng) + centre + (anchor - centre) * _u(rng, 0.4, 1.0))
    return "union", parts, _u(rng, 200, 900)


def _one_primitive(rng):
    kind = ("box", "cylinder", "can", "ball", "egg", "capsule", "prism", "cone")[int(rng.integers(8))]
    if kind == "box":
        parts = [box(_u(rng, 0.015, 0.12), _u(rng, 0.015, 0.16), _u(rng, 0.012, 0.12))]
    elif kind in ("cylinder", "can"):
        r = _u(rng, 0.01, 0.055)
        parts = [frustum(r, r, _u(rng, 0.02, 0.16))] if kind == "can" else [lying_cylinder(r, _u(rng, 0.04, 0.2))]
    elif kind == "ball":
        r = _u(rng, 0.012, 0.05)
        parts = [_ellipsoid(r, r, r)]
    elif kind == "egg":
        parts = [_ellipsoid(_u(rng, 0.015, 0.06), _u(rng, 0.015, 0.05), _u(rng, 0.01, 0.04))]
    elif kind == "capsule":
        parts = [capsule(_u(rng, 0.008, 0.03), _u(rng, 0.02, 0.14))]
    elif kind == "prism":
        parts = [prism(ngon(_u(rng, 0.012, 0.05), int(rng.integers(3, 9)), _u(rng, 0, math.pi)), _u(rng, 0.015, 0.12))]
    else:
        r = _u(rng, 0.015, 0.05)
        parts = [frustum(r, r * _u(rng, 0.05, 0.7), _u(rng, 0.02, 0.12))]
    return kind, parts, _u(rng, 150, 1000)


def _mug(rng):
    r, h, wall = _u(rng, 0.025, 0.05), _u(rng, 0.05, 0.13), _u(rng, 0.003, 0.008)
    parts = ring(r - wall, r, h, segments=int(rng.integers(12, 19))) + [frustum(r - wall / 2, r - wall / 2, 0.005)]
    if rng.uniform() < 0.2:
        return "cup", parts, _u(rng, 400, 1500)
    d, hh, t, w = _u(rng, 0.012, 0.035), h * _u(rng, 0.35, 0.8), _u(rng, 0.005, 0.012), _u(rng, 0.007, 0.016)
    zc = h * _u(rng, 0.4, 0.6)
    x0, x1 = r - wall / 2, r + d
    parts += [box(x1 - x0, w, t, ((x0 + x1) / 2, 0, zc + hh / 2 - t / 2)),
              box(x1 - x0, w, t, ((x0 + x1) / 2, 0, zc - hh / 2 + t / 2)),
              box(t, w, hh, (x1 - t / 2, 0, zc))]
    return "mug", parts, _u(rng, 400, 1500)


def _pan(rng):
    r, wall_h, wall = _u(rng, 0.045, 0.11), _u(rng, 0.015, 0.055), _u(rng, 0.003, 0.007)
    length = min(_u(rng, 0.07, 0.18), MAX_EXTENT - 2 * r - 0.005)
    w, t = _u(rng, 0.014, 0.03), _u(rng, 0.008, 0.02)
    z = _u(rng, 0.3, 1.0) * wall_h - t / 2
    parts = ring(r - wall, r, wall_h, segments=int(rng.integers(14, 21))) + [frustum(r, r, 0.004)]
    parts.append(box(length, w, t, (r - 0.002 + length / 2, 0, max(z, 0.0) + t / 2)))
    return ("pot" if wall_h > 0.04 else "pan"), parts, _u(rng, 500, 1500)


def _hammer(rng):
    length, rh = _u(rng, 0.15, 0.30), _u(rng, 0.008, 0.018)
    head, c = _u(rng, 0.05, 0.13), _u(rng, 0.016, 0.035)
    parts = [lying_cylinder(rh, length, n=16) if rng.uniform() < 0.6 else box(length, 2 * rh, 2 * rh * _u(rng, 0.7, 1))]
    x = length / 2 - c / 2
    parts.append(box(c, head * _u(rng, 0.5, 0.7), c, (x, head * 0.2, 0)))
    parts.append(prism(np.array([[-c / 2, 0], [c / 2, 0], [c * 0.15, -head * _u(rng, 0.3, 0.5)],
                                 [-c * 0.15, -head * _u(rng, 0.3, 0.5)]]) + [x, head * 0.2 - head * 0.3], c * 0.8,
                       -c * 0.4))
    return "hammer", parts, _u(rng, 500, 1200)


def _spatula(rng):
    length, t, w = _u(rng, 0.09, 0.20), _u(rng, 0.007, 0.016), _u(rng, 0.012, 0.022)
    parts = [box(length, w, t, (-length / 2, 0, t / 2))]
    if rng.uniform() < 0.35:  # a spoon or ladle: a shallow bowl on the handle
        a, b = _u(rng, 0.02, 0.05), _u(rng, 0.015, 0.04)
        parts.append(_ellipsoid(a, b, _u(rng, 0.006, 0.015)) + [a * 0.9, 0, 0.008])
        return "spoon", parts, _u(rng, 400, 1200)
    bl, bw, bt = _u(rng, 0.04, 0.11), _u(rng, 0.035, 0.11), _u(rng, 0.0015, 0.005)
    parts.append(box(0.03, w, t * 0.7, (0.01, 0, t * 0.35)))
    parts.append(box(bl, bw, bt, (0.02 + bl / 2, 0, bt / 2)))
    return "spatula", parts, _u(rng, 400, 1200)


def _drill(rng):
    lb, wb, th = _u(rng, 0.11, 0.20), _u(rng, 0.04, 0.065), _u(rng, 0.04, 0.07)
    lg, wg = _u(rng, 0.07, 0.12), _u(rng, 0.028, 0.045)
    xg, tilt = lb * _u(rng, -0.3, 0.1), _u(rng, -0.35, 0.05)
    rc, lc = _u(rng, 0.007, min(0.016, th / 2 - 0.004)), _u(rng, 0.02, 0.06)
    parts = [box(lb, wb, th), lying_cylinder(rc, lc, n=16) + [lb / 2 + lc / 2 - 0.002, 0, 0]]
    grip = _yaw(box(wg, lg, th * 0.8, (0, -lg / 2, 0)), tilt, (xg, -wb / 2 + 0.008, 0))
    parts.append(grip)
    foot = grip[np.argsort(grip[:, 1])[:4]].mean(0)
    parts.append(box(_u(rng, 0.055, 0.09), _u(rng, 0.025, 0.045), th * _u(rng, 1.0, 1.2), (foot[0], foot[1], 0)))
    return "drill", parts, _u(rng, 400, 900)


def _flat(rng):
    kind = ("plate", "card", "book", "coaster", "tray", "lid")[int(rng.integers(6))]
    if kind == "plate":
        r = _u(rng, 0.05, 0.12)
        return kind, [frustum(r * 0.7, r, _u(rng, 0.004, 0.015), n=32)], _u(rng, 800, 2200)
    if kind == "card":
        return kind, [box(_u(rng, 0.05, 0.10), _u(rng, 0.03, 0.07), _u(rng, 0.0015, 0.005))], _u(rng, 600, 1400)
    if kind == "book":
        return kind, [box(_u(rng, 0.10, 0.25), _u(rng, 0.08, 0.18), _u(rng, 0.008, 0.05))], _u(rng, 300, 700)
    if kind == "coaster":
        r = _u(rng, 0.03, 0.06)
        return kind, [frustum(r, r, _u(rng, 0.002, 0.009), n=24)], _u(rng, 300, 1200)
    if kind == "tray":
        x, y, h, t = _u(rng, 0.08, 0.22), _u(rng, 0.06, 0.16), _u(rng, 0.008, 0.025), _u(rng, 0.003, 0.006)
        return kind, [box(x, y, t, (0, 0, t / 2)), box(t, y, h, (-x / 2, 0, h / 2)), box(t, y, h, (x / 2, 0, h / 2)),
                      box(x, t, h, (0, -y / 2, h / 2)), box(x, t, h, (0, y / 2, h / 2))], _u(rng, 300, 1000)
    r, rim = _u(rng, 0.03, 0.07), _u(rng, 0.006, 0.015)
    return kind, ring(r - 0.003, r, rim, segments=16) + [frustum(r, r, 0.003, rim - 0.003)], _u(rng, 400, 1200)


def _ring(rng):
    kind = ("torus", "band", "bangle")[int(rng.integers(3))]
    big, small = _u(rng, 0.02, 0.065), _u(rng, 0.003, 0.012)
    if kind == "band":  # a tape roll, a washer, a napkin ring: rectangular cross-section
        wall = _u(rng, 0.003, min(0.03, big * 0.6))
        return kind, ring(big - wall, big, _u(rng, 0.005, 0.05), segments=int(rng.integers(12, 19))), _u(rng, 300, 1500)
    n = int(rng.integers(12, 19))
    gap = _u(rng, 0.3, 0.9) if kind == "bangle" else 0.0  # an open bangle or clamp: a gap in the ring
    return kind, _tube(_arc(big, gap / 2, 2 * math.pi - gap / 2, n), small), _u(rng, 400, 2500)


def _hook(rng):
    r, shaft, bend = _u(rng, 0.003, 0.008), _u(rng, 0.04, 0.15), _u(rng, 0.012, 0.04)
    sweep = _u(rng, 0.8, 1.4) * math.pi
    path = np.vstack([[[0, shaft]], _arc(bend, math.pi, math.pi + sweep, 8, (bend, 0.0))])
    if rng.uniform() < 0.4:  # an S-hook: a second bend at the top
        top = _arc(bend * _u(rng, 0.6, 1.0), 0, sweep, 8)
        top = top - top[0] + [0, shaft]
        return "s_hook", _tube(np.vstack([top[::-1], path[1:]]), r), _u(rng, 500, 2500)
    return "hook", _tube(path, r), _u(rng, 500, 2500)


def _slender(rng):
    kind = ("screwdriver", "pen", "wrench", "knife", "rod", "brush")[int(rng.integers(6))]
    if kind == "screwdriver":
        lh, rh, ls, rs = _u(rng, 0.06, 0.12), _u(rng, 0.009, 0.018), _u(rng, 0.05, 0.15), _u(rng, 0.002, 0.005)
        return kind, [lying_cylinder(rh, lh, n=8) + [-lh / 2, 0, 0],
                      lying_cylinder(rs, ls, n=10) + [ls / 2, 0, 0]], _u(rng, 500, 1500)
    if kind == "pen":
        return kind, [capsule(_u(rng, 0.004, 0.009), _u(rng, 0.10, 0.17))], _u(rng, 400, 1200)
    if kind == "rod":
        return kind, [lying_cylinder(_u(rng, 0.003, 0.015), _u(rng, 0.12, 0.28), n=12)], _u(rng, 300, 2500)
    if kind == "knife":
        lh, lb = _u(rng, 0.07, 0.12), _u(rng, 0.06, 0.16)
        th, bw, bt = _u(rng, 0.01, 0.02), _u(rng, 0.012, 0.035), _u(rng, 0.0015, 0.003)
        blade = prism(np.array([[0, -bw / 2], [lb, -bw / 2], [lb, -bw / 2 + bw * 0.15], [0, bw / 2]]), bt)
        return kind, [box(lh, th * 1.4, th, (-lh / 2, 0, th / 2)), blade], _u(rng, 500, 1500)
    if kind == "brush":
        lh, w = _u(rng, 0.10, 0.20), _u(rng, 0.006, 0.014)
        hb = _u(rng, 0.01, 0.03)
        return kind, [box(lh, w, w, (0, 0, w / 2)),
                      box(_u(rng, 0.02, 0.06), _u(rng, 0.015, 0.06), hb, (lh / 2, 0, hb / 2))], _u(rng, 300, 900)
    length, w, t = _u(rng, 0.10, 0.25), _u(rng, 0.01, 0.025), _u(rng, 0.004, 0.009)
    jaw, open_ = w * _u(rng, 1.4, 2.2), w * _u(rng, 0.6, 1.0)
    prong = (jaw * 2 - open_) / 4  # the open end: two prongs either side of the jaw's opening
    parts = [box(length, w, t)]
    parts += [box(jaw, prong, t, (length / 2 + jaw / 2 - 0.002, side * (open_ + prong) / 2, 0)) for side in (-1, 1)]
    parts += [p + [-length / 2 - jaw * 0.8, 0, 0] for p in ring(jaw * 0.45, jaw, t, -t / 2, segments=12)]
    return kind, parts, _u(rng, 2000, 6000)


def _blob(rng):
    s = _u(rng, 0.018, 0.05)
    sag = _u(rng, 0.45, 0.9)
    centre, parts = np.zeros(3), []
    for _ in range(int(rng.integers(2, 7))):
        lobe = _unit_sphere(2) * [s * _u(rng, 0.6, 1.2), s * _u(rng, 0.6, 1.2), s * _u(rng, 0.6, 1.2) * sag]
        lobe = lobe * (1 + 0.1 * np.sin(lobe @ rng.normal(0, 60, 3) + _u(rng, 0, 6)))[:, None]
        parts.append(lobe @ _yaw(np.eye(3), _u(rng, 0, 2 * math.pi)) + centre)
        step = rng.normal(0, 1, 3) * [1, 1, 0.2]
        centre = centre + step / np.linalg.norm(step) * s * _u(rng, 0.5, 0.9)
    return "blob", parts, _u(rng, 150, 700)


def _wide(rng):
    kind = ("crate", "drum", "ball", "slab")[int(rng.integers(4))]
    if kind == "crate":
        return kind, [box(_u(rng, 0.095, 0.2), _u(rng, 0.095, 0.2), _u(rng, 0.04, 0.15))], _u(rng, 80, 300)
    if kind == "drum":
        r = _u(rng, 0.05, 0.09)
        return kind, [frustum(r, r, _u(rng, 0.04, 0.15), n=32)], _u(rng, 80, 300)
    if kind == "ball":
        r = _u(rng, 0.05, 0.07)
        return kind, [_ellipsoid(r, r, r)], _u(rng, 60, 200)
    return kind, [prism(ngon(_u(rng, 0.065, 0.12), int(rng.integers(5, 9)), _u(rng, 0, 1)), _u(rng, 0.03, 0.08))], \
        _u(rng, 80, 300)


_MAKERS = {"tobin": _tobin, "primitive": _one_primitive, "mug": _mug, "pan": _pan, "hammer": _hammer,
           "spatula": _spatula, "drill": _drill, "flat": _flat, "ring": _ring, "hook": _hook, "slender": _slender,
           "blob": _blob, "wide": _wide}


# ---------------------------------------------------------------- graspability


def graspable(model: ObjectModel, opening: float = MAX_OPENING, finger: float = 0.01, pad: float = 0.02,
              min_height: float = 0.006, tol_deg: float = 25.0, res: float = 0.002, angles: int = 12) -> bool:
    """A geometric estimate from the top-down footprint: can a pair of ``pad``-wide fingers close on a run
    of the object (at least ``min_height`` tall) narrower than ``opening``, with ``finger`` of free table
    outside it and sides within ``tol_deg`` of square to the closing line (no squeezing a ball's cap)?

    Each convex part is drawn as its footprint filled with its top height; the estimate ignores
    friction and weight, so it says what the gripper could close on, not what it will lift.
    """
    pts = np.vstack(model.parts)
    lo = pts.min(0)
    margin = int(math.ceil((finger + opening) / res)) + 2
    size = np.ceil((pts.max(0) - lo)[:2] / res).astype(int) + 2 * margin
    height = np.zeros((size[1], size[0]), np.float32)
    for part in model.parts:
        xy = np.round((part[:, :2] - lo[:2]) / res).astype(np.int32) + margin
        layer = np.zeros_like(height)
        cv2.fillConvexPoly(layer, cv2.convexHull(xy), float(part[:, 2].max() - lo[2]))
        height = np.maximum(height, layer)
    if height.max() < min_height:
        return False
    solid = (height > 1e-4).astype(np.uint8)
    tall = (height >= min_height).astype(np.uint8)
    rows, gap, width = int(round(pad / res)), int(math.ceil(finger / res)), opening / res
    slope = math.tan(math.radians(tol_deg))
    centre = (size[0] / 2, size[1] / 2)
    for a in np.arange(angles) * 180.0 / angles:
        m = cv2.getRotationMatrix2D(centre, float(a), 1.0)
        s = cv2.warpAffine(solid, m, tuple(size), flags=cv2.INTER_NEAREST) > 0
        t = cv2.warpAffine(tall, m, tuple(size), flags=cv2.INTER_NEAREST) > 0
        for r in np.flatnonzero(t.any(1)):
            if _band_graspable(s[max(0, r - rows // 2): r + rows // 2 + 1], t[r], gap, width, slope):
                return True
    return False


def _band_graspable(band: np.ndarray, tall: np.ndarray, gap: int, width: float, slope: float) -> bool:
    """Does a run of the band's union (the finger pads' sweep) fit between the fingers, square enough?"""
    union = band.any(0)
    edges = np.flatnonzero(np.diff(np.r_[0, union.astype(np.int8), 0]))
    starts, ends = edges[::2], edges[1::2]
    for i, (a, b) in enumerate(zip(starts, ends)):
        free_before = a - ends[i - 1] if i else gap
        free_after = starts[i + 1] - b if i + 1 < len(starts) else gap
        if b - a >= width or free_before < gap or free_after < gap or not tall[a:b].any():
            continue
        seg = band[:, a:b]
        have = seg.any(1)
        first = np.argmax(seg, 1)[have]
        last = (b - a - 1 - np.argmax(seg[:, ::-1], 1))[have]
        allowed = slope * (np.ptp(np.flatnonzero(have)) + 1) + 1
        if np.ptp(first) <= allowed and np.ptp(last) <= allowed:
            return True
    return False
