"""Ground truth and the evaluation oracle: the scene graph that exploration metrics are computed on.

The oracle reads ground-truth poses, extents and contacts, deliberately not the images the agent's
Scene Describer sees (the paper, Appendix A: the evaluation graph is independent of the agent). It
is never shown to the agent. This module is pure Python over records; it knows nothing of PyBullet.

Definitions (default, ``level="coarse"``):

- ``<a, Stacked On, b>`` when a and b touch (a ground-truth contact: the simulator reports pairs whose
  surfaces are within `CONTACT_TOLERANCE` = 5 mm) and a is supported from below by b: a's lowest
  point is at least `stack_min_lift` = 5 mm above b's lowest point and a's centre is above b's
  centre. An object inside a bowl or the pan (floors 10 and 8 mm thick) is Stacked On it; two
  objects leaning side by side on the table are not.
- ``<a, Near, b>`` when the horizontal (xy) gap between their axis-aligned extents is below
  `near_gap` = 2 cm and neither is Stacked On the other. Only xy counts, as in the top view the
  agent's describer reads: objects of one tower are Near each other whatever their heights.

How coarse that is, measured with the random tool selector (``ive explore --agent random``, the
``vima5`` preset, 400 interactions, seeds 0 and 1; graphs recomputed from the same poses and
contacts): 134 and 132 unique graphs with `near_gap` = 4 cm, 75 and 77 with 2 cm, 41 and 42 with
1 cm, 18 and 20 from Stacked On alone (the fine level: 264 and 223). The paper's random tool
selector found about 72, so Near drives the count, and the default 2 cm is the setting that
reproduces the paper's figure (seeds 0-2 gave 72, 83 and 73 in a second measurement); it was
chosen against the random baseline only, before any agent was compared on it.

``level="fine"`` keeps Stacked On and replaces Near by a direction for every pair closer than
`fine_gap` = 8 cm (the paper's relation offset), from the larger centre offset, as the images show
it (`ive.world.DIRECTIONS`): "a To The Left Of b" has a to the left of b in both views (smaller y),
"a In Front Of b" has a nearer the front camera (larger x).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Literal

from ive.scene.graph import BEHIND, IN_FRONT_OF, NEAR, STACKED_ON, Relation, RelationVocabulary, SceneGraph
from ive.scene.graph import TO_THE_LEFT_OF as LEFT_OF
from ive.scene.graph import TO_THE_RIGHT_OF as RIGHT_OF
from ive.world import DIRECTIONS, ObjectPose

FINE_RELATIONS = RelationVocabulary(
    names=(STACKED_ON, NEAR, IN_FRONT_OF, BEHIND, LEFT_OF, RIGHT_OF), symmetric=frozenset({NEAR})
)
"""The fine level's vocabulary: Stacked On, Near and the four directions of the paper's action tools."""


@dataclass(frozen=True)
class Contact:
    """Two objects touching (or an object touching the table, `b` = ``"table"``), at a world point."""

    a: str
    b: str
    position: tuple[float, float, float]
    normal_on_b: tuple[float, float, float]


TABLE = "table"
CONTACT_TOLERANCE = 0.005
"""Surfaces closer than this (m) count as touching in the ground-truth contacts."""


ORACLE_LEVELS = ("coarse", "fine")
"""The oracle's relation sets: ``coarse`` (Stacked On, Near) and ``fine`` (Stacked On and directions)."""


@dataclass(frozen=True)
class OracleConfig:
    """Thresholds of the evaluation oracle (metres); see the module docstring for their meaning."""

    level: Literal["coarse", "fine"] = "coarse"
    near_gap: float = 0.02
    fine_gap: float = 0.08
    stack_min_lift: float = 0.005

    def __post_init__(self) -> None:
        if self.level not in ORACLE_LEVELS:
            raise ValueError(f"oracle level must be 'coarse' or 'fine', got {self.level!r}")


def evaluation_graph(
    poses: Mapping[str, ObjectPose], contacts: Iterable[Contact] = (), config: OracleConfig = OracleConfig()
) -> SceneGraph:
    """The evaluation scene graph of a scene from ground truth (cost O(n^2) in the number of objects)."""
    touching = {frozenset((c.a, c.b)) for c in contacts if TABLE not in (c.a, c.b)}
    names = sorted(poses)
    edges: list[Relation] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            edge = _relation(a, poses[a], b, poses[b], frozenset((a, b)) in touching, config)
            if edge is not None:
                edges.append(edge)
    vocabulary = FINE_RELATIONS if config.level == "fine" else RelationVocabulary()
    return SceneGraph(names, edges, vocabulary)


def _relation(a: str, pa: ObjectPose, b: str, pb: ObjectPose, touching: bool, config: OracleConfig) -> Relation | None:
    if touching and _supported_by(pa, pb, config):
        return Relation(a, STACKED_ON, b)
    if touching and _supported_by(pb, pa, config):
        return Relation(b, STACKED_ON, a)
    gap = _gap_xy(pa, pb)
    if config.level == "coarse":
        return Relation(a, NEAR, b) if gap < config.near_gap else None
    if gap >= config.fine_gap:
        return None
    return _direction(a, pa, b, pb)


def _supported_by(top: ObjectPose, bottom: ObjectPose, config: OracleConfig) -> bool:
    lifted = top.extent_min[2] >= bottom.extent_min[2] + config.stack_min_lift
    return lifted and top.position[2] > bottom.position[2]


def _direction(a: str, pa: ObjectPose, b: str, pb: ObjectPose) -> Relation:
    """a's direction from b along the axis of their larger centre offset (`ive.world.DIRECTIONS`)."""
    offset = (pa.position[0] - pb.position[0], pa.position[1] - pb.position[1])
    axis = 0 if abs(offset[0]) >= abs(offset[1]) else 1
    sign = 1 if offset[axis] > 0 else -1
    return Relation(a, _DIRECTION_OF[(axis, sign)], b)


_DIRECTION_OF = {way: relation for relation, way in DIRECTIONS.items()}


def _gap_xy(pa: ObjectPose, pb: ObjectPose) -> float:
    """Euclidean gap between the two extents' xy projections (0 where they overlap)."""
    dx, dy = (max(0.0, pa.extent_min[k] - pb.extent_max[k], pb.extent_min[k] - pa.extent_max[k]) for k in (0, 1))
    return math.hypot(dx, dy)
