"""`StillRobot`, a world that never changes, and `painted_observation`, a small scene it can show.

For tests of code above the `ive.world.Robot` protocol (the agent's modules, the loop, recorders)
that need something to observe but no physics. The painted scene is geometrically honest (one
camera looking straight down, blocks on a table, depth and segmentation that agree with the camera
model), so `ive.testing.check_robot(StillRobot(), act=False)` passes. Nothing here knows about the
simulator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.world import BACKGROUND_ID, DEFAULT_WORKSPACE, CameraView, Observation, PickPlaceResult, Workspace

PAINTED_OBJECTS = ("red block", "blue bowl", "green cup")
"""The objects of the default painted scene."""

_PALETTE = ((200, 40, 40), (40, 80, 200), (40, 170, 60), (220, 200, 40), (150, 60, 180), (240, 140, 30))
_TABLE_RGB = (120, 100, 80)


def painted_observation(
    objects: Sequence[str] = PAINTED_OBJECTS,
    *,
    image_size: tuple[int, int] = (96, 128),
    workspace: Workspace = DEFAULT_WORKSPACE,
    camera_height: float = 1.0,
    block_size: float = 0.08,
    block_height: float = 0.04,
) -> Observation:
    """One ``"top"`` view of `objects` as square blocks in a row across the middle of the table.

    The camera is `camera_height` m above the workspace centre looking straight down (image rows
    along +x, columns along +y), framing a little more than the workspace; object ``i`` has id
    ``i``, a block `block_size` m square and `block_height` m tall, whose top is what the camera
    sees of it. Depth is the metric z-depth of the table or the block's top, so back-projecting any
    pixel lands on the surface it shows.
    """
    height, width = image_size
    x_centre = (workspace.x_min + workspace.x_max) / 2
    y_centre = (workspace.y_min + workspace.y_max) / 2
    extent_x, extent_y = workspace.x_max - workspace.x_min, workspace.y_max - workspace.y_min
    metres_per_pixel = 1.2 * max(extent_y / width, extent_x / height)
    focal = camera_height / metres_per_pixel
    intrinsics = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    world_from_camera = np.array(
        [[0.0, 1.0, 0.0, x_centre], [1.0, 0.0, 0.0, y_centre], [0.0, 0.0, -1.0, workspace.table_z + camera_height]]
        + [[0.0, 0.0, 0.0, 1.0]]
    )
    rows, cols = np.indices((height, width))
    depth = np.full((height, width), camera_height, np.float32)
    segmentation = np.full((height, width), BACKGROUND_ID, np.int32)
    rgb = np.empty((height, width, 3), np.uint8)
    rgb[:] = _TABLE_RGB
    top_depth = camera_height - block_height
    # Where each pixel's ray meets the blocks' top plane: x along rows, y along columns.
    x = x_centre + (rows + 0.5 - height / 2) * top_depth / focal
    y = y_centre + (cols + 0.5 - width / 2) * top_depth / focal
    spacing = (workspace.y_max - workspace.y_min) / (len(objects) + 1)
    for index, _name in enumerate(objects):
        y_block = workspace.y_min + (index + 1) * spacing
        on_top = (np.abs(x - x_centre) <= block_size / 2) & (np.abs(y - y_block) <= block_size / 2)
        depth[on_top] = top_depth
        segmentation[on_top] = index
        rgb[on_top] = _PALETTE[index % len(_PALETTE)]
    view = CameraView("top", rgb, depth, segmentation, intrinsics, world_from_camera)
    return Observation({"top": view}, {name: index for index, name in enumerate(objects)})


class StillRobot:
    """A `Robot` whose world never changes: it always shows one observation and picks nothing.

    Args:
        observation: what `observe()` returns (default: `painted_observation()` of `objects`).
        objects: the names it lists (default: those of `observation`, in id order).

    Every `pick_place` call is appended to ``picks`` as ``(pick_xy, place_xy, rotation)`` and
    answered with ``PickPlaceResult(picked=None)``, so a test can assert that nothing was executed
    (``robot.picks == []``) or what was.
    """

    def __init__(self, observation: Observation | None = None, *, objects: Sequence[str] | None = None) -> None:
        if observation is None:
            observation = painted_observation(objects if objects is not None else PAINTED_OBJECTS)
        self.observation = observation
        self._objects = tuple(objects) if objects is not None else tuple(observation.objects)
        self.picks: list[tuple[tuple[float, float], tuple[float, float], float]] = []

    @property
    def objects(self) -> tuple[str, ...]:
        return self._objects

    def observe(self) -> Observation:
        return self.observation

    def pick_place(
        self, pick_xy: tuple[float, float], place_xy: tuple[float, float], rotation: float = 0.0
    ) -> PickPlaceResult:
        pick = (float(pick_xy[0]), float(pick_xy[1]))
        place = (float(place_xy[0]), float(place_xy[1]))
        self.picks.append((pick, place, float(rotation)))
        return PickPlaceResult(None, pick, place)
