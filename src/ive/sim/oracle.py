"""Ground truth and the evaluation oracles: the scene graphs that exploration metrics are computed on.

An oracle reads ground-truth poses, extents and contacts, deliberately not the images the agent's
Scene Describer sees (the paper, Appendix A: the evaluation graph is independent of the agent, "a
heuristic based on ground-truth object positions, encoding relative distances and spatial
relationships"). It is never shown to the agent, and no agent reads its thresholds. This module is
pure Python over records; it knows nothing of PyBullet.

Every oracle shares one definition of support:

- ``<a, Stacked On, b>`` when a and b touch (a ground-truth contact: the simulator reports pairs whose
  surfaces are within `CONTACT_TOLERANCE` = 5 mm) and a is supported from below by b: a's lowest
  point is at least `Oracle.stack_min_lift` = 5 mm above b's lowest point and a's centre is above
  b's centre. An object inside a bowl or the pan is Stacked On it; two objects leaning side by side
  on the table are not.

and differs in how it quantizes the rest, on the horizontal (xy) gap between two objects'
axis-aligned extents and the direction of their larger centre offset (`ive.world.DIRECTIONS`, as the
images show it: "a To The Left Of b" has a to the left in both views, "a In Front Of b" nearer the
front camera). Pairs in one stack relate only by Stacked On. `ORACLES` names them:

=============  ===============================================================================
name           relations besides Stacked On
=============  ===============================================================================
``coarse``     ``Near`` when the gap is under 2 cm (the default; the paper's Stacked On / Near)
``near4``      ``Near`` under 4 cm
``near8``      ``Near`` under 8 cm (the action tools' placement offset)
``direction``  the direction (In Front Of, Behind, To The Left Of, To The Right Of) under 4 cm
``fine``       the direction and a distance class, ``(within 4 cm)``, ``(within 8 cm)`` or
               ``(within 16 cm)``: e.g. ``To The Left Of (within 8 cm)``; nothing beyond 16 cm
``direction8`` the direction under 8 cm (what runs recorded as ``fine`` before these oracles)
=============  ===============================================================================

The tangram's two (``tangram``: edge contacts with their sides, flush or offset; ``tangram-contact``: edge
contact only) are registered by `ive.sim.tangram` and apply only to scenes with tangram pieces
(`Oracle.applies_to`, `oracles_for`).

How the thresholds change the counts is measured in BENCHMARKS.md (`benchmarks/bench_explore.py`
prints unique graphs per method under every oracle); the default 2 cm was chosen, against the
random tool selector only, so that it finds about the paper's 72 unique graphs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from ive.registry import Registry
from ive.scene.graph import BEHIND, IN_FRONT_OF, NEAR, STACKED_ON, Relation, RelationVocabulary, SceneGraph
from ive.scene.graph import TO_THE_LEFT_OF as LEFT_OF
from ive.scene.graph import TO_THE_RIGHT_OF as RIGHT_OF
from ive.world import DIRECTIONS, ObjectPose

TABLE = "table"
CONTACT_TOLERANCE = 0.005
"""Surfaces closer than this (m) count as touching in the ground-truth contacts."""


@dataclass(frozen=True)
class Contact:
    """Two objects touching (or an object touching the table, `b` = ``"table"``), at a world point."""

    a: str
    b: str
    position: tuple[float, float, float]
    normal_on_b: tuple[float, float, float]


@dataclass(frozen=True)
class Oracle:
    """One evaluation oracle: how it quantizes a pair of objects that is not one stack (metres).

    Attributes:
        name: what configs, `ive runs evaluate --oracle` and comparison tables call it.
        near_gap: ``Near`` below this gap (None: no Near).
        direction_gap: a direction below this gap (None: no directions).
        distance_classes: with directions, the class boundaries appended to the direction's name.
        stack_min_lift: how far (m) a supported object's bottom is above its support's.
    """

    name: str
    near_gap: float | None = None
    direction_gap: float | None = None
    distance_classes: tuple[float, ...] = ()
    stack_min_lift: float = 0.005

    def __post_init__(self) -> None:
        if (self.near_gap is None) == (self.direction_gap is None):
            raise ValueError(f"oracle {self.name!r}: set exactly one of near_gap and direction_gap")
        if self.distance_classes and (self.direction_gap is None or self.direction_gap != self.distance_classes[-1]):
            raise ValueError(f"oracle {self.name!r}: distance classes need directions up to the last class")

    @property
    def description(self) -> str:
        """What it relates besides Stacked On, in one line: ``Near under 2 cm``."""
        if self.near_gap is not None:
            return f"Stacked On; Near under {self.near_gap * 100:g} cm"
        assert self.direction_gap is not None
        direction = f"Stacked On; the direction under {self.direction_gap * 100:g} cm"
        if not self.distance_classes:
            return direction
        return f"{direction}, with its distance class ({', '.join(f'{c * 100:g}' for c in self.distance_classes)} cm)"

    @property
    def vocabulary(self) -> RelationVocabulary:
        """The relation names this oracle's graphs use."""
        if self.near_gap is not None:
            return RelationVocabulary()
        if not self.distance_classes:
            return DIRECTION_RELATIONS
        names = [f"{d} {_class_label(c)}" for d in DIRECTIONS for c in self.distance_classes]
        return RelationVocabulary(names=(STACKED_ON, *names), symmetric=frozenset())

    def applies_to(self, objects: Iterable[str]) -> bool:
        """Whether this oracle is worth evaluating a scene of these objects under (a task's own oracle, say the
        tangram's, says no for other scenes); runs are evaluated under every oracle that applies."""
        return True

    def relation(self, a: str, pa: ObjectPose, b: str, pb: ObjectPose, touching: bool) -> Relation | None:
        """The relation between a and b, if any (at most one per pair)."""
        if touching and _supported_by(pa, pb, self.stack_min_lift):
            return Relation(a, STACKED_ON, b)
        if touching and _supported_by(pb, pa, self.stack_min_lift):
            return Relation(b, STACKED_ON, a)
        gap = _gap_xy(pa, pb)
        if self.near_gap is not None:
            return Relation(a, NEAR, b) if gap < self.near_gap else None
        assert self.direction_gap is not None
        if gap >= self.direction_gap:
            return None
        direction = _direction(pa, pb)
        if not self.distance_classes:
            return Relation(a, direction, b)
        limit = next(c for c in self.distance_classes if gap < c)
        return Relation(a, f"{direction} {_class_label(limit)}", b)


