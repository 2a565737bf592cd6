"""`TabletopGymEnv`: a tabletop world as a reward-free Gymnasium environment (registered as ``ive/Tabletop-v0``).

The env acts in a simulator instance: one it builds (`preset`, `n_objects`, `physics`), or any world
it is given (``TabletopGymEnv(world=env)``: a `TabletopEnv` or another `ive.world.GroundTruth`, which
stays the caller's). This module knows nothing of agents, runs or the oracle.

API (Gymnasium's):

- Action: ``[pick_x, pick_y, place_x, place_y(, rotation)]`` in [-1, 1] (`action_box`), clipped and
  scaled to the workspace (x in [0.25, 0.75] m, y in [-0.5, 0.5] m) and to [-pi, pi] rad
  (`scale_action`); one action is one `pick_place`.
- Observation: the top camera's RGB image, (H, W, 3) uint8.
- Reward: always 0 (exploration baselines add their own). Episodes never terminate; they are truncated
  after `max_episode_steps` if given.
- ``step`` info: ``result`` (the world's `PickPlaceResult`), the commanded ``pick_xy``, ``place_xy``
  (m) and ``rotation`` (rad), and the result's ``picked``, ``left_workspace``, ``toppled``, ``moved``.
- ``reset(seed=...)`` seeds the env's generator as Gymnasium does; the layout seed is then drawn from
  it. ``reset(options=...)`` lets the caller choose instead (see `TabletopGymEnv.reset`): a layout
  seed, recorded poses to put back, or the scene kept as it is. Reset info: ``layout_seed``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ive.world import GroundTruth, Workspace

from .camera import top_camera
from .env import DEFAULT_PHYSICS, PhysicsConfig, TabletopEnv

Point = tuple[float, float]

GYM_ENV_ID = "ive/Tabletop-v0"
"""The id `TabletopGymEnv` is registered under with Gymnasium (on ``import ive.sim``)."""

ENTRY_POINT = "ive.sim.gym_env:TabletopGymEnv"
"""Its Gymnasium entry point: a string, so registering imports nothing."""

RESET_OPTIONS = frozenset({"layout_seed", "poses", "keep_layout"})

_BUILD_DEFAULTS = {"preset": "vima5", "n_objects": 5, "physics": DEFAULT_PHYSICS}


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
    """A tabletop world as a Gymnasium env: normalised pick-place actions, top-view images, reward 0.

    Args:
        preset, n_objects, physics: the `TabletopEnv` this env builds (and closes) when no `world` is given.
        image_size: (height, width) of the top view. Built here: the camera's size (default 128 x 256);
            with a `world`: its top view's size (None reads it from ``world.observe()``).
        rotation: whether the action has a fifth component, the rotation of the placed object.
        max_episode_steps: truncate episodes after this many steps (None: never).
        render_mode: None or ``"rgb_array"`` (the top view).
        world: act in this world instead (`ive.world.GroundTruth`); `close()` leaves it open.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        preset: str | None = "vima5",
        n_objects: int = 5,
        image_size: tuple[int, int] | None = None,
        rotation: bool = False,
        max_episode_steps: int | None = None,
        physics: PhysicsConfig = DEFAULT_PHYSICS,
        render_mode: str | None = None,
        *,
        world: GroundTruth | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.owns_world = world is None
        if world is None:
            size = image_size or (128, 256)
            world = TabletopEnv(
                preset=preset, n_objects=n_objects, seed=0, cameras=(top_camera(*size),), physics=physics
            )
        else:
            given = {"preset": preset, "n_objects": n_objects, "physics": physics}
            clashing = sorted(name for name, value in given.items() if value != _BUILD_DEFAULTS[name])
            if clashing:
                raise ValueError(f"{', '.join(clashing)} describe the simulator this env builds; with world= give none")
            size = _top_view_size(world, image_size)
        self.world: GroundTruth = world
        self.rotation = rotation
        self.max_episode_steps = max_episode_steps
        self.action_space = action_box(rotation)
        self.observation_space = spaces.Box(0, 255, shape=(*size, 3), dtype=np.uint8)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; returns (top view, ``{"layout_seed": the seed built, or None if kept}``).

        `seed` seeds the env's generator (Gymnasium's semantics); unless `options` choose the layout,
        its seed is drawn from that generator. `options` (all optional):

        - ``layout_seed`` (int): build the layout of this seed (``world.reset(layout_seed)``).
        - ``poses`` ({name: (position xyz, orientation xyzw)}, as `GroundTruth.restore_poses` takes
          them): then put these objects at these poses, at rest; without ``layout_seed`` on the
          current layout. What a resumed run needs to go on where it was left.
        - ``keep_layout`` (bool): build nothing; the scene stays as it is (with ``poses``, they are put back).
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; expected some of {sorted(RESET_OPTIONS)}")
        layout = options.get("layout_seed")
        keep = bool(options.get("keep_layout", False)) or (layout is None and "poses" in options)
        if keep and layout is not None:
            raise ValueError("reset options: layout_seed builds a layout, keep_layout keeps the current one; not both")
        if not keep:
            layout = int(layout) if layout is not None else int(self.np_random.integers(2**31 - 1))
            self.world.reset(layout)
        poses: Mapping[str, Any] | None = options.get("poses")
        if poses is not None:
            self.world.restore_poses(poses)
        self._steps = 0
        return self._image(), {"layout_seed": layout}

    def step(self, action: np.ndarray):
        """One pick-place; returns (top view, 0.0, False, truncated, info) (see the module doc for info)."""
        pick, place, rotation = scale_action(action, self.world.workspace, self.rotation)
        result = self.world.pick_place(pick, place, rotation)
        self._steps += 1
        truncated = self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        info = {
            "result": result,
            "pick_xy": pick,
            "place_xy": place,
            "rotation": rotation,
            "picked": result.picked,
            "left_workspace": result.left_workspace,
            "toppled": result.toppled,
            "moved": result.moved,
        }
        return self._image(), 0.0, False, truncated, info

    def action_to_points(self, action: np.ndarray) -> tuple[Point, Point]:
        """Workspace (pick_xy, place_xy) of a normalised action."""
        return _points(action, self.world.workspace)

    def render(self) -> np.ndarray | None:
        return self._image() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        """Close the world if this env built it; a world it was given stays open."""
        if self.owns_world:
            self.world.close()

    def _image(self) -> np.ndarray:
        return self.world.observe().top.rgb.copy()


def _top_view_size(world: GroundTruth, image_size: tuple[int, int] | None) -> tuple[int, int]:
    """The (height, width) of `world`'s top view; ValueError if `image_size` names another."""
    height, width = world.observe().top.rgb.shape[:2]
    if image_size is not None and tuple(image_size) != (height, width):
        raise ValueError(f"image_size {tuple(image_size)} is not the world's top view, {(height, width)}")
    return int(height), int(width)
