"""`ive compare`: many methods x seeds, each its own run directory, then the paper's table and figures.

Every (method, seed) pair is one job that writes only its own run directory, `OUT/<method>/seed<k>/`,
so jobs run in any order, in a local process pool or as Ray tasks, and a comparison is resumed by
running it again: complete runs are skipped, interrupted ones continued. The aggregate is the
paper's Figure 4/6 and ablation numbers from those runs: a table (Markdown and CSV) of the
Appendix A metrics, mean and spread over seeds, ratios to the random tool selector and the RL
baselines, the cost of each model backend, growth curves and bars. This module names, schedules and
aggregates runs; how a run explores is `ive.runs.explore`'s business, and HTML is `ive.report`'s.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import io
import json
import math
import multiprocessing
import os
import queue as queue_module
import re
import shutil
import tarfile
import tempfile
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ive.runs.config import RL_AGENTS, ConfigError, ExploreConfig  # noqa: E402
from ive.runs.explore import CONFIG_FILE, STORE_FILE, Progress, explore, resume  # noqa: E402
from ive.runs.summary import read_metrics  # noqa: E402

COMPARISON_FILE = "comparison.json"
TOKEN_FILE = ".compare-token"
"""Written into OUT by the driver: a Ray worker that can read it shares the driver's filesystem."""

METHODS: dict[str, dict[str, Any]] = {
    "ive": {},
    "random": {"agent": "random"},
    "no-memory": {"use_memory": False},
    "no-verifier": {"use_verifier": False},
    "rule": {"explorer": "rule"},
    "sac-rnd": {"agent": "sac-rnd"},
    "sac-re3": {"agent": "sac-re3"},
}
"""The paper's methods and ablations, as the `ExploreConfig` fields that make them."""

RANDOM_METHOD = "random"
RL_METHODS = RL_AGENTS

METRICS: dict[str, str] = {
    "unique_scene_graphs": "unique scene graphs",
    "state_entropy": "entropy",
    "information_gain": "information gain",
    "empowerment": "empowerment",
}
"""The Appendix A metrics the table and the bars report (entropies in nats), in the paper's order."""

COSTS: dict[str, str] = {
    "model_calls": "model calls",
    "prompt_tokens": "prompt tokens",
    "completion_tokens": "completion tokens",
    "cost_usd": "cost (USD)",
    "seconds_per_interaction": "s / interaction",
}
"""What a method costs per run: the model backend's accounting and the wall clock."""

SKIPPED, RAN, RESUMED, FAILED, RUNNING, PENDING = "skipped", "ran", "resumed", "failed", "running", "pending"
"""Job statuses: finished before this call, run now, continued now, failed; and the two in-between ones."""


class CompareError(ValueError):
    """A comparison that cannot start: a bad method name, a missing extra, or an OUT that holds other runs."""


# --- methods ---------------------------------------------------------------------------------------


def method_overrides(method: str) -> dict[str, Any]:
    """The `ExploreConfig` fields that make `method`: `ive`, `random`, `no-memory`, `rule`, `sac-rnd`, ...

    Ablations combine with `+` (`no-memory+no-verifier`), as `ExploreConfig.method` writes them; a
    model backend follows `@` (`ive@gpt-4o`, `ive@ollama:qwen2.5vl`, `rule@replay:DIR`).
    """
    name, at, model = method.strip().partition("@")
    parts = [p.strip() for p in name.split("+")]
    overrides: dict[str, Any] = {}
    for part in parts:
        if part not in METHODS:
            raise CompareError(f"unknown method {part!r} in {method!r}; expected one of {', '.join(METHODS)}")
        overrides.update(METHODS[part])
    agent = overrides.get("agent", "ive")
    if agent != "ive" and len(parts) > 1:
        raise CompareError(f"{agent!r} combines with no ablation; got {method!r}")
    if at:
        if not model.strip():
            raise CompareError(f"{method!r} names no model after '@' (e.g. ive@gpt-4o)")
        if agent != "ive":
            raise CompareError(f"{agent!r} uses no model; only the IVE loop and its ablations take '@MODEL'")
        from ive.models import parse_spec
        from ive.models.specs import ModelSpecError

        try:
            parse_spec(model.strip())
        except ModelSpecError as error:
            raise CompareError(f"{method}: {error}") from None
        overrides["model"] = model.strip()
    return overrides


def parse_methods(text: str) -> list[str]:
    """`--methods` as a list: comma-separated names, where a `,mmproj=` inside a llama.cpp spec is no separator."""
    methods: list[str] = []
    for piece in text.split(","):
        piece = piece.strip()
        if piece.startswith("mmproj=") and methods:
            methods[-1] += "," + piece
        elif piece:
            methods.append(piece)
    if not methods:
        raise CompareError(f"no method in {text!r}; e.g. --methods ive,random,no-memory")
    return methods


