"""Object models: the embedded procedural sets and a loader for folders of mesh files.

Every object is an :class:`ObjectModel`: a render mesh, a collision shape given as a list of convex
parts, a mass and a colour. The procedural sets are generated from fixed seeds, so they need no
download and every machine builds bit-identical meshes (same ids, same content hashes). Non-convex
procedural shapes (stars, letters, mugs, rings) are built *as* unions of convex parts, which is
exact and ~10⁴× faster than running a decomposition such as CoACD on them afterwards.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mgdata.errors import DataError

from mgrobot.sim.collision import check_collision, clean_parts, decompose, decompose_many, file_pieces, is_convex
from mgrobot.sim.constants import AUTO_METRES_MAX, AUTO_MM_MIN, PROCEDURAL, SET_NAMES, UNITS

MESH_SUFFIXES = (".obj", ".stl", ".glb")
MIN_MASS = 0.02  # kg; lighter objects get kicked away by the fingers (docs/DESIGN.md §5)
MAX_MASS = 0.4
_SET_SEEDS = {"train": 35, "household": 16, "adversarial": 8, "blocks": 4}


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One graspable object. ``vertices``/``faces`` render it; ``parts`` (convex vertex sets) collide.

    Coordinates are metres in the object frame, already multiplied by ``scale`` (recorded so a
    mesh read in millimetres stays traceable to its file). ``rest_quat`` (w, x, y, z) is the
    orientation it is dropped in; yaw is randomised on top of it.
    """

    id: str
    set: str
    vertices: np.ndarray
    faces: np.ndarray
    parts: tuple[np.ndarray, ...]
    mass: float
    color: tuple[float, float, float, float]
    scale: float = 1.0
    smooth: bool = False
    source: str = ""
    rest_quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mesh_hash: str = ""  # sha256 of the float32 vertex and int32 face bytes as generated / as read from file

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, np.float32)
        f = np.ascontiguousarray(self.faces, np.int32)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "parts", tuple(np.ascontiguousarray(p, np.float32) for p in self.parts))
        if not self.mesh_hash:
            object.__setattr__(self, "mesh_hash", mesh_digest(v, f))

    @property
    def extents(self) -> np.ndarray:
        """Axis-aligned size (m) in the rest orientation."""
        pts = Rotation.from_quat(np.roll(self.rest_quat, -1)).apply(self.vertices)
        return pts.max(0) - pts.min(0)

    def __repr__(self) -> str:
        e = self.extents * 100
        return (f"ObjectModel({self.id!r}, set={self.set!r}, {e[0]:.1f}x{e[1]:.1f}x{e[2]:.1f} cm, "
                f"{self.mass * 1000:.0f} g, {len(self.parts)} part(s))")


