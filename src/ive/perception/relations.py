"""The agent's own scene relations from perception: Stacked On and Near, measured in the top RGB-D view.

This is what a symbolic Scene Describer can call instead of (or to check) a VLM. It sees only the
observation (depth, masks, camera model) and is deliberately a different procedure from the
simulator's evaluation oracle (`ive.sim.oracle`, which reads ground-truth poses and contacts): the
two can disagree, as the paper's describer and evaluator can. It knows nothing of simulators.

Definitions (top view; thresholds in metres):

- ``<a, Stacked On, b>``: the footprints (visible masks, convex-filled) of a and b share at least
  `STACK_MIN_OVERLAP` of the smaller one (so a ring over a small object counts: the object shows
  through the hole), and a sits above b where they meet: a's median
  height exceeds the median height of b's pixels bordering a (within `BORDER_PIXELS`) by
  `STACK_MIN_LIFT`. This holds for a block on a block and for an object inside a bowl, and not for
  an object beside a taller one. With several candidate supports, a rests on the highest one.
- ``<a, Near, b>``: the xy gap between their footprints' bounding boxes is under `NEAR_FRACTION` of
  the smaller object's radius (half its larger side), and neither is Stacked On the other. The agent's
  own measure, relative to the objects' size; the evaluation oracles use fixed distances of their own.
- An object not seen from the top (fully covered) gets no edges: perception cannot say where it is.

`detailed_relations_from` describes the same view in the agent's finer vocabulary: for each pair not
in one stack, the direction of the alphabetically first object from the other (`ive.world.DIRECTIONS`,
as the images show it) and a distance class, the gap relative to the smaller object's radius
(`DISTANCE_CLASSES`: touching, close, apart; nothing beyond), e.g. ``<blue ring, To The Left Of
(close), red round>``. `project` reads a detailed graph at a coarser resolution (`RESOLUTIONS`):
stacks alone, Near at each class, directions without classes.

`contact_relations_from` is the tangram's vocabulary (`CONTACT_RELATIONS`), the relations of that task:
Stacked On as `relations_from` sees it, and for each pair it sees Near whose outlines meet edge to edge
(`ive.perception.contacts`), an edge contact of its kind, e.g. ``<blue square, Edge Contact (short-long
flush), red large triangle>``; pieces that merely lie close have no relation. It projects
(`CONTACT_RESOLUTIONS`) to stacks and to the pairs in contact without their kinds.

The agent's vocabularies are registered by name (`VOCABULARIES`, `register_vocabulary`, ``ive list
vocabularies``): ``objects`` (the detailed one, the default) and ``tangram``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ive.perception.contacts import CONTACT_KINDS, edge_contact
from ive.perception.geometry import ObjectGeometry, Perception, perceive
from ive.perception.masks import dilate
from ive.perception.polygons import outline
from ive.registry import Registry
from ive.scene.graph import DEFAULT_RELATIONS, NEAR, STACKED_ON, Relation, RelationVocabulary, SceneGraph
from ive.world import DEFAULT_WORKSPACE, DIRECTIONS, Observation, Workspace

STACK_MIN_OVERLAP = 0.1
"""Share of the smaller footprint that the two footprints must share for a to be on b."""

STACK_MIN_LIFT = 0.005
"""How far (m) a's median height must exceed b's surface around a."""

BORDER_PIXELS = 2
"""Width (pixels) of the band around a in which b's supporting surface is measured."""

MIN_BORDER_PIXELS = 3
"""Fewest b pixels in that band to count as evidence of b's surface."""

NEAR_FRACTION = 0.3
"""Two footprints are Near when their bounding boxes' gap is under this fraction of the smaller radius."""

DISTANCE_CLASSES: tuple[tuple[str, float], ...] = (("touching", NEAR_FRACTION), ("close", 1.0), ("apart", 2.5))
"""The agent's distance classes: (name, largest gap as a fraction of the smaller object's radius)."""

DETAILED_RELATIONS = RelationVocabulary(
    names=(STACKED_ON, NEAR, *DIRECTIONS, *(f"{d} ({c})" for d in DIRECTIONS for c, _ in DISTANCE_CLASSES)),
    symmetric=frozenset({NEAR}),
)
"""The agent's vocabulary at every resolution: Stacked On, Near, the directions, and each direction with a
distance class."""

RESOLUTIONS = ("stacks", "touching", "close", "apart", "direction", "detail")
"""How finely `project` reads a detailed graph: Stacked On only; Near up to each distance class; the
direction of touching or close pairs without their class; everything."""

