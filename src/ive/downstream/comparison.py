"""Downstream learning over a whole comparison: the protocol (`ive.downstream.protocol`) on every finished run of
`ive compare`, so the paper's Tables 1 and 2 sit beside the exploration table and in its report.

`compare_downstream(comparison_dir)` is what ``ive compare --downstream`` and ``ive downstream compare`` call;
it writes ``COMPARISON/downstream/`` (resumable). Knows nothing of how the runs explored.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from .config import DownstreamError
from .progress import OnStage, silent

if TYPE_CHECKING:  # the protocol imports the learners; this module is imported without them
    from .protocol import ProtocolConfig, ProtocolResult


def compare_downstream(
    comparison: Path,
    out: Path | None = None,
    tasks: Sequence[str] = ("wm", "bc"),
    config: ProtocolConfig | None = None,
    on_progress: OnStage = silent,
) -> ProtocolResult:
    """The protocol on the finished runs of the comparison in `comparison` (a `ProtocolConfig`, default sizes);
    DownstreamError when the directory is not a comparison or holds no finished run."""
    from .protocol import ProtocolConfig, run_protocol

    comparison = Path(comparison)
    if not (comparison / "comparison.json").is_file():
        raise DownstreamError(f"no comparison.json in {comparison}: is it a directory written by `ive compare`?")
    chosen = replace(config or ProtocolConfig(), methods=(), tasks=tuple(tasks))
    return run_protocol(chosen, Path(out) if out else comparison / "downstream", comparison=comparison,
                        on_progress=on_progress)  # fmt: skip
