"""Evaluating a recorded run again: under every evaluation oracle, and empowerment by sampling the simulator.

Both read only what the run logged (episode layouts and the ground-truth poses after each
interaction) and rebuild those states in a world of the run's kind, so nothing is rerun:

- `oracle_metrics`: the Appendix A metrics of the run under each named oracle (`ive.sim.oracle`),
  from the evaluation graphs of the logged states (pose for pose, with the contacts those poses give).
- `sampled_empowerment`: the paper's estimate ("we approximate p(s'|a) via sampling and scene graph
  transition statistics"): for a sample of the states the run visited, put the state back, execute
  K skills drawn from one fixed distribution shared by every method on the scene (the random tool
  selector's draw over the scene's tools, `scene_tools`: the paper's, or the preset's), record each next
  evaluation graph, and take the capacity of that empirical channel (`ive.metrics.empowerment`,
  Blahut-Arimoto). Unlike the count-based estimate in metrics.json (from the transitions the agent
  happened to take), it does not reward an agent for revisiting states.

`evaluate(run_dir)` writes both into the run's metrics.json (keys ``oracles`` and
``empowerment_sampled``); `ive runs evaluate DIR` calls it.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ive.metrics import Step, empowerment, summarize
from ive.runs.config import ExploreConfig
from ive.runs.recorder import CONFIG_FILE, STORE_FILE, set_poses
from ive.runs.store import EpisodeRecord, PoseRecord, RunStore, StepRecord
from ive.runs.summary import METRICS_FILE, entropy_curve, read_metrics
from ive.scene.graph import SceneGraph
from ive.tools.skills import Skill
from ive.world import GroundTruth, Workspace

from .worlds import make_world

if TYPE_CHECKING:
    from ive.tools import ToolBox

SAMPLED_STATES = 16
"""States a run's sampled empowerment is estimated from (drawn uniformly from those it visited)."""

SAMPLED_SKILLS = 12
"""Skills executed from each sampled state."""


class EvaluationError(ValueError):
    """A run that cannot be evaluated again: not a run directory, no interactions, or a world it cannot rebuild."""


@dataclass(frozen=True)
class LoggedRun:
    """What a run logged that its evaluation needs: config, episodes and interactions."""

    out: Path
    config: ExploreConfig
    episodes: tuple[EpisodeRecord, ...]
    steps: tuple[StepRecord, ...]

    @classmethod
    def read(cls, out: Path) -> LoggedRun:
        out = Path(out)
        if not (out / STORE_FILE).is_file():
            raise EvaluationError(f"no run store in {out}: is it a run directory written by `ive explore`?")
        config = ExploreConfig.load(out / CONFIG_FILE)
        with RunStore.open(out / STORE_FILE) as store:
            episodes, steps = tuple(store.episodes()), tuple(store.steps())
        if not steps:
            raise EvaluationError(f"{out} holds no interactions yet: nothing to evaluate")
        return cls(out, config, episodes, steps)

    @property
    def objects(self) -> tuple[str, ...]:
        """The objects of the run's scene (those of its first episode)."""
        return tuple(self.episodes[0].poses) if self.episodes else ()

    def states(self) -> Iterator[tuple[int, int, dict[str, PoseRecord]]]:
        """(episode, step or -1 for the episode start, poses) of every logged state, in run order."""
        starts = {e.episode: e for e in self.episodes}
        begun: set[int] = set()
        for step in self.steps:
            if step.episode not in begun:
                begun.add(step.episode)
                yield step.episode, -1, dict(starts[step.episode].poses)
            yield step.episode, step.step, dict(step.poses)


class StateRestorer:
    """Puts logged states back into a world of the run's kind: the episode's layout, then the poses."""

    def __init__(self, run: LoggedRun, world: GroundTruth | None = None) -> None:
        self.run = run
        self.owned = world is None
        self.world = world if world is not None else make_world(run.config.world, run.config.seed)
        self.seeds = {e.episode: e.seed for e in run.episodes}
        self._layout: int | None = None

    def restore(self, episode: int, poses: dict[str, PoseRecord]) -> GroundTruth:
        if self._layout != episode:
            self.world.reset(self.seeds[episode])
            self._layout = episode
        set_poses(self.world, poses)
        return self.world

    def forget_layout(self) -> None:
        """The world was acted in: the next `restore` lays the episode out again first."""
        self._layout = None

    def close(self) -> None:
        if self.owned:
            self.world.close()

    def __enter__(self) -> StateRestorer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _graphs(world: GroundTruth, oracles: Sequence[str]) -> dict[str, SceneGraph]:
    """The evaluation graph under each oracle (one set of poses and contacts for all, where the world has them)."""
    from ive.sim.oracle import evaluation_graphs

    contacts = getattr(world, "contacts", None)
    if callable(contacts):
        return evaluation_graphs(world.object_poses(), contacts(), oracles)
    return {name: world.evaluation_graph(name) for name in oracles}  # type: ignore[call-arg]


