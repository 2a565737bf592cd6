"""The Action Tools in the simulator: each skill puts the object where the evaluation oracle agrees.

The tools see only observations; ground-truth poses, contacts and the oracle are read here, in the
tests. Failures are provoked in the real simulator (a hidden object, a taken cell, a target at the
workspace edge, a dropped connection, real pick-places of the wrong thing), not by a fake robot.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

sim = pytest.importorskip("ive.sim")

from ive.perception import DROP_OFFSET, RELATION_OFFSET, DropPoint  # noqa: E402
from ive.tools import (  # noqa: E402
    DEFAULT_TOOLS,
    DIRECTIONS,
    ActionTools,
    ChoiceParam,
    FailureKind,
    InPlace,
    ObjectParam,
    RotateTool,
    Skill,
    Tool,
    ToolBox,
    ToolSpec,
    parse_skills,
)
from ive.tools.rotate import footprint_heading  # noqa: E402

FINE = "direction8"
INVERSE = {"In Front Of": "Behind", "Behind": "In Front Of", "To The Left Of": "To The Right Of"}
INVERSE |= {v: k for k, v in INVERSE.items()}


@pytest.fixture(scope="module")
def world():
    env = sim.TabletopEnv(preset="vima5", seed=0)
    yield env
    env.close()


@pytest.fixture
def env(world):
    world.reset(seed=0)  # a scene with room around its central object
    return world


def central_pair(env) -> tuple[str, str]:
    """The object farthest from the workspace centre (moved) and the one nearest to it (the target)."""
    poses = env.object_poses()
    ws = env.workspace
    centre = ((ws.x_min + ws.x_max) / 2, (ws.y_min + ws.y_max) / 2)
    by_distance = sorted(poses, key=lambda n: math.dist(poses[n].position[:2], centre))
    return by_distance[-1], by_distance[0]


def touching(env, name: str) -> set[str]:
    return {c.a if c.b == name else c.b for c in env.contacts() if name in (c.a, c.b)}


# --- each tool does what it says ------------------------------------------------------------------


@pytest.mark.parametrize("target_index", range(5))
def test_stacked_on_gives_a_stacked_pair_the_oracle_sees(env, target_index):
    target = env.objects[target_index]
    obj = next(n for n in reversed(env.objects) if n != target)
    top = env.object_poses()[target].extent_max[2]
    outcome = ActionTools(env).execute(Skill("relation", obj, ("Stacked On", target)))
    assert outcome.succeeded, outcome
    assert env.evaluation_graph().relation_between(obj, target) == (obj, "Stacked On", target)
    assert outcome.place_point[2] == pytest.approx(top + DROP_OFFSET, abs=0.004)  # drop height from depth


@pytest.mark.parametrize("relation", sorted(DIRECTIONS))
def test_each_direction_lands_on_the_right_side(env, relation):
    obj, target = central_pair(env)
    outcome = ActionTools(env).execute(Skill("relation", obj, (relation, target)))
    assert outcome.succeeded, outcome
    axis, sign = DIRECTIONS[relation]
    poses = env.object_poses()
    a, b = poses[obj], poses[target]
    gaps = [max(0.0, a.extent_min[k] - b.extent_max[k], b.extent_min[k] - a.extent_max[k]) for k in range(2)]
    assert 0.0 < math.hypot(*gaps) < RELATION_OFFSET  # beside it, not touching, and near enough to read as beside
    delta = [poses[obj].position[k] - poses[target].position[k] for k in range(2)]
    assert sign * delta[axis] > 0 and abs(delta[axis]) > abs(delta[1 - axis])
    edge = env.evaluation_graph(FINE).relation_between(obj, target)
    assert edge is not None and tuple(edge) in {(obj, relation, target), (target, INVERSE[relation], obj)}
    assert touching(env, obj) == {sim.oracle.TABLE}


SIDES = {  # (image axis: 0 = rows, 1 = columns, sign) of where the moved object must appear, in both views
    "To The Left Of": (1, -1),
    "To The Right Of": (1, +1),
    "In Front Of": (0, +1),  # nearer the front camera: lower in the top view and in the front view
    "Behind": (0, -1),
}


def centroid(view, object_id: int) -> np.ndarray:
    rows, cols = np.nonzero(view.mask(object_id))
    return np.array([rows.mean(), cols.mean()])


@pytest.mark.parametrize("relation", list(SIDES))
def test_directions_mean_what_the_images_show(world, relation):
    """move(white heart, DIRECTION, blue ring) puts the heart on that side of the ring in the top and the
    front view alike, as a person or a model looking at them names it."""
    axis, sign = SIDES[relation]
    for seed in range(8):  # a layout with room on that side of the ring
        world.reset(seed)
        outcome = ActionTools(world, seed=seed).execute(Skill("relation", "white heart", (relation, "blue ring")))
        if outcome.succeeded:
            break
    assert outcome.succeeded, outcome
    observation = world.observe()
    heart, ring = observation.objects["white heart"], observation.objects["blue ring"]
    for view in (observation.top, observation.front):
        offset = centroid(view, heart) - centroid(view, ring)
        assert sign * offset[axis] > 2, (view.name, relation, offset)  # on the named side, by whole pixels


def free_cells(env, rows: str = "BCD", columns: tuple[str, ...] | None = None) -> list[str]:
    """Cells (by default away from the edges) that no object's ground-truth extent reaches."""
    poses = env.object_poses().values()

    def clear(cell: str) -> bool:
        x0, x1, y0, y1 = env.workspace.cell_bounds(cell)
        return all(
            p.extent_max[0] < x0 or p.extent_min[0] > x1 or p.extent_max[1] < y0 or p.extent_min[1] > y1 for p in poses
        )

    inner = tuple(str(k) for k in range(2, 10))
    return [c for c in env.workspace.cells() if c[0] in rows and c[1:] in (columns or inner) and clear(c)]


