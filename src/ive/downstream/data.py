"""An explorer's experience as learning data: its executed transitions, their frames and actions, and neutral sets.

`load_run(run_dir)` reads a run directory (`config.json`, `run.sqlite`, `frames/`) into an `ExplorerRun`: its
method, seed and world, and its executed transitions (`Transition`: the frame before, the continuous action
(pick x, y, place x, y, rotation), the frame after, the skill, the success flag and the evaluation graphs).
An interaction that executed nothing (no place point: the robot never moved) leaves the scene as it was, so
dropping it keeps each transition's "before" equal to the previous one's "after". Frames come from the PNGs
the run saved, or are rendered from the logged poses when it ran with ``--no-frames`` (restoring the poses
and rendering reproduces the saved frames exactly).

`neutral_set(...)` makes frames and transitions no explorer produced: layouts on reserved seeds
(`ive.downstream.config.reserved_seed`) and random object-directed pick-places, the same for every explorer
(the encoder's pre-training data and the world model's held-out test). This module knows nothing of torch.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ive.runs.config import ConfigError, ExploreConfig, WorldConfig
from ive.runs.recorder import CONFIG_FILE, FRAMES_DIR, STORE_FILE, set_poses
from ive.runs.store import EpisodeRecord, PoseRecord, RunStore, RunStoreError, StepRecord
from ive.world import DEFAULT_WORKSPACE, CameraView, GroundTruth, Workspace

from .config import DownstreamError, reserved_seed
from .progress import OnStage, StageProgress, silent

ACTION_NAMES = ("pick_x", "pick_y", "place_x", "place_y", "rotation")
"""The continuous action of one interaction: the commanded pick and place points (m) and the turn (rad)."""

VIEWS = ("top", "front")


@dataclass(frozen=True)
class Transition:
    """One executed interaction: the scene `before`, the action, the scene `after` (frame keys into the run).

    `before` / `after` name frames: ``("start", episode)`` for an episode's first view, ``("step", s)`` for
    the view after interaction `s`. `picked` is whether the robot held something (an RL agent's pick point
    often hits bare table: executed, but nothing moves).
    """

    step: int
    episode: int
    action: tuple[float, float, float, float, float]
    skill: str
    succeeded: bool
    picked: bool
    graph_before: str
    graph_after: str
    before: tuple[str, int]
    after: tuple[str, int]
    poses_after: dict[str, PoseRecord] = field(repr=False, compare=False, default_factory=dict)


@dataclass
class ExplorerRun:
    """A run directory read for learning: who explored, in which world, and its executed transitions in order."""

    run_dir: Path
    method: str
    seed: int
    config: ExploreConfig
    episodes: dict[int, EpisodeRecord]
    transitions: list[Transition]
    interactions: int

    @property
    def label(self) -> str:
        return f"{self.method} seed {self.seed}"

    def frames(self, keys: Sequence[tuple[str, int]], view: str = "top") -> np.ndarray:
        """The frames named by `keys` as one (N, H, W, 3) uint8 array (saved PNGs, else rendered from poses)."""
        with FrameReader(self) as reader:
            return np.stack([reader.frame(key, view) for key in keys])

    def transition_frames(self, transitions: Sequence[Transition], view: str = "top") -> tuple[np.ndarray, np.ndarray]:
        """(before, after) frames of `transitions`, each (N, H, W, 3) uint8."""
        with FrameReader(self) as reader:
            cache: dict[tuple[str, int], np.ndarray] = {}

            def get(key: tuple[str, int]) -> np.ndarray:
                if key not in cache:
                    cache[key] = reader.frame(key, view)
                return cache[key]

            before = np.stack([get(t.before) for t in transitions])
            after = np.stack([get(t.after) for t in transitions])
        return before, after


def load_run(run_dir: Path) -> ExplorerRun:
    """Read a run directory written by `ive explore` (or `ive compare`); DownstreamError if it is not one."""
    from ive.methods import method_name  # importing ive.methods registers the agent config types

    run_dir = Path(run_dir)
    try:
        config = ExploreConfig.load(run_dir / CONFIG_FILE)
        with RunStore.open(run_dir / STORE_FILE) as store:
            episodes = {e.episode: e for e in store.episodes()}
            steps = list(store.steps())
    except (ConfigError, RunStoreError, OSError) as error:
        raise DownstreamError(f"{run_dir} is not a readable run directory: {error}") from None
    transitions = executed_transitions(episodes, steps, config)
    return ExplorerRun(run_dir, method_name(config.agent), config.seed, config, episodes, transitions, len(steps))


def executed_transitions(
    episodes: dict[int, EpisodeRecord], steps: Iterable[StepRecord], config: ExploreConfig
) -> list[Transition]:
    """The interactions of a run in which the robot executed a pick-place, each with the frames around it."""
    transitions = []
    previous: dict[int, tuple[tuple[str, int], str]] = {}
    for step in steps:
        if step.episode not in episodes:
            continue
        key, graph = previous.get(step.episode, (("start", step.episode), episodes[step.episode].eval_graph))
        after = ("step", step.step)
        action = action_of(step)
        if action is not None:
            picked = bool(step.outcome.get("picked")) if "picked" in step.outcome else step.succeeded
            transitions.append(
                Transition(
                    step.step, step.episode, action, step.skill, step.succeeded, picked, graph, step.eval_graph,
                    key, after, dict(step.poses),
                )
            )  # fmt: skip
        previous[step.episode] = (after, step.eval_graph)
    return transitions


def action_of(step: StepRecord) -> tuple[float, float, float, float, float] | None:
    """(pick x, pick y, place x, place y, rotation) of an interaction, or None if the robot never moved."""
    pick, place = step.outcome.get("pick_point"), step.outcome.get("place_point")
    if not pick or not place:
        return None
    return (float(pick[0]), float(pick[1]), float(place[0]), float(place[1]), _rotation_of(step.outcome))


def _rotation_of(outcome: Mapping[str, Any]) -> float:
    """The turn the robot was commanded (rad): an RL step's own ``rotation``, else the robot's ``command``
    that every loop and person records (`ive.runs.recorder.robot_record`), else none."""
    rotation = outcome.get("rotation")
    if rotation is None:
        rotation = (outcome.get("command") or {}).get("rotation")
    return float(rotation or 0.0)


def normalize_actions(actions: np.ndarray, workspace: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """Actions (N, 5) mapped to [-1, 1]: points by the workspace bounds, the rotation wrapped to [-pi, pi] / pi."""
    actions = np.asarray(actions, dtype=np.float32)
    low = np.array([workspace.x_min, workspace.y_min] * 2, np.float32)
    high = np.array([workspace.x_max, workspace.y_max] * 2, np.float32)
    points = 2 * (actions[..., :4] - low) / (high - low) - 1
    rotation = (np.remainder(actions[..., 4:5] + np.pi, 2 * np.pi) - np.pi) / np.pi
    return np.concatenate([points, rotation], axis=-1).astype(np.float32)


def denormalize_actions(normalized: np.ndarray, workspace: Workspace = DEFAULT_WORKSPACE) -> np.ndarray:
    """The inverse of `normalize_actions` (points clipped to the workspace)."""
    normalized = np.clip(np.asarray(normalized, dtype=np.float64), -1, 1)
    low = np.array([workspace.x_min, workspace.y_min] * 2)
    high = np.array([workspace.x_max, workspace.y_max] * 2)
    points = low + (normalized[..., :4] + 1) / 2 * (high - low)
    return np.concatenate([points, normalized[..., 4:5] * np.pi], axis=-1)


def equal_budget(runs: Sequence[ExplorerRun], budget: int | None) -> int:
    """The executed transitions every explorer trains on: `budget`, or the smallest explorer's count."""
    if not runs:
        raise DownstreamError("no run to train on: pass at least one run directory")
    counts = {run.label: len(run.transitions) for run in runs}
    smallest = min(counts.values())
    if smallest < 2:
        empty = [label for label, count in counts.items() if count < 2]
        raise DownstreamError(f"{', '.join(empty)}: fewer than 2 executed interactions, nothing to learn from")
    if budget is None:
        return smallest
    if budget > smallest:
        short = ", ".join(f"{label} has {count}" for label, count in counts.items() if count < budget)
        raise DownstreamError(f"a budget of {budget} executed transitions per explorer, but {short}")
    return budget


