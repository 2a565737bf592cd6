"""The exploration memory: every visited scene graph and every transition, retrieved by edit distance.

It knows scene graphs, skill text and SQLite; it knows nothing of simulators, models or the agent.

The paper (Method, Memory Retrieval) keeps a memory M of scene graphs and, at each step, surfaces
{G_j in M | dist(G_t, G_j) < tau} to the Explorer, with the transition history for the Verifier.

API, all of it:

    memory = Memory()                        # in-memory; Memory.open(path) for an SQLite file
    memory.add(graph, step=None)             # a visit: count, first and last step
    memory.add_many(graphs, step=None)       # many visits, one commit
    memory.add_transition(before, skills, after, outcome, step=None)
    memory.retrieve(graph, tau, limit=None)  # [Retrieved], distance < tau, nearest first
    memory.distances(graph)                  # edit distance to every stored graph, in visit order
    memory.transitions(last=h)               # [TransitionRecord], the h most recent, oldest first
    len(memory), graph in memory, memory.visits(graph), iter(memory), memory.close()
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._index import Encoded, SceneIndex
from .graph import DEFAULT_RELATIONS, Relation, RelationVocabulary, SceneGraph

Outcome = str | Mapping[str, Any]
"""What came of a transition's skills: a short string (``"ok"``) or a JSON-serialisable mapping."""

_NO_STEP = -1
_SCHEMA_VERSION = "1"


class MemoryStoreError(ValueError):
    """A memory file that cannot be used as asked (another vocabulary, another schema, unreadable)."""


@dataclass(frozen=True)
class Retrieved:
    """One stored graph returned by `Memory.retrieve`, with its distance to the query and its visits."""

    graph: SceneGraph
    distance: int
    visits: int
    first_step: int | None
    last_step: int | None


@dataclass(frozen=True)
class TransitionRecord:
    """G_t, the skills executed from it (canonical skill text), G_{t+1}, and what came of them."""

    before: SceneGraph
    skills: tuple[str, ...]
    after: SceneGraph
    outcome: Outcome
    step: int | None = None


