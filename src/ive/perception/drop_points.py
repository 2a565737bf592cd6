"""Where to put an object down, from perception: stacking heights, beside a target, in a cell, on free table.

These are the paper's drop-point rules (Appendix: Relation-Based and Region-Based Placement, the
Arranger) over a measured top view (`Perception`). They know nothing of skills, robots or simulators;
directions are given as a workspace axis (0 = x, 1 = y) and a sign.

A drop point is the (x, y) the moved object's centre is released over, and z, the recorded release
height (a real arm descends to it; the simulated suction descends until contact). Free space is the
ground mask (background pixels at table height) with the moved object's own pixels counted as free.
A spot *fits* the moved object with a margin m when the free square centred there has a half-side of
at least ``SIZE_FACTOR * radius + m`` (radius: half the larger side of its footprint), i.e. the
ground mask eroded by a square kernel proportional to the object's size. The margins:

- *roomy*: m = `PLACE_GAP` (2 cm), tried first everywhere;
- *snug*: m = `TOUCH_MARGIN` (5 mm), the fallback beside a target or in a crowded cell (never for
  arrange, whose point is clearing space);
- relation and cell drops keep the footprint inside the workspace (the top camera sees no further);
  arrange keeps it `EDGE_MARGIN` (3 cm) from the workspace edges.

The rules:

- **Stacked On b**: b's mask midpoint; z = the highest depth-derived point of b's footprint + `DROP_OFFSET`
  (0.01 m).
- **Beside b** (axis, sign): nominally `RELATION_OFFSET` (0.08 m) beyond b's footprint edge on that side
  (at least half the moved object's size + `PLACE_GAP`, so the two do not touch), centred on b across;
  if that does not fit, the fitting spot nearest to it in the *side window*: beyond b on that side with
  a gap of `PLACE_GAP` / 2 to `RELATION_OFFSET` - `PLACE_GAP` / 2 between the footprints (so they still
  read as neighbours) and that axis dominant (the offset across is smaller than the one along, by the
  moved object's half-size). z = table height.
- **In a grid cell**: its centre if it fits; else the fitting spot nearest the centre that is at least
  `CELL_MARGIN` inside the cell's borders (so the object's midpoint ends inside it). z = table height.
- **Arrange**: a random fitting point (seeded generator), z = table height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ive.perception.geometry import ObjectGeometry, Perception

DROP_OFFSET = 0.01
"""Added to the target's highest point to give the Stacked On drop height (m; the paper's value)."""

RELATION_OFFSET = 0.08
"""The paper's offset (m) from the target's bounding box for In Front Of / Behind / Left / Right."""

SIZE_FACTOR = 1.0
"""Free-space erosion kernel, as a multiple of the moved object's radius (half its larger side)."""

PLACE_GAP = 0.02
"""Free margin (m) around a placed object: room for it to land a little off without touching a neighbour."""

TOUCH_MARGIN = 0.005
"""The least free margin (m) accepted in the snug fallback: it must not land on a neighbour."""

EDGE_MARGIN = 0.03
"""Smallest distance (m) from an arranged object's footprint to a workspace edge."""

CELL_MARGIN = 0.015
"""An adjusted spot in a grid cell stays this far (m) inside the cell's borders."""


@dataclass(frozen=True)
class DropPoint:
    """A place point (m): xy, the recorded drop height, and the free clearance measured there (m); `rotation`
    (rad, about z) when the plan itself chose the turn (an edge alignment), None for the tool's own."""

    x: float
    y: float
    z: float
    clearance: float = float("nan")
    rotation: float | None = None

    @property
    def xy(self) -> tuple[float, float]:
        return (self.x, self.y)


def stack_drop(perception: Perception, target: ObjectGeometry) -> DropPoint:
    """Stacked On: the target's mask midpoint, at its footprint's highest depth-derived point + 0.01 m."""
    top = float(perception.heights[target.footprint].max())
    x, y = target.mask_midpoint
    return DropPoint(x, y, top + DROP_OFFSET)


def placement_map(
    perception: Perception, moved: ObjectGeometry, gap: float = PLACE_GAP, edge_margin: float = EDGE_MARGIN
) -> tuple[np.ndarray, np.ndarray]:
    """Free clearance (m) per pixel with `moved` lifted away, and where `moved` fits with `gap` to spare,
    its footprint at least `edge_margin` inside the workspace."""
    clear = free_clearance(perception, moved)
    return clear, fits(perception, moved, clear, gap, edge_margin)


def free_clearance(perception: Perception, moved: ObjectGeometry) -> np.ndarray:
    """Half-side (m) of the free square centred on each pixel, with `moved` lifted away."""
    return perception.free_clearance_m(ignore=[moved.name])


