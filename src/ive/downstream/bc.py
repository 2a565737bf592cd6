"""Goal-conditioned policies learnt from an explorer's transitions, and the controllers that run them in a world.

Training data (`MapData`) are executed transitions as top-down maps (`ive.downstream.topdown`) with their
pick-place actions, in chains (an episode's consecutive transitions). A sample is hindsight-relabelled: from
the scene before transition i, the goal is the scene after transition i + k - 1 (k drawn from
1..goal_horizon within the chain) and the target is transition i's action (for the Diffusion Policy, the
chunk of actions i .. i + horizon - 1, the chain's last repeated past its end, as Diffusion Policy pads).
The same data train every learner:

- `SpatialActionPolicy` (`ive.downstream.spatial`): pick and place pixels scored over the map;
- `DiffusionPolicy` (`ive.downstream.policy`): the paper's, a continuous action chunk by denoising;
- `Retrieval`: no learning; the transition whose scene before and change are nearest the scene now and the
  change the goal asks for, its action replayed (what the data contain, whether or not a learner can use it).

Each has a goal-free variant (the map alone). The controllers (`goals.Controller`) see what a policy may see:
the top view the robot observes and the goal's top view, never ground truth. Imports torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ive.metrics import state_entropy
from ive.world import GroundTruth

from .bc_config import BCConfig
from .data import ExplorerRun, FrameReader, Transition, denormalize_actions, normalize_actions, scene_keys
from .goals import Action, Goal, GoalSpec, GroundTruthPlanner, sample_spec
from .policy import DiffusionPolicy
from .progress import OnStage, silent
from .spatial import SpatialActionPolicy
from .topdown import TopDownGrid, topdown
from .training import EMA, TrainLog, cosine_with_warmup, step_rng, train

# --- training data --------------------------------------------------------------------------------------------


@dataclass
class MapData:
    """Transitions as maps: the distinct scenes (V, 4, H, W), and per transition i the index of its scene before
    and after, the last transition of its chain, its raw action (pick x, y, place x, y, turn) and whether the
    robot held something."""

    maps: torch.Tensor
    before: np.ndarray
    after: np.ndarray
    chain_end: np.ndarray
    actions: np.ndarray
    picked: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)

    def pixels(self, grid: TopDownGrid) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pick and place pixels of the actions on `grid`."""
        pick = np.stack(grid.pixel(self.actions[:, 0], self.actions[:, 1]), axis=1)
        place = np.stack(grid.pixel(self.actions[:, 2], self.actions[:, 3]), axis=1)
        return pick, place

    def prefix(self, budget: int) -> MapData:
        """The first `budget` transitions (chains cut at the end), for a smaller budget of the same run."""
        return MapData(
            self.maps, self.before[:budget], self.after[:budget], np.minimum(self.chain_end[:budget], budget - 1),
            self.actions[:budget], self.picked[:budget],
        )  # fmt: skip

    def hindsight(self, rng: np.random.Generator, size: int, goal_horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows and, for each, the transition whose scene after is its goal (1..goal_horizon ahead, in-chain)."""
        rows = rng.integers(len(self), size=size)
        reach = rng.integers(1, goal_horizon + 1, size=size) - 1
        return rows, np.minimum(rows + reach, self.chain_end[rows])

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_name(path.stem + ".partial.npz")
        np.savez_compressed(
            temporary, maps=self.maps.numpy().astype(np.float16), before=self.before, after=self.after,
            chain_end=self.chain_end, actions=self.actions, picked=self.picked,
        )  # fmt: skip
        temporary.replace(path)

    @classmethod
    def load(cls, path: Path) -> MapData:
        with np.load(path) as data:
            maps = torch.from_numpy(data["maps"].astype(np.float32))
            return cls(maps, data["before"], data["after"], data["chain_end"], data["actions"], data["picked"])


def _chain_ends(chain_ids: Sequence[int] | np.ndarray) -> np.ndarray:
    ids = np.asarray(chain_ids)
    ends = np.zeros(len(ids), dtype=np.int64)
    last = len(ids) - 1
    for i in range(len(ids) - 1, -1, -1):
        if i < len(ids) - 1 and ids[i + 1] != ids[i]:
            last = i
        ends[i] = last
    return ends


def run_map_data(run: ExplorerRun, budget: int, grid: TopDownGrid, on_progress: OnStage = silent) -> MapData:
    """An explorer's first `budget` executed transitions as maps (views rendered from its logged poses)."""
    transitions: list[Transition] = run.transitions[:budget]
    befores = scene_keys(transitions)
    keys: dict[tuple[str, int], int] = {}
    for t, before in zip(transitions, befores, strict=True):
        keys.setdefault(before, len(keys))
        keys.setdefault(t.after, len(keys))
    with FrameReader(run) as reader:
        maps = np.stack([topdown(reader.camera_view(key, "top"), grid) for key in keys])
    chains = np.unique([t.episode for t in transitions], return_inverse=True)[1]
    return MapData(
        torch.from_numpy(maps).permute(0, 3, 1, 2).contiguous(),
        np.array([keys[b] for b in befores]), np.array([keys[t.after] for t in transitions]), _chain_ends(chains),
        np.array([t.action for t in transitions], np.float32).reshape(-1, 5),
        np.array([t.picked for t in transitions], dtype=bool),
    )  # fmt: skip


def planner_demos(world: GroundTruth, layouts: Sequence[int], budget: int, grid: TopDownGrid, seed: int) -> MapData:
    """The positive control's data: the ground-truth planner building goals of the test's kinds from the start of
    each of `layouts` in turn (one chain per goal), until `budget` executed transitions are recorded."""
    rng = np.random.default_rng([seed, 90210])
    planner = GroundTruthPlanner(world)
    maps: list[np.ndarray] = []
    before: list[int] = []
    after: list[int] = []
    chains: list[int] = []
    actions: list[tuple[float, ...]] = []
    picked: list[bool] = []
    chain = 0
    while len(actions) < budget:
        layout = int(layouts[chain % len(layouts)])
        world.reset(layout)
        spec: GoalSpec = sample_spec(world.objects, rng)
        scene = topdown(world.observe().view("top"), grid)
        for relation in spec.relations:
            action = planner.plan(relation, rng)
            if action is None or len(actions) >= budget:
                break
            result = world.pick_place(action[:2], action[2:4], action[4])
            maps.append(scene)
            scene = topdown(world.observe().view("top"), grid)
            maps.append(scene)
            before.append(len(maps) - 2)
            after.append(len(maps) - 1)
            chains.append(chain)
            actions.append(action)
            picked.append(result.picked is not None)
        chain += 1
    return MapData(
        torch.from_numpy(np.stack(maps)).permute(0, 3, 1, 2).contiguous(), np.array(before), np.array(after),
        _chain_ends(chains), np.array(actions, np.float32), np.array(picked, dtype=bool),
    )  # fmt: skip


def shift_maps(maps: torch.Tensor, shifts: np.ndarray) -> torch.Tensor:
    """Translate each sample's maps (N, C, H, W) by its (rows, cols) shift, replicating the edges."""
    pad = int(np.abs(shifts).max()) if len(shifts) else 0
    if pad == 0:
        return maps
    n, _, h, w = maps.shape
    padded = F.pad(maps, (pad, pad, pad, pad), mode="replicate")
    return torch.stack(
        [padded[i, :, pad - dr : pad - dr + h, pad - dc : pad - dc + w] for i, (dr, dc) in enumerate(shifts)]
    )


# --- training -------------------------------------------------------------------------------------------------


def train_spatial(
    data: MapData, config: BCConfig, goal_conditioned: bool, seed: int, checkpoint: Path,
    on_progress: OnStage = silent, stage: str = "spatial",
) -> tuple[SpatialActionPolicy, TrainLog]:  # fmt: skip
    """Train the pick and place scorers on hindsight samples, each translated at random (maps and points)."""
    spatial = config.spatial
    grid = TopDownGrid(config.map_size)
    torch.manual_seed(seed)
    policy = SpatialActionPolicy(goal_conditioned, spatial.width)
    optimizer = torch.optim.Adam(policy.parameters(), lr=spatial.learning_rate)
    pick, place = data.pixels(grid)
    limits = np.array(config.map_size) - 1

    def loss_at(step: int) -> torch.Tensor:
        rng = step_rng(seed, f"spatial-{goal_conditioned}", step)
        rows, goals = data.hindsight(rng, spatial.batch_size, config.goal_horizon)
        shifts = rng.integers(-spatial.shift, spatial.shift + 1, size=(len(rows), 2))
        current = shift_maps(data.maps[data.before[rows]], shifts)
        goal = shift_maps(data.maps[data.after[goals]], shifts) if goal_conditioned else None
        picks = torch.from_numpy(np.clip(pick[rows] + shifts, 0, limits))
        places = torch.from_numpy(np.clip(place[rows] + shifts, 0, limits))
        return policy.loss(current, goal, picks, places)

    log = train(stage, {"policy": policy}, optimizer, spatial.train_steps, loss_at, checkpoint, on_progress=on_progress)
    return policy.eval(), log


def train_diffusion(
    data: MapData, config: BCConfig, goal_conditioned: bool, seed: int, checkpoint: Path,
    on_progress: OnStage = silent, stage: str = "diffusion",
) -> tuple[DiffusionPolicy, TrainLog]:  # fmt: skip
    """Train the Diffusion Policy (AdamW, cosine schedule with warm-up, EMA); the EMA copy is returned."""
    dp = config.diffusion
    torch.manual_seed(seed)
    policy = DiffusionPolicy(dp, goal_conditioned)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=dp.learning_rate, weight_decay=dp.weight_decay)
    scheduler = cosine_with_warmup(optimizer, dp.warmup_steps, dp.train_steps)
    ema = EMA(policy, dp.ema_decay)
    normalized = torch.from_numpy(normalize_actions(data.actions))

    def loss_at(step: int) -> torch.Tensor:
        rng = step_rng(seed, f"diffusion-{goal_conditioned}", step)
        rows, goals = data.hindsight(rng, dp.batch_size, config.goal_horizon)
        chunk = np.minimum(rows[:, None] + np.arange(dp.horizon)[None], data.chain_end[rows][:, None])
        current = data.maps[data.before[rows]]
        goal = data.maps[data.after[goals]] if goal_conditioned else None
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        return policy.loss(current, goal, normalized[torch.from_numpy(chunk)], generator)

    log = train(
        stage, {"policy": policy}, optimizer, dp.train_steps, loss_at, checkpoint, scheduler=scheduler, ema=ema,
        on_progress=on_progress,
    )  # fmt: skip
    averaged = ema.module
    assert isinstance(averaged, DiffusionPolicy)  # the EMA's copy of `policy`
    averaged.train_scheduler, averaged.sample_scheduler = policy.train_scheduler, policy.sample_scheduler
    return averaged.eval(), log