EDGE_CONTACT = "Edge Contact"
"""Two pieces in edge contact, of a kind not given (a contact graph read without kinds, or imagined)."""

CONTACT_RELATIONS = RelationVocabulary(
    names=(STACKED_ON, NEAR, EDGE_CONTACT, *(f"{EDGE_CONTACT} ({kind})" for kind in CONTACT_KINDS)),
    symmetric=frozenset({NEAR, EDGE_CONTACT}),
)
"""The tangram's vocabulary: Stacked On, and edge contact with its kind (or, read coarser or imagined,
without); Near too, which its describer does not write but the paper's graphs (a model's) hold."""

TANGRAM_MODEL_RELATIONS = RelationVocabulary(names=(STACKED_ON, EDGE_CONTACT), symmetric=frozenset({EDGE_CONTACT}))
"""The tangram's relations as a model reads and writes them (the prompts define them): Stacked On and Edge
Contact, without kinds."""

CONTACT_RESOLUTIONS = ("stacks", "contact", "detail")
"""How finely `project` reads a contact graph: Stacked On only; the pairs in edge contact, without kinds;
everything."""


def resolutions_of(graph: SceneGraph) -> tuple[str, ...]:
    """The resolutions `project` reads `graph` at: `CONTACT_RESOLUTIONS` for a contact graph, else `RESOLUTIONS`."""
    return CONTACT_RESOLUTIONS if graph.relations is CONTACT_RELATIONS else RESOLUTIONS


def describe_relations(
    observation: Observation, objects: Iterable[str] | None = None, workspace: Workspace = DEFAULT_WORKSPACE
) -> SceneGraph:
    """The scene graph of Stacked On and Near relations perception sees (nodes: `objects`, default all)."""
    names = sorted(observation.objects if objects is None else objects)
    perception = perceive(observation, workspace)
    return relations_from(perception, names)


def relations_from(perception: Perception, names: Iterable[str]) -> SceneGraph:
    """`describe_relations` on an already measured view."""
    names = sorted(names)
    seen = [perception.objects[n] for n in names if n in perception.objects and perception.objects[n].visible]
    supports = {a.name: support_of(a, seen, perception) for a in seen}
    edges = [Relation(a, STACKED_ON, b) for a, b in supports.items() if b is not None]
    stacked = {frozenset(e[::2]) for e in edges}
    for i, a in enumerate(seen):
        for b in seen[i + 1 :]:
            if frozenset((a.name, b.name)) not in stacked and gap_class(a, b) == DISTANCE_CLASSES[0][0]:
                edges.append(Relation(a.name, NEAR, b.name))
    return SceneGraph(names, _drop_cycles(edges))


def detailed_relations_from(perception: Perception, names: Iterable[str]) -> SceneGraph:
    """The view in the agent's detailed vocabulary (`DETAILED_RELATIONS`; see the module docstring)."""
    names = sorted(names)
    seen = [perception.objects[n] for n in names if n in perception.objects and perception.objects[n].visible]
    supports = {a.name: support_of(a, seen, perception) for a in seen}
    edges = _drop_cycles([Relation(a, STACKED_ON, b) for a, b in supports.items() if b is not None])
    stacked = {frozenset(e[::2]) for e in edges}
    for i, a in enumerate(seen):  # `seen` is sorted by name: a is the pair's first object
        for b in seen[i + 1 :]:
            distance = gap_class(a, b)
            if frozenset((a.name, b.name)) not in stacked and distance is not None:
                direction = direction_of(a.mask_midpoint, b.mask_midpoint)
                edges.append(Relation(a.name, f"{direction} ({distance})", b.name))
    return SceneGraph(names, edges, DETAILED_RELATIONS)


def contact_relations_from(perception: Perception, names: Iterable[str]) -> SceneGraph:
    """The view in the tangram's vocabulary (`CONTACT_RELATIONS`; see the module docstring). A piece seen
    lifted (`perched_on`) is Stacked On the piece it rests on, however little of it lies over that one."""
    plain = relations_from(perception, names)
    stacked = {e.subject: e.object for e in plain.edges if e.relation == STACKED_ON}
    for name in plain.nodes:
        support = None if name in stacked else perched_on(name, perception, plain.nodes)
        if support is not None and stacked.get(support) != name:
            stacked[name] = support
    edges = [Relation(top, STACKED_ON, below) for top, below in stacked.items()]
    pairs = {frozenset(pair) for pair in stacked.items()}
    outlines: dict[str, np.ndarray | None] = {}
    for edge in plain.edges:
        if edge.relation != NEAR or frozenset((edge.subject, edge.object)) in pairs:
            continue
        kind = _contact_kind(edge.subject, edge.object, perception, outlines)
        if kind is not None:
            edges.append(Relation(edge.subject, f"{EDGE_CONTACT} ({kind})", edge.object))
    return SceneGraph(plain.nodes, edges, CONTACT_RELATIONS)


