"""Where a comparison's jobs run, a local pool of fresh processes or Ray tasks, with each job's progress forwarded
to the driver; this module knows nothing of what a run computes, nor of aggregates, tables or figures."""

from __future__ import annotations

import importlib.util
import multiprocessing
import queue as queue_module
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from typing import Any

from ive.runs.workers import single_threaded

from .jobs import (
    FAILED,
    RUNNING,
    STOPPED,
    CompareError,
    Job,
    JobResult,
    JobUpdate,
    OnJobUpdate,
    describe_error,
    receive_archive,
    run_job,
)

_worker_queue: Any = None


def _init_worker(updates: Any) -> None:
    global _worker_queue
    single_threaded()
    _worker_queue = updates


def _pool_job(job: Job) -> JobResult:
    return run_job(job, _worker_queue.put if _worker_queue is not None else None)


class Tracker:
    """The driver's view of the jobs: forwards updates, keeps results, rewrites comparison.json."""

    def __init__(self, on_update: OnJobUpdate | None, write: Callable[[list[JobResult]], None], total: int) -> None:
        self.on_update = on_update
        self.write = write
        self.total = total  # every job's interaction budget
        self.started: set[tuple[str, int]] = set()
        self.results: dict[tuple[str, int], JobResult] = {}
        self.steps: dict[tuple[str, int], int] = {}  # interactions done, as the jobs last reported

    def update(self, update: JobUpdate) -> None:
        if update.status == RUNNING:
            self.started.add((update.method, update.seed))
            self.steps[(update.method, update.seed)] = update.step
        if self.on_update is not None:
            self.on_update(update)

    def finish(self, result: JobResult) -> None:
        receive_archive(result)
        result = replace(result, archive=None)
        self.results[(result.method, result.seed)] = result
        key = (result.method, result.seed)
        done = 0 if result.status == FAILED else self.steps.get(key, 0) if result.status == STOPPED else self.total
        self.update(JobUpdate(result.method, result.seed, result.status, done, self.total, result.error))
        self.write(list(self.results.values()))


def run_local(jobs: Sequence[Job], workers: int, tracker: Tracker) -> None:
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


def _drain(updates: Any, tracker: Tracker) -> None:
    while True:
        try:
            tracker.update(updates.get_nowait())
        except queue_module.Empty:
            return
        except (EOFError, OSError):
            return


def _ray_job(job: Job, updates: Any) -> JobResult:
    single_threaded()  # a task holds one CPU (num_cpus=1), as a pool worker does
    return run_job(job, updates.put if updates is not None else None)


def run_ray(jobs: Sequence[Job], workers: int, address: str | None, tracker: Tracker) -> None:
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
        try:
            ray.init(address=address, **options)
        except ConnectionError as error:  # no cluster answers there
            where = f"at {address!r}" if address else "locally"
            raise CompareError(
                f"no Ray cluster answers {where} ({error}): start one with `ray start --head`, give the address of "
                "a running one, or leave out --ray-address to run Ray in this process"
            ) from None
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
                    result = JobResult(job.method, job.seed, job.out, FAILED, describe_error(exc))
                tracker.finish(result)
        _drain_ray(updates, tracker)
    finally:
        if started_here:
            ray.shutdown()


def _drain_ray(updates: Any, tracker: Tracker) -> None:
    waiting = updates.qsize()  # two calls to the queue's actor per drain, not two per update
    if waiting:
        for update in updates.get_nowait_batch(waiting):
            tracker.update(update)
