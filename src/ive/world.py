"""The interface between the agent and a world: what a robot observes and the one action it takes.

Two protocols, and the plain data types they exchange:

- `Robot`: what the agent and the action tools may use (objects, observe, pick-place). The
  simulator implements it; a real arm would too (its docstring says how a UR5e would).
- `GroundTruth`: a `Robot` that can also be reset to a seeded layout and measured (object poses,
  the evaluation scene graph), which is what a run records and evaluates. Only the run recorder
  reads it; the agent never does.
- `RestorableWorld`: a `GroundTruth` that can also save its exact state and be put back in it, which
  is what makes a resumed run continue exactly as an uninterrupted one would (optional: a world
  without it still runs and resumes, from recorded poses, approximately).

Nothing here knows about PyBullet, models or agents, so the agent and the action tools can drive
either kind of world without change.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, overload, runtime_checkable

import numpy as np

from ive.scene.graph import BEHIND, IN_FRONT_OF, TO_THE_LEFT_OF, TO_THE_RIGHT_OF

if TYPE_CHECKING:
    from ive.scene.graph import SceneGraph

BACKGROUND_ID = -1
"""Segmentation value of pixels that show no object (table, floor, robot)."""


GRID_ROWS = "ABCDE"
GRID_COLUMNS = 10


@dataclass(frozen=True)
class Workspace:
    """The tabletop region the robot may act in (workspace frame, metres; VimaBench's bounds).

    The region grid of the paper's Region-Based Placement tool covers it: rows ``A``..``E`` along x
    (``A`` nearest the robot, from `x_min`), columns ``1``..``10`` along y (from `y_min`), so with
    the default bounds each cell is 0.1 m square.
    """

    x_min: float = 0.25
    x_max: float = 0.75
    y_min: float = -0.5
    y_max: float = 0.5
    table_z: float = 0.0

    @property
    def cell_size(self) -> tuple[float, float]:
        return ((self.x_max - self.x_min) / len(GRID_ROWS), (self.y_max - self.y_min) / GRID_COLUMNS)

    @overload
    def contains(self, x: float, y: float) -> bool: ...

    @overload
    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def contains(self, x: float | np.ndarray, y: float | np.ndarray) -> bool | np.ndarray:
        """Whether (x, y) lies inside the bounds (edges included): a bool for scalars, elementwise for arrays."""
        inside = (self.x_min <= x) & (x <= self.x_max) & (self.y_min <= y) & (y <= self.y_max)
        return inside if isinstance(inside, np.ndarray) else bool(inside)

    def cell_bounds(self, cell: str) -> tuple[float, float, float, float]:
        """(x_lo, x_hi, y_lo, y_hi) of a grid cell such as ``"B8"``; ValueError if not a cell."""
        row, column = _parse_cell(cell)
        dx, dy = self.cell_size
        x_lo = self.x_min + row * dx
        y_lo = self.y_min + column * dy
        return (x_lo, x_lo + dx, y_lo, y_lo + dy)

    def cell_center(self, cell: str) -> tuple[float, float]:
        x_lo, x_hi, y_lo, y_hi = self.cell_bounds(cell)
        return ((x_lo + x_hi) / 2, (y_lo + y_hi) / 2)

    def cell_at(self, x: float, y: float) -> str | None:
        """The grid cell containing (x, y), or None outside the workspace."""
        if not self.contains(x, y):
            return None
        dx, dy = self.cell_size
        row = min(int((x - self.x_min) / dx), len(GRID_ROWS) - 1)
        column = min(int((y - self.y_min) / dy), GRID_COLUMNS - 1)
        return f"{GRID_ROWS[row]}{column + 1}"

    @staticmethod
    def cells() -> tuple[str, ...]:
        return tuple(f"{r}{c}" for r in GRID_ROWS for c in range(1, GRID_COLUMNS + 1))


def _parse_cell(cell: str) -> tuple[int, int]:
    text = cell.strip().upper()
    if len(text) < 2 or text[0] not in GRID_ROWS or not text[1:].isdigit():
        raise ValueError(f"expected a grid cell A1..E10, got {cell!r}")
    column = int(text[1:])
    if not 1 <= column <= GRID_COLUMNS:
        raise ValueError(f"expected a grid cell A1..E10, got {cell!r}")
    return GRID_ROWS.index(text[0]), column - 1


DEFAULT_WORKSPACE = Workspace()


DIRECTIONS: dict[str, tuple[int, int]] = {
    IN_FRONT_OF: (0, +1),
    BEHIND: (0, -1),
    TO_THE_LEFT_OF: (1, -1),
    TO_THE_RIGHT_OF: (1, +1),
}
"""The four directions, as a person or a model sees them in the images: relation -> (workspace axis,
sign) of where "a <relation> b" puts a relative to b. The one definition the action tools, the
oracle's directions, the prompts and the docs follow.

===================  ===========  ==============================  ====================================
relation             axis, sign   in the workspace frame          in the images
===================  ===========  ==============================  ====================================
``In Front Of``      x, +         larger x (away from the robot)  nearer the front camera; lower in both views
``Behind``           x, -         smaller x (towards the robot)   farther from the front camera; higher
``To The Left Of``   y, -         smaller y                       to the left in both views
``To The Right Of``  y, +         larger y                        to the right in both views
===================  ===========  ==============================  ====================================

The top camera's rows follow x downwards and its columns y rightwards; the front camera looks back
at the robot from beyond x = 0.75 m, 45 degrees above the table, so it shows +y to the right too and
nearer (larger x) objects lower.
"""


@dataclass(frozen=True, eq=False)
class CameraView:
    """One camera's images and the camera model that maps its pixels to the workspace frame.

    Attributes:
        name: ``"top"`` or ``"front"`` in the simulator.
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32, metric z-depth along the optical axis (metres).
        segmentation: (H, W) int32 object ids (`BACKGROUND_ID` where no object is seen).
        intrinsics: 3x3 pinhole matrix K (OpenCV convention: x right, y down, z forward).
        world_from_camera: 4x4 pose of the camera in the workspace (robot base) frame.
    """

    name: str
    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    intrinsics: np.ndarray
    world_from_camera: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape[0], self.depth.shape[1]

    def pixels_to_world(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Back-project pixels (with their depth) to (N, 3) points in the workspace frame."""
        rows = np.asarray(rows)
        cols = np.asarray(cols)
        z = self.depth[rows, cols].astype(np.float64)
        fx, fy = self.intrinsics[0, 0], self.intrinsics[1, 1]
        cx, cy = self.intrinsics[0, 2], self.intrinsics[1, 2]
        # Pixel centres are at integer + 0.5 in the OpenCV convention used by `intrinsics`.
        x = (cols + 0.5 - cx) * z / fx
        y = (rows + 0.5 - cy) * z / fy
        camera_points = np.stack([x, y, z, np.ones_like(z)], axis=-1)
        return (camera_points @ self.world_from_camera.T)[..., :3]

    def world_to_pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) workspace points to (rows, cols) float pixel coordinates."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1)
        camera_points = homogeneous @ np.linalg.inv(self.world_from_camera).T
        uvw = camera_points[:, :3] @ self.intrinsics.T
        cols = uvw[:, 0] / uvw[:, 2] - 0.5
        rows = uvw[:, 1] / uvw[:, 2] - 0.5
        return rows, cols

    def mask(self, object_id: int) -> np.ndarray:
        """Boolean mask of the pixels that show `object_id`."""
        return self.segmentation == object_id


