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
- `RobotWrapper`, `WorldWrapper`: a robot or a world with something changed, every other member forwarded
  (exact state included), as Gymnasium's ``Wrapper``.
- `RendersViews`: a world that can render its camera views at another image size, for the views a
  model is shown (`--image-size`); `ModelViewRobot` puts such views into each `Observation`
  (`Observation.model_views`), upsampling the world's own views where it cannot render them.

Nothing here knows about PyBullet, models or agents, so the agent and the action tools can drive
either kind of world without change.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, cast, overload, runtime_checkable

import numpy as np

from ive.scene.graph import BEHIND, IN_FRONT_OF, TO_THE_LEFT_OF, TO_THE_RIGHT_OF

if TYPE_CHECKING:
    from ive.scene.graph import SceneGraph

logger = logging.getLogger(__name__)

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

    `model_views` are the same cameras at the moment of `views`, at the image size a model is shown
    (`ModelViewRobot`, `--image-size`), by name; empty when a model sees `views` themselves.
    Perception and the action tools read `views` only.
    """

    views: Mapping[str, CameraView]
    objects: Mapping[str, int]
    model_views: Mapping[str, CameraView] = field(default_factory=dict)

    def view(self, name: str) -> CameraView:
        try:
            return self.views[name]
        except KeyError:
            raise KeyError(f"no camera view {name!r}; have {sorted(self.views)}") from None

    def model_view(self, name: str) -> CameraView:
        """The view `name` as a model is shown it: its `model_views` entry, else the view itself."""
        return self.model_views.get(name) or self.view(name)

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


def as_xyz(values: Sequence[float]) -> tuple[float, float, float]:
    """Three numbers (a point, an extent) as a tuple of floats; ValueError for another count."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def as_quaternion(values: Sequence[float]) -> tuple[float, float, float, float]:
    """Four numbers (x, y, z, w) as a tuple of floats; ValueError for another count."""
    x, y, z, w = (float(v) for v in values)
    return (x, y, z, w)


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


# --- wrappers ------------------------------------------------------------------------------------------


class RobotWrapper:
    """A `Robot` that is another robot with something changed, as Gymnasium's ``Wrapper`` is an env: every
    member is forwarded to `robot`, so a subclass overrides only what it changes (``observe``, say).

    `WorldWrapper` does the same for a whole world, ground truth and exact state included.
    """

    def __init__(self, robot: Robot) -> None:
        self.robot = robot

    @property
    def unwrapped(self) -> Robot:
        """The innermost robot, under every wrapper."""
        inner = self.robot
        return inner.unwrapped if isinstance(inner, RobotWrapper) else inner

    @property
    def objects(self) -> tuple[str, ...]:
        return self.robot.objects

    def observe(self) -> Observation:
        return self.robot.observe()

    def pick_place(
        self, pick_xy: tuple[float, float], place_xy: tuple[float, float], rotation: float = 0.0
    ) -> PickPlaceResult:
        return self.robot.pick_place(pick_xy, place_xy, rotation)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} of {self.robot!r}>"


class WorldWrapper(RobotWrapper):
    """A `GroundTruth` (and `RestorableWorld`) that is `world` with something changed: every member of both
    protocols is forwarded, so a wrapper keeps what the world can do, exact resume included, and a subclass
    overrides only what it changes.

    - ``save_state`` / ``restore_state`` forward to a `RestorableWorld` and raise ValueError for any other
      world, which a run takes as "no exact state" (it resumes from the recorded poses). A wrapper with state
      of its own that decides what happens next (a noise generator, say) saves it beside the world's, or
      draws it from the scene instead, or its resumed runs are not exact.
    - ``render_views`` is not forwarded: a wrapper that changes what ``observe`` shows would show a model
      the unchanged views. A wrapper defines it where the views it renders are what it observes.
    """

    def __init__(self, world: GroundTruth) -> None:
        super().__init__(world)

    @property
    def world(self) -> GroundTruth:
        """The wrapped world: `robot`, as the ground truth it is."""
        return cast(GroundTruth, self.robot)

    @property
    def workspace(self) -> Workspace:
        return self.world.workspace

    def reset(self, seed: int | None = None) -> Observation:
        """Reset the world to `seed`'s layout, and return this wrapper's observation of it."""
        self.world.reset(seed)
        return self.observe()

    def object_poses(self) -> Mapping[str, ObjectPose]:
        return self.world.object_poses()

    def evaluation_graph(self, *args: object, **kwargs: object) -> SceneGraph:
        """The world's evaluation graph, with whatever the world takes (the tabletop: an oracle's name)."""
        return self.world.evaluation_graph(*args, **kwargs)  # type: ignore[call-arg]

    def restore_poses(self, poses: Mapping[str, tuple[Sequence[float], Sequence[float]]]) -> None:
        self.world.restore_poses(poses)

    def close(self) -> None:
        self.world.close()

    def save_state(self) -> bytes:
        if not isinstance(self.world, RestorableWorld):
            raise ValueError(f"{type(self.world).__name__} cannot save its exact state (it is no RestorableWorld)")
        return self.world.save_state()

    def restore_state(self, state: bytes) -> None:
        if not isinstance(self.world, RestorableWorld):
            raise ValueError(f"{type(self.world).__name__} cannot restore an exact state (it is no RestorableWorld)")
        self.world.restore_state(state)


# --- the views a model is shown ----------------------------------------------------------------------

