"""The seven classic tangram pieces, as polygons at their classic proportions (pure geometry).

Cut from one square of side `SIDE`: two large right isosceles triangles (hypotenuse = the side), one medium
(hypotenuse = half the diagonal), two small (hypotenuse = half the side), a square and a parallelogram (sides
half the side and a quarter of the diagonal, angles 45 and 135 degrees). Each polygon is counter-clockwise
and centred on its area centroid; together the seven tile the square (their areas sum to SIDE^2).
"""

from __future__ import annotations

import math

import numpy as np

SIDE = 0.2
"""The side (m) of the square the seven pieces tile."""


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
