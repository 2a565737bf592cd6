"""The Relation-Based Placement tool: ``move(obj_a, RELATION, obj_b)`` (paper, Appendix: Action Tools).

Stacked On the target, or beside it in one of four directions, as the images show them
(`ive.world.DIRECTIONS`, the one definition: To The Left Of is to the left in both views, In Front
Of nearer the front camera and lower in the top view).

Place: Stacked On the target's mask midpoint at its top + 0.01 m; beside: 0.08 m beyond the
target's footprint, or the nearest free spot still on that side (`ive.perception.drop_points`).
A spot beyond the workspace fails as *target out of reach*, one that is taken as *nothing free*:
the tool never drops an object onto a neighbour to make a placement happen. It also refuses,
before acting, stacking onto a target that has something on it (*target covered*) and placing an
object relative to the one resting on it (*target rests on the object*).

Check: Stacked On seen on the target (or, if it now hides the target, lying over the target's
earlier footprint above its top); beside: on the table, on the right side with that axis
dominant, within `RELATION_OFFSET` of the target.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.perception import (
    RELATION_OFFSET,
    DropPoint,
    ObjectGeometry,
    Perception,
    bbox_gap,
    rests_over,
    side_drop,
    side_window,
    stack_drop,
    support_of,
)
from ive.scene.graph import BEHIND, IN_FRONT_OF, STACKED_ON, TO_THE_LEFT_OF, TO_THE_RIGHT_OF
from ive.tools.outcomes import Failure, FailureKind
from ive.tools.skills import ChoiceParam, ObjectParam, Skill, ToolSpec
from ive.tools.tool import Beside, Effect, OnTop, Tool
from ive.world import DIRECTIONS

RELATIONS = (IN_FRONT_OF, BEHIND, TO_THE_LEFT_OF, TO_THE_RIGHT_OF, STACKED_ON)
"""The Relation-Based Placement tool's relations, in the paper's order and spelling."""


_RELATION_ALIASES = {
    "on": STACKED_ON,
    "ontopof": STACKED_ON,
    "stackedontopof": STACKED_ON,
    "stacked": STACKED_ON,
    "infront": IN_FRONT_OF,
    "frontof": IN_FRONT_OF,
    "behindof": BEHIND,
    "leftof": TO_THE_LEFT_OF,
    "toleft": TO_THE_LEFT_OF,
    "left": TO_THE_LEFT_OF,
    "rightof": TO_THE_RIGHT_OF,
    "toright": TO_THE_RIGHT_OF,
    "right": TO_THE_RIGHT_OF,
}

RELATION_TOOL = ToolSpec(
    name="relation",
    verb="move",
    params=(
        ObjectParam("obj_a"),
        ChoiceParam("RELATION", RELATIONS, tuple(sorted(_RELATION_ALIASES.items())), error_kind="unknown_relation"),
        ObjectParam("obj_b"),
    ),
    description=(
        "Moves one object to a position relative to another.",
        "Directions are as seen in the images: To The Left Of / To The Right Of is to the left / right in both "
        "views; In Front Of is nearer the front camera (lower in both views), Behind farther from it.",
    ),
    example=("white cup", STACKED_ON, "red plate"),
)


class RelationTool(Tool):
    """``move(obj_a, RELATION, obj_b)``: Stacked On, In Front Of, Behind, To The Left Of, To The Right Of."""

    @property
    def spec(self) -> ToolSpec:
        return RELATION_TOOL

    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        return place_relation(perception, moved, skill)

    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        return check_relation(before, after, skill, plan)

    def effect(self, skill: Skill) -> Effect:
        relation, target = skill.args
        return OnTop(target) if relation == STACKED_ON else Beside(target, relation)

    def kind(self, skill: Skill) -> str:
        return skill.args[0]

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj, relation, target) for target in objects if target != obj for relation in RELATIONS]

    def sample(self, obj: str, objects: Sequence[str], rng: np.random.Generator) -> Skill | None:
        others = [o for o in objects if o != obj]
        if not others:
            return None
        target = others[int(rng.integers(len(others)))]
        return self.spec.skill(obj, RELATIONS[int(rng.integers(len(RELATIONS)))], target)


def placement_target(perception: Perception, moved: ObjectGeometry, name: str) -> ObjectGeometry | Failure:
    """The object a skill places `moved` against, as the top view shows it, or why it cannot serve: it is not
    seen from above, or it rests on `moved` (it would ride along)."""
    target = perception.objects.get(name)
    if target is None or not target.visible:
        return Failure(FailureKind.TARGET_NOT_VISIBLE, f"target {name!r} is not seen from above")
    visible = [g for g in perception.objects.values() if g.visible]
    if support_of(target, visible, perception) == moved.name:
        return Failure(FailureKind.TARGET_ON_OBJECT, f"{target.name!r} rests on {moved.name!r}: it would ride along")
    return target


def place_relation(perception: Perception, moved: ObjectGeometry, skill: Skill) -> DropPoint | Failure:
    """Relation-Based Placement: Stacked On the target, or beside it in one direction."""
    relation, target_name = (skill.args + (None, None))[:2]
    if relation not in RELATIONS or target_name in (None, skill.obj):
        return Failure(
            FailureKind.BAD_SKILL, f"expected move(obj_a, RELATION, obj_b) with obj_b other than obj_a, got {skill}"
        )
    target = placement_target(perception, moved, target_name or "")
    if isinstance(target, Failure):
        return target
    visible = [g for g in perception.objects.values() if g.visible]
    if relation == STACKED_ON:
        covering = sorted(
            g.name for g in visible if g.name != moved.name and support_of(g, visible, perception) == target.name
        )
        if covering:
            message = f"{target.name!r} has {covering} on it: {moved.name!r} would land on that instead"
            return Failure(FailureKind.TARGET_COVERED, message)
        return stack_drop(perception, target)
    axis, sign = DIRECTIONS[relation]
    drop = side_drop(perception, moved, target, axis, sign)
    if drop is not None:
        return drop
    if not side_window(perception, moved, target, axis, sign).any():
        message = f"no room {relation} {target.name!r} inside the workspace for {moved.name!r}"
        return Failure(FailureKind.TARGET_OUT_OF_REACH, message)
    return Failure(FailureKind.NOTHING_FREE, f"no free spot {relation} {target.name!r} fits {moved.name!r}")


def check_relation(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
    """Stacked On seen on (or hiding) the target (fell, if it ended on the table); or on the table on the
    right side of it, nearby."""
    relation, target_name = skill.args
    moved = after.objects[skill.obj]
    visible = [g for g in after.objects.values() if g.visible]
    support = support_of(moved, visible, after)
    if relation == STACKED_ON:
        target_before = before.objects[target_name]
        if support == target_before.name:  # support_of only ever names a visible object
            return None
        if support is None and rests_over(moved, target_before, after):
            return None  # it hides the target: seen lying over it, above its old top
        if support is None:
            return Failure(FailureKind.OBJECT_FELL, f"{skill.obj!r} slid off {target_before.name!r} onto the table")
        return f"{skill.obj!r} is not on {target_before.name!r} but on {support!r}"
    target = after.objects.get(target_name)
    if target is None or not target.visible:
        return f"target {target_name!r} is no longer seen from above"
    if support is not None:
        return f"{skill.obj!r} landed on {support!r}"
    axis, sign = DIRECTIONS[relation]
    delta = np.subtract(moved.mask_midpoint, target.mask_midpoint)
    if sign * delta[axis] <= 0 or abs(delta[axis]) < abs(delta[1 - axis]):
        return f"{skill.obj!r} ended at offset ({delta[0]:+.3f}, {delta[1]:+.3f}) m from {target.name!r}"
    gap = bbox_gap(moved, target)
    if gap >= RELATION_OFFSET:
        return f"{skill.obj!r} ended {gap:.3f} m from {target.name!r}, beyond the {RELATION_OFFSET} m offset"
    return None
