"""Object models as SAPIEN bodies: a dynamic rigid body of convex parts, and its render mesh.

Shared by the grasp scene (:mod:`mgrobot.sim.scene`) and the object-set picture
(:mod:`mgrobot.sim.gallery`), so an object looks the same in both.
"""

from __future__ import annotations

import numpy as np
import sapien
import sapien.physx as physx
import sapien.render as render
from scipy.spatial import ConvexHull

from mgdata.errors import DataError
from mgdata.episode.records import SceneObject

from mgrobot.sim.config import PhysicsConfig
from mgrobot.sim.objects import ObjectModel

__all__ = ["PlacedObject", "render_body", "rigid_body"]


class PlacedObject:
    """An object model living in the scene as a dynamic rigid body."""

    def __init__(self, model: ObjectModel, entity: sapien.Entity, body: physx.PhysxRigidDynamicComponent):
        self.model, self.entity, self.body = model, entity, body
        self.seg_id = -1  # the entity's per_scene_id, which SAPIEN reassigns on every add
        self.material: render.RenderMaterial | None = None  # its render material, recoloured by randomization

    @property
    def pose7(self) -> np.ndarray:
        p = self.entity.pose
        return np.concatenate([p.p, p.q]).astype(np.float64)

    def record(self) -> SceneObject:
        return SceneObject(self.model.id, self.model.set, self.model.mesh_hash, self.model.scale, self.pose7,
                           source=self.model.source)

    def __repr__(self) -> str:
        return f"PlacedObject({self.model.id!r}, pose={np.round(self.pose7, 3).tolist()})"


def rigid_body(model: ObjectModel, material: physx.PhysxMaterial, physics: PhysicsConfig) -> PlacedObject:
    """``model`` as an entity with its dynamic body (its mass spread over the parts' hulls, ``physics``'s
    offsets and solver iterations) and render mesh, not yet in a scene."""
    entity = sapien.Entity()
    entity.name = model.id
    body = physx.PhysxRigidDynamicComponent()
    volume = sum(float(ConvexHull(p).volume) for p in model.parts)
    for part in model.parts:
        shape = physx.PhysxCollisionShapeConvexMesh(part, [1.0, 1.0, 1.0], material)
        shape.set_density(model.mass / volume)
        shape.set_contact_offset(physics.contact_offset)
        shape.set_rest_offset(physics.rest_offset)
        body.attach(shape)
    # SAPIEN's body/shape configs are process-global: pin this scene's values on the body itself
    body.set_solver_position_iterations(physics.position_iterations)
    body.set_solver_velocity_iterations(physics.velocity_iterations)
    if len(body.collision_shapes) != len(model.parts):
        lost = len(model.parts) - len(body.collision_shapes)
        raise DataError(f"{model.id}: {lost} collision part(s) failed to cook")
    entity.add_component(body)
    entity.add_component(render_body(model.vertices, model.faces, model.color, model.smooth))
    return PlacedObject(model, entity, body)


def render_body(vertices: np.ndarray, faces: np.ndarray, colour, smooth: bool) -> render.RenderBodyComponent:
    """Render mesh: shared vertices with averaged normals if ``smooth`` (scans), else flat-shaded faces
    (procedural solids)."""
    v, f = np.asarray(vertices), np.asarray(faces).astype(np.uint32)
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if smooth:
        vn = np.zeros_like(v)
        np.add.at(vn, f.reshape(-1), np.repeat(normals, 3, axis=0))
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
        verts, faces, vnormals = v, f, vn
    else:
        verts = tri.reshape(-1, 3)
        faces = np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)
        vnormals = np.repeat(normals, 3, axis=0)
    material = render.RenderMaterial(base_color=list(colour), roughness=0.6, specular=0.3)
    shape = render.RenderShapeTriangleMesh(verts.astype(np.float32), faces, vnormals.astype(np.float32),
                                           np.zeros((len(verts), 2), np.float32), material)
    comp = render.RenderBodyComponent()
    comp.attach(shape)
    return comp
