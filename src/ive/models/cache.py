"""Record / replay of model calls, keyed by the SHA-256 of each request's canonical content, in SQLite.

Recording a GPT-4o run makes it replayable offline and free: in replay mode every request is
answered from the file or fails with a `ReplayMissError` naming it. Nothing here knows about prompts.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Literal

from .base import ChatModel, ChatRequest, Completion, ModelError, Usage, accepts_grammar

CacheMode = Literal["off", "record", "replay"]

CACHE_FILENAME = "model_cache.sqlite"
"""The cache's file name inside a run directory (``replay:DIR`` looks for it there)."""

KEY_VERSION = 1
"""Bumped whenever the canonical form changes, so old recordings miss instead of lying."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS completions (
    key TEXT NOT NULL,
    occurrence INTEGER NOT NULL,
    model_name TEXT NOT NULL,
    module TEXT NOT NULL,
    request_json TEXT NOT NULL,
    text TEXT NOT NULL,
    model TEXT NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    latency_s REAL NOT NULL,
    cost_usd REAL,
    finish_reason TEXT NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (key, occurrence)
);
"""

_LOOKUP = (
    "SELECT occurrence, text, model, prompt_tokens, completion_tokens, latency_s, cost_usd, finish_reason "
    "FROM completions WHERE key = ? ORDER BY occurrence"
)


class ReplayMissError(ModelError):
    """A replayed request that was never recorded; the message names it (module, key, first words)."""

    def __init__(self, message: str, key: str, module: str) -> None:
        super().__init__(message)
        self.key = key
        self.module = module


def canonical_request(request: ChatRequest, model_name: str) -> dict:
    """What a cache key covers: the model, every message (images by SHA-256), sampling, grammar.

    ``module`` is left out: it names the caller for accounting and does not change the answer.
    """
    return {
        "v": KEY_VERSION,
        "model": model_name,
        "messages": [
            {
                "role": message.role,
                "text": message.text,
                "images": [{"sha256": image.sha256, "label": image.label} for image in message.images],
            }
            for message in request.messages
        ],
        "temperature": float(request.temperature),
        "max_tokens": int(request.max_tokens),
        "grammar": request.grammar,
    }


def _canonical_json(value: dict) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def request_key(request: ChatRequest, model_name: str) -> str:
    """Hex SHA-256 of the canonical JSON of `request` as sent to `model_name`; stable across runs."""
    return _key_of(_canonical_json(canonical_request(request, model_name)))


def _key_of(canonical_json: str) -> str:
    return hashlib.sha256(canonical_json.encode("utf-8")).hexdigest()


def describe_request(request: ChatRequest, key: str | None = None, words: int = 12) -> str:
    """A short human name for a request: its module, key prefix and the last user message's first words."""
    last_user = next((m.text for m in reversed(request.messages) if m.role == "user"), "")
    opening = " ".join(last_user.split()[:words])
    parts = [f"module {request.module or '?'}"]
    if key:
        parts.append(f"key {key[:12]}")
    parts.append(f"user message {opening!r}")
    return ", ".join(parts)


FILE_SUFFIXES = (".sqlite", ".sqlite3", ".db")
"""A cache path with one of these suffixes is the file itself; any other path is a directory."""


def resolve_cache_path(path: str | Path) -> Path:
    """The cache file for `path`: `path` itself when it is a file (or ends in `FILE_SUFFIXES`),
    else `CACHE_FILENAME` inside the directory `path` (a run directory, which may not exist yet)."""
    path = Path(path)
    if path.is_file() or (not path.is_dir() and path.suffix.lower() in FILE_SUFFIXES):
        return path
    return path / CACHE_FILENAME


