"""The Action Tools: turn one `Skill` into a pick-place on a `Robot`, from perception, and check what happened.

Pick and place points come from the robot's own RGB-D observation (`ive.perception`: depth,
segmentation masks, camera model), never from simulator state, so the same tools drive a real arm
(`ive.world.Robot` says how a UR5e would implement the protocol). Every execution returns a
`SkillOutcome`; failures are data for the Verifier, never exceptions that stop a run. This module
knows nothing of PyBullet, models or the evaluation oracle.

Directions, in the workspace (robot base) frame, as the evaluation oracle's fine level reads them
(`ive.sim.oracle`: the larger centre offset decides the word) and as the paper's offsets put them
(x-offset for left/right, y-offset for front/behind). Both simulated cameras show +y to the right
and +x downwards (the top camera's rows follow x; the front camera looks back from beyond x = 0.75),
so the words do not follow the images' own left/right:

===================  ==========  ===========================  =====================  ===================
relation             axis, sign  the moved object ends at     in both camera images  on the region grid
===================  ==========  ===========================  =====================  ===================
``In Front Of``      y, -        smaller y than the target    left of it             towards column 1
``Behind``           y, +        larger y                     right of it            towards column 10
``To The Left Of``   x, -        smaller x (nearer the base)  above it               towards row A
``To The Right Of``  x, +        larger x                     below it               towards row E
===================  ==========  ===========================  =====================  ===================

Pick: the moved object's top-surface point (`ObjectGeometry.pick_point`). Place: the drop-point rules
of `ive.perception.drop_points` (Stacked On: target midpoint, its top + 0.01 m; beside: 0.08 m beyond
the target's footprint, or the nearest free spot still on that side; grid: the cell centre or the
nearest free spot inside the cell; arrange: a seeded random spot of eroded free table). A skill whose
spot is beyond the workspace fails as *target out of reach*; one whose spot is taken, as *nothing
free*: the tools never drop an object onto a neighbour to make a placement happen. They also refuse,
before acting, what cannot give the intended result: moving an object that shows no surface wide
enough for the suction cup (*object covered*: the approach would meet its neighbour), stacking onto
a target that has something on it (*target covered*: the object would land on that instead), and
placing an object relative to the one resting on it (*target rests on the object*).

Success is checked by re-observing: the robot held the right object, it stayed on the table and
upright, and perception sees the intended result: Stacked On seen on the target (or, if it now hides
the target, lying over the target's earlier footprint above its top); beside: on the table, on the
right side with that axis dominant, within `RELATION_OFFSET` of the target; grid: its mask midpoint in
the cell; arrange: on the table touching nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ive.perception import (
    RELATION_OFFSET,
    DropPoint,
    ObjectGeometry,
    Perception,
    arrange_drop,
    bbox_gap,
    cell_drop,
    perceive,
    rests_over,
    side_drop,
    side_window,
    stack_drop,
    support_of,
    within,
)
from ive.tools.skills import BEHIND, IN_FRONT_OF, STACKED_ON, TO_THE_LEFT_OF, TO_THE_RIGHT_OF, Skill
from ive.world import DEFAULT_WORKSPACE, PickPlaceResult, Robot, Workspace

__all__ = [
    "DIRECTIONS",
    "RELATION_OFFSET",
    "TOUCH_GAP",
    "ActionTools",
    "Check",
    "Failure",
    "FailureKind",
    "Placement",
    "SkillOutcome",
    "check_arranged",
    "check_cell",
    "check_relation",
    "place_in_cell",
    "place_relation",
]

DIRECTIONS: dict[str, tuple[int, int]] = {
    IN_FRONT_OF: (1, -1),
    BEHIND: (1, +1),
    TO_THE_LEFT_OF: (0, -1),
    TO_THE_RIGHT_OF: (0, +1),
}
"""Relation -> (workspace axis 0 = x / 1 = y, sign): see the module docstring's table."""

TOUCH_GAP = 0.005
"""After arrange, no other object's pixels may lie this close (m) to the moved object's."""


