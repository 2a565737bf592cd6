"""Edit distance between scene graphs: it is networkx's graph edit distance with nodes fixed by name."""

import networkx as nx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ive.scene import NEAR, STACKED_ON, SceneGraph, edit_distance

NAMES = ["a", "b", "c", "Red Block", "pan", "z"]
PROHIBITIVE = 10_000  # more than any distance between two 6-node graphs


def _named(graph: SceneGraph) -> nx.DiGraph:
    """`to_networkx()` with each node's name also in its attributes, where node_subst_cost can see it."""
    g = graph.to_networkx()
    for node in g.nodes:
        g.nodes[node]["name"] = node
    return g


def networkx_distance(a: SceneGraph, b: SceneGraph) -> float:
    """The issue's reference: networkx GED, renaming prohibitive, unit insert/delete, relabel 1."""
    return nx.graph_edit_distance(
        _named(a),
        _named(b),
        node_subst_cost=lambda x, y: 0 if x["name"] == y["name"] else PROHIBITIVE,
        edge_subst_cost=lambda e1, e2: 0 if e1["relation"] == e2["relation"] else 1,
    )


@st.composite
def scene_graphs(draw, names=NAMES, max_nodes=6):
    """A random scene graph: nodes from a small pool, one of {none, u on v, v on u, near} per pair."""
    nodes = draw(st.lists(st.sampled_from(names), unique=True, max_size=max_nodes))
    edges = []
    for i, u in enumerate(nodes):
        for v in nodes[i + 1 :]:
            choice = draw(st.sampled_from(["none", "on", "under", "near"]))
            if choice == "on":
                edges.append((u, STACKED_ON, v))
            elif choice == "under":
                edges.append((v, STACKED_ON, u))
            elif choice == "near":
                edges.append((v, NEAR, u))  # written backwards on purpose: SceneGraph canonicalises
    return SceneGraph(nodes, edges)


@st.composite
def edited(draw, graph: SceneGraph):
    """A graph a few edits from `graph` (so pairs at small distances are common, as in retrieval)."""
    nodes = set(graph.nodes)
    drop = draw(st.sets(st.sampled_from(sorted(nodes)), max_size=2)) if nodes else set()
    add = draw(st.sets(st.sampled_from(NAMES), max_size=2))
    nodes = (nodes - drop) | add
    kept = [e for e in graph.edges if e.subject in nodes and e.object in nodes and draw(st.booleans())]
    other = draw(scene_graphs(names=sorted(nodes), max_nodes=len(nodes))) if nodes else SceneGraph([])
    taken = {frozenset((e.subject, e.object)) for e in kept}
    extra = [e for e in other.edges if frozenset((e.subject, e.object)) not in taken]
    return SceneGraph(nodes, kept + extra)


@st.composite
def pairs(draw):
    a = draw(scene_graphs())
    b = draw(st.one_of(scene_graphs(), edited(a)))
    return a, b


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pairs())
def test_edit_distance_equals_networkx_graph_edit_distance(pair):
    a, b = pair
    assert edit_distance(a, b) == networkx_distance(a, b)


@settings(max_examples=300, deadline=None)
@given(scene_graphs(), scene_graphs(), scene_graphs())
def test_edit_distance_is_a_metric(a, b, c):
    assert edit_distance(a, a) == 0
    assert (edit_distance(a, b) == 0) == (a == b)
    assert edit_distance(a, b) == edit_distance(b, a)
    assert edit_distance(a, c) <= edit_distance(a, b) + edit_distance(b, c)


def _g(nodes, *edges):
    return SceneGraph(nodes.split(), edges)


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        (_g(""), _g(""), 0),
        (_g("a b"), _g("a b"), 0),
        (_g("a"), _g("a b"), 1),  # insert a node
        (_g("a b"), _g("c d"), 4),  # never rename: delete two, insert two
        (_g("a b"), _g("a b", ("a", NEAR, "b")), 1),  # insert an edge
        (_g("a b", ("a", STACKED_ON, "b")), _g("a b", ("a", NEAR, "b")), 1),  # relabel, same direction
        (_g("a b", ("b", STACKED_ON, "a")), _g("a b", ("a", NEAR, "b")), 2),  # opposite directions
        (_g("a b", ("a", STACKED_ON, "b")), _g("a b", ("b", STACKED_ON, "a")), 2),  # flip = delete + insert
        (_g("a b", ("a", STACKED_ON, "b")), _g("a"), 2),  # deleting a node deletes its edge too
        (_g("a b c", ("a", STACKED_ON, "b"), ("c", NEAR, "b")), _g("a b d", ("b", STACKED_ON, "a")), 5),
    ],
)
def test_hand_computed_distances(a, b, expected):
    assert edit_distance(a, b) == expected
    assert edit_distance(b, a) == expected
    assert networkx_distance(a, b) == expected


def test_near_written_either_way_is_the_same_scene():
    assert edit_distance(_g("a b", ("a", NEAR, "b")), _g("a b", ("b", NEAR, "a"))) == 0
