"""Runs: configuration, the SQLite run store, `explore` / `resume`, and a run's metrics and plots."""

from .config import ConfigError, ExploreConfig
from .explore import ExploreResult, Progress, RunError, explore, resume
from .store import RunStore, RunStoreError

__all__ = [
    "ConfigError",
    "ExploreConfig",
    "ExploreResult",
    "Progress",
    "RunError",
    "RunStore",
    "RunStoreError",
    "explore",
    "resume",
]
