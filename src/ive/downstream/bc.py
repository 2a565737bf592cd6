"""`ive downstream bc`: a goal-conditioned Diffusion Policy per explorer, tested in the simulator (paper, Table 1).

Training data are an explorer's first `budget` executed transitions, with hindsight goals: from the view
before transition i, the goal is the view after transition i + k - 1 (k drawn from 1..goal_horizon within
the episode) and the target is the chunk of actions i .. i + horizon - 1 (the episode's last action
repeated past its end, as Diffusion Policy pads). The goal-free variant learns the same chunks from the
view alone.

The test (`scene_and_goals`): one fixed scene on a reserved layout seed; goals made by executing scripted
skill sequences with the action tools from that scene (half of one skill, half of two; each goal changes
the evaluation graph, and they are distinct), rendered as goal images. A rollout starts from the scene,
samples a chunk, executes `n_action_steps` of its pick-places, looks again, up to `max_actions`; it
succeeds when the evaluation graph equals the goal's. The goal-free policy's rollouts report the distinct
graphs it reaches other than the start ("# of achieved tasks") and the entropy of the graphs it visits.
Imports torch.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ive.metrics import state_entropy
from ive.runs.config import WorldConfig

from .bc_config import BCConfig
from .config import DownstreamError, claim_output, require, reserved_seed
from .data import (
    ExplorerRun,
    denormalize_actions,
    equal_budget,
    load_run,
    normalize_actions,
    run_slugs,
    shared_world,
)
from .policy import DiffusionPolicy
from .progress import OnStage, StageProgress, silent
from .training import EMA, TrainLog, cosine_with_warmup, step_rng, train

RESULTS_FILE = "bc_results.json"


def resize(frames: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """uint8 frames (N, H, W, 3) -> float (N, 3, h, w) in [0, 1], area-averaged to `size`."""
    images = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255)
    return F.interpolate(images, size=size, mode="area")


# --- training data --------------------------------------------------------------------------------------------


@dataclass
class PolicyData:
    """An explorer's views (distinct, resized), and for each transition the indices of its views and its chunk."""

    views: torch.Tensor  # (V, 3, h, w)
    before: np.ndarray  # (N,) view index of the scene before transition i
    after: np.ndarray  # (N,) view index of the scene after transition i
    episode_end: np.ndarray  # (N,) index of the last transition of i's episode (within the budget)
    actions: torch.Tensor  # (N, 5) normalised

    def batch(self, rng: np.random.Generator, size: int, horizon: int, goal_horizon: int):
        rows = rng.integers(len(self.actions), size=size)
        reach = np.minimum(rng.integers(1, goal_horizon + 1, size=size) - 1, self.episode_end[rows] - rows)
        goals = self.views[self.after[rows + reach]]
        chunk = np.minimum(rows[:, None] + np.arange(horizon)[None], self.episode_end[rows][:, None])
        return self.views[self.before[rows]], goals, self.actions[torch.from_numpy(chunk)]


def policy_data(run: ExplorerRun, budget: int, size: tuple[int, int]) -> PolicyData:
    transitions = run.transitions[:budget]
    keys: dict[tuple[str, int], int] = {}
    for t in transitions:
        keys.setdefault(t.before, len(keys))
        keys.setdefault(t.after, len(keys))
    frames = run.frames(list(keys), "top")
    ends = np.zeros(len(transitions), dtype=np.int64)
    last = len(transitions) - 1
    for i in range(len(transitions) - 1, -1, -1):
        if i < len(transitions) - 1 and transitions[i + 1].episode != transitions[i].episode:
            last = i
        ends[i] = last
    return PolicyData(
        resize(frames, size),
        np.array([keys[t.before] for t in transitions]),
        np.array([keys[t.after] for t in transitions]),
        ends,
        torch.from_numpy(normalize_actions(np.array([t.action for t in transitions]))),
    )


def shift(images: torch.Tensor, rng: np.random.Generator, pad: int = 4) -> torch.Tensor:
    """Random shifts by up to `pad` pixels (pad by edge replication, crop), the same shift for a sample's images."""
    n, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, n))
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(n)])


