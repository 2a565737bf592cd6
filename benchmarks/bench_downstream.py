"""The downstream protocol (the paper's Tables 1 and 2) on this machine, with its cost: every explorer run, test set,
model and table of `ive downstream run`, then the wall time, the CPU time of this process and all its children
(the explorer runs' and the jobs' worker processes), and where it went by stage and by kind of job.

    python benchmarks/bench_downstream.py --out bench-downstream                 # the full protocol, defaults
    python benchmarks/bench_downstream.py --out /tmp/ds --tiny                   # every path, in minutes
    python benchmarks/bench_downstream.py --out /tmp/ds --comparison cmp/        # on an existing comparison

Rerunning with the same --out resumes it (finished runs and jobs are read back, so the cost printed then is
only what the rerun did; the first complete run's figures are the ones to record). Needs the extras `learn`
and `rl`.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

from ive.downstream import DownstreamError, StageProgress
from ive.downstream.protocol import ProtocolConfig, run_protocol


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--tiny", action="store_true", help="the CI sizes of everything")
    parser.add_argument("--methods", help="comma-separated explorers (default: the protocol's five)")
    parser.add_argument("--seeds", type=int)
    parser.add_argument("--train-seeds", type=int)
    parser.add_argument("--workers", type=int)
    parser.add_argument("--tasks", help="wm, bc or wm,bc")
    parser.add_argument("--learners", help="policies, some of spatial,diffusion,retrieval (default: all)")
    parser.add_argument("--report-only", action="store_true", help="train nothing: the tables of the finished jobs")
    parser.add_argument("--comparison", type=Path, help="use this comparison's runs instead of making them")
    parser.add_argument("--runs", type=Path, nargs="*", default=[], help="more run directories")
    return parser.parse_args()


class Reporter:
    """Prints each stage's start, every tenth of it, and its end, with the time since the benchmark began."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.last: dict[str, int] = {}

    def __call__(self, p: StageProgress) -> None:
        tenth = max(1, p.total // 10)
        mark = -1 if p.done >= p.total else p.done // tenth
        if self.last.get(p.stage) == mark:
            return
        self.last[p.stage] = mark
        elapsed = time.perf_counter() - self.start
        print(f"[{elapsed:7.0f} s] {p.stage}: {p.done}/{p.total} {p.unit}", file=sys.stderr, flush=True)


def cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    args = parse_args()
    config = ProtocolConfig.tiny() if args.tiny else ProtocolConfig()
    changes = {
        "methods": tuple(args.methods.split(",")) if args.methods is not None else None, "seeds": args.seeds,
        "train_seeds": args.train_seeds, "workers": args.workers,
        "tasks": tuple(args.tasks.split(",")) if args.tasks else None,
    }  # fmt: skip
    if args.comparison:
        changes["methods"] = ()
    if args.learners:
        changes["bc"] = replace(config.bc, learners=tuple(args.learners.split(",")))
    config = replace(config, **{k: v for k, v in changes.items() if v is not None})
    clock, cpu = time.perf_counter(), cpu_seconds()
    try:
        result = run_protocol(config, args.out, args.runs, args.comparison, Reporter(), report_only=args.report_only)
    except DownstreamError as error:  # unusable input (another protocol in --out, no runs): one line, exit 2
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    wall, used = time.perf_counter() - clock, cpu_seconds() - cpu
    print((result.out / "downstream.md").read_text())
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items())
    print(f"wall {wall:.0f} s ({wall / 3600:.2f} h); CPU {used:.0f} s ({used / 3600:.2f} CPU h), this process and its")
    print(f"children; stages (wall): {stages}; jobs: {len(result.results)}, failed: {len(result.failed)}")
    if args.report_only:
        return
    record = {"wall_seconds": wall, "cpu_seconds": used, "stages": result.seconds, "failed": result.failed}
    (result.out / "cost.json").write_text(json.dumps(record, indent=2) + "\n")
    if result.failed:
        raise SystemExit(f"{len(result.failed)} jobs failed: {sorted(result.failed)}")


if __name__ == "__main__":
    main()