class FailureKind(StrEnum):
    """Why a skill did not do what it said."""

    OBJECT_NOT_VISIBLE = "object not visible"
    OBJECT_COVERED = "object covered"
    TARGET_NOT_VISIBLE = "target not visible"
    TARGET_COVERED = "target covered"
    TARGET_ON_OBJECT = "target rests on the object"
    NOTHING_FREE = "nothing free"
    TARGET_OUT_OF_REACH = "target out of reach"
    NOTHING_PICKED = "nothing picked"
    PICKED_WRONG_OBJECT = "picked the wrong object"
    OBJECT_FELL = "object fell"
    OBJECT_TOPPLED = "object toppled"
    MISPLACED = "did not end where intended"
    UNKNOWN_TOOL = "unknown tool"
    BAD_SKILL = "malformed skill"
    ROBOT_ERROR = "robot error"


@dataclass(frozen=True)
class SkillOutcome:
    """What executing one skill did.

    Attributes:
        skill: the skill executed.
        succeeded: the robot moved the right object and perception sees the intended result.
        failure: why not (None on success).
        message: a sentence for the transition history ("ok", or what went wrong, with numbers).
        pick_point: (x, y, z) picked at (top surface), or None if it never got that far.
        place_point: (x, y, z) placed at; z is the recorded drop height (table height off stacks).
        result: the robot's own report, or None if nothing was executed.
        disturbed: other objects the robot reports moved, toppled or knocked off the table.
    """

    skill: Skill
    succeeded: bool
    failure: FailureKind | None = None
    message: str = "ok"
    pick_point: tuple[float, float, float] | None = None
    place_point: tuple[float, float, float] | None = None
    result: PickPlaceResult | None = None
    disturbed: tuple[str, ...] = ()

    def __str__(self) -> str:
        return f"{self.skill}: {'ok' if self.succeeded else f'failed ({self.failure}): {self.message}'}"


@dataclass(frozen=True)
class Failure:
    """A placement that cannot be planned, with its reason."""

    kind: FailureKind
    message: str


Placement = Callable[[Perception, ObjectGeometry, Skill], "DropPoint | Failure"]
"""Plans a place point for a skill's object from the current perception."""

Check = Callable[[Perception, Perception, Skill, DropPoint], "Failure | str | None"]
"""After execution, given the views before and after: None if the intended result is seen, else what is
wrong (a bare message is a `FailureKind.MISPLACED`)."""