class Memory:
    """Scene graphs visited and transitions made, with batched edit-distance retrieval.

    In memory by default; `Memory.open(path)` keeps it in an SQLite file (WAL) where every `add` and
    `add_transition` is committed before it returns, so a killed process loses at most the write in
    progress, and reopening restores everything. One memory holds graphs of one relation vocabulary.

    Cost: `add` is O(|V| + |E|) amortised; `retrieve` is one NumPy pass over the stored graphs per
    node and edge of the query (about 15 passes for a 5-object scene), plus sorting the matches.
    """

    def __init__(self, relations: RelationVocabulary = DEFAULT_RELATIONS) -> None:
        self._store: _Store | None = None
        self._clear(relations)

    def _clear(self, relations: RelationVocabulary) -> None:
        self._index = SceneIndex(relations)
        self._visits = np.zeros(0, np.uint32)
        self._first = np.zeros(0, np.int64)
        self._last = np.zeros(0, np.int64)
        self._transitions: list[TransitionRecord] = []

    @classmethod
    def open(
        cls, path: str | os.PathLike[str], relations: RelationVocabulary | None = None, synchronous: str = "NORMAL"
    ) -> Memory:
        """Open (or create) a memory file and rebuild the index from it.

        `relations` defaults to the file's vocabulary (or `DEFAULT_RELATIONS` for a new file); a
        different one is an error. ``synchronous="NORMAL"`` (WAL) survives a killed process;
        ``"FULL"`` also survives power loss, at a slower commit.

        Raises:
            MemoryStoreError: the file holds another vocabulary or schema, or is not a memory.
        """
        store = _Store(os.fspath(path), synchronous)
        try:
            memory = cls(store.vocabulary(relations))
            memory._load(store)
        except BaseException:
            store.close()
            raise
        memory._store = store
        return memory

    def _load(self, store: _Store) -> None:
        for graph_json, visits, first, last in store.graphs():
            nodes, edges = _graph_parts(graph_json)
            row = self._index.append(self._index.encode(nodes, edges, grow=True))
            self._reserve_stats(row + 1)
            self._visits[row] = visits
            self._first[row] = _NO_STEP if first is None else first
            self._last[row] = _NO_STEP if last is None else last
        relations = self._index.relations
        self._transitions = [_transition_from_row(row, relations) for row in store.transitions()]

    @property
    def relations(self) -> RelationVocabulary:
        return self._index.relations

    # --- writing --------------------------------------------------------------------------------

    def add(self, graph: SceneGraph, step: int | None = None) -> int:
        """Record a visit to `graph` at `step` (a non-negative int, or None); returns its visit count."""
        return self._add(graph, _check_step(step))

    def add_many(self, graphs: Iterable[SceneGraph], step: int | None = None) -> None:
        """Record a visit to each graph, in order, committed together."""
        step = _check_step(step)
        if self._store is None:
            for graph in graphs:
                self._add(graph, step)
            return
        store = self._store
        try:
            with store.batch():
                for graph in graphs:
                    self._add(graph, step)
        except BaseException:
            self._clear(self._index.relations)  # the file rolled back; make the index agree with it again
            self._load(store)
            raise

    def _add(self, graph: SceneGraph, step: int | None) -> int:
        encoded = self._index.encode(graph.nodes, graph.edges, grow=True)
        row = self._index.find(encoded)
        if row is None:
            return self._add_new(graph, encoded, step)
        visits = int(self._visits[row]) + 1
        first, last = _widen(self._first[row], self._last[row], step)
        if self._store is not None:
            self._store.update_graph(row, visits, first, last)
        self._visits[row], self._first[row], self._last[row] = visits, first, last
        return visits

    def _add_new(self, graph: SceneGraph, encoded: Encoded, step: int | None) -> int:
        row = self._index.rows
        mark = _NO_STEP if step is None else step
        if self._store is not None:
            self._store.insert_graph(row, _graph_json(graph), 1, step, step)
        self._index.append(encoded)
        self._reserve_stats(row + 1)
        self._visits[row], self._first[row], self._last[row] = 1, mark, mark
        return 1

    def _add_encoded(self, names: Sequence[str], cells: np.ndarray) -> None:
        """Bulk-load distinct, never-seen graphs already encoded (see `ive.scene._index`); benchmarks only.

        `names` are put in the universe first, in order; `cells` is (graphs x cells) uint8. Not
        persisted: in-memory memories only.
        """
        if self._store is not None:
            raise MemoryStoreError("_add_encoded does not write to the memory file")
        self._index.learn_names(names)
        first = self._index.extend(cells)
        self._reserve_stats(self._index.rows)
        self._visits[first : self._index.rows] = 1
        self._first[first : self._index.rows] = _NO_STEP
        self._last[first : self._index.rows] = _NO_STEP

    def _reserve_stats(self, rows: int) -> None:
        capacity = len(self._visits)
        if rows <= capacity:
            return
        capacity = max(rows, 2 * capacity, 64)
        self._visits = _grown(self._visits, capacity)
        self._first = _grown(self._first, capacity)
        self._last = _grown(self._last, capacity)

    def add_transition(
        self,
        before: SceneGraph,
        skills: Sequence[str],
        after: SceneGraph,
        outcome: Outcome,
        step: int | None = None,
    ) -> TransitionRecord:
        """Record that executing `skills` from `before` led to `after`, with `outcome`.

        Does not count visits (call `add` for that). Returns the stored `TransitionRecord`.

        Raises:
            TypeError: `skills` is a bare string or holds non-strings, or `outcome` is not JSON.
        """
        transition = TransitionRecord(before, _check_skills(skills), after, _check_outcome(outcome), _check_step(step))
        if self._store is not None:
            self._store.insert_transition(transition)
        self._transitions.append(transition)
        return transition

    # --- reading --------------------------------------------------------------------------------

    def retrieve(self, graph: SceneGraph, tau: float, limit: int | None = None) -> list[Retrieved]:
        """Stored graphs G_j with edit_distance(graph, G_j) < tau, nearest first, ties by first visit.

        At most `limit` results when given. Distances equal `ive.scene.edit_distance` exactly.
        """
        if limit is not None and limit < 0:
            raise ValueError(f"limit must be non-negative or None, got {limit}")
        distance = self.distances(graph)
        rows = np.flatnonzero(distance < tau)
        rows = _nearest_first(rows, distance[rows], limit)
        return [self._retrieved(int(row), int(distance[row])) for row in rows]

    def _retrieved(self, row: int, distance: int) -> Retrieved:
        return Retrieved(
            self._index.decode(row), distance, int(self._visits[row]), _step(self._first[row]), _step(self._last[row])
        )

    def distances(self, graph: SceneGraph) -> np.ndarray:
        """Edit distance from `graph` to every stored graph, int32, in order of first visit."""
        encoded = self._index.encode(graph.nodes, graph.edges, grow=False)
        return self._index.distances(encoded, len(graph.nodes))

    def visits(self, graph: SceneGraph) -> int:
        """How many times `graph` was added (0 if never)."""
        row = self._row(graph)
        return 0 if row is None else int(self._visits[row])

    def transitions(self, last: int | None = None) -> list[TransitionRecord]:
        """The transition history, oldest first; only the `last` most recent when given."""
        if last is None:
            return list(self._transitions)
        if last < 0:
            raise ValueError(f"last must be non-negative or None, got {last}")
        return self._transitions[len(self._transitions) - last :] if last else []

    def _row(self, graph: SceneGraph) -> int | None:
        return self._index.find(self._index.encode(graph.nodes, graph.edges, grow=False))

    def __len__(self) -> int:
        return self._index.rows

    def __contains__(self, graph: object) -> bool:
        return isinstance(graph, SceneGraph) and self._row(graph) is not None

    def __iter__(self) -> Iterator[SceneGraph]:
        """Stored graphs in order of first visit."""
        return (self._index.decode(row) for row in range(self._index.rows))

    # --- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the memory file, if any (everything is already committed)."""
        if self._store is not None:
            self._store.close()
            self._store = None

    def __enter__(self) -> Memory:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        where = f" at {self._store.path!r}" if self._store else ""
        return f"<Memory of {len(self)} graphs and {len(self._transitions)} transitions{where}>"