class CachedChatModel:
    """A backend wrapped in a record / replay cache.

    Modes:
        ``off``: every request goes to `inner`; nothing is read or written.
        ``record``: every request goes to `inner` and its completion is added to the file, after
            any earlier recording of the same request (so a resumed run appends, losing nothing).
        ``replay``: every request is answered from the file (`inner` may be None and is never
            called); a request never recorded raises `ReplayMissError`.

    A request asked several times (identical prompts at temperature > 0, or a run recorded in
    resumed parts) is stored once per occurrence, and replayed in the order recorded; asked more
    often than recorded, it replays its last recording. Replayed completions carry ``cached=True``
    and the recorded usage, latency and cost.

    The key uses the model's name: ``model_name`` (default ``inner.name``); in replay without
    `inner`, the model names found in the file are tried in the order they were recorded.

    A resumed run calls `resume_after` with the number of answered calls its run store holds, so the
    recording stays exactly the calls the run used (record) and each request asked again replays
    the occurrence an uninterrupted replay would (replay).
    """

    def __init__(
        self,
        inner: ChatModel | None,
        path: str | Path,
        mode: CacheMode = "record",
        model_name: str | None = None,
    ) -> None:
        if mode not in ("off", "record", "replay"):
            raise ValueError(f"cache mode must be 'off', 'record' or 'replay', got {mode!r}")
        if inner is None and mode != "replay":
            raise ValueError(f"cache mode {mode!r} needs a model to call; only 'replay' works without one")
        self.inner = inner
        self.mode: CacheMode = mode
        self.path = resolve_cache_path(path)
        self._model_name = model_name or (inner.name if inner is not None else None)
        self._seen: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None
        self._replay_models: list[str] | None = None
        if mode == "replay":
            self._db = _open_for_replay(self.path)
        elif mode == "record":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False)
            self._db.executescript(_SCHEMA)

    @property
    def name(self) -> str:
        if self._model_name:
            return self._model_name
        names = self.recorded_models()
        return names[0] if len(names) == 1 else "replay:" + str(self.path)

    @property
    def accepts_grammar(self) -> bool:
        """The wrapped backend's answer; in replay without one, whether the recording used grammars
        (so a run rebuilt for replay makes the same requests it recorded)."""
        if self.inner is not None:
            return accepts_grammar(self.inner)
        if self._db is None:
            return False
        with self._lock:
            row = self._db.execute(
                "SELECT 1 FROM completions WHERE json_extract(request_json, '$.grammar') IS NOT NULL LIMIT 1"
            ).fetchone()
        return row is not None

    def recorded_models(self) -> list[str]:
        """The model names found in the file, in the order first recorded (read once in replay,
        where the file is opened read-only and so never changes)."""
        if self._db is None:
            return []
        if self._replay_models is not None:
            return list(self._replay_models)
        with self._lock:
            rows = self._db.execute(
                "SELECT model_name FROM completions GROUP BY model_name ORDER BY MIN(rowid)"
            ).fetchall()
        names = [row[0] for row in rows]
        if self.mode == "replay":
            self._replay_models = names
        return list(names)

    def __len__(self) -> int:
        if self._db is None:
            return 0
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM completions").fetchone()[0]

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self) -> CachedChatModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"CachedChatModel({self.inner!r}, {str(self.path)!r}, mode={self.mode!r})"

    def resume_after(self, answered: int) -> int:
        """Continue a run whose store holds its first `answered` answered calls (in order), made through
        this cache; returns how many recordings that dropped (record) or counted as replayed (replay).

        Record: the recordings after the first `answered` (in the order recorded) are dropped: they were
        made after the run's last stored interaction (its process was killed mid-cycle), the resumed run
        makes those requests again, and a replay must find the answers the run went on with. Replay:
        the first `answered` recordings count as replayed already (a faithful replay consumed them in
        the order recorded), so a request the resumed replay asks again gets its next occurrence.
        """
        if answered < 0:
            raise ValueError(f"answered must be >= 0, got {answered}")
        if self.mode == "off":
            return 0
        with self._lock:
            db = self._connection()
            keys = [row[0] for row in db.execute("SELECT key FROM completions ORDER BY rowid LIMIT ?", (answered,))]
            if self.mode == "replay":
                self._seen = Counter(keys)
                return len(keys)
            last = db.execute(
                "SELECT rowid FROM completions ORDER BY rowid LIMIT 1 OFFSET ?", (max(answered - 1, 0),)
            ).fetchone()
            if answered == 0:
                dropped = db.execute("DELETE FROM completions").rowcount
            elif last is None:
                dropped = 0
            else:
                dropped = db.execute("DELETE FROM completions WHERE rowid > ?", (last[0],)).rowcount
            db.commit()
        return dropped

    def complete(self, request: ChatRequest) -> Completion:
        if self.mode == "off":
            return self._inner().complete(request)
        if self.mode == "replay":
            return self._replay(request)
        return self._record(request)

    def _inner(self) -> ChatModel:
        assert self.inner is not None
        return self.inner

    def _connection(self) -> sqlite3.Connection:
        if self._db is None:
            raise ModelError(f"the model cache {self.path} is closed")
        return self._db

    def _occurrence(self, key: str) -> int:
        with self._lock:
            occurrence = self._seen[key]
            self._seen[key] += 1
        return occurrence

    def _record(self, request: ChatRequest) -> Completion:
        model_name = self._model_name or self._inner().name
        request_json = _canonical_json(canonical_request(request, model_name))
        key = _key_of(request_json)
        completion = self._inner().complete(request)
        with self._lock:
            db = self._connection()
            (occurrence,) = db.execute(
                "SELECT COALESCE(MAX(occurrence) + 1, 0) FROM completions WHERE key = ?", (key,)
            ).fetchone()
            row = (
                key, occurrence, model_name, request.module, request_json,
                completion.text, completion.model, completion.usage.prompt_tokens, completion.usage.completion_tokens,
                completion.latency_s, completion.cost_usd, completion.finish_reason, time.time(),
            )  # fmt: skip
            db.execute("INSERT INTO completions VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)", row)
            db.commit()
        return completion

    def _replay(self, request: ChatRequest) -> Completion:
        names = [self._model_name] if self._model_name else self.recorded_models()
        first_key = None
        for model_name in names:
            key = request_key(request, model_name)
            completion = self._lookup(key)
            if completion is not None:
                return completion
            first_key = first_key or key
        key = first_key or request_key(request, "")
        raise ReplayMissError(
            f"replay miss: no recorded completion in {self.path} for {describe_request(request, key)} "
            f"(models tried: {names or 'none recorded'}); the prompt, images or sampling settings differ "
            "from the recording, or it was never made",
            key=key,
            module=request.module,
        )

    def _lookup(self, key: str) -> Completion | None:
        with self._lock:
            rows = self._connection().execute(_LOOKUP, (key,)).fetchall()
        if not rows:
            return None
        occurrence = self._occurrence(key)
        row = rows[min(occurrence, len(rows) - 1)]
        return Completion(
            text=row[1],
            model=row[2],
            usage=Usage(prompt_tokens=row[3], completion_tokens=row[4]),
            latency_s=row[5],
            cost_usd=row[6],
            cached=True,
            finish_reason=row[7],
        )


def _open_for_replay(path: Path) -> sqlite3.Connection:
    """The recording at `path`, read-only (a replay never changes it); a clear error if there is none."""
    if not path.is_file():
        raise ModelError(f"no recorded model calls to replay at {path}: record a run first (cache mode 'record')")
    db = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, check_same_thread=False)
    try:
        db.execute("SELECT key, occurrence, text FROM completions LIMIT 1").fetchall()
    except sqlite3.DatabaseError as error:
        db.close()
        raise ModelError(f"{path} is not a model-call recording ({error})") from error
    return db
