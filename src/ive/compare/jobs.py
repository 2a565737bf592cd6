"""A comparison's jobs, one (method, seed) run each, from the method names and seeds `ive compare` parses to the
run they make; this module knows nothing of where a job runs (pool or Ray), aggregates, tables or figures.

Every (method, seed) pair is one job that writes only its own run directory, `OUT/<method>/seed<k>/`,
so jobs run in any order and a job that finds its run complete skips it, one that finds it partial
resumes it. Method names are `ive.methods`' registry's; how a run explores is the method's business.
"""

from __future__ import annotations

import hashlib
import io
import re
import shutil
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ive.methods import check_config, config_for, explore, get_method, parse_method, resume
from ive.methods.evaluate import evaluate
from ive.methods.human import HUMAN_MODES
from ive.methods.knobs import check_knobs, flag_of
from ive.methods.registry import ignored_fields
from ive.runs.config import AgentConfig, ConfigError, ExploreConfig, WorldConfig
from ive.runs.recorder import CONFIG_FILE, STORE_FILE, Progress
from ive.runs.store import RunStore, RunStoreError
from ive.runs.summary import read_metrics

TOKEN_FILE = ".compare-token"
"""Written into OUT by the driver: a Ray worker that can read it shares the driver's filesystem."""

RANDOM_METHOD = "random"
RL_METHODS = ("sac-rnd", "sac-re3")
"""The baselines the ratios are taken to: the random tool selector and the RL baselines."""

SKIPPED, RAN, RESUMED, FAILED, RUNNING, PENDING = "skipped", "ran", "resumed", "failed", "running", "pending"
"""Job statuses: finished before this call, run now, continued now, failed; and the two in-between ones."""
STOPPED = "stopped"
"""The status of a job whose run stopped at a limit (`LIMIT_OPTIONS`): not finished, resumed by the next call."""

GIVEN = "given"
"""The status of a finished run a comparison is given by its directory (`given_run`), not run by it."""


class CompareError(ValueError):
    """A comparison that cannot start: a bad method name, a missing extra, or an OUT that holds other runs."""


# --- methods ---------------------------------------------------------------------------------------


def method_agent(method: str) -> AgentConfig:
    """The agent config `method` names (`ive.methods.parse_method`): `ive`, `random`, `no-memory`, `rule`,
    `sac-rnd`, ...; ablations combine with `+` (`no-memory+no-verifier`), a model backend follows `@`
    (`ive@gpt-4o`, `ive@ollama:qwen2.5vl`, `rule@replay:DIR`). CompareError when it names none."""
    try:
        agent = parse_method(method)
        check = getattr(agent, "check", None)
        if callable(check):
            check(frozenset())
        return agent
    except ConfigError as error:
        raise CompareError(f"{method}: {error}" if method not in str(error) else str(error)) from None


def parse_methods(text: str) -> list[str]:
    """`--methods` as a list: comma-separated names, where a comma before ``NAME=`` is no separator (a llama.cpp
    spec's ``,mmproj=``, a method's next module: ``ive@explorer=gpt-4o,verifier=symbolic``)."""
    methods: list[str] = []
    for piece in text.split(","):
        piece = piece.strip()
        if re.match(r"[A-Za-z_]+\s*=", piece) and methods:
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
    `evaluate` is the number of states to sample empowerment from when the finished run is evaluated
    under every oracle (`ive.methods.evaluate`; 0: oracles only), or None to leave it as it is.
    """

    method: str
    seed: int
    out: str
    config: dict[str, Any]
    root: str = ""
    token: str = ""
    archive: bytes | None = field(default=None, repr=False)
    state: str = ""
    evaluate: int | None = None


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
        mine, theirs = _flat(config.to_dict()), _flat(existing.to_dict())
        for key in ("save_frames", *(f"agent.{name}" for name in type(config.agent).limit_fields)):
            mine.pop(key, None)  # frames and limits decide what is kept and where a run stops, not what it does
            theirs.pop(key, None)
        if mine != theirs:
            changed = ", ".join(f"{k}={theirs.get(k)!r}" for k in mine if mine[k] != theirs.get(k))
            raise CompareError(
                f"{out} holds a run with {changed}, not this comparison's; use another --out or remove it"
            )
    metrics = read_metrics(out)
    if metrics is not None and metrics.get("interactions") == config.steps:
        return "complete"
    return "partial"


def _flat(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config record as dotted keys (``agent.tau``), for saying which setting differs."""
    flat: dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, Mapping):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return flat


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

            if state == "partial":  # under this comparison's limits, which may be higher than the run's
                limits = {name: getattr(config.agent, name) for name in type(config.agent).limit_fields}
                result = resume(out, on_progress, limits=limits)
                status = RESUMED
            else:
                if report is not None:  # before the world is built, so the driver knows the job has started
                    report(JobUpdate(job.method, job.seed, RUNNING, 0, total))
                result = explore(config, out, on_progress)
                status = RAN
            if result.stopped:
                status, error = STOPPED, result.stopped
        if job.evaluate is not None and status != STOPPED:
            evaluate_once(out, job.evaluate)
    except Exception as exc:
        error = describe_error(exc)
    seconds = time.perf_counter() - start
    archive = None
    if not shared:
        archive = _pack(out) if out.exists() else None
        shutil.rmtree(out.parent, ignore_errors=True)
    return JobResult(job.method, job.seed, job.out, status, error, seconds, archive)


