"""`ive compare`: many methods x seeds, each its own run directory, then the paper's table and figures.

Every (method, seed) pair is one job that writes only its own run directory, `OUT/<method>/seed<k>/`,
so jobs run in any order, in a local process pool or as Ray tasks, and a comparison is resumed by
running it again: complete runs are skipped, interrupted ones continued. The aggregate is the
paper's Figure 4/6 and ablation numbers from those runs: a table (Markdown and CSV) of the
Appendix A metrics, mean and spread over seeds, ratios to the random tool selector and the RL
baselines, the cost of each model backend, growth curves and bars. This package names, schedules and
aggregates runs; how a run explores is `ive.runs.explore`'s business, and HTML is `ive.report`'s.

One module per concern: `jobs` (method names, seeds, one job and how it runs), `executors` (the
process pool and Ray), `aggregate` (the numbers over seeds), `tables` (Markdown and CSV), `figures`
(curves and bars) and `run` (`compare()`, which wires them). Importing this package does not import
matplotlib: `PALETTE`, `method_colours` and `plot_comparison` load `ive.compare.figures` on first use.
"""

from __future__ import annotations

from typing import Any

from .aggregate import (
    COMPARISON_FILE,
    COSTS,
    METRICS,
    Comparison,
    ComparisonResult,
    MethodSummary,
    Stat,
    load_comparison,
    load_run_metrics,
    references_of,
    summarize_comparison,
    summarize_metrics,
    summarize_runs,
)
from .jobs import (
    FAILED,
    GIVEN,
    LIMIT_OPTIONS,
    PENDING,
    RAN,
    RANDOM_METHOD,
    RESUMED,
    RL_METHODS,
    RUNNING,
    SKIPPED,
    STOPPED,
    TOKEN_FILE,
    CompareError,
    Job,
    JobResult,
    JobUpdate,
    OnJobUpdate,
    given_run,
    method_agent,
    method_dirname,
    parse_methods,
    parse_seeds,
    plan_jobs,
    receive_archive,
    run_job,
    run_state,
)
from .run import compare
from .tables import (
    cost_cell,
    format_cost,
    format_ratio,
    format_stat,
    markdown_table,
    metric_cell,
    ratio_cell,
    table_rows,
    write_tables,
)

__all__ = [
    "GIVEN",
    "given_run",
    "COMPARISON_FILE",
    "COSTS",
    "FAILED",
    "LIMIT_OPTIONS",
    "METRICS",
    "PALETTE",
    "PENDING",
    "RAN",
    "RANDOM_METHOD",
    "RESUMED",
    "RL_METHODS",
    "RUNNING",
    "SKIPPED",
    "STOPPED",
    "TOKEN_FILE",
    "CompareError",
    "Comparison",
    "ComparisonResult",
    "Job",
    "JobResult",
    "JobUpdate",
    "MethodSummary",
    "OnJobUpdate",
    "Stat",
    "compare",
    "cost_cell",
    "format_cost",
    "format_ratio",
    "format_stat",
    "load_comparison",
    "load_run_metrics",
    "markdown_table",
    "method_colours",
    "method_dirname",
    "method_agent",
    "metric_cell",
    "parse_methods",
    "parse_seeds",
    "plan_jobs",
    "plot_comparison",
    "ratio_cell",
    "receive_archive",
    "references_of",
    "run_job",
    "run_state",
    "summarize_comparison",
    "summarize_metrics",
    "summarize_runs",
    "table_rows",
    "write_tables",
]

_FIGURES = ("PALETTE", "method_colours", "plot_comparison")


def __getattr__(name: str) -> Any:
    """`PALETTE`, `method_colours` and `plot_comparison` import matplotlib, so they are loaded on first use."""
    if name in _FIGURES:
        from . import figures

        return getattr(figures, name)
    raise AttributeError(f"module 'ive.compare' has no attribute {name!r}")
