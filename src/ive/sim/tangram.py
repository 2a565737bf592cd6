"""The tangram (the paper's second kind of scene): the seven classic pieces as thin coloured prisms, the
``tangram`` preset and its two evaluation oracles, registered through the seams a plugin uses
(`register_shape`, `register_preset`, `register_oracle`). The ground-truth outlines here (`piece_polygon`,
`facing_edges`) are for evaluation only: no agent reads them (the edge-alignment tool, `ive.tools.align`,
plans from masks).

Cut from one square of side `SIDE`: two large right isosceles triangles (hypotenuse = the side), one medium
(hypotenuse = half the diagonal), two small (hypotenuse = half the side), a square and a parallelogram (sides
half the side and a quarter of the diagonal, angles 45 and 135 degrees). Each polygon is counter-clockwise
and centred on its area centroid; together the seven tile the square (their areas sum to SIDE^2). The prisms
are `HEIGHT` thick; the preset's layouts are seeded like every scene's, each piece at a random yaw.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from ive.scene.graph import NEAR, STACKED_ON, Relation, RelationVocabulary
from ive.world import ObjectPose

from .oracle import Oracle, register_oracle
from .scene import ObjectSpec, register_preset
from .shapes import Piece, flat_prism, register_shape, shape_geometry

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

TANGRAM_KINDS = tuple(dict.fromkeys(TANGRAM_SET))
"""The five kinds of piece, each once."""

TANGRAM_COLOURS = ("red", "blue", "green", "yellow", "orange", "purple", "cyan")
"""The colour of each piece of `TANGRAM_SET`, in order (so the two large and the two small triangles differ)."""


def _prism_of(polygon: np.ndarray) -> Callable[[], list[Piece]]:
    return lambda: [flat_prism(polygon, HEIGHT)]


def _register() -> None:
    for kind, polygon in tangram_polygons().items():
        register_shape(kind, _prism_of(polygon), f"tangram piece, {HEIGHT * 100:g} cm thick", flat=True)
    objects = [ObjectSpec(kind, colour) for kind, colour in zip(TANGRAM_SET, TANGRAM_COLOURS, strict=True)]
    register_preset(
        "tangram",
        objects,
        f"the seven tangram pieces of a {SIDE * 100:g} cm square (tools align, grid, arrange; oracle tangram)",
        tools=("align", "grid", "arrange"),  # flat pieces: no stacking, which tips a thin piece onto its edge
        vocabulary="tangram",
        oracle="tangram",
    )
    register_oracle(TangramOracle("tangram"))
    register_oracle(TangramOracle("tangram-contact", sides=False))


# --- ground truth, for evaluation only ------------------------------------------------------------------------


def piece_polygon(kind: str, position: tuple[float, float, float], orientation: tuple[float, ...]) -> np.ndarray:
    """A piece's outline on the table from its ground-truth pose (what an evaluation measures; no agent reads
    it): its polygon in the body frame (centred on its bounding box) turned by the pose's yaw and moved."""
    body = shape_geometry(kind).pieces[0].bottom[:, :2]  # as the simulator built it (`register_shape` centres it)
    x, y, z, w = orientation
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    c, s = math.cos(yaw), math.sin(yaw)
    return body @ np.array([[c, s], [-s, c]]) + np.asarray(position[:2])


@dataclass(frozen=True)
class FacingEdges:
    """The pair of edges along which two pieces lie closest: `first` of piece a, `second` of piece b (indices
    into their polygons), the share of the shorter edge within the gap, and the median gap (m) along it."""

    first: int
    second: int
    share: float
    gap: float


def facing_edges(a: np.ndarray, b: np.ndarray, gap: float = 0.005, samples: int = 50) -> FacingEdges | None:
    """Over the pairs of edges of two pieces that face each other (anti-parallel within 10 degrees), the one
    whose shorter edge lies within `gap` (m) of the other, beside it, along the largest share; None when no
    point of any pair does."""
    best: FacingEdges | None = None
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
            length = float(np.linalg.norm(t - r))
            unit = (t - r) / length
            offsets = p + np.linspace(0.0, 1.0, samples)[:, None] * (q - p) - r
            beside = (offsets @ unit >= 0) & (offsets @ unit <= length)
            gaps = np.abs(offsets @ np.array([-unit[1], unit[0]]))
            share = float((beside & (gaps < gap)).mean())
            if share > 0 and (best is None or share > best.share):
                best = FacingEdges(i, j, share, float(np.median(gaps[beside])))
    return best


