"""The tangram scene: its seven pieces as registered shapes, the ``tangram`` preset on ive's table, and the
seams it is built through (`register_shape`, `register_preset`, `ive list`)."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pybullet
import pytest
from typer.testing import CliRunner

from ive.cli import app
from ive.perception import perceive
from ive.perception.polygons import edges, outline
from ive.scene.graph import STACKED_ON
from ive.sim import SHAPES, TabletopEnv
from ive.sim.oracle import Contact, evaluation_graph, oracles_for
from ive.sim.scene import ObjectSpec, SceneError, choose_objects, register_preset
from ive.sim.shapes import register_shape, shape_geometry
from ive.sim.tangram import (
    HEIGHT,
    SIDE,
    TANGRAM_SET,
    flush_contact,
    piece_kind,
    piece_polygon,
    tangram_polygons,
)
from ive.testing import check_robot, check_tool
from ive.tools import ActionTools, FailureKind, ToolBox, tool_box
from ive.tools.align import AlignTool
from ive.world import ObjectPose


@pytest.fixture
def tangram():
    with TabletopEnv(preset="tangram", seed=0) as env:
        yield env


def yaw(quaternion) -> float:
    return pybullet.getEulerFromQuaternion(quaternion)[2]


def test_the_preset_lays_seven_distinct_flat_pieces_on_the_table(tangram):
    assert len(tangram.objects) == len(set(tangram.objects)) == 7
    assert sorted(name.split(" ", 1)[1] for name in tangram.objects) == sorted(TANGRAM_SET)
    for name, pose in tangram.object_poses().items():
        low, high = np.asarray(pose.extent_min), np.asarray(pose.extent_max)
        assert high[2] - low[2] == pytest.approx(HEIGHT, abs=1e-3), name  # lying flat, not tipped
        assert low[2] == pytest.approx(tangram.workspace.table_z, abs=2e-3), name
        assert tangram.workspace.contains(*pose.position[:2])


def test_each_pieces_geometry_is_its_polygon_at_the_classic_size():
    for kind, polygon in tangram_polygons().items():
        size = shape_geometry(kind).size
        assert np.allclose(size[:2], np.ptp(polygon, axis=0), atol=1e-9)
        assert size[2] == pytest.approx(HEIGHT)
    assert np.ptp(tangram_polygons()["large triangle"], axis=0)[0] == pytest.approx(SIDE / math.sqrt(2))


def test_the_tangram_is_a_robot_and_layouts_are_seeded(tangram):
    check_robot(tangram)
    with TabletopEnv(preset="tangram", seed=0) as again:
        assert again.object_poses() == TabletopEnv(preset="tangram", seed=0).object_poses()


def test_a_piece_is_picked_and_turned_about_z_only(tangram):
    name = "cyan parallelogram"
    before = tangram.object_poses()[name]
    seen = perceive(tangram.observe(), tangram.workspace).objects[name]
    result = tangram.pick_place(seen.pick_point[:2], seen.pick_point[:2], rotation=0.5)  # turned where it lay
    assert result.picked == name and not result.toppled
    after = tangram.object_poses()[name]
    turned = math.remainder(yaw(after.orientation) - yaw(before.orientation), 2 * math.pi)
    assert turned == pytest.approx(0.5, abs=0.05)
    roll, pitch, _ = pybullet.getEulerFromQuaternion(after.orientation)
    assert abs(roll) < 0.02 and abs(pitch) < 0.02


def test_a_piece_dropped_half_over_another_stays_level_rather_than_tipping_onto_its_edge(tangram):
    """Flat shapes turn about z only (`register_shape(flat=True)`): dropped with its centre over another
    piece's edge, a thin piece rests level on it instead of tipping (most did, before)."""
    names = tangram.objects
    for a, b in zip(names, names[1:] + names[:1], strict=True):
        seen = perceive(tangram.observe(), tangram.workspace).objects
        if not (seen[a].visible and seen[b].visible):
            continue
        x0, x1, y0, y1 = seen[b].bbox
        tangram.pick_place(seen[a].pick_point[:2], (x1, (y0 + y1) / 2))
        pose = tangram.object_poses()[a]
        assert pose.extent_max[2] - pose.extent_min[2] < HEIGHT + 0.003, f"{a} tipped over {b}"
        x, y, _, _ = pose.orientation
        assert math.hypot(x, y) < 0.01, a  # no turn about a horizontal axis


