"""A model of a real RGB-D camera: ideal rendered colour and depth in, what the sensor would give out.

The renderer's images are exact. A real structured-light camera (the paper's robot had an Intel
SR300; the model below is the Kinect v1's, the structured-light sensor whose noise is published
with parameters) returns depth that is noisy, quantised and full of holes, and colour that is
noisy, soft and exposed differently from frame to frame. :class:`Sensor` applies that, seeded,
to each frame; :data:`SENSORS` names the presets: ``ideal`` (the images as rendered) and
``realistic``. Every parameter is a field of a plain frozen dataclass (:meth:`SensorModel.to_dict`),
so a recording can carry the sensor that made it.

Depth, in this order (z is depth along the optical axis, metres; θ the angle between the surface
normal and the viewing ray):

- projector shadow: the pattern projector sits ``baseline_m`` beside the camera, so a surface it
  cannot see from there (the background just beside a raised object's edge, on the projector's
  far side) gets no pattern and no depth. Computed exactly per image row with a z-buffer in the
  projector's columns, u_p = u − f·b/z; the band is f·b·(1/z_near − 1/z_far) px wide.
  b = 7.5 cm (Khoshelham & Elberink 2012, "Accuracy and resolution of Kinect depth data for indoor
  mapping applications", Sensors 12(2)).
- grazing surfaces: no depth where θ > ``max_angle_deg`` = 70° — Nguyen, Izadi & Lovell 2012
  ("Modeling Kinect sensor noise for improved 3D reconstruction and tracking", 3DIMPVT) fit their
  model up to 60–70° and report the sensor losing the surface beyond; a depth step seen from above
  is such a surface, so each edge of an object loses a pixel or two as well.
- dark surfaces: no depth where the colour's luma is below ``dark_luma``: too little of the
  projected pattern comes back. This threshold is a modelling choice, not a published number.
- lateral noise (Nguyen et al. eq. 1): σ_L(θ) = 0.8 + 0.035·θ/(π/2 − θ) px of the Kinect's
  ``sensor_focal_px`` = 580 px (Khoshelham & Elberink), i.e. σ_L·z/f metres at the surface; it is
  converted to this camera's pixels and applied as a random per-pixel resampling, so edges fray.
- axial noise (Nguyen et al. eq. 3): σ_z(z, θ) = 0.0012 + 0.0019·(z − 0.4)² + 0.0001·θ²/(√z·(π/2 − θ)²) m.
- quantisation: the Kinect measures disparity d = f·b/z in steps of 1/8 px (Khoshelham & Elberink),
  so depth comes in steps of ≈ z²/(8·f·b): 1.6 mm at 0.75 m.
- range: no depth nearer than ``min_range_m`` = 0.4 m (the Kinect for Windows' near mode) or
  farther than ``max_range_m`` = 5 m (Khoshelham & Elberink's operating range).

Invalid depth is 0, as every RGB-D driver reports it.

Colour: an exposure gain per frame (log-normal, σ = ``exposure_sigma_ev`` stops), a Gaussian blur
of ``blur_sigma_px`` (optics and demosaicing), and signal-dependent noise of variance
``shot_noise``·I + ``read_noise``² for I in [0, 1] (the Poisson–Gaussian model of Foi et al. 2008,
"Practical Poissonian-Gaussian noise modeling and fitting for single-image raw-data", IEEE TIP 17(10)).
Its values (0.1 stops, 0.5 px, 1e-4, 0.004) are chosen to look like a consumer webcam at indoor
light; they are not measured on a camera.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["SENSORS", "ColourNoise", "DepthNoise", "Sensor", "SensorModel", "sensor_model"]


@dataclass(frozen=True)
class DepthNoise:
    """The depth camera's parameters (module docstring for each one's source); lengths in metres."""

    axial_base_m: float = 0.0012  # Nguyen et al. eq. 3
    axial_quad: float = 0.0019  # 1/m, Nguyen et al. eq. 3
    axial_z0_m: float = 0.4  # Nguyen et al. eq. 3
    axial_angle: float = 0.0001  # m^1.5, Nguyen et al. eq. 3
    lateral_px: float = 0.8  # Kinect px, Nguyen et al. eq. 1
    lateral_angle_px: float = 0.035  # Kinect px, Nguyen et al. eq. 1
    sensor_focal_px: float = 580.0  # the Kinect's IR camera, Khoshelham & Elberink
    baseline_m: float = 0.075  # projector to IR camera, Khoshelham & Elberink
    disparity_step_px: float = 0.125  # Khoshelham & Elberink
    max_angle_deg: float = 70.0  # Nguyen et al.: the model holds to 60–70°
    dark_luma: float = 0.06  # of 1: a modelling choice
    min_range_m: float = 0.4
    max_range_m: float = 5.0
    shadow_tolerance_m: float = 0.004  # a point this far behind the projector's nearest one counts as seen

    def axial_sigma(self, z: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
        """σ_z (m) at depth z (m) and angle θ (rad), Nguyen et al. eq. 3."""
        z = np.asarray(z, np.float64)
        theta = np.minimum(np.asarray(theta, np.float64), math.radians(89.0))
        return (self.axial_base_m + self.axial_quad * (z - self.axial_z0_m) ** 2
                + self.axial_angle / np.sqrt(np.maximum(z, 1e-6)) * theta ** 2 / (math.pi / 2 - theta) ** 2)

    def lateral_sigma_px(self, theta: np.ndarray | float, focal_px: float) -> np.ndarray:
        """σ_L in pixels of a camera of ``focal_px``: the Kinect's eq. 1 in metres, seen by this camera."""
        theta = np.minimum(np.asarray(theta, np.float64), math.radians(89.0))
        kinect_px = self.lateral_px + self.lateral_angle_px * theta / (math.pi / 2 - theta)
        return kinect_px * focal_px / self.sensor_focal_px

    def depth_step(self, z: np.ndarray | float) -> np.ndarray:
        """The quantisation step (m) of depth at z: one disparity step of the sensor."""
        z = np.asarray(z, np.float64)
        return z ** 2 * self.disparity_step_px / (self.sensor_focal_px * self.baseline_m)

    def shadow_px(self, z_near: float, z_far: float, focal_px: float) -> float:
        """Width (px of a camera of ``focal_px``) of the projector's shadow behind an edge from z_near to z_far."""
        return focal_px * self.baseline_m * (1 / z_near - 1 / z_far)


