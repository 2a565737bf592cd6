"""The agent's tangram vocabulary: edge contacts measured on outlines (`ive.perception.contacts`), the
``tangram`` vocabulary's graphs and projections, and how a run comes to use it (the preset's defaults)."""

from __future__ import annotations

import numpy as np
import pytest

from ive.agent.symbolic import Imagined, SkillEffectModel
from ive.methods import config_for
from ive.methods.loop.config import LoopAgent
from ive.methods.loop.wiring import paper_graph
from ive.perception import (
    CONTACT_RELATIONS,
    EDGE_CONTACT,
    TANGRAM_MODEL_RELATIONS,
    VOCABULARIES,
    perceive,
    project,
    projected_edges,
)
from ive.perception.contacts import edge_contact, side_kinds
from ive.perception.relations import contact_relations_from, perched_on, relations_from
from ive.runs.config import ConfigError
from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.sim import TabletopEnv
from ive.tools import ActionTools, ToolBox, tool_box
from ive.tools.align import AlignTool

SQUARE = np.array([(0.0, 0.0), (0.07, 0.0), (0.07, 0.07), (0.0, 0.07)])
TRIANGLE = np.array([(0.0, 0.0), (0.1, 0.0), (0.0, 0.1)])  # legs 0.1, hypotenuse 0.141


def test_a_triangles_hypotenuse_and_a_parallelograms_long_pair_are_long_a_squares_sides_short():
    assert side_kinds(TRIANGLE) == ["short", "long", "short"]
    assert side_kinds(SQUARE) == ["short"] * 4
    parallelogram = np.array([(0.0, 0.0), (0.1, 0.0), (0.15, 0.05), (0.05, 0.05)])
    assert side_kinds(parallelogram) == ["long", "short", "long", "short"]
    with_artefact = np.array([(0.0, 0.0), (0.07, 0.0), (0.07, 0.068), (0.068, 0.07), (0.0, 0.07)])
    assert side_kinds(with_artefact).count("short") == 5  # a cut corner is not a side that makes the others long


def test_two_squares_side_by_side_are_in_flush_contact_and_slid_along_offset():
    beside = SQUARE + (0.072, 0.0)  # 2 mm apart
    contact = edge_contact(SQUARE, beside)
    assert contact is not None and contact.kind == "short-short flush"
    assert contact.length == pytest.approx(0.07, abs=1e-6)
    slid = edge_contact(SQUARE, beside + (0.0, 0.03))
    assert slid is not None and slid.kind == "short-short offset"
    assert slid.length == pytest.approx(0.04, abs=1e-6)


def test_no_contact_when_apart_turned_or_only_grazing():
    assert edge_contact(SQUARE, SQUARE + (0.08, 0.0)) is None  # 1 cm apart
    assert edge_contact(SQUARE, SQUARE + (0.072, 0.06)) is None  # 1 cm of 7 along: under the share
    c, s = np.cos(0.3), np.sin(0.3)
    turned = (SQUARE - 0.035) @ np.array([[c, s], [-s, c]]) + (0.11, 0.035)
    assert edge_contact(SQUARE, turned) is None  # a corner against a side, not edge to edge


def test_a_triangles_hypotenuse_against_a_squares_side_names_each_pieces_side_in_order():
    # the square's left side runs along the hypotenuse from (0.1, 0) to (0, 0.1), turned to face it
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    square = (SQUARE - (0.0, 0.035)) @ np.array([[c, s], [-s, c]]) + (0.05 + 0.0014, 0.05 + 0.0014)
    first = edge_contact(TRIANGLE, square)
    second = edge_contact(square, TRIANGLE)
    assert first is not None and second is not None
    assert first.kind.startswith("long-short") and second.kind.startswith("short-long")


@pytest.fixture(scope="module")
def aligned():
    """A tangram layout in which the purple square was aligned against the blue large triangle."""
    with TabletopEnv(preset="tangram", seed=3) as env:
        actions = ActionTools(env, env.workspace, seed=0, tools=ToolBox([AlignTool()]))
        outcome = actions.execute(AlignTool().spec.skill("purple square", "blue large triangle"))
        assert outcome.succeeded, outcome.message
        yield env, perceive(env.observe(), env.workspace)


def test_the_tangram_vocabulary_sees_the_aligned_pair_in_edge_contact(aligned):
    env, perception = aligned
    graph = contact_relations_from(perception, env.objects)
    assert graph.relations is CONTACT_RELATIONS
    edge = graph.relation_between("purple square", "blue large triangle")
    assert edge is not None and edge.relation.startswith(f"{EDGE_CONTACT} (")
    assert all(e.relation in CONTACT_RELATIONS.names for e in graph.edges)
    assert VOCABULARIES["tangram"].describe(perception, env.objects) == graph


def test_a_contact_graph_has_contacts_and_stacks_only_and_reads_as_contacts_without_kinds(aligned):
    env, perception = aligned
    assert {e.relation for e in contact_relations_from(perception, env.objects).edges} <= set(CONTACT_RELATIONS.names)
    graph = SceneGraph(
        ["a", "b", "c", "d"],
        [Relation("a", f"{EDGE_CONTACT} (long-short flush)", "b"), ("c", f"{EDGE_CONTACT} (short-short offset)", "b"),
         ("d", STACKED_ON, "c")],
        CONTACT_RELATIONS,
    )  # fmt: skip
    assert set(projected_edges(graph, "contact")) == {("a", EDGE_CONTACT, "b"), ("b", EDGE_CONTACT, "c"),
                                                      ("d", STACKED_ON, "c")}  # fmt: skip
    assert set(projected_edges(graph, "stacks")) == {("d", STACKED_ON, "c")}
    assert project(graph, "detail") is graph
    assert project(graph, "contact").relations is CONTACT_RELATIONS
    shown = paper_graph(graph)  # what a model reads: Stacked On and Edge Contact, without kinds
    assert shown.relations is TANGRAM_MODEL_RELATIONS
    assert set(shown.edges) == {("a", EDGE_CONTACT, "b"), ("b", EDGE_CONTACT, "c"), ("d", STACKED_ON, "c")}