@dataclass(frozen=True, eq=False)
class Observation:
    """What the robot sees at one moment: camera views and the names of the objects in them.

    `objects` maps each object's name to its id in the segmentation images. This is what a real
    perception stack provides too (a detector/segmenter gives named masks); it is not ground truth
    about poses.
    """

    views: Mapping[str, CameraView]
    objects: Mapping[str, int]

    def view(self, name: str) -> CameraView:
        try:
            return self.views[name]
        except KeyError:
            raise KeyError(f"no camera view {name!r}; have {sorted(self.views)}") from None

    @property
    def top(self) -> CameraView:
        return self.view("top")

    @property
    def front(self) -> CameraView:
        return self.view("front")


@dataclass(frozen=True)
class PickPlaceResult:
    """What one pick-place primitive did, as the robot can report it.

    Attributes:
        picked: name of the object the suction held, or None if nothing was picked.
        pick_xy, place_xy: the commanded points of the cup (m, workspace frame).
        rotation: the commanded turn (rad, about z).
        rest_position: where the picked object came to rest (m), or None.
        left_workspace: objects that ended outside the workspace (fell off the table).
        toppled: objects whose orientation changed by more than the toppling threshold.
        moved: objects other than the picked one that were displaced (knocked over, dragged).
    """

    picked: str | None
    pick_xy: tuple[float, float]
    place_xy: tuple[float, float]
    rest_position: tuple[float, float, float] | None = None
    left_workspace: tuple[str, ...] = ()
    toppled: tuple[str, ...] = ()
    moved: tuple[str, ...] = field(default=())
    rotation: float = 0.0

    @property
    def picked_something(self) -> bool:
        return self.picked is not None