@dataclass(frozen=True)
class ColourNoise:
    """The colour camera's parameters (module docstring): chosen values of a published model."""

    exposure_sigma_ev: float = 0.1
    blur_sigma_px: float = 0.5
    shot_noise: float = 1e-4
    read_noise: float = 0.004


@dataclass(frozen=True)
class SensorModel:
    """A named camera: its depth and colour models; None where that image comes out as rendered."""

    name: str
    depth: DepthNoise | None = None
    colour: ColourNoise | None = None

    @property
    def ideal(self) -> bool:
        return self.depth is None and self.colour is None

    def to_dict(self) -> dict:
        """Every parameter, JSON-friendly."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SensorModel":
        depth, colour = d.get("depth"), d.get("colour")
        return cls(d["name"], DepthNoise(**depth) if depth is not None else None,
                   ColourNoise(**colour) if colour is not None else None)


#: The presets by name: ``ideal`` (as rendered) and ``realistic`` (the structured-light camera above).
SENSORS: dict[str, SensorModel] = {
    "ideal": SensorModel("ideal"),
    "realistic": SensorModel("realistic", DepthNoise(), ColourNoise()),
}


def sensor_model(name: str) -> SensorModel:
    """A preset of :data:`SENSORS` by name; ValueError names the choices."""
    if name not in SENSORS:
        raise ValueError(f"sensor {name!r}: choose one of {', '.join(SENSORS)}")
    return SENSORS[name]


@dataclass
class Sensor:
    """A :class:`SensorModel` with its own random stream: :meth:`capture` turns one rendered frame
    into the sensor's; :meth:`reset` re-seeds, so the same seed gives the same frames."""

    model: SensorModel
    seed: int | list[int] = 0
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self):
        self.reset(self.seed)

    @property
    def ideal(self) -> bool:
        return self.model.ideal

    def reset(self, seed: int | list[int]) -> None:
        self.seed, self.rng = seed, np.random.default_rng(seed)

    def capture(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 H×W×3, depth float32 m with 0 where invalid) as the sensor sees the rendered
        ``rgb`` and ``depth`` (optical-axis metres) of a camera with intrinsics ``K``."""
        m = self.model
        out_depth = depth.astype(np.float32) if m.depth is None else noisy_depth(depth, rgb, K, m.depth, self.rng)
        out_rgb = rgb if m.colour is None else noisy_colour(rgb, m.colour, self.rng)
        return out_rgb, out_depth

    def capture_colour(self, rgb: np.ndarray) -> np.ndarray:
        """The colour image alone (uint8 H×W×3) as the sensor sees the rendered ``rgb``."""
        return rgb if self.model.colour is None else noisy_colour(rgb, self.model.colour, self.rng)


def surface_angle(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """θ (rad) between each pixel's surface normal and its viewing ray, from the depth image."""
    h, w = depth.shape
    vs, us = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    points = np.stack([(us - K[0, 2]) / K[0, 0] * z, (vs - K[1, 2]) / K[1, 1] * z, z], -1)
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    normal = np.cross(du, dv)
    cos = np.abs((normal * points).sum(-1)) / np.maximum(
        np.linalg.norm(normal, axis=-1) * np.linalg.norm(points, axis=-1), 1e-12)
    return np.arccos(np.clip(cos, 0.0, 1.0))


