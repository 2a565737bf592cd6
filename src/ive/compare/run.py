"""`compare()`, the one entry point that plans a comparison's jobs, runs them, keeps comparison.json current and
writes the table and figures; this module wires the others and knows nothing of how a run explores or is drawn."""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ive.methods.evaluate import SAMPLED_STATES
from ive.methods.run import check_out
from ive.runs.config import ConfigError

from .aggregate import COMPARISON_FILE, ComparisonResult, summarize_runs
from .executors import Tracker, run_local, run_ray
from .jobs import (
    GIVEN,
    PENDING,
    SKIPPED,
    TOKEN_FILE,
    CompareError,
    JobResult,
    JobUpdate,
    OnJobUpdate,
    evaluate_once,
    given_runs,
    needs_evaluation,
    partial_archive,
    plan_jobs,
    run_job,
)
from .tables import write_tables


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
    oracles: bool = True,
    empowerment_states: int = SAMPLED_STATES,
    runs: Sequence[Path] = (),
) -> ComparisonResult:
    """Run every (method, seed) pair into `out/<method>/seed<k>/`, then write the table and figures.

    Complete runs are skipped and partial ones resumed, so calling this again resumes a comparison.
    Jobs run in `workers` fresh processes (spawned: a script that calls this needs the usual
    `if __name__ == "__main__":` guard), in this process one by one when `workers` is 0, or as Ray
    tasks with `use_ray` (local Ray with `workers` CPUs, or the cluster at `ray_address`; the out
    directory should be on a filesystem the cluster shares, else each finished run is shipped back).
    `options` are further `ExploreConfig` fields shared by every run (`n_objects`, `tau`, ...);
    `rl_pretrain_steps` applies to the RL baselines only. With `oracles`, each finished run is also
    evaluated under every evaluation oracle, with its sampled empowerment from `empowerment_states`
    states (0: none), in its own job (`ive.methods.evaluate`). A failed job is recorded in
    `out/comparison.json` with its error and leaves the other jobs be. `runs` are finished run
    directories taken as they are beside the methods' jobs (people's sessions of `ive play`, say;
    `given_run`), evaluated under every oracle like the rest; a study directory
    (``STUDY/<mode>/<participant>/``, `ive play --study`) or one mode's folder of it stands for its
    finished sessions, and those not finished are listed in the table as left out.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise CompareError(f"--workers must be 0 (every job in this process) or more, got {workers!r}")
    try:
        out = check_out(out)
    except ConfigError as error:
        raise CompareError(str(error)) from None
    given, left_out = given_runs(runs)
    jobs = plan_jobs(methods, seeds, steps, preset, out, save_frames, episode_length, options, rl_pretrain_steps)
    if oracles:
        jobs = [replace(job, evaluate=empowerment_states) for job in jobs]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CompareError(f"cannot create the comparison directory {out}: {error.strerror or error}") from None
    all_methods = list(dict.fromkeys([*methods, *(method for method, _, _ in given)]))
    header = {
        "methods": all_methods,
        "seeds": sorted({job.seed for job in jobs}),
        "steps": steps,
        "preset": preset,
        "episode_length": episode_length,
        "backend": "ray" if use_ray else "in-process" if workers <= 0 else f"process pool of {workers}",
        "started": _now(),
    }
    if left_out:
        header["left_out"] = left_out
    dirs = {(job.method, job.seed): job for job in jobs}

    def write(results: list[JobResult]) -> None:
        known = {(r.method, r.seed): r for r in results}
        records = []
        for key, job in dirs.items():
            result = known.get(key, JobResult(job.method, job.seed, job.out, PENDING))
            records.append(result.to_dict(out))
        records += [{"method": m, "seed": seed, "dir": str(path), "status": GIVEN, "error": "", "seconds": 0.0}
                    for m, seed, path in given]  # fmt: skip
        _write_json(out / COMPARISON_FILE, {**header, "updated": _now(), "jobs": records})

    tracker = Tracker(on_progress, write, steps)
    write([])
    to_run = []
    for job in jobs:
        if job.state == "complete" and not needs_evaluation(job):
            tracker.finish(JobResult(job.method, job.seed, job.out, SKIPPED))
        else:
            tracker.update(JobUpdate(job.method, job.seed, PENDING, 0, steps))
            to_run.append(job)
    if to_run:
        if use_ray:
            token = uuid.uuid4().hex
            (out / TOKEN_FILE).write_text(token + "\n")
            to_run = [replace(job, token=token, archive=partial_archive(Path(job.out))) for job in to_run]
            run_ray(to_run, workers, ray_address, tracker)
        elif workers <= 0:
            for job in to_run:  # in this process, one after another: for debugging and tests, no isolation
                tracker.finish(run_job(job, tracker.update))
        else:
            run_local(to_run, workers, tracker)
    results = tuple(tracker.results[(job.method, job.seed)] for job in jobs)
    if oracles:
        for _, _, path in given:
            evaluate_once(path, empowerment_states)
    runs_summarized = [(job.method, job.seed, Path(job.out)) for job in jobs] + given
    summaries = summarize_runs(runs_summarized, all_methods)
    table_md, table_csv = write_tables(summaries, out, header, results)
    from .figures import plot_comparison  # matplotlib loads when a comparison is drawn, not with ive.compare

    figures = plot_comparison(summaries, out)
    return ComparisonResult(out, results, tuple(summaries), table_md, table_csv, tuple(figures))


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _write_json(path: Path, record: Mapping[str, Any]) -> None:
    """Write atomically, so a reader (or a killed driver) never sees half a file."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(record, indent=2) + "\n")
    temporary.replace(path)