def train_policy(
    data: PolicyData, config: BCConfig, goal_conditioned: bool, directory: Path, on_progress: OnStage, stage: str
) -> tuple[DiffusionPolicy, TrainLog]:
    """Train one policy (AdamW, cosine schedule with warm-up, EMA); returns the EMA copy, which is evaluated."""
    variant = "goal" if goal_conditioned else "free"
    torch.manual_seed(config.seed)
    policy = DiffusionPolicy(config, goal_conditioned)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    scheduler = cosine_with_warmup(optimizer, config.warmup_steps, config.train_steps)
    ema = EMA(policy, config.ema_decay)

    def loss_at(step: int) -> torch.Tensor:
        rng = step_rng(config.seed, f"policy-{variant}", step)
        current, goal, actions = data.batch(rng, config.batch_size, config.horizon, config.goal_horizon)
        both = shift(torch.cat([current, goal], dim=1), rng)
        current, goal = both[:, :3], both[:, 3:]
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        return policy.loss(current, goal if goal_conditioned else None, actions, generator)

    log = train(
        stage, {"policy": policy}, optimizer, config.train_steps, loss_at, directory / f"policy-{variant}.ckpt",
        config.checkpoint_every, scheduler=scheduler, ema=ema, on_progress=on_progress,
    )  # fmt: skip
    ema.module.train_scheduler, ema.module.sample_scheduler = policy.train_scheduler, policy.sample_scheduler
    return ema.module.eval(), log


# --- the test scene and its goals -------------------------------------------------------------------------------


@dataclass
class Goal:
    """A goal: the skills that made it from the test scene, its evaluation graph and its images."""

    skills: tuple[str, ...]
    graph: str
    image: np.ndarray  # top view, uint8
    front: np.ndarray


@dataclass
class TestScene:
    """The fixed initial scene (its reserved layout seed, graph and top view) and the goals made from it."""

    seed: int
    graph: str
    image: np.ndarray
    goals: list[Goal]