def shared_world(runs: Sequence[ExplorerRun]) -> tuple[WorldConfig, int]:
    """The world every run explored and the seed that builds it; DownstreamError if the runs differ.

    Without a preset a world's objects are drawn from the run seed, so such runs must share their seed too.
    """
    worlds = {run.config.world for run in runs}
    if len(worlds) != 1:
        raise DownstreamError(f"the runs explore different worlds ({len(worlds)}): compare like with like")
    world = next(iter(worlds))
    if world.preset is None and len({run.seed for run in runs}) != 1:
        raise DownstreamError("runs of random-object scenes with different seeds explore different objects")
    return world, runs[0].seed


# --- frames ---------------------------------------------------------------------------------------------


class FrameReader:
    """Frames of a run by key: the saved PNG when there is one, else rendered from the poses the store logged."""

    def __init__(self, run: ExplorerRun) -> None:
        self.run = run
        self.dir = run.run_dir / FRAMES_DIR
        self._world: GroundTruth | None = None
        self._episode: int | None = None
        self._poses: dict[tuple[str, int], tuple[int, dict[str, PoseRecord]]] = {}

    def __enter__(self) -> FrameReader:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def frame(self, key: tuple[str, int], view: str = "top") -> np.ndarray:
        kind, number = key
        stem = f"episode{number:03d}_start" if kind == "start" else f"step{number:05d}"
        path = self.dir / f"{stem}_{view}.png"
        if path.is_file():
            return np.asarray(Image.open(path).convert("RGB"))
        return self._render(key, view)

    def _render(self, key: tuple[str, int], view: str) -> np.ndarray:
        return np.array(self.camera_view(key, view).rgb)

    def camera_view(self, key: tuple[str, int], view: str = "top") -> CameraView:
        """The whole camera view (RGB, depth, masks, camera model) of the frame named by `key`, rendered from
        the logged poses (saved PNGs hold no depth)."""
        episode, poses = self._episode_and_poses(key)
        if self._world is None:
            from ive.methods import make_world

            self._world = make_world(self.run.config.world, self.run.config.seed)
        if self._episode != episode:
            self._world.reset(self.run.episodes[episode].seed)
            self._episode = episode
        set_poses(self._world, poses)
        return self._world.observe().view(view)

    def poses_at(self, key: tuple[str, int]) -> dict[str, PoseRecord]:
        """The objects' logged poses in the frame named by `key`."""
        return self._episode_and_poses(key)[1]

    def _episode_and_poses(self, key: tuple[str, int]) -> tuple[int, dict[str, PoseRecord]]:
        if not self._poses:
            for episode in self.run.episodes.values():
                self._poses[("start", episode.episode)] = (episode.episode, dict(episode.poses))
            with RunStore.open(self.run.run_dir / STORE_FILE) as store:
                for step in store.steps():
                    self._poses[("step", step.step)] = (step.episode, dict(step.poses))
        if key not in self._poses:
            raise DownstreamError(f"{self.run.run_dir} has no frame {key} and no poses to render it from")
        return self._poses[key]


