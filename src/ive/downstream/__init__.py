"""Downstream learning on explorers' experience (the paper's Tables 1 and 2), and a LeRobot v3.0 export.

- `export_lerobot(run_dir, out)`: a run as a LeRobot v3.0 dataset (`ive export RUN_DIR --format lerobot`).
- `train_world_models(run_dirs, out, WMConfig())`: a DINO-WM-style world model per explorer, equal data
  budgets, tested on one neutral held-out set (`ive downstream wm`).
- `run_protocol(ProtocolConfig(), out)`: the whole protocol (the paper's Tables 1 and 2): explorer runs,
  test sets fixed first, a world model and the policies per run, budget and training seed, every baseline
  (`ive downstream run`; `ive downstream wm | bc` on given runs).
- `compare_downstream(comparison_dir)`: the protocol over every run of an `ive compare` directory
  (`ive compare --downstream`).
- `load_run`, `neutral_set`, `reserved_seed`: the data layer (transitions, frames, neutral seeds).

Importing this package imports no torch: the training modules load it when called, and say what to install
(`pip install 'ive[learn]'`) when it is missing. Layers: above `ive.methods` and `ive.compare`.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from .bc_config import BCConfig
from .config import DownstreamError, EncoderConfig, WMConfig, reserved_seed
from .progress import OnStage, StageProgress

_LAZY = {
    "export_lerobot": "export",
    "ExportResult": "export",
    "load_run": "data",
    "neutral_set": "data",
    "ExplorerRun": "data",
    "Transition": "data",
    "train_world_models": "wm",
    "WMResult": "wm",
    "compare_downstream": "comparison",
    "run_protocol": "protocol",
    "ProtocolConfig": "protocol",
    "ProtocolResult": "protocol",
}

__all__ = [
    "BCConfig",
    "DownstreamError",
    "EncoderConfig",
    "OnStage",
    "StageProgress",
    "WMConfig",
    "reserved_seed",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