ImageSize = tuple[int, int]
"""An image size as (height, width) in pixels, as the simulator's 128 x 256."""

MIN_IMAGE_SIDE = 16
MAX_IMAGE_SIDE = 2048
"""The sides an image size for a model may have (GPT-4o, for one, scales anything larger down to 2048)."""


def check_image_size(size: object) -> ImageSize:
    """`size` as an (height, width) pair of whole pixels in [`MIN_IMAGE_SIDE`, `MAX_IMAGE_SIDE`];
    ValueError saying what was expected otherwise."""
    if (
        not isinstance(size, tuple | list)
        or len(size) != 2
        or not all(isinstance(side, int) and not isinstance(side, bool) for side in size)
    ):
        raise ValueError(f"an image size is (height, width) in whole pixels, e.g. (512, 1024); got {size!r}")
    height, width = size
    if not all(MIN_IMAGE_SIDE <= side <= MAX_IMAGE_SIDE for side in (height, width)):
        raise ValueError(
            f"an image size's sides must be {MIN_IMAGE_SIDE} to {MAX_IMAGE_SIDE} pixels, got {height} x {width}"
        )
    return (height, width)


def parse_image_size(text: str, base: ImageSize = (128, 256)) -> ImageSize:
    """``"512x1024"`` (height x width, as the simulator's 128 x 256 is written) or a whole scale of `base`
    (``"4x"``, ``"x4"`` or ``"4"``: 512 x 1024 for the simulator's size); ValueError quoting `text` otherwise."""
    cleaned = text.strip().lower().replace(" ", "").replace("×", "x")
    parts = cleaned.split("x")
    largest = MAX_IMAGE_SIDE // max(base)
    expected = f"HEIGHTxWIDTH (e.g. 512x1024) or a whole scale 1-{largest} of {base[0]}x{base[1]} (e.g. 4x)"
    if len(parts) == 2 and all(part.lstrip("-").isdigit() for part in parts):
        try:
            return check_image_size((int(parts[0]), int(parts[1])))
        except ValueError as error:
            raise ValueError(f"image size {text!r}: {error}") from None
    scale = "".join(parts) if len(parts) <= 2 else ""
    if scale.isdigit() and 1 <= int(scale) <= largest:
        return check_image_size((base[0] * int(scale), base[1] * int(scale)))
    raise ValueError(f"an image size is {expected}; got {text!r}")


@runtime_checkable
class RendersViews(Protocol):
    """A world that can render its camera views at another image size than `observe()` gives.

    - ``render_views(size)``: every camera's view of the scene now, rendered at `size` (height, width),
      each a full `CameraView` whose intrinsics match its pixels. The cameras stay where they are (a
      narrower image shows at least the width the camera showed before).

    `ive.sim.TabletopEnv` implements it; a real robot usually cannot (a camera has one resolution), and
    `ModelViewRobot` then upsamples its views instead.
    """

    def render_views(self, size: ImageSize) -> Mapping[str, CameraView]: ...


def resize_view(view: CameraView, size: ImageSize) -> CameraView:
    """`view` resampled to `size` (height, width) by nearest neighbour, intrinsics scaled to match: what a
    model sees of a world that cannot render larger (no detail is added; pixels become blocks)."""
    height, width = check_image_size(size)
    old_height, old_width = view.shape
    rows = np.minimum(((np.arange(height) + 0.5) * old_height / height).astype(np.intp), old_height - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * old_width / width).astype(np.intp), old_width - 1)
    scale = np.diag([width / old_width, height / old_height, 1.0])
    return CameraView(
        view.name,
        np.ascontiguousarray(view.rgb[rows][:, cols]),
        np.ascontiguousarray(view.depth[rows][:, cols]),
        np.ascontiguousarray(view.segmentation[rows][:, cols]),
        scale @ view.intrinsics,
        view.world_from_camera.copy(),
    )


class ModelViewRobot(RobotWrapper):
    """A `Robot` whose observations also carry every view at `size` for a model (`Observation.model_views`).

    The views are rendered by the world at the moment of the observation when it `RendersViews`, else
    resampled from its own views (`resize_view`; `upsampled` is then True, and a warning says so once).
    The observation's `views`, which perception and the action tools read, are the world's own. An
    observation is extended once (held while the world's observation is the same object).
    """

    def __init__(self, robot: Robot, size: ImageSize) -> None:
        super().__init__(robot)
        self.size = check_image_size(size)
        self.upsampled = not isinstance(robot, RendersViews)
        self._last: tuple[Observation, Observation] | None = None
        self._warned = False

    def observe(self) -> Observation:
        """The world's observation, with its views at `size` in `model_views`."""
        seen = self.robot.observe()
        if self._last is not None and self._last[0] is seen:
            return self._last[1]
        if self.upsampled:
            self._warn(seen)
            views = {name: resize_view(view, self.size) for name, view in seen.views.items()}
        else:
            views = dict(self.robot.render_views(self.size))  # type: ignore[attr-defined]
        extended = Observation(seen.views, seen.objects, views)
        self._last = (seen, extended)
        return extended

    def _warn(self, seen: Observation) -> None:
        if self._warned:
            return
        self._warned = True
        own = ", ".join(f"{name} {v.shape[0]}x{v.shape[1]}" for name, v in seen.views.items())
        logger.warning(
            "%s cannot render its views at %dx%d (it has no render_views(size)): the model is shown its own "
            "views (%s) resampled, which adds no detail",
            type(self.robot).__name__,
            *self.size,
            own,
        )
