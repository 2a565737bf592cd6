"""`TabletopGymEnv`: the tabletop as a reward-free Gymnasium environment for the RL baselines (SB3).

Action: ``[pick_x, pick_y, place_x, place_y(, rotation)]`` in [-1, 1], scaled to the workspace
(x in [0.25, 0.75] m, y in [-0.5, 0.5] m) and to [-pi, pi] rad. Observation: the top camera's RGB
image, (H, W, 3) uint8. Reward: always 0 (exploration baselines add their own intrinsic reward).
Episodes never terminate; they are truncated after `max_episode_steps` if given. `info` carries the
primitive's outcome. This module knows nothing of agents or of the oracle.

`action_box` and `scale_action` are that action mapping on its own, so that the RL session, which
acts in the run's own `TabletopEnv` rather than in one this wrapper builds, maps actions the same way.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ive.world import Workspace

from .camera import top_camera
from .env import DEFAULT_PHYSICS, PhysicsConfig, TabletopEnv

Point = tuple[float, float]


def action_box(rotation: bool) -> spaces.Box:
    """The normalised action space: ``[pick_x, pick_y, place_x, place_y(, rotation)]`` in [-1, 1]."""
    return spaces.Box(-1.0, 1.0, shape=(5 if rotation else 4,), dtype=np.float32)


def scale_action(action: np.ndarray, workspace: Workspace, rotation: bool) -> tuple[Point, Point, float]:
    """(pick_xy, place_xy, rotation) of a normalised action, clipped to [-1, 1] and scaled to the
    workspace and to [-pi, pi] rad (0 without `rotation`); ValueError if its shape is not `action_box`'s."""
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
    expected = (5 if rotation else 4,)
    if a.shape != expected:
        raise ValueError(f"expected an action of shape {expected}, got {a.shape}")
    pick, place = _points(a, workspace)
    return pick, place, float(a[4]) * math.pi if rotation else 0.0


def _points(action: np.ndarray, ws: Workspace) -> tuple[Point, Point]:
    """Workspace (pick_xy, place_xy) of the first four entries of a normalised action (no clipping)."""

    def scale(u: float, lo: float, hi: float) -> float:
        return lo + (float(u) + 1.0) / 2.0 * (hi - lo)

    pick = (scale(action[0], ws.x_min, ws.x_max), scale(action[1], ws.y_min, ws.y_max))
    place = (scale(action[2], ws.x_min, ws.x_max), scale(action[3], ws.y_min, ws.y_max))
    return pick, place


class TabletopGymEnv(gym.Env):
    """Gymnasium wrapper over `TabletopEnv` with normalised continuous actions and top-view images."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        preset: str | None = "vima5",
        n_objects: int = 5,
        image_size: tuple[int, int] = (128, 256),
        rotation: bool = False,
        max_episode_steps: int | None = None,
        physics: PhysicsConfig = DEFAULT_PHYSICS,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.sim = TabletopEnv(
            preset=preset, n_objects=n_objects, seed=0, cameras=(top_camera(*image_size),), physics=physics
        )
        self.rotation = rotation
        self.max_episode_steps = max_episode_steps
        self.action_space = action_box(rotation)
        self.observation_space = spaces.Box(0, 255, shape=(*image_size, 3), dtype=np.uint8)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        scene_seed = int(self.np_random.integers(2**31 - 1))
        self.sim.reset(scene_seed)
        self._steps = 0
        return self._image(), {"scene_seed": scene_seed}

    def step(self, action: np.ndarray):
        pick, place, rotation = scale_action(action, self.sim.workspace, self.rotation)
        result = self.sim.pick_place(pick, place, rotation)
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        info = {
            "picked": result.picked,
            "left_workspace": result.left_workspace,
            "toppled": result.toppled,
            "moved": result.moved,
        }
        return self._image(), 0.0, False, truncated, info

    def action_to_points(self, action: np.ndarray) -> tuple[Point, Point]:
        """Workspace (pick_xy, place_xy) of a normalised action."""
        return _points(action, self.sim.workspace)

    def render(self) -> np.ndarray | None:
        return self._image() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.sim.close()

    def _image(self) -> np.ndarray:
        return self.sim.observe().top.rgb.copy()