def parse_seeds(text: str) -> int | list[int]:
    """`--seeds` as `compare` takes it: `3` is seeds 0, 1, 2; `0,4,7` those seeds; `5-9` seeds 5 to 9."""
    text = text.strip()
    try:
        if "," in text:
            return [int(s) for s in text.split(",") if s.strip()]
        if "-" in text[1:]:
            low, high = (int(s) for s in text.split("-", 1))
            if high < low:
                raise CompareError(f"seed range {text!r} runs backwards")
            return list(range(low, high + 1))
        count = int(text)
    except ValueError:
        raise CompareError(f"--seeds takes a count (3), a list (0,4,7) or a range (5-9); got {text!r}") from None
    if count < 1:
        raise CompareError(f"--seeds needs at least one seed, got {count}")
    return count


def method_dirname(method: str) -> str:
    """A directory name for `method`: `@` becomes `--`, `:` and `/` and anything unsafe become `_`.

    Names longer than 80 characters (long replay paths) are cut and get a hash of the full name.
    """
    name = method.strip().replace("@", "--")
    name = re.sub(r"[^A-Za-z0-9._+\-]", "_", name).strip("._") or "method"
    if len(name) > 80:
        name = f"{name[:70]}-{hashlib.sha1(method.encode()).hexdigest()[:8]}"
    return name


# --- jobs ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One (method, seed) run: the config it runs and the directory it alone writes.

    `root` and `token` let a Ray worker tell whether it sees the driver's filesystem; `archive` is
    a partial run directory (tar.gz) shipped to a worker that does not. `state` is what `plan_jobs`
    found in `out` (`complete`, `partial` or `new`, as `run_state` says); `run_job` looks again.
    """

    method: str
    seed: int
    out: str
    config: dict[str, Any]
    root: str = ""
    token: str = ""
    archive: bytes | None = field(default=None, repr=False)
    state: str = ""


@dataclass(frozen=True)
class JobResult:
    """What became of a job: its status (`skipped`, `ran`, `resumed`, `failed`), error and seconds.

    `archive` is the run directory (tar.gz) when the job ran on a machine that does not share the
    driver's filesystem; the driver unpacks it into `out`.
    """

    method: str
    seed: int
    out: str
    status: str
    error: str = ""
    seconds: float = 0.0
    archive: bytes | None = field(default=None, repr=False)

    def to_dict(self, root: Path | None = None) -> dict[str, Any]:
        out = Path(self.out)
        if root is not None and out.is_relative_to(root):
            out = out.relative_to(root)
        return {
            "method": self.method,
            "seed": self.seed,
            "dir": str(out),
            "status": self.status,
            "error": self.error,
            "seconds": round(self.seconds, 3),
        }


@dataclass(frozen=True)
class JobUpdate:
    """A job's progress, for progress bars: status (`pending`, `running`, `skipped`, `ran`, `resumed`,
    `failed`), interactions done of `total`, and the error of a failed job."""

    method: str
    seed: int
    status: str
    step: int = 0
    total: int = 0
    error: str = ""


OnJobUpdate = Callable[[JobUpdate], None]


def run_state(out: Path, config: ExploreConfig) -> str:
    """`complete`, `partial` (a store but no finished metrics) or `new`.

    Raises:
        CompareError: when `out` holds a run of another configuration (frames aside).
    """
    if not (out / STORE_FILE).exists():
        return "new"
    if (out / CONFIG_FILE).is_file():
        try:
            existing = ExploreConfig.load(out / CONFIG_FILE)
        except ConfigError as error:
            raise CompareError(f"{out} holds an unreadable run: {error}") from None
        mine, theirs = config.to_dict(), existing.to_dict()
        mine.pop("save_frames")
        theirs.pop("save_frames")
        if mine != theirs:
            changed = ", ".join(f"{k}={theirs[k]!r}" for k in mine if mine[k] != theirs[k])
            raise CompareError(
                f"{out} holds a run with {changed}, not this comparison's; use another --out or remove it"
            )
    metrics = read_metrics(out)
    if metrics is not None and metrics.get("interactions") == config.steps:
        return "complete"
    return "partial"


def run_job(job: Job, report: OnJobUpdate | None = None) -> JobResult:
    """Run one job to completion (skip it if complete, resume it if partial); never raises on a run error.

    The same function runs in a process pool and as a Ray task. Exceptions of the run become a
    `failed` result with the error and the last lines of its traceback; KeyboardInterrupt passes.
    """
    config = ExploreConfig.from_dict(job.config)
    shared = not job.token or _reads_token(Path(job.root), job.token)
    out = Path(job.out) if shared else Path(tempfile.mkdtemp(prefix="ive-job-")) / "run"
    if not shared and job.archive is not None:
        _unpack(job.archive, out)
    start = time.perf_counter()
    status = FAILED
    error = ""
    try:
        state = run_state(out, config)
        if state == "complete":
            status = SKIPPED
        else:
            total = config.steps

            def on_progress(progress: Progress) -> None:
                if report is not None:
                    report(JobUpdate(job.method, job.seed, RUNNING, progress.step, total))

            if state == "partial":
                resume(out, on_progress)
                status = RESUMED
            else:
                if report is not None:  # before the world is built, so the driver knows the job has started
                    report(JobUpdate(job.method, job.seed, RUNNING, 0, total))
                explore(config, out, on_progress)
                status = RAN
    except Exception as exc:
        error = _describe_error(exc)
    seconds = time.perf_counter() - start
    archive = None
    if not shared:
        archive = _pack(out) if out.exists() else None
        shutil.rmtree(out.parent, ignore_errors=True)
    return JobResult(job.method, job.seed, job.out, status, error, seconds, archive)


def _describe_error(exc: BaseException) -> str:
    lines = traceback.format_exception(exc)
    tail = "".join(lines[-6:]).strip()
    return f"{type(exc).__name__}: {exc}\n{tail}"


def _reads_token(root: Path, token: str) -> bool:
    try:
        return (root / TOKEN_FILE).read_text().strip() == token
    except OSError:
        return False


def _pack(directory: Path) -> bytes:
    """A run directory as tar.gz: the store's write-ahead log too (a killed run's last rows may be there only)."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tar:
        for path in sorted(directory.rglob("*")):
            if path.is_file() and not path.name.endswith("-shm"):  # the shared-memory index is rebuilt on open
                tar.add(path, arcname=str(path.relative_to(directory)))
    return buffer.getvalue()


