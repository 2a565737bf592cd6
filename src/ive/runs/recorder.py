"""Recording a run: episodes, interactions, frames and progress, written the same way for every method.

`Recorder` writes what happens in a world (`ive.world.GroundTruth`) into the run directory: the
evaluation graph and ground-truth poses after each interaction, both camera views as PNG, the
progress a bar shows, and (for a `ive.world.RestorableWorld`) the world's exact state to resume
from. Every kind of session (the IVE loop, the RL agents, a person at the browser)
records through it, so the metrics compare like with like. The episode schedule (`episode_seed`)
and how a resumed run puts its world back (`put_world_back`) live here too, for the same reason.

This module knows nothing of agents, tools or simulators: only the `GroundTruth` protocol.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ive.models.accounting import CallTotals
from ive.runs.config import ExploreConfig
from ive.runs.store import CallRecord, CycleRecord, EpisodeRecord, PoseRecord, RunStore, Snapshot, StepRecord
from ive.scene.graph import SceneGraph
from ive.world import GroundTruth, Observation, PickPlaceResult, RestorableWorld, Workspace, as_quaternion, as_xyz

logger = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
STORE_FILE = "run.sqlite"
FRAMES_DIR = "frames"


@dataclass(frozen=True)
class Progress:
    """Where a run stands, for progress bars: interactions done, unique evaluation graphs, failures, and what its
    model calls took so far (calls, tokens, US dollars at list price; `cost_usd` None while no call was priced)."""

    step: int
    total: int
    unique_graphs: int
    failures: int
    model_calls: int = 0
    tokens: int = 0
    cost_usd: float | None = None


OnProgress = Callable[[Progress], None]


def episode_seed(seed: int, episode: int) -> int:
    """The layout seed of an episode: a pure function of the run seed and the episode index."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def pick_place_key(pick_xy: Sequence[float], place_xy: Sequence[float], workspace: Workspace) -> str:
    """The discrete action the metrics count: pick cell > place cell (``"out"`` off the grid)."""
    pick = workspace.cell_at(*pick_xy) or "out"
    place = workspace.cell_at(*place_xy) or "out"
    return f"{pick}>{place}"


def poses_of(world: GroundTruth) -> dict[str, PoseRecord]:
    """Ground-truth poses of every object, as the store records them."""
    poses = {}
    for name, pose in world.object_poses().items():
        extent = as_xyz([hi - lo for lo, hi in zip(pose.extent_min, pose.extent_max, strict=True)])
        poses[name] = PoseRecord(as_xyz(pose.position), as_quaternion(pose.orientation), extent)
    return poses


def set_poses(world: GroundTruth, poses: Mapping[str, PoseRecord]) -> None:
    """Put the objects at poses the store recorded (`GroundTruth.restore_poses`: at rest, nothing simulated)."""
    world.restore_poses({name: (p.position, p.orientation) for name, p in poses.items()})


def put_world_back(
    world: GroundTruth, seed: int, episode: int, poses: Mapping[str, PoseRecord], state: bytes | None = None
) -> bool:
    """After a resume, mid-episode: the world exactly as `state` (a `Snapshot.world`) saved it, when it is a
    `RestorableWorld` that can restore it; else the episode's layout (`episode_seed(seed, episode)`) with the
    objects put at `poses` (at rest: close, not exact). Returns whether the world was restored exactly."""
    if state is not None and isinstance(world, RestorableWorld):
        try:
            world.restore_state(state)
            return True
        except ValueError as error:
            logger.warning("the world's saved state could not be restored (%s); using the recorded poses", error)
    world.reset(episode_seed(seed, episode))
    set_poses(world, poses)
    return False


def robot_record(result: PickPlaceResult | None) -> dict[str, Any]:
    """What the robot reported of a pick-place, as JSON: the cup's commanded points and turn, the object
    picked, where it came to rest, and what left the workspace or toppled (None, [] when nothing was
    executed)."""
    return {
        "command": None
        if result is None
        else {"pick_xy": list(result.pick_xy), "place_xy": list(result.place_xy), "rotation": result.rotation},
        "picked": result.picked if result is not None else None,
        "rest_position": list(result.rest_position) if result is not None and result.rest_position else None,
        "left_workspace": list(result.left_workspace) if result is not None else [],
        "toppled": list(result.toppled) if result is not None else [],
    }


