"""Runs: configuration, the SQLite run store, the recorder every method records through, and a run's metrics.

This package knows nothing of agents, tools or simulators: it records a `ive.world.GroundTruth`
world and reads back what it recorded. Building and running a method is `ive.methods`' business
(`ive.methods.explore`, `ive.methods.resume`).
"""

from .config import AgentConfig, ConfigError, ExploreConfig, WorldConfig, register_agent_config
from .recorder import CONFIG_FILE, STORE_FILE, OnProgress, Progress, Recorder, episode_seed
from .store import RunStore, RunStoreError
from .summary import METRICS_FILE, read_metrics

__all__ = [
    "CONFIG_FILE",
    "METRICS_FILE",
    "STORE_FILE",
    "AgentConfig",
    "ConfigError",
    "ExploreConfig",
    "OnProgress",
    "Progress",
    "Recorder",
    "RunStore",
    "RunStoreError",
    "WorldConfig",
    "episode_seed",
    "read_metrics",
    "register_agent_config",
]
