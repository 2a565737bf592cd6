"""The VIMA-like tabletop simulator: PyBullet scenes, a floating suction gripper, cameras, the evaluation oracle.

`TabletopEnv` implements `ive.world.Robot` (what the agent may use: `objects`, `observe`,
`pick_place`) and adds ground truth for evaluation only (`object_poses`, `contacts`,
`evaluation_graph`). `TabletopGymEnv` is a world as a Gymnasium env, registered here as
``ive/Tabletop-v0`` (``gymnasium.make("ive/Tabletop-v0", world=env)`` after ``import ive.sim``, or
``gymnasium.make("ive.sim:ive/Tabletop-v0")`` without it). Nothing here knows about agents or models.
"""

import gymnasium as _gymnasium

from . import tangram  # noqa: F401  (registers the tangram's pieces and preset, as a plugin would)
from .camera import CameraConfig, CameraModel, front_camera, top_camera
from .env import PhysicsConfig, PickPlaceError, TabletopEnv
from .grid import grid_overlay, save_grid_overlay
from .gym_env import ENTRY_POINT, GYM_ENV_ID, TabletopGymEnv
from .oracle import (
    BEHIND,
    FINE_RELATIONS,
    IN_FRONT_OF,
    LEFT_OF,
    ORACLES,
    RIGHT_OF,
    Contact,
    ObjectPose,
    Oracle,
    evaluation_graph,
    evaluation_graphs,
    oracle_named,
)
from .scene import PRESETS, ObjectSpec, SceneError, register_preset
from .shapes import COLOURS, SHAPE_SOURCES, SHAPES, UnknownShapeError, register_shape
from .snapshot import save_snapshot

if GYM_ENV_ID not in _gymnasium.registry:  # a string entry point: registering imports nothing
    _gymnasium.register(id=GYM_ENV_ID, entry_point=ENTRY_POINT)

__all__ = [
    "BEHIND",
    "COLOURS",
    "FINE_RELATIONS",
    "GYM_ENV_ID",
    "IN_FRONT_OF",
    "LEFT_OF",
    "PRESETS",
    "RIGHT_OF",
    "SHAPES",
    "SHAPE_SOURCES",
    "CameraConfig",
    "CameraModel",
    "Contact",
    "ObjectPose",
    "ObjectSpec",
    "ORACLES",
    "Oracle",
    "PhysicsConfig",
    "PickPlaceError",
    "SceneError",
    "TabletopEnv",
    "TabletopGymEnv",
    "UnknownShapeError",
    "evaluation_graph",
    "evaluation_graphs",
    "oracle_named",
    "register_preset",
    "register_shape",
    "front_camera",
    "grid_overlay",
    "save_grid_overlay",
    "save_snapshot",
    "top_camera",
]