def test_a_pieces_outline_from_the_top_camera_has_its_corners(tangram):
    perception = perceive(tangram.observe(), tangram.workspace)
    for name in tangram.objects:
        seen = perception.objects[name]
        polygon = outline(seen.mask, perception.points, perception.pixel_pitch)
        kind = name.split(" ", 1)[1]
        assert polygon is not None and len(polygon) == len(tangram_polygons()[kind]), name
        longest = max(e.length for e in edges(polygon))
        true = max(e.length for e in edges(tangram_polygons()[kind]))
        assert longest == pytest.approx(true, abs=0.006), name  # within about a top-camera pixel (3.9 mm)


def test_random_scenes_never_draw_the_tangram_pieces():
    assert not set(SHAPES) & set(TANGRAM_SET)
    rng = np.random.default_rng(0)
    assert all(spec.shape in SHAPES for _ in range(50) for spec in choose_objects(rng, 8))


def test_a_shape_and_a_preset_register_once_and_a_preset_needs_distinct_names():
    with pytest.raises(ValueError, match="registered already"):
        register_shape("square", lambda: [], "again")
    with pytest.raises(SceneError, match="distinct names"):
        register_preset("twins", [ObjectSpec("square", "red"), ObjectSpec("square", "red")], "two alike")


def test_ive_list_shows_the_tangram_preset_and_its_pieces():
    runner = CliRunner()
    presets = runner.invoke(app, ["list", "presets"])
    shapes = runner.invoke(app, ["list", "shapes"])
    assert presets.exit_code == 0 and "tangram" in presets.output and "vima5" in presets.output
    assert shapes.exit_code == 0 and all(kind in shapes.output for kind in set(TANGRAM_SET))


# --- the edge-alignment tool in the simulator ------------------------------------------------------------------


def _pose_polygon(env, name: str):
    pose = env.object_poses()[name]
    return piece_polygon(name.split(" ", 1)[1], pose.position, pose.orientation)


def test_flush_contact_measures_the_share_of_the_shorter_edge_within_the_gap():
    square = tangram_polygons()["square"]
    side = edges(square)[0].length
    share, gap = flush_contact(square, square + (side + 0.002, 0.0))
    assert share == 1.0 and gap == pytest.approx(0.002)
    assert flush_contact(square, square + (side + 0.01, 0.0))[0] == 0.0
    half = flush_contact(square, square + (side + 0.002, side / 2))[0]
    assert half == pytest.approx(0.5, abs=0.05)


def test_the_align_tool_passes_check_tool_in_the_tangram(tangram):
    check_tool(AlignTool(), tangram, executions=3)


def test_a_piece_aligned_in_the_simulator_lies_flush_against_its_target(tangram):
    tools = ActionTools(tangram, tangram.workspace, seed=0, tools=ToolBox([AlignTool()]))
    moved, target = "green medium triangle", "yellow small triangle"
    outcome = tools.execute(AlignTool().spec.skill(moved, target))
    assert outcome.succeeded, outcome.message
    share, gap = flush_contact(_pose_polygon(tangram, moved), _pose_polygon(tangram, target))
    assert share >= 0.6 and gap < 0.005
    assert outcome.result is not None and outcome.result.rotation != 0.0  # turned by the plan, not by the skill


def test_align_refuses_a_piece_against_itself_and_an_unseen_target(tangram):
    tools = ActionTools(tangram, tangram.workspace, seed=0, tools=ToolBox([AlignTool()]))
    spec = AlignTool().spec
    assert tools.execute(spec.skill("purple square", "purple square")).failure == FailureKind.BAD_SKILL
    assert tools.execute(spec.skill("purple square", "ghost")).failure == FailureKind.TARGET_NOT_VISIBLE


def test_a_models_align_skill_is_parsed_by_the_tool_box_that_holds_the_tool(tangram):
    box = tool_box(["relation", "align"], tangram.workspace)
    parsed = box.parse("align(red large triangle, purple square)\nalign(red large triangle)", tangram.objects)
    assert [str(s) for s in parsed.skills] == ["align(red large triangle, purple square)"]
    assert len(parsed.errors) == 1


# --- the tangram's evaluation oracles ---------------------------------------------------------------------------


