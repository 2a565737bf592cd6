"""What the benchmarks that run whole explorations share: their command line and the process pool.

`bench_explore.py` and `bench_rl.py` import it as a sibling module (run them from any directory;
Python puts the script's own folder on the path).
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable, Collection
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

Job = tuple[str, int, int, str]
"""(method, seed, interactions, root directory for the run)."""


def parse_run_args(doc: str | None, methods: Collection[str]) -> argparse.Namespace:
    """--steps, --seeds, --first-seed, --methods (checked against `methods`; `args.methods` becomes a list),
    --workers, --json."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed + seeds - 1")
    parser.add_argument("--methods", default=",".join(methods))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the per-run results here")
    args = parser.parse_args()
    args.methods = args.methods.split(",")
    unknown = [m for m in args.methods if m not in methods]
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {list(methods)}")
    return args


def run_pairs(run_one: Callable[[Job], dict], args: argparse.Namespace) -> list[dict]:
    """`run_one` for every (method, seed) pair in `args`, in a pool of `args.workers` processes, in a temporary root."""
    with tempfile.TemporaryDirectory() as root:
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        jobs = [(m, s, args.steps, root) for m in args.methods for s in seeds]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            return list(pool.map(run_one, jobs))