@pytest.mark.parametrize("pick", [0, 1, 2])
def test_a_grid_move_lands_inside_its_cell(env, pick):
    obj, cell = env.objects[pick], free_cells(env)[pick * 3]
    outcome = ActionTools(env).execute(Skill("grid", obj, (cell,)))
    assert outcome.succeeded, outcome
    assert outcome.place_point[:2] == env.workspace.cell_center(cell)
    x, y, _ = env.object_poses()[obj].position
    assert env.workspace.cell_at(x, y) == cell


def test_a_grid_move_to_a_corner_cell_lands_inside_it_and_on_the_table(env):
    obj = env.objects[3]  # the red round, 13 cm: its centre cannot be at a corner cell's centre
    corners = [c for c in free_cells(env, rows="AE", columns=("1", "10"))]
    assert len(corners) >= 2
    tools = ActionTools(env)
    for cell in corners:
        outcome = tools.execute(Skill("grid", obj, (cell,)))
        assert outcome.succeeded, outcome
        assert outcome.place_point[:2] != env.workspace.cell_center(cell)
        assert env.workspace.cell_at(*env.object_poses()[obj].position[:2]) == cell
        assert touching(env, obj) == {sim.oracle.TABLE}


def test_arrange_moves_an_object_to_free_space_touching_nothing(env):
    obj, target = central_pair(env)
    tools = ActionTools(env, seed=1)
    assert tools.execute(Skill("relation", obj, ("Stacked On", target))).succeeded
    outcome = tools.execute(Skill("arrange", obj))
    assert outcome.succeeded, outcome
    assert touching(env, obj) == {sim.oracle.TABLE}
    assert not outcome.disturbed


def test_arranging_every_object_in_turn_leaves_each_touching_nothing(env):
    tools = ActionTools(env, seed=3)
    for obj in env.objects:
        before = env.object_poses()
        outcome = tools.execute(Skill("arrange", obj))
        assert outcome.succeeded, outcome
        assert touching(env, obj) == {sim.oracle.TABLE}
        after = env.object_poses()
        others = [n for n in env.objects if n != obj]
        assert all(math.dist(before[n].position, after[n].position) < 1e-3 for n in others)


@pytest.fixture
def half_stack(env):
    """The yellow block lying 3 cm off the white heart's centre: the heart still shows room for the
    suction cup (with VimaBench's sizes, an object stacked centred on another hides all but slivers)."""
    poses = env.object_poses()
    heart = poses["white heart"].position
    assert env.pick_place(poses["yellow block"].position[:2], (heart[0], heart[1] + 0.03)).picked == "yellow block"
    assert env.evaluation_graph().relation_between("yellow block", "white heart").relation == "Stacked On"
    return env