def mesh_digest(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Content hash of a mesh: sha256 over its float32 vertex and int32 face bytes."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.int32)
    return hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()


# ---------------------------------------------------------------- convex part primitives


def box(sx, sy, sz, at=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The 8 corners of an axis-aligned box of size (sx, sy, sz) centred at ``at``."""
    c = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)])
    return c * [sx, sy, sz] + at


def prism(poly: np.ndarray, height: float, z0: float = 0.0) -> np.ndarray:
    """Extrude a convex 2-D polygon (N×2) along z from z0 to z0 + height."""
    poly = np.asarray(poly, float)
    n = len(poly)
    return np.vstack([np.c_[poly, np.full(n, z0)], np.c_[poly, np.full(n, z0 + height)]])


def ngon(r: float, n: int, phase: float = 0.0) -> np.ndarray:
    """A regular n-gon of circumradius r (N×2), first corner at angle ``phase``."""
    a = phase + np.arange(n) * 2 * math.pi / n
    return np.c_[np.cos(a), np.sin(a)] * r


def frustum(r0: float, r1: float, h: float, z0: float = 0.0, n: int = 24) -> np.ndarray:
    """An upright (truncated) cone: radius r0 at z0, r1 at z0 + h."""
    return np.vstack([np.c_[ngon(r0, n), np.full(n, z0)], np.c_[ngon(r1, n), np.full(n, z0 + h)]])


def lying_cylinder(r: float, length: float, n: int = 24) -> np.ndarray:
    """Axis along x, resting on its side."""
    circle = ngon(r, n)
    return np.vstack([np.c_[np.full(n, -length / 2), circle], np.c_[np.full(n, length / 2), circle]])


def ellipsoid(a: float, b: float, c: float) -> np.ndarray:
    """Points of an ellipsoid with semi-axes (a, b, c) (a 162-vertex icosphere, scaled)."""
    return trimesh.creation.icosphere(subdivisions=2).vertices * [a, b, c]


def capsule(r: float, length: float) -> np.ndarray:
    """A capsule along x: two spheres of radius r ``length`` apart (its hull is the capsule)."""
    s = trimesh.creation.icosphere(subdivisions=2).vertices * r
    return np.vstack([s + [-length / 2, 0, 0], s + [length / 2, 0, 0]])


def _rounded_box(sx, sy, sz, r) -> np.ndarray:
    s = trimesh.creation.icosphere(subdivisions=1).vertices * r
    corners = box(sx - 2 * r, sy - 2 * r, sz - 2 * r)
    return np.vstack([s + c for c in corners])


def ring(r_in: float, r_out: float, h: float, z0: float = 0.0, segments: int = 12,
          gap: tuple[float, float] | None = None) -> list[np.ndarray]:
    """A hollow ring (mug wall, tape roll) as ``segments`` convex wedges; ``gap`` = (start, end) rad left open."""
    parts = []
    edges = np.linspace(0, 2 * math.pi, segments + 1)
    for a0, a1 in zip(edges[:-1], edges[1:]):
        mid = (a0 + a1) / 2
        if gap and gap[0] <= mid <= gap[1]:
            continue
        pts = [[r * math.cos(a), r * math.sin(a)] for a in (a0, a1) for r in (r_in, r_out)]
        parts.append(prism(np.array(pts), h, z0))
    return parts


def _star(n: int, r_out: float, r_in: float, h: float) -> list[np.ndarray]:
    """An n-pointed star prism: a central n-gon and one convex triangle prism per point."""
    inner = ngon(r_in, n, phase=math.pi / n)
    parts = [prism(inner, h)]
    for k in range(n):
        tip = r_out * np.array([math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n)])
        parts.append(prism(np.array([inner[k - 1], inner[k], tip]), h))
    return parts


def _arc(radius: float, sweep: float, thick: tuple[float, float], n: int) -> list[np.ndarray]:
    """A banana-like bent chain of ellipsoid segments in the xy plane."""
    parts = []
    for k in range(n):
        a = -sweep / 2 + sweep * k / (n - 1)
        taper = 1.0 - 0.45 * abs(2 * k / (n - 1) - 1)
        seg = ellipsoid(radius * sweep / n * 0.75, thick[0] * taper, thick[1] * taper)
        rot = Rotation.from_euler("z", a).apply(seg)
        parts.append(rot + [radius * math.sin(a), radius * (1 - math.cos(a)), 0.0])
    return parts


# ---------------------------------------------------------------- assembling models


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, float))


def _centre(parts: list[np.ndarray]) -> list[np.ndarray]:
    """Move the parts so the object frame sits at the centre of its bounding box."""
    pts = np.vstack(parts)
    mid = (pts.max(0) + pts.min(0)) / 2
    return [p - mid for p in parts]


def _model(obj_id: str, set_name: str, family: str, parts: list[np.ndarray], density: float,
           rng: np.random.Generator) -> ObjectModel:
    parts = _centre(parts)
    hulls = [_hull(p) for p in parts]
    verts, faces, offset = [], [], 0
    for h in hulls:
        verts.append(h.vertices)
        faces.append(h.faces + offset)
        offset += len(h.vertices)
    volume = sum(h.volume for h in hulls)
    mass = float(np.clip(density * volume, MIN_MASS, MAX_MASS))
    hue = rng.uniform(0, 1)
    rgb = np.array(hsv_to_rgb(hue, rng.uniform(0.55, 0.9), rng.uniform(0.55, 0.95)))
    return ObjectModel(obj_id, set_name, np.vstack(verts), np.vstack(faces), tuple(h.vertices for h in hulls),
                       mass, (*rgb.tolist(), 1.0), source=f"procedural:{family}")


def hsv_to_rgb(h: float, s: float, v: float) -> tuple[float, float, float]:
    """HSV in [0, 1] to RGB in [0, 1]: the object colours of every set."""
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _train_family(name: str, rng: np.random.Generator) -> list[np.ndarray]:
    """Convex primitives, 3DNet-like in size: the training objects."""
    if name == "box":
        return [box(_u(rng, .025, .065), _u(rng, .03, .10), _u(rng, .02, .07))]
    if name == "cylinder":
        r = _u(rng, .015, .04)
        return [frustum(r, r, _u(rng, .03, .10))]
    if name == "lying_cylinder":
        return [lying_cylinder(_u(rng, .012, .03), _u(rng, .06, .12))]
    if name in ("tri_prism", "pent_prism", "hex_prism", "oct_prism"):
        n = {"tri_prism": 3, "pent_prism": 5, "hex_prism": 6, "oct_prism": 8}[name]
        return [prism(ngon(_u(rng, .018, .04), n, _u(rng, 0, math.pi)), _u(rng, .025, .07))]
    if name == "wedge":
        w, length, h = _u(rng, .03, .07), _u(rng, .05, .11), _u(rng, .02, .05)
        tri = np.array([[-w / 2, 0], [w / 2, 0], [_u(rng, -w / 3, w / 3), h]])
        return [np.vstack([np.c_[tri[:, 0], np.full(3, -length / 2), tri[:, 1]],
                           np.c_[tri[:, 0], np.full(3, length / 2), tri[:, 1]]])]
    if name == "frustum":
        r0 = _u(rng, .02, .038)
        return [frustum(r0, r0 * _u(rng, .4, .8), _u(rng, .03, .08))]
    if name == "ellipsoid":
        return [ellipsoid(_u(rng, .02, .035), _u(rng, .025, .055), _u(rng, .015, .03))]
    if name == "capsule":
        return [capsule(_u(rng, .012, .025), _u(rng, .03, .07))]
    if name == "sphere":
        r = _u(rng, .022, .035)
        return [ellipsoid(r, r, r)]
    raise KeyError(name)


_TRAIN = (["box"] * 8 + ["cylinder"] * 4 + ["lying_cylinder"] * 3 + ["hex_prism"] * 3 + ["wedge"] * 2
          + ["frustum"] * 3 + ["ellipsoid"] * 3 + ["capsule"] * 3 + ["tri_prism", "pent_prism", "oct_prism"]
          + ["sphere"] * 2 + ["box"])


def _household_family(name: str, rng: np.random.Generator) -> list[np.ndarray]:
    """Composite everyday shapes; no family or parameter range is shared with the train set."""
    if name == "bottle":
        r, h = _u(rng, .028, .038), _u(rng, .10, .15)
        neck = r * _u(rng, .35, .5)
        return [frustum(r, r, h * .65), frustum(r, neck, h * .2, h * .65), frustum(neck, neck, h * .15, h * .85)]
    if name == "mug":
        r, h = _u(rng, .032, .042), _u(rng, .07, .10)
        return (ring(r - .005, r, h, 0.0, segments=14) + [frustum(r - .002, r - .002, .006)]
                + [box(.012, .008, h * .7, (r + .01, 0, h / 2))])
    if name == "bowl":
        r = _u(rng, .05, .06)
        return ring(r - .006, r, .045, .0, segments=16) + [frustum(r * .55, r * .55, .008)]
    if name == "banana":
        return _arc(_u(rng, .09, .12), _u(rng, 1.0, 1.3), (_u(rng, .016, .02), _u(rng, .016, .02)), 6)
    if name == "spatula":
        length, w = _u(rng, .16, .2), _u(rng, .045, .06)
        return [box(length * .6, .014, .012, (-length * .2, 0, .006)),
                box(length * .4, w, .008, (length * .3, 0, .004))]
    if name == "remote":
        return [_rounded_box(_u(rng, .14, .18), _u(rng, .04, .05), _u(rng, .018, .025), .008)]
    if name == "tape":
        r = _u(rng, .04, .048)
        return ring(r - .015, r, .025, segments=14)
    if name == "hammer":
        return [lying_cylinder(.013, .17) + [.02, 0, 0], box(.025, .09, .025, (-.07, 0, 0))]
    if name == "soap":
        return [_rounded_box(_u(rng, .08, .095), _u(rng, .05, .06), _u(rng, .025, .032), .012)]
    if name == "pear":
        r = _u(rng, .03, .036)
        return [np.vstack([ellipsoid(r, r, r), ellipsoid(r * .6, r * .6, r * .6) + [0, 0, r * 1.2]])]
    if name == "flashlight":
        return [lying_cylinder(.014, .12) + [.02, 0, 0], lying_cylinder(.022, .05) + [-.06, 0, 0]]
    raise KeyError(name)


_HOUSEHOLD = ["bottle", "bottle", "mug", "mug", "bowl", "banana", "banana", "spatula", "spatula", "remote",
              "remote", "tape", "hammer", "soap", "pear", "flashlight"]


def _adversarial_family(name: str, rng: np.random.Generator) -> list[np.ndarray]:
    """Flat non-convex shapes with few stable antipodal pairs (Dex-Net-like adversarial objects)."""
    h = _u(rng, .025, .04)
    if name == "star5":
        return _star(5, _u(rng, .045, .055), _u(rng, .017, .021), h)
    if name == "star4":
        return _star(4, _u(rng, .05, .06), _u(rng, .013, .016), h)
    a, t = _u(rng, .08, .1), _u(rng, .022, .03)
    if name == "L":
        return [box(t, a, h, (0, 0, 0)), box(a * .7, t, h, (a * .35 + t / 2, -a / 2 + t / 2, 0))]
    if name == "T":
        return [box(a, t, h, (0, a / 2, 0)), box(t, a - t, h, (0, -t / 2, 0))]
    if name == "cross":
        arm = (a - t) / 2
        return [box(a, t, h), box(t, arm, h, (0, (a + t) / 4, 0)), box(t, arm, h, (0, -(a + t) / 4, 0))]
    if name == "U":
        return [box(a, t, h, (0, -a / 2, 0)), box(t, a * .8, h, (-a / 2 + t / 2, -a / 2 + t / 2 + a * .4, 0)),
                box(t, a * .8, h, (a / 2 - t / 2, -a / 2 + t / 2 + a * .4, 0))]
    if name == "Z":
        return [box(a * .6, t, h, (-a * .2, a / 2, 0)), box(t, a - t, h),
                box(a * .6, t, h, (a * .2, -a / 2, 0))]
    if name == "dumbbell":
        disc = frustum(.026, .026, h)
        return [disc, disc + [.09, 0, 0], box(.07, .012, h * .5, (.045, 0, h * .25))]
    raise KeyError(name)


_ADVERSARIAL = ["star5", "star4", "L", "T", "cross", "U", "Z", "dumbbell"]


def _block_family(name: str, rng: np.random.Generator) -> list[np.ndarray]:
    """Toy building blocks: exact primitives at fixed sizes."""
    table = {
        "cube3": [box(.03, .03, .03)], "cube4": [box(.04, .04, .04)], "cube5": [box(.05, .05, .05)],
        "beam": [box(.025, .075, .025)], "plank": [box(.035, .09, .018)],
        "pillar": [frustum(.016, .016, .05)], "roof": [prism(ngon(.028, 3, math.pi / 2), .04)],
        "arch": [box(.02, .03, .03, (-.03, 0, .015)), box(.02, .03, .03, (.03, 0, .015)),
                 box(.08, .03, .015, (0, 0, .0375))],
    }
    return table[name]


_BLOCKS = ["cube3", "cube4", "cube5", "beam", "plank", "pillar", "roof", "arch"]

_FAMILIES = {
    "train": (_TRAIN, _train_family, (300, 800)),
    "household": (_HOUSEHOLD, _household_family, (250, 700)),
    "adversarial": (_ADVERSARIAL, _adversarial_family, (400, 700)),
    "blocks": (_BLOCKS, _block_family, (500, 700)),
}


def object_set(name: str) -> list[ObjectModel]:
    """The embedded set ``name`` (train-35, household-16, adversarial-8, blocks-8), built from its fixed seed."""
    if name not in _FAMILIES:
        raise DataError(f"unknown object set {name!r}; choose one of {', '.join(SET_NAMES)} or a mesh folder")
    families, make, (d_lo, d_hi) = _FAMILIES[name]
    rng = np.random.default_rng(_SET_SEEDS[name])
    models = []
    for i, fam in enumerate(families):
        parts = make(fam, rng)
        models.append(_model(f"{name}-{i:02d}-{fam}", name, fam, parts, _u(rng, d_lo, d_hi), rng))
    return models


def make_box(size: tuple[float, float, float], obj_id: str | None = None, set_name: str = "custom",
             density: float = 600.0) -> ObjectModel:
    """A single box (metres), e.g. for tests and calibration scenes."""
    sx, sy, sz = (float(x) for x in size)
    obj_id = obj_id or f"box-{sx * 1000:.0f}x{sy * 1000:.0f}x{sz * 1000:.0f}mm"
    rng = np.random.default_rng([int(round(x * 1e4)) for x in (sx, sy, sz)])
    return _model(obj_id, set_name, "box", [box(sx, sy, sz)], density, rng)


# ---------------------------------------------------------------- mesh files


def _fail(path: Path, why: str, skip_bad: bool):
    if skip_bad:
        warnings.warn(f"{path.name}: skipped, {why}", stacklevel=3)
        return None
    raise DataError(f"{path}: {why}")


def _rest_quat(points: np.ndarray) -> tuple[float, float, float, float]:
    """Lay the object on its broadest side: its least-spread principal axis becomes vertical."""
    centred = points - points.mean(0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    basis = vecs[:, ::-1]  # largest spread first → x, smallest → z
    if np.linalg.det(basis) < 0:
        basis[:, 2] *= -1
    return tuple(np.roll(Rotation.from_matrix(basis.T).as_quat(), 1).tolist())


def _collision_parts(path: Path, mesh: trimesh.Trimesh, collision: str) -> tuple[np.ndarray, ...] | None:
    """The convex parts (file units) that ``collision`` gives without CoACD; None where CoACD must decompose.

    hull: the convex hull. parts: each piece of the file (refused for a file of one piece). auto:
    the file's pieces where it holds several and each is convex. auto and coacd: a convex mesh
    (:func:`~mgrobot.sim.collision.is_convex`) is its own hull; anything else is CoACD's.
    """
    if collision == "hull":
        return (mesh.convex_hull.vertices,)
    if collision in ("auto", "parts"):
        pieces = file_pieces(path)
        if collision == "parts":
            if len(pieces) < 2:
                raise DataError(f"{path}: --collision parts needs a file of several convex pieces (OBJ o/g groups "
                                "or GLB geometries), this one holds one mesh; use --collision auto or coacd")
            return tuple(p.vertices for p in pieces)
        if len(pieces) >= 2 and all(is_convex(p) for p in pieces):
            return tuple(p.vertices for p in pieces)
    if is_convex(mesh):
        return (mesh.convex_hull.vertices,)
    return None


def _scale_for(path: Path, size: float, units: str) -> float:
    """The factor to metres of a mesh ``size`` units across: ``--units`` m or mm, or the auto rule.

    auto: at most :data:`AUTO_METRES_MAX` across is metres, more than :data:`AUTO_MM_MIN` is
    millimetres (with a warning); between the two no reading gives a graspable object for sure (a
    10 cm object in centimetres, a 5 mm one in millimetres), so it refuses and names ``--units``.
    """
    if units != "auto":
        return {"m": 1.0, "mm": 0.001}[units]
    if size <= AUTO_METRES_MAX:
        return 1.0
    if size > AUTO_MM_MIN:
        warnings.warn(f"{path.name}: {size:.0f} units across, read as millimetres (--units auto); "
                      "pass --units mm to say so, or --units m to refuse", stacklevel=3)
        return 0.001
    raise DataError(f"{path}: {size:.3g} units across, which --units auto does not guess (metres up to "
                    f"{AUTO_METRES_MAX:g}, millimetres above {AUTO_MM_MIN:g}): pass --units m or --units mm, "
                    "or rescale the file (centimetres are neither)")


def _wind_outward(mesh: trimesh.Trimesh) -> None:
    """Wind every face consistently and outward, in place. Many scans are closed but inside out
    (about half of the KIT set): the renderer culls back faces, so such an object showed its floor
    through a missing top, and its depth read the table there."""
    trimesh.repair.fix_winding(mesh)
    if mesh.volume < 0:  # the signed volume: exact for a closed mesh, the best guess for an open scan
        mesh.invert()


def _read_mesh(path: Path, units: str, skip_bad: bool) -> tuple[trimesh.Trimesh, float, trimesh.Trimesh] | None:
    """(mesh in file units, scale to metres, its convex hull) of one file, checked as :func:`load_mesh` says."""
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises anything from IndexError to UnicodeDecodeError on junk
        return _fail(path, f"cannot be read as a mesh ({type(e).__name__}: {e})", skip_bad)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        return _fail(path, "empty mesh (no triangles)", skip_bad)
    finite = np.isfinite(np.asarray(mesh.vertices)).all(axis=1)
    if not finite.all():
        return _fail(path, f"{int((~finite).sum())} of {len(finite)} vertices are NaN or inf (the first is vertex "
                           f"{int(np.flatnonzero(~finite)[0]) + 1}); fix the file", skip_bad)
    mesh.process()  # what trimesh.load does by default: merge duplicate vertices (the same result, tested)
    if len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        return _fail(path, "empty mesh (no triangles)", skip_bad)
    size = float(mesh.extents.max())
    scale = _scale_for(path, size, units)
    if size * scale > 1.0:
        hint = " (units in mm? pass --units mm)" if units != "mm" else ""
        return _fail(path, f"{size * scale:.2f} m across: too large for a 0.4 m workspace{hint}", skip_bad)
    if mesh.extents.min() * scale < 5e-4:
        hint = " (units in m? pass --units m)" if units == "mm" else ""
        return _fail(path, f"degenerate mesh (flat: thinner than 0.5 mm){hint}", skip_bad)
    try:
        hull = mesh.convex_hull
    except Exception as e:  # qhull refuses (near-)coplanar point sets
        return _fail(path, f"degenerate mesh (no convex hull: {type(e).__name__})", skip_bad)
    if hull.volume * scale ** 3 < 1e-8:
        return _fail(path, "degenerate mesh (zero volume)", skip_bad)
    _wind_outward(mesh)  # after the checks: a flat mesh's signed volume is 0/0
    return mesh, scale, hull


def _mesh_model(path: Path, read: tuple[trimesh.Trimesh, float, trimesh.Trimesh], parts: tuple[np.ndarray, ...],
                set_name: str | None, density: float) -> ObjectModel:
    """The model of a file read by :func:`_read_mesh`, colliding as ``parts`` (file units)."""
    mesh, scale, hull = read
    vertices = mesh.vertices * scale
    volume = (mesh.volume if mesh.is_watertight and mesh.volume > 0 else hull.volume) * scale ** 3
    digest = hashlib.sha256(path.name.encode()).digest()
    hue, sat = digest[0] / 255, 0.5 + digest[1] / 255 * 0.4
    color = (*hsv_to_rgb(hue, sat, 0.85), 1.0)
    return ObjectModel(path.stem, set_name or path.parent.name, vertices, mesh.faces,
                       clean_parts([p * scale for p in parts], hull.vertices * scale),
                       float(np.clip(density * volume, MIN_MASS, MAX_MASS)), color, scale=scale, smooth=True,
                       source=str(path), rest_quat=_rest_quat(hull.vertices),
                       mesh_hash=mesh_digest(mesh.vertices, mesh.faces))


def _check_options(units: str, collision: str) -> None:
    if units not in UNITS:
        raise DataError(f"--units {units!r}: expected one of {', '.join(UNITS)}")
    check_collision(collision)


def load_mesh(path: str | Path, set_name: str | None = None, units: str = "auto", collision: str = "auto",
              density: float = 500.0, skip_bad: bool = False) -> ObjectModel | None:
    """Read one .obj/.stl/.glb file into an :class:`ObjectModel` (metres).

    ``units`` (the CLI's ``--units``): ``"m"`` trusts the file, ``"mm"`` scales by 0.001, ``"auto"``
    follows :func:`_scale_for`'s rule and refuses the sizes it cannot tell apart, even with
    ``skip_bad`` (that is a question for the user, not a broken file). A broken, empty or
    degenerate mesh, or one with a NaN/inf vertex (checked on the file's own vertex array, before
    trimesh's cleaning would drop it with its faces), raises a one-line :class:`DataError` naming
    the file, or is skipped with a warning when ``skip_bad``. ``collision`` (``--collision``): one
    of :data:`~mgrobot.sim.constants.COLLISIONS`, see :mod:`mgrobot.sim.collision`.
    """
    path = Path(path)
    _check_options(units, collision)
    read = _read_mesh(path, units, skip_bad)
    if read is None:
        return None
    parts = _collision_parts(path, read[0], collision)
    if parts is None:
        parts = decompose(read[0].vertices, read[0].faces)
    return _mesh_model(path, read, parts, set_name, density)


def load_mesh_folder(path: str | Path, skip_bad: bool = False, set_name: str | None = None, units: str = "auto",
                     collision: str = "auto", density: float = 500.0) -> list[ObjectModel]:
    """Every .obj/.stl/.glb file of a folder (sorted by name) as object models; see :func:`load_mesh`.

    The meshes CoACD must decompose and the cache does not hold yet are decomposed in parallel
    processes (:func:`mgrobot.sim.collision.decompose_many`).
    """
    folder = Path(path)
    _check_options(units, collision)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder of meshes")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise DataError(f"{folder}: no {'/'.join(MESH_SUFFIXES)} files")
    reads = [(f, r) for f in files if (r := _read_mesh(f, units, skip_bad)) is not None]
    parts = [_collision_parts(f, r[0], collision) for f, r in reads]
    todo = [i for i, p in enumerate(parts) if p is None]
    for i, found in zip(todo, decompose_many([(reads[i][1][0].vertices, reads[i][1][0].faces) for i in todo])):
        parts[i] = found
    return [_mesh_model(f, r, p, set_name, density) for (f, r), p in zip(reads, parts)]


def folder_label(spec: str) -> str:
    """A mesh folder's name in reports: its own name, or the path as given where that name is an
    embedded set's (a folder is never reported as ``adversarial``) or empty (``.``)."""
    name = Path(spec).name
    return name if name and name not in SET_NAMES else (spec.rstrip("/") or spec)


def resolve_objects(spec: str, skip_bad: bool = False, units: str = "auto",
                    label: str | None = None, collision: str = "auto") -> tuple[str, list[ObjectModel]]:
    """(set name, models) for an embedded set name or a folder of meshes (named by :func:`folder_label`,
    or ``label``).

    ``skip_bad`` skips unreadable mesh files with a warning instead of failing on the first one;
    ``units`` and ``collision`` are :func:`load_mesh`'s (embedded sets are in metres and keep their
    analytic convex parts). ``procedural[:N[:SEED]]`` is the lazy generated set of
    :mod:`mgrobot.sim.procedural` (named ``procedural``, or ``label``).
    """
    from mgrobot.sim.procedural import ProceduralSet, parse_spec

    generated = parse_spec(spec)
    if generated is not None:
        return label or PROCEDURAL, ProceduralSet(*generated)
    if spec in SET_NAMES:
        return spec, object_set(spec)
    path = Path(spec)
    if path.is_dir():
        label = label or folder_label(spec)
        models = load_mesh_folder(path, skip_bad=skip_bad, units=units, set_name=label, collision=collision)
        if not models:
            raise DataError(f"{path}: no readable meshes")
        return label, models
    raise DataError(f"objects {spec!r}: not a set ({', '.join(SET_NAMES)}, {PROCEDURAL}[:N[:SEED]]) "
                    "nor a folder of meshes")


def resolve_sets(specs: list[str], skip_bad: bool = False, units: str = "auto",
                 collision: str = "auto") -> list[tuple[str, list[ObjectModel]]]:
    """:func:`resolve_objects` of each spec, a set given twice once, and every set's name unique in the run:
    folders that share a name (``a/meshes b/meshes``) are named by their paths as given, so the table,
    the plot and results.json keep them apart (two generated sets, ``procedural procedural:50``, likewise)."""
    from mgrobot.sim.procedural import parse_spec

    chosen: dict[str, str] = {}  # what the spec names (a set, a generated set, a folder's real path) → the spec
    generated = {spec: parse_spec(spec) for spec in specs}
    for spec in specs:
        key = (spec if spec in SET_NAMES else f"{PROCEDURAL}:{generated[spec]}" if generated[spec]
               else str(Path(spec).resolve()))
        chosen.setdefault(key, spec)
    labels = {spec: spec if spec in SET_NAMES else PROCEDURAL if generated[spec] else folder_label(spec)
              for spec in chosen.values()}
    counts = Counter(labels.values())
    for spec, label in labels.items():
        if counts[label] > 1 and spec not in SET_NAMES:
            labels[spec] = spec.rstrip("/") or spec
    return [resolve_objects(spec, skip_bad=skip_bad, units=units, label=labels[spec], collision=collision)
            for spec in chosen.values()]
