"""The VIMA-like tabletop simulator: PyBullet scenes, a floating suction gripper, cameras, the evaluation oracle.

`TabletopEnv` implements `ive.world.Robot` (what the agent may use: `objects`, `observe`,
`pick_place`) and adds ground truth for evaluation only (`object_poses`, `contacts`,
`evaluation_graph`). `TabletopGymEnv` wraps it for RL baselines. Nothing here knows about agents
or models.
"""

from .camera import CameraConfig, CameraModel, front_camera, top_camera
from .env import PhysicsConfig, PickPlaceError, TabletopEnv
from .grid import grid_overlay, save_grid_overlay
from .gym_env import TabletopGymEnv
from .oracle import (
    BEHIND,
    FINE_RELATIONS,
    IN_FRONT_OF,
    LEFT_OF,
    RIGHT_OF,
    Contact,
    ObjectPose,
    OracleConfig,
    evaluation_graph,
)
from .scene import PRESETS, ObjectSpec, SceneError
from .shapes import COLOURS, SHAPES, UnknownShapeError
from .snapshot import save_snapshot

__all__ = [
    "BEHIND",
    "COLOURS",
    "FINE_RELATIONS",
    "IN_FRONT_OF",
    "LEFT_OF",
    "PRESETS",
    "RIGHT_OF",
    "SHAPES",
    "CameraConfig",
    "CameraModel",
    "Contact",
    "ObjectPose",
    "ObjectSpec",
    "OracleConfig",
    "PhysicsConfig",
    "PickPlaceError",
    "SceneError",
    "TabletopEnv",
    "TabletopGymEnv",
    "UnknownShapeError",
    "evaluation_graph",
    "front_camera",
    "grid_overlay",
    "save_grid_overlay",
    "save_snapshot",
    "top_camera",
]
