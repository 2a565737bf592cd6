"""Scene graphs: objects as nodes, typed relations as edges, and the paper's text format.

This module knows nothing of simulators, models or memory; it is plain Python over names.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import NamedTuple

import networkx as nx

STACKED_ON = "Stacked On"
NEAR = "Near"
IN_FRONT_OF = "In Front Of"
BEHIND = "Behind"
TO_THE_LEFT_OF = "To The Left Of"
TO_THE_RIGHT_OF = "To The Right Of"
"""The four directions of the paper's Relation-Based Placement tool (and of the oracle's fine level)."""


_QUOTES = "\"'`\u2018\u2019\u201c\u201d*"


def _normalize(text: str) -> str:
    """Case-, spacing-, quote- and underscore-insensitive key for a name."""
    text = text.strip().strip(_QUOTES).replace("_", " ").replace("-", " ")
    return " ".join(text.lower().split())


def _as_written(text: str) -> str:
    """A name as it was written: quotes and surrounding space dropped, inner spacing collapsed; its case,
    hyphens and underscores kept."""
    return " ".join(text.strip().strip(_QUOTES).split())


class SceneGraphError(ValueError):
    """A scene graph that breaks its own rules (an edge to an unknown node, two relations on a pair)."""


class SceneGraphParseError(SceneGraphError):
    """Text that cannot be read as a scene graph; the message quotes the offending fragment."""

    def __init__(self, message: str, fragment: str = "") -> None:
        super().__init__(f"{message}: {fragment!r}" if fragment else message)
        self.fragment = fragment


@dataclass(frozen=True)
class RelationVocabulary:
    """The relation types a task allows, and which of them are symmetric.

    The paper (Scene Describer) adapts the relation set to the task; `Stacked On` and `Near` are
    its default. A symmetric relation (``Near``) holds both ways and is stored once, with its two
    objects in sorted order.
    """

    names: tuple[str, ...] = (STACKED_ON, NEAR)
    symmetric: frozenset[str] = frozenset({NEAR})

    def __post_init__(self) -> None:
        if not self.names:
            raise ValueError("a relation vocabulary needs at least one relation")
        unknown = self.symmetric - set(self.names)
        if unknown:
            raise ValueError(f"symmetric relations {sorted(unknown)} are not in {list(self.names)}")
        keys = [_normalize(n) for n in self.names]
        if len(set(keys)) != len(keys):
            raise ValueError(f"relation names collide once case and spacing are ignored: {self.names}")

    def lookup(self, text: str) -> str | None:
        """The canonical relation name for `text`, ignoring case, spacing, quotes and underscores."""
        key = _normalize(text)
        for name in self.names:
            if _normalize(name) == key:
                return name
        return None


DEFAULT_RELATIONS = RelationVocabulary()


class Relation(NamedTuple):
    """One directed, typed edge: ``subject`` is ``relation`` ``object`` (the block is Stacked On the pan)."""

    subject: str
    relation: str
    object: str

    def __str__(self) -> str:
        return f"<{self.subject}, {self.relation}, {self.object}>"


class SceneGraph:
    """An immutable scene graph G = (V, E) as in the paper's Scene Describer.

    Nodes are object names. Edges are `Relation`s between two distinct nodes, at most one per pair
    of objects (the describer prompt: "do not assign more than one relation for the same object
    pair"). Symmetric relations are stored with their objects in sorted order, so equal scenes
    compare and hash equal however they were written.
    """

    __slots__ = ("_nodes", "_edges", "_relations", "_hash")

    def __init__(
        self,
        nodes: Iterable[str],
        edges: Iterable[Relation | tuple[str, str, str]] = (),
        relations: RelationVocabulary = DEFAULT_RELATIONS,
    ) -> None:
        node_set = frozenset(nodes)
        if any(not isinstance(n, str) or not n for n in node_set):
            raise SceneGraphError(f"node names must be non-empty strings, got {sorted(node_set, key=str)}")
        by_pair: dict[frozenset[str], Relation] = {}
        for raw in edges:
            edge = self._canonical_edge(Relation(*raw), node_set, relations)
            pair = frozenset((edge.subject, edge.object))
            if pair in by_pair and by_pair[pair] != edge:
                raise SceneGraphError(f"two relations for one pair of objects: {by_pair[pair]} and {edge}")
            by_pair[pair] = edge
        self._nodes = tuple(sorted(node_set))
        self._edges = tuple(sorted(by_pair.values()))
        self._relations = relations
        self._hash = hash((self._nodes, self._edges))

    @staticmethod
    def _canonical_edge(edge: Relation, nodes: frozenset[str], relations: RelationVocabulary) -> Relation:
        if edge.relation not in relations.names:
            raise SceneGraphError(f"unknown relation {edge.relation!r} in {edge}; allowed: {list(relations.names)}")
        for end in (edge.subject, edge.object):
            if end not in nodes:
                raise SceneGraphError(f"edge {edge} names {end!r}, which is not a node")
        if edge.subject == edge.object:
            raise SceneGraphError(f"an object cannot be related to itself: {edge}")
        if edge.relation in relations.symmetric and edge.object < edge.subject:
            return Relation(edge.object, edge.relation, edge.subject)
        return edge

    # --- the graph ---------------------------------------------------------------------------

    @property
    def nodes(self) -> tuple[str, ...]:
        """Object names, sorted."""
        return self._nodes

    @property
    def edges(self) -> tuple[Relation, ...]:
        """Relations, sorted, symmetric ones in canonical order."""
        return self._edges

    @property
    def relations(self) -> RelationVocabulary:
        return self._relations

    @property
    def key(self) -> tuple[tuple[str, ...], tuple[Relation, ...]]:
        """Canonical, hashable identity of the scene: sorted nodes and sorted canonical edges."""
        return (self._nodes, self._edges)

    def relation_between(self, a: str, b: str) -> Relation | None:
        """The relation between two objects, in either direction, or None."""
        for edge in self._edges:
            if {edge.subject, edge.object} == {a, b}:
                return edge
        return None

    def with_edges(self, edges: Iterable[Relation | tuple[str, str, str]]) -> SceneGraph:
        """The same objects with a different edge set (what the Explorer imagines)."""
        return SceneGraph(self._nodes, edges, self._relations)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SceneGraph):
            return NotImplemented
        return self.key == other.key

    def __hash__(self) -> int:
        return self._hash

    def __iter__(self) -> Iterator[Relation]:
        return iter(self._edges)

    def __len__(self) -> int:
        return len(self._edges)

    def __repr__(self) -> str:
        return f"SceneGraph({list(self._nodes)!r}, {[tuple(e) for e in self._edges]!r})"

    def __str__(self) -> str:
        return self.to_text()

    # --- NetworkX -------------------------------------------------------------------------------

    def to_networkx(self) -> nx.DiGraph:
        """A `networkx.DiGraph` with one edge per relation, its type in the ``relation`` attribute."""
        graph = nx.DiGraph()
        graph.add_nodes_from(self._nodes)
        for edge in self._edges:
            graph.add_edge(edge.subject, edge.object, relation=edge.relation)
        return graph

    @classmethod
    def from_networkx(
        cls, graph: nx.DiGraph | nx.Graph, relations: RelationVocabulary = DEFAULT_RELATIONS
    ) -> SceneGraph:
        """Read a graph whose edges carry a ``relation`` attribute (as written by `to_networkx`)."""
        edges = []
        for u, v, data in graph.edges(data=True):
            if "relation" not in data:
                raise SceneGraphError(f"edge ({u!r}, {v!r}) has no 'relation' attribute")
            edges.append(Relation(str(u), data["relation"], str(v)))
        return cls((str(n) for n in graph.nodes), edges, relations)

    # --- text format ----------------------------------------------------------------------------

    def to_text(self) -> str:
        """The paper's format: ``Nodes: a, b`` then ``Relations: <a, Near, b>, ...``."""
        relations = ", ".join(str(e) for e in self._edges)
        return f"Nodes: {', '.join(self._nodes)}\nRelations: {relations}"

    @classmethod
    def parse(
        cls,
        text: str,
        objects: Iterable[str] | None = None,
        relations: RelationVocabulary = DEFAULT_RELATIONS,
    ) -> SceneGraph:
        """Read the paper's text format, as models really write it.

        Accepts any case and spacing in relation names, quotes and backticks around names,
        underscores for spaces (``red_cross`` is ``red cross``), the paper's own missing comma
        (``<obj_b, Near obj_c>``), empty relation lists, and a ``<start_graph>`` wrapper. When
        `objects` is given, names are matched to it (case-insensitively) and anything else is an
        error; otherwise the nodes are those listed (plus any named in a relation), each keeping the
        spelling it was first written with (capitals and hyphens included: ``L-shaped block``), and
        later mentions that differ only in case, spacing, quotes, underscores or hyphens name the same
        node. A symmetric relation on a pair that also has a directed relation is implied by it and
        dropped.

        Raises:
            SceneGraphParseError: naming the fragment that could not be read.
        """
        return _Parser(objects, relations).parse(text)


def parse_recorded(text: str, objects: Iterable[str] | None = None) -> SceneGraph:
    """A graph as a run recorded it (`SceneGraph.to_text`), whatever relation names it uses (an oracle's
    or an agent's own vocabulary): the vocabulary is read from the text, ``Near`` symmetric as always."""
    names = dict.fromkeys([STACKED_ON, NEAR])
    for fragment in _TRIPLE.findall(text):
        parts = [p.strip() for p in fragment.split(",")]
        if len(parts) == 3 and parts[1]:
            names[parts[1]] = None
    return SceneGraph.parse(text, objects, RelationVocabulary(tuple(names), frozenset({NEAR})))


# --- parsing ------------------------------------------------------------------------------------

_NODES_LINE = re.compile(r"^\s*[-*]?\s*\**\s*nodes?\s*\**\s*:\s*(?P<body>.*)$", re.IGNORECASE | re.MULTILINE)
_RELATIONS_LINE = re.compile(
    r"^\s*[-*]?\s*\**\s*(relations?|edges?)\s*\**\s*:\s*(?P<body>.*)$", re.IGNORECASE | re.MULTILINE
)
_TRIPLE = re.compile(r"<([^<>]*)>")


class _Parser:
    def __init__(self, objects: Iterable[str] | None, relations: RelationVocabulary) -> None:
        self.relations = relations
        self.known: dict[str, str] | None = None
        if objects is not None:
            self.known = {_normalize(name): name for name in objects}
        self.written: dict[str, str] = {}  # without `objects`: each name's first spelling, by its key

    def parse(self, text: str) -> SceneGraph:
        body = _strip_graph_tags(text)
        nodes_match = _NODES_LINE.search(body)
        relations_match = _RELATIONS_LINE.search(body)
        if nodes_match is None and relations_match is None:
            raise SceneGraphParseError("expected 'Nodes: ...' and 'Relations: ...' lines", _clip(text))
        nodes: list[str] = []
        if nodes_match is not None:
            nodes = [self.name(part) for part in _split_names(nodes_match.group("body"))]
        relations_text = relations_match.group("body") if relations_match else ""
        # Relations may wrap onto following lines; take triples up to the next section.
        if relations_match is not None:
            relations_text += "\n" + body[relations_match.end() :]
        edges = [self.triple(fragment) for fragment in _TRIPLE.findall(relations_text)]
        for edge in edges:
            nodes.extend((edge.subject, edge.object))
        if self.known is not None and not nodes:
            raise SceneGraphParseError("no objects found in scene graph", _clip(text))
        return SceneGraph(nodes, self.resolve_pairs(edges), self.relations)

    def name(self, raw: str) -> str:
        key = _normalize(raw)
        if not key:
            raise SceneGraphParseError("empty object name", raw)
        if self.known is None:
            return self.written.setdefault(key, _as_written(raw))
        if key not in self.known:
            raise SceneGraphParseError(f"unknown object (known: {sorted(self.known.values())})", raw.strip())
        return self.known[key]

    def triple(self, fragment: str) -> Relation:
        parts = [p for p in (s.strip() for s in fragment.split(",")) if p]
        if len(parts) == 2:
            parts = self._split_missing_comma(parts, fragment)
        if len(parts) != 3:
            raise SceneGraphParseError("expected <object, relation, object>", f"<{fragment}>")
        subject, relation_text, obj = parts
        relation = self.relations.lookup(relation_text)
        if relation is None:
            raise SceneGraphParseError(f"unknown relation (allowed: {list(self.relations.names)})", f"<{fragment}>")
        edge = Relation(self.name(subject), relation, self.name(obj))
        if edge.subject == edge.object:
            raise SceneGraphParseError("an object cannot be related to itself", f"<{fragment}>")
        return edge

    def _split_missing_comma(self, parts: list[str], fragment: str) -> list[str]:
        """Repair ``<a, Near b>`` or ``<a Near, b>``: find a relation name at a part's edge."""
        first, second = parts
        for name in sorted(self.relations.names, key=len, reverse=True):
            pattern = re.compile(rf"^\s*{_relation_regex(name)}\s+(?P<rest>.+)$", re.IGNORECASE)
            match = pattern.match(second)
            if match:
                return [first, name, match.group("rest")]
            pattern = re.compile(rf"^(?P<rest>.+?)\s+{_relation_regex(name)}\s*$", re.IGNORECASE)
            match = pattern.match(first)
            if match:
                return [match.group("rest"), name, second]
        raise SceneGraphParseError("expected <object, relation, object>", f"<{fragment}>")

    def resolve_pairs(self, edges: list[Relation]) -> list[Relation]:
        """One relation per pair: duplicates collapse, a directed relation beats a symmetric one."""
        by_pair: dict[frozenset[str], Relation] = {}
        for edge in edges:
            pair = frozenset((edge.subject, edge.object))
            current = by_pair.get(pair)
            if current is None or _same_edge(current, edge, self.relations):
                by_pair[pair] = edge if current is None else current
                continue
            current_sym = current.relation in self.relations.symmetric
            edge_sym = edge.relation in self.relations.symmetric
            if current_sym and not edge_sym:
                by_pair[pair] = edge
            elif not current_sym and edge_sym:
                continue
            else:
                raise SceneGraphParseError("two different relations for one pair of objects", f"{current}, {edge}")
        return list(by_pair.values())


def _same_edge(a: Relation, b: Relation, relations: RelationVocabulary) -> bool:
    if a == b:
        return True
    return (
        a.relation == b.relation
        and a.relation in relations.symmetric
        and (a.subject, a.object)
        == (
            b.object,
            b.subject,
        )
    )


def _relation_regex(name: str) -> str:
    return r"[\s_\-]+".join(re.escape(word) for word in name.split())


def _strip_graph_tags(text: str) -> str:
    match = re.search(r"<start_graph>(.*?)(<end_graph>|$)", text, re.IGNORECASE | re.DOTALL)
    return match.group(1) if match else text


def _split_names(body: str) -> list[str]:
    body = body.strip().strip("[]{}()")
    return [p for p in (s.strip() for s in body.split(",")) if p.strip(_QUOTES).strip()]


def _clip(text: str, limit: int = 120) -> str:
    text = text.strip()
    return text if len(text) <= limit else text[: limit - 3] + "..."
