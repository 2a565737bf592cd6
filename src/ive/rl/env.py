"""What the RL agents see and do: a small top-view image, and one pick-place as a normalised vector.

No torch here. The mapping of actions is the one of `ive.sim.TabletopGymEnv` (pick xy, place xy,
optional rotation, each in [-1, 1], scaled to the workspace and to [-pi, pi]): its module's
`action_box` and `scale_action`, applied here to the run's own `TabletopEnv` (both cameras, the run's
oracle) rather than to the one `TabletopGymEnv` builds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from PIL import Image

from ive.runs.recorder import pick_place_key
from ive.sim.gym_env import action_box, scale_action
from ive.world import Workspace


@dataclass(frozen=True)
class PickPlaceCommand:
    """A normalised action in workspace units: pick and place points (m) and rotation (rad)."""

    pick: tuple[float, float]
    place: tuple[float, float]
    rotation: float

    def skill(self) -> str:
        """The interaction as the run store records it."""
        (px, py), (qx, qy) = self.pick, self.place
        return f"pick_place(pick=({px:.3f}, {py:.3f}), place=({qx:.3f}, {qy:.3f}), rotation={self.rotation:.3f})"

    def action_key(self, workspace: Workspace) -> str:
        """The discrete action the metrics count, as `ive.runs.explore.action_key`: pick cell > place cell."""
        return pick_place_key(self.pick, self.place, workspace)


def action_space(rotation: bool) -> spaces.Box:
    return action_box(rotation)


def observation_space(image_size: tuple[int, int]) -> spaces.Box:
    """Channel-first uint8 RGB, as SB3's image policies expect (no transposition needed)."""
    return spaces.Box(0, 255, shape=(3, *image_size), dtype=np.uint8)


def to_command(action: np.ndarray, workspace: Workspace, rotation: bool) -> PickPlaceCommand:
    """Scale a normalised action (clipped to [-1, 1]) to the workspace."""
    return PickPlaceCommand(*scale_action(action, workspace, rotation))


def top_view(rgb: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """An (H, W, 3) uint8 camera image downscaled (box filter) to channel-first (3, h, w) uint8."""
    height, width = image_size
    image = Image.fromarray(np.ascontiguousarray(rgb)).resize((width, height), Image.Resampling.BOX)
    return np.ascontiguousarray(np.asarray(image, dtype=np.uint8).transpose(2, 0, 1))