# --- controllers ----------------------------------------------------------------------------------------------


class _Maps:
    """The map of the scene the robot sees now, and each goal's map, computed once."""

    def __init__(self, grid: TopDownGrid) -> None:
        self.grid = grid
        self._goals: dict[int, torch.Tensor] = {}

    def now(self, world: GroundTruth) -> torch.Tensor:
        return torch.from_numpy(topdown(world.observe().view("top"), self.grid)).permute(2, 0, 1)[None]

    def goal(self, goal: Goal) -> torch.Tensor:
        key = id(goal)
        if key not in self._goals:
            self._goals[key] = torch.from_numpy(topdown(goal.view, self.grid)).permute(2, 0, 1)[None]
        return self._goals[key]


class SpatialController:
    """Runs a `SpatialActionPolicy`: the most likely (or a sampled) pick and place pixel, as workspace points."""

    def __init__(self, policy: SpatialActionPolicy, grid: TopDownGrid, sample: bool = False) -> None:
        self.policy = policy
        self.maps = _Maps(grid)
        self.sample = sample

    def act(self, world: GroundTruth, goal: Goal | None, step: int, rng: np.random.Generator) -> Action:
        goal_map = self.maps.goal(goal) if self.policy.goal_conditioned and goal is not None else None
        generator = torch.Generator().manual_seed(int(rng.integers(2**62))) if self.sample else None
        pick, place = self.policy.act(self.maps.now(world), goal_map, generator)
        (pr, pc), (qr, qc) = pick[0].tolist(), place[0].tolist()
        px, py = self.maps.grid.point(pr, pc)
        qx, qy = self.maps.grid.point(qr, qc)
        return (float(px), float(py), float(qx), float(qy), 0.0)


