"""Domain randomization of the grasp scene (paper §IV robustness; Tobin et al. 2017).

A :class:`Randomization` holds the knobs — the ranges each trial's values are drawn from — and
:func:`sample` turns one into a *record*: the values of one trial, a plain dict that goes into the
episode as ``scene.randomization`` (``schemas/grasp_episode/1.json`` checks every field) and that
:func:`apply` puts into a scene. ``{"profile": "none"}`` is the record of an unrandomized scene.

Knobs (the ``standard`` profile's values are the collection default, chosen so every image stays a
plausible top-down tabletop picture that the evaluation's grey and textured tables lie inside):

- table: one of :data:`TABLE_FAMILIES` × ``table_variants`` seeded procedural textures, times a
  random tint (white in ``standard``). None of the families is an evaluation texture
  (``UNSEEN_TEXTURES``: checker, wood, cloth): a network must never train on an evaluation table.
- object colour: with probability ``object_colour_share`` an object's colour is replaced by a
  random one.
- light: direction (azimuth anywhere, elevation in ``light_elevation_deg``), intensity, a slight
  colour tint, and the ambient level.
- camera: height ± ``camera_height_jitter`` m and a tilt of up to ``camera_tilt_deg`` about a random
  horizontal axis; the episode's K/world_T_camera are the jittered camera's.
- pixel noise: Gaussian, sigma (of 255) drawn from ``noise_sigma``.

Swapping a table texture costs one texture upload (the tint multiplied into its pixels), not a scene
rebuild; the 256 standard textures are made once per process.

A profile is named on the command line as ``NAME`` or ``NAME,knob=value,...`` (a range as
``lo:hi``, table families joined by ``+``), e.g. ``standard,noise_sigma=0:8,camera_tilt_deg=0``.
"""

from __future__ import annotations

import colorsys
import functools
import math
import zlib
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np

from mgrobot.errors import FieldError

if TYPE_CHECKING:
    from mgrobot.sim.scene import GraspScene

__all__ = ["NONE", "PRESETS", "TABLE_FAMILIES", "Randomization", "apply", "parse_randomize", "randomize", "sample",
           "table_texture"]

#: Procedural table families; deliberately none of the evaluation's checker / wood / cloth.
TABLE_FAMILIES = ("plain", "noise", "stripes", "marble", "gradient", "dots", "cells", "rings")
#: The record of a scene left as its configuration built it.
NONE = {"profile": "none"}
TEXTURE_SIZE = 128  # the table spans ≈ 208 px; 128² keeps a fresh texture at a few ms


@dataclass(frozen=True)
class Randomization:
    """The knobs of one randomization profile; every range is (low, high)."""

    name: str = "standard"
    table_families: tuple[str, ...] = TABLE_FAMILIES
    table_variants: int = 32  # seeded textures per family: 256 in all, each made once per worker
    # The colour the texture is multiplied by: white unless asked (e.g. table_tint_value=0.55:1,
    # table_tint_saturation=0:0.4). Until the tint was rendered it never showed, so the shipped network
    # trained on untinted tables; the one network trained with such tints did far worse (README).
    table_tint_value: tuple[float, float] = (1.0, 1.0)
    table_tint_saturation: tuple[float, float] = (0.0, 0.0)
    object_colour_share: float = 0.75
    light_elevation_deg: tuple[float, float] = (35.0, 90.0)  # 90: straight down
    light_intensity: tuple[float, float] = (0.45, 1.0)
    light_saturation: tuple[float, float] = (0.0, 0.15)  # warm/cool tint of the light
    ambient: tuple[float, float] = (0.25, 0.6)
    camera_height_jitter: float = 0.015  # m, ±
    camera_tilt_deg: float = 1.0  # keeps the 0.4 m workspace in view (it fills ≈ 208 of 224 px)
    noise_sigma: tuple[float, float] = (0.0, 4.0)  # of 255

    def __post_init__(self):
        bad = [f for f in self.table_families if f not in TABLE_FAMILIES]
        if bad or not self.table_families:
            raise FieldError("randomize", f"table_families {'+'.join(bad) or '(none)'}: choose from "
                                          f"{'+'.join(TABLE_FAMILIES)}")
        if self.table_variants < 1:
            raise FieldError("randomize", f"table_variants {self.table_variants} must be at least 1")
        limits = {"table_tint_value": (0, 1), "table_tint_saturation": (0, 1), "light_elevation_deg": (10, 90),
                  "light_intensity": (0, 4), "light_saturation": (0, 1), "ambient": (0, 1), "noise_sigma": (0, 64)}
        for name, (lo, hi) in limits.items():
            a, b = getattr(self, name)
            if not (lo <= a <= b <= hi):
                raise FieldError("randomize", f"{name} {a:g}:{b:g} must satisfy {lo} ≤ low ≤ high ≤ {hi}")
        scalars = {"object_colour_share": (0, 1), "camera_height_jitter": (0, 0.1), "camera_tilt_deg": (0, 5)}
        for name, (lo, hi) in scalars.items():
            if not lo <= getattr(self, name) <= hi:
                raise FieldError("randomize", f"{name} {getattr(self, name):g} is outside {lo}..{hi}")