def test_arranging_a_base_carries_what_rests_on_it(half_stack):
    outcome = ActionTools(half_stack, seed=2).execute(Skill("arrange", "white heart"))
    assert outcome.succeeded, outcome
    assert half_stack.evaluation_graph().relation_between("yellow block", "white heart").relation == "Stacked On"
    assert touching(half_stack, "white heart") == {sim.oracle.TABLE, "yellow block"}


def test_arrange_is_reproducible_with_a_seed():
    points = []
    for _ in range(2):
        with sim.TabletopEnv(preset="vima5", seed=5) as world:
            points.append(ActionTools(world, seed=7).execute(Skill("arrange", world.objects[1])).place_point)
    assert points[0] == points[1]


# --- failures are outcomes ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hiding_world():
    """A 13 cm round stacked on a 7 cm block hides the block from the top camera."""
    objects = [sim.ObjectSpec("block", "yellow"), sim.ObjectSpec("round", "red"), sim.ObjectSpec("star", "green")]
    env = sim.TabletopEnv(objects=objects, seed=2)
    yield env
    env.close()


def test_a_stack_that_hides_its_base_is_seen_and_the_hidden_object_cannot_be_moved(hiding_world):
    env = hiding_world
    env.reset(seed=2)
    tools = ActionTools(env)
    stacked = tools.execute(Skill("relation", "red round", ("Stacked On", "yellow block")))
    assert stacked.succeeded, stacked  # seen lying over where the block was, although the block is hidden
    assert env.evaluation_graph().relation_between("red round", "yellow block") == (
        "red round",
        "Stacked On",
        "yellow block",
    )
    assert not tools.perceive().objects["yellow block"].visible
    hidden = tools.execute(Skill("grid", "yellow block", ("B2",)))
    assert hidden.failure == FailureKind.OBJECT_NOT_VISIBLE and hidden.result is None
    onto_hidden = tools.execute(Skill("relation", "green star", ("Stacked On", "yellow block")))
    assert onto_hidden.failure == FailureKind.TARGET_NOT_VISIBLE and onto_hidden.result is None


def test_an_object_showing_only_slivers_and_a_target_with_something_on_it_are_refused():
    objects = [sim.ObjectSpec("heart", "red"), sim.ObjectSpec("round", "blue"), sim.ObjectSpec("block", "yellow")]
    with sim.TabletopEnv(objects=objects, seed=0) as env:
        tools = ActionTools(env)
        assert tools.execute(Skill("relation", "blue round", ("Stacked On", "red heart"))).succeeded
        heart = tools.perceive().objects["red heart"]
        assert heart.visible and not heart.pickable  # the round leaves only its lobes' tips in view
        covered = tools.execute(Skill("grid", "red heart", ("B2",)))
        assert covered.failure == FailureKind.OBJECT_COVERED and covered.result is None
        onto_covered = tools.execute(Skill("relation", "yellow block", ("Stacked On", "red heart")))
        assert onto_covered.failure == FailureKind.TARGET_COVERED and "blue round" in onto_covered.message
        assert onto_covered.result is None


def test_moving_an_object_beside_the_one_on_top_of_it_is_refused(half_stack):
    refused = ActionTools(half_stack).execute(Skill("relation", "white heart", ("Behind", "yellow block")))
    assert refused.failure == FailureKind.TARGET_ON_OBJECT and refused.result is None


def test_an_object_under_another_shows_no_room_for_the_cup(env):
    obj, target = central_pair(env)
    tools = ActionTools(env)
    assert tools.execute(Skill("relation", obj, ("Stacked On", target))).succeeded
    refused = tools.execute(Skill("arrange", target))
    assert refused.failure == FailureKind.OBJECT_COVERED and refused.result is None


def test_a_cell_holding_another_object_has_nothing_free(env):
    poses = env.object_poses()
    occupied = env.workspace.cell_at(*poses["white heart"].position[:2])
    outcome = ActionTools(env).execute(Skill("grid", "green star", (occupied,)))  # no room beside the heart
    assert outcome.failure == FailureKind.NOTHING_FREE and outcome.result is None
    assert occupied in outcome.message