LIFTED = 1.6
"""A flat piece whose top is this many times the set's thickness above the table lies on something."""


def perched_on(name: str, perception: Perception, names: Iterable[str]) -> str | None:
    """The piece a flat piece rests on where it lies only a little over it (so `support_of`'s footprint overlap
    does not see it): its top is `LIFTED` times the pieces' thickness (the lowest top of the set, which lies on
    the table) above the table, and a neighbour's surface around it is at least `STACK_MIN_LIFT` below it; the
    highest such neighbour (`support_of`'s search without its overlap). None for a piece flat on the table."""
    seen = [perception.objects[n] for n in names if n in perception.objects and perception.objects[n].visible]
    piece = perception.objects.get(name)
    if piece is None or not piece.visible or len(seen) < 2:
        return None
    table = perception.workspace.table_z
    thickness = min(g.top_height for g in seen) - table
    if thickness <= 0 or piece.top_height - table < LIFTED * thickness:
        return None
    return _highest_below(piece, piece.top_height, seen, perception, min_overlap=0.0)


def _contact_kind(a: str, b: str, perception: Perception, outlines: dict[str, np.ndarray | None]) -> str | None:
    """The kind of the edge contact between two objects' outlines (each measured once), or None."""
    for name in (a, b):
        if name not in outlines:
            geometry = perception.objects[name]
            outlines[name] = outline(geometry.mask, perception.points, perception.pixel_pitch)
    first, second = outlines[a], outlines[b]
    contact = edge_contact(first, second) if first is not None and second is not None else None
    return contact.kind if contact is not None else None


@dataclass(frozen=True)
class AgentVocabulary:
    """One of the agent's own relation vocabularies: its relations, how perception describes a view in it
    (``describe(perception, names)``), one line on what it says, and the coarser relations a model is asked
    for and shown instead (`model_relations`: a graph of it read at `model_resolution`, `model_graph`)."""

    relations: RelationVocabulary
    describe: Callable[[Perception, Sequence[str]], SceneGraph]
    description: str
    model_relations: RelationVocabulary = DEFAULT_RELATIONS
    model_resolution: str = "touching"


VOCABULARIES: Registry[AgentVocabulary] = Registry("vocabulary", lambda vocabulary: vocabulary.description)
"""The agent's vocabularies by name (`ive list vocabularies`; a run's ``vocabulary``): more join with
`register_vocabulary`."""


def register_vocabulary(
    name: str,
    relations: RelationVocabulary,
    describe: Callable[[Perception, Sequence[str]], SceneGraph],
    description: str,
    *,
    model_relations: RelationVocabulary = DEFAULT_RELATIONS,
    model_resolution: str = "touching",
) -> AgentVocabulary:
    """Make a vocabulary of the agent's known by name: `describe` returns graphs over `relations`; a model is
    asked for `model_relations`, and shown the agent's graphs read at `model_resolution` (`AgentVocabulary`)."""
    vocabulary = AgentVocabulary(relations, describe, description, model_relations, model_resolution)
    return VOCABULARIES.register(name, vocabulary, stacklevel=2)


def vocabulary_of(graph: SceneGraph) -> AgentVocabulary | None:
    """The registered vocabulary `graph` is in, or None (a model's graph, the paper's Stacked On / Near)."""
    return next((v for v in VOCABULARIES.values() if graph.relations is v.relations), None)


def is_agent_graph(graph: SceneGraph) -> bool:
    """Whether `graph` is in one of the agent's registered vocabularies (not the paper's Stacked On / Near)."""
    return vocabulary_of(graph) is not None


def model_graph(graph: SceneGraph) -> SceneGraph:
    """`graph` as a model is shown it: an agent's graph read at its vocabulary's `model_resolution`, in its
    `model_relations` (the objects' vocabulary: Stacked On, and Near for touching pairs; the tangram's: Stacked
    On and Edge Contact); any other graph as it is."""
    vocabulary = vocabulary_of(graph)
    if vocabulary is None:
        return graph
    return SceneGraph(graph.nodes, projected_edges(graph, vocabulary.model_resolution), vocabulary.model_relations)


