"""Scene graphs: canonical identity, the paper's text format, NetworkX conversion."""

import pytest

from ive.scene import NEAR, STACKED_ON, Relation, RelationVocabulary, SceneGraph, SceneGraphParseError

OBJECTS = ["yellow block", "white heart", "blue ring", "red round", "green star"]


def test_equal_scenes_are_equal_whatever_order_they_were_written_in():
    a = SceneGraph(["b", "a", "c"], [("a", NEAR, "b"), ("c", STACKED_ON, "a")])
    b = SceneGraph(["c", "a", "b"], [("c", STACKED_ON, "a"), ("b", NEAR, "a")])
    assert a == b and hash(a) == hash(b) and a.key == b.key
    assert len({a, b}) == 1


def test_near_is_symmetric_and_stored_once_stacked_on_is_directed():
    g = SceneGraph(["a", "b"], [("b", NEAR, "a")])
    assert g.edges == (Relation("a", NEAR, "b"),)
    assert SceneGraph(["a", "b"], [("a", STACKED_ON, "b")]) != SceneGraph(["a", "b"], [("b", STACKED_ON, "a")])


def test_parses_the_papers_format_with_its_typo():
    text = (
        "<start_graph>\nNodes: yellow block, white heart, blue ring, red round, green star\n"
        "Relations: <yellow_block, Near, white_heart>, <blue ring, Near red round>, "
        "<green star, stacked on, yellow block>\n<end_graph>"
    )
    g = SceneGraph.parse(text, objects=OBJECTS)
    assert set(g.nodes) == set(OBJECTS)
    assert Relation("green star", STACKED_ON, "yellow block") in g.edges
    assert Relation("blue ring", NEAR, "red round") in g.edges
    assert Relation("white heart", NEAR, "yellow block") in g.edges


@pytest.mark.parametrize(
    "relations",
    ["", "<Red_Round,  STACKED   ON , 'blue ring'>", '<"red round", near, `blue ring`>'],
)
def test_parse_is_lenient_about_case_quotes_and_spacing(relations):
    g = SceneGraph.parse(f"Nodes: Red Round, blue_ring\nRelations: {relations}", objects=OBJECTS)
    assert set(g.nodes) == {"red round", "blue ring"}
    assert len(g.edges) == (1 if relations else 0)


def test_to_text_round_trips():
    g = SceneGraph(OBJECTS, [("green star", STACKED_ON, "yellow block"), ("red round", NEAR, "blue ring")])
    assert SceneGraph.parse(g.to_text(), objects=OBJECTS) == g
    assert SceneGraph.parse(g.to_text()) == g


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("Nodes: red round, purple cow\nRelations:", "purple cow"),
        ("Nodes: red round, blue ring\nRelations: <red round, Inside, blue ring>", "<red round, Inside, blue ring>"),
        ("Nodes: red round\nRelations: <red round, Near, red round>", "<red round, Near, red round>"),
        ("Nodes: red round, blue ring\nRelations: <red round, blue ring>", "<red round, blue ring>"),
        ("the scene has a ring on the round", "the scene has a ring on the round"),
    ],
)
def test_unreadable_graphs_raise_one_error_naming_the_fragment(text, fragment):
    with pytest.raises(SceneGraphParseError) as info:
        SceneGraph.parse(text, objects=OBJECTS)
    assert fragment in str(info.value)


def test_a_directed_relation_implies_near_on_the_same_pair():
    g = SceneGraph.parse(
        "Nodes: red round, blue ring\nRelations: <red round, Near, blue ring>, <blue ring, Stacked On, red round>",
        objects=OBJECTS,
    )
    assert g.edges == (Relation("blue ring", STACKED_ON, "red round"),)


def test_networkx_round_trip():
    g = SceneGraph(OBJECTS, [("green star", STACKED_ON, "yellow block"), ("red round", NEAR, "blue ring")])
    nxg = g.to_networkx()
    assert nxg.edges["green star", "yellow block"]["relation"] == STACKED_ON
    assert SceneGraph.from_networkx(nxg) == g


def test_relation_vocabulary_is_configurable_per_task():
    vocabulary = RelationVocabulary(names=("Inside", "Touching"), symmetric=frozenset({"Touching"}))
    g = SceneGraph.parse("Nodes: a, b, c\nRelations: <a, inside, b>, <c, touching, a>", relations=vocabulary)
    assert Relation("a", "Touching", "c") in g.edges and Relation("a", "Inside", "b") in g.edges
    with pytest.raises(SceneGraphParseError):
        SceneGraph.parse("Nodes: a, b\nRelations: <a, Near, b>", relations=vocabulary)