# --- helpers ---------------------------------------------------------------------------------------


def _nearest_first(rows: np.ndarray, distance: np.ndarray, limit: int | None) -> np.ndarray:
    """`rows` (ascending) ordered by distance then row, cut to `limit`."""
    if limit is not None and limit < len(rows):
        if limit == 0:
            return rows[:0]
        composite = distance.astype(np.int64) * (int(rows[-1]) + 1) + rows
        chosen = np.argpartition(composite, limit - 1)[:limit]
        rows, distance = rows[chosen], distance[chosen]
        order = np.argsort(composite[chosen], kind="stable")
        return rows[order]
    return rows[np.argsort(distance, kind="stable")]


def _widen(first_seen: np.int64, last_seen: np.int64, step: int | None) -> tuple[int, int]:
    first, last = int(first_seen), int(last_seen)
    if step is None:
        return first, last
    return (step if first == _NO_STEP else min(first, step)), max(last, step)


def _step(value: np.int64) -> int | None:
    return None if value == _NO_STEP else int(value)


def _grown(array: np.ndarray, capacity: int) -> np.ndarray:
    grown = np.zeros(capacity, array.dtype)
    grown[: len(array)] = array
    return grown


def _check_step(step: int | None) -> int | None:
    if step is None:
        return None
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 0:
        raise ValueError(f"step must be a non-negative int or None, got {step!r}")
    return int(step)


def _check_skills(skills: Sequence[str]) -> tuple[str, ...]:
    if isinstance(skills, str):
        raise TypeError(f"skills must be a sequence of skill strings, not one string: {skills!r}")
    skills = tuple(skills)
    bad = [s for s in skills if not isinstance(s, str)]
    if bad:
        raise TypeError(f"skills must be strings (canonical skill text), got {bad[0]!r}")
    return skills


def _check_outcome(outcome: Outcome) -> Outcome:
    if not isinstance(outcome, str | Mapping):
        raise TypeError(f"outcome must be a string or a JSON-serialisable mapping, got {type(outcome).__name__}")
    try:
        return json.loads(_dumps(outcome))
    except (TypeError, ValueError) as error:
        raise TypeError(f"outcome is not JSON-serialisable: {error}") from None


def _dumps(value: Any) -> str:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"), allow_nan=False)


def _graph_json(graph: SceneGraph) -> str:
    """Canonical, exactly reversible text of a graph (the paper's text format lowercases names on parse)."""
    return _dumps({"nodes": list(graph.nodes), "edges": [list(e) for e in graph.edges]})


def _graph_parts(text: str) -> tuple[list[str], list[Relation]]:
    data = json.loads(text)
    return data["nodes"], [Relation(*edge) for edge in data["edges"]]


def _graph_from_json(text: str, relations: RelationVocabulary) -> SceneGraph:
    nodes, edges = _graph_parts(text)
    return SceneGraph(nodes, edges, relations)