def _class_label(limit: float) -> str:
    return f"(within {limit * 100:g} cm)"


DIRECTION_RELATIONS = RelationVocabulary(
    names=(STACKED_ON, NEAR, IN_FRONT_OF, BEHIND, LEFT_OF, RIGHT_OF), symmetric=frozenset({NEAR})
)
"""Stacked On, Near and the four directions of the paper's action tools."""

FINE_RELATIONS = DIRECTION_RELATIONS
"""The vocabulary of the direction oracles (an older name)."""

ORACLES: Registry[Oracle] = Registry("oracle", lambda oracle: oracle.description)
"""The named oracles (see the module docstring); ``coarse`` is the default (`ive list oracles`)."""


def register_oracle(oracle: Oracle) -> Oracle:
    """Make `oracle` known by its name (`--oracle`, and every comparison's table of oracles); once per name."""
    return ORACLES.register(oracle.name, oracle, stacklevel=2)


for _oracle in (
    Oracle("coarse", near_gap=0.02),
    Oracle("near4", near_gap=0.04),
    Oracle("near8", near_gap=0.08),
    Oracle("direction", direction_gap=0.04),
    Oracle("fine", direction_gap=0.16, distance_classes=(0.04, 0.08, 0.16)),
    Oracle("direction8", direction_gap=0.08),
):
    ORACLES.register(_oracle.name, _oracle)

DEFAULT_ORACLE = "coarse"


def oracles_for(objects: Iterable[str]) -> list[str]:
    """The names of the oracles that apply to a scene of `objects`, in registration order."""
    names = list(objects)
    return [name for name, oracle in ORACLES.items() if oracle.applies_to(names)]


def oracle_named(name: str | Oracle) -> Oracle:
    """The oracle called `name` (an `Oracle` passes through); ValueError naming the known ones otherwise."""
    if isinstance(name, Oracle):
        return name
    try:
        return ORACLES[name]
    except KeyError:
        raise ValueError(f"unknown oracle {name!r}; expected one of {', '.join(ORACLES)}") from None


def evaluation_graph(
    poses: Mapping[str, ObjectPose], contacts: Iterable[Contact] = (), oracle: str | Oracle = DEFAULT_ORACLE
) -> SceneGraph:
    """The evaluation scene graph of a scene from ground truth under `oracle` (cost O(n^2) in objects)."""
    chosen = oracle_named(oracle)
    touching = {frozenset((c.a, c.b)) for c in contacts if TABLE not in (c.a, c.b)}
    names = sorted(poses)
    edges: list[Relation] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            edge = chosen.relation(a, poses[a], b, poses[b], frozenset((a, b)) in touching)
            if edge is not None:
                edges.append(edge)
    return SceneGraph(names, edges, chosen.vocabulary)


def evaluation_graphs(
    poses: Mapping[str, ObjectPose], contacts: Iterable[Contact] = (), oracles: Iterable[str] = ORACLES
) -> dict[str, SceneGraph]:
    """The evaluation graph under each of `oracles`, by name, from one set of poses and contacts."""
    contacts = list(contacts)
    return {name: evaluation_graph(poses, contacts, name) for name in oracles}


def _supported_by(top: ObjectPose, bottom: ObjectPose, min_lift: float) -> bool:
    lifted = top.extent_min[2] >= bottom.extent_min[2] + min_lift
    return lifted and top.position[2] > bottom.position[2]


def _direction(pa: ObjectPose, pb: ObjectPose) -> str:
    """a's direction from b along the axis of their larger centre offset (`ive.world.DIRECTIONS`)."""
    offset = (pa.position[0] - pb.position[0], pa.position[1] - pb.position[1])
    axis = 0 if abs(offset[0]) >= abs(offset[1]) else 1
    sign = 1 if offset[axis] > 0 else -1
    return _DIRECTION_OF[(axis, sign)]


_DIRECTION_OF = {way: relation for relation, way in DIRECTIONS.items()}


def _gap_xy(pa: ObjectPose, pb: ObjectPose) -> float:
    """Euclidean gap between the two extents' xy projections (0 where they overlap)."""
    dx, dy = (max(0.0, pa.extent_min[k] - pb.extent_max[k], pb.extent_min[k] - pa.extent_max[k]) for k in (0, 1))
    return math.hypot(dx, dy)
