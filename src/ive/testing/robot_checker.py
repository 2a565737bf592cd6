"""`check_robot`: exercise a world that claims to be an `ive.world.Robot` and say precisely what is wrong.

What Gymnasium's ``utils/env_checker.py::check_env`` is for environments, this is for robots: call
``check_robot(robot)`` once after writing one (another simulator, a real arm) and in its CI. It reads
the robot only through the protocols of `ive.world` (names, observations, pick-place, and the
`GroundTruth` members when it has them); it knows nothing of the simulator, models or agents.
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

from ive.world import (
    BACKGROUND_ID,
    DEFAULT_WORKSPACE,
    CameraView,
    ObjectPose,
    Observation,
    PickPlaceResult,
    Workspace,
)

ROBOT_MEMBERS = ("objects", "observe", "pick_place")
GROUND_TRUTH_MEMBERS = ("workspace", "reset", "object_poses", "evaluation_graph", "restore_poses", "close")

ROUND_TRIP_PX = 1.0
"""A pixel sent to the world and back must land within this many pixels of itself."""
RIGID_TOLERANCE = 1e-4
"""How far ``world_from_camera``'s rotation may be from orthonormal (float32 calibrations round)."""
POSE_TOLERANCE_M = 1e-3
"""Two poses closer than this (m, and in quaternion components) are the same pose."""
VIEW_MARGIN_M = 0.02
"""An object's pixels must back-project to within this distance of its ground-truth box."""
TABLE_BAND_M = 0.005
"""A background pixel whose back-projection lies this close to ``table_z`` sees the table."""
EMPTY_CLEARANCE_M = 0.05
"""The empty-table pick point is at least this far (in x, y) from every seen object point."""
TOP_BAND_M = 0.005
"""The visible top of an object: its pixels within this height of its highest seen point."""
INTERIOR_RADIUS_PX = 2
"""A pick pixel has a (2r+1)-pixel square of the same object around it, away from the mask's edges."""
LIFT_M = 0.05
"""How high `restore_poses` is asked to lift one object before the layout is put back."""
MAX_SAMPLES = 1500
"""Pixels sampled per check (evenly), so a check stays fast on large images."""


class RobotCheckError(AssertionError):
    """A robot that breaks the `ive.world.Robot` (or `GroundTruth`) contract.

    The message says which member, what was expected and what came instead.
    """


def check_robot(
    robot: Any,
    *,
    ground_truth: bool | None = None,
    act: bool = True,
    seed: int = 0,
    workspace: Workspace | None = None,
) -> None:
    """Check that `robot` follows the `ive.world.Robot` protocol (and `GroundTruth`'s, when it has it).

    In order, raising `RobotCheckError` at the first problem:

    1. ``objects`` is a tuple of unique, non-empty str.
    2. ``observe()`` returns an `Observation` whose ``objects`` map exactly those names to distinct
       int ids; every view is a `CameraView` named by its key with rgb (H, W, 3) uint8, depth (H, W)
       float32 finite and > 0 wherever an object is seen, segmentation (H, W) int32 holding only
       the objects' ids and `BACKGROUND_ID`, a 3x3 pinhole ``intrinsics`` and a rigid 4x4
       ``world_from_camera``; pixels that see an object go to the world and back within a pixel.
    3. With ground truth: ``reset(seed)`` twice lays out the same objects at the same poses;
       ``object_poses()`` names exactly ``objects``; ``evaluation_graph()``'s nodes are ``objects``;
       each object's pixels back-project into its ground-truth box; and, last, ``restore_poses``
       moves an object and puts the recorded layout back exactly.
    4. With `act` (the only part that moves the robot): a pick-place at an empty table point (a
       background pixel of the downward-looking view that back-projects onto the table inside the
       workspace, far from every seen object) picks nothing, and one on an object's visible top
       picks that object (and places it at the empty point).

    Args:
        robot: the world to check.
        ground_truth: check the `GroundTruth` members too: None (default) when the robot has all of
            them, True to require them, False to skip them.
        act: run the pick-place checks; False skips everything that moves the robot.
        seed: the seed the ground-truth checks reset to (a robot with ground truth is left there).
        workspace: the table region for the pick checks (default: the robot's ``workspace`` when it
            has ground truth, else `ive.world.DEFAULT_WORKSPACE`).

    Raises:
        RobotCheckError: at the first problem found.
    """
    _check_members(robot, ROBOT_MEMBERS, "ive.world.Robot")
    truth = _uses_ground_truth(robot, ground_truth)
    poses: dict[str, ObjectPose] = {}
    if truth:
        own = _workspace_of(robot)  # checked even when `workspace` is given
        workspace = workspace or own
        poses = _check_reset(robot, seed)
    objects = _check_objects(robot.objects)
    observation = _check_observation(robot.observe(), objects, "observe()")
    for view in observation.views.values():
        _check_view(view, observation.objects)
        _check_round_trip(view)
    if truth:
        _check_evaluation_graph(robot, objects)
        _check_views_against_poses(observation, poses)
    if act:
        _check_picks(robot, observation, workspace or DEFAULT_WORKSPACE)
    if truth:
        _check_restore(robot, poses)


