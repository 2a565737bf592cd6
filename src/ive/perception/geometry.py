"""Per-object geometry from one RGB-D view: what the robot can measure from depth, masks and the camera model.

The input is an `ive.world.Observation` (depth in metres, per-object segmentation masks, intrinsics
and camera pose): exactly what a real eye-to-hand camera plus a segmenter provides. Nothing here
reads simulator state, ground-truth poses or object models, so the same code drives a real robot.

Definitions (top view, workspace frame):

- *points*: every pixel back-projected with `CameraView.pixels_to_world` (its depth along the ray).
- *visible mask*: the pixels the segmenter labels with the object; *footprint*: the convex hull of
  the visible mask, filled (covers parts hidden under another object, and a ring's hole).
- *top height*: the highest visible point; *top surface*: visible pixels within `TOP_SURFACE_BAND`
  of it; *pick point*: the top-surface pixel nearest the surface's centroid with room for the suction
  cup, `SUCTION_PIXELS` of surface on every side (the suction picks the topmost exposed surface, away
  from its edges; a thin rim on top, as a bowl's, falls back to any visible part); *pickable*: such a
  pixel exists, so the vertical approach meets this object and not a neighbour overhanging it.
- *mask midpoint*: the mean xy of the footprint's points; *bbox*: the footprint's xy extent.
- *ground*: pixels labelled background whose height is within `GROUND_TOLERANCE` of the table.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from ive.perception.masks import clearance, fill_convex
from ive.world import BACKGROUND_ID, DEFAULT_WORKSPACE, CameraView, Observation, Workspace

GROUND_TOLERANCE = 0.005
"""A background pixel within this height (m) of the table is ground (free table surface)."""

TOP_SURFACE_BAND = 0.005
"""Visible pixels within this height (m) of an object's highest point form its top surface."""

SUCTION_PIXELS = 2
"""Pixels of top surface the pick point needs on every side (a suction cup's radius, about 8 mm here)."""


@dataclass(frozen=True, eq=False)
class ObjectGeometry:
    """What one object looks like from the top camera, in the workspace frame (metres).

    Attributes:
        name, object_id: the object and its id in the segmentation image.
        visible: at least one pixel of it is seen from the top.
        pixel_count: visible pixels; `footprint_count`: pixels of its filled footprint.
        mask, footprint: (H, W) boolean images (visible part; convex hull of it, filled).
        points: (N, 3) visible points.
        top_height: highest visible z.
        mask_midpoint: mean (x, y) of the footprint.
        bbox: (x_lo, x_hi, y_lo, y_hi) of the footprint.
        pick_point: (x, y, z) on the top surface, deepest inside it.
        pickable: the pick point has `SUCTION_PIXELS` of top surface on every side (room for the suction
            cup); False when only slivers of the object show, e.g. under a wider object.
    """

    name: str
    object_id: int
    visible: bool
    pixel_count: int
    footprint_count: int
    mask: np.ndarray
    footprint: np.ndarray
    points: np.ndarray
    top_height: float
    mask_midpoint: tuple[float, float]
    bbox: tuple[float, float, float, float]
    pick_point: tuple[float, float, float]
    pickable: bool = False

    @property
    def size(self) -> tuple[float, float]:
        """Footprint extent along x and y (m)."""
        x_lo, x_hi, y_lo, y_hi = self.bbox
        return (x_hi - x_lo, y_hi - y_lo)

    @property
    def radius(self) -> float:
        """Half the footprint's larger side: how much room the object needs around its centre."""
        return max(self.size) / 2

    @property
    def covered_fraction(self) -> float:
        """Share of the footprint hidden from the top (by an object on top, or by its own concavity)."""
        return 0.0 if not self.footprint_count else 1.0 - self.pixel_count / self.footprint_count


@dataclass(frozen=True, eq=False)
class Perception:
    """The top view, measured: per-pixel points and heights, the ground, and each object's geometry."""

    view: CameraView
    workspace: Workspace
    points: np.ndarray
    ground: np.ndarray
    in_workspace: np.ndarray
    objects: Mapping[str, ObjectGeometry]
    pixel_pitch: float
    _memo: dict = field(default_factory=dict, init=False, repr=False)  # measurements asked for again

    @property
    def heights(self) -> np.ndarray:
        return self.points[..., 2]

    def geometry(self, name: str) -> ObjectGeometry:
        try:
            return self.objects[name]
        except KeyError:
            raise KeyError(f"no object {name!r} in the observation; have {sorted(self.objects)}") from None

    def free_space(self, ignore: Iterable[str] = ()) -> np.ndarray:
        """Ground pixels inside the workspace; the footprints of `ignore` (objects about to move) count as free."""
        free = self.ground.copy()
        for name in ignore:
            if name in self.objects:
                free |= self.objects[name].mask
        return free & self.in_workspace

    def clearance_m(self, free: np.ndarray) -> np.ndarray:
        """For each free pixel, the half-side (m) of the free square centred on it (0 where occupied)."""
        return (clearance(free) - 0.5).clip(min=0.0) * self.pixel_pitch

    def free_clearance_m(self, ignore: Iterable[str] = ()) -> np.ndarray:
        """`clearance_m` of `free_space(ignore)`, measured once per set of objects ignored (read-only: every
        tool planning in this view shares it)."""
        key = ("free clearance", frozenset(ignore))
        if key not in self._memo:
            clear = self.clearance_m(self.free_space(key[1]))
            clear.flags.writeable = False
            self._memo[key] = clear
        return self._memo[key]

    def edge_distance(self) -> np.ndarray:
        """For each pixel, its distance (m) to the nearest workspace edge (negative outside)."""
        ws, x, y = self.workspace, self.points[..., 0], self.points[..., 1]
        return np.minimum.reduce([x - ws.x_min, ws.x_max - x, y - ws.y_min, ws.y_max - y])

    def pixel_of(self, x: float, y: float, z: float | None = None) -> tuple[int, int]:
        """The top-view pixel that sees workspace point (x, y, z) (z defaults to the table)."""
        z = self.workspace.table_z if z is None else z
        rows, cols = self.view.world_to_pixels(np.array([[x, y, z]]))
        h, w = self.view.shape
        return int(np.clip(np.round(rows[0]), 0, h - 1)), int(np.clip(np.round(cols[0]), 0, w - 1))


