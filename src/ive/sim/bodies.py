"""PyBullet bodies for the tabletop: the table, and objects built from `shapes` geometry, with shape caching.

Collision shapes are compounds of convex hulls, one per `shapes.Piece`, loaded from small Wavefront OBJ
files (PyBullet's `createCollisionShapeArray` takes convex meshes only as files). They live in one directory
per user under the temporary directory, named by a hash of their text, and are written atomically: every
process (worker processes too, which exit without running `atexit`) shares them, and none leaves a copy.
Visual shapes are in-memory meshes. Shape ids are cached per physics client; the visual meshes' vertex lists,
once per process. This module knows nothing of scenes, cameras or agents.
"""

from __future__ import annotations

import functools
import getpass
import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ._bullet import pybullet as p
from .shapes import colour_rgb, is_flat, piece_obj_text, shape_geometry, visual_mesh

OBJECT_MASS = 0.1
"""Mass of every object (kg); VimaBench also gives its objects fixed small masses."""

LATERAL_FRICTION = 0.6

_PRIVATE_MESH_DIR: Path | None = None


def mesh_dir() -> Path:
    """The directory of the collision meshes: ``ive-sim-meshes-<user>`` in the temporary directory, made where
    absent; a private one (``mkdtemp``) when that name is taken by a directory this user does not own."""
    global _PRIVATE_MESH_DIR
    if _PRIVATE_MESH_DIR is not None:
        return _PRIVATE_MESH_DIR
    directory = Path(tempfile.gettempdir()) / f"ive-sim-meshes-{getpass.getuser()}"
    directory.mkdir(mode=0o700, exist_ok=True)
    if directory.is_dir() and not directory.is_symlink() and directory.stat().st_uid == os.getuid():
        return directory
    _PRIVATE_MESH_DIR = Path(tempfile.mkdtemp(prefix="ive-sim-meshes-"))
    return _PRIVATE_MESH_DIR


def piece_files(shape: str) -> list[str]:
    """Paths of the OBJ files holding the convex pieces of `shape`, written where absent."""
    geometry = shape_geometry(shape)
    stem = shape.replace(" ", "_")
    directory = mesh_dir()
    paths = []
    for i, piece in enumerate(geometry.pieces):
        text = piece_obj_text(piece)
        path = directory / f"{stem}_{i}_{hashlib.sha256(text.encode()).hexdigest()[:16]}.obj"
        if not path.exists():
            partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
            partial.write_text(text)
            partial.replace(path)  # atomic: another process never reads half a file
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


FLAT_INERTIA = 1e6
"""How many times its own a flat shape's moment of inertia about the horizontal axes is made."""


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
    if is_flat(shape):  # turns about z only: no torque about x or y moves it measurably
        ixx, iyy, izz = p.getDynamicsInfo(body, -1, physicsClientId=cache.client)[2]
        inertia = (ixx * FLAT_INERTIA, iyy * FLAT_INERTIA, izz)
        p.changeDynamics(body, -1, localInertiaDiagonal=inertia, physicsClientId=cache.client)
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
