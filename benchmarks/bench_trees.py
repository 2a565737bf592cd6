"""The offline loop's speed at two commits, measured in the same run: `bench_explore.py` alternately under each
tree (A B A B ...), so both see the same machine and the same load, then the median seconds per interaction of
each and their ratio. This is how a change shows it does not slow the loop.

    git worktree add /tmp/before d6cf93a
    python benchmarks/bench_trees.py /tmp/before . --rounds 3 --steps 100 --methods ive,random

Each tree runs its own `src` (through PYTHONPATH) and its own copy of `benchmarks/bench_explore.py`.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("before", type=Path, help="a checkout of the baseline commit")
    parser.add_argument("after", type=Path, help="a checkout of the commit to measure")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each tree, alternated")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--methods", default="ive,random")
    return parser.parse_args()


def run_tree(tree: Path, args: argparse.Namespace, scratch: Path) -> dict[str, float]:
    """One bench_explore run (seed 0, one process) under `tree`: median seconds per interaction by method."""
    out = scratch / "result.json"
    env = {**os.environ, "PYTHONPATH": str(tree.resolve() / "src")}
    command = [sys.executable, str(tree / "benchmarks" / "bench_explore.py"), "--steps", str(args.steps)]
    command += ["--seeds", "1", "--methods", args.methods, "--workers", "1", "--json", str(out)]
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, cwd=scratch)
    results = json.loads(out.read_text())
    by_method: dict[str, list[float]] = {}
    for r in results:
        if "error" in r:
            raise SystemExit(f"{tree}: the {r['method']} run failed: {r['error']}")
        by_method.setdefault(r["method"], []).append(r["s_per_interaction"])
    return {method: statistics.median(values) for method, values in by_method.items()}


def main() -> None:
    args = parse_args()
    trees = {"before": args.before, "after": args.after}
    seconds: dict[str, dict[str, list[float]]] = {name: {} for name in trees}
    with tempfile.TemporaryDirectory() as scratch:
        for round_ in range(args.rounds):
            for name, tree in trees.items():
                for method, value in run_tree(tree, args, Path(scratch)).items():
                    seconds[name].setdefault(method, []).append(value)
                print(f"round {round_ + 1}/{args.rounds} {name}: done", file=sys.stderr, flush=True)
    header = f"{'method':<10} {'before s/inter.':>16} {'after s/inter.':>15} {'after/before':>13}"
    print(f"{header}  (medians of {args.rounds} runs each)")
    for method in seconds["before"]:
        before, after = statistics.median(seconds["before"][method]), statistics.median(seconds["after"][method])
        print(f"{method:<10} {before:>16.4f} {after:>15.4f} {after / before:>13.3f}")
        print(f"{'':<10} runs: before {[round(v, 4) for v in seconds['before'][method]]}, "
              f"after {[round(v, 4) for v in seconds['after'][method]]}")  # fmt: skip


if __name__ == "__main__":
    main()