#: Named profiles: ``none`` is the paper's plain grey workspace, ``standard`` the collection default.
PRESETS: dict[str, Randomization | None] = {"none": None, "standard": Randomization()}


def parse_randomize(spec: str) -> Randomization | None:
    """``NAME[,knob=value,...]`` → the profile (None for ``none``); a bad spec is a one-line FieldError."""
    name, *overrides = [p.strip() for p in str(spec).split(",")]
    if name not in PRESETS:
        raise FieldError("randomize", f"{name!r} is not one of {', '.join(PRESETS)} (optionally ,knob=value,...)")
    base = PRESETS[name]
    if base is None:
        if overrides:
            raise FieldError("randomize", "'none' takes no knobs")
        return None
    kinds = {f.name: f.type for f in fields(Randomization) if f.name != "name"}
    changes = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in kinds:
            raise FieldError("randomize", f"{item!r}: expected knob=value with a knob among {', '.join(kinds)}")
        try:
            if key == "table_families":
                changes[key] = tuple(value.split("+"))
            elif key == "table_variants":
                changes[key] = int(value)
            elif kinds[key].startswith("tuple"):
                lo, _, hi = value.partition(":")
                changes[key] = (float(lo), float(hi or lo))
            else:
                changes[key] = float(value)
        except ValueError:
            raise FieldError("randomize", f"{item!r}: {value!r} is not a number (a range is lo:hi)") from None
    return replace(base, **changes)


# ---------------------------------------------------------------------- table textures


