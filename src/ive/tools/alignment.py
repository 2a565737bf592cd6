"""Edge alignment between two flat pieces (the paper's tangram appendix): which turn and which place put an edge
of the moved piece flush against an edge of the target piece, scored by contact length minus an occlusion
penalty for overlapping any piece.

Every pair of edges (source edge i, target edge j) gives two turns about z, making the edges anti-parallel
(the source outside the target, touching it) and parallel; for each, the source is translated so its edge's
midpoint meets the target edge's, then slid along it by a few jitter offsets, and held `STANDOFF` off it.
The candidate's score is the length along which the two outlines touch (edges anti-parallel within
`ANGLE_TOLERANCE` and closer than `CONTACT_TOLERANCE`) minus `OVERLAP_WEIGHT` times the area the turned
source would share with the target and the other pieces, rasterised at `CELL`. Pure geometry on polygons
in the workspace frame (`ive.perception.polygons` makes them from masks); it knows no simulator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ive.perception.polygons import centroid, edges, facing_overlap, wrap

ANGLE_TOLERANCE = math.radians(4.0)
"""Two edges this close to anti-parallel (rad) can touch along their length."""

CONTACT_TOLERANCE = 0.004
"""Edges closer than this (m) touch: about one top-camera pixel of slack either side."""

STANDOFF = 0.003
"""How far (m) the placed edge is held off the target's: a piece comes down a little off its plan, and one
held closer catches the target's edge and turns as it lands (chosen on development layouts, seeds 100-129)."""

OVERLAP_WEIGHT = 1 / 0.004
"""Metres of contact one square metre of overlap costs: a 4 mm strip of overlap cancels its length in contact."""

CELL = 0.001
"""Raster cell (m) for the overlap area."""

JITTER = (-0.5, -0.25, 0.0, 0.25, 0.5)
"""Slides along the target edge, as shares of the free play between the two edges' lengths."""


@dataclass(frozen=True)
class Alignment:
    """One way to put the source against the target: turn it by `rotation` (rad, about its centroid), move its
    centroid to `centre`; `polygon` is the source as it would then lie."""

    source_edge: int
    target_edge: int
    anti_parallel: bool
    rotation: float
    centre: tuple[float, float]
    polygon: np.ndarray
    contact: float
    overlap: float

    @property
    def score(self) -> float:
        return self.contact - OVERLAP_WEIGHT * self.overlap


def rotate(polygon: np.ndarray, angle: float, about: tuple[float, float]) -> np.ndarray:
    """The polygon turned by `angle` (rad, counter-clockwise) about the point `about`."""
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(polygon, dtype=float) - about
    return np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], axis=1) + about


def contact_length(a: np.ndarray, b: np.ndarray, tolerance: float = CONTACT_TOLERANCE) -> float:
    """The length (m) along which the outlines of two counter-clockwise polygons touch: over every pair of
    edges that face each other (anti-parallel within `ANGLE_TOLERANCE`, closer than `tolerance`), the
    overlap of their projections onto one another."""
    total = 0.0
    for ea in edges(a):
        for eb in edges(b):
            if abs(wrap(ea.angle - eb.angle - math.pi)) > ANGLE_TOLERANCE:
                continue
            total += facing_overlap(ea, eb, tolerance)
    return total


def overlap_area(polygon: np.ndarray, others: Sequence[np.ndarray], cell: float = CELL) -> float:
    """The area (m^2) the polygon shares with the union of `others`, rasterised at `cell`."""
    import cv2

    p = np.asarray(polygon, dtype=float)
    low, high = p.min(axis=0) - 2 * cell, p.max(axis=0) + 2 * cell
    shape = tuple(int(v) for v in np.ceil((high - low) / cell)[::-1])  # rows: y, columns: x

    def raster(poly: np.ndarray) -> np.ndarray:
        image = np.zeros(shape, np.uint8)
        corners = np.round((np.asarray(poly, dtype=float) - low) / cell).astype(np.int32)
        cv2.fillPoly(image, [corners.reshape(-1, 1, 2)], 1)
        return image.astype(bool)

    mine = raster(p)
    theirs = np.zeros(shape, bool)
    for other in others:
        theirs |= raster(other)
    return float((mine & theirs).sum()) * cell * cell


def alignments(
    source: np.ndarray, target: np.ndarray, obstacles: Sequence[np.ndarray] = (), jitter: Sequence[float] = JITTER
) -> list[Alignment]:
    """Every candidate placement of the counter-clockwise polygon `source` against `target`, best score first
    (ties: the smaller turn). `obstacles` are the other pieces' polygons, which a placement must not cover."""
    centre = centroid(source)
    pieces = [np.asarray(target, dtype=float), *(np.asarray(o, dtype=float) for o in obstacles)]
    found = []
    for i, es in enumerate(edges(source)):
        for j, et in enumerate(edges(target)):
            normal, direction = np.asarray(et.outward), np.asarray(et.direction)
            for anti_parallel in (True, False):
                turn = wrap(et.angle + (math.pi if anti_parallel else 0.0) - es.angle)
                turned = rotate(source, turn, centre)
                moved_edge = edges(turned)[i]
                play = abs(et.length - moved_edge.length) / 2
                for share in jitter:
                    shift = (
                        np.asarray(et.midpoint) - np.asarray(moved_edge.midpoint)
                        + direction * share * play + normal * STANDOFF
                    )  # fmt: skip
                    placed = turned + shift
                    found.append(
                        Alignment(
                            i, j, anti_parallel, turn, (centre[0] + shift[0], centre[1] + shift[1]), placed,
                            contact_length(placed, target), overlap_area(placed, pieces),
                        )
                    )  # fmt: skip
    found.sort(key=lambda a: (-a.score, abs(a.rotation)))
    return found


def best_alignment(
    source: np.ndarray, target: np.ndarray, obstacles: Sequence[np.ndarray] = (), jitter: Sequence[float] = JITTER
) -> Alignment | None:
    """The highest-scoring placement, or None when no candidate makes contact without covering a piece."""
    found = alignments(source, target, obstacles, jitter)
    best = found[0] if found else None
    return best if best is not None and best.contact > 0 and best.score > 0 else None