def test_beside_a_target_at_the_workspace_edge_is_out_of_reach(env):
    tools = ActionTools(env)
    assert tools.execute(Skill("grid", env.objects[0], ("E5",))).succeeded  # the row nearest the front camera
    beyond = tools.execute(Skill("relation", env.objects[1], ("In Front Of", env.objects[0])))
    assert beyond.failure == FailureKind.TARGET_OUT_OF_REACH and beyond.result is None
    assert tools.execute(Skill("grid", env.objects[2], ("C10",))).succeeded  # the column at the right edge
    beyond = tools.execute(Skill("relation", env.objects[3], ("To The Right Of", env.objects[2])))
    assert beyond.failure == FailureKind.TARGET_OUT_OF_REACH and beyond.result is None


def test_an_unknown_tool_an_unknown_object_and_a_malformed_skill_are_outcomes(env):
    tools = ActionTools(env)
    assert tools.execute(Skill("rotate", env.objects[0], ("90",))).failure == FailureKind.UNKNOWN_TOOL
    assert tools.execute(Skill("arrange", "purple unicorn")).failure == FailureKind.OBJECT_NOT_VISIBLE
    obj, other = env.objects[:2]
    for malformed in [
        Skill("relation", obj, ("Inside", other)),
        Skill("relation", obj, ("Behind", obj)),
        Skill("relation", obj, ()),
        Skill("grid", obj, ("F3",)),
    ]:
        assert tools.execute(malformed).failure == FailureKind.BAD_SKILL


def test_what_the_robot_actually_did_is_judged_against_the_skill(env):
    """Real pick-places that went wrong (the suction held nothing, another object, or dropped it off the
    table) judged by `verify` against the skill they were meant to execute."""
    tools = ActionTools(env)
    obj, other = env.objects[0], env.objects[1]
    skill = Skill("grid", obj, (free_cells(env)[0],))
    before = tools.perceive()
    plan = tools.plan(skill, before)
    assert isinstance(plan, DropPoint)

    empty = before.workspace.cell_center(free_cells(env)[1])
    nothing = tools.verify(skill, before, plan, env.pick_place(empty, plan.xy))
    assert nothing.failure == FailureKind.NOTHING_PICKED and not nothing.succeeded

    wrong = tools.verify(skill, before, plan, env.pick_place(before.objects[other].pick_point[:2], plan.xy))
    assert wrong.failure == FailureKind.PICKED_WRONG_OBJECT and repr(other) in wrong.message

    env.reset(seed=0)
    before = tools.perceive()
    off_table = env.pick_place(before.objects[obj].pick_point[:2], (env.workspace.x_max + 0.15, 0.0))
    fell = tools.verify(skill, before, plan, off_table)
    assert fell.failure == FailureKind.OBJECT_FELL and fell.result.left_workspace == (obj,)


def test_a_robot_fault_is_an_outcome():
    env = sim.TabletopEnv(preset="vima5", seed=0)
    tools = ActionTools(env)
    tools.perceive()  # the last camera frame stays available; the connection to the arm drops
    env.close()
    outcome = tools.execute(Skill("grid", env.objects[0], ("C5",)))
    assert outcome.failure == FailureKind.ROBOT_ERROR and not outcome.succeeded
    assert outcome.pick_point is not None and outcome.result is None


# --- a new tool: one object added to the tool box ----------------------------------------------------


class Shift(Tool):
    """Slides an object 5 cm in a direction: a tool written outside ive, through the public API only."""

    spec = ToolSpec(
        name="shift",
        verb="shift",
        params=(ObjectParam("obj_a"), ChoiceParam("DIRECTION", tuple(DIRECTIONS))),
        description=("Slides an object 5 cm in a direction.",),
        example=("red block", "Behind"),
    )

    def place(self, perception, moved, skill, rng):
        axis, sign = DIRECTIONS[skill.args[0]]
        xy = np.array(moved.mask_midpoint)
        xy[axis] += sign * 0.05
        return DropPoint(float(xy[0]), float(xy[1]), perception.workspace.table_z)

    def check(self, before, after, skill, plan):
        axis, sign = DIRECTIONS[skill.args[0]]
        step = sign * (after.objects[skill.obj].mask_midpoint[axis] - before.objects[skill.obj].mask_midpoint[axis])
        return None if step > 0.03 else f"moved {step:+.3f} m"

    def effect(self, skill):
        return InPlace()

    def skills(self, obj, objects):
        return [Skill("shift", obj, (direction,)) for direction in DIRECTIONS]