# --- members and names ----------------------------------------------------------------------------


def _check_members(robot: Any, members: tuple[str, ...], protocol: str) -> None:
    missing = [name for name in members if not hasattr(robot, name)]
    if missing:
        raise RobotCheckError(
            f"{type(robot).__name__} is not an {protocol}: it lacks {', '.join(missing)} "
            f"(expected {', '.join(members)})"
        )
    for name in members:
        if name not in ("objects", "workspace") and not callable(getattr(robot, name)):
            raise RobotCheckError(f"{type(robot).__name__}.{name} must be a method, got {getattr(robot, name)!r}")


def _uses_ground_truth(robot: Any, ground_truth: bool | None) -> bool:
    if ground_truth is False:
        return False
    if ground_truth:
        _check_members(robot, GROUND_TRUTH_MEMBERS, "ive.world.GroundTruth")
        return True
    present = [name for name in GROUND_TRUTH_MEMBERS if hasattr(robot, name)]
    if present and len(present) < len(GROUND_TRUTH_MEMBERS):
        missing = [name for name in GROUND_TRUTH_MEMBERS if name not in present]
        warnings.warn(
            f"{type(robot).__name__} has {', '.join(present)} but lacks {', '.join(missing)}, so it is not checked as "
            "an ive.world.GroundTruth; pass ground_truth=True to require it, False to silence this",
            stacklevel=3,
        )
    return len(present) == len(GROUND_TRUTH_MEMBERS)


def _check_objects(objects: Any) -> tuple[str, ...]:
    if not isinstance(objects, tuple):
        raise RobotCheckError(f"objects must be a tuple of str, got {type(objects).__name__}: {objects!r}")
    bad = [name for name in objects if not isinstance(name, str) or not name.strip()]
    if bad:
        raise RobotCheckError(f"objects must be non-empty str, got {bad!r} in {objects!r}")
    repeated = sorted({name for name in objects if objects.count(name) > 1})
    if repeated:
        raise RobotCheckError(f"objects must be unique, got {repeated!r} more than once in {objects!r}")
    return objects


# --- the observation ------------------------------------------------------------------------------


