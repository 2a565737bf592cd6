"""What a long downstream job reports as it goes (for progress bars): the stage, how far, and the last loss.

The library never prints: trainings and evaluations call an `OnStage` callback, and the CLI draws it with Rich.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class StageProgress:
    """One stage of a job (``encoder``, ``ive/predictor``, ``random/eval``, ...): `done` of `total` units.

    `unit` says what is counted (``steps``, ``transitions``, ``rollouts``); `loss` is the latest training loss.
    """

    stage: str
    done: int
    total: int
    unit: str = "steps"
    loss: float | None = None


OnStage = Callable[[StageProgress], None]


def silent(progress: StageProgress) -> None:
    """The callback that reports nowhere."""