def projector_shadow(depth: np.ndarray, focal_px: float, baseline_m: float, tolerance_m: float) -> np.ndarray:
    """Pixels the projector, ``baseline_m`` along the camera's +x, cannot light: per row, a pixel is
    lit when it is the nearest (within ``tolerance_m``) of all pixels that fall in its projector column."""
    h, w = depth.shape
    seen = depth > 0
    z = np.where(seen, depth, np.inf).astype(np.float64)
    shift = focal_px * baseline_m / z  # px; 0 where there is no surface
    offset = int(math.ceil(shift.max(initial=0.0))) + 1
    columns = w + offset + 1
    key = np.arange(h)[:, None] * columns + np.floor(np.arange(w)[None, :] - shift).astype(np.int64) + offset
    nearest = np.full(h * columns, np.inf)
    np.minimum.at(nearest, key[seen], z[seen])
    shadow = np.zeros((h, w), bool)
    shadow[seen] = z[seen] > nearest[key[seen]] + tolerance_m
    return shadow


def noisy_depth(depth: np.ndarray, rgb: np.ndarray | None, K: np.ndarray, p: DepthNoise,
                rng: np.random.Generator) -> np.ndarray:
    """The sensor's depth (float32 m, 0 = invalid) of the rendered ``depth`` (module docstring, in that order)."""
    focal = float(K[0, 0])
    z = depth.astype(np.float64)
    theta = surface_angle(z, K)
    invalid = (z <= 0) | projector_shadow(z, focal, p.baseline_m, p.shadow_tolerance_m)
    invalid |= theta > math.radians(p.max_angle_deg)
    if rgb is not None and p.dark_luma > 0:
        luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0
        invalid |= luma < p.dark_luma
    h, w = z.shape
    sigma = p.lateral_sigma_px(theta, focal)
    map_u = (np.arange(w)[None, :] + rng.standard_normal((h, w)) * sigma).astype(np.float32)
    map_v = (np.arange(h)[:, None] + rng.standard_normal((h, w)) * sigma).astype(np.float32)
    z = np.where(invalid, 0.0, z)
    z = cv2.remap(z.astype(np.float32), map_u, map_v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    theta = cv2.remap(theta.astype(np.float32), map_u, map_v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    z = z.astype(np.float64)
    valid = z > 0
    z = np.where(valid, z + rng.standard_normal((h, w)) * p.axial_sigma(np.where(valid, z, 1.0), theta), 0.0)
    fb = p.sensor_focal_px * p.baseline_m
    disparity = np.round(fb / np.where(z > 0, z, np.inf) / p.disparity_step_px) * p.disparity_step_px
    z = np.where(disparity > 0, fb / np.maximum(disparity, 1e-12), 0.0)
    z[(z < p.min_range_m) | (z > p.max_range_m)] = 0.0
    return z.astype(np.float32)


def noisy_colour(rgb: np.ndarray, p: ColourNoise, rng: np.random.Generator) -> np.ndarray:
    """The sensor's colour (uint8) of the rendered ``rgb``: exposure, blur, Poisson–Gaussian noise."""
    image = rgb.astype(np.float32) / 255.0
    image *= float(2.0 ** (rng.standard_normal() * p.exposure_sigma_ev))
    if p.blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), p.blur_sigma_px)
    image = np.clip(image, 0.0, 1.0)
    sigma = np.sqrt(p.shot_noise * image + p.read_noise ** 2)
    image = image + rng.standard_normal(image.shape).astype(np.float32) * sigma
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