@runtime_checkable
class Robot(Protocol):
    """A world the agent can act in: observe it, and pick something up and put it down.

    - ``objects``: names of the objects in the scene (what the task tells the agent exists).
    - ``observe()``: current camera views; cheap enough to call after every action.
    - ``pick_place(pick_xy, place_xy, rotation)``: one suction (or grasp) primitive: go above
      `pick_xy`, descend until contact, attach the topmost body touched, lift, move the cup above
      `place_xy`, turn the held object by `rotation` radians about z (about the cup), descend until
      contact, release, settle. Both points are the cup's, as a real arm takes them: an object held
      off-centre keeps that offset (the action tools plan the cup's point from the object's perceived
      geometry and the grip point, `ive.tools.actions.cup_point`).

    `ive.sim.TabletopEnv` implements it in simulation. A real arm implements the same three members;
    for a UR5e with a suction cup driven by `ur_rtde`, for example:

    - ``observe()``: RGB and aligned depth from a calibrated RGB-D camera (e.g. a RealSense) above
      the table; named masks from an open-vocabulary segmenter given ``objects``; each view a
      `CameraView` with the intrinsics and the camera-to-workspace extrinsics from hand-eye calibration.
    - ``pick_place``: ``RTDEControlInterface.moveL`` to a pose above `pick_xy`, ``moveUntilContact``
      downwards, suction on with ``RTDEIOInterface.setStandardDigitalOut``, lift, ``moveL`` above
      `place_xy`, turn the wrist by `rotation`, ``moveUntilContact``, suction off, lift. `picked`
      comes from the vacuum sensor (a digital input) and the object's mask under the cup; `moved`,
      `toppled` and `left_workspace` from comparing the observations before and after.
    """

    @property
    def objects(self) -> tuple[str, ...]: ...

    def observe(self) -> Observation: ...

    def pick_place(
        self, pick_xy: tuple[float, float], place_xy: tuple[float, float], rotation: float = 0.0
    ) -> PickPlaceResult: ...


@dataclass(frozen=True)
class ObjectPose:
    """Ground truth for one object: centre position (m), orientation quaternion (x, y, z, w), extent.

    `extent_min` and `extent_max` are the corners of its axis-aligned bounding box in the world frame,
    computed from the object's geometry (no collision margin).
    """

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    extent_min: tuple[float, float, float]
    extent_max: tuple[float, float, float]

    @property
    def extent(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return (self.extent_min, self.extent_max)


@runtime_checkable
class GroundTruth(Robot, Protocol):
    """A world a run can record and evaluate: a `Robot` that can be reset and measured. Never shown to the agent.

    - ``workspace``: the tabletop region (`Workspace`).
    - ``reset(seed)``: lay out a new scene from `seed` (same seed, same scene); returns `observe()`.
    - ``object_poses()``: every object's ground-truth `ObjectPose`, by name.
    - ``evaluation_graph()``: the evaluation scene graph of the scene now (the run's oracle).
    - ``restore_poses(poses)``: put objects at recorded (position, orientation) poses, at rest.
    - ``close()``: release what the world holds (a physics server, a connection).

    `ive.sim.TabletopEnv` implements it; so can another simulator (VimaBench, say) or a real cell
    with a motion-capture system. `ive.testing.check_robot` exercises an implementation. A world that
    can also save and restore its exact state implements `RestorableWorld` too.
    """

    @property
    def workspace(self) -> Workspace: ...

    def reset(self, seed: int | None = None) -> Observation: ...

    def object_poses(self) -> Mapping[str, ObjectPose]: ...

    def evaluation_graph(self) -> SceneGraph: ...

    def restore_poses(self, poses: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class RestorableWorld(GroundTruth, Protocol):
    """A `GroundTruth` whose exact state can be saved and put back: what makes `--resume` exact.

    - ``save_state()``: the world's state now, as bytes a run store keeps beside each interaction.
    - ``restore_state(state)``: put the world exactly (bit for bit, velocities and whatever else decides
      what the next action does) where it was when `state` was saved; raises ValueError for a state it
      cannot restore exactly, so the caller can fall back to `restore_poses`.

    `ive.sim.TabletopEnv` saves its layout seed and the commands since (restoring re-runs them, since
    PyBullet's own snapshots do not reproduce the next primitive); a real robot cannot implement it.
    """

    def save_state(self) -> bytes: ...

    def restore_state(self, state: bytes) -> None: ...