def _transition_from_row(row: tuple[str, str, str, str, int | None], relations: RelationVocabulary) -> TransitionRecord:
    before, skills, after, outcome, step = row
    return TransitionRecord(
        _graph_from_json(before, relations),
        tuple(json.loads(skills)),
        _graph_from_json(after, relations),
        json.loads(outcome),
        step,
    )


# --- the SQLite file -------------------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS graphs (
    id INTEGER PRIMARY KEY,          -- row + 1: order of first visit
    graph TEXT NOT NULL UNIQUE,      -- canonical JSON {"nodes": [...], "edges": [[s, r, o], ...]}
    visits INTEGER NOT NULL,
    first_step INTEGER,
    last_step INTEGER
);
CREATE TABLE IF NOT EXISTS transitions (
    id INTEGER PRIMARY KEY,
    before TEXT NOT NULL,
    skills TEXT NOT NULL,            -- JSON list of skill strings
    after TEXT NOT NULL,
    outcome TEXT NOT NULL,           -- JSON string or object
    step INTEGER
);
"""


class _Store:
    """The memory's SQLite file: autocommit per statement, explicit transactions for batches."""

    def __init__(self, path: str, synchronous: str) -> None:
        if synchronous.upper() not in {"NORMAL", "FULL", "EXTRA"}:
            raise ValueError(f"synchronous must be NORMAL, FULL or EXTRA, got {synchronous!r}")
        self.path = path
        try:
            self._db = sqlite3.connect(path, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={synchronous.upper()}")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as error:
            raise MemoryStoreError(f"{path!r} is not a usable memory file: {error}") from None
        self._check_schema()

    def _check_schema(self) -> None:
        version = self._meta("schema")
        if version is None:
            self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (_SCHEMA_VERSION,))
        elif version != _SCHEMA_VERSION:
            raise MemoryStoreError(f"{self.path!r} has memory schema {version!r}, expected {_SCHEMA_VERSION!r}")

    def _meta(self, key: str) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def vocabulary(self, wanted: RelationVocabulary | None) -> RelationVocabulary:
        """The file's relation vocabulary, recorded on first use; `wanted` must match it."""
        stored = self._meta("relations")
        if stored is None:
            chosen = wanted or DEFAULT_RELATIONS
            record = {"names": list(chosen.names), "symmetric": sorted(chosen.symmetric)}
            self._db.execute("INSERT INTO meta VALUES ('relations', ?)", (_dumps(record),))
            return chosen
        data = json.loads(stored)
        found = RelationVocabulary(tuple(data["names"]), frozenset(data["symmetric"]))
        if wanted is not None and wanted != found:
            raise MemoryStoreError(f"{self.path!r} holds relations {found}, not {wanted}")
        return found

    def graphs(self) -> Iterator[tuple[str, int, int | None, int | None]]:
        return self._db.execute("SELECT graph, visits, first_step, last_step FROM graphs ORDER BY id")

    def transitions(self) -> list[tuple[str, str, str, str, int | None]]:
        return self._db.execute("SELECT before, skills, after, outcome, step FROM transitions ORDER BY id").fetchall()

    def insert_graph(self, row: int, graph: str, visits: int, first: int | None, last: int | None) -> None:
        self._db.execute("INSERT INTO graphs VALUES (?, ?, ?, ?, ?)", (row + 1, graph, visits, first, last))

    def update_graph(self, row: int, visits: int, first: int, last: int) -> None:
        first_or_null = None if first == _NO_STEP else first
        last_or_null = None if last == _NO_STEP else last
        self._db.execute(
            "UPDATE graphs SET visits = ?, first_step = ?, last_step = ? WHERE id = ?",
            (visits, first_or_null, last_or_null, row + 1),
        )

    def insert_transition(self, t: TransitionRecord) -> None:
        self._db.execute(
            "INSERT INTO transitions (before, skills, after, outcome, step) VALUES (?, ?, ?, ?, ?)",
            (_graph_json(t.before), _dumps(list(t.skills)), _graph_json(t.after), _dumps(t.outcome), t.step),
        )

    def batch(self) -> _Batch:
        return _Batch(self._db)

    def close(self) -> None:
        self._db.close()


class _Batch:
    """One SQLite transaction around many writes: all of them or none."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN")

    def __exit__(self, kind: type[BaseException] | None, *rest: object) -> None:
        self._db.execute("COMMIT" if kind is None else "ROLLBACK")
