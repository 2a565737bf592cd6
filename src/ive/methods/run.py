"""`explore` and `resume`: turn a config (and any objects the caller passes) into a recorded run.

`explore(config, out)` starts a run directory; `resume(out)` continues one that was interrupted
(Ctrl-C or kill -9), or stopped at a limit (`resume(out, limits={"max_cost": 2.0})` raises it), from its
last complete interaction. Both check everything that can be checked
first (the directory, the world, the method, and that its model backends can be set up here:
`check_out`, `check_config`, `check_models`), so a bad argument creates nothing; then they take the
directory's lock (`ive.runs.lock.RunLock`: one process per run), build the world
(`worlds.make_world`, unless the caller passes `robot=`), a `Recorder`, and the session of the
config's method (`registry.method_for`), run it and write the metrics. What a session does is its
method's business; this module only wires.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sqlite3
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ive import __version__
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.lock import RunLock
from ive.runs.recorder import CONFIG_FILE, STORE_FILE, OnProgress, Recorder
from ive.runs.store import RunStore, RunStoreError
from ive.runs.summary import write_metrics

from .registry import RunContext, method_for, method_name
from .worlds import check_world, make_world

if TYPE_CHECKING:
    from ive.models.base import ChatModel
    from ive.tools import ToolBox
    from ive.world import GroundTruth


class RunError(RuntimeError):
    """A run that cannot go on (e.g. the agent never produced anything executable)."""


class DiskFullError(RunError):
    """The disk (or the process's file-size limit) refused a write: what was stored is whole, and the run
    continues with `resume` once there is room."""


_DISK_FULL_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT}
_SQLITE_WRITE_REFUSED = {sqlite3.SQLITE_FULL, getattr(sqlite3, "SQLITE_IOERR_WRITE", 778)}


VIRTUAL_FILESYSTEMS = (Path("/proc"), Path("/sys"))
"""Kernel filesystems no run directory belongs on."""


def check_out(out: Path | str) -> Path:
    """`out` as a new run directory's path, or ConfigError saying why it cannot be one: empty, an existing
    file, under a file, on a kernel filesystem (/proc, /sys), or under a directory this process cannot
    write. Nothing is created."""
    if not str(out).strip():
        raise ConfigError("--out must name a directory, got ''")
    out = Path(out).expanduser()
    try:
        return _checked_out(out)
    except OSError as error:  # a name longer than the filesystem allows, a loop of links, ...
        raise ConfigError(f"--out {_short(out)} cannot be a directory: {error.strerror or error}") from None


def _short(path: Path, most: int = 80) -> str:
    text = str(path)
    return text if len(text) <= most else f"{text[: most // 2]}...{text[-most // 2 :]} ({len(text)} characters)"


def _checked_out(out: Path) -> Path:
    resolved = out.resolve()
    for root in VIRTUAL_FILESYSTEMS:
        if resolved == root or root in resolved.parents:
            raise ConfigError(f"--out {out} is under {root}, a kernel filesystem: choose a directory on a disk")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a directory")
    ancestor = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())
    if not ancestor.is_dir():
        raise ConfigError(f"--out {out} lies under {ancestor}, which is a file, not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out} cannot be written: {ancestor} is read-only for this user")
    return out


def _make_run_dir(out: Path, config: ExploreConfig) -> None:
    """Create `out` and write its config.json; ConfigError when the filesystem refuses (read-only, full)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        config.save(out / CONFIG_FILE)
    except OSError as error:
        raise ConfigError(f"cannot write the run directory {out}: {error.strerror or error}") from None


@dataclass(frozen=True)
class ExploreResult:
    """A finished run: its directory, its metrics (as in metrics.json) and the plots written.

    `stopped` says why a run ended before its budget when it was asked to (a limit reached: ``"max-cost
    reached: $0.51 of $0.50"``), empty when it ran to the end; such a run is resumable (`resume`, with a
    higher limit)."""

    out: Path
    metrics: dict[str, Any]
    plots: tuple[Path, ...] = field(default=())
    stopped: str = ""


def check_config(config: ExploreConfig, given: frozenset[str] = frozenset()) -> None:
    """Everything about `config` that can be checked before a run directory is made: its world, its
    method (registered, extras installed), its agent's own `check(given)`; ConfigError saying what is
    wrong. `given` names what the caller passes instead of the config's (``robot``, ``tools``,
    ``models``), which is then not checked."""
    if "robot" not in given:
        check_world(config.world)
    method_for(config.agent).check_installed()
    check = getattr(config.agent, "check", None)
    if callable(check):
        check(given)
    names = getattr(config.agent, "tools", None)
    if "tools" not in given and names:
        from ive.tools import tool_box

        try:
            tool_box(names)  # a plugin's tool that cannot be built fails here, before anything is created
        except ValueError as error:
            raise ConfigError(str(error)) from None


def check_models(config: ExploreConfig, given: frozenset[str] = frozenset()) -> None:
    """ConfigError when a model backend the config names could not be set up on this machine, checked
    without building it (`ive.models.specs.check_spec`: an API key, the extra and files it needs, a
    readable recording); nothing when ``models`` are ``given``. Apart from `check_config`, because a
    config may be valid here and run elsewhere (an `ive compare` job on a Ray cluster)."""
    if "models" in given:
        return
    from ive.models.base import ModelError
    from ive.models.specs import check_spec

    backends = dict(getattr(config.agent, "backends", {}) or {})
    for spec in config.agent.models:
        try:
            check_spec(spec)
        except ModelError as error:
            message = str(error)
            users = [module for module, used in backends.items() if used == spec]
            flag = f"--{users[0]}" if len(users) == 1 else "--model"
            raise ConfigError(message if spec in message else f"{flag} {spec}: {message}") from None


def explore(
    config: ExploreConfig,
    out: Path,
    on_progress: OnProgress | None = None,
    *,
    robot: GroundTruth | None = None,
    tools: ToolBox | None = None,
    models: ChatModel | Mapping[str, ChatModel] | None = None,
) -> ExploreResult:
    """Run `config` into the new run directory `out` and write its metrics and plots.

    `robot` is a world to explore instead of the one `config.world` names (your own simulator or
    robot, implementing `ive.world.GroundTruth`; it stays open, you close it); `tools` a tool box
    instead of the config's; `models` a chat model (or one per module: ``{"explorer": m, ...}``)
    instead of the backends the config names (a single one serves every module the config gives a model,
    or every module left at its default when it gives none; the config records each module a passed model
    serves as ``given:NAME``, so a resume needs the same `models` again).

    Raises:
        ConfigError: `out` cannot be a run directory, already holds a run, or the config cannot run
            (nothing is created then).
        RunLockedError: another process is writing a run into `out`.
        RunError: the run stopped (a model that produced nothing usable, a replay that diverged); what
            it recorded stays, and `resume(out)` continues it.
    """
    out = check_out(out)
    if (out / STORE_FILE).exists():
        raise ConfigError(f"{out} already holds a run: continue it with `ive explore --resume {out}`")
    if tools is not None and hasattr(config.agent, "tools"):  # the config records the tools the run used
        config = config.replace(agent=config.agent.replace(tools=tuple(tool.name for tool in tools.tools)))
    given_models = getattr(config.agent, "with_models_given", None)
    if models is not None and callable(given_models):  # and which modules the models passed in served
        config = config.replace(agent=given_models(models))
    given = frozenset(k for k, v in (("robot", robot), ("tools", tools), ("models", models)) if v is not None)
    check_config(config, given)
    check_models(config, given)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ConfigError(f"cannot create the run directory {out}: {error.strerror or error}") from None
    with RunLock(out):
        if (out / STORE_FILE).exists():  # made by another process between the check above and the lock
            raise ConfigError(f"{out} already holds a run: continue it with `ive explore --resume {out}`")
        _make_run_dir(out, config)
        with _created(out / STORE_FILE) as store:
            store.set_meta("config", config.to_dict())
            store.set_meta("method", method_name(config.agent))
            store.set_meta("modules", dict(getattr(config.agent, "modules", {}) or {}))
            store.set_meta("started", datetime.now(UTC).isoformat(timespec="seconds"))
            store.set_meta("version", __version__)
            return _run(config, out, store, on_progress, False, robot, tools, models)


def resume(
    out: Path,
    on_progress: OnProgress | None = None,
    *,
    robot: GroundTruth | None = None,
    tools: ToolBox | None = None,
    models: ChatModel | Mapping[str, ChatModel] | None = None,
    limits: Mapping[str, Any] | None = None,
) -> ExploreResult:
    """Continue the interrupted (or stopped) run in `out` from its last complete interaction (pass the same
    `robot`, `tools` and `models` the run was started with, if it was given any).

    `limits` change the knobs of the run's agent that only decide where it stops (its
    `AgentConfig.limit_fields`: ``{"max_cost": 2.0}``, ``{"max_calls": None}`` for none); the new values go
    into its config.json, and the store's meta ``limit_changes`` records each change with the interaction it
    came at. Any other setting is the run's own: a resumed run is the run it was.

    Raises:
        ConfigError: `out` holds no readable config, or it cannot run (its model backend, say), or `limits`
            names a knob that is no limit of its agent.
        RunStoreError: its store is missing, empty or damaged; RunLockedError: another process holds it.
        RunError: as for `explore`.
    """
    out = Path(out)
    config = resumed_config(out, limits)
    given = frozenset(k for k, v in (("robot", robot), ("tools", tools), ("models", models)) if v is not None)
    check_config(config, given)
    check_models(config, given)
    with RunLock(out), RunStore.open(out / STORE_FILE) as store:
        check_recorded_config(out, store)
        _record_limits(out, store, config)
        return _run(config, out, store, on_progress, True, robot, tools, models)


def check_recorded_config(out: Path, store: RunStore) -> None:
    """ConfigError naming every field where ``out/config.json`` differs from the store's own record of the run's
    config: the store is authoritative (it is written with the run, in its transactions), so a resumed run is
    the run it was and never another one under its name. Stores written before the record was kept pass."""
    recorded = store.config
    if not recorded:
        return
    try:
        theirs = ExploreConfig.from_dict(recorded).to_dict()
    except ConfigError as error:
        raise ConfigError(f"{store.path}: its record of the run's config does not read ({error})") from None
    ours = ExploreConfig.load(out / CONFIG_FILE).to_dict()
    differences = _differences(theirs, ours)
    if differences:
        shown = "; ".join(differences[:4]) + (f"; and {len(differences) - 4} more" if len(differences) > 4 else "")
        raise ConfigError(
            f"{out / CONFIG_FILE} is not the config this run ran with ({shown}): restore it (the run's own "
            f"record is in {STORE_FILE}), or start a new run in another directory"
        )


def _differences(run: Any, file: Any, path: str = "") -> list[str]:
    """``field: RUN in the run, FILE in config.json`` for each leaf where the two records differ."""
    if isinstance(run, dict) and isinstance(file, dict):
        out = []
        for key in sorted(set(run) | set(file), key=str):
            where = f"{path}.{key}" if path else str(key)
            if key not in file:
                out.append(f"{where}: {run[key]!r} in the run, missing in config.json")
            elif key not in run:
                out.append(f"{where}: not in the run, {file[key]!r} in config.json")
            else:
                out += _differences(run[key], file[key], where)
        return out
    return [] if run == file else [f"{path}: {run!r} in the run, {file!r} in config.json"]


def resumed_config(out: Path, limits: Mapping[str, Any] | None = None) -> ExploreConfig:
    """The config `resume(out, limits=limits)` continues the run in `out` with: its config.json, with `limits`
    (see `resume`). ConfigError for a knob that is no limit of its agent, or a bad value."""
    config = ExploreConfig.load(Path(out) / CONFIG_FILE)
    if not limits:
        return config
    allowed = type(config.agent).limit_fields
    unknown = sorted(set(limits) - set(allowed))
    if unknown:
        own = f"only {', '.join(allowed)} may change" if allowed else f"the {config.agent.kind} agent has no limits"
        raise ConfigError(f"a resumed run keeps its settings: {own}, not {', '.join(unknown)}")
    return config.replace(agent=config.agent.replace(**limits))


def _record_limits(out: Path, store: RunStore, config: ExploreConfig) -> None:
    """Write a resumed run's changed limits into its config.json and store (meta ``config``, and ``limit_changes``:
    each change, with the interaction it came at)."""
    recorded = ExploreConfig.load(out / CONFIG_FILE)
    fields = type(config.agent).limit_fields
    changed = {k: getattr(config.agent, k) for k in fields if getattr(config.agent, k) != getattr(recorded.agent, k)}
    if not changed:
        return
    temporary = out / f".{CONFIG_FILE}.{os.getpid()}.tmp"
    try:
        config.save(temporary)
        temporary.replace(out / CONFIG_FILE)
    except OSError as error:
        raise ConfigError(f"cannot write the run's new limits into {out / CONFIG_FILE}: {error}") from None
    store.set_meta("config", config.to_dict())
    earlier = store.get_meta("limit_changes", [])
    entry = {"step": store.count_steps(), "at": datetime.now(UTC).isoformat(timespec="seconds"), **changed}
    store.set_meta("limit_changes", [*earlier, entry])


@contextlib.contextmanager
def _disk_full_stops(out: Path, store: RunStore) -> Iterator[None]:
    """A write the disk refuses (no space, a quota, the file-size limit) stops the run as a `DiskFullError` that
    says what is stored; each interaction is one transaction, and its frames are written before it, so a
    refused write loses nothing that was stored and `resume` repeats only the interaction it cut."""
    try:
        yield
    except OSError as error:
        if error.errno not in _DISK_FULL_ERRNOS:
            raise
        raise DiskFullError(_disk_full(out, store, error.strerror or str(error))) from None
    except sqlite3.OperationalError as error:
        # SQLite says SQLITE_FULL for a full disk, and a write I/O error where the file-size limit refused it
        if getattr(error, "sqlite_errorcode", None) not in _SQLITE_WRITE_REFUSED and "full" not in str(error):
            raise
        raise DiskFullError(_disk_full(out, store, str(error))) from None


def _disk_full(out: Path, store: RunStore, reason: str) -> str:
    try:
        stored = f"{store.count_steps()} interactions stored"
    except sqlite3.Error:
        stored = "the interactions before this one are stored"
    return f"disk full ({reason}): {stored}; make room, then resume with: ive explore --resume {out}"


def _created(path: Path) -> RunStore:
    try:
        return RunStore.create(path)
    except RunStoreError as error:
        raise ConfigError(str(error)) from None


def _run(
    config: ExploreConfig,
    out: Path,
    store: RunStore,
    on_progress: OnProgress | None,
    resuming: bool,
    robot: GroundTruth | None,
    tools: ToolBox | None,
    models: ChatModel | Mapping[str, ChatModel] | None,
) -> ExploreResult:
    world = robot if robot is not None else make_world(config.world, config.seed)
    try:
        with _disk_full_stops(out, store):
            recorder = Recorder(config, out, store, world)
            context = RunContext(config, out, store, world, recorder, tools, models)
            with method_for(config.agent).session(context) as session:
                if resuming:
                    session.restore()
                session.run(on_progress)
    finally:
        if robot is None:
            world.close()
    with _disk_full_stops(out, store):
        metrics, plots = write_metrics(out, config, store)
    stopped = store.get_meta("stopped") or {}
    return ExploreResult(out, metrics, tuple(plots), str(stopped.get("message", "")) if stopped else "")