def fits(
    perception: Perception, moved: ObjectGeometry, clear: np.ndarray, gap: float, edge_margin: float
) -> np.ndarray:
    """Where `moved` fits with `gap` of free margin, its footprint at least `edge_margin` inside the workspace."""
    return (clear >= SIZE_FACTOR * moved.radius + gap) & (perception.edge_distance() >= moved.radius + edge_margin)


def arrange_drop(perception: Perception, moved: ObjectGeometry, rng: np.random.Generator) -> DropPoint | None:
    """Arrange: a random point of eroded free table space away from the edges, or None if there is none."""
    clear, valid = placement_map(perception, moved)
    rows, cols = np.nonzero(valid)
    if len(rows) == 0:
        return None
    k = int(rng.integers(len(rows)))
    return _drop_at(perception, rows[k], cols[k], clear)


def side_drop(
    perception: Perception, moved: ObjectGeometry, target: ObjectGeometry, axis: int, sign: int
) -> DropPoint | None:
    """Beside `target` along workspace `axis` (0 = x, 1 = y) on the `sign` side; None if nothing fits there."""
    nominal = side_nominal(moved, target, axis, sign)
    window = side_window(perception, moved, target, axis, sign)
    inside = perception.workspace.contains(*nominal)
    return _fitting_near(perception, moved, nominal, window, nominal_ok=inside)


def side_nominal(moved: ObjectGeometry, target: ObjectGeometry, axis: int, sign: int) -> tuple[float, float]:
    """The paper's drop point beside `target`: `RELATION_OFFSET` beyond its footprint edge, centred across."""
    edge = target.bbox[2 * axis + (sign > 0)]
    offset = max(RELATION_OFFSET, moved.size[axis] / 2 + PLACE_GAP)
    along, across = edge + sign * offset, target.mask_midpoint[1 - axis]
    return (along, across) if axis == 0 else (across, along)


def side_window(
    perception: Perception, moved: ObjectGeometry, target: ObjectGeometry, axis: int, sign: int
) -> np.ndarray:
    """Pixels where `moved`'s centre reads as beside `target` on that side, its footprint inside the workspace."""
    points = perception.points
    half = moved.size[axis] / 2
    beyond = sign * (points[..., axis] - target.bbox[2 * axis + (sign > 0)])
    along = np.abs(points[..., axis] - target.mask_midpoint[axis])
    across = np.abs(points[..., 1 - axis] - target.mask_midpoint[1 - axis])
    gap = beyond - half
    inside = perception.edge_distance() >= moved.radius
    return (gap >= PLACE_GAP / 2) & (gap <= RELATION_OFFSET - PLACE_GAP / 2) & (across <= along - half) & inside


def cell_drop(perception: Perception, moved: ObjectGeometry, cell: str) -> DropPoint | None:
    """Grid cell: its centre if the object fits there, else the fitting spot inside the cell nearest the
    centre (roomy first, then snug); None if it fits nowhere in the cell."""
    ws = perception.workspace
    x_lo, x_hi, y_lo, y_hi = ws.cell_bounds(cell)
    centre = ws.cell_center(cell)
    x, y = perception.points[..., 0], perception.points[..., 1]
    m = CELL_MARGIN
    in_cell = (x >= x_lo + m) & (x <= x_hi - m) & (y >= y_lo + m) & (y <= y_hi - m)
    return _fitting_near(perception, moved, centre, in_cell, nominal_ok=True)


def _fitting_near(
    perception: Perception, moved: ObjectGeometry, nominal: tuple[float, float], region: np.ndarray, nominal_ok: bool
) -> DropPoint | None:
    """`nominal` if `moved` fits there roomily, else the fitting pixel of `region` nearest to it (roomy, then snug)."""
    clear = free_clearance(perception, moved)
    row, col = perception.pixel_of(*nominal)
    for gap in (PLACE_GAP, TOUCH_MARGIN):
        ok = fits(perception, moved, clear, gap, 0.0)
        if gap == PLACE_GAP and nominal_ok and ok[row, col]:
            return DropPoint(nominal[0], nominal[1], perception.workspace.table_z, float(clear[row, col]))
        drop = _nearest(perception, ok & region, nominal, clear)
        if drop is not None:
            return drop
    return None


def _nearest(
    perception: Perception, candidates: np.ndarray, xy: tuple[float, float], clear: np.ndarray
) -> DropPoint | None:
    if not candidates.any():
        return None
    rows, cols = np.nonzero(candidates)
    points = perception.points[rows, cols]
    k = int(np.argmin((points[:, 0] - xy[0]) ** 2 + (points[:, 1] - xy[1]) ** 2))
    return _drop_at(perception, rows[k], cols[k], clear)


def _drop_at(perception: Perception, row: int, col: int, clear: np.ndarray) -> DropPoint:
    x, y, _ = perception.points[row, col]
    return DropPoint(float(x), float(y), perception.workspace.table_z, float(clear[row, col]))