def _pose(kind: str, x: float, y: float, yaw: float = 0.0, z: float = HEIGHT / 2) -> ObjectPose:
    """A ground-truth pose of a piece lying at (x, y) turned by `yaw`, with its extents."""
    polygon = tangram_polygons()[kind]
    body = polygon - (polygon.max(axis=0) + polygon.min(axis=0)) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    corners = body @ np.array([[c, s], [-s, c]]) + (x, y)
    (x0, y0), (x1, y1) = corners.min(axis=0), corners.max(axis=0)
    quaternion = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return ObjectPose((x, y, z), quaternion, (x0, y0, z - HEIGHT / 2), (x1, y1, z + HEIGHT / 2))


def _pair(a: str, pa: ObjectPose, b: str, pb: ObjectPose, oracle: str = "tangram") -> str | None:
    edge = evaluation_graph({a: pa, b: pb}, (), oracle).relation_between(a, b)
    return None if edge is None else edge.relation


def test_two_small_triangles_hypotenuse_to_hypotenuse_are_a_long_long_contact():
    kind = "small triangle"
    # the second turned half a turn and moved so the two make a square, a 2 mm gap between them
    first = _pose(kind, 0.5, 0.0)
    polygon = piece_polygon(kind, first.position, first.orientation)
    hypotenuse = edges(polygon)[1]
    normal = np.asarray(hypotenuse.outward)
    centre = np.asarray(first.position[:2])
    mirrored = 2 * np.asarray(hypotenuse.midpoint) - centre + 0.002 * normal
    second = _pose(kind, *mirrored, yaw=math.pi)
    assert _pair("red small triangle", first, "blue small triangle", second) == "Long-Long Flush Contact"
    assert _pair("red small triangle", first, "blue small triangle", second, "tangram-contact") == "Edge Contact"
    assert _pair("red small triangle", first, "blue small triangle", second, "coarse") == "Near"
    direction = np.subtract(hypotenuse.end, hypotenuse.start) / hypotenuse.length
    slid = _pose(kind, *(mirrored + 0.03 * direction), yaw=math.pi)
    assert _pair("red small triangle", first, "blue small triangle", slid) == "Long-Long Offset Contact"
    apart = _pose(kind, *(mirrored + 0.01 * normal), yaw=math.pi)
    assert _pair("red small triangle", first, "blue small triangle", apart) is None


def test_a_square_against_a_large_triangles_leg_is_a_short_short_contact_and_a_stack_stays_stacked_on():
    square = _pose("square", 0.5, 0.0)
    side = edges(tangram_polygons()["square"])[0].length
    box = np.ptp(tangram_polygons()["large triangle"], axis=0)
    # the large triangle's legs run along +x and +y from its right angle: its x-leg 2 mm above the square's top
    large = _pose("large triangle", 0.5 - side / 2 + box[0] / 2, side / 2 + 0.002 + box[1] / 2)
    relation = _pair("purple square", square, "red large triangle", large)
    assert relation == "Short-Short Flush Contact"  # a leg of each, their left ends together
    on_top = _pose("square", 0.5, 0.0, z=HEIGHT * 1.5)
    stacked = evaluation_graph(
        {"purple square": on_top, "red large triangle": _pose("large triangle", 0.5, 0.0)},
        [Contact("purple square", "red large triangle", (0.5, 0.0, HEIGHT), (0.0, 0.0, 1.0))],
        "tangram",
    )
    assert stacked.relation_between("purple square", "red large triangle").relation == STACKED_ON


def test_the_tangram_oracles_apply_to_tangram_scenes_only():
    assert {"tangram", "tangram-contact"} <= set(oracles_for(TabletopEnv(preset="tangram", seed=0).objects))
    assert not {"tangram", "tangram-contact"} & set(oracles_for(["yellow block", "white heart"]))
    assert piece_kind("red large triangle") == "large triangle" and piece_kind("red triangle") is None


# --- a model's align skill ---------------------------------------------------------------------------------------

ALIGN_REPLY = """<start_scratch_pad>
The large triangle's leg against the square's side is a contact not seen yet.
<end_scratch_pad>
<start_desired_scene_graph>
Nodes: red large triangle, purple square
Relations: <red large triangle, Edge Contact, purple square>
<end_desired_scene_graph>
<start_action_sequence>
align(red large triangle, purple square)
<end_action_sequence>"""


