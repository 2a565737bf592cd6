"""The downstream protocol (the paper's Tables 1 and 2, made measurable): explorers' runs, test sets fixed before any
training, one job per model, run resumably on a process pool, and the tables with every baseline.

`run_protocol(config, out)`:

1. **Runs.** `ive compare` of `config.methods` x explorer seeds for `config.steps` interactions into
   ``OUT/runs`` (or the runs of an existing comparison, or any run directories, e.g. people's `ive play`
   sessions). Every explorer trains on the same number of executed transitions, its first ones: `budget`
   (capped by the fewest any run has), and each of `scaling_budgets` for the scaling curves.
2. **Test sets** (``OUT/tests``), from `config.test_seed` alone: for the policies, the fixed initial scene of each
   explorer seed (its runs' first layout) with `fixed_goals` goals, goals on unseen reserved layouts, and
   validation goals; chance and oracle replay on each. For the world model, a neutral set (random
   object-directed pick-places on reserved layouts), a structured set (stacks, multi-relation scenes) and each
   method's held-out behaviour on unseen layouts (a run of `behaviour_steps` from `behaviour_seed`). The codec's
   neutral frame pool too.
3. **Data** (``OUT/data``): each run's transitions as top-down maps (policies) and frames (world model), once,
   at its largest budget; smaller budgets are prefixes. The positive control's data: the ground-truth
   planner's demonstrations on each explorer seed's layouts, the same number of transitions.
4. **Jobs** (``OUT/jobs/*.json``), on `workers` processes: per run, budget and training seed, a world model
   and each learner x variant; retrieval per run and budget. A finished job is skipped on a rerun; a training
   continues from its checkpoint.
5. **Tables** (`ive.downstream.report`).

Layers: above `ive.compare` and `ive.methods`; imports torch only inside jobs.
"""

from __future__ import annotations

import json
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from ive.runs.config import ConfigError, WorldConfig, check_count
from ive.runs.recorder import STORE_FILE

from .bc_config import BCConfig
from .config import DownstreamError, WMConfig, require
from .progress import OnStage, StageProgress, silent

PROTOCOL_FILE = "protocol.json"
RESULTS_FILE = "results.json"
DEFAULT_METHODS = ("ive", "random", "rule", "sac-rnd", "sac-re3")


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything that decides the protocol's numbers; written to ``OUT/protocol.json`` and checked on a rerun.

    Attributes:
        methods: explorers run here (`ive compare` names); more can join as run directories.
        seeds: explorer seeds 0 .. seeds - 1; train_seeds: training seeds per (run, budget), 0 .. train_seeds - 1.
        steps: interactions per explorer run (more than `budget`, so that explorers whose skills sometimes
            execute nothing still reach it); episode_length: interactions per layout.
        budget: executed transitions per explorer in the main tables (capped by the fewest any run has).
        scaling_methods, scaling_budgets, scaling_train_seeds: the data-scaling curves (budgets above a run's
            executed count are left out).
        preset: the scene.
        test_seed: fixes every test set, independently of explorer and training seeds.
        behaviour_seed, behaviour_steps: the world model's held-out behaviour runs (unseen layouts).
        structured_layouts: layouts of the structured world-model set.
        control: train the learners on the planner's own demonstrations too (the positive control).
        tasks: ``wm`` (world model) and ``bc`` (policies).
        workers: processes that run jobs (1: in this process).
        wm, bc: the models' configs (the world model's neutral test set: 20 reserved layouts x 15 pick-places,
            fewer than `ive downstream wm`'s own 50, since the protocol tests every model on six more sets).
    """

    methods: tuple[str, ...] = DEFAULT_METHODS
    seeds: int = 3
    train_seeds: int = 2
    steps: int = 480
    episode_length: int = 100
    budget: int = 400
    scaling_methods: tuple[str, ...] = ("ive", "random")
    scaling_budgets: tuple[int, ...] = (50, 100, 200, 400)
    scaling_train_seeds: int = 1
    preset: str = "vima5"
    test_seed: int = 0
    behaviour_seed: int = 1000
    behaviour_steps: int = 100
    structured_layouts: int = 20
    control: bool = True
    tasks: tuple[str, ...] = ("wm", "bc")
    workers: int = 2
    wm: WMConfig = field(default_factory=lambda: WMConfig(heldout_layouts=20))
    bc: BCConfig = field(default_factory=BCConfig)

    def __post_init__(self) -> None:
        for name in ("methods", "scaling_methods", "scaling_budgets", "tasks"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if isinstance(self.wm, dict):
            object.__setattr__(self, "wm", WMConfig(**self.wm))
        if isinstance(self.bc, dict):
            object.__setattr__(self, "bc", BCConfig(**self.bc))
        for name in ("seeds", "train_seeds", "steps", "episode_length", "workers", "scaling_train_seeds"):
            check_count(name, getattr(self, name))
        check_count("budget", self.budget, 2)
        for budget in self.scaling_budgets:
            check_count("scaling budget", budget, 2)
        check_count("behaviour_steps", self.behaviour_steps)
        check_count("structured_layouts", self.structured_layouts)
        unknown = set(self.tasks) - {"wm", "bc"}
        if unknown or not self.tasks:
            raise ConfigError(f"tasks must be some of 'wm', 'bc'; got {list(self.tasks)}")

    @classmethod
    def tiny(cls, **changes: Any) -> ProtocolConfig:
        """The CI size: every path of the protocol, two small explorers, in a few minutes."""
        base = cls(
            methods=("ive", "random"), seeds=1, train_seeds=1, steps=16, episode_length=8, budget=12,
            scaling_budgets=(6, 12), behaviour_steps=8, structured_layouts=2, workers=1,
            wm=WMConfig.tiny(), bc=BCConfig.tiny(),
        )  # fmt: skip
        return replace(base, **changes)


# --- explorers ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Explorer:
    """One run the models learn from: its method, seed, directory, slug, executed transitions and first layout."""

    method: str
    seed: int
    run: str
    slug: str
    executed: int
    moved: int
    first_layout: int
    control: bool = False

    @property
    def label(self) -> str:
        return f"{self.method} seed {self.seed}"


@dataclass(frozen=True)
class Job:
    """One model to train and test (or, for retrieval, only to test)."""

    task: str
    explorer: str
    budget: int
    train_seed: int = 0
    learner: str = ""
    variant: str = ""

    @property
    def key(self) -> str:
        if self.task == "codec":
            return "codec"
        parts = [self.task, self.explorer, f"b{self.budget}"]
        if self.task == "bc":
            parts += [self.learner, self.variant]
        if self.learner != "retrieval":
            parts.append(f"t{self.train_seed}")
        return "-".join(parts)

    @property
    def weight(self) -> float:
        """A rough relative cost, for the progress bar's estimate of what is left."""
        if self.task == "codec":
            return 4.0
        if self.task == "wm":
            return 1.2
        return {"spatial": 1.0, "diffusion": 1.2, "retrieval": 0.15}[self.learner]


