"""What the loop writes into the run store for one interaction: its action key, outcome and model calls."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from ive.agent.types import ModelCall
from ive.models.accounting import ModelCallRecord
from ive.runs.recorder import pick_place_key, robot_record
from ive.runs.store import CallRecord
from ive.tools import SkillOutcome
from ive.world import Workspace


def action_key(outcome: SkillOutcome, workspace: Workspace) -> str:
    """The discrete action the metrics count: pick cell > place cell (``"noop"`` if nothing was executed)."""
    result = outcome.result
    if result is None:
        return "noop"
    return pick_place_key(result.pick_xy, result.place_xy, workspace)


def outcome_record(outcome: SkillOutcome) -> dict[str, Any]:
    """A skill outcome as JSON: success, failure kind, message, points and what the robot reported."""
    return {
        "succeeded": outcome.succeeded,
        "failure": str(outcome.failure) if outcome.failure is not None else None,
        "message": outcome.message,
        "pick_point": list(outcome.pick_point) if outcome.pick_point is not None else None,
        "place_point": list(outcome.place_point) if outcome.place_point is not None else None,
        **robot_record(outcome.result),
        "disturbed": list(outcome.disturbed),
    }


def call_record(call: ModelCall, cycle: int, step: int | None) -> CallRecord:
    """One model call as the store accounts it: prompt text, image hashes, reply, tokens, latency, cost
    (a failed call's latency too: `ive.agent.conversation.FailedModelCall`)."""
    record = ModelCallRecord.of(call)
    latency = getattr(call, "latency_s", None)
    if call.completion is None and isinstance(latency, int | float):
        record = replace(record, latency_s=float(latency))
    return CallRecord.at(record, cycle, step)


def cycles_text(count: int) -> str:
    return f"{count} cycle" if count == 1 else f"{count} cycles"