def _check_observation(observation: Any, objects: tuple[str, ...], where: str) -> Observation:
    if not isinstance(observation, Observation):
        raise RobotCheckError(f"{where} must return an ive.world.Observation, got {type(observation).__name__}")
    names = observation.objects
    if not isinstance(names, Mapping):
        raise RobotCheckError(f"{where}: Observation.objects must map names to ids, got {type(names).__name__}")
    extra = [name for name in names if name not in objects]
    if extra:
        raise RobotCheckError(
            f"{where}: Observation.objects names {extra!r}, which robot.objects {list(objects)!r} does not list"
        )
    missing = [name for name in objects if name not in names]
    if missing:
        raise RobotCheckError(
            f"{where}: Observation.objects lacks {missing!r}, which robot.objects lists; it has {list(names)!r}"
        )
    for name, index in names.items():
        if not isinstance(index, numbers.Integral) or isinstance(index, bool) or index == BACKGROUND_ID:
            raise RobotCheckError(
                f"{where}: the id of {name!r} must be an int other than BACKGROUND_ID ({BACKGROUND_ID}), got {index!r}"
            )
    ids = list(names.values())
    shared = sorted({i for i in ids if ids.count(i) > 1})
    if shared:
        owners = {i: [n for n, j in names.items() if j == i] for i in shared}
        raise RobotCheckError(f"{where}: object ids must be distinct, got {owners!r}")
    views = observation.views
    if not isinstance(views, Mapping) or not views:
        raise RobotCheckError(f"{where}: Observation.views must map at least one name to a CameraView, got {views!r}")
    for key, view in views.items():
        if not isinstance(view, CameraView):
            raise RobotCheckError(f"{where}: view {key!r} must be an ive.world.CameraView, got {type(view).__name__}")
        if view.name != key:
            raise RobotCheckError(f"{where}: the view under key {key!r} is named {view.name!r}; expected the same name")
    return observation


def _describe_array(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} array of shape {value.shape}"
    return type(value).__name__


def _check_view(view: CameraView, ids: Mapping[str, int]) -> None:
    where = f"view {view.name!r}"
    rgb, depth, segmentation = view.rgb, view.depth, view.segmentation
    if not (isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8):
        raise RobotCheckError(f"{where}: rgb must be an (H, W, 3) uint8 array, got {_describe_array(rgb)}")
    height, width = rgb.shape[:2]
    for field, value, dtype in (("depth", depth, np.float32), ("segmentation", segmentation, np.int32)):
        if not (isinstance(value, np.ndarray) and value.shape == (height, width) and value.dtype == dtype):
            raise RobotCheckError(
                f"{where}: {field} must be an ({height}, {width}) {np.dtype(dtype)} array (the rgb's height and "
                f"width), got {_describe_array(value)}"
            )
    known = {*ids.values(), BACKGROUND_ID}
    unknown = [int(i) for i in np.unique(segmentation) if int(i) not in known]
    if unknown:
        raise RobotCheckError(
            f"{where}: segmentation has ids {unknown} that no object owns; expected only the ids of "
            f"Observation.objects {dict(ids)!r} and BACKGROUND_ID ({BACKGROUND_ID})"
        )
    seen = segmentation != BACKGROUND_ID
    bad = seen & ~(np.isfinite(depth) & (depth > 0))
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise RobotCheckError(
            f"{where}: depth must be finite and > 0 (metres) wherever an object is seen; {int(bad.sum())} of "
            f"{int(seen.sum())} object pixels are not (first at row {row}, col {col}: {depth[row, col]!r})"
        )
    _check_intrinsics(where, view.intrinsics)
    _check_rigid(where, view.world_from_camera)


def _check_intrinsics(where: str, intrinsics: Any) -> None:
    k = np.asarray(intrinsics, dtype=np.float64) if isinstance(intrinsics, np.ndarray) else None
    if k is None or k.shape != (3, 3) or not np.isfinite(k).all():
        raise RobotCheckError(f"{where}: intrinsics must be a finite 3x3 array, got {_describe_array(intrinsics)}")
    if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], (0, 0, 1))):
        raise RobotCheckError(
            f"{where}: intrinsics must be a pinhole K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
            f"got {k.tolist()}"
        )


