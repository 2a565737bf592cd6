"""PyBullet bodies for the tabletop: the table, and objects built from `shapes` geometry, with shape caching.

Collision shapes are compounds of convex hulls, one per `shapes.Piece`, loaded from small Wavefront OBJ
files that this module writes once per process into a temporary directory (PyBullet's
`createCollisionShapeArray` takes convex meshes only as files). Visual shapes are in-memory meshes.
Shape ids are cached per physics client; the visual meshes' vertex lists, once per process. This module
knows nothing of scenes, cameras or agents.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ._bullet import pybullet as p
from .shapes import colour_rgb, piece_obj_text, shape_geometry, visual_mesh

OBJECT_MASS = 0.1
"""Mass of every object (kg); VimaBench also gives its objects fixed small masses."""

LATERAL_FRICTION = 0.6

_MESH_DIR: Path | None = None


def _mesh_dir() -> Path:
    global _MESH_DIR
    if _MESH_DIR is None:
        _MESH_DIR = Path(tempfile.mkdtemp(prefix="ive-sim-meshes-"))
        atexit.register(shutil.rmtree, _MESH_DIR, True)
    return _MESH_DIR


def piece_files(shape: str) -> list[str]:
    """Paths of the OBJ files holding the convex pieces of `shape`, written on first use."""
    geometry = shape_geometry(shape)
    stem = shape.replace(" ", "_")
    paths = []
    for i, piece in enumerate(geometry.pieces):
        path = _mesh_dir() / f"{stem}_{i}.obj"
        if not path.exists():
            path.write_text(piece_obj_text(piece))
        paths.append(str(path))
    return paths


@functools.cache
def _visual_mesh_lists(shape: str) -> tuple[list[list[float]], list[int], list[list[float]]]:
    """Vertices, triangle indices and normals of `shape`'s visual mesh as the lists PyBullet takes, built
    once per process (the ids PyBullet gives them are per client, and die with every reset). Read-only."""
    mesh = visual_mesh(shape_geometry(shape))
    return mesh.vertices.tolist(), mesh.indices.tolist(), mesh.normals.tolist()


@dataclass
class ShapeCache:
    """Collision and visual shape ids created in one physics client (invalid after `resetSimulation`)."""

    client: int
    collision: dict[str, int] = field(default_factory=dict)
    visual: dict[tuple[str, str], int] = field(default_factory=dict)

    def collision_shape(self, shape: str) -> int:
        if shape not in self.collision:
            files = piece_files(shape)
            shape_id = p.createCollisionShapeArray(
                shapeTypes=[p.GEOM_MESH] * len(files),
                fileNames=files,
                meshScales=[[1, 1, 1]] * len(files),
                physicsClientId=self.client,
            )
            if shape_id < 0:
                raise RuntimeError(f"PyBullet could not build the collision shape of {shape!r}")
            self.collision[shape] = shape_id
        return self.collision[shape]

    def visual_shape(self, shape: str, colour: str) -> int:
        key = (shape, colour)
        if key not in self.visual:
            vertices, indices, normals = _visual_mesh_lists(shape)
            shape_id = p.createVisualShape(
                p.GEOM_MESH,
                vertices=vertices,
                indices=indices,
                normals=normals,
                rgbaColor=(*colour_rgb(colour), 1.0),
                specularColor=(0.1, 0.1, 0.1),
                physicsClientId=self.client,
            )
            if shape_id < 0:
                raise RuntimeError(f"PyBullet could not build the visual shape of {colour} {shape}")
            self.visual[key] = shape_id
        return self.visual[key]


def create_object(
    cache: ShapeCache, shape: str, colour: str, position: tuple[float, float, float], orientation: tuple[float, ...]
) -> int:
    body = p.createMultiBody(
        baseMass=OBJECT_MASS,
        baseCollisionShapeIndex=cache.collision_shape(shape),
        baseVisualShapeIndex=cache.visual_shape(shape, colour),
        basePosition=position,
        baseOrientation=orientation,
        physicsClientId=cache.client,
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=LATERAL_FRICTION,
        rollingFriction=1e-4,
        spinningFriction=1e-3,
        activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
        physicsClientId=cache.client,
    )
    return body


def set_asleep(client: int, bodies: list[int], asleep: bool) -> None:
    """Put bodies to sleep (no collision or solver work until something active touches them) or wake them."""
    state = p.ACTIVATION_STATE_SLEEP if asleep else p.ACTIVATION_STATE_WAKE_UP
    for body in bodies:
        p.changeDynamics(body, -1, activationState=state, physicsClientId=client)


def create_table(client: int) -> int:
    """An infinite collision plane at z = 0 with no visual shape (the cameras draw the table themselves)."""
    plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    # Without a visual shape PyBullet would draw the collision plane (a huge, slow, checkered quad);
    # a tiny box far under the table stands in and is never seen.
    hidden = p.createVisualShape(
        p.GEOM_BOX, halfExtents=(1e-3, 1e-3, 1e-3), visualFramePosition=(0, 0, -50), physicsClientId=client
    )
    table = p.createMultiBody(0, plane, hidden, physicsClientId=client)
    p.changeDynamics(table, -1, lateralFriction=LATERAL_FRICTION, physicsClientId=client)
    return table
