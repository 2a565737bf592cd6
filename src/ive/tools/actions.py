"""The Action Tools' executor: turn one `Skill` into a pick-place on a `Robot`, from perception, and check it.

Pick and place points come from the robot's own RGB-D observation (`ive.perception`: depth,
segmentation masks, camera model), never from simulator state, so the same tools drive a real arm
(`ive.world.Robot`). The tool of the skill (`ive.tools.tool.Tool`, found in the `ToolBox`) plans the
place point (where the object's centre, its footprint midpoint, should end) and judges the result;
this executor does what is common to every tool: find the object, refuse what cannot give the
intended result (an object that shows no surface wide enough for the suction cup is *object
covered*: the approach would meet its neighbour; a place point beyond the workspace is *target out
of reach*), pick at the object's top-surface point (`ObjectGeometry.pick_point`), command the cup's
place point so the object's centre lands on the tool's point although the cup holds it off-centre
(`cup_point`), re-observe, and check what the robot reports (it held the right object, it stayed on
the table and upright) before the tool's own check. Every execution returns a
`SkillOutcome`; failures are data for the Verifier, never exceptions that stop a run. This module
knows nothing of PyBullet, models or the evaluation oracle.
"""

from __future__ import annotations

import math

import numpy as np

from ive.perception import DropPoint, Perception, perceive
from ive.tools.catalog import DEFAULT_TOOLS
from ive.tools.outcomes import Failure, FailureKind, SkillOutcome
from ive.tools.skills import Skill
from ive.tools.tool import ToolBox
from ive.world import DEFAULT_WORKSPACE, PickPlaceResult, Robot, Workspace

__all__ = ["ActionTools", "cup_point"]


class ActionTools:
    """Executes skills on a robot: perceive, plan pick and place points, pick-place, re-observe, check.

    `tools` is the tool box whose tools plan and check each skill (the paper's three by default).
    `rng` (seeded) is handed to the tools for their random choices (the arranger's free spot).
    """

    def __init__(
        self, robot: Robot, workspace: Workspace = DEFAULT_WORKSPACE, seed: int = 0, tools: ToolBox = DEFAULT_TOOLS
    ) -> None:
        self.robot = robot
        self.workspace = workspace
        self.tools = tools
        self.rng = np.random.default_rng(seed)

    def perceive(self) -> Perception:
        """Observe the robot's world and measure it."""
        return perceive(self.robot.observe(), self.workspace)

    def plan(self, skill: Skill, perception: Perception) -> DropPoint | SkillOutcome:
        """The place point for `skill` in this view, or the failed outcome saying why there is none."""
        if skill.tool not in self.tools:
            return SkillOutcome(skill, False, FailureKind.UNKNOWN_TOOL, f"no executor for tool {skill.tool!r}")
        moved = perception.objects.get(skill.obj)
        if moved is None or not moved.visible:
            return SkillOutcome(skill, False, FailureKind.OBJECT_NOT_VISIBLE, f"{skill.obj!r} is not seen from above")
        if not moved.pickable:
            message = f"only slivers of {skill.obj!r} are seen from above: no room for the suction cup on it"
            return SkillOutcome(skill, False, FailureKind.OBJECT_COVERED, message)
        plan = self.tools.tool(skill).place(perception, moved, skill, self.rng)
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
        moved = before.objects[skill.obj]
        pick = moved.pick_point
        rotation = plan.rotation if plan.rotation is not None else self.tools.tool(skill).rotation(skill)
        cup = cup_point(plan.xy, pick[:2], moved.mask_midpoint, rotation)
        try:
            result = self.robot.pick_place(pick[:2], cup, rotation)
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
        problem = self.tools.tool(skill).check(before, after, skill, plan)
        if problem is not None:
            if isinstance(problem, Failure):
                return outcome(problem.kind, problem.message + (", toppling over" if toppled else ""))
            if toppled:
                return outcome(FailureKind.OBJECT_TOPPLED, f"{skill.obj!r} toppled over: {problem}")
            return outcome(FailureKind.MISPLACED, problem)
        notes = [f"{skill.obj!r} tilted over"] if toppled else []  # e.g. lying aslant in a bowl, still on it
        notes += [f"{n!r} fell off the workspace" for n in result.left_workspace if n != skill.obj]
        return outcome(None, "ok" if not notes else f"ok, but {', '.join(notes)}")


def cup_point(
    target: tuple[float, float], grip: tuple[float, float], centre: tuple[float, float], rotation: float
) -> tuple[float, float]:
    """Where the cup must go for the object's centre to end at `target`, gripped at `grip` while its
    centre was at `centre`, and turned by `rotation` (rad) about the cup on the way: the object keeps
    its offset from the cup, so the cup goes to ``target + R(rotation) (grip - centre)``."""
    dx, dy = grip[0] - centre[0], grip[1] - centre[1]
    cos, sin = math.cos(rotation), math.sin(rotation)
    return (target[0] + cos * dx - sin * dy, target[1] + sin * dx + cos * dy)


def _xyz(plan: DropPoint) -> tuple[float, float, float]:
    return (plan.x, plan.y, plan.z)
