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

import os
from collections.abc import Mapping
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


VIRTUAL_FILESYSTEMS = (Path("/proc"), Path("/sys"))
"""Kernel filesystems no run directory belongs on."""


def check_out(out: Path | str) -> Path:
    """`out` as a new run directory's path, or ConfigError saying why it cannot be one: empty, an existing
    file, under a file, on a kernel filesystem (/proc, /sys), or under a directory this process cannot
    write. Nothing is created."""
    if not str(out).strip():
        raise ConfigError("--out must name a directory, got ''")
    out = Path(out).expanduser()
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
        _record_limits(out, store, config)
        return _run(config, out, store, on_progress, True, robot, tools, models)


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
        recorder = Recorder(config, out, store, world)
        context = RunContext(config, out, store, world, recorder, tools, models)
        with method_for(config.agent).session(context) as session:
            if resuming:
                session.restore()
            session.run(on_progress)
    finally:
        if robot is None:
            world.close()
    metrics, plots = write_metrics(out, config, store)
    stopped = store.get_meta("stopped") or {}
    return ExploreResult(out, metrics, tuple(plots), str(stopped.get("message", "")) if stopped else "")
