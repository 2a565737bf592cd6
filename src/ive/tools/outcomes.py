"""What executing a skill came to: `SkillOutcome`, and why a skill failed (`FailureKind`, `Failure`).

Failures are data for the Verifier and the run store, never exceptions that stop a run. This
module knows nothing of perception, robots' internals or any tool in particular.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from ive.tools.skills import Skill
from ive.world import PickPlaceResult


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
class Failure:
    """A placement that cannot be planned, or a result that is not what was meant, with its reason."""

    kind: FailureKind
    message: str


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