CODEC_JOB = Job("codec", "", 0)
"""The world model's shared encoder and decoder, trained once; every world-model job waits for it."""


@dataclass(frozen=True)
class ProtocolResult:
    """What `run_protocol` wrote: the explorers, every job's result, the tables and figures."""

    out: Path
    explorers: tuple[Explorer, ...]
    results: dict[str, dict[str, Any]]
    files: tuple[Path, ...]
    seconds: dict[str, float]
    failed: dict[str, str] = field(default_factory=dict)


def claim(out: Path, config: ProtocolConfig, extra_runs: Sequence[Path], comparison: Path | None) -> None:
    """Write ``OUT/protocol.json``, or check the one there is this protocol's (so a rerun resumes it)."""
    record = {
        "config": json.loads(json.dumps(asdict(config))),
        "runs": [str(Path(r).resolve()) for r in extra_runs],
        "comparison": str(Path(comparison).resolve()) if comparison else None,
    }
    path = out / PROTOCOL_FILE
    if path.is_file():
        try:
            existing = json.loads(path.read_text())
        except json.JSONDecodeError:
            existing = None
        ignore = ("workers",)
        same = existing is not None and {k: v for k, v in existing.get("config", {}).items() if k not in ignore} == {
            k: v for k, v in record["config"].items() if k not in ignore
        }
        if not same or existing.get("runs") != record["runs"] or existing.get("comparison") != record["comparison"]:
            raise DownstreamError(
                f"{out} holds another downstream protocol ({PROTOCOL_FILE} differs): choose another --out"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")


def make_runs(config: ProtocolConfig, out: Path, comparison: Path | None, on_progress: OnStage) -> list[Path]:
    """The explorer runs: an existing comparison's finished runs, or `ive compare` of the methods (resumed)."""
    from ive.compare import CompareError, compare, load_comparison

    if comparison is not None:
        try:
            record = load_comparison(comparison)
        except CompareError as error:
            raise DownstreamError(str(error)) from None
        return [d for _, _, d in record.run_dirs() if (d / STORE_FILE).is_file() and (d / "metrics.json").is_file()]
    if not config.methods:
        return []
    runs_out = out / "runs"
    result = compare(
        list(config.methods), config.seeds, config.steps, preset=config.preset, out=runs_out,
        workers=config.workers if config.workers > 1 else 0, episode_length=config.episode_length,
        on_progress=_job_progress(on_progress, "explorer runs"), oracles=False,
    )  # fmt: skip
    if result.failed:
        raise DownstreamError(f"{len(result.failed)} explorer runs failed; see {runs_out / 'comparison.json'}")
    return [Path(job.out) if Path(job.out).is_absolute() else runs_out / job.out for job in result.jobs]


def _job_progress(on_progress: OnStage, stage: str) -> Callable[[Any], None]:
    """An `ive compare` progress callback drawn as one stage: finished jobs of all."""
    finished: set[tuple[str, int]] = set()
    total: set[tuple[str, int]] = set()

    def update(event: Any) -> None:
        key = (getattr(event, "method", ""), getattr(event, "seed", 0))
        total.add(key)
        if getattr(event, "status", "") in ("ran", "resumed", "skipped", "failed", "stopped"):
            finished.add(key)
        on_progress(StageProgress(stage, len(finished), max(len(total), len(finished)), "runs"))

    return update


def load_explorers(run_dirs: Sequence[Path]) -> tuple[list[Explorer], WorldConfig, int]:
    """The runs as explorers (slugs unique), and the world they share (DownstreamError if they differ)."""
    from .data import load_run, run_slugs, shared_world

    runs = [load_run(Path(d)) for d in run_dirs]
    if not runs:
        raise DownstreamError("no run to learn from: pass run directories, a comparison or methods to run")
    world, world_seed = shared_world(runs)
    explorers = []
    for run, slug in zip(runs, run_slugs(runs), strict=True):
        if not run.transitions:
            raise DownstreamError(f"{run.run_dir}: no executed interaction, nothing to learn from")
        first = min(run.episodes)
        explorers.append(
            Explorer(
                run.method, run.seed, str(run.run_dir), slug, len(run.transitions),
                sum(t.picked for t in run.transitions), int(run.episodes[first].seed),
            )
        )  # fmt: skip
    return explorers, world, world_seed


def main_budget(config: ProtocolConfig, explorers: Sequence[Explorer]) -> int:
    """`config.budget`, capped by the fewest executed transitions of any explorer."""
    fewest = min(e.executed for e in explorers)
    if fewest < 2:
        raise DownstreamError("a run with fewer than 2 executed interactions: nothing to learn from")
    return min(config.budget, fewest)


def plan_jobs(config: ProtocolConfig, explorers: Sequence[Explorer], budget: int) -> list[Job]:
    """Every job without duplicates, in the order a long run that is stopped early should have done them: the
    main budget first (so the main tables fill in first), and there the positive control's policies (which say
    whether a learner can learn at all), then every explorer's world model, then their policies. The scaling
    curves come last and take the world model and the first learner's goal-conditioned policy only."""
    jobs: dict[str, Job] = {}
    bc = config.bc

    def add(job: Job) -> None:
        jobs.setdefault(job.key, job)

    def policies(explorer: Explorer, b: int, train_seeds: int, learners: Sequence[str], variants: Sequence[str]):
        for learner in learners:
            if learner == "retrieval":
                add(Job("bc", explorer.slug, b, 0, "retrieval", "goal"))
                continue
            for variant in variants:
                if variant == "free" and learner not in bc.free_learners:
                    continue
                for t in range(bc.train_seeds(learner, variant, train_seeds)):
                    add(Job("bc", explorer.slug, b, t, learner, variant))

    if "wm" in config.tasks:
        add(CODEC_JOB)
    if "bc" in config.tasks:
        for explorer in (e for e in explorers if e.control):
            policies(explorer, budget, config.train_seeds, bc.learners, bc.variants)
    if "wm" in config.tasks:
        for explorer in (e for e in explorers if not e.control):
            for t in range(config.train_seeds):
                add(Job("wm", explorer.slug, budget, t))
    if "bc" in config.tasks:
        for explorer in explorers:
            policies(explorer, budget, config.train_seeds, bc.learners, bc.variants)
    for explorer in explorers:
        if explorer.method not in config.scaling_methods or explorer.control:
            continue
        for b in config.scaling_budgets:
            if b > explorer.executed or b == budget:
                continue
            if "wm" in config.tasks:
                for t in range(config.scaling_train_seeds):
                    add(Job("wm", explorer.slug, b, t))
            if "bc" in config.tasks:
                policies(explorer, b, config.scaling_train_seeds, bc.learners[:1], ("goal",))
    return list(jobs.values())


# --- the whole protocol ----------------------------------------------------------------------------------------


def run_protocol(
    config: ProtocolConfig,
    out: Path,
    runs: Sequence[Path] = (),
    comparison: Path | None = None,
    on_progress: OnStage = silent,
    report_only: bool = False,
) -> ProtocolResult:
    """Run the protocol into `out` (see the module); rerunning resumes it. DownstreamError on unusable input.
    `report_only` trains nothing: the tables of the jobs finished so far, marked partial (a long run looked at
    halfway)."""
    require()
    out = Path(out)
    if runs:
        load_explorers(runs)  # a directory that is not a run is refused before anything is written
    elif comparison is None and not config.methods:
        raise DownstreamError("no run to learn from: pass run directories, a comparison or methods to run")
    if comparison is not None and not (Path(comparison) / "comparison.json").is_file():
        raise DownstreamError(f"no comparison.json in {comparison}: is it a directory written by `ive compare`?")
    claim(out, config, runs, comparison)
    clock = time.perf_counter()
    run_dirs = [*make_runs(config, out, comparison, on_progress), *(Path(r) for r in runs)]
    seconds = {"runs": time.perf_counter() - clock}
    explorers, world, world_seed = load_explorers(run_dirs)
    budget = main_budget(config, explorers)

    from . import jobs as job_code

    clock = time.perf_counter()
    context = job_code.Context(out, config, world, world_seed, tuple(explorers), budget)
    context.prepare_tests(on_progress)
    seconds["tests"] = time.perf_counter() - clock
    clock = time.perf_counter()
    controls = context.prepare_data(on_progress)
    seconds["data"] = time.perf_counter() - clock
    everyone = [*explorers, *controls]
    planned = plan_jobs(config, everyone, budget)
    clock = time.perf_counter()
    failed: dict[str, str] = {}
    if report_only:
        results = job_code.finished_results(out, planned)
    else:
        results, failed = run_jobs(context, planned, config.workers, on_progress)
    seconds["jobs"] = time.perf_counter() - clock

    from .report import write_protocol_report

    files = write_protocol_report(context, everyone, results, seconds, planned=len(planned))
    record = {
        "budget": budget, "explorers": [asdict(e) for e in everyone], "jobs": results, "seconds": seconds,
        "cpu_seconds": sum(r.get("cpu_seconds", 0.0) for r in results.values()),
    }  # fmt: skip
    (out / RESULTS_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return ProtocolResult(out, tuple(everyone), results, (out / RESULTS_FILE, *files), seconds, failed)


def run_jobs(
    context: Any, jobs: Sequence[Job], workers: int, on_progress: OnStage = silent
) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Run `jobs` (finished ones are read back, not rerun) on `workers` processes: their results by key, and the
    error of each job that failed (recorded, not fatal: the others go on, and a rerun retries it)."""
    from . import jobs as job_code

    results = job_code.finished_results(context.out, jobs)
    failed: dict[str, str] = {}
    pending = [job for job in jobs if job.key not in results]
    total = sum(j.weight for j in jobs)
    finished = sum(j.weight for j in jobs if j.key in results)

    def report() -> None:
        on_progress(StageProgress("models", int(round(10 * finished)), int(round(10 * total)), "job units"))

    report()
    if workers <= 1:
        for job in pending:
            try:
                results[job.key] = job_code.execute(context, job)
            except DownstreamError as error:
                failed[job.key] = str(error)
            finished += job.weight
            report()
        return results, failed
    spawn = multiprocessing.get_context("spawn")
    waiting = [job for job in pending if job.task == "wm" and CODEC_JOB.key not in results]
    ready = [job for job in pending if job not in waiting]
    with ProcessPoolExecutor(workers, mp_context=spawn, initializer=job_code.init_worker) as pool:
        running: dict[Future, Job] = {}
        while ready or waiting or running:
            while ready and len(running) < workers:  # a few at a time, so held-back jobs can be queued in order
                job = ready.pop(0)
                running[pool.submit(job_code.execute, context, job)] = job
            if not running:  # only world models left and the codec failed
                failed.update({job.key: "the shared codec could not be trained" for job in waiting})
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                job = running.pop(future)
                try:
                    results[job.key] = future.result()
                except DownstreamError as error:
                    failed[job.key] = str(error)
                finished += job.weight
                report()
                if job.key == CODEC_JOB.key and job.key in results:
                    ready = waiting + ready  # the world models go next
                    waiting = []
    return results, failed