DEMO_MARK = " (demo)"
"""What a comparison adds to the method of a person's session that saw the evaluation oracle's feedback
(`HumanAgent.shown` ``demo``): it is reported apart, never among the study's participants."""


def given_run(path: Path) -> tuple[str, int, Path]:
    """A finished run a comparison is given by its directory (a person's session, or any finished run):
    its method (as its store records it; a person's demo session is marked `DEMO_MARK`), seed and absolute
    directory. CompareError when it is not finished: no metrics.json, or fewer interactions than its budget
    and no end recorded (`ended` meta, which a session that may stop early writes when it ends)."""
    path = Path(path).resolve()
    metrics = read_metrics(path)
    if not (path / STORE_FILE).is_file() and study_sessions(path):
        raise CompareError(
            f"{path} is a study directory ({len(study_sessions(path))} sessions in <mode>/<participant>/), not one "
            "run: `given_runs` (as `ive compare --runs`) takes its finished sessions, `ive report` shows them"
        )
    if not (path / STORE_FILE).is_file() or metrics is None:
        raise CompareError(f"{path} holds no finished run (no run store or no metrics.json)")
    try:
        config = ExploreConfig.load(path / CONFIG_FILE)
        with RunStore.open(path / STORE_FILE) as store:
            method = store.get_meta("method") or metrics.get("method") or "run"
            ended = store.get_meta("ended")
    except (ConfigError, RunStoreError) as error:
        raise CompareError(f"{path} holds an unreadable run: {error}") from None
    if metrics.get("interactions") != config.steps and not ended:
        raise CompareError(
            f"{path} stopped at {metrics.get('interactions')} of {config.steps} interactions and was not ended: "
            "finish it first (`ive play --resume DIR` for a person's session, `ive explore --resume DIR` otherwise)"
        )
    if getattr(config.agent, "kind", "") == "human" and getattr(config.agent, "shown", "study") == "demo":
        method += DEMO_MARK
    return method, config.seed, path


def study_sessions(path: Path) -> list[Path]:
    """The sessions of a study directory, ``path/<mode>/<participant>/`` each holding a run store (the layout
    `ive play --study` writes), ordered by mode, then participant; of one mode's folder (``path`` named
    ``novice``, ``expert`` or ``hand``), its participants; empty when `path` is neither."""
    path = Path(path)
    if path.name in HUMAN_MODES and not (path / STORE_FILE).is_file():
        return sorted(run.parent for run in path.glob(f"*/{STORE_FILE}"))
    return [run.parent for mode in HUMAN_MODES for run in sorted((path / mode).glob(f"*/{STORE_FILE}"))]


def given_runs(paths: Sequence[Path]) -> tuple[list[tuple[str, int, Path]], list[dict[str, str]]]:
    """The finished runs `paths` name: a run directory is one (`given_run`: CompareError when it is not
    finished), a study directory is each of its finished sessions. Returns the runs and the study's sessions
    left out, each ``{"dir", "why"}`` (a session paused and not ended, say), for the table to list."""
    runs: list[tuple[str, int, Path]] = []
    left_out: list[dict[str, str]] = []
    for path in paths:
        sessions = study_sessions(path) if not (Path(path) / STORE_FILE).is_file() else []
        if not sessions:
            runs.append(given_run(path))
            continue
        for session in sessions:
            try:
                runs.append(given_run(session))
            except CompareError as error:
                why = str(error).removeprefix(str(session.resolve())).strip()
                left_out.append({"dir": str(session.resolve()), "why": why})
    return runs, left_out