def _check_rigid(where: str, pose: Any) -> None:
    t = np.asarray(pose, dtype=np.float64) if isinstance(pose, np.ndarray) else None
    if t is None or t.shape != (4, 4) or not np.isfinite(t).all():
        raise RobotCheckError(f"{where}: world_from_camera must be a finite 4x4 array, got {_describe_array(pose)}")
    rotation = t[:3, :3]
    rigid = (
        np.allclose(t[3], (0, 0, 0, 1), atol=RIGID_TOLERANCE)
        and np.allclose(rotation.T @ rotation, np.eye(3), atol=RIGID_TOLERANCE)
        and abs(np.linalg.det(rotation) - 1) < RIGID_TOLERANCE
    )
    if not rigid:
        raise RobotCheckError(
            f"{where}: world_from_camera must be a rigid transform (orthonormal rotation with det +1, last row "
            f"0 0 0 1, within {RIGID_TOLERANCE}), got {np.round(t, 6).tolist()}"
        )


def _sample(pixels: np.ndarray, limit: int = MAX_SAMPLES) -> np.ndarray:
    """At most `limit` rows of `pixels`, evenly spaced."""
    if len(pixels) <= limit:
        return pixels
    return pixels[np.linspace(0, len(pixels) - 1, limit).astype(int)]


def _check_round_trip(view: CameraView) -> None:
    where = f"view {view.name!r}"
    seen = view.segmentation != BACKGROUND_ID
    what = "an object"
    if not seen.any():  # no object in sight: any pixel with a depth will do
        seen, what = np.isfinite(view.depth) & (view.depth > 0), "a finite depth"
    pixels = _sample(np.argwhere(seen))
    if not len(pixels):
        return
    rows, cols = pixels[:, 0], pixels[:, 1]
    points = np.asarray(view.pixels_to_world(rows, cols), dtype=np.float64)
    if points.shape != (len(pixels), 3) or not np.isfinite(points).all():
        raise RobotCheckError(
            f"{where}: pixels_to_world of {len(pixels)} pixels that see {what} must give finite ({len(pixels)}, 3) "
            f"points, got {_describe_array(points)}"
        )
    back_rows, back_cols = (np.asarray(v, dtype=np.float64) for v in view.world_to_pixels(points))
    if back_rows.shape != rows.shape or back_cols.shape != cols.shape:
        raise RobotCheckError(
            f"{where}: world_to_pixels of {len(points)} points must give {len(points)} rows and cols, got shapes "
            f"{back_rows.shape} and {back_cols.shape}"
        )
    error = np.maximum(np.abs(back_rows - rows), np.abs(back_cols - cols))
    error = np.where(np.isfinite(error), error, np.inf)
    worst = int(np.argmax(error))
    if error[worst] > ROUND_TRIP_PX:
        raise RobotCheckError(
            f"{where}: pixel (row {rows[worst]}, col {cols[worst]}), which sees {what}, goes by pixels_to_world to "
            f"{_point(points[worst])} and by world_to_pixels back to (row {back_rows[worst]:.2f}, col "
            f"{back_cols[worst]:.2f}): {error[worst]:.2f} px off; expected the same pixel within {ROUND_TRIP_PX:g} px"
        )


def _point(xyz: Any) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in xyz) + ")"


# --- ground truth ---------------------------------------------------------------------------------


def _check_reset(robot: Any, seed: int) -> dict[str, ObjectPose]:
    first = robot.reset(seed)
    objects = _check_objects(robot.objects)
    _check_observation(first, objects, f"reset({seed})")
    poses = _check_object_poses(robot, objects)
    again = robot.reset(seed)
    _check_observation(again, _check_objects(robot.objects), f"reset({seed})")
    if robot.objects != objects:
        raise RobotCheckError(
            f"reset({seed}) twice gave different objects: {list(objects)!r}, then {list(robot.objects)!r}; "
            "expected the same scene for the same seed"
        )
    repeated = _check_object_poses(robot, objects)
    difference = _pose_difference(poses, repeated)
    if difference is not None:
        name, what = difference
        raise RobotCheckError(
            f"reset({seed}) twice gave different layouts: {name!r} {what}; expected the same scene for the same seed"
        )
    return repeated


