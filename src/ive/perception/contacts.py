"""The agent's edge contacts between flat pieces (its tangram vocabulary), measured on their top-view outlines.

Two pieces are in edge contact when an edge of one faces an edge of the other: anti-parallel within
`ANGLE_TOLERANCE`, the shorter edge's ends within `TOLERANCE` of the longer one's line, and running along it
for at least `MIN_SHARE` of its length. The contact's kind names each piece's side, ``long`` (one of the
piece's longest sides, where those are clearly longer than its shortest: a triangle's hypotenuse, the
parallelogram's long pair) or ``short``, and its fit: ``flush`` when an end of one edge meets an end of the
other within `CORNER_SHARE` of the shorter edge's length, else ``offset``; e.g. ``long-short flush``.

The agent's own measure, from masks and depth (`ive.perception.polygons.outline`), with thresholds set in the
camera's pixels and the pieces' own lengths; the tangram's evaluation oracle (`ive.sim.tangram`) measures the
ground-truth polygons by a procedure and thresholds of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ive.perception.polygons import Edge, edges, facing_overlap, wrap

ANGLE_TOLERANCE = math.radians(6.0)
"""Edges this close to anti-parallel (rad) can be in contact: perceived sides are fitted lines, a few degrees off."""

TOLERANCE = 0.006
"""How far (m) the shorter edge's ends may lie off the longer edge's line: a pixel and a half of the top camera."""

MIN_SHARE = 0.4
"""The share of the shorter edge that must run along the other for a contact."""

LONG_RATIO = 1.2
"""A piece's sides within this factor of its longest are ``long``, if its shortest is shorter than that."""

CORNER_SHARE = 0.15
"""Ends of the two edges closer than this share of the shorter edge meet: the contact is ``flush``."""

ARTEFACT_SHARE = 0.25
"""Sides shorter than this share of a piece's longest are corner artefacts of the outline, not sides."""

SIDES = ("long", "short")
FITS = ("flush", "offset")
CONTACT_KINDS = tuple(f"{a}-{b} {fit}" for a in SIDES for b in SIDES for fit in FITS)
"""Every kind of contact: the first piece's side, the second's, and the fit."""


@dataclass(frozen=True)
class EdgeContact:
    """How two pieces touch: the side of each (``long``/``short``), whether the edges' ends meet, and along
    how much (m)."""

    first_side: str
    second_side: str
    flush: bool
    length: float

    @property
    def kind(self) -> str:
        """E.g. ``long-short flush`` (one of `CONTACT_KINDS`)."""
        return f"{self.first_side}-{self.second_side} {FITS[0] if self.flush else FITS[1]}"


def side_kinds(polygon: np.ndarray) -> list[str]:
    """``long`` or ``short`` for each side of a polygon (`LONG_RATIO`; sides under `ARTEFACT_SHARE` of the
    longest are left out of its shortest)."""
    lengths = [edge.length for edge in edges(polygon)]
    longest = max(lengths)
    sides = [length for length in lengths if length >= ARTEFACT_SHARE * longest]
    if longest < LONG_RATIO * min(sides):
        return [SIDES[1]] * len(lengths)
    return [SIDES[0] if length * LONG_RATIO >= longest else SIDES[1] for length in lengths]


def edge_contact(first: np.ndarray, second: np.ndarray) -> EdgeContact | None:
    """The contact between two counter-clockwise outlines (m), along their longest facing pair, or None."""
    best: tuple[float, int, int, bool] | None = None
    first_edges, second_edges = edges(first), edges(second)
    for i, ea in enumerate(first_edges):
        for j, eb in enumerate(second_edges):
            if abs(wrap(ea.angle - eb.angle - math.pi)) > ANGLE_TOLERANCE:
                continue
            shorter, longer = (ea, eb) if ea.length <= eb.length else (eb, ea)
            along = facing_overlap(shorter, longer, TOLERANCE)
            if along >= MIN_SHARE * shorter.length and (best is None or along > best[0]):
                best = (along, i, j, _ends_meet(ea, eb))
    if best is None:
        return None
    along, i, j, flush = best
    return EdgeContact(side_kinds(first)[i], side_kinds(second)[j], flush, along)


def _ends_meet(ea: Edge, eb: Edge) -> bool:
    reach = CORNER_SHARE * min(ea.length, eb.length)
    return min(math.dist(p, q) for p in (ea.start, ea.end) for q in (eb.start, eb.end)) < reach