def test_a_piece_perched_on_anothers_edge_is_seen_stacked_on_it_where_footprints_barely_overlap():
    with TabletopEnv(preset="tangram", seed=3) as env:
        seen = perceive(env.observe(), env.workspace).objects
        square, triangle = seen["purple square"], seen["blue large triangle"]
        x0, x1, _, y1 = triangle.bbox
        grip = np.subtract(square.pick_point[:2], square.mask_midpoint)
        centre = ((x0 + x1) / 2, y1 + (square.bbox[3] - square.bbox[2]) / 2 - 0.01)  # 1 cm over its edge
        env.pick_place(square.pick_point[:2], tuple(np.add(centre, grip)))
        assert env.object_poses()["purple square"].extent_min[2] > 0.01  # it lies level on the triangle's edge
        perception = perceive(env.observe(), env.workspace)
        assert relations_from(perception, env.objects).relation_between("purple square", "blue large triangle") == (
            "blue large triangle",
            NEAR,
            "purple square",
        )  # the footprints share too little for the objects' Stacked On
        assert perched_on("purple square", perception, env.objects) == "blue large triangle"
        graph = contact_relations_from(perception, env.objects)
        assert ("purple square", STACKED_ON, "blue large triangle") in graph.edges
        assert perched_on("blue large triangle", perception, env.objects) is None


def test_the_explorer_imagines_an_alignment_as_a_contact_of_a_kind_not_known_ahead(aligned):
    env, perception = aligned
    box = tool_box(["align", "grid", "arrange"], env.workspace)
    graph = contact_relations_from(perception, env.objects)
    state = Imagined.from_observation(graph, env.observe(), env.workspace)
    after = SkillEffectModel(box).predict(state, AlignTool().spec.skill("red large triangle", "cyan parallelogram"))
    assert after.graph.relation_between("red large triangle", "cyan parallelogram").relation == EDGE_CONTACT
    assert not any(
        "red large triangle" in (e.subject, e.object) and e.relation != EDGE_CONTACT for e in after.graph.edges
    )


def test_the_tangram_preset_brings_its_tools_and_vocabulary_unless_a_run_names_its_own():
    brought = config_for("ive", preset="tangram").agent
    assert (brought.tools, brought.vocabulary) == (("align", "grid", "arrange"), "tangram")
    own = config_for("rule", preset="tangram", tools=("align",), vocabulary="objects").agent
    assert (own.tools, own.vocabulary) == (("align",), "objects")
    assert config_for("ive", preset="vima5").agent.vocabulary == "objects"
    assert config_for("random", preset="tangram").world.oracle == "tangram"  # its evaluation oracle too
    assert config_for("random", preset="tangram", oracle="coarse").world.oracle == "coarse"
    assert config_for("ive", preset="vima5").world.oracle == "coarse"
    assert config_for("human-novice", preset="tangram").agent.tools == ("align", "grid", "arrange")
    assert not hasattr(config_for("sac-rnd", preset="tangram").agent, "vocabulary")


def test_an_unknown_vocabulary_is_a_clear_error():
    with pytest.raises(ConfigError, match="unknown vocabulary 'nope'; known: objects, tangram"):
        LoopAgent(vocabulary="nope").check()


def test_the_rule_explorer_draws_among_the_changes_its_tool_box_can_make():
    from ive.agent.baselines import RuleExplorer
    from ive.tools import DEFAULT_TOOLS

    with TabletopEnv(preset="tangram", seed=0) as env:
        tangram = RuleExplorer(env.objects, tools=tool_box(["align", "grid", "arrange"], env.workspace))
        assert tangram.changes == ("away", "touch")
        assert RuleExplorer(env.objects, tools=DEFAULT_TOOLS).changes == ("stack", "near", "away")


def test_sampled_empowerment_draws_the_tangrams_skills_on_a_tangram_run(tmp_path):
    from ive.methods import explore
    from ive.methods.evaluate import LoggedRun, sampled_empowerment, scene_tools
    from ive.tools import DEFAULT_TOOLS

    run_dir = tmp_path / "tangram"
    explore(config_for("random", preset="tangram", steps=2, seed=0, save_frames=False), run_dir)
    run = LoggedRun.read(run_dir)
    with TabletopEnv(preset="tangram", seed=0) as env:
        assert [tool.name for tool in scene_tools(run, env.workspace).tools] == ["align", "grid", "arrange"]
    drawn = []
    sampled_empowerment(run, states=1, skills=6, oracles=["tangram"], execute=lambda w, skill, s: drawn.append(skill))
    assert {skill.tool for skill in drawn} <= {"align", "grid", "arrange"} and "align" in {s.tool for s in drawn}
    vima = tmp_path / "vima5"
    explore(config_for("random", steps=1, seed=0, save_frames=False), vima)
    assert scene_tools(LoggedRun.read(vima), env.workspace) is DEFAULT_TOOLS