def _unpack(archive: bytes, directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
        tar.extractall(directory, filter="data")


def receive_archive(result: JobResult) -> None:
    """Put the run directory a remote job sent back in place of the driver's copy (which it extends)."""
    if result.archive is None:
        return
    out = Path(result.out)
    incoming = out.with_name(out.name + ".incoming")
    shutil.rmtree(incoming, ignore_errors=True)
    _unpack(result.archive, incoming)
    shutil.rmtree(out, ignore_errors=True)
    incoming.rename(out)


# --- running jobs ----------------------------------------------------------------------------------

_worker_queue: Any = None


def _init_worker(updates: Any) -> None:
    global _worker_queue
    _worker_queue = updates


def _pool_job(job: Job) -> JobResult:
    return run_job(job, _worker_queue.put if _worker_queue is not None else None)


class _Tracker:
    """The driver's view of the jobs: forwards updates, keeps results, rewrites comparison.json."""

    def __init__(self, on_update: OnJobUpdate | None, write: Callable[[list[JobResult]], None], total: int) -> None:
        self.on_update = on_update
        self.write = write
        self.total = total  # every job's interaction budget
        self.started: set[tuple[str, int]] = set()
        self.results: dict[tuple[str, int], JobResult] = {}

    def update(self, update: JobUpdate) -> None:
        if update.status == RUNNING:
            self.started.add((update.method, update.seed))
        if self.on_update is not None:
            self.on_update(update)

    def finish(self, result: JobResult) -> None:
        receive_archive(result)
        result = replace(result, archive=None)
        self.results[(result.method, result.seed)] = result
        done = self.total if result.status != FAILED else 0
        self.update(JobUpdate(result.method, result.seed, result.status, done, self.total, result.error))
        self.write(list(self.results.values()))


def _run_local(jobs: Sequence[Job], workers: int, tracker: _Tracker) -> None:
    """Run `jobs` in a process pool; a worker that dies fails the jobs it had started, and the rest go on."""
    context = multiprocessing.get_context("spawn")  # no fork of a driver that may hold threads or a GL context
    remaining = list(jobs)
    while remaining:
        updates = context.Queue()
        executor = ProcessPoolExecutor(
            max_workers=max(1, min(workers, len(remaining))),
            mp_context=context,
            initializer=_init_worker,
            initargs=(updates,),
            max_tasks_per_child=1,  # a fresh process per job: no simulator or model state leaks between runs
        )
        futures: dict[Future[JobResult], Job] = {executor.submit(_pool_job, job): job for job in remaining}
        broken: list[Job] = []
        try:
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                _drain(updates, tracker)
                for future in done:
                    try:
                        tracker.finish(future.result())
                    except BrokenProcessPool:
                        broken.append(futures[future])
        except BaseException:
            executor.shutdown(wait=False, cancel_futures=True)
            raise
        executor.shutdown(wait=True)
        _drain(updates, tracker)
        updates.close()
        started = [job for job in broken if (job.method, job.seed) in tracker.started]
        for job in started or broken:
            message = "the worker process died (killed, out of memory, or a crash in native code); rerun to resume"
            tracker.finish(JobResult(job.method, job.seed, job.out, FAILED, message))
        remaining = [job for job in broken if started and job not in started]


def _drain(updates: Any, tracker: _Tracker) -> None:
    while True:
        try:
            tracker.update(updates.get_nowait())
        except queue_module.Empty:
            return
        except (EOFError, OSError):
            return


def _ray_job(job: Job, updates: Any) -> JobResult:
    return run_job(job, updates.put if updates is not None else None)


def _run_ray(jobs: Sequence[Job], workers: int, address: str | None, tracker: _Tracker) -> None:
    """Run `jobs` as Ray tasks (one CPU each) on the cluster at `address`, or a local Ray with `workers` CPUs."""
    if importlib.util.find_spec("ray") is None:
        raise CompareError("--ray needs the extra 'ray': pip install 'ive[ray]'")
    import ray
    from ray.util.queue import Queue

    started_here = not ray.is_initialized()
    if started_here:
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            options["num_cpus"] = max(1, workers)
        ray.init(address=address, **options)
    try:
        updates = Queue()
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        refs = {task.remote(job, updates): job for job in jobs}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.25)
            _drain_ray(updates, tracker)
            for ref in ready:
                job = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the task's worker died or Ray could not run it
                    result = JobResult(job.method, job.seed, job.out, FAILED, _describe_error(exc))
                tracker.finish(result)
        _drain_ray(updates, tracker)
    finally:
        if started_here:
            ray.shutdown()