def test_a_models_recorded_align_reply_is_parsed_shown_in_its_prompt_and_run(tangram):
    from ive.agent import ExplorerContext, VLMExplorer
    from ive.perception import TANGRAM_MODEL_RELATIONS, describe_relations
    from ive.testing import ScriptedChatModel

    box = tool_box(["relation", "grid", "arrange", "align"], tangram.workspace)
    model = ScriptedChatModel([ALIGN_REPLY])
    observation = tangram.observe()
    explorer = VLMExplorer(model, tangram.objects, tools=box, relations=TANGRAM_MODEL_RELATIONS)
    seen = describe_relations(observation, workspace=tangram.workspace)
    proposal = explorer.propose(ExplorerContext(seen, observation))
    assert [str(s) for s in proposal.skills] == ["align(red large triangle, purple square)"]
    assert ("purple square", "Edge Contact", "red large triangle") in proposal.desired.edges
    prompt = model.requests[0].messages[0].text
    assert "`align(obj_a, obj_b)`" in prompt and "flush against an edge of obj_b" in prompt
    assert "- **Edge Contact**: Object A lies flat beside Object B" in prompt and "**Near**" not in prompt
    assert "Scene Graph Representation ([Stacked On, Edge Contact]) may differ" in prompt
    outcome = ActionTools(tangram, tangram.workspace, seed=0, tools=box).execute(proposal.skills[0])
    assert outcome.result is not None and outcome.result.picked == "red large triangle"


@pytest.mark.slow
def test_a_tangram_run_is_evaluated_reported_and_exported(finished_run, tmp_path):
    pytest.importorskip("pyarrow", reason="ive export needs the export extra")
    run = tmp_path / "run"  # a copy: the report is written into the run directory
    tools = ("relation", "grid", "arrange", "align")
    shutil.copytree(finished_run("random", preset="tangram", tools=tools, steps=8), run)
    runner = CliRunner()
    evaluated = runner.invoke(app, ["runs", "evaluate", str(run)])
    assert evaluated.exit_code == 0, evaluated.output
    assert "| tangram |" in evaluated.output and "| tangram-contact |" in evaluated.output
    reported = runner.invoke(app, ["report", str(run)])
    assert reported.exit_code == 0 and (run / "report.html").is_file()
    exported = runner.invoke(app, ["export", str(run), "--out", str(tmp_path / "lerobot")])
    assert exported.exit_code == 0, exported.output
    assert (tmp_path / "lerobot" / "meta" / "info.json").is_file()


TANGRAM_DESCRIBER_REPLY = """[Step 3: Final Scene Graph Output]
<start_graph>
Nodes: blue large triangle, cyan parallelogram, green medium triangle, orange small triangle, purple square, \
red large triangle, yellow small triangle
Relations: <purple square, Edge Contact, blue large triangle>, <orange small triangle, Stacked On, cyan parallelogram>
<end_graph>"""


def test_a_tangram_run_asks_its_models_for_the_tangrams_relations(tangram):
    """The paper's prompts, adapted: with ``--preset tangram`` a model describer is asked for Stacked On and Edge
    Contact (defined in its prompt) and its reply is read in them; the perception describer a model explorer
    reads writes the same relations; the paper's two are untouched elsewhere."""
    from ive.methods import config_for
    from ive.methods.loop.wiring import build_loop
    from ive.perception import TANGRAM_MODEL_RELATIONS, VOCABULARIES
    from ive.scene.memory import Memory
    from ive.testing import ScriptedChatModel

    agent = config_for("ive", preset="tangram").agent
    memory = Memory(relations=VOCABULARIES["tangram"].relations)
    describer_model = ScriptedChatModel([TANGRAM_DESCRIBER_REPLY])
    loop = build_loop(agent, tangram, memory, models={"describer": describer_model, "explorer": ScriptedChatModel([])})
    graph = loop.describer.describe(tangram.observe())
    assert graph.relations is TANGRAM_MODEL_RELATIONS
    assert set(graph.edges) == {
        ("blue large triangle", "Edge Contact", "purple square"),
        ("orange small triangle", "Stacked On", "cyan parallelogram"),
    }
    prompt = describer_model.requests[0].messages[0].text
    assert "- **Edge Contact**: " in prompt and "**Near**" not in prompt
    assert "Relations: <obj_a, Edge Contact, obj_b>" in prompt
    assert loop.explorer.relations is TANGRAM_MODEL_RELATIONS
    only_explorer = build_loop(agent, tangram, memory, models={"explorer": ScriptedChatModel([])})
    assert only_explorer.describer.describe(tangram.observe()).relations is TANGRAM_MODEL_RELATIONS
