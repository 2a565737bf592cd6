"""The edge-alignment tool (the paper's tangram appendix): ``align(obj_a, obj_b)`` turns a flat piece about z and
puts one of its edges flush against an edge of another piece.

Place: the outlines of both pieces and of every other visible object from the top view's masks
(`ive.perception.polygons.outline`), then `ive.tools.alignment.best_alignment` over every pair of their edges;
the plan carries its own turn (`DropPoint.rotation`) and is executed as one pick-place. It refuses a target it
does not see, one resting on the moved piece, and a scene where no placement touches the target without
covering a piece (*nothing free*). Check: the moved piece lies on the table (on nothing, nor perched on an
edge: `ive.perception.relations.perched_on`) and its outline touches the target's along at least `CHECK_SHARE`
of the contact the plan expected.

Not in the default tool box: the tangram preset brings it (`--preset tangram`: tools align, grid, arrange).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ive.perception import DropPoint, ObjectGeometry, Perception, support_of
from ive.perception.drop_points import DROP_OFFSET
from ive.perception.polygons import centroid, outline
from ive.perception.relations import perched_on
from ive.tools.alignment import best_alignment, contact_length
from ive.tools.outcomes import Failure, FailureKind
from ive.tools.relation import placement_target
from ive.tools.skills import ObjectParam, Skill, ToolSpec
from ive.tools.tool import Effect, Tool, Touching

ALIGN_TOOL = ToolSpec(
    name="align",
    verb="align",
    params=(ObjectParam("obj_a"), ObjectParam("obj_b")),
    description=(
        "Turns obj_a about the vertical axis and puts one of its edges flush against an edge of obj_b, on the "
        "table (the pair of edges that touch longest without covering another piece).",
    ),
    example=("red large triangle", "purple square"),
)

CHECK_SHARE = 0.5
"""The share of the planned contact length the pieces must be seen touching along afterwards."""

CHECK_TOLERANCE = 0.006
"""Two outlines seen closer than this (m) touch in the check: a pixel and a half of the top camera."""


@dataclass(frozen=True)
class AlignPlan(DropPoint):
    """A place point that puts the moved piece against the target: the contact (m) the plan expects."""

    contact: float = 0.0


class AlignTool(Tool):
    """``align(obj_a, obj_b)``: obj_a's edge flush against obj_b's, turned as needed."""

    @property
    def spec(self) -> ToolSpec:
        return ALIGN_TOOL

    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        target_name = skill.args[0] if skill.args else None
        if target_name in (None, skill.obj):
            message = f"expected align(obj_a, obj_b) with obj_b other than obj_a, got {skill}"
            return Failure(FailureKind.BAD_SKILL, message)
        target = placement_target(perception, moved, target_name or "")
        if isinstance(target, Failure):
            return target
        visible = [g for g in perception.objects.values() if g.visible]
        source, goal = self._outline(perception, moved), self._outline(perception, target)
        if source is None or goal is None:
            return Failure(FailureKind.OBJECT_NOT_VISIBLE, f"no outline of {moved.name!r} or {target.name!r}")
        others = [self._outline(perception, g) for g in visible if g.name not in (moved.name, target.name)]
        best = best_alignment(source, goal, [o for o in others if o is not None])
        if best is None:
            return Failure(FailureKind.NOTHING_FREE, f"no edge of {moved.name!r} fits against {target.name!r}")
        offset = np.subtract(moved.mask_midpoint, centroid(source))  # the executor places the mask midpoint
        c, s = math.cos(best.rotation), math.sin(best.rotation)
        x = best.centre[0] + c * offset[0] - s * offset[1]
        y = best.centre[1] + s * offset[0] + c * offset[1]
        return AlignPlan(x, y, moved.top_height + DROP_OFFSET, rotation=best.rotation, contact=best.contact)

    @staticmethod
    def _outline(perception: Perception, geometry: ObjectGeometry) -> np.ndarray | None:
        return outline(geometry.mask, perception.points, perception.pixel_pitch)

    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        target_name = skill.args[0]
        moved, target = after.objects[skill.obj], after.objects.get(target_name)
        if target is None or not target.visible:
            return f"target {target_name!r} is no longer seen from above"
        visible = [g for g in after.objects.values() if g.visible]
        support = support_of(moved, visible, after) or perched_on(skill.obj, after, after.objects)
        if support is not None:
            return f"{skill.obj!r} landed on {support!r}"
        source, goal = self._outline(after, moved), self._outline(after, target)
        if source is None or goal is None:
            return f"no outline of {skill.obj!r} or {target_name!r} afterwards"
        expected = plan.contact if isinstance(plan, AlignPlan) else 0.0
        touching = contact_length(source, goal, CHECK_TOLERANCE)
        if touching < CHECK_SHARE * expected or touching <= 0:
            return f"{skill.obj!r} touches {target_name!r} along {touching:.3f} m, not the {expected:.3f} m planned"
        return None

    def effect(self, skill: Skill) -> Effect:
        return Touching(skill.args[0])

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj, target) for target in objects if target != obj]