class ActionTools:
    """Executes skills on a robot: perceive, plan pick and place points, pick-place, re-observe, check.

    `placements` and `checks` map tool names to their planners; `register` adds a tool's pair, so a
    tool added to the skill language gets an executor without touching the others. `rng` (seeded)
    draws the arranger's random free spot.
    """

    def __init__(self, robot: Robot, workspace: Workspace = DEFAULT_WORKSPACE, seed: int = 0) -> None:
        self.robot = robot
        self.workspace = workspace
        self.rng = np.random.default_rng(seed)
        self.placements: dict[str, Placement] = {
            "relation": place_relation,
            "grid": place_in_cell,
            "arrange": self._place_arranged,
        }
        self.checks: dict[str, Check] = {"relation": check_relation, "grid": check_cell, "arrange": check_arranged}

    def register(self, tool: str, placement: Placement, check: Check) -> None:
        """Give a (new) tool its placement planner and its success check."""
        self.placements[tool] = placement
        self.checks[tool] = check

    def perceive(self) -> Perception:
        """Observe the robot's world and measure it."""
        return perceive(self.robot.observe(), self.workspace)

    def plan(self, skill: Skill, perception: Perception) -> DropPoint | SkillOutcome:
        """The place point for `skill` in this view, or the failed outcome saying why there is none."""
        if skill.tool not in self.placements:
            return SkillOutcome(skill, False, FailureKind.UNKNOWN_TOOL, f"no executor for tool {skill.tool!r}")
        moved = perception.objects.get(skill.obj)
        if moved is None or not moved.visible:
            return SkillOutcome(skill, False, FailureKind.OBJECT_NOT_VISIBLE, f"{skill.obj!r} is not seen from above")
        if not moved.pickable:
            message = f"only slivers of {skill.obj!r} are seen from above: no room for the suction cup on it"
            return SkillOutcome(skill, False, FailureKind.OBJECT_COVERED, message)
        plan = self.placements[skill.tool](perception, moved, skill)
        if isinstance(plan, Failure):
            return SkillOutcome(skill, False, plan.kind, plan.message, moved.pick_point)
        if not self.workspace.contains(plan.x, plan.y):
            message = f"place point ({plan.x:.3f}, {plan.y:.3f}) is outside the workspace"
            return SkillOutcome(skill, False, FailureKind.TARGET_OUT_OF_REACH, message, moved.pick_point, _xyz(plan))
        return plan

    def execute(self, skill: Skill) -> SkillOutcome:
        """Run one skill to completion and report it; never raises for a failed skill or a robot fault."""
        before = self.perceive()
        plan = self.plan(skill, before)
        if isinstance(plan, SkillOutcome):
            return plan
        pick = before.objects[skill.obj].pick_point
        try:
            result = self.robot.pick_place(pick[:2], plan.xy)
        except Exception as error:  # a real arm's driver can fail in many ways; the run goes on
            message = f"{type(error).__name__}: {error}"
            return SkillOutcome(skill, False, FailureKind.ROBOT_ERROR, message, pick, _xyz(plan))
        return self.verify(skill, before, plan, result)

    def verify(self, skill: Skill, before: Perception, plan: DropPoint, result: PickPlaceResult) -> SkillOutcome:
        """Judge a pick-place the robot did for `skill` (planned in `before`) by its report and a new view."""
        pick = before.objects[skill.obj].pick_point
        disturbed = tuple(sorted((set(result.moved) | set(result.toppled) | set(result.left_workspace)) - {skill.obj}))

        def outcome(kind: FailureKind | None, message: str) -> SkillOutcome:
            return SkillOutcome(skill, kind is None, kind, message, pick, _xyz(plan), result, disturbed)

        if result.picked is None:
            return outcome(FailureKind.NOTHING_PICKED, f"the suction held nothing at ({pick[0]:.3f}, {pick[1]:.3f})")
        if result.picked != skill.obj:
            return outcome(FailureKind.PICKED_WRONG_OBJECT, f"picked {result.picked!r} instead of {skill.obj!r}")
        if skill.obj in result.left_workspace:
            return outcome(FailureKind.OBJECT_FELL, f"{skill.obj!r} fell off the workspace")
        toppled = skill.obj in result.toppled
        after = self.perceive()
        moved = after.objects.get(skill.obj)
        if moved is None or not moved.visible:
            return outcome(FailureKind.MISPLACED, f"{skill.obj!r} is no longer seen from above")
        problem = self.checks[skill.tool](before, after, skill, plan)
        if problem is not None:
            if isinstance(problem, Failure):
                return outcome(problem.kind, problem.message + (", toppling over" if toppled else ""))
            if toppled:
                return outcome(FailureKind.OBJECT_TOPPLED, f"{skill.obj!r} toppled over: {problem}")
            return outcome(FailureKind.MISPLACED, problem)
        notes = [f"{skill.obj!r} tilted over"] if toppled else []  # e.g. lying aslant in a bowl, still on it
        notes += [f"{n!r} fell off the workspace" for n in result.left_workspace if n != skill.obj]
        return outcome(None, "ok" if not notes else f"ok, but {', '.join(notes)}")

    def _place_arranged(self, perception: Perception, moved: ObjectGeometry, skill: Skill) -> DropPoint | Failure:
        drop = arrange_drop(perception, moved, self.rng)
        if drop is None:
            return Failure(FailureKind.NOTHING_FREE, f"no free table space fits {skill.obj!r} ({moved.radius:.3f} m)")
        return drop


def _xyz(plan: DropPoint) -> tuple[float, float, float]:
    return (plan.x, plan.y, plan.z)


# --- placements ----------------------------------------------------------------------------------