def scene_and_goals(world_config: WorldConfig, world_seed: int, config: BCConfig, attempts: int = 400) -> TestScene:
    """The test scene on `reserved_seed("bc-scene", seed, 0)` and `config.goals` goals from scripted skills.

    Candidates are the random tool selector's draws (seeded); a goal is kept when every skill succeeded, the
    evaluation graph differs from the start and from every goal kept, and (for two skills) the skills move two
    different objects and the graph differs from the one after the first skill alone. DownstreamError if the
    scene yields too few.
    """
    from ive.methods import make_world
    from ive.tools import DEFAULT_TOOLS, ActionTools

    seed = reserved_seed("bc-scene", config.seed, 0)
    rng = np.random.default_rng([config.seed, 4242])
    world = make_world(world_config, world_seed)
    try:
        start = world.reset(seed)
        start_graph = world.evaluation_graph().to_text()
        start_image = np.array(start.view("top").rgb)
        lengths = [1] * (config.goals - config.goals // 2) + [2] * (config.goals // 2)
        goals: list[Goal] = []
        seen = {start_graph}
        for length in lengths:
            for _ in range(attempts):
                goal = _try_goal(world, seed, length, DEFAULT_TOOLS, ActionTools, rng, seen)
                if goal is not None:
                    goals.append(goal)
                    seen.add(goal.graph)
                    break
            else:
                raise DownstreamError(f"no {length}-skill goal found from the test scene in {attempts} draws")
    finally:
        world.close()
    return TestScene(seed, start_graph, start_image, goals)


def _try_goal(world: Any, seed: int, length: int, tools: Any, executor: Any, rng: np.random.Generator, seen: set):
    world.reset(seed)
    actions = executor(world, world.workspace, int(rng.integers(2**31)), tools)
    skills, graphs, moved = [], [], set()
    for _ in range(length):
        skill = tools.sample(world.objects, rng)
        if skill.obj in moved:  # moving one object twice is a one-skill goal in disguise
            return None
        moved.add(skill.obj)
        outcome = actions.execute(skill)
        if not outcome.succeeded:
            return None
        skills.append(str(skill))
        graphs.append(world.evaluation_graph().to_text())
    if graphs[-1] in seen or (length > 1 and graphs[-1] == graphs[-2]):
        return None
    observation = world.observe()
    return Goal(
        tuple(skills), graphs[-1], np.array(observation.view("top").rgb), np.array(observation.view("front").rgb)
    )


# --- rollouts -------------------------------------------------------------------------------------------------


def _seed(*values: int) -> int:
    return int(np.random.SeedSequence(list(values)).generate_state(1, np.uint64)[0] >> 2)


def _act(world: Any, chunk: np.ndarray) -> None:
    """Execute one action of a chunk (raw pick x, y, place x, y, rotation); a command the robot refuses (out of
    reach: `PickPlaceError`, a ValueError) does nothing."""
    pick, place, rotation = chunk[:2], chunk[2:4], float(chunk[4])
    with contextlib.suppress(ValueError):
        world.pick_place((float(pick[0]), float(pick[1])), (float(place[0]), float(place[1])), rotation)


def evaluate_goals(
    policy: DiffusionPolicy, scene: TestScene, world: Any, config: BCConfig, on_progress: OnStage, stage: str
) -> dict[str, Any]:
    """Goal-conditioned rollouts: `trials` per goal; success when the evaluation graph equals the goal's."""
    results, reached = [], []
    total = len(scene.goals) * config.trials
    for g, goal in enumerate(scene.goals):
        goal_image = resize(goal.image[None], config.image_size)
        for trial in range(config.trials):
            generator = torch.Generator().manual_seed(_seed(config.seed, g, trial))
            observation = world.reset(scene.seed)
            success, used = False, 0
            while used < config.max_actions and not success:
                current = resize(np.array(observation.view("top").rgb)[None], config.image_size)
                chunk = denormalize_actions(policy.sample(current, goal_image, generator)[0].numpy())
                for action in chunk[: config.n_action_steps]:
                    _act(world, action)
                    used += 1
                    if world.evaluation_graph().to_text() == goal.graph:
                        success = True
                    if success or used >= config.max_actions:
                        break
                observation = world.observe()
            results.append({"goal": g, "trial": trial, "success": success, "actions": used})
            if trial == 0:
                reached.append(np.array(world.observe().view("top").rgb))
            on_progress(StageProgress(stage, len(results), total, "rollouts"))
    successes = sum(r["success"] for r in results)
    return {"successes": successes, "trials": len(results), "rollouts": results, "reached": reached}


def evaluate_free(
    policy: DiffusionPolicy, scene: TestScene, world: Any, config: BCConfig, on_progress: OnStage, stage: str
) -> dict[str, Any]:
    """Goal-free rollouts from the test scene: the distinct graphs reached (not the start) and their entropy."""
    visited, finals = [], []
    for rollout in range(config.free_rollouts):
        generator = torch.Generator().manual_seed(_seed(config.seed, 777, rollout))
        observation = world.reset(scene.seed)
        used = 0
        while used < config.free_actions:
            current = resize(np.array(observation.view("top").rgb)[None], config.image_size)
            chunk = denormalize_actions(policy.sample(current, None, generator)[0].numpy())
            for action in chunk[: min(config.n_action_steps, config.free_actions - used)]:
                _act(world, action)
                used += 1
                visited.append(world.evaluation_graph().to_text())
            observation = world.observe()
        finals.append(visited[-1])
        on_progress(StageProgress(stage, rollout + 1, config.free_rollouts, "rollouts"))
    achieved = {g for g in visited if g != scene.graph}
    return {
        "achieved_tasks": len(achieved),
        "entropy": state_entropy(visited),
        "distinct_final_graphs": len(set(finals)),
        "rollouts": config.free_rollouts,
        "graphs": sorted(achieved),
    }


# --- the whole job ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BCResult:
    """What `train_policies` wrote: one row per explorer, the table and the figure."""

    out: Path
    rows: tuple[dict[str, Any], ...]
    table: Path
    figure: Path
    shared: dict[str, Any]


def train_policies(
    train_dirs: Sequence[Path], out: Path, config: BCConfig | None = None, on_progress: OnStage = silent
) -> BCResult:
    """Train and test the policies of `config.variants` for each run in `train_dirs` (equal budgets); resumable."""
    require()
    config = config or BCConfig()
    torch.set_num_threads(1)
    runs = [load_run(Path(d)) for d in train_dirs]
    budget = equal_budget(runs, config.budget)
    world_config, world_seed = shared_world(runs)
    out = Path(out)
    claim_output(out, config, [str(r.run_dir.resolve()) for r in runs], budget, "policy")
    on_progress(StageProgress("goals", 0, config.goals, "goals"))
    scene = scene_and_goals(world_config, world_seed, config)
    on_progress(StageProgress("goals", config.goals, config.goals, "goals"))
    shared = {
        "budget": budget,
        "world": world_config.scene,
        "scene": {
            "seed": scene.seed, "graph": scene.graph, "goals": len(scene.goals), "trials": config.trials,
            "max_actions": config.max_actions, "free_rollouts": config.free_rollouts,
            "free_actions": config.free_actions,
            "goal_skills": [list(g.skills) for g in scene.goals], "goal_graphs": [g.graph for g in scene.goals],
        },
    }  # fmt: skip
    from ive.methods import make_world

    rows, reached = [], {}
    world = make_world(world_config, world_seed)
    try:
        for run, slug in zip(runs, run_slugs(runs), strict=True):
            row, frames = _one_explorer(run, slug, budget, scene, world, config, out, on_progress)
            rows.append(row)
            if frames:
                reached[run.label] = frames
    finally:
        world.close()
    (out / RESULTS_FILE).write_text(json.dumps({"shared": shared, "rows": rows}, indent=2) + "\n")
    from .report import bc_figure, bc_table

    goals = [
        {"skills": g.skills, "image": g.image, "success": {r["label"]: _first_trial(r, i) for r in rows}}
        for i, g in enumerate(scene.goals)
    ]
    table = bc_table(rows, shared, out / "bc_table.md")
    figure = bc_figure(scene.image, goals, reached, out / "bc_goals.png")
    return BCResult(out, tuple(rows), table, figure, shared)


def _first_trial(row: dict[str, Any], goal: int) -> bool | None:
    for rollout in (row.get("goal") or {}).get("rollouts", []):
        if rollout["goal"] == goal and rollout["trial"] == 0:
            return bool(rollout["success"])
    return None


def _one_explorer(
    run: ExplorerRun, slug: str, budget: int, scene: TestScene, world: Any, config: BCConfig, out: Path,
    on_progress: OnStage,
) -> tuple[dict[str, Any], list[np.ndarray]]:  # fmt: skip
    directory = out / "explorers" / slug
    directory.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()
    data = policy_data(run, budget, config.image_size)
    row: dict[str, Any] = {
        "label": run.label, "method": run.method, "seed": run.seed, "run": str(run.run_dir), "slug": slug,
        "budget": budget, "picked": int(sum(t.picked for t in run.transitions[:budget])),
        "prepare_seconds": time.perf_counter() - clock,
    }  # fmt: skip
    wall = row["prepare_seconds"]
    reached: list[np.ndarray] = []
    for variant in config.variants:
        goal_conditioned = variant == "goal"
        policy, log = train_policy(data, config, goal_conditioned, directory, on_progress, f"{slug} {variant} policy")
        clock = time.perf_counter()
        if goal_conditioned:
            result = evaluate_goals(policy, scene, world, config, on_progress, f"{slug} goal test")
            reached = result.pop("reached")
        else:
            result = evaluate_free(policy, scene, world, config, on_progress, f"{slug} free test")
        result |= {
            "train_steps": log.steps, "train_seconds": log.seconds, "train_cpu_seconds": log.cpu_seconds,
            "final_loss": log.final_loss,
            "eval_seconds": time.perf_counter() - clock,
        }  # fmt: skip
        wall += log.seconds + result["eval_seconds"]
        row[variant] = result
    row["wall_seconds"] = wall
    (directory / "metrics.json").write_text(json.dumps(row, indent=2) + "\n")
    return row, reached