def flush_contact(a: np.ndarray, b: np.ndarray, gap: float = 0.005) -> tuple[float, float]:
    """How flush two pieces lie: the largest share of the shorter of two facing edges within `gap` (m) of the
    other (`facing_edges`), and the median gap along it (0 and inf when no edges face each other)."""
    facing = facing_edges(a, b, gap)
    return (facing.share, facing.gap) if facing is not None else (0.0, math.inf)


# --- the tangram's evaluation oracles --------------------------------------------------------------------------

EDGE_CONTACT = "Edge Contact"
SIDES = ("Long", "Short")
FITS = ("Flush", "Offset")


def piece_kind(name: str) -> str | None:
    """The tangram kind an object's name ends with (``"red large triangle"`` -> ``"large triangle"``), or None."""
    return next((kind for kind in TANGRAM_KINDS if name == kind or name.endswith(" " + kind)), None)


def side_name(polygon: np.ndarray, edge: int) -> str:
    """``Long`` for a piece's longest sides (a triangle's hypotenuse, the parallelogram's long pair), else
    ``Short`` (every side of the square)."""
    lengths = np.linalg.norm(np.roll(polygon, -1, axis=0) - polygon, axis=1)
    longest = lengths.max()
    return "Long" if lengths[edge] > longest - 1e-6 and lengths.min() < longest - 1e-3 else "Short"


@dataclass(frozen=True)
class TangramOracle(Oracle):
    """Stacked On, and for two tangram pieces lying side by side an edge contact: facing edges within
    `contact_gap` of each other along `contact_share` of the shorter edge. With `sides`, the contact names
    each piece's side (``Long`` or ``Short``) and whether an end of one edge meets an end of the other within
    `corner_gap` (``Flush``) or neither does (``Offset``): ``Long-Short Flush Contact``. Pairs that are not
    two pieces relate as the `near_gap` oracle's. Computed from ground-truth poses, never from images."""

    near_gap: float | None = 0.02
    sides: bool = True
    contact_gap: float = 0.005
    contact_share: float = 0.5
    corner_gap: float = 0.01

    @property
    def description(self) -> str:
        kinds = "its sides (long, short) and flush or offset" if self.sides else "contact only"
        return f"Stacked On; tangram edge contact under {self.contact_gap * 1000:g} mm, {kinds}"

    @property
    def vocabulary(self) -> RelationVocabulary:
        if not self.sides:
            return RelationVocabulary((STACKED_ON, NEAR, EDGE_CONTACT), frozenset({NEAR, EDGE_CONTACT}))
        names = [f"{a}-{b} {fit} Contact" for a in SIDES for b in SIDES for fit in FITS]
        symmetric = {f"{side}-{side} {fit} Contact" for side in SIDES for fit in FITS}
        return RelationVocabulary((STACKED_ON, NEAR, *names), frozenset({NEAR, *symmetric}))

    def applies_to(self, objects: Iterable[str]) -> bool:
        return any(piece_kind(name) is not None for name in objects)

    def relation(self, a: str, pa: ObjectPose, b: str, pb: ObjectPose, touching: bool) -> Relation | None:
        kind_a, kind_b = piece_kind(a), piece_kind(b)
        base = super().relation(a, pa, b, pb, touching)
        if kind_a is None or kind_b is None or (base is not None and base.relation == STACKED_ON):
            return base
        polygon_a = piece_polygon(kind_a, pa.position, pa.orientation)
        polygon_b = piece_polygon(kind_b, pb.position, pb.orientation)
        facing = facing_edges(polygon_a, polygon_b, self.contact_gap)
        if facing is None or facing.share < self.contact_share:
            return None
        if not self.sides:
            return Relation(a, EDGE_CONTACT, b)
        ends_a = polygon_a[[facing.first, (facing.first + 1) % len(polygon_a)]]
        ends_b = polygon_b[[facing.second, (facing.second + 1) % len(polygon_b)]]
        meets = min(math.dist(p, q) for p in ends_a for q in ends_b) < self.corner_gap
        sides = f"{side_name(polygon_a, facing.first)}-{side_name(polygon_b, facing.second)}"
        return Relation(a, f"{sides} {FITS[0] if meets else FITS[1]} Contact", b)


_register()