def place_relation(perception: Perception, moved: ObjectGeometry, skill: Skill) -> DropPoint | Failure:
    """Relation-Based Placement: Stacked On the target, or beside it in one direction."""
    if skill.relation not in (STACKED_ON, *DIRECTIONS) or skill.target in (None, skill.obj):
        return Failure(
            FailureKind.BAD_SKILL, f"expected move(obj_a, RELATION, obj_b) with obj_b other than obj_a, got {skill}"
        )
    target = perception.objects.get(skill.target or "")
    if target is None or not target.visible:
        return Failure(FailureKind.TARGET_NOT_VISIBLE, f"target {skill.target!r} is not seen from above")
    visible = [g for g in perception.objects.values() if g.visible]
    if support_of(target, visible, perception) == moved.name:
        return Failure(FailureKind.TARGET_ON_OBJECT, f"{target.name!r} rests on {moved.name!r}: it would ride along")
    if skill.relation == STACKED_ON:
        covering = sorted(
            g.name for g in visible if g.name != moved.name and support_of(g, visible, perception) == target.name
        )
        if covering:
            message = f"{target.name!r} has {covering} on it: {moved.name!r} would land on that instead"
            return Failure(FailureKind.TARGET_COVERED, message)
        return stack_drop(perception, target)
    axis, sign = DIRECTIONS[skill.relation or ""]
    drop = side_drop(perception, moved, target, axis, sign)
    if drop is not None:
        return drop
    if not side_window(perception, moved, target, axis, sign).any():
        message = f"no room {skill.relation} {target.name!r} inside the workspace for {moved.name!r}"
        return Failure(FailureKind.TARGET_OUT_OF_REACH, message)
    return Failure(FailureKind.NOTHING_FREE, f"no free spot {skill.relation} {target.name!r} fits {moved.name!r}")


def place_in_cell(perception: Perception, moved: ObjectGeometry, skill: Skill) -> DropPoint | Failure:
    """Region-Based Placement: the cell centre, or a free spot inside the cell."""
    cell = skill.cell or ""
    if cell not in perception.workspace.cells():
        return Failure(FailureKind.BAD_SKILL, f"expected a grid cell A1..E10, got {skill}")
    drop = cell_drop(perception, moved, cell)
    if drop is None:
        return Failure(FailureKind.NOTHING_FREE, f"no free spot in cell {cell} for {skill.obj!r}")
    return drop


# --- checks --------------------------------------------------------------------------------------


def check_relation(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
    """Stacked On seen on (or hiding) the target (fell, if it ended on the table); or on the table on the
    right side of it, nearby."""
    moved = after.objects[skill.obj]
    visible = [g for g in after.objects.values() if g.visible]
    support = support_of(moved, visible, after)
    if skill.relation == STACKED_ON:
        target_before = before.objects[skill.target or ""]
        if support == target_before.name:  # as is_stacked_on: support_of only ever names a visible object
            return None
        if support is None and rests_over(moved, target_before, after):
            return None  # it hides the target: seen lying over it, above its old top
        if support is None:
            return Failure(FailureKind.OBJECT_FELL, f"{skill.obj!r} slid off {target_before.name!r} onto the table")
        return f"{skill.obj!r} is not on {target_before.name!r} but on {support!r}"
    target = after.objects.get(skill.target or "")
    if target is None or not target.visible:
        return f"target {skill.target!r} is no longer seen from above"
    if support is not None:
        return f"{skill.obj!r} landed on {support!r}"
    axis, sign = DIRECTIONS[skill.relation or ""]
    delta = np.subtract(moved.mask_midpoint, target.mask_midpoint)
    if sign * delta[axis] <= 0 or abs(delta[axis]) < abs(delta[1 - axis]):
        return f"{skill.obj!r} ended at offset ({delta[0]:+.3f}, {delta[1]:+.3f}) m from {target.name!r}"
    gap = bbox_gap(moved, target)
    if gap >= RELATION_OFFSET:
        return f"{skill.obj!r} ended {gap:.3f} m from {target.name!r}, beyond the {RELATION_OFFSET} m offset"
    return None


def check_cell(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> str | None:
    """The moved object's mask midpoint lies in the cell."""
    x, y = after.objects[skill.obj].mask_midpoint
    cell = after.workspace.cell_at(x, y)
    return None if cell == skill.cell else f"{skill.obj!r} ended in {cell or 'no cell'} at ({x:.3f}, {y:.3f})"


def check_arranged(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> str | None:
    """On the table, inside the workspace, touching no other object (but what rides on it)."""
    moved = after.objects[skill.obj]
    visible = [g for g in after.objects.values() if g.visible]
    if support_of(moved, visible, after) is not None:
        return f"{skill.obj!r} landed on another object"
    others = [g for g in visible if g.name != skill.obj and support_of(g, visible, after) != skill.obj]
    touching = [g.name for g in others if within(moved, g, TOUCH_GAP, after)]
    return None if not touching else f"{skill.obj!r} touches {touching}"