class DiffusionController:
    """Runs a `DiffusionPolicy`: denoises a chunk from the maps and executes its first action."""

    def __init__(self, policy: DiffusionPolicy, grid: TopDownGrid) -> None:
        self.policy = policy
        self.maps = _Maps(grid)

    def act(self, world: GroundTruth, goal: Goal | None, step: int, rng: np.random.Generator) -> Action:
        goal_map = self.maps.goal(goal) if self.policy.goal_conditioned and goal is not None else None
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        chunk = denormalize_actions(self.policy.sample(self.maps.now(world), goal_map, generator)[0].numpy())
        return tuple(float(v) for v in chunk[0])  # type: ignore[return-value]


class Retrieval:
    """Nearest-neighbour retrieval over an explorer's hindsight pairs (scene before, scene k ahead), k <= horizon:
    the pair whose change (the difference of the 4 x 4-pooled maps) is nearest the change the goal asks for
    from the scene now, and the first action of that pair replayed as it was. A change says where an object
    left and where it arrived, so a pair that made the same change from the same place acts as the goal needs;
    actions are absolute, so this can only succeed where the explorer moved the same objects between the same
    places (on the fixed scene: from its own first layout)."""

    def __init__(self, data: MapData, grid: TopDownGrid, goal_horizon: int) -> None:
        self.maps = _Maps(grid)
        pooled = self._pool(data.maps)
        rows, goals = [], []
        for i in range(len(data)):
            for k in range(goal_horizon):
                j = i + k
                if j > data.chain_end[i]:
                    break
                rows.append(i)
                goals.append(j)
        self.rows = np.array(rows)
        self.keys = pooled[data.after[goals]] - pooled[data.before[self.rows]]
        self.actions = data.actions

    @staticmethod
    def _pool(maps: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(maps, 4).flatten(1)

    def act(self, world: GroundTruth, goal: Goal | None, step: int, rng: np.random.Generator) -> Action:
        now = self._pool(self.maps.now(world))
        wanted = self._pool(self.maps.goal(goal)) - now if goal is not None else torch.zeros_like(now)
        best = int(((self.keys - wanted) ** 2).sum(dim=1).argmin())
        return tuple(float(v) for v in self.actions[self.rows[best]])  # type: ignore[return-value]


# --- the goal-free measures -----------------------------------------------------------------------------------


def free_rollouts(
    controller: Any, world: GroundTruth, layout: int, rollouts: int, actions: int, seed: int
) -> dict[str, Any]:
    """The paper's non-conditional test: rollouts of `actions` pick-places from `layout` without a goal; the
    distinct evaluation graphs reached other than the start ("# of achieved tasks") and the entropy of the
    graphs visited."""
    from .goals import _act

    visited, start = [], None
    for r in range(rollouts):
        rng = np.random.default_rng([seed, r, 4711])
        world.reset(layout)
        start = world.evaluation_graph().to_text()
        for step in range(actions):
            _act(world, controller.act(world, None, step, rng))
            visited.append(world.evaluation_graph().to_text())
    achieved = sorted({g for g in visited if g != start})
    return {"achieved_tasks": len(achieved), "entropy": state_entropy(visited), "rollouts": rollouts,
            "actions": actions, "graphs": achieved}  # fmt: skip
