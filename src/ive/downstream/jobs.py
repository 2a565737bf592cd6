"""The protocol's work, in units a process pool can run: building the test sets and the data once, then one job
per model (train, then test on every test set), each writing its result to ``OUT/jobs/<key>.json``.

`Context` is what every process needs to find and rebuild things (the output directory, the config, the world,
the explorers, the main budget); it is small and picklable, and each worker keeps its own simulator. Imports
torch inside the functions that train; knows nothing of tables.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ive.runs.config import WorldConfig
from ive.runs.recorder import STORE_FILE

from .config import DownstreamError
from .progress import OnStage, StageProgress, silent

_WORLDS: dict[tuple[Any, int], Any] = {}


def init_worker() -> None:
    """A pool worker: one torch thread (3-5x faster than two on a busy 2-core machine), one BLAS thread."""
    import torch

    from ive.runs.workers import single_threaded

    single_threaded()
    torch.set_num_threads(1)


@dataclass(frozen=True)
class Context:
    out: Path
    config: Any  # ProtocolConfig
    world_config: WorldConfig
    world_seed: int
    explorers: tuple[Any, ...]
    budget: int

    # --- places ---

    @property
    def tests(self) -> Path:
        return self.out / "tests"

    @property
    def data(self) -> Path:
        return self.out / "data"

    @property
    def jobs(self) -> Path:
        return self.out / "jobs"

    def world(self) -> Any:
        """This process's simulator of the runs' world (built once, reused by every job)."""
        key = (self.world_config, self.world_seed)
        if key not in _WORLDS:
            from ive.methods import make_world

            _WORLDS[key] = make_world(self.world_config, self.world_seed)
        return _WORLDS[key]

    def explorer(self, slug: str) -> Any:
        for explorer in self.all_explorers:
            if explorer.slug == slug:
                return explorer
        raise DownstreamError(f"no explorer {slug!r} in this protocol")

    @property
    def all_explorers(self) -> tuple[Any, ...]:
        return (*self.explorers, *self.controls)

    @property
    def controls(self) -> tuple[Any, ...]:
        """The positive control: one pseudo-explorer per explorer seed, trained on the planner's demonstrations."""
        if not (self.config.control and "bc" in self.config.tasks):
            return ()
        from .protocol import Explorer

        seeds = sorted({e.seed for e in self.explorers})
        firsts = {e.seed: e.first_layout for e in self.explorers}
        return tuple(
            Explorer("planner demos", s, "", f"control-seed{s}", self.budget, self.budget, firsts[s], control=True)
            for s in seeds
        )

    def fixed_set_name(self, explorer: Any) -> str:
        return f"fixed layout {explorer.first_layout}"

    def episode_layouts(self, seed: int) -> list[int]:
        """The layouts the explorers of `seed` saw within the main budget (the control demonstrates on them)."""
        from ive.runs.recorder import episode_seed

        episodes = max(1, -(-self.config.steps // self.config.episode_length))
        return [episode_seed(seed, e) for e in range(episodes)]

    # --- stage 2: test sets ---

    def prepare_tests(self, on_progress: OnStage = silent) -> None:
        """Every test set, built once from `config.test_seed` (nothing here reads an explorer's data)."""
        if "bc" in self.config.tasks:
            self._goal_sets(on_progress)
        if "wm" in self.config.tasks:
            self._wm_sets(on_progress)

    def goal_set(self, name: str) -> Any:
        from .testsets import load_goal_set

        goal_set = load_goal_set(self.tests / "goals", name)
        if goal_set is None:
            raise DownstreamError(f"no goal set {name!r} under {self.tests}: rerun the protocol to build it")
        return goal_set

    def goal_set_names(self, explorer: Any) -> list[str]:
        return [self.fixed_set_name(explorer), "unseen"]

    def _goal_sets(self, on_progress: OnStage) -> None:
        from .testsets import baselines, fixed_goals, layout_goals, load_goal_set, save_goal_set

        bc = self.config.bc
        seed = self.config.test_seed
        world = self.world()
        directory = self.tests / "goals"
        layouts = sorted({e.first_layout for e in self.explorers})
        names = ["validation", "unseen", *(f"fixed layout {layout}" for layout in layouts)]
        path = self.tests / "baselines.json"
        done = json.loads(path.read_text()) if path.is_file() else {}
        for i, name in enumerate(names):
            on_progress(StageProgress("test goals", i, len(names), "goal sets"))
            goal_set = load_goal_set(directory, name)
            if goal_set is None:
                if name == "validation":
                    goal_set = layout_goals(world, "control", seed, bc.validation_layouts, bc.validation_goals, name)
                elif name == "unseen":
                    goal_set = layout_goals(world, "unseen", seed, bc.unseen_layouts, bc.unseen_goals, name)
                else:
                    goal_set = fixed_goals(world, int(name.rsplit(" ", 1)[1]), bc.fixed_goals, seed, name)
                save_goal_set(goal_set, directory)
            if name not in done:
                done[name] = baselines(world, goal_set, bc.trials, seed, bc.slack)
                path.write_text(json.dumps(done, indent=2) + "\n")
        on_progress(StageProgress("test goals", len(names), len(names), "goal sets"))

    def wm_set_names(self) -> list[str]:
        methods = sorted({e.method for e in self.explorers if self.behaviour_run(e.method) is not None})
        return ["neutral", "structured", *(f"behaviour {m}" for m in methods)]

    def behaviour_run(self, method: str) -> Path | None:
        path = self.out / "behaviour" / _method_dir(method) / f"seed{self.config.behaviour_seed}"
        return path if (path / STORE_FILE).is_file() else None

    def _wm_sets(self, on_progress: OnStage) -> None:
        from .data import load_run, neutral_set, run_transition_set
        from .testsets import structured_set

        config, wm = self.config, self.config.wm
        world = self.world()
        sets = self.tests / "wm"
        if not (sets / "neutral.npz").is_file():
            made = neutral_set(
                self.world_config, self.world_seed, "heldout", config.test_seed, wm.heldout_layouts,
                wm.heldout_steps_per_layout, wm.view, on_progress,
            )  # fmt: skip
            replace(made, name="neutral").save(sets / "neutral.npz")
        if not (sets / "structured.npz").is_file():
            structured_set(
                world, config.test_seed, config.structured_layouts, view=wm.view, on_progress=on_progress
            ).save(sets / "structured.npz")
        if not (sets / "pool.npz").is_file():
            encoder = wm.encoder
            neutral_set(
                self.world_config, self.world_seed, "encoder", config.test_seed, encoder.layouts,
                encoder.steps_per_layout, wm.view, on_progress,
            ).save(sets / "pool.npz")  # fmt: skip
        methods = sorted({e.method for e in self.explorers if not e.control})
        self._behaviour_runs([m for m in methods if _runnable(m)], on_progress)
        for method in methods:
            run_dir = self.behaviour_run(method)
            path = sets / f"behaviour-{_method_dir(method)}.npz"
            if run_dir is None or path.is_file():
                continue
            run = load_run(run_dir)
            replace(run_transition_set(run, run.transitions, wm.view), name=f"behaviour {method}").save(path)

    def _behaviour_runs(self, methods: Sequence[str], on_progress: OnStage) -> None:
        """Each method's held-out behaviour: a run from `behaviour_seed` (layouts no training run saw)."""
        from ive.compare import compare

        from .protocol import _job_progress

        if not methods:
            return
        config = self.config
        result = compare(
            list(methods), [config.behaviour_seed], config.behaviour_steps, preset=config.preset,
            out=self.out / "behaviour", workers=config.workers if config.workers > 1 else 0,
            episode_length=config.episode_length, on_progress=_job_progress(on_progress, "behaviour runs"),
            oracles=False,
        )  # fmt: skip
        if result.failed:
            raise DownstreamError(f"behaviour runs failed: see {self.out / 'behaviour' / 'comparison.json'}")

    def wm_set(self, name: str) -> Any:
        from .data import TransitionSet

        stem = name if name in ("neutral", "structured", "pool") else f"behaviour-{_method_dir(name.split(' ', 1)[1])}"
        return TransitionSet.load(self.tests / "wm" / f"{stem}.npz")

    # --- stage 3: data ---

    def prepare_data(self, on_progress: OnStage = silent) -> list[Any]:
        """Each run's maps and frames at its largest budget and the control's demonstrations; returns the control's
        pseudo-explorers. (The world model's shared codec is a job of its own, which the policies need not wait
        for.)"""
        from .bc import planner_demos, run_map_data
        from .data import load_run, run_transition_set
        from .topdown import TopDownGrid

        config = self.config
        grid = TopDownGrid(config.bc.map_size)
        largest = {e.slug: self.largest_budget(e) for e in self.explorers}
        total = len(self.explorers) + len(self.controls) + 1
        done = 0
        for explorer in self.explorers:
            run = None
            maps = self.data / "maps" / f"{explorer.slug}.npz"
            if "bc" in config.tasks and not maps.is_file():
                run = load_run(Path(explorer.run))
                run_map_data(run, largest[explorer.slug], grid).save(maps)
            frames = self.data / "frames" / f"{explorer.slug}.npz"
            if "wm" in config.tasks and not frames.is_file():
                run = run or load_run(Path(explorer.run))
                run_transition_set(run, run.transitions[: largest[explorer.slug]], config.wm.view).save(frames)
            done += 1
            on_progress(StageProgress("data", done, total, "runs"))
        for control in self.controls:
            maps = self.data / "maps" / f"{control.slug}.npz"
            if not maps.is_file():
                demos = planner_demos(self.world(), self.episode_layouts(control.seed), self.budget, grid, control.seed)
                demos.save(maps)
            done += 1
            on_progress(StageProgress("data", done, total, "runs"))
        on_progress(StageProgress("data", total, total, "runs"))
        return list(self.controls)

    def largest_budget(self, explorer: Any) -> int:
        budgets = [self.budget]
        if explorer.method in self.config.scaling_methods:
            budgets += [b for b in self.config.scaling_budgets if b <= explorer.executed]
        return max(budgets)


def _method_dir(method: str) -> str:
    from ive.compare import method_dirname

    return method_dirname(method)


def _runnable(method: str) -> bool:
    """Whether `ive compare` can run `method` for its held-out behaviour: a registered method that needs no
    person (people's sessions join as run directories and have no behaviour run)."""
    from ive.methods import MethodError, parse_method

    if method.startswith("human"):
        return False
    try:
        parse_method(method)
    except (MethodError, ValueError):
        return False
    return True


# --- stage 4: one model ----------------------------------------------------------------------------------------


def result_path(out: Path, job: Any) -> Path:
    return out / "jobs" / f"{job.key}.json"


def finished_results(out: Path, jobs: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """The results on disk of those of `jobs` that finished, by key."""
    results = {job.key: read_result(out, job) for job in jobs}
    return {key: result for key, result in results.items() if result is not None}


def read_result(out: Path, job: Any) -> dict[str, Any] | None:
    path = result_path(out, job)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None  # a result cut off mid-write: the job runs again


def execute(context: Context, job: Any) -> dict[str, Any]:
    """Train and test one model, write its result, and return it (wall and CPU seconds included)."""
    init_worker()
    clock, cpu = time.perf_counter(), time.process_time()
    if job.task == "codec":
        from .wm import shared_codec

        shared_codec(context.wm_set("pool"), context.config.wm, context.data / "codec")
        result: dict[str, Any] = {"job": asdict(job), "key": job.key, "explorer": None}
    else:
        explorer = context.explorer(job.explorer)
        result = _world_model(context, job, explorer) if job.task == "wm" else _policy(context, job, explorer)
        result = {"job": asdict(job), "key": job.key, "explorer": asdict(explorer), **result}
    result |= {"wall_seconds": time.perf_counter() - clock, "cpu_seconds": time.process_time() - cpu}
    path = result_path(context.out, job)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".partial")
    temporary.write_text(json.dumps(result, indent=1) + "\n")
    temporary.replace(path)
    return result


def _maps(context: Context, explorer: Any, budget: int) -> Any:
    from .bc import MapData

    data = MapData.load(context.data / "maps" / f"{explorer.slug}.npz")
    if len(data) < budget:
        raise DownstreamError(f"{explorer.label}: {len(data)} transitions prepared, the job needs {budget}")
    return data.prefix(budget)


def _policy(context: Context, job: Any, explorer: Any) -> dict[str, Any]:
    from .bc import DiffusionController, Retrieval, SpatialController, free_rollouts, train_diffusion, train_spatial
    from .goals import evaluate
    from .testsets import rollout_record
    from .topdown import TopDownGrid

    config = context.config.bc
    grid = TopDownGrid(config.map_size)
    data = _maps(context, explorer, job.budget)
    goal_conditioned = job.variant == "goal"
    checkpoint = context.out / "checkpoints" / f"{job.key}.ckpt"
    info: dict[str, Any] = {"transitions": len(data), "moved": int(data.picked.sum())}
    if job.learner == "spatial":
        spatial, log = train_spatial(data, config, goal_conditioned, job.train_seed, checkpoint)
        controller: Any = SpatialController(spatial, grid, config.spatial.sample)
    elif job.learner == "diffusion":
        diffusion, log = train_diffusion(data, config, goal_conditioned, job.train_seed, checkpoint)
        controller = DiffusionController(diffusion, grid)
    else:
        log = None
        controller = Retrieval(data, grid, config.goal_horizon)
    if log is not None:
        info |= {"train_steps": log.steps, "train_seconds": log.seconds, "train_cpu_seconds": log.cpu_seconds,
                 "final_loss": log.final_loss}  # fmt: skip
    world = context.world()
    seed = int(np.random.SeedSequence([context.config.test_seed, job.train_seed, 5]).generate_state(1)[0])
    sets = {}
    for name in context.goal_set_names(explorer):
        goal_set = context.goal_set(name)
        rollouts = evaluate(controller, world, goal_set.goals, config.trials, seed, slack=config.slack)
        sets["fixed" if name.startswith("fixed") else name] = {"set": name, **rollout_record(rollouts)}
    info["tests"] = sets
    if not goal_conditioned:
        info["free"] = free_rollouts(
            controller, world, explorer.first_layout, config.free_rollouts, config.free_actions, seed
        )
    return info


def _world_model(context: Context, job: Any, explorer: Any) -> dict[str, Any]:
    from .data import TransitionSet
    from .wm import evaluate_world_model, load_codec, split_train_val, train_world_model

    config = context.config.wm
    frames = TransitionSet.load(context.data / "frames" / f"{explorer.slug}.npz")
    if len(frames) < job.budget:
        raise DownstreamError(f"{explorer.label}: {len(frames)} transitions prepared, the job needs {job.budget}")
    data = frames.subset(range(job.budget))
    train, validation = split_train_val(data, config.validation_fraction, config.validation_block, config.data_seed)
    codec = load_codec(context.data / "codec")
    directory = context.out / "checkpoints" / job.key
    predictor, info = train_world_model(train, validation, codec, config, directory, job.train_seed)
    tests = {
        name: evaluate_world_model(predictor, codec, context.wm_set(name), config, seed=context.config.test_seed)
        for name in context.wm_set_names()
    }
    return {"transitions": len(data), "moved": int(data.moved.sum()), "train": info, "tests": tests}