def _drain_ray(updates: Any, tracker: _Tracker) -> None:
    waiting = updates.qsize()  # two calls to the queue's actor per drain, not two per update
    if waiting:
        for update in updates.get_nowait_batch(waiting):
            tracker.update(update)


# --- the comparison --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation over seeds (`sd` is None with fewer than two values)."""

    mean: float | None
    sd: float | None
    n: int

    @classmethod
    def of(cls, values: Iterable[float | None]) -> Stat:
        present = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
        if not present:
            return cls(None, None, 0)
        sd = float(np.std(present, ddof=1)) if len(present) > 1 else None
        return cls(float(np.mean(present)), sd, len(present))


@dataclass(frozen=True)
class MethodSummary:
    """One method over its finished seeds: the metrics, their ratios to the baselines, costs and curves.

    `ratios[reference][metric]` is the ratio of means (None when the reference's mean is 0 or missing).
    """

    method: str
    seeds: tuple[int, ...]
    metrics: Mapping[str, Stat]
    costs: Mapping[str, Stat]
    ratios: Mapping[str, Mapping[str, float | None]]
    growth_curves: tuple[tuple[float, ...], ...]
    entropy_curves: tuple[tuple[float, ...], ...]

    @property
    def runs(self) -> int:
        return len(self.seeds)


@dataclass(frozen=True)
class ComparisonResult:
    """A comparison directory after `compare`: what became of each job, the summaries and the files written."""

    out: Path
    jobs: tuple[JobResult, ...]
    summaries: tuple[MethodSummary, ...]
    table_md: Path
    table_csv: Path
    figures: tuple[Path, ...]

    @property
    def failed(self) -> tuple[JobResult, ...]:
        return tuple(job for job in self.jobs if job.status == FAILED)


