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