def _workspace_of(robot: Any) -> Workspace:
    workspace = robot.workspace
    if not isinstance(workspace, Workspace):
        raise RobotCheckError(f"workspace must be an ive.world.Workspace, got {type(workspace).__name__}")
    return workspace


def _check_object_poses(robot: Any, objects: tuple[str, ...]) -> dict[str, ObjectPose]:
    poses = robot.object_poses()
    if not isinstance(poses, Mapping):
        raise RobotCheckError(f"object_poses() must map names to ObjectPose, got {type(poses).__name__}")
    if set(poses) != set(objects):
        raise RobotCheckError(
            f"object_poses() must name exactly objects {list(objects)!r}; it lacks "
            f"{[n for n in objects if n not in poses]!r} and adds {[n for n in poses if n not in objects]!r}"
        )
    for name, pose in poses.items():
        if not isinstance(pose, ObjectPose):
            raise RobotCheckError(f"object_poses()[{name!r}] must be an ive.world.ObjectPose, got {pose!r}")
        values = np.asarray([*pose.position, *pose.orientation, *pose.extent_min, *pose.extent_max], dtype=float)
        if values.shape != (13,) or not np.isfinite(values).all():
            raise RobotCheckError(f"object_poses()[{name!r}] must hold finite xyz, xyzw, xyz, xyz; got {pose!r}")
        if abs(np.linalg.norm(pose.orientation) - 1) > POSE_TOLERANCE_M:
            raise RobotCheckError(
                f"object_poses()[{name!r}].orientation must be a unit quaternion, got {pose.orientation} "
                f"(norm {np.linalg.norm(pose.orientation):.4f})"
            )
        if not np.all(np.asarray(pose.extent_min) <= np.asarray(pose.extent_max)):
            raise RobotCheckError(
                f"object_poses()[{name!r}]: extent_min {pose.extent_min} must be <= extent_max {pose.extent_max}"
            )
    return dict(poses)


def _pose_difference(expected: Mapping[str, ObjectPose], got: Mapping[str, ObjectPose]) -> tuple[str, str] | None:
    """The first object whose pose differs (its name, and how), or None when all agree within tolerance."""
    for name, pose in expected.items():
        other = got[name]
        apart = math.dist(pose.position, other.position)
        if apart > POSE_TOLERANCE_M:
            return name, f"is at {_point(other.position)}, expected {_point(pose.position)} ({apart:.4f} m apart)"
        alignment = abs(float(np.dot(pose.orientation, other.orientation)))  # q and -q are one rotation
        if alignment < 1 - POSE_TOLERANCE_M:
            return name, f"has orientation {_point(other.orientation)}, expected {_point(pose.orientation)}"
    return None


def _check_evaluation_graph(robot: Any, objects: tuple[str, ...]) -> None:
    graph = robot.evaluation_graph()
    nodes = getattr(graph, "nodes", None)
    if nodes is None:
        raise RobotCheckError(f"evaluation_graph() must return an ive.scene.SceneGraph, got {type(graph).__name__}")
    if set(nodes) != set(objects):
        raise RobotCheckError(
            f"evaluation_graph() must have the objects as nodes: expected {sorted(objects)!r}, got {sorted(nodes)!r}"
        )


def _check_views_against_poses(observation: Observation, poses: Mapping[str, ObjectPose]) -> None:
    for view in observation.views.values():
        for name, index in observation.objects.items():
            pixels = _sample(np.argwhere(view.segmentation == index))
            if not len(pixels):
                continue
            median = np.median(view.pixels_to_world(pixels[:, 0], pixels[:, 1]), axis=0)
            low, high = np.asarray(poses[name].extent_min), np.asarray(poses[name].extent_max)
            outside = float(np.linalg.norm(np.maximum(low - median, 0) + np.maximum(median - high, 0)))
            if outside > VIEW_MARGIN_M:
                raise RobotCheckError(
                    f"view {view.name!r}: the pixels segmented as {name!r} (id {index}) back-project around "
                    f"{_point(median)}, {outside:.3f} m outside its ground-truth box {_point(low)}..{_point(high)}; "
                    f"expected within {VIEW_MARGIN_M} m (check world_from_camera, depth units and the ids)"
                )


