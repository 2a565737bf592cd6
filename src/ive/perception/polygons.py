"""Outlines of flat pieces from their masks: the polygon an object's top view shows, and its edges.

What the edge-alignment tool (the paper's tangram appendix) plans from: the outer contour of an object's
visible mask (OpenCV's `findContours`), split into sides by `approxPolyDP`'s corners at `EPSILON` of its
perimeter (the appendix's 0.02), each side a line fitted through its pixels back-projected to the workspace
frame through the same per-pixel points every other measurement uses (`outline`). Perception only: masks and
depth, never a simulator's polygons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPSILON = 0.02
"""`approxPolyDP`'s tolerance as a share of the contour's perimeter (the paper's tangram appendix)."""


@dataclass(frozen=True)
class Edge:
    """One side of a counter-clockwise polygon, from `start` to `end` (workspace xy, m); the piece lies on its left."""

    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    @property
    def midpoint(self) -> tuple[float, float]:
        return ((self.start[0] + self.end[0]) / 2, (self.start[1] + self.end[1]) / 2)

    @property
    def angle(self) -> float:
        """Its direction (rad, counter-clockwise from +x)."""
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])

    @property
    def direction(self) -> tuple[float, float]:
        """The unit vector from `start` to `end`."""
        return (math.cos(self.angle), math.sin(self.angle))

    @property
    def outward(self) -> tuple[float, float]:
        """The unit normal pointing away from the piece (to the edge's right)."""
        return (math.sin(self.angle), -math.cos(self.angle))


def edges(polygon: np.ndarray) -> list[Edge]:
    """The sides of a polygon (k, 2), in order, the last closing it."""
    corners = [(float(x), float(y)) for x, y in np.asarray(polygon, dtype=float)]
    return [Edge(corners[i], corners[(i + 1) % len(corners)]) for i in range(len(corners))]


def wrap(angle: float) -> float:
    """`angle` in (-pi, pi]."""
    wrapped = math.remainder(angle, 2 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def facing_overlap(ea: Edge, eb: Edge, tolerance: float) -> float:
    """How far (m) edge `ea` runs along edge `eb` while both its ends lie within `tolerance` (m) of `eb`'s line:
    the overlap of its projection onto `eb` (0 when either end is farther off)."""
    direction = np.array(eb.direction)
    normal = np.array(eb.outward)
    origin = np.asarray(eb.start)
    ends = np.asarray([ea.start, ea.end]) - origin
    if np.abs(ends @ normal).max() > tolerance:
        return 0.0
    along = np.sort(ends @ direction)
    return float(max(0.0, min(along[1], eb.length) - max(along[0], 0.0)))


def signed_area(polygon: np.ndarray) -> float:
    """The shoelace area (m^2): positive for a counter-clockwise polygon."""
    x, y = np.asarray(polygon, dtype=float).T
    return float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) / 2


def centroid(polygon: np.ndarray) -> tuple[float, float]:
    """The area centroid of a simple polygon (k, 2)."""
    p = np.asarray(polygon, dtype=float)
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    area = cross.sum() / 2
    if abs(area) < 1e-12:
        mean = p.mean(axis=0)
        return (float(mean[0]), float(mean[1]))
    return (
        float(((p[:, 0] + q[:, 0]) * cross).sum() / (6 * area)),
        float(((p[:, 1] + q[:, 1]) * cross).sum() / (6 * area)),
    )


def counter_clockwise(polygon: np.ndarray) -> np.ndarray:
    """The polygon with its corners in counter-clockwise order (as seen from above, +z)."""
    p = np.asarray(polygon, dtype=float)
    return p if signed_area(p) >= 0 else p[::-1].copy()