def plan_jobs(
    methods: Sequence[str],
    seeds: int | Sequence[int],
    steps: int,
    preset: str | None,
    out: Path,
    save_frames: bool = False,
    episode_length: int = 100,
    options: Mapping[str, Any] | None = None,
    rl_pretrain_steps: int = 0,
) -> list[Job]:
    """Every (method, seed) job of a comparison, its config validated; raises CompareError before anything runs."""
    if not methods:
        raise CompareError("name at least one method (e.g. --methods ive,random)")
    if len(set(methods)) != len(methods):
        raise CompareError(f"a method is named twice in {', '.join(methods)}")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise CompareError("name at least one seed")
    if len(set(seed_list)) != len(seed_list):
        raise CompareError(f"a seed is named twice in {seed_list}")
    dirs: dict[str, str] = {}
    dirnames: dict[str, str] = {}
    for method in methods:
        name = method_dirname(method)
        if name in dirs:
            raise CompareError(f"{method!r} and {dirs[name]!r} would share the directory {name!r}")
        dirs[name] = method
        dirnames[method] = name
    method_fields = {method: method_overrides(method) for method in methods}
    rl = [m for m in methods if method_fields[m].get("agent") in RL_AGENTS]
    if rl and importlib.util.find_spec("torch") is None:
        raise CompareError(f"{', '.join(rl)} need the extra 'rl': pip install 'ive[rl]'")
    jobs = []
    for method in methods:
        overrides = method_fields[method]
        if overrides.get("agent") in RL_AGENTS and rl_pretrain_steps:
            overrides["pretrain_steps"] = rl_pretrain_steps
        for seed in seed_list:
            fields = {**(options or {}), **overrides}
            fields.update(seed=seed, steps=steps, preset=preset, save_frames=save_frames)
            fields["episode_length"] = episode_length
            try:
                config = ExploreConfig(**fields)
            except (ConfigError, TypeError) as error:
                raise CompareError(f"{method}: {error}") from None
            run_dir = out / dirnames[method] / f"seed{seed}"
            state = run_state(run_dir, config)  # raises on a run of another configuration
            jobs.append(Job(method, seed, str(run_dir), config.to_dict(), root=str(out), state=state))
    return jobs


def compare(
    methods: Sequence[str],
    seeds: int | Sequence[int],
    steps: int,
    preset: str | None = "vima5",
    out: Path = Path("comparison"),
    workers: int = 2,
    use_ray: bool = False,
    ray_address: str | None = None,
    save_frames: bool = False,
    episode_length: int = 100,
    on_progress: OnJobUpdate | None = None,
    options: Mapping[str, Any] | None = None,
    rl_pretrain_steps: int = 0,
) -> ComparisonResult:
    """Run every (method, seed) pair into `out/<method>/seed<k>/`, then write the table and figures.

    Complete runs are skipped and partial ones resumed, so calling this again resumes a comparison.
    Jobs run in `workers` fresh processes (spawned: a script that calls this needs the usual
    `if __name__ == "__main__":` guard), in this process one by one when `workers` is 0, or as Ray
    tasks with `use_ray` (local Ray with `workers` CPUs, or the cluster at `ray_address`; the out
    directory should be on a filesystem the cluster shares, else each finished run is shipped back).
    `options` are further `ExploreConfig` fields shared by every run (`n_objects`, `tau`, ...);
    `rl_pretrain_steps` applies to the RL baselines only. A failed job is recorded in
    `out/comparison.json` with its error and leaves the other jobs be.
    """
    out = Path(out)
    jobs = plan_jobs(methods, seeds, steps, preset, out, save_frames, episode_length, options, rl_pretrain_steps)
    out.mkdir(parents=True, exist_ok=True)
    header = {
        "methods": list(methods),
        "seeds": sorted({job.seed for job in jobs}),
        "steps": steps,
        "preset": preset,
        "episode_length": episode_length,
        "backend": "ray" if use_ray else "in-process" if workers <= 0 else f"process pool of {workers}",
        "started": _now(),
    }
    dirs = {(job.method, job.seed): job for job in jobs}

    def write(results: list[JobResult]) -> None:
        known = {(r.method, r.seed): r for r in results}
        records = []
        for key, job in dirs.items():
            result = known.get(key, JobResult(job.method, job.seed, job.out, PENDING))
            records.append(result.to_dict(out))
        _write_json(out / COMPARISON_FILE, {**header, "updated": _now(), "jobs": records})

    tracker = _Tracker(on_progress, write, steps)
    write([])
    to_run = []
    for job in jobs:
        if job.state == "complete":
            tracker.finish(JobResult(job.method, job.seed, job.out, SKIPPED))
        else:
            tracker.update(JobUpdate(job.method, job.seed, PENDING, 0, steps))
            to_run.append(job)
    if to_run:
        if use_ray:
            token = uuid.uuid4().hex
            (out / TOKEN_FILE).write_text(token + "\n")
            to_run = [replace(job, token=token, archive=_partial_archive(Path(job.out))) for job in to_run]
            _run_ray(to_run, workers, ray_address, tracker)
        elif workers <= 0:
            for job in to_run:  # in this process, one after another: for debugging and tests, no isolation
                tracker.finish(run_job(job, tracker.update))
        else:
            _run_local(to_run, workers, tracker)
    results = tuple(tracker.results[(job.method, job.seed)] for job in jobs)
    summaries = summarize_runs([(job.method, job.seed, Path(job.out)) for job in jobs], methods)
    table_md, table_csv = write_tables(summaries, out, header, results)
    figures = plot_comparison(summaries, out)
    return ComparisonResult(out, results, tuple(summaries), table_md, table_csv, tuple(figures))


