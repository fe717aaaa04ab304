"""``network`` / ``mag``: a trained affordance network run over 16 rotations (:func:`mgmodel.infer.predict`).

The two differ only in the checkpoint they accept (:data:`NETWORK_POLICIES`). Their decision
``rule`` (:data:`RULES`) over the 16 maps is the paper's ``argmax`` of every grasp, or ``clear``:
the most graspable grasp centred on a perceived object whose open fingers come down on none — the
antipodal baseline's finger footprint, over every perceived object at any height, with a margin
for the rim the sensor loses and nothing assumed free beyond the image —, or
``ranked``: Dex-Net's candidate-and-rank scheme, the antipodal sampler proposing and the network
choosing among the feasible, clear grasps it proposes. A network trained to see depth
(``--input rgbd`` or ``depth``, which its checkpoint records) gets the observation's depth as the
sensor gave it (:attr:`PolicyObservation.raw_depth`: holes as zeros), and fills and scales it as
its training did (:mod:`mgmodel.depth`). torch is imported when a network is loaded or run, not
with this module, so the CLI starts without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mgdata.errors import DataError
from mgdata.episode.records import N_ANGLES, angle_of_index

from mgrobot.policy.antipodal import AntipodalConfig, AntipodalPolicy
from mgrobot.policy.base import GraspPlan, Policy, PolicyObservation
from mgrobot.policy.geometry import fingers_hit
from mgrobot.policy.registry import register_policy

__all__ = ["NETWORK_POLICIES", "RULES", "NetworkConfig", "NetworkPolicy", "load_model"]

NETWORK_POLICIES = {"network": ("metagrasp",), "mag": ("mag", "mag-bg")}  # policy → checkpoint archs it accepts
#: A network policy's decision rule over its 16 maps: the paper's argmax (eq. 1), the best grasp
#: centred on a perceived object with both open fingers clear of every object, or the best of the
#: antipodal sampler's feasible clear grasps (module docstring).
RULES = ("argmax", "clear", "ranked")


@dataclass(frozen=True)
class NetworkConfig:
    """A network policy's options: its network (a ``checkpoint`` path, or an already built ``model``),
    test-time augmentation (:data:`mgmodel.choices.TTA`), decision ``rule`` and retry memory."""

    checkpoint: str | Path | None = None
    model: object = field(default=None, compare=False, repr=False)
    tta: str = "none"
    rule: str = "argmax"
    retry_memory: bool = True  # False: every plan a fresh scene (on-policy collection)


@dataclass
class _Failed:
    u: int
    v: int
    angle_index: int
    patch: np.ndarray  # the colour image around (u, v) when the grasp was planned


class NetworkPolicy(Policy):
    """The affordance network over 16 rotations; ``mag`` is the same code with a MAG checkpoint.

    Inference is deterministic, so after a failure that left the scene as it was (a finger landed
    on a neighbour, the object was too wide there) the same grasp would be chosen again and fail
    again. The policy therefore remembers its failed grasps and excludes each one (a disk of
    ``retry_radius`` px, its angle bin and the neighbouring ones, and the same closing line turned
    by π) for as long as the image around it is unchanged (a failed grasp nudges the object a
    pixel or two: measured 4–5 % of a 25² patch changed, against 16 % and more where an object
    really moved); ``retry_memory=False`` turns this off.
    With ``rule="argmax"`` the pixel is taken as predicted — if it lies on the table the gripper
    will close on nothing, which is what a real robot would do. ``rule="clear"`` takes the most
    graspable of the ``clear_candidates`` best grasps that is centred on a perceived object and
    whose open fingers (the antipodal baseline's footprint, scaled by the seen depth) come down on
    no object, with a margin of ``clear_margin_px`` (a depth sensor loses a pixel or two of every
    object's rim, :mod:`mgrobot.sim.sensor`) and not beyond the image, which the camera did not
    see; where none of them is, the argmax. ``rule="ranked"`` lets the antipodal baseline's
    sampler propose (its ``ranked_candidates`` best grasps, checked on both pad edges) and takes,
    of those with fingers clear and antipodal quality at least ``ranked_min_quality``, the one the
    network finds most graspable (the better of its two bins for that closing line); where none
    qualifies, the clear rule. The sampler draws from its own seeded stream.
    """

    retry_radius = 4  # px excluded around a failed grasp
    _patch_radius = 12  # px of image compared to tell whether the scene there has changed
    _pixel_change = 30  # of 255: a pixel that moved this much has changed...
    _patch_change = 0.10  # ...and the scene there has changed when this share of the patch has
    _max_failed = 16
    clear_candidates = 4000  # best grasps the clear rule checks, of 16 × H × W
    clear_margin_px = 2  # the clear rule's fingers keep this far from a perceived object: the rim a depth edge loses
    ranked_candidates = 32  # antipodal grasps the ranked rule lets the network choose from ...
    ranked_min_quality = 0.8  # ... of those whose worse contact angle is within ~37° of the closing line

    def __init__(self, model, name: str = "network", seed: int | list[int] = 0, retry_memory: bool = True,
                 tta: str = "none", rule: str = "argmax"):
        if rule not in RULES:
            raise DataError(f"network policy rule {rule!r}: expected one of {', '.join(RULES)}")
        self.retry_memory, self.tta, self.rule = retry_memory, tta, rule
        self._failed: list[_Failed] = []
        super().__init__(seed)
        if name not in NETWORK_POLICIES:
            raise DataError(f"network policy {name!r}: expected one of {', '.join(NETWORK_POLICIES)}")
        arch = getattr(getattr(model, "config", None), "arch", None)
        if arch is not None and arch not in NETWORK_POLICIES[name]:
            raise DataError(f"policy {name!r} needs a checkpoint of arch {' or '.join(NETWORK_POLICIES[name])}, "
                            f"got a {arch!r} model")
        self.model, self.name = model, name
        self.keep_maps = False  # set by a recording evaluation: the 16 maps of the last plan stay in last_maps
        self.last_maps = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, name: str = "network", seed: int | list[int] = 0,
                        tta: str = "none", rule: str = "argmax") -> "NetworkPolicy":
        return cls(load_model(path), name, seed, tta=tta, rule=rule)

    def _depth(self, obs: PolicyObservation) -> np.ndarray | None:
        """The sensor's depth for a network that sees depth (None for a colour-only one)."""
        seen = getattr(getattr(self.model, "config", None), "input", "rgb")
        if seen == "rgb":
            return None
        if obs.raw_depth is None:
            raise DataError(f"policy {self.name!r}: the network sees {seen!r}, and the observation carries no "
                            f"sensor depth (raw_depth)")
        return obs.raw_depth

    def reset(self, seed: int | list[int]) -> None:
        super().reset(seed)
        self._failed = []
        self._sampler = AntipodalPolicy(seed, AntipodalConfig(refine=self.ranked_candidates)) \
            if self.rule == "ranked" else None

    def plan(self, obs: PolicyObservation) -> GraspPlan:
        from mgmodel.infer import predict

        exclude = self._excluded(obs.rgb)
        clear = self.rule in ("clear", "ranked")
        pred = predict(self.model, obs.rgb, return_maps=self.keep_maps or clear, exclude=exclude, tta=self.tta,
                       depth=self._depth(obs))
        u, v, angle, score = pred.u, pred.v, pred.angle, pred.score
        extras = {}
        if self.rule == "ranked":
            ranked = self._ranked_grasp(pred.maps[:, 0], obs, exclude)
            extras["ranked"] = ranked is not None
            if ranked is not None:
                u, v, k, score, extras["quality"] = ranked
                angle, clear = angle_of_index(k), False
        if clear:
            found = self._clear_grasp(pred.maps[:, 0], obs, exclude)
            extras["clear"] = found is not None
            if found is not None:
                u, v, k, score = found
                angle = angle_of_index(k)
        self.last_maps = pred.maps if self.keep_maps else None
        world = obs.world_point(u, v)
        extras.update(world_point=[float(x) for x in world], on_object=bool(obs.mask[v, u]))
        if exclude is not None:
            extras["avoided_failures"] = len(self._failed)
        return GraspPlan(u, v, angle, score, extras)

    def _ranked_grasp(self, graspable: np.ndarray, obs: PolicyObservation,
                      exclude: np.ndarray | None) -> tuple[int, int, int, float, float] | None:
        """(u, v, angle bin, probability, antipodal quality) of the network's pick among the sampler's
        qualifying grasps, or None where none qualifies."""
        best = None
        for g in self._sampler.candidates(obs):
            if g.collides or not g.reaches or g.quality < self.ranked_min_quality:
                continue
            for k in (g.bin, g.bin + N_ANGLES // 2):
                p = float(graspable[k, g.v, g.u])
                if (exclude is None or not exclude[k, g.v, g.u]) and (best is None or p > best[3]):
                    best = (g.u, g.v, k, p, g.quality)
        return best

    def _clear_grasp(self, graspable: np.ndarray, obs: PolicyObservation,
                     exclude: np.ndarray | None) -> tuple[int, int, int, float] | None:
        """(u, v, angle bin, probability) of the most graspable clear grasp among the best candidates."""
        g = np.where(obs.mask[None], graspable, -1.0)
        if exclude is not None and not exclude.all():
            g[exclude] = -1.0
        flat = g.reshape(-1)
        top = np.argpartition(flat, -self.clear_candidates)[-self.clear_candidates:] \
            if flat.size > self.clear_candidates else np.arange(flat.size)
        top = top[np.argsort(-flat[top], kind="stable")]
        top = top[flat[top] >= 0]
        if not len(top):
            return None
        n, h, w = g.shape
        k, v, u = top // (h * w), (top // w) % h, top % w
        c = AntipodalConfig()
        mpp = obs.metres_per_pixel * obs.depth[v, u].astype(np.float64) / float(obs.camera.world_T_camera[2, 3])
        hit = fingers_hit(_grown(obs.mask, self.clear_margin_px), u, v, k * (2 * math.pi / n), c.max_opening / mpp,
                          c.finger_thickness / mpp, c.pad_width / mpp, outside=True)
        if hit.all():
            return None
        i = int(np.argmin(hit))
        return int(u[i]), int(v[i]), int(k[i]), float(graspable[k[i], v[i], u[i]])

    def feedback(self, obs: PolicyObservation, plan: GraspPlan, success: bool) -> None:
        if self.retry_memory and not success:
            self._failed = self._failed[-(self._max_failed - 1):] + [
                _Failed(plan.u, plan.v, plan.angle_index, self._patch(obs.rgb, plan.u, plan.v))]

    def _patch(self, rgb: np.ndarray, u: int, v: int) -> np.ndarray:
        r = self._patch_radius
        return rgb[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1].astype(np.int16)

    def _excluded(self, rgb: np.ndarray) -> np.ndarray | None:
        """The (16, H, W) grasps not to retry, or None when no remembered failure still applies."""
        self._failed = [f for f in self._failed if (np.abs(self._patch(rgb, f.u, f.v) - f.patch).max(-1)
                                                    > self._pixel_change).mean() < self._patch_change]
        if not self._failed:
            return None
        h, w = rgb.shape[:2]
        exclude = np.zeros((N_ANGLES, h, w), bool)
        yy, xx = np.ogrid[:h, :w]
        for f in self._failed:
            disk = (xx - f.u) ** 2 + (yy - f.v) ** 2 <= self.retry_radius ** 2
            for dk in (-1, 0, 1, N_ANGLES // 2 - 1, N_ANGLES // 2, N_ANGLES // 2 + 1):
                exclude[(f.angle_index + dk) % N_ANGLES] |= disk
        return exclude


def _grown(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` grown by a disk of ``px`` pixels (unchanged for 0)."""
    if px <= 0:
        return mask
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), disk).astype(bool)


def load_model(path: str | Path):
    """The trained network of a checkpoint written by ``metagrasp train`` (:mod:`mgmodel.checkpoint`)."""
    from mgmodel.checkpoint import load_model as load_checkpoint_model
    from mgmodel.pretrained import resolve

    path = resolve(path)
    if not path.is_file():
        raise DataError(f"checkpoint {path}: no such file (train one with `metagrasp train`, or pass "
                        "--checkpoint pretrained)")

    model, _ = load_checkpoint_model(path)
    return model



def _network_policy(name: str):
    """The factory of network policy ``name``: the model given, or loaded from the checkpoint."""

    def build(seed, config: NetworkConfig) -> NetworkPolicy:
        model = config.model
        if model is None:
            if config.checkpoint is None:
                raise DataError(f"policy {name!r} needs a checkpoint: pass --checkpoint PATH")
            model = load_model(config.checkpoint)
        return NetworkPolicy(model, name, seed, retry_memory=config.retry_memory, tta=config.tta, rule=config.rule)

    return build


for _name in NETWORK_POLICIES:
    register_policy(_name, _network_policy(_name), NetworkConfig)
