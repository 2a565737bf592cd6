"""The Arranger: ``arrange(obj_a)`` moves an object to a clear area of the table (paper, Appendix).

Place: a seeded random spot of eroded free table, away from the edges
(`ive.perception.drop_points.arrange_drop`); *nothing free* when the object fits nowhere. Check:
on the table, inside the workspace, touching no other object (but what rides on it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.perception import DropPoint, ObjectGeometry, Perception, arrange_drop, support_of, within
from ive.tools.outcomes import Failure, FailureKind
from ive.tools.skills import ObjectParam, Skill, ToolSpec
from ive.tools.tool import Cleared, Effect, Tool

TOUCH_GAP = 0.005
"""After arrange, no other object's pixels may lie this close (m) to the moved object's."""

ARRANGE_TOOL = ToolSpec(
    name="arrange",
    verb="arrange",
    params=(ObjectParam("obj_a"),),
    description=("Pick up the objects and organize them in a clear area on the Workspace.",),
    example=("red block",),
)


class ArrangeTool(Tool):
    """``arrange(obj_a)``: put an object down alone on free table."""

    @property
    def spec(self) -> ToolSpec:
        return ARRANGE_TOOL

    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        drop = arrange_drop(perception, moved, rng)
        if drop is None:
            return Failure(FailureKind.NOTHING_FREE, f"no free table space fits {skill.obj!r} ({moved.radius:.3f} m)")
        return drop

    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        return check_arranged(before, after, skill, plan)

    def effect(self, skill: Skill) -> Effect:
        return Cleared()

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj)]


def check_arranged(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> str | None:
    """On the table, inside the workspace, touching no other object (but what rides on it)."""
    moved = after.objects[skill.obj]
    visible = [g for g in after.objects.values() if g.visible]
    if support_of(moved, visible, after) is not None:
        return f"{skill.obj!r} landed on another object"
    others = [g for g in visible if g.name != skill.obj and support_of(g, visible, after) != skill.obj]
    touching = [g.name for g in others if within(moved, g, TOUCH_GAP, after)]
    return None if not touching else f"{skill.obj!r} touches {touching}"
