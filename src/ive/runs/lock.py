"""One process per run directory: an exclusive lock on ``DIR/run.lock``, held while a run is written.

`RunLock(out)` takes an exclusive, non-blocking `fcntl.flock` on the lock file and writes who holds it
(pid, host, command, since when); a second process asking for the same directory gets a
`RunLockedError` naming the first. The kernel releases the lock when its holder exits, however it
exits (kill -9 included), so a killed run never leaves its directory locked. Where `fcntl` does not
exist (Windows) the lock is not taken. This module knows nothing of what a run holds.
"""

from __future__ import annotations

import json
import os
import socket
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .store import RunStoreError

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows)
    fcntl = None  # type: ignore[assignment]

LOCK_FILE = "run.lock"


class RunLockedError(RunStoreError):
    """Another process holds the run directory; the message names it."""


class RunLock:
    """The exclusive lock on a run directory (which must exist), as a context manager.

    Raises:
        RunLockedError: when another process holds it.
        RunStoreError: when the lock file cannot be created (the directory is not writable).
    """

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / LOCK_FILE
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise RunStoreError(f"cannot lock the run directory {self.path.parent}: {error.strerror}") from None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_holder(fd)
                os.close(fd)
                raise RunLockedError(
                    f"{self.path.parent} is in use by another process ({_describe(holder)}): wait for it to end, "
                    "or stop it, before running or resuming this run"
                ) from None
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(_me()).encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        os.ftruncate(self._fd, 0)
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _me() -> dict[str, Any]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
        "since": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        record = json.loads(os.read(fd, 4096) or b"{}")
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def _describe(holder: dict[str, Any]) -> str:
    if not holder.get("pid"):
        return "it has not said who it is yet"
    parts = [f"pid {holder['pid']}"]
    if holder.get("host") and holder["host"] != socket.gethostname():
        parts[0] += f" on {holder['host']}"
    if holder.get("command"):
        parts.append(f"`{holder['command']}`")
    if holder.get("since"):
        parts.append(f"since {holder['since']}")
    return ", ".join(parts)
