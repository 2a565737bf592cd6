"""Downstream learning over a whole comparison: every run of `ive compare` trains a world model and a policy,
and the methods are tabulated as the paper's Tables 1 and 2 (mean +- sd over seeds).

`compare_downstream(comparison_dir)` is what ``ive compare --downstream`` calls after the runs exist; it
writes ``OUT/downstream/{wm,bc}/`` (each resumable) and ``OUT/downstream/table.md``. Knows nothing of how
the runs explored.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ive.runs.recorder import STORE_FILE

from .bc_config import BCConfig
from .config import DownstreamError, WMConfig, require
from .progress import OnStage, silent
from .report import summary_table

TABLE_FILE = "table.md"
SUMMARY_FILE = "downstream.json"


@dataclass(frozen=True)
class DownstreamComparison:
    """What `compare_downstream` wrote: the per-run rows of each task, the methods' table and where it all is."""

    out: Path
    methods: tuple[str, ...]
    wm_rows: tuple[dict[str, Any], ...]
    bc_rows: tuple[dict[str, Any], ...]
    table: Path
    files: tuple[Path, ...]


def compare_downstream(
    comparison: Path,
    out: Path | None = None,
    tasks: Sequence[str] = ("wm", "bc"),
    wm: WMConfig | None = None,
    bc: BCConfig | None = None,
    on_progress: OnStage = silent,
) -> DownstreamComparison:
    """Train and test the downstream models on every finished run of the comparison in `comparison`.

    Each explorer run gets the same budget (the smallest run's executed transitions unless the configs set
    one). Rerunning resumes. DownstreamError when the directory is not a comparison or holds no finished run.
    """
    from ive.compare import CompareError, load_comparison

    try:
        record = load_comparison(Path(comparison))
    except CompareError as error:
        raise DownstreamError(str(error)) from None
    runs = [(m, s, d) for m, s, d in record.run_dirs() if (d / STORE_FILE).is_file() and (d / "metrics.json").is_file()]
    if not runs:
        raise DownstreamError(f"{comparison} holds no finished run to learn from")
    return run_downstream(runs, Path(out) if out else Path(comparison) / "downstream", tasks, wm, bc, on_progress)


def run_downstream(
    runs: Sequence[tuple[str, int, Path]],
    out: Path,
    tasks: Sequence[str] = ("wm", "bc"),
    wm: WMConfig | None = None,
    bc: BCConfig | None = None,
    on_progress: OnStage = silent,
    methods: Sequence[str] | None = None,
) -> DownstreamComparison:
    """The world models and policies of `runs` ((method, seed, run dir) each) into `out/wm` and `out/bc`."""
    unknown = set(tasks) - {"wm", "bc"}
    if unknown or not tasks:
        raise DownstreamError(f"downstream tasks are 'wm' and 'bc'; got {list(tasks)}")
    require()  # before importing torch: a missing extra is named with its install command
    dirs = [d for _, _, d in runs]
    order = list(methods) if methods else list(dict.fromkeys(m for m, _, _ in runs))
    files: list[Path] = []
    wm_rows: tuple[dict[str, Any], ...] = ()
    bc_rows: tuple[dict[str, Any], ...] = ()
    if "wm" in tasks:
        from .wm import train_world_models

        result = train_world_models(dirs, out / "wm", wm, on_progress)
        wm_rows = _named(result.rows, runs)
        files += [result.table, result.figure]
    if "bc" in tasks:
        from .bc import train_policies

        policies = train_policies(dirs, out / "bc", bc, on_progress)
        bc_rows = _named(policies.rows, runs)
        files += [policies.table, policies.figure]
    table = out / TABLE_FILE
    table.write_text(summary_table(wm_rows, bc_rows, order))
    summary = out / SUMMARY_FILE
    summary.write_text(json.dumps({"methods": order, "wm": list(wm_rows), "bc": list(bc_rows)}, indent=2) + "\n")
    return DownstreamComparison(out, tuple(order), wm_rows, bc_rows, table, (table, summary, *files))


def _named(rows: Sequence[dict[str, Any]], runs: Sequence[tuple[str, int, Path]]) -> tuple[dict[str, Any], ...]:
    """Rows with the comparison's method name (``ive@gpt-4o``, ...) rather than the one the config reads as."""
    names = {str(Path(d).resolve()): m for m, _, d in runs}
    return tuple({**row, "method": names.get(str(Path(row["run"]).resolve()), row["method"])} for row in rows)