_PERCEIVED: weakref.WeakKeyDictionary[Observation, dict[tuple[Workspace, str], Perception]] = (
    weakref.WeakKeyDictionary()
)
"""Memo of `perceive`: per observation (by identity, held weakly), its perceptions by (workspace, view)."""


def perceive(observation: Observation, workspace: Workspace = DEFAULT_WORKSPACE, view: str = "top") -> Perception:
    """Measure every named object of `observation` from one camera view (default: the top camera).

    Memoised: the same observation object, measured in an equal workspace from the same view, gives
    the same `Perception` object back (the agent, its verifier and the action tools all perceive each
    observation), so treat a perception and its arrays as read-only. The memo lives as long as the
    observation does.
    """
    perceived = _PERCEIVED.setdefault(observation, {})
    key = (workspace, view)
    if key not in perceived:
        perceived[key] = _read_only(_measure(observation, workspace, view))
    return perceived[key]


def _read_only(perception: Perception) -> Perception:
    """`perception` with its arrays marked read-only: it is shared, so a write in place would be a bug."""
    arrays = [perception.points, perception.ground, perception.in_workspace]
    for geometry in perception.objects.values():
        arrays.extend(value for value in vars(geometry).values() if isinstance(value, np.ndarray))
    for array in arrays:
        array.flags.writeable = False
    return perception


def _measure(observation: Observation, workspace: Workspace, view: str) -> Perception:
    camera = observation.view(view)
    h, w = camera.shape
    rows, cols = np.mgrid[0:h, 0:w]
    points = camera.pixels_to_world(rows.ravel(), cols.ravel()).reshape(h, w, 3)
    background = camera.segmentation == BACKGROUND_ID
    ground = background & (np.abs(points[..., 2] - workspace.table_z) <= GROUND_TOLERANCE)
    in_ws = workspace.contains(points[..., 0], points[..., 1])
    objects = {name: object_geometry(camera, points, name, oid) for name, oid in observation.objects.items()}
    return Perception(camera, workspace, points, ground, in_ws, objects, _pixel_pitch(points))


def object_geometry(camera: CameraView, points: np.ndarray, name: str, object_id: int) -> ObjectGeometry:
    """One object's geometry from its segmentation mask and the view's back-projected points."""
    mask = camera.segmentation == object_id
    count = int(mask.sum())
    if count == 0:
        return _invisible(name, object_id, mask)
    footprint = fill_convex(mask)
    visible_points = points[mask]
    top = float(visible_points[:, 2].max())
    footprint_xy = points[footprint][:, :2]
    x_lo, y_lo = footprint_xy.min(axis=0)
    x_hi, y_hi = footprint_xy.max(axis=0)
    mid = footprint_xy.mean(axis=0)
    pick, pickable = _pick_point(mask, points, top)
    return ObjectGeometry(
        name=name,
        object_id=object_id,
        visible=True,
        pixel_count=count,
        footprint_count=int(footprint.sum()),
        mask=mask,
        footprint=footprint,
        points=visible_points,
        top_height=top,
        mask_midpoint=(float(mid[0]), float(mid[1])),
        bbox=(float(x_lo), float(x_hi), float(y_lo), float(y_hi)),
        pick_point=pick,
        pickable=pickable,
    )


def _pick_point(mask: np.ndarray, points: np.ndarray, top: float) -> tuple[tuple[float, float, float], bool]:
    """The top-surface pixel nearest the surface's centroid with `SUCTION_PIXELS` of surface around it
    (or the pixel deepest inside the surface if none has), so the held object barely swings off-centre;
    and whether the suction cup fits there (the vertical approach then meets this object, not a neighbour)."""
    surface = mask & (points[..., 2] >= top - TOP_SURFACE_BAND)
    centre = points[surface][:, :2].mean(axis=0)
    inside = clearance(surface, max_steps=SUCTION_PIXELS + 1)
    good = inside > SUCTION_PIXELS
    if not good.any():  # a thin rim on top (a bowl): anywhere on the visible object will do
        inside = clearance(mask, max_steps=SUCTION_PIXELS + 1)
        good = inside > SUCTION_PIXELS
    pickable = bool(good.any())
    if not pickable:
        good = inside == inside.max()
    rows, cols = np.nonzero(good)
    k = int(np.argmin(np.sum((points[rows, cols, :2] - centre) ** 2, axis=-1)))
    x, y, z = points[rows[k], cols[k]]
    return (float(x), float(y), float(z)), pickable


def _invisible(name: str, object_id: int, mask: np.ndarray) -> ObjectGeometry:
    nan = float("nan")
    return ObjectGeometry(
        name, object_id, False, 0, 0, mask, mask, np.zeros((0, 3)), nan, (nan, nan), (nan,) * 4, (nan,) * 3
    )


def _pixel_pitch(points: np.ndarray) -> float:
    """Median spacing (m) between neighbouring pixels on the table, along rows and columns."""
    steps = [
        np.linalg.norm(np.diff(points[..., :2], axis=0), axis=-1),
        np.linalg.norm(np.diff(points[..., :2], axis=1), axis=-1),
    ]
    return float(max(np.median(s) for s in steps))