# --- neutral sets ---------------------------------------------------------------------------------------


@dataclass
class TransitionSet:
    """Transitions as arrays, for training and testing: `before`/`after` frames (N, H, W, 3) uint8 of `view`,
    raw `actions` (N, 5), the evaluation graphs after, the layout seed of each, and `sequence` ids.

    Rows that share a `sequence` id are consecutive in time, in order (row i's `after` is row i + 1's
    `before`), which is what open-loop rollouts over several interactions need (`chains`). `moved` says
    whether the robot held something. `name` says where the set came from (``neutral``, ``structured``,
    ``ive seed 0``, ...).
    """

    name: str
    view: str
    before: np.ndarray
    after: np.ndarray
    actions: np.ndarray
    graphs_after: list[str]
    layouts: np.ndarray
    sequence: np.ndarray
    moved: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)

    def chains(self, length: int) -> np.ndarray:
        """Start rows i of every run of `length` consecutive rows within one sequence (i .. i + length - 1)."""
        n = len(self)
        if length < 1 or n < length:
            return np.zeros(0, dtype=np.int64)
        starts = np.arange(n - length + 1)
        same = self.sequence[starts + length - 1] == self.sequence[starts]
        return starts[same]

    def subset(self, rows: Sequence[int] | np.ndarray, name: str | None = None) -> TransitionSet:
        """The rows `rows`, in that order; a sequence is cut wherever two rows were not consecutive in it."""
        rows = np.asarray(rows, dtype=np.int64)
        cut = np.ones(len(rows), dtype=bool)
        if len(rows) > 1:
            cut[1:] = (rows[1:] != rows[:-1] + 1) | (self.sequence[rows[1:]] != self.sequence[rows[:-1]])
        return TransitionSet(
            name or self.name, self.view, self.before[rows], self.after[rows], self.actions[rows],
            [self.graphs_after[i] for i in rows], self.layouts[rows], np.cumsum(cut) - 1, self.moved[rows],
        )  # fmt: skip

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(path.stem + ".partial.npz")
        np.savez_compressed(
            temporary, before=self.before, after=self.after, actions=self.actions, layouts=self.layouts,
            sequence=self.sequence, moved=self.moved, graphs_after=np.array(self.graphs_after, dtype=object),
            meta=np.array([self.name, self.view]),
        )  # fmt: skip
        temporary.replace(path)

    @classmethod
    def load(cls, path: Path) -> TransitionSet:
        try:
            with np.load(path, allow_pickle=True) as data:
                name, view = (str(x) for x in data["meta"])
                return cls(
                    name, view, data["before"], data["after"], data["actions"], [str(g) for g in data["graphs_after"]],
                    data["layouts"], data["sequence"], data["moved"],
                )  # fmt: skip
        except (OSError, KeyError, ValueError) as error:
            raise DownstreamError(f"{path} is not a transition set written by ive: {error}") from None