def _partial_archive(out: Path) -> bytes | None:
    return _pack(out) if (out / STORE_FILE).exists() else None


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _write_json(path: Path, record: Mapping[str, Any]) -> None:
    """Write atomically, so a reader (or a killed driver) never sees half a file."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(record, indent=2) + "\n")
    temporary.replace(path)


# --- aggregating -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Comparison:
    """A comparison directory as `comparison.json` describes it: its settings and each job's record."""

    out: Path
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    preset: str | None
    episode_length: int
    backend: str
    jobs: tuple[dict[str, Any], ...]
    header: Mapping[str, Any]

    def run_dirs(self) -> list[tuple[str, int, Path]]:
        return [(job["method"], int(job["seed"]), self.out / job["dir"]) for job in self.jobs]


def load_comparison(out: Path) -> Comparison:
    """Read `out/comparison.json`; raises CompareError when `out` is not a comparison directory."""
    path = Path(out) / COMPARISON_FILE
    if not path.is_file():
        raise CompareError(f"no {COMPARISON_FILE} in {out}: is it a directory written by `ive compare`?")
    try:
        record = json.loads(path.read_text())
        return Comparison(
            out=Path(out),
            methods=tuple(record["methods"]),
            seeds=tuple(record["seeds"]),
            steps=int(record["steps"]),
            preset=record.get("preset"),
            episode_length=int(record.get("episode_length", 100)),
            backend=record.get("backend", "process"),
            jobs=tuple(record["jobs"]),
            header={k: v for k, v in record.items() if k != "jobs"},
        )
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise CompareError(f"{path} is not a readable comparison record: {error}") from None


def summarize_comparison(out: Path) -> tuple[Comparison, list[MethodSummary]]:
    """The comparison in `out` and its per-method summaries, recomputed from the run directories."""
    comparison = load_comparison(out)
    return comparison, summarize_runs(comparison.run_dirs(), comparison.methods)


def summarize_runs(runs: Sequence[tuple[str, int, Path]], methods: Sequence[str]) -> list[MethodSummary]:
    """Aggregate the finished runs (those with metrics.json) of each method over its seeds."""
    return summarize_metrics(runs, load_run_metrics(runs), methods)


def load_run_metrics(runs: Iterable[tuple[str, int, Path]]) -> dict[Path, dict[str, Any]]:
    """Each run's metrics.json by run directory; runs without a file, or with an unreadable one, are left out."""
    loaded: dict[Path, dict[str, Any]] = {}
    for _, _, run_dir in runs:
        metrics = read_metrics(Path(run_dir))
        if metrics is not None:
            loaded[Path(run_dir)] = metrics
    return loaded


def summarize_metrics(
    runs: Sequence[tuple[str, int, Path]], metrics: Mapping[Path, Mapping[str, Any]], methods: Sequence[str]
) -> list[MethodSummary]:
    """`summarize_runs` from metrics already read (`load_run_metrics`): runs missing from `metrics` are unfinished."""
    by_method: dict[str, list[tuple[int, Mapping[str, Any]]]] = {m: [] for m in methods}
    for method, seed, run_dir in runs:
        if Path(run_dir) in metrics:
            by_method.setdefault(method, []).append((seed, metrics[Path(run_dir)]))
    summaries = []
    for method, records in by_method.items():
        records.sort(key=lambda item: item[0])
        values = [r for _, r in records]
        stats = {key: Stat.of(r.get(key) for r in values) for key in METRICS}
        costs = {key: Stat.of(r.get(key) for r in values) for key in COSTS}
        growth = tuple(tuple(float(x) for x in r.get("growth_curve", [])) for r in values)
        entropy = tuple(tuple(float(x) for x in r.get("entropy_curve", [])) for r in values)
        summaries.append(MethodSummary(method, tuple(s for s, _ in records), stats, costs, {}, growth, entropy))
    by_name = {s.method: s for s in summaries}
    references = [by_name[method] for method in references_of(summaries)]
    return [replace(s, ratios={ref.method: _ratios(s, ref) for ref in references}) for s in summaries]


def _ratios(summary: MethodSummary, reference: MethodSummary) -> dict[str, float | None]:
    return {key: _ratio(summary.metrics[key].mean, reference.metrics[key].mean) for key in METRICS}


def _ratio(value: float | None, reference: float | None) -> float | None:
    if value is None or reference is None or reference == 0:
        return None
    return value / reference