def _check_restore(robot: Any, poses: Mapping[str, ObjectPose]) -> None:
    if not poses:
        return
    name, pose = next(iter(poses.items()))
    x, y, z = pose.position
    lifted = ObjectPose((x, y, z + LIFT_M), pose.orientation, pose.extent_min, pose.extent_max)
    robot.restore_poses({name: (lifted.position, lifted.orientation)})
    difference = _pose_difference({name: lifted}, _check_object_poses(robot, tuple(poses)))
    if difference is not None:
        raise RobotCheckError(f"restore_poses({{{name!r}: {LIFT_M} m higher}}) did not hold: {name!r} {difference[1]}")
    robot.restore_poses({n: (p.position, p.orientation) for n, p in poses.items()})
    difference = _pose_difference(poses, _check_object_poses(robot, tuple(poses)))
    if difference is not None:
        raise RobotCheckError(
            f"restore_poses(the poses object_poses() gave) did not put the layout back: {difference[0]!r} "
            f"{difference[1]}"
        )


# --- acting ---------------------------------------------------------------------------------------


def _check_picks(robot: Any, observation: Observation, workspace: Workspace) -> None:
    view = _downward_view(observation)
    empty, clearance = _empty_table_point(observation, view, workspace)
    result = _pick_place(robot, empty, empty)
    if result.picked is not None:
        raise RobotCheckError(
            f"pick_place({_point(empty)}, ...) at an empty table point ({clearance:.3f} m from every object seen) "
            f"picked {result.picked!r}; expected nothing (PickPlaceResult.picked is None)"
        )
    target, top = _object_top_point(observation, view)
    result = _pick_place(robot, top, empty)
    if result.picked != target:
        raise RobotCheckError(
            f"pick_place({_point(top)}, {_point(empty)}) on the visible top of {target!r} (seen from above by view "
            f"{view.name!r}) picked {result.picked!r}; expected {target!r}"
        )


def _pick_place(robot: Any, pick: tuple[float, float], place: tuple[float, float]) -> PickPlaceResult:
    result = robot.pick_place(pick, place, 0.0)
    if not isinstance(result, PickPlaceResult):
        raise RobotCheckError(
            f"pick_place({_point(pick)}, {_point(place)}) must return an ive.world.PickPlaceResult, got "
            f"{type(result).__name__}"
        )
    for what, commanded, reported in (("pick_xy", pick, result.pick_xy), ("place_xy", place, result.place_xy)):
        if len(reported) != 2 or math.dist(commanded, reported) > POSE_TOLERANCE_M:
            raise RobotCheckError(
                f"pick_place: PickPlaceResult.{what} must be the commanded point {_point(commanded)}, got {reported!r}"
            )
    return result


def _downward_view(observation: Observation) -> CameraView:
    """The view whose optical axis points most steeply down (the one that sees tops of objects)."""
    view = min(observation.views.values(), key=lambda v: float(v.world_from_camera[2, 2]))
    if view.world_from_camera[2, 2] >= -0.5:
        axes = {v.name: _point(v.world_from_camera[:3, 2]) for v in observation.views.values()}
        raise RobotCheckError(
            f"the pick checks need a view looking down at the table (optical axis z < -0.5 in the world), got "
            f"axes {axes}; pass act=False to skip them"
        )
    return view