NeutralSet = TransitionSet
"""The older name of a transition set made on reserved layouts."""


def run_transition_set(run: ExplorerRun, transitions: Sequence[Transition], view: str = "top") -> TransitionSet:
    """`transitions` of `run` as a `TransitionSet` (sequences are the run's episodes)."""
    before, after = run.transition_frames(transitions, view)
    return TransitionSet(
        run.label, view, before, after, np.array([t.action for t in transitions], np.float32).reshape(-1, 5),
        [t.graph_after for t in transitions],
        np.array([run.episodes[t.episode].seed for t in transitions], dtype=np.uint64),
        _chain_ids(transitions), np.array([t.picked for t in transitions], dtype=bool),
    )  # fmt: skip


def _chain_ids(transitions: Sequence[Transition]) -> np.ndarray:
    """A sequence id per transition: its episode's (interactions that executed nothing changed nothing, so an
    episode's executed transitions follow one another)."""
    return np.unique([t.episode for t in transitions], return_inverse=True)[1].astype(np.int64)


def scene_keys(transitions: Sequence[Transition]) -> list[tuple[str, int]]:
    """The frame key of each transition's scene before, the previous transition's scene after wherever the two are
    the same scene (within an episode), so that a scene seen twice has one key."""
    keys = []
    for i, t in enumerate(transitions):
        same = i > 0 and transitions[i - 1].episode == t.episode
        keys.append(transitions[i - 1].after if same else t.before)
    return keys