def _hsv(rng: np.random.Generator, saturation=(0.0, 1.0), value=(0.0, 1.0)) -> np.ndarray:
    h, s, v = rng.uniform(0, 1), rng.uniform(*saturation), rng.uniform(*value)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Value noise in [0, 1]: a random ``cells``² grid, bilinearly upsampled to ``size``²."""
    grid = rng.uniform(0, 1, (cells + 1, cells + 1))
    t = np.linspace(0, cells, size, endpoint=False)
    i = t.astype(int)
    f = t - i
    f = f * f * (3 - 2 * f)  # smoothstep hides the grid
    top = grid[i][:, i] * (1 - f)[None, :] + grid[i][:, i + 1] * f[None, :]
    bottom = grid[i + 1][:, i] * (1 - f)[None, :] + grid[i + 1][:, i + 1] * f[None, :]
    return top * (1 - f)[:, None] + bottom * f[:, None]


def _fractal(rng: np.random.Generator, size: int, base: int, octaves: int = 4) -> np.ndarray:
    total = sum(0.5 ** k * _smooth_noise(rng, size, base * 2 ** k) for k in range(octaves))
    return total / sum(0.5 ** k for k in range(octaves))


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[..., None]) + b * t[..., None]


@functools.lru_cache(maxsize=1024)
def table_texture(family: str, variant: int, size: int = TEXTURE_SIZE) -> np.ndarray:
    """The seeded texture ``family``/``variant`` (RGBA uint8, ``size``²); the same arguments give the same bytes."""
    if family not in TABLE_FAMILIES:
        raise FieldError("randomize", f"table family {family!r} is not one of {', '.join(TABLE_FAMILIES)}")
    rng = np.random.default_rng([zlib.crc32(family.encode()), int(variant)])
    y, x = np.mgrid[0:size, 0:size] / size
    c0, c1 = _hsv(rng, (0, 0.7), (0.25, 0.95)), _hsv(rng, (0, 0.7), (0.25, 0.95))
    if family == "plain":
        rgb = np.broadcast_to(c0, (size, size, 3)) + rng.normal(0, 0.01, (size, size, 1))
    elif family == "noise":
        rgb = _mix(c0, c1, _fractal(rng, size, int(rng.integers(2, 9))))
    elif family == "stripes":
        theta, period = rng.uniform(0, math.pi), rng.uniform(0.03, 0.25)
        duty = rng.uniform(0.2, 0.8)
        s = ((x * math.cos(theta) + y * math.sin(theta)) / period) % 1.0
        rgb = _mix(c0, c1, (s < duty).astype(float))
    elif family == "marble":
        theta, freq = rng.uniform(0, math.pi), rng.uniform(3, 10)
        turb = _fractal(rng, size, 3, 5)
        vein = np.abs(np.sin((x * math.cos(theta) + y * math.sin(theta)) * freq * math.pi + 8 * turb))
        light = np.clip(c0 * 0.4 + 0.6, 0, 1)  # marble: a pale stone with darker veins
        rgb = _mix(c1 * 0.6, light, vein ** 0.25)
    elif family == "gradient":
        if rng.uniform() < 0.5:
            theta = rng.uniform(0, 2 * math.pi)
            t = x * math.cos(theta) + y * math.sin(theta)
        else:
            cx, cy = rng.uniform(0, 1, 2)
            t = np.hypot(x - cx, y - cy)
        rgb = _mix(c0, c1, (t - t.min()) / max(float(np.ptp(t)), 1e-9))
    elif family == "dots":
        n, r = int(rng.integers(4, 16)), rng.uniform(0.15, 0.4)
        fx, fy = (x * n + rng.uniform()) % 1 - 0.5, (y * n + rng.uniform()) % 1 - 0.5
        rgb = _mix(c0, c1, (np.hypot(fx, fy) < r).astype(float))
    elif family == "cells":
        k = int(rng.integers(12, 80))
        sx, sy = rng.uniform(0, 1, (2, k))
        colours = _mix(c0, c1, rng.uniform(0, 1, k))
        nearest = np.argmin((x[..., None] - sx) ** 2 + (y[..., None] - sy) ** 2, axis=-1)
        rgb = colours[nearest]
    else:  # rings
        cx, cy = rng.uniform(0.15, 0.85, 2)  # a centre in view: rings, never near-parallel bands like a wood grain
        period = rng.uniform(0.02, 0.12)
        rgb = _mix(c0, c1, 0.5 + 0.5 * np.sin(np.hypot(x - cx, y - cy) / period * 2 * math.pi))
    rgba = np.concatenate([np.clip(np.asarray(rgb) * 255, 0, 255), np.full((size, size, 1), 255.0)], -1)
    return rgba.astype(np.uint8)


# ---------------------------------------------------------------------- sampling and applying


def _unit(v) -> list[float]:
    v = np.asarray(v, float)
    return (v / np.linalg.norm(v)).tolist()


def sample(knobs: Randomization, rng: np.random.Generator, object_ids: list[str], table: bool = True) -> dict:
    """One trial's values of ``knobs`` for a scene holding ``object_ids``; ``table=False`` keeps the table."""
    rec: dict = {"profile": knobs.name}
    if table:
        family = knobs.table_families[int(rng.integers(len(knobs.table_families)))]
        rec["table"] = {"family": family, "variant": int(rng.integers(knobs.table_variants)),
                        "tint": _hsv(rng, knobs.table_tint_saturation, knobs.table_tint_value).tolist()}
    else:
        rec["table"] = None
    rec["objects"] = [{"id": oid, "colour": (_hsv(rng, (0.2, 1.0), (0.25, 1.0)).tolist()
                                             if rng.uniform() < knobs.object_colour_share else None)}
                      for oid in object_ids]
    azimuth = rng.uniform(0, 2 * math.pi)
    elevation = math.radians(rng.uniform(*knobs.light_elevation_deg))
    direction = [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), -math.sin(elevation)]
    tint = _hsv(rng, knobs.light_saturation, (1.0, 1.0))
    rec["light"] = {"direction": _unit(direction), "colour": tint.tolist(),
                    "intensity": float(rng.uniform(*knobs.light_intensity)),
                    "ambient": float(rng.uniform(*knobs.ambient))}
    rec["camera"] = {"height_offset": float(rng.uniform(-1, 1) * knobs.camera_height_jitter),
                     "tilt_deg": float(rng.uniform(0, knobs.camera_tilt_deg)),
                     "tilt_axis_deg": float(rng.uniform(0, 360))}
    rec["noise_sigma"] = round(float(rng.uniform(*knobs.noise_sigma)) * 16) / 16  # as Appearance.set_noise applies it
    rec["noise_seed"] = int(rng.integers(2 ** 31))
    return rec


def apply(scene: GraspScene, record: dict) -> None:
    """Put the values of ``record`` (from :func:`sample`, or :data:`NONE`) into ``scene``."""
    looks = scene.appearance
    if record.get("profile", "none") == "none":
        looks.reset()
        return
    table = record.get("table")
    if table is not None:
        key = f"{table['family']}-{table['variant']}"
        looks.set_table(table_texture(table["family"], table["variant"]), table["tint"], key=key)
    else:
        looks.set_table(None, None)
    by_id = {o.model.id: o for o in scene.objects}
    for item in record["objects"]:
        if item["id"] in by_id:
            looks.set_object_colour(by_id[item["id"]], item["colour"])
    light = record["light"]
    looks.set_light(light["direction"], (np.asarray(light["colour"]) * light["intensity"]).tolist(), light["ambient"])
    cam = record["camera"]
    looks.set_camera(cam["height_offset"], cam["tilt_deg"], cam["tilt_axis_deg"])
    looks.set_noise(record["noise_sigma"], record["noise_seed"])
    looks.randomization = record


def randomize(scene: GraspScene, knobs: Randomization | None, rng: np.random.Generator, table: bool = True) -> dict:
    """Draw this trial's values from ``rng`` (nothing is drawn for ``None``), apply them, return the record."""
    if knobs is None:
        apply(scene, NONE)
        return dict(NONE)
    record = sample(knobs, rng, [o.model.id for o in scene.in_play()], table=table)
    apply(scene, record)
    return record
