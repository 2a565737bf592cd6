"""The run store: one SQLite file per run holding every episode, cycle, interaction and model call.

Each interaction is written in one transaction together with the cycle that planned it and the model
calls it made, so a run killed at any moment (kill -9 included) holds only complete interactions and
`--resume` continues from the last one with nothing lost or duplicated. WAL journaling keeps writes
cheap; a process crash cannot lose a committed row.

Tables (JSON in TEXT columns, scene graphs in the paper's text format):
  meta(key, value)            config, method, each module's backend, start time, versions, why the run
                              stopped early (``stopped``: a limit reached) and the limits set on resume
  episodes(episode, ...)      seed and starting graphs and poses of each episode
  cycles(cycle, first_step, record)   one plan: retrieved graphs, proposals, verdicts, executed skills
  steps(step, ...)            one interaction: skill, outcome, agent and evaluation graphs, poses
  model_calls(id, ...)        module, prompt, image hashes, reply, tokens, latency, cost, error
  snapshot(step, world, agent)  what resuming after the latest interaction needs to continue exactly: the
                              world's exact state (`ive.world.RestorableWorld.save_state`, or NULL) and
                              the agent's (random generator states); one row, replaced with every interaction

A store is checked when opened: an empty file, or one without the tables above, is reported as
damaged (`RunStoreError`), never silently treated as a run with no interactions.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ive.models.accounting import ModelCallRecord
from ive.world import as_quaternion, as_xyz

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS episodes (
    episode INTEGER PRIMARY KEY,
    seed INTEGER NOT NULL,
    first_step INTEGER NOT NULL,
    agent_graph TEXT NOT NULL,
    eval_graph TEXT NOT NULL,
    poses TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS cycles (
    cycle INTEGER PRIMARY KEY,
    first_step INTEGER NOT NULL,
    record TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS steps (
    step INTEGER PRIMARY KEY,
    episode INTEGER NOT NULL REFERENCES episodes(episode),
    cycle INTEGER NOT NULL REFERENCES cycles(cycle),
    skill TEXT NOT NULL,
    succeeded INTEGER NOT NULL,
    outcome TEXT NOT NULL,
    agent_before TEXT NOT NULL,
    agent_graph TEXT NOT NULL,
    eval_graph TEXT NOT NULL,
    poses TEXT NOT NULL,
    action_key TEXT NOT NULL,
    seconds REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS model_calls (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    cycle INTEGER NOT NULL,
    step INTEGER,
    module TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    model TEXT NOT NULL,
    prompt TEXT NOT NULL,
    image_hashes TEXT NOT NULL,
    response TEXT NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    latency_s REAL NOT NULL,
    cost_usd REAL,
    cached INTEGER NOT NULL,
    finish_reason TEXT NOT NULL,
    error TEXT NOT NULL,
    problems TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS snapshot (
    id INTEGER PRIMARY KEY CHECK (id = 0),
    step INTEGER NOT NULL,
    world BLOB,
    agent TEXT NOT NULL
);
"""

REQUIRED_TABLES = ("meta", "episodes", "cycles", "steps", "model_calls")
"""The tables every run store has had since its first version (`snapshot` came later and is added on open)."""


class RunStoreError(ValueError):
    """The store is missing, unreadable, or asked to record something inconsistent."""


