"""The tangram (the paper's second kind of scene): the seven classic pieces as thin coloured prisms, and the
``tangram`` preset, registered through the seams a plugin uses (`register_shape`, `register_preset`).

Cut from one square of side `SIDE`: two large right isosceles triangles (hypotenuse = the side), one medium
(hypotenuse = half the diagonal), two small (hypotenuse = half the side), a square and a parallelogram (sides
half the side and a quarter of the diagonal, angles 45 and 135 degrees). Each polygon is counter-clockwise
and centred on its area centroid; together the seven tile the square (their areas sum to SIDE^2). The prisms
are `HEIGHT` thick; the preset's layouts are seeded like every scene's, each piece at a random yaw.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .scene import ObjectSpec, register_preset
from .shapes import Piece, flat_prism, register_shape

SIDE = 0.2
"""The side (m) of the square the seven pieces tile."""

HEIGHT = 0.015
"""The pieces' thickness (m)."""


def _centred(corners: list[tuple[float, float]]) -> np.ndarray:
    """The corners less their mean: the area centroid of a triangle or a parallelogram (every piece here)."""
    p = np.asarray(corners, dtype=float)
    return p - p.mean(axis=0)


def _right_triangle(leg: float) -> np.ndarray:
    return _centred([(0.0, 0.0), (leg, 0.0), (0.0, leg)])


def tangram_polygons(side: float = SIDE) -> dict[str, np.ndarray]:
    """The seven pieces by kind: ``large triangle`` (two of them in a set), ``medium triangle``, ``small
    triangle`` (two), ``square``, ``parallelogram``; each (k, 2) in metres, counter-clockwise, centred."""
    diagonal = side * math.sqrt(2)
    quarter = diagonal / 4  # the square's side, the small triangle's leg
    return {
        "large triangle": _right_triangle(side / math.sqrt(2)),
        "medium triangle": _right_triangle(side / 2),
        "small triangle": _right_triangle(quarter),
        "square": _centred([(0.0, 0.0), (quarter, 0.0), (quarter, quarter), (0.0, quarter)]),
        "parallelogram": _centred([(0.0, 0.0), (side / 2, 0.0), (side / 2 + side / 4, side / 4), (side / 4, side / 4)]),
    }


TANGRAM_SET = (
    "large triangle", "large triangle", "medium triangle", "small triangle", "small triangle", "square",
    "parallelogram",
)  # fmt: skip
"""The kinds of the seven pieces of one set."""

TANGRAM_COLOURS = ("red", "blue", "green", "yellow", "orange", "purple", "cyan")
"""The colour of each piece of `TANGRAM_SET`, in order (so the two large and the two small triangles differ)."""


def _prism_of(polygon: np.ndarray) -> Callable[[], list[Piece]]:
    return lambda: [flat_prism(polygon, HEIGHT)]


def _register() -> None:
    for kind, polygon in tangram_polygons().items():
        register_shape(kind, _prism_of(polygon), f"tangram piece, {HEIGHT * 100:g} cm thick")
    objects = [ObjectSpec(kind, colour) for kind, colour in zip(TANGRAM_SET, TANGRAM_COLOURS, strict=True)]
    register_preset("tangram", objects, f"the seven tangram pieces of a {SIDE * 100:g} cm square")


_register()


# --- ground truth, for evaluation only ------------------------------------------------------------------------


def piece_polygon(kind: str, position: tuple[float, float, float], orientation: tuple[float, ...]) -> np.ndarray:
    """A piece's outline on the table from its ground-truth pose (what an evaluation measures; no agent reads
    it): its polygon in the body frame (centred on its bounding box) turned by the pose's yaw and moved."""
    polygon = tangram_polygons()[kind]
    body = polygon - (polygon.max(axis=0) + polygon.min(axis=0)) / 2
    x, y, z, w = orientation
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    c, s = math.cos(yaw), math.sin(yaw)
    return body @ np.array([[c, s], [-s, c]]) + np.asarray(position[:2])


def flush_contact(a: np.ndarray, b: np.ndarray, gap: float = 0.005, samples: int = 50) -> tuple[float, float]:
    """How flush two pieces lie: over their pairs of facing edges (anti-parallel within 10 degrees), the largest
    share of the shorter edge of a pair that lies within `gap` (m) of the other edge, beside it; and the median
    gap (m) along that share's pair (inf when no edges face each other)."""
    best_share, best_gap = 0.0, math.inf
    corners_a, corners_b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    for i in range(len(corners_a)):
        pa, qa = corners_a[i], corners_a[(i + 1) % len(corners_a)]
        for j in range(len(corners_b)):
            pb, qb = corners_b[j], corners_b[(j + 1) % len(corners_b)]
            da, db = qa - pa, qb - pb
            cosine = float(np.dot(da, db) / (np.linalg.norm(da) * np.linalg.norm(db)))
            if cosine > -math.cos(math.radians(10)):
                continue
            (p, q), (r, t) = ((pa, qa), (pb, qb)) if np.linalg.norm(da) <= np.linalg.norm(db) else ((pb, qb), (pa, qa))
            along = t - r
            length = float(np.linalg.norm(along))
            unit = along / length
            points = p + np.linspace(0.0, 1.0, samples)[:, None] * (q - p)
            offsets = points - r
            beside = (offsets @ unit >= 0) & (offsets @ unit <= length)
            gaps = np.abs(offsets @ np.array([-unit[1], unit[0]]))
            share = float((beside & (gaps < gap)).mean())
            if share > best_share:
                best_share, best_gap = share, float(np.median(gaps[beside])) if beside.any() else math.inf
    return best_share, best_gap