def references_of(summaries: Sequence[MethodSummary]) -> list[str]:
    """The baselines the ratios are taken to: the random tool selector and the RL baselines, where run."""
    present = {s.method for s in summaries if s.runs}
    return [m for m in (RANDOM_METHOD, *RL_METHODS) if m in present]


# --- the table -------------------------------------------------------------------------------------


def format_stat(stat: Stat, digits: int = 2) -> str:
    """`mean ± sd`, `mean` alone for one seed, `–` for none."""
    if stat.mean is None:
        return "–"
    if stat.sd is None:
        return f"{stat.mean:.{digits}f}"
    return f"{stat.mean:.{digits}f} ± {stat.sd:.{digits}f}"


def format_ratio(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}×"


def format_cost(key: str, stat: Stat) -> str:
    """A cost cell: dollars to 4 places, seconds to 3, counts with thousands separators."""
    if stat.mean is None:
        return "–"
    if key == "cost_usd":
        return f"{stat.mean:.4f}"
    if key == "seconds_per_interaction":
        return f"{stat.mean:.3f}"
    return f"{stat.mean:,.0f}"


def metric_cell(summary: MethodSummary, key: str) -> str:
    """A metric's table cell: unique scene graphs to 1 place, the entropies (nats) to 3."""
    return format_stat(summary.metrics[key], 1 if key == "unique_scene_graphs" else 3)


def ratio_cell(summary: MethodSummary, reference: str, key: str) -> str:
    """The cell of a metric's ratio to the baseline `reference`."""
    return format_ratio(summary.ratios.get(reference, {}).get(key))


def cost_cell(summary: MethodSummary, key: str) -> str:
    """A cost's table cell."""
    return format_cost(key, summary.costs[key])


def table_rows(summaries: Sequence[MethodSummary]) -> list[dict[str, Any]]:
    """One flat record per method: metric means and sds, ratios to each baseline, mean costs per run."""
    references = references_of(summaries)
    rows = []
    for s in summaries:
        row: dict[str, Any] = {"method": s.method, "runs": s.runs, "seeds": " ".join(map(str, s.seeds))}
        for key in METRICS:
            row[f"{key}_mean"] = s.metrics[key].mean
            row[f"{key}_sd"] = s.metrics[key].sd
        for ref in references:
            for key in METRICS:
                row[f"{key}_vs_{ref}"] = s.ratios.get(ref, {}).get(key)
        for key in COSTS:
            row[f"{key}_mean"] = s.costs[key].mean
        rows.append(row)
    return rows


def markdown_table(
    summaries: Sequence[MethodSummary], header: Mapping[str, Any], jobs: Sequence[JobResult | Mapping[str, Any]] = ()
) -> str:
    """The comparison as Markdown: metrics (mean ± sd over seeds), ratios to the baselines, costs, failures."""
    methods = len(summaries)
    seeds = header.get("seeds", [])
    lines = [
        f"# Comparison: {methods} method{'s' * (methods != 1)} × {len(seeds)} seed{'s' * (len(seeds) != 1)}, "
        f"{header.get('steps')} interactions, preset {header.get('preset') or 'random objects'}",
        "",
        "Mean ± sample sd over the seeds with a finished run (n). Metrics of the paper's Appendix A on the "
        "evaluation scene graphs; entropy, information gain and empowerment in nats.",
        "",
        "| method | n | " + " | ".join(METRICS.values()) + " |",
        "|---|---:|" + "---:|" * len(METRICS),
    ]
    for s in summaries:
        cells = [metric_cell(s, key) for key in METRICS]
        lines.append(f"| {s.method} | {s.runs} | " + " | ".join(cells) + " |")
    references = references_of(summaries)
    if references:
        lines += ["", "## Ratios to the baselines", "", "Ratio of the method's mean to the baseline's mean."]
    for ref in references:
        lines += ["", f"### ÷ {ref}", "", "| method | " + " | ".join(f"{m} ÷ {ref}" for m in METRICS.values()) + " |"]
        lines.append("|---|" + "---:|" * len(METRICS))
        for s in summaries:
            cells = [ratio_cell(s, ref, key) for key in METRICS]
            lines.append(f"| {s.method} | " + " | ".join(cells) + " |")
    lines += ["", "## Cost per run", "", "Means over seeds: model calls and tokens of the whole run, seconds per "
              "interaction of wall clock (simulation, perception and model latency).", ""]  # fmt: skip
    lines.append("| method | " + " | ".join(COSTS.values()) + " |")
    lines.append("|---|" + "---:|" * len(COSTS))
    for s in summaries:
        lines.append(f"| {s.method} | " + " | ".join(cost_cell(s, key) for key in COSTS) + " |")
    failed = [j for j in (_job_record(j) for j in jobs) if j["status"] == FAILED]
    if failed:
        lines += ["", "## Failed jobs", ""]
        for job in failed:
            first = (job["error"] or "no error recorded").splitlines()[0]
            lines.append(f"- {job['method']} seed {job['seed']}: {first}")
    return "\n".join(lines) + "\n"


