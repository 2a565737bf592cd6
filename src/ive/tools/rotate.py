"""The rotation tool: ``rotate(obj_a, DEGREES)`` turns an object where it stands.

Not one of the paper's three tools, and not in the default tool box: it is the worked example of
adding a tool (README, "Extending ive") and a primitive VimaBench's action space has (a rotation
per place pose). Positive degrees turn counter-clockwise as seen in the top view.

Place: the object's own mask midpoint, turned by DEGREES (`Tool.rotation`), so it comes down
where it was, on what it stood on. Check: still on the same support, its midpoint within
`ROTATE_DRIFT` of where it was, and, for an object elongated enough to show its heading from
above (`MIN_ELONGATION`), the long axis of its footprint turned by DEGREES within
`HEADING_TOLERANCE` (modulo half a turn: a footprint's axis has no front).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ive.perception import DropPoint, ObjectGeometry, Perception, support_of
from ive.tools.outcomes import Failure, FailureKind
from ive.tools.skills import NumberParam, ObjectParam, Skill, ToolSpec
from ive.tools.tool import Effect, InPlace, Tool

ROTATE_TOOL = ToolSpec(
    name="rotate",
    verb="rotate",
    params=(ObjectParam("obj_a"), NumberParam("DEGREES", -180.0, 180.0)),
    description=(
        "Turns an object where it stands by DEGREES about the vertical axis "
        "(positive: counter-clockwise as seen from above).",
    ),
    example=("green star", "90"),
)

ANGLES = (-135, -90, -45, 45, 90, 135, 180)
"""The turns (degrees) explorers draw from."""

ROTATE_DRIFT = 0.03
"""How far (m) the object's midpoint may end from where it was."""

MIN_ELONGATION = 1.3
"""Ratio of a footprint's principal spreads above which its heading is measured."""

HEADING_TOLERANCE = 20.0
"""How far (degrees) the measured turn of an elongated object may be from the one commanded."""


class RotateTool(Tool):
    """``rotate(obj_a, DEGREES)``: turn an object in place."""

    @property
    def spec(self) -> ToolSpec:
        return ROTATE_TOOL

    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        x, y = moved.mask_midpoint
        return DropPoint(x, y, moved.top_height)

    def rotation(self, skill: Skill) -> float:
        return math.radians(float(skill.args[0]))

    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        was, now = before.objects[skill.obj], after.objects[skill.obj]
        visible_before = [g for g in before.objects.values() if g.visible]
        visible_after = [g for g in after.objects.values() if g.visible]
        support_before = support_of(was, visible_before, before)
        support_after = support_of(now, visible_after, after)
        if support_after != support_before:
            where = f"on {support_after!r}" if support_after else "on the table"
            return Failure(FailureKind.MISPLACED, f"{skill.obj!r} ended {where}, not where it stood")
        drift = math.dist(was.mask_midpoint, now.mask_midpoint)
        if drift > ROTATE_DRIFT:
            return f"{skill.obj!r} moved {drift:.3f} m while turning (at most {ROTATE_DRIFT} m)"
        heading_before, elongation = footprint_heading(was)
        heading_after, _ = footprint_heading(now)
        if elongation >= MIN_ELONGATION:
            turned = _half_turn_difference(heading_after - heading_before)
            wanted = _half_turn_difference(float(skill.args[0]))
            if abs(_half_turn_difference(turned - wanted)) > HEADING_TOLERANCE:
                return f"{skill.obj!r} turned {turned:+.0f} degrees, not {wanted:+.0f}"
        return None

    def effect(self, skill: Skill) -> Effect:
        return InPlace()

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj, f"{angle:g}") for angle in ANGLES]


def footprint_heading(geometry: ObjectGeometry) -> tuple[float, float]:
    """The heading (degrees, counter-clockwise from +x seen from above) of the long axis of an object's
    visible points, and its elongation (ratio of the principal spreads; 1 for a round footprint)."""
    xy = geometry.points[:, :2]
    if len(xy) < 3:
        return 0.0, 1.0
    covariance = np.cov((xy - xy.mean(axis=0)).T)
    values, vectors = np.linalg.eigh(covariance)
    major = vectors[:, 1]
    elongation = math.sqrt(values[1] / values[0]) if values[0] > 0 else math.inf
    return math.degrees(math.atan2(major[1], major[0])), elongation


def _half_turn_difference(degrees: float) -> float:
    """`degrees` folded into (-90, 90]: a footprint's axis looks the same after half a turn."""
    folded = (degrees + 90.0) % 180.0 - 90.0
    return 90.0 if folded == -90.0 else folded