def _largest_contour(mask: np.ndarray) -> np.ndarray | None:
    import cv2

    image = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(image, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return max(contours, key=cv2.contourArea)[:, 0, :] if contours else None  # (N, 2) as (col, row)


def _corner_indices(contour: np.ndarray, epsilon: float) -> list[int]:
    """Where along the contour `approxPolyDP`'s corners lie (indices, in contour order)."""
    import cv2

    closed = contour.reshape(-1, 1, 2)
    corners = cv2.approxPolyDP(closed, epsilon * cv2.arcLength(closed, True), True)[:, 0, :]
    first: dict[tuple[int, int], int] = {}
    for index, (col, row) in enumerate(contour):
        first.setdefault((int(col), int(row)), index)
    return sorted(first[(int(col), int(row))] for col, row in corners)


def mask_outline(mask: np.ndarray, epsilon: float = EPSILON) -> np.ndarray | None:
    """The simplified outer contour of the largest blob of a boolean image mask, as (k, 2) pixel (row, col)
    corners, or None for an empty mask or one too small to have three corners."""
    contour = _largest_contour(mask)
    if contour is None:
        return None
    corners = _corner_indices(contour, epsilon)
    return contour[corners][:, ::-1].astype(np.int64) if len(corners) >= 3 else None


def _fitted_line(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The total-least-squares line through points (n, 2): a point on it and its unit direction."""
    centre = xy.mean(axis=0)
    _, _, axes = np.linalg.svd(xy - centre)
    return centre, axes[0]


def _meeting_point(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, parallel: float) -> np.ndarray:
    """Where the line through `p0` along `d0` meets the one through `p1` along `d1`; `p1` when the two are
    parallel (the cross product of their directions under `parallel`): a straight corner stays on the second."""
    cross = d0[0] * d1[1] - d0[1] * d1[0]
    if abs(cross) < parallel:
        return p1
    t = ((p1 - p0)[0] * d1[1] - (p1 - p0)[1] * d1[0]) / cross
    return p0 + t * d0


def grown(polygon: np.ndarray, distance: float) -> np.ndarray:
    """A convex counter-clockwise polygon with every edge moved `distance` (m) outward (negative: inward)."""
    sides = edges(np.asarray(polygon, dtype=float))
    corners = [
        _meeting_point(
            np.asarray(before.start) + distance * np.asarray(before.outward), np.subtract(before.end, before.start),
            np.asarray(after.start) + distance * np.asarray(after.outward), np.subtract(after.end, after.start),
            parallel=1e-12,
        )
        for before, after in zip(sides[-1:] + sides[:-1], sides, strict=True)
    ]  # fmt: skip
    return np.asarray(corners)


def outline(
    mask: np.ndarray, points: np.ndarray, pixel_pitch: float = 0.0, epsilon: float = EPSILON
) -> np.ndarray | None:
    """An object's top-view polygon in the workspace frame, counter-clockwise from above: `approxPolyDP`'s
    corners split the contour into sides; each side is the line fitted through its contour pixels (the middle
    four fifths of them, away from the rounded corners), back-projected through `points` (H, W, 3),
    and the corners are where neighbouring lines meet. The polygon is then grown by half of `pixel_pitch`
    (m): the contour runs through the centres of the mask's boundary pixels, half a pixel inside the edge.
    None when the mask has no outline."""
    contour = _largest_contour(mask)
    if contour is None:
        return None
    corners = _corner_indices(contour, epsilon)
    if len(corners) < 3:
        return None
    xy = np.asarray(points, dtype=float)[contour[:, 1], contour[:, 0], :2]
    lines = []
    for k, start in enumerate(corners):
        end = corners[(k + 1) % len(corners)]
        side = np.arange(start, end + (len(contour) if end <= start else 0) + 1) % len(contour)
        trim = len(side) // 10
        inner = side[trim : len(side) - trim] if len(side) - 2 * trim >= 2 else side
        lines.append(_fitted_line(xy[inner]))
    polygon = [
        _meeting_point(p0, d0, p1, d1, parallel=1e-9)
        for (p0, d0), (p1, d1) in zip(lines[-1:] + lines[:-1], lines, strict=True)
    ]
    ccw = counter_clockwise(np.asarray(polygon))
    return grown(ccw, pixel_pitch / 2) if pixel_pitch else ccw