def _empty_table_point(
    observation: Observation, view: CameraView, workspace: Workspace
) -> tuple[tuple[float, float], float]:
    """A point of the table inside `workspace` that `view` sees bare, as far from every seen object as can be."""
    depth_ok = np.isfinite(view.depth) & (view.depth > 0)
    pixels = _sample(np.argwhere((view.segmentation == BACKGROUND_ID) & depth_ok))
    if not len(pixels):
        raise RobotCheckError(f"view {view.name!r} shows no background with a depth; cannot find an empty table point")
    points = view.pixels_to_world(pixels[:, 0], pixels[:, 1])
    on_table = np.abs(points[:, 2] - workspace.table_z) <= TABLE_BAND_M
    inside = workspace.contains(points[:, 0], points[:, 1])
    candidates = points[on_table & inside][:, :2]
    if not len(candidates):
        raise RobotCheckError(
            f"view {view.name!r}: no background pixel back-projects onto the table (z = {workspace.table_z} ± "
            f"{TABLE_BAND_M} m) inside the workspace {workspace}; the background lies at z from "
            f"{points[:, 2].min():.3f} to {points[:, 2].max():.3f} m (check depth units, world_from_camera and "
            "table_z, or pass act=False)"
        )
    seen = _seen_object_points(observation)
    if not len(seen):
        centre = np.array([(workspace.x_min + workspace.x_max) / 2, (workspace.y_min + workspace.y_max) / 2])
        best = int(np.argmin(np.linalg.norm(candidates - centre, axis=1)))
        return (float(candidates[best, 0]), float(candidates[best, 1])), math.inf
    clearance = np.sqrt(((candidates[:, None, :] - seen[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    x, y = candidates[:, 0], candidates[:, 1]
    edge = np.minimum.reduce([x - workspace.x_min, workspace.x_max - x, y - workspace.y_min, workspace.y_max - y])
    best = int(np.argmax(np.minimum(clearance, edge)))  # clear of objects, and not at the edge of reach
    if clearance[best] < EMPTY_CLEARANCE_M:
        raise RobotCheckError(
            f"view {view.name!r}: no table point inside the workspace is {EMPTY_CLEARANCE_M} m from every object "
            f"seen (the best is {clearance.max():.3f} m); clear the table or pass act=False"
        )
    return (float(candidates[best, 0]), float(candidates[best, 1])), float(clearance[best])


def _seen_object_points(observation: Observation) -> np.ndarray:
    """(N, 2) x, y of object pixels of every view, back-projected (sampled)."""
    points = []
    for view in observation.views.values():
        pixels = _sample(np.argwhere(view.segmentation != BACKGROUND_ID), MAX_SAMPLES // len(observation.views))
        if len(pixels):
            points.append(view.pixels_to_world(pixels[:, 0], pixels[:, 1])[:, :2])
    return np.concatenate(points) if points else np.empty((0, 2))


def _interior(mask: np.ndarray, radius: int) -> np.ndarray:
    """Pixels of `mask` whose (2 radius + 1)-pixel square lies inside `mask` (a binary erosion)."""
    padded = np.pad(mask, radius, constant_values=False)
    height, width = mask.shape
    inner = np.ones_like(mask)
    for dr in range(2 * radius + 1):
        for dc in range(2 * radius + 1):
            inner &= padded[dr : dr + height, dc : dc + width]
    return inner


def _object_top_point(observation: Observation, view: CameraView) -> tuple[str, tuple[float, float]]:
    """The object with the largest visible top in `view`, and a point of that top near its middle."""
    best: tuple[int, str, tuple[float, float]] | None = None
    for name, index in observation.objects.items():
        pixels = np.argwhere(_interior(view.segmentation == index, INTERIOR_RADIUS_PX))
        if not len(pixels):
            continue
        points = view.pixels_to_world(pixels[:, 0], pixels[:, 1])
        top = points[points[:, 2] >= points[:, 2].max() - TOP_BAND_M][:, :2]
        middle = top[int(np.argmin(np.linalg.norm(top - top.mean(axis=0), axis=1)))]
        if best is None or len(top) > best[0]:
            best = (len(top), name, (float(middle[0]), float(middle[1])))
    if best is None:
        raise RobotCheckError(
            f"view {view.name!r} shows no object with a patch of {2 * INTERIOR_RADIUS_PX + 1}x"
            f"{2 * INTERIOR_RADIUS_PX + 1} pixels to pick at; cannot check an object pick (pass act=False)"
        )
    return best[1], best[2]