def _job_record(job: JobResult | Mapping[str, Any]) -> Mapping[str, Any]:
    return job.to_dict() if isinstance(job, JobResult) else job


def write_tables(
    summaries: Sequence[MethodSummary],
    out: Path,
    header: Mapping[str, Any],
    jobs: Sequence[JobResult | Mapping[str, Any]] = (),
) -> tuple[Path, Path]:
    """Write `out/table.md` and `out/table.csv`."""
    md = out / "table.md"
    md.write_text(markdown_table(summaries, header, jobs))
    rows = table_rows(summaries)
    path = out / "table.csv"
    columns = list(dict.fromkeys(key for row in rows for key in row)) or ["method"]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return md, path


# --- the figures -----------------------------------------------------------------------------------

PALETTE = tuple(matplotlib.colormaps["tab10"].colors)
"""One colour per method, in the order the methods were named (the first, usually IVE, is tab:blue)."""


def method_colours(methods: Sequence[str]) -> dict[str, tuple[float, float, float]]:
    return {method: PALETTE[i % len(PALETTE)] for i, method in enumerate(methods)}


def plot_comparison(summaries: Sequence[MethodSummary], out: Path) -> list[Path]:
    """Growth of unique scene graphs, entropy over interactions, and metric bars, as PNG and SVG in `out`."""
    finished = [s for s in summaries if s.runs]
    if not finished:
        return []
    colours = method_colours([s.method for s in summaries])
    paths = []
    for stem, attribute, ylabel, title in (
        ("growth", "growth_curves", "unique scene graphs", "Unique scene graphs over interactions"),
        ("entropy", "entropy_curves", "state entropy (nats)", "Entropy of visited scene graphs"),
    ):
        figure = _plot_curves(finished, colours, attribute, ylabel, title)
        paths += _save(figure, out / stem)
    paths += _save(_plot_bars(finished, colours), out / "bars")
    return paths


def _plot_curves(summaries, colours, attribute: str, ylabel: str, title: str):
    figure, axes = plt.subplots(figsize=(6.4, 4.0), dpi=130)
    seeds = max(s.runs for s in summaries)
    for s in summaries:
        curves = [c for c in getattr(s, attribute) if c]
        if not curves:
            continue
        length = min(len(c) for c in curves)
        data = np.array([c[:length] for c in curves], dtype=float)
        x = np.arange(1, length + 1)
        mean = data.mean(axis=0)
        axes.plot(x, mean, color=colours[s.method], linewidth=2.0, label=f"{s.method} (n={len(curves)})")
        if len(curves) > 1:
            sd = data.std(axis=0, ddof=1)
            axes.fill_between(x, np.maximum(mean - sd, 0), mean + sd, color=colours[s.method], alpha=0.22)
    axes.set_xlabel("interactions")
    axes.set_ylabel(ylabel)
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    band = " (mean ± sd over seeds)" if seeds > 1 else ""
    axes.set_title(title + band, fontsize=10)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, loc="upper left")
    figure.tight_layout()
    return figure


def _plot_bars(summaries, colours):
    figure, axes = plt.subplots(1, len(METRICS), figsize=(3.0 * len(METRICS), 3.6), dpi=130)
    names = [s.method for s in summaries]
    x = np.arange(len(names))
    for ax, (key, label) in zip(np.atleast_1d(axes), METRICS.items(), strict=True):
        means = [s.metrics[key].mean if s.metrics[key].mean is not None else 0.0 for s in summaries]
        upper = [s.metrics[key].sd or 0.0 for s in summaries]
        lower = [min(sd, mean) for sd, mean in zip(upper, means, strict=True)]  # the metrics are non-negative
        bar_colours = [colours[n] for n in names]
        ax.bar(x, means, yerr=[lower, upper], capsize=3, color=bar_colours, edgecolor="black", linewidth=0.5)
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        ax.set_title(label + ("" if key == "unique_scene_graphs" else " (nats)"), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        for xi, s in zip(x, summaries, strict=True):
            if s.metrics[key].mean is None:
                ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=7)
    figure.tight_layout()
    return figure


def _save(figure, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    for path in paths:
        figure.savefig(path, metadata={"Date": None} if path.suffix == ".svg" else None)
    plt.close(figure)
    return paths