def neutral_set(
    world: WorldConfig,
    world_seed: int,
    purpose: str,
    seed: int,
    layouts: int,
    steps_per_layout: int,
    view: str = "top",
    on_progress: OnStage = silent,
    stack_probability: float = 0.3,
) -> TransitionSet:
    """Random object-directed pick-places on `layouts` reserved layouts (`reserved_seed(purpose, seed, i)`).

    Each step picks at a uniformly chosen object still on the table and places at another object (with
    `stack_probability`) or at a uniform point of the workspace (5 cm from its edges), without turning: a
    behaviour none of the explorers has. Only transitions in which the robot held something are kept.
    """
    from ive.methods import make_world

    rng = np.random.default_rng(np.random.SeedSequence([seed, layouts, steps_per_layout]))
    before, after, actions, graphs, seeds = [], [], [], [], []
    total = layouts * steps_per_layout
    env = make_world(world, world_seed)
    try:
        ws = env.workspace
        for layout in range(layouts):
            layout_seed = reserved_seed(purpose, seed, layout)
            frame = np.array(env.reset(layout_seed).view(view).rgb)
            for step in range(steps_per_layout):
                action = _neutral_action(env, ws, rng, stack_probability)
                result = env.pick_place(action[:2], action[2:4], 0.0) if action is not None else None
                if action is not None and result is not None and result.picked is not None:
                    new_frame = np.array(env.observe().view(view).rgb)
                    before.append(frame)
                    after.append(new_frame)
                    actions.append((*action, 0.0))
                    graphs.append(env.evaluation_graph().to_text())
                    seeds.append(layout_seed)
                    frame = new_frame
                on_progress(StageProgress(f"{purpose} set", layout * steps_per_layout + step + 1, total, "pick-places"))
    finally:
        env.close()
    if not actions:
        raise DownstreamError(f"the {purpose} set came out empty: no pick-place picked anything")
    layouts_array = np.array(seeds, dtype=np.uint64)
    return TransitionSet(
        purpose, view, np.stack(before), np.stack(after), np.array(actions, np.float32), graphs, layouts_array,
        np.unique(layouts_array, return_inverse=True)[1].astype(np.int64), np.ones(len(actions), dtype=bool),
    )  # fmt: skip


def _neutral_action(
    env: GroundTruth, ws: Workspace, rng: np.random.Generator, stack_probability: float
) -> tuple[float, float, float, float] | None:
    poses = env.object_poses()
    on_table = [name for name, pose in poses.items() if ws.contains(pose.position[0], pose.position[1])]
    if not on_table:
        return None
    moved = on_table[int(rng.integers(len(on_table)))]
    others = [name for name in on_table if name != moved]
    if others and rng.random() < stack_probability:
        target = poses[others[int(rng.integers(len(others)))]].position
        place = (float(target[0]), float(target[1]))
    else:
        margin = 0.05
        place = (
            float(rng.uniform(ws.x_min + margin, ws.x_max - margin)),
            float(rng.uniform(ws.y_min + margin, ws.y_max - margin)),
        )
    pick = poses[moved].position
    return (float(pick[0]), float(pick[1]), *place)


def describe(runs: Sequence[ExplorerRun], budget: int) -> list[dict[str, Any]]:
    """What each run contributes: interactions, executed transitions, those that picked something, the budget."""
    return [
        {
            "run": str(run.run_dir),
            "method": run.method,
            "seed": run.seed,
            "interactions": run.interactions,
            "executed": len(run.transitions),
            "picked": sum(t.picked for t in run.transitions[:budget]),
            "budget": budget,
        }
        for run in runs
    ]


def run_slugs(runs: Sequence[ExplorerRun]) -> list[str]:
    """A directory name per run (``ive-seed0``), made unique when two runs share a method and seed."""
    slugs: list[str] = []
    for run in runs:
        base = re.sub(r"[^A-Za-z0-9_.-]+", "-", f"{run.method}-seed{run.seed}")
        slug, n = base, 2
        while slug in slugs:
            slug, n = f"{base}-{n}", n + 1
        slugs.append(slug)
    return slugs
