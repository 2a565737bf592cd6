"""The test sets of the downstream protocol, fixed before any model is trained and independent of every explorer and
training seed: goal sets for the policies, the structured transition set for the world model, and the baselines
every policy table carries (chance and oracle replay).

- `GoalSet`: goals with a name (``fixed seed 0``: from explorer seed 0's first layout, the paper's fixed
  initial observation, which every method of that seed starts from; ``unseen``: on layouts no run can draw;
  ``validation``: on other reserved layouts, for choosing sizes and steps, never reported as a result).
  `fixed_goals`, `layout_goals` make them; `save_goal_set` / `load_goal_set` keep them (a pickle of the goals
  beside a JSON listing that the tables print).
- `structured_set`: transitions no explorer made, of the kinds where diversity should matter to a world model:
  stacks of two and three and a stack beside a third object, built by the ground-truth planner on reserved
  layouts, several relations in a row without a reset (so multi-step rollouts have chains to follow).
- `baselines`: chance and oracle replay on a goal set, `trials` rollouts per goal.

Knows nothing of torch or explorers' data.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ive.world import GroundTruth

from .config import DownstreamError, reserved_seed
from .data import TransitionSet
from .goals import ChancePolicy, Goal, GroundTruthPlanner, OracleReplay, evaluate, make_goals, sample_spec
from .progress import OnStage, StageProgress, silent

GOALS_VERSION = 1


@dataclass
class GoalSet:
    """Named goals, each with the layout it starts from."""

    name: str
    goals: list[Goal]

    def records(self) -> list[dict[str, Any]]:
        return [goal.record() for goal in self.goals]

    @property
    def layouts(self) -> list[int]:
        return sorted({goal.layout for goal in self.goals})


def fixed_goals(world: GroundTruth, layout: int, count: int, test_seed: int, name: str) -> GoalSet:
    """`count` goals from one layout (an explorer seed's first: the fixed initial observation)."""
    rng = np.random.default_rng([test_seed, layout % 2**32, 1601])
    return GoalSet(name, make_goals(world, layout, count, rng))


def layout_goals(world: GroundTruth, purpose: str, test_seed: int, layouts: int, per_layout: int, name: str) -> GoalSet:
    """`per_layout` goals on each of `layouts` reserved layouts (`reserved_seed(purpose, test_seed, i)`)."""
    goals: list[Goal] = []
    for i in range(layouts):
        layout = reserved_seed(purpose, test_seed, i)
        goals += make_goals(world, layout, per_layout, np.random.default_rng([test_seed, i, 1602]))
    return GoalSet(name, goals)


def save_goal_set(goal_set: GoalSet, directory: Path) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    stem = goal_set.name.replace(" ", "-")
    temporary = directory / f"{stem}.partial.pkl"
    with temporary.open("wb") as handle:
        pickle.dump({"version": GOALS_VERSION, "name": goal_set.name, "goals": goal_set.goals}, handle)
    temporary.replace(directory / f"{stem}.pkl")
    listing = directory / f"{stem}.json"
    listing.write_text(json.dumps({"name": goal_set.name, "goals": goal_set.records()}, indent=2) + "\n")
    return listing


def load_goal_set(directory: Path, name: str) -> GoalSet | None:
    """The goal set `save_goal_set` wrote under `name`, or None when there is none."""
    path = directory / f"{name.replace(' ', '-')}.pkl"
    if not path.is_file():
        return None
    try:
        with path.open("rb") as handle:
            record = pickle.load(handle)
        if record.get("version") != GOALS_VERSION:
            raise DownstreamError(f"{path} was written by another version of ive: delete it to rebuild the goals")
        return GoalSet(record["name"], list(record["goals"]))
    except (OSError, pickle.UnpicklingError, EOFError, KeyError, AttributeError, TypeError) as error:
        raise DownstreamError(f"{path} is not a goal set written by ive: {error}") from None


# --- the structured world-model set ---------------------------------------------------------------------------

STRUCTURED_KINDS = ("stack", "stack3", "stack-beside", "two")


def structured_set(
    world: GroundTruth, test_seed: int, layouts: int, relations_per_layout: int = 4, view: str = "top",
    on_progress: OnStage = silent,
) -> TransitionSet:  # fmt: skip
    """Stacks and multi-relation scenes on reserved layouts (`reserved_seed("structured", test_seed, i)`): from each
    layout's start the planner builds goal specs of `STRUCTURED_KINDS` one relation per pick-place, without a
    reset, until `relations_per_layout` pick-places have run (a spec it cannot plan is skipped)."""
    rng = np.random.default_rng([test_seed, 1603])
    planner = GroundTruthPlanner(world)
    before, after, actions, graphs, seeds, sequence, moved = [], [], [], [], [], [], []
    for layout_index in range(layouts):
        layout = reserved_seed("structured", test_seed, layout_index)
        frame = np.array(world.reset(layout).view(view).rgb)
        done, tries = 0, 0
        while done < relations_per_layout and tries < 20 * relations_per_layout:
            tries += 1
            spec = sample_spec(world.objects, rng, STRUCTURED_KINDS)
            for relation in spec.relations:
                action = planner.plan(relation, rng)
                if action is None or done >= relations_per_layout:
                    break
                result = world.pick_place(action[:2], action[2:4], action[4])
                new_frame = np.array(world.observe().view(view).rgb)
                before.append(frame)
                after.append(new_frame)
                actions.append(action)
                graphs.append(world.evaluation_graph().to_text())
                seeds.append(layout)
                sequence.append(layout_index)
                moved.append(result.picked is not None)
                frame = new_frame
                done += 1
        on_progress(StageProgress("structured set", layout_index + 1, layouts, "layouts"))
    if not actions:
        raise DownstreamError("the structured set came out empty: the planner built nothing")
    return TransitionSet(
        "structured", view, np.stack(before), np.stack(after), np.array(actions, np.float32), graphs,
        np.array(seeds, dtype=np.uint64), np.array(sequence, dtype=np.int64), np.array(moved, dtype=bool),
    )  # fmt: skip


# --- baselines -----------------------------------------------------------------------------------------------


def baselines(world: GroundTruth, goal_set: GoalSet, trials: int, seed: int, slack: int) -> dict[str, Any]:
    """Chance (goal-blind random pick-places) and oracle replay (the planner per trial) on `goal_set`."""
    out = {}
    for name, controller in (("chance", ChancePolicy()), ("oracle replay", OracleReplay(world))):
        rollouts = evaluate(controller, world, goal_set.goals, trials, seed, slack=slack)
        out[name] = rollout_record(rollouts)
    return out


def rollout_record(rollouts: Sequence[Any]) -> dict[str, Any]:
    """Successes, trials and each rollout (goal, trial, success, pick-places) as JSON-ready data."""
    return {
        "successes": int(sum(r.success for r in rollouts)),
        "trials": len(rollouts),
        "rollouts": [[r.goal, r.trial, bool(r.success), r.actions] for r in rollouts],
    }