class Recorder:
    """Writes what happens in the world into the run directory: episodes, interactions, frames, progress.

    Shared by every kind of session, so all methods record the same things the same way. Counts
    what the store already holds when it starts, so a resumed run's progress goes on from there.
    """

    def __init__(self, config: ExploreConfig, out: Path, store: RunStore, world: GroundTruth) -> None:
        self.config = config
        self.out = out
        self.store = store
        self.world = world
        self.frames = out / FRAMES_DIR
        if config.save_frames:
            self.frames.mkdir(exist_ok=True)
        self.restorable = isinstance(world, RestorableWorld)
        """Whether each interaction saves the world's exact state (`RestorableWorld`) for an exact resume."""
        self.seen: set[str] = set()
        self.failures = 0
        self.steps_done = 0
        self.calls = CallTotals.of(store.model_calls())
        """Every model call the store holds, summed (what a run's limits are checked against)."""
        self._clock = time.perf_counter()
        for episode in store.episodes():
            self.seen.add(episode.eval_graph)
        for step in store.steps():
            self.seen.add(step.eval_graph)
            self.failures += not step.succeeded
            self.steps_done += 1

    def eval_graph(self) -> SceneGraph:
        return self.world.evaluation_graph()

    def begin_episode(self, episode: int, seed: int, first_step: int, agent_graph: SceneGraph | None) -> None:
        """Record the start of an episode: its layout seed, the scene and (if the agent has one) its graph."""
        evaluation = self.eval_graph().to_text()
        self.seen.add(evaluation)
        agent = agent_graph.to_text() if agent_graph is not None else ""
        self.store.begin_episode(EpisodeRecord(episode, seed, first_step, agent, evaluation, poses_of(self.world)))
        self._save_frames(self.world.observe(), f"episode{episode:03d}_start")
        self._clock = time.perf_counter()

    def record(
        self,
        step: int,
        cycle: int,
        skill: str,
        outcome: dict[str, Any],
        succeeded: bool,
        action: str,
        observation: Observation,
        agent_before: SceneGraph | None = None,
        agent_after: SceneGraph | None = None,
        new_cycle: dict[str, Any] | None = None,
        calls: Sequence[CallRecord] = (),
        agent_state: Mapping[str, Any] | None = None,
    ) -> None:
        """Record one interaction (and the cycle that planned it, when it is the cycle's first).

        `agent_state` (JSON) is what the session needs, beyond the records, to continue exactly after this
        interaction; it is kept with the world's exact state (if the world can save one) in the store's
        snapshot, written in the same transaction.
        """
        evaluation = self.eval_graph().to_text()
        now = time.perf_counter()
        record = StepRecord(
            step=step,
            episode=step // self.config.episode_length,
            cycle=cycle,
            skill=skill,
            succeeded=succeeded,
            outcome=outcome,
            agent_before=agent_before.to_text() if agent_before is not None else "",
            agent_graph=agent_after.to_text() if agent_after is not None else "",
            eval_graph=evaluation,
            poses=poses_of(self.world),
            action_key=action,
            seconds=now - self._clock,
        )
        self._clock = now
        self._save_frames(observation, f"step{step:05d}")
        cycle_record = CycleRecord(cycle, step, new_cycle) if new_cycle is not None else None
        snapshot = Snapshot(step, self._world_state(), dict(agent_state or {}))
        self.store.record_interaction(record, cycle_record, calls, snapshot)
        self.seen.add(evaluation)
        self.failures += not succeeded
        self.steps_done = step + 1
        self._count(calls)

    def record_cycle(self, cycle: CycleRecord, calls: Sequence[CallRecord] = ()) -> None:
        """Record a cycle that executed nothing, with its model calls (`RunStore.record_cycle`)."""
        self.store.record_cycle(cycle, calls)
        self._count(calls)

    def add_calls(self, calls: Sequence[CallRecord]) -> None:
        """Record model calls of a cycle already stored that no interaction carries (`RunStore.add_calls`)."""
        self.store.add_calls(calls)
        self._count(calls)

    def _count(self, calls: Sequence[CallRecord]) -> None:
        for call in calls:
            self.calls = self.calls.add(call)

    def _world_state(self) -> bytes | None:
        """The world's exact state now, or None (a world that cannot save one, now or at all)."""
        if not self.restorable:
            return None
        try:
            return self.world.save_state()  # type: ignore[attr-defined]
        except ValueError as error:
            logger.debug("no exact state of the world after this interaction: %s", error)
            return None

    def progress(self) -> Progress:
        calls = self.calls
        cost = calls.cost_usd if calls.priced_calls else None
        return Progress(
            self.steps_done, self.config.steps, len(self.seen), self.failures, calls.calls, calls.total_tokens, cost
        )

    def _save_frames(self, observation: Observation, stem: str) -> None:
        if not self.config.save_frames:
            return
        for name, view in observation.views.items():
            Image.fromarray(view.rgb).save(self.frames / f"{stem}_{name}.png")