register_vocabulary(
    "objects",
    DETAILED_RELATIONS,
    detailed_relations_from,
    "Stacked On; each pair's direction and distance class, relative to the objects' size",
)
register_vocabulary(
    "tangram",
    CONTACT_RELATIONS,
    contact_relations_from,
    "Stacked On; pieces touching edge to edge, with their sides (long, short), flush or offset",
    model_relations=TANGRAM_MODEL_RELATIONS,
    model_resolution="contact",
)


def gap_class(a: ObjectGeometry, b: ObjectGeometry) -> str | None:
    """The distance class of two footprints' gap (`DISTANCE_CLASSES`), or None beyond the last."""
    return distance_class(bbox_gap(a, b), min(a.radius, b.radius))


def distance_class(gap: float, smaller_radius: float) -> str | None:
    """The class of a gap (m) between objects whose smaller radius is `smaller_radius` (m)."""
    for name, fraction in DISTANCE_CLASSES:
        if gap < fraction * smaller_radius:
            return name
    return None


def direction_of(a: tuple[float, float], b: tuple[float, float]) -> str:
    """The direction of point a from point b along their larger offset (`ive.world.DIRECTIONS`)."""
    offset = (a[0] - b[0], a[1] - b[1])
    axis = 0 if abs(offset[0]) >= abs(offset[1]) else 1
    sign = 1 if offset[axis] > 0 else -1
    return _DIRECTION_OF[(axis, sign)]


_DIRECTION_OF = {way: relation for relation, way in DIRECTIONS.items()}


def project(graph: SceneGraph, resolution: str) -> SceneGraph:
    """A detailed graph read at a coarser `resolution` (one of `RESOLUTIONS`; `detail` returns it as is).

    Graphs without detailed relations (Stacked On and Near only) project as their Near is "touching".
    """
    if resolution == "detail":
        return graph
    relations = CONTACT_RELATIONS if graph.relations is CONTACT_RELATIONS else DETAILED_RELATIONS
    return SceneGraph(graph.nodes, projected_edges(graph, resolution), relations)


def projected_edges(graph: SceneGraph, resolution: str) -> tuple[Relation, ...]:
    """The edges of `project(graph, resolution)`, sorted: a cheap hashable key of the projection (the nodes
    stay those of `graph`)."""
    if resolution == "detail":
        return graph.edges
    return projections(graph)[resolution]


def projections(graph: SceneGraph) -> dict[str, tuple[Relation, ...]]:
    """`projected_edges(graph, r)` for every resolution r of `resolutions_of(graph)`, read in one pass over the
    edges."""
    kept: dict[str, list[Relation]] = {resolution: [] for resolution in resolutions_of(graph)[:-1]}
    for edge in graph.edges:
        for resolution, relation in _read_as(edge.relation):
            if resolution not in kept:
                continue
            if relation == edge.relation:
                kept[resolution].append(edge)
            elif relation == EDGE_CONTACT:  # symmetric: its objects in sorted order, as a graph stores them
                first, second = sorted((edge.subject, edge.object))
                kept[resolution].append(Relation(first, relation, second))
            else:
                kept[resolution].append(Relation(edge.subject, relation, edge.object))
    found = {resolution: tuple(sorted(edges)) for resolution, edges in kept.items()}
    found["detail"] = graph.edges
    return found


_CLASS_RANK = {name: rank for rank, (name, _) in enumerate(DISTANCE_CLASSES)}


@functools.cache
def _read_as(relation: str) -> tuple[tuple[str, str], ...]:
    """(resolution, the relation it reads as there) for each coarser resolution that keeps `relation`."""
    if relation == STACKED_ON:
        return tuple((resolution, STACKED_ON) for resolution in (*RESOLUTIONS[:-1], "contact"))
    direction, distance = _split(relation)
    if EDGE_CONTACT in (relation, direction):  # of a kind, or (imagined) of one not known
        return (("contact", EDGE_CONTACT),)
    rank = _CLASS_RANK.get(distance)
    if rank is None:
        return ()
    read = [(name, NEAR) for name, _ in DISTANCE_CLASSES[rank:]]
    if direction and rank <= _CLASS_RANK["close"]:
        read.append(("direction", direction))
    return tuple(read)