def needs_evaluation(job: Job) -> bool:
    """Whether the job's finished run still lacks the evaluation the job asks for (`Job.evaluate`)."""
    if job.evaluate is None:
        return False
    metrics = read_metrics(Path(job.out)) or {}
    return "oracles" not in metrics or (job.evaluate > 0 and "empowerment_sampled" not in metrics)


def evaluate_once(out: Path, empowerment_states: int) -> None:
    """Evaluate a finished run under every oracle (and sampled empowerment), unless it already was."""
    metrics = read_metrics(out) or {}
    if "oracles" in metrics and (empowerment_states == 0 or "empowerment_sampled" in metrics):
        return
    evaluate(out, empowerment_states=empowerment_states)


def describe_error(exc: BaseException) -> str:
    """A failed job's error: the exception in one line, then the last lines of its traceback."""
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


def partial_archive(out: Path) -> bytes | None:
    """The partial run directory `out` as tar.gz, for a worker that may not share this filesystem; None when no run."""
    return _pack(out) if (out / STORE_FILE).exists() else None


# --- planning ------------------------------------------------------------------------------------


_WORLD_OPTIONS = tuple(f.name for f in fields(WorldConfig))
"""Shared options of every run's world; every other shared option is an agent knob, given to the methods whose
agent has it (`ive.methods.knobs.check_knobs`); one that none of them has is refused."""
LIMIT_OPTIONS = ("max_calls", "max_cost")
"""Shared limits of each run's model calls (`ive.methods.LoopAgent`): given to the methods whose agent calls a
model, per run (not for the comparison as a whole); a run that reaches one stops, and a later call of `compare`
resumes it under the limits it is given then."""
MODEL_OPTIONS = (*LIMIT_OPTIONS, "scene_as_text", "image_size")
"""Shared options given only to the methods whose agent calls a model: the limits, and what a model is shown."""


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
    agents = {method: method_agent(method) for method in methods}
    lacking: dict[str, list[str]] = {}  # install hint -> the methods that need it
    for method in methods:
        registered = get_method(method.partition("@")[0].split("+")[0].strip())
        if not registered.unattended:
            raise CompareError(
                f"{method} is a person's session and cannot be scheduled: give finished sessions with --runs DIR"
            )
        if registered.missing():
            lacking.setdefault(registered.install, []).append(method)
    for install, names in lacking.items():
        raise CompareError(
            f"{', '.join(names)} need the extra 'rl': {install}"
            if "rl" in install
            else f"{', '.join(names)} need modules that are not installed: {install}"
        )
    shared = dict(options or {})
    for key in shared:
        if key not in _WORLD_OPTIONS and key not in MODEL_OPTIONS and not any(hasattr(a, key) for a in agents.values()):
            raise CompareError(f"{flag_of(key)} applies to none of the methods {', '.join(methods)}")
    jobs = []
    for method in methods:
        agent = agents[method]
        ignored = ignored_fields(method)
        knobs = {k: v for k, v in shared.items() if k in _WORLD_OPTIONS or (hasattr(agent, k) and k not in ignored)}
        try:
            check_knobs(method, {k: v for k, v in knobs.items() if k not in _WORLD_OPTIONS}, lacking_ok=True)
        except ConfigError as error:
            raise CompareError(str(error)) from None
        knobs = {k: v for k, v in knobs.items() if k not in MODEL_OPTIONS or (v is not None and agent.models)}
        if rl_pretrain_steps and hasattr(agents[method], "pretrain_steps"):
            knobs["pretrain_steps"] = rl_pretrain_steps
        for seed in seed_list:
            try:
                config = config_for(
                    method,
                    seed=seed,
                    steps=steps,
                    preset=preset,
                    save_frames=save_frames,
                    episode_length=episode_length,
                    **knobs,
                )
                check_config(config)
            except ConfigError as error:
                raise CompareError(f"{method}: {error}") from None
            run_dir = out / dirnames[method] / f"seed{seed}"
            state = run_state(run_dir, config)  # raises on a run of another configuration
            jobs.append(Job(method, seed, str(run_dir), config.to_dict(), root=str(out), state=state))
    return jobs