def oracle_metrics(
    run: LoggedRun, oracles: Sequence[str] | None = None, world: GroundTruth | None = None
) -> dict[str, dict[str, Any]]:
    """The run's metrics under each oracle (default: every one of `ive.sim.oracle.ORACLES` that applies to its
    scene, `oracles_for`), recomputed from its
    logged states: unique scene graphs, growth curve, state entropy and its curve, information gain and
    the count-based empowerment, as metrics.json has them for the run's own oracle."""
    from ive.sim.oracle import oracles_for

    names = list(oracles or oracles_for(run.objects))
    graphs: dict[str, dict[tuple[int, int], SceneGraph]] = {name: {} for name in names}
    with StateRestorer(run, world) as restorer:
        for episode, step, poses in run.states():
            for name, graph in _graphs(restorer.restore(episode, poses), names).items():
                graphs[name][(episode, step)] = graph
    results = {}
    for name in names:
        interactions = _interactions(run.steps, graphs[name])
        summary = summarize(interactions).to_dict()
        results[name] = {
            "unique_scene_graphs": summary["unique_scene_graphs"],
            "state_entropy": summary["state_entropy"],
            "information_gain": summary["information_gain"],
            "empowerment": summary["empowerment"],
            "growth_curve": summary["growth_curve"],
            "entropy_curve": entropy_curve(interactions),
        }
    return results


def _interactions(steps: Sequence[StepRecord], graphs: dict[tuple[int, int], SceneGraph]) -> list[Step]:
    interactions: list[Step] = []
    previous: StepRecord | None = None
    for step in steps:
        if previous is None or previous.episode != step.episode:
            before = graphs[(step.episode, -1)]
        else:
            before = graphs[(previous.episode, previous.step)]
        interactions.append(Step(before, step.action_key, graphs[(step.episode, step.step)], step.episode))
        previous = step
    return interactions


Execute = Callable[[GroundTruth, Skill, int], object]
"""Executes one skill in a world with a seed (default: `ive.tools.ActionTools` with the scene's tools)."""


def scene_tools(run: LoggedRun, workspace: Workspace) -> ToolBox:
    """The tool box the sampled skills come from, the same for every method on a scene: the preset's tools where
    it names them (the tangram's align, grid, arrange), else the paper's."""
    from ive.tools import DEFAULT_TOOLS, tool_box

    from .registry import preset_of

    preset = preset_of(run.config.world)
    return tool_box(preset.tools, workspace) if preset is not None and preset.tools else DEFAULT_TOOLS


def execute_with_tools(world: GroundTruth, skill: Skill, seed: int, tools: ToolBox | None = None) -> object:
    from ive.tools import DEFAULT_TOOLS, ActionTools

    return ActionTools(world, world.workspace, seed=seed, tools=tools or DEFAULT_TOOLS).execute(skill)


def sampled_empowerment(
    run: LoggedRun,
    states: int = SAMPLED_STATES,
    skills: int = SAMPLED_SKILLS,
    seed: int = 0,
    oracles: Sequence[str] | None = None,
    world: GroundTruth | None = None,
    execute: Execute | None = None,
) -> dict[str, Any]:
    """Empowerment by sampling: `states` visited states (uniform, seeded), `skills` skills from each (the
    shared draw over `scene_tools`), the capacity of each state's empirical channel, averaged; under each
    oracle. With K skills whose outcomes all differ a state scores log K; one where nothing moves, 0.
    `execute` runs a skill (default: `execute_with_tools` with the scene's tools)."""
    from ive.sim.oracle import oracles_for

    names = list(oracles or oracles_for(run.objects))
    visited = list(run.states())
    rng = np.random.default_rng([seed, 20251])
    chosen = sorted(rng.choice(len(visited), size=min(states, len(visited)), replace=False))
    triples: dict[str, list[tuple[Any, str, SceneGraph]]] = {name: [] for name in names}
    tools: ToolBox | None = None
    run_skill: Execute = execute or execute_with_tools
    with StateRestorer(run, world) as restorer:
        for index in chosen:
            episode, _, poses = visited[index]
            world_now = restorer.restore(episode, poses)
            if tools is None:  # once, with the first world put back: the tool box needs its workspace
                tools = scene_tools(run, world_now.workspace)
                run_skill = execute or functools.partial(execute_with_tools, tools=tools)
            start = _graphs(world_now, names)
            for _ in range(skills):
                skill = tools.sample(world_now.objects, rng)
                world_now = restorer.restore(episode, poses)
                run_skill(world_now, skill, int(rng.integers(2**31)))
                restorer.forget_layout()
                for name, graph in _graphs(world_now, names).items():
                    triples[name].append(((index, start[name]), str(skill), graph))
    return {
        "states": len(chosen),
        "skills_per_state": skills,
        "by_oracle": {name: empowerment(triples[name]).mean for name in names},
    }


def evaluate(
    out: Path,
    oracles: Sequence[str] | None = None,
    *,
    empowerment_states: int = SAMPLED_STATES,
    empowerment_skills: int = SAMPLED_SKILLS,
    world: GroundTruth | None = None,
    execute: Execute | None = None,
) -> dict[str, Any]:
    """Evaluate the run in `out` under `oracles` (default all) and by sampled empowerment (0 states to skip
    it), and write the results into its metrics.json (``oracles``, ``empowerment_sampled``); returns them."""
    run = LoggedRun.read(out)
    result: dict[str, Any] = {"oracles": oracle_metrics(run, oracles, world)}
    if empowerment_states > 0:
        result["empowerment_sampled"] = sampled_empowerment(
            run, empowerment_states, empowerment_skills, run.config.seed, oracles, world, execute
        )
    metrics = read_metrics(out)
    if metrics is not None:
        path = Path(out) / METRICS_FILE
        path.write_text(json.dumps({**metrics, **result}, indent=2) + "\n")
    return result