def test_a_tool_added_to_the_box_is_parsed_and_executed_with_no_change_elsewhere(env):
    box = ToolBox((*DEFAULT_TOOLS.tools, Shift()))
    obj, _ = central_pair(env)
    x, y, _ = env.object_poses()[obj].position
    towards_centre = "To The Right Of" if y < 0 else "To The Left Of"
    answer = f"1. shift({obj.replace(' ', '_')}, {towards_centre.lower()})"
    (skill,) = parse_skills(answer, env.objects, box).skills
    assert "4. `shift(obj_a, DIRECTION)`" in box.action_types_block()

    outcome = ActionTools(env, tools=box).execute(skill)
    assert outcome.succeeded, outcome
    moved_y = env.object_poses()[obj].position[1] - y
    assert moved_y == pytest.approx(0.05 if y < 0 else -0.05, abs=0.01)
    assert ActionTools(env).execute(skill).failure == FailureKind.UNKNOWN_TOOL  # the default box lacks it


def test_a_tool_box_holds_whole_tools():
    with pytest.raises(TypeError, match="holds whole tools"):
        DEFAULT_TOOLS.copy().register(Shift.spec)
    assert DEFAULT_TOOLS.copy().tools == DEFAULT_TOOLS.tools
    assert RELATION_OFFSET == 0.08  # the paper's offset, unchanged by the new tool


# --- the fourth tool: rotate ---------------------------------------------------------------------


@pytest.fixture
def elongated():
    """A scene whose letter E and pan show their heading from above (the vima5 shapes are near-round)."""
    specs = [sim.ObjectSpec("letter E", "green"), sim.ObjectSpec("pan", "red"), sim.ObjectSpec("block", "blue")]
    env = sim.TabletopEnv(objects=specs, seed=3)
    yield env
    env.close()


@pytest.mark.parametrize("degrees", [90.0, -45.0])
def test_rotate_turns_an_elongated_object_where_it_stands(elongated, degrees):
    box = ToolBox((*DEFAULT_TOOLS.tools, RotateTool()))
    tools = ActionTools(elongated, tools=box)
    start = tools.perceive().objects["green letter E"]
    (skill,) = parse_skills(f"rotate(green letter E, {degrees:g})", elongated.objects, box).skills
    outcome = tools.execute(skill)
    assert outcome.succeeded, outcome
    after = tools.perceive().objects["green letter E"]
    assert math.dist(start.mask_midpoint, after.mask_midpoint) < 0.03
    turned = (footprint_heading(after)[0] - footprint_heading(start)[0] - degrees + 90) % 180 - 90
    assert abs(turned) < 20  # the footprint's long axis turned by the degrees asked (modulo half a turn)


def test_rotate_sees_when_the_object_did_not_turn(elongated):
    class Stiff(RotateTool):
        def rotation(self, skill):  # a wrist that does not turn
            return 0.0

    tools = ActionTools(elongated, tools=ToolBox((*DEFAULT_TOOLS.tools, Stiff())))
    outcome = tools.execute(Skill("rotate", "green letter E", ("90",)))
    assert not outcome.succeeded and outcome.failure == FailureKind.MISPLACED
    assert "not +90" in outcome.message


def test_an_object_picked_off_centre_lands_where_the_tool_meant(env):
    """The cup holds the ring on its band, far from its centre; the tools plan the cup's point so the
    ring's centre still lands on the tool's point."""
    tools = ActionTools(env, seed=0)
    landed = []
    for cell in ("B3", "D8", "C5"):
        ring = tools.perceive().objects["blue ring"]
        grip_offset = math.dist(ring.pick_point[:2], ring.mask_midpoint)
        outcome = tools.execute(Skill("grid", "blue ring", (cell,)))
        if not outcome.succeeded:
            continue
        centre = env.object_poses()["blue ring"].position
        landed.append((grip_offset, math.dist(centre[:2], outcome.place_point[:2])))
        assert outcome.result.place_xy != pytest.approx(outcome.place_point[:2], abs=1e-3)  # the cup went elsewhere
    assert landed and all(grip > 0.02 and error < 0.01 for grip, error in landed), landed