def _split(relation: str) -> tuple[str, str]:
    """("To The Left Of", "close") of "To The Left Of (close)"; ("", "touching") of Near."""
    direction, _, rest = relation.rpartition(" (")
    return (direction, rest.rstrip(")")) if direction else ("", DISTANCE_CLASSES[0][0])


def support_of(top: ObjectGeometry, candidates: Iterable[ObjectGeometry], perception: Perception) -> str | None:
    """The object `top` rests on as seen from above, or None (it stands on the table)."""
    return _highest_below(top, float(np.median(top.points[:, 2])), candidates, perception, STACK_MIN_OVERLAP)


def _highest_below(
    top: ObjectGeometry, height: float, candidates: Iterable[ObjectGeometry], perception: Perception, min_overlap: float
) -> str | None:
    """Of the `candidates` whose footprints share at least `min_overlap` of the smaller one with `top`'s (0: any),
    the one with the highest surface in the band around `top` (`BORDER_PIXELS` wide, `MIN_BORDER_PIXELS` of it
    at least) that lies `STACK_MIN_LIFT` or more below `height`; None when there is none."""
    best: tuple[float, str] | None = None
    border = dilate(top.mask, BORDER_PIXELS) & ~top.mask
    for below in candidates:
        if below.name == top.name:
            continue
        if min_overlap > 0:
            shared = float((top.footprint & below.footprint).sum())
            if shared / max(1, min(top.footprint_count, below.footprint_count)) < min_overlap:
                continue
        surface = perception.heights[border & below.mask]
        if len(surface) < MIN_BORDER_PIXELS:
            continue
        surface_height = float(np.median(surface))
        if height >= surface_height + STACK_MIN_LIFT and (best is None or surface_height > best[0]):
            best = (surface_height, below.name)
    return None if best is None else best[1]


def is_stacked_on(top: str, below: str, perception: Perception) -> bool:
    """Whether perception sees `top` resting on `below` (the Stacked On rule above)."""
    a, b = perception.objects.get(top), perception.objects.get(below)
    if a is None or b is None or not a.visible or not b.visible:
        return False
    seen = [g for g in perception.objects.values() if g.visible]
    return support_of(a, seen, perception) == below


def rests_over(top: ObjectGeometry, below_before: ObjectGeometry, perception: Perception) -> bool:
    """Whether `top` now lies over `below` as it was seen earlier (`below_before`), above its old top.

    How a stack is recognised when the upper object hides the lower one (a wide object on a small
    block), so `support_of` has no visible surface of it to go by: `top` covers at least
    `STACK_MIN_OVERLAP` of `below`'s earlier footprint, and its pixels there are, at the median,
    `STACK_MIN_LIFT` above `below`'s earlier top height.
    """
    if not top.visible or not below_before.visible:
        return False
    over = top.mask & below_before.footprint
    if over.sum() < STACK_MIN_OVERLAP * below_before.footprint_count:
        return False
    return float(np.median(perception.heights[over])) >= below_before.top_height + STACK_MIN_LIFT


def within(a: ObjectGeometry, b: ObjectGeometry, distance: float, perception: Perception) -> bool:
    """Whether b's visible pixels come within `distance` (m, chessboard, rounded up to whole pixels) of a's:
    the same free-space measure the drop points are chosen by, so an object placed in a concavity of a
    neighbour's outline (a star beside a heart) is not judged to touch it by their bounding boxes."""
    steps = max(1, math.ceil(distance / perception.pixel_pitch))
    return bool((dilate(a.mask, steps) & b.mask).any())


def bbox_gap(a: ObjectGeometry, b: ObjectGeometry) -> float:
    """Euclidean xy gap (m) between two footprints' bounding boxes (0 when they overlap)."""
    ax0, ax1, ay0, ay1 = a.bbox
    bx0, bx1, by0, by1 = b.bbox
    dx = max(0.0, ax0 - bx1, bx0 - ax1)
    dy = max(0.0, ay0 - by1, by0 - ay1)
    return float(np.hypot(dx, dy))


def _drop_cycles(edges: list[Relation]) -> list[Relation]:
    """Two objects each seen on the other (a measurement artefact): keep neither Stacked On edge."""
    stacked = {(e.subject, e.object) for e in edges if e.relation == STACKED_ON}
    return [e for e in edges if e.relation != STACKED_ON or (e.object, e.subject) not in stacked]
