"""The evaluation oracle's definitions on hand-made ground truth (no physics)."""

from __future__ import annotations

import pytest

from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.sim.oracle import (
    BEHIND,
    IN_FRONT_OF,
    LEFT_OF,
    ORACLES,
    RIGHT_OF,
    TABLE,
    Contact,
    ObjectPose,
    Oracle,
    evaluation_graph,
)


def box(x: float, y: float, z0: float, size: float = 0.07) -> ObjectPose:
    h = size / 2
    return ObjectPose((x, y, z0 + h), (0, 0, 0, 1), (x - h, y - h, z0), (x + h, y + h, z0 + size))


def touching(a: str, b: str) -> Contact:
    return Contact(a, b, (0, 0, 0), (0, 0, 1))


def test_a_supported_object_in_contact_is_stacked_on_its_support():
    poses = {"a": box(0.5, 0.0, 0.07), "b": box(0.5, 0.0, 0.0)}
    graph = evaluation_graph(poses, [touching("a", "b"), touching("b", TABLE)])
    assert graph.edges == (Relation("a", STACKED_ON, "b"),)


def test_without_contact_a_raised_object_is_not_stacked():
    poses = {"a": box(0.5, 0.0, 0.2), "b": box(0.5, 0.0, 0.0)}
    assert STACKED_ON not in {e.relation for e in evaluation_graph(poses, [])}


def test_objects_side_by_side_on_the_table_are_near_not_stacked():
    poses = {"a": box(0.5, 0.0, 0.0), "b": box(0.5, 0.08, 0.0)}
    assert evaluation_graph(poses, [touching("a", "b")]).edges == (Relation("a", NEAR, "b"),)


def test_near_is_coarse_objects_a_hand_apart_are_unrelated():
    poses = {"a": box(0.5, 0.0, 0.0), "b": box(0.5, 0.07 + 0.05, 0.0)}
    assert evaluation_graph(poses).edges == ()
    assert evaluation_graph(poses, oracle=Oracle("wide", near_gap=0.06)).edges == (Relation("a", NEAR, "b"),)


def test_the_fine_level_names_directions_as_the_images_show_them():
    poses = {"a": box(0.4, 0.0, 0.0), "b": box(0.5, 0.0, 0.0)}  # a nearer the robot: farther from the front camera
    graph = evaluation_graph(poses, oracle="direction8")
    assert graph.edges == (Relation("a", BEHIND, "b"),)
    poses = {"a": box(0.6, 0.0, 0.0), "b": box(0.5, 0.0, 0.0)}
    assert evaluation_graph(poses, oracle="direction8").edges == (Relation("a", IN_FRONT_OF, "b"),)


def test_an_object_on_a_thin_floor_is_stacked_but_one_leaning_from_the_table_is_not():
    floor = ObjectPose((0.5, 0.0, 0.015), (0, 0, 0, 1), (0.42, -0.08, 0.0), (0.58, 0.08, 0.03))  # a pan
    inside = box(0.5, 0.0, 0.009)
    leaning = ObjectPose((0.5, 0.1, 0.04), (0, 0, 0, 1), (0.45, 0.05, 0.0), (0.55, 0.15, 0.08))
    graph = evaluation_graph({"a": inside, "pan": floor}, [touching("a", "pan")])
    assert graph.edges == (Relation("a", STACKED_ON, "pan"),)
    graph = evaluation_graph({"a": leaning, "pan": floor}, [touching("a", "pan")])
    assert STACKED_ON not in {e.relation for e in graph}


def test_the_fine_level_uses_y_for_left_and_right_and_drops_far_pairs():
    poses = {"a": box(0.5, -0.1, 0.0), "b": box(0.5, 0.0, 0.0), "c": box(0.5, 0.3, 0.0)}
    graph = evaluation_graph(poses, oracle="direction8")
    assert graph.edges == (Relation("a", LEFT_OF, "b"),)
    poses = {"a": box(0.5, 0.1, 0.0), "b": box(0.5, 0.0, 0.0)}
    assert evaluation_graph(poses, oracle="direction8").edges == (Relation("a", RIGHT_OF, "b"),)


def test_each_named_oracle_quantizes_one_scene_its_own_way():
    a, b = box(0.5, 0.0, 0.0), box(0.5, 0.1, 0.0)  # 3 cm apart along y: b to the right of a
    poses = {"a": a, "b": b}
    graphs = {name: evaluation_graph(poses, oracle=name) for name in ORACLES}
    assert graphs["coarse"].edges == ()
    assert graphs["near4"].edges == (Relation("a", NEAR, "b"),)
    assert graphs["near8"].edges == (Relation("a", NEAR, "b"),)
    assert graphs["direction"].edges == (Relation("a", LEFT_OF, "b"),)
    assert graphs["fine"].edges == (Relation("a", "To The Left Of (within 4 cm)", "b"),)
    far = {"a": a, "b": box(0.5, 0.2, 0.0)}  # 13 cm apart
    assert evaluation_graph(far, oracle="fine").edges == (Relation("a", "To The Left Of (within 16 cm)", "b"),)
    assert evaluation_graph(far, oracle="near8").edges == ()
    for name in ORACLES:  # every oracle's graphs read back from the text format
        assert SceneGraph.parse(graphs[name].to_text(), relations=graphs[name].relations) == graphs[name]
    stacked = {"a": box(0.5, 0.0, 0.07), "b": box(0.5, 0.0, 0.0)}
    for name in ORACLES:  # one definition of support for all
        assert evaluation_graph(stacked, [touching("a", "b")], oracle=name).edges == (Relation("a", STACKED_ON, "b"),)


def test_an_unknown_oracle_is_named_with_the_known_ones():
    with pytest.raises(ValueError, match="unknown oracle 'finest'; expected one of coarse, near4"):
        evaluation_graph({"a": box(0.5, 0.0, 0.0)}, oracle="finest")