@dataclass(frozen=True)
class PoseRecord:
    """Ground-truth pose of one object: centre (m), quaternion (x, y, z, w), extent (dx, dy, dz in m)."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    extent: tuple[float, float, float]

    def to_dict(self) -> dict[str, list[float]]:
        return {"position": list(self.position), "orientation": list(self.orientation), "extent": list(self.extent)}

    @classmethod
    def from_dict(cls, record: Mapping[str, Sequence[float]]) -> PoseRecord:
        return cls(as_xyz(record["position"]), as_quaternion(record["orientation"]), as_xyz(record["extent"]))


@dataclass(frozen=True)
class EpisodeRecord:
    """How an episode began: its layout seed, first step, and the scene at its start."""

    episode: int
    seed: int
    first_step: int
    agent_graph: str
    eval_graph: str
    poses: Mapping[str, PoseRecord]


@dataclass(frozen=True)
class CycleRecord:
    """One plan of the loop (`CyclePlan.to_dict()` plus timings), numbered in run order."""

    cycle: int
    first_step: int
    record: dict[str, Any]


@dataclass(frozen=True)
class StepRecord:
    """One interaction: the skill attempted and the scene after it, as the agent and the oracle saw it.

    `action_key` is the coarse action the metrics use (pick and place grid cells, e.g. ``"B3>D7"``);
    `outcome` is the skill outcome as JSON (succeeded, failure kind, message, points, what moved).
    """

    step: int
    episode: int
    cycle: int
    skill: str
    succeeded: bool
    outcome: dict[str, Any]
    agent_before: str
    agent_graph: str
    eval_graph: str
    poses: Mapping[str, PoseRecord]
    action_key: str
    seconds: float


@dataclass(frozen=True)
class Snapshot:
    """What continuing a run exactly after interaction `step` needs beyond the store's records.

    `world` is the world's exact state (`ive.world.RestorableWorld.save_state`), None for a world that
    cannot save one; `agent` is the session's own (JSON: the random generators' states, say).
    """

    step: int
    world: bytes | None
    agent: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CallRecord(ModelCallRecord):
    """One model call as the store keeps it: the call's record, and where in the run it was made.

    `step` is None for a call of a cycle that executed nothing; `id` is the store's row id.
    """

    cycle: int = 0
    step: int | None = None
    id: int | None = field(default=None, compare=False)

    @classmethod
    def at(cls, record: ModelCallRecord, cycle: int, step: int | None) -> CallRecord:
        return cls(**asdict(record), cycle=cycle, step=step)


class RunStore:
    """A run's SQLite store. `RunStore.create(path)` for a new run, `RunStore.open(path)` for an existing one."""

    def __init__(self, db: sqlite3.Connection, path: Path) -> None:
        self._db = db
        self.path = path

    @classmethod
    def create(cls, path: Path) -> RunStore:
        """A new store at `path`. Its tables are written under a temporary name first and the file appears at
        `path` whole, so an empty `path` is always a damaged store, never one being created."""
        if path.exists():
            raise RunStoreError(f"{path} already exists: continue it with --resume, or choose another --out")
        path.parent.mkdir(parents=True, exist_ok=True)
        draft = path.with_name(path.name + ".new")
        try:
            draft.unlink(missing_ok=True)
            with contextlib.closing(sqlite3.connect(draft)) as db:
                db.executescript(SCHEMA)
                db.commit()
            _publish(draft, path)
        except FileExistsError:
            raise RunStoreError(f"{path} already exists: continue it with --resume, or choose another --out") from None
        except (OSError, sqlite3.Error) as error:
            raise RunStoreError(f"cannot create the run store {path}: {error}") from None
        finally:
            draft.unlink(missing_ok=True)
        return cls._connect(path)

    @classmethod
    def open(cls, path: Path) -> RunStore:
        """The existing store at `path`; RunStoreError when there is none, or it is empty or damaged."""
        if not path.is_file():
            raise RunStoreError(f"no run store at {path}: is it a run directory written by `ive explore`?")
        if path.stat().st_size == 0:
            raise RunStoreError(
                f"{path} is empty (0 bytes): the run store is damaged (a full disk, or a copy cut short), "
                "so its run can be neither resumed nor reported"
            )
        return cls._connect(path, existing=True)

    @classmethod
    def _connect(cls, path: Path, existing: bool = False) -> RunStore:
        try:
            db = sqlite3.connect(path, isolation_level=None)
        except sqlite3.Error as error:
            raise RunStoreError(f"cannot open the run store {path}: {error}") from None
        with closed_if_foreign(db, path):
            if existing:
                check_schema(db, path)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            db.executescript(SCHEMA)
        return cls(db, path)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- meta ------------------------------------------------------------------------------------

    def set_meta(self, key: str, value: Any) -> None:
        self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, json.dumps(value)))

    def get_meta(self, key: str, default: Any = None) -> Any:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    @property
    def config(self) -> dict[str, Any]:
        return self.get_meta("config", {})

    # --- writing ---------------------------------------------------------------------------------

    def begin_episode(self, episode: EpisodeRecord) -> None:
        self._db.execute(
            "INSERT OR REPLACE INTO episodes VALUES (?, ?, ?, ?, ?, ?)",
            (
                episode.episode,
                episode.seed,
                episode.first_step,
                episode.agent_graph,
                episode.eval_graph,
                _poses_json(episode.poses),
            ),
        )

    def record_interaction(
        self,
        step: StepRecord,
        cycle: CycleRecord | None = None,
        calls: Iterable[CallRecord] = (),
        snapshot: Snapshot | None = None,
    ) -> None:
        """Write one interaction atomically, with its cycle (if new), the model calls made for it and the
        snapshot to resume from after it (which replaces the previous one)."""
        with self._transaction():
            if snapshot is not None:
                self._db.execute(
                    "INSERT OR REPLACE INTO snapshot VALUES (0, ?, ?, ?)",
                    (snapshot.step, snapshot.world, json.dumps(snapshot.agent)),
                )
            if cycle is not None:
                self._db.execute(
                    "INSERT INTO cycles VALUES (?, ?, ?)", (cycle.cycle, cycle.first_step, json.dumps(cycle.record))
                )
            self._db.execute(
                "INSERT INTO steps VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    step.step,
                    step.episode,
                    step.cycle,
                    step.skill,
                    int(step.succeeded),
                    json.dumps(step.outcome),
                    step.agent_before,
                    step.agent_graph,
                    step.eval_graph,
                    _poses_json(step.poses),
                    step.action_key,
                    step.seconds,
                ),
            )
            self._insert_calls(calls)

    def record_cycle(self, cycle: CycleRecord, calls: Iterable[CallRecord] = ()) -> None:
        """Write a cycle that executed nothing (every plan unusable), with its model calls."""
        with self._transaction():
            self._db.execute(
                "INSERT INTO cycles VALUES (?, ?, ?)", (cycle.cycle, cycle.first_step, json.dumps(cycle.record))
            )
            self._insert_calls(calls)

    def add_calls(self, calls: Iterable[CallRecord]) -> None:
        """Write model calls of a cycle already in the store that no interaction carries (the calls of an
        interaction that was not recorded because the run stopped there)."""
        with self._transaction():
            self._insert_calls(calls)

    def update_cycle(self, cycle: int, record: dict[str, Any]) -> None:
        """Replace a cycle's record (to add what is known only once it ends, e.g. its timings)."""
        self._db.execute("UPDATE cycles SET record = ? WHERE cycle = ?", (json.dumps(record), cycle))

    def _insert_calls(self, calls: Iterable[CallRecord]) -> None:
        self._db.executemany(
            "INSERT INTO model_calls (cycle, step, module, attempt, model, prompt, image_hashes, response, "
            "prompt_tokens, completion_tokens, latency_s, cost_usd, cached, finish_reason, error, problems) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    c.cycle,
                    c.step,
                    c.module,
                    c.attempt,
                    c.model,
                    c.prompt,
                    json.dumps(list(c.image_sha256)),
                    c.response,
                    c.prompt_tokens,
                    c.completion_tokens,
                    c.latency_s,
                    c.cost_usd,
                    int(c.cached),
                    c.finish_reason,
                    c.error,
                    json.dumps(list(c.problems)),
                )
                for c in calls
            ],
        )

    class _Transaction:
        def __init__(self, db: sqlite3.Connection) -> None:
            self.db = db

        def __enter__(self) -> None:
            self.db.execute("BEGIN IMMEDIATE")

        def __exit__(self, kind, error, traceback) -> None:
            if kind is None:
                self.db.execute("COMMIT")
            else:
                self.db.execute("ROLLBACK")
                if isinstance(error, sqlite3.IntegrityError):
                    raise RunStoreError(f"the store already holds this record: {error}") from error

    def _transaction(self) -> RunStore._Transaction:
        return RunStore._Transaction(self._db)

    # --- reading ---------------------------------------------------------------------------------

    def count_steps(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM steps").fetchone()[0]

    def next_cycle(self) -> int:
        return self._db.execute("SELECT COALESCE(MAX(cycle) + 1, 0) FROM cycles").fetchone()[0]

    def steps(self) -> Iterator[StepRecord]:
        for row in self._db.execute(f"SELECT {_STEP_COLUMNS} FROM steps ORDER BY step").fetchall():
            yield _step_of(row)

    def step(self, step: int) -> StepRecord | None:
        """The interaction numbered `step`, or None if the store has none by that number."""
        row = self._db.execute(f"SELECT {_STEP_COLUMNS} FROM steps WHERE step = ?", (step,)).fetchone()
        return None if row is None else _step_of(row)

    def snapshot(self) -> Snapshot | None:
        """The snapshot written with the latest interaction, or None (no interaction yet, or a store written
        before snapshots were kept)."""
        row = self._db.execute("SELECT step, world, agent FROM snapshot WHERE id = 0").fetchone()
        if row is None:
            return None
        step, world, agent = row
        return Snapshot(step, bytes(world) if world is not None else None, json.loads(agent))

    def episodes(self) -> list[EpisodeRecord]:
        columns = "episode, seed, first_step, agent_graph, eval_graph, poses"
        rows = self._db.execute(f"SELECT {columns} FROM episodes ORDER BY episode").fetchall()
        return [
            EpisodeRecord(episode, seed, first_step, agent_graph, eval_graph, _poses_from_json(poses))
            for episode, seed, first_step, agent_graph, eval_graph, poses in rows
        ]

    def cycles(self) -> Iterator[CycleRecord]:
        for cycle, first_step, record in self._db.execute("SELECT * FROM cycles ORDER BY cycle").fetchall():
            yield CycleRecord(cycle, first_step, json.loads(record))

    def model_calls(self) -> Iterator[CallRecord]:
        rows = self._db.execute(
            "SELECT id, cycle, step, module, attempt, model, prompt, image_hashes, response, prompt_tokens, "
            "completion_tokens, latency_s, cost_usd, cached, finish_reason, error, problems "
            "FROM model_calls ORDER BY id"
        )
        for row in rows.fetchall():
            id_, cycle, step, module, attempt, model, prompt, hashes, response, *usage, finish, err, problems = row
            prompt_tokens, completion_tokens, latency, cost, cached = usage
            yield CallRecord(
                module, attempt, model, prompt, tuple(json.loads(hashes)), response, prompt_tokens,
                completion_tokens, latency, cost, bool(cached), finish, err, tuple(json.loads(problems)),
                cycle=cycle, step=step, id=id_,
            )  # fmt: skip

    def call_totals(self) -> dict[str, Any]:
        """Calls, failed calls, tokens, latency and cost over the whole run. The cost is what the live calls
        cost at list price (None when none was priced): a replayed call spent nothing again, as in
        `ive.models.accounting.CallTotals`."""
        row = self._db.execute(
            "SELECT COUNT(*), COALESCE(SUM(error != ''), 0), COALESCE(SUM(prompt_tokens), 0), "
            "COALESCE(SUM(completion_tokens), 0), COALESCE(SUM(latency_s), 0), "
            "SUM(CASE WHEN cached = 0 THEN cost_usd END), COALESCE(SUM(cached), 0) FROM model_calls"
        ).fetchone()
        calls, failed, prompt, completion, latency, cost, cached = row
        return {
            "model_calls": calls,
            "failed_model_calls": failed,
            "prompt_tokens": prompt,
            "completion_tokens": completion,
            "model_latency_s": latency,
            "cost_usd": cost,
            "cached_model_calls": cached,
        }


def _publish(draft: Path, path: Path) -> None:
    """Put the finished `draft` at `path`: a hard link, which fails if another process made `path` meanwhile;
    a rename where the filesystem has no hard links."""
    try:
        os.link(draft, path)
    except FileExistsError:
        raise
    except OSError:
        if path.exists():
            raise FileExistsError(path) from None
        os.replace(draft, path)


@contextlib.contextmanager
def closed_if_foreign(db: sqlite3.Connection, path: Path) -> Iterator[None]:
    """Close `db` and raise RunStoreError when what runs inside finds `path` is no run store (garbage, a
    foreign database, this store's tables with other columns)."""
    try:
        yield
    except sqlite3.DatabaseError as error:
        db.close()
        raise RunStoreError(f"{path} is not a readable run store: {error}") from None
    except RunStoreError:
        db.close()
        raise


def check_schema(db: sqlite3.Connection, path: Path) -> None:
    """RunStoreError naming the tables, or the columns of a table, an existing store lacks (a damaged file, or
    some other database that happens to use the same table names)."""
    found = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    missing = [name for name in REQUIRED_TABLES if name not in found]
    if missing:
        tables = ", ".join(missing)
        raise RunStoreError(
            f"{path} is damaged: it lacks the run store's {tables} table{'s' if len(missing) > 1 else ''}, "
            "so its run can be neither resumed nor reported"
        )
    for table, columns in _schema_columns().items():
        if table not in found:
            continue
        have = {row[1] for row in db.execute(f"PRAGMA table_info({table})")}
        lacking = [c for c in columns if c not in have]
        if lacking:
            raise RunStoreError(
                f"{path} is not a run store written by this ive: its {table} table lacks the columns "
                f"{', '.join(lacking)}, so its run can be neither resumed nor reported"
            )


_COLUMNS: dict[str, tuple[str, ...]] = {}


def _schema_columns() -> dict[str, tuple[str, ...]]:
    """Each table's columns as `SCHEMA` creates them (read once from an in-memory database)."""
    if not _COLUMNS:
        with contextlib.closing(sqlite3.connect(":memory:")) as db:
            db.executescript(SCHEMA)
            for (table,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall():
                if not table.startswith("sqlite_"):
                    _COLUMNS[table] = tuple(row[1] for row in db.execute(f"PRAGMA table_info({table})"))
    return _COLUMNS


_STEP_COLUMNS = (
    "step, episode, cycle, skill, succeeded, outcome, agent_before, agent_graph, eval_graph, poses, action_key, seconds"
)


def _step_of(row: Sequence[Any]) -> StepRecord:
    """A `steps` row (columns `_STEP_COLUMNS`) as a `StepRecord`."""
    step, episode, cycle, skill, succeeded, outcome, before, agent, evaluation, poses, key, seconds = row
    return StepRecord(
        step,
        episode,
        cycle,
        skill,
        bool(succeeded),
        json.loads(outcome),
        before,
        agent,
        evaluation,
        _poses_from_json(poses),
        key,
        seconds,
    )


def _poses_json(poses: Mapping[str, PoseRecord]) -> str:
    return json.dumps({name: pose.to_dict() for name, pose in poses.items()})


def _poses_from_json(text: str) -> dict[str, PoseRecord]:
    return {name: PoseRecord.from_dict(record) for name, record in json.loads(text).items()}
