"""Exploration quality and loop speed of the offline default against its ablations and the random tool selector.

Runs every (method, seed) pair as a real `ive explore` run (no frames) on the vima5 preset and prints unique
evaluation scene graphs, state entropy, new unique graphs per interaction, seconds per interaction, and
where the loop's time goes. The paper (Figure 6) reports IVE about 2.8x the random tool selector.

    python benchmarks/bench_explore.py                 # 400 interactions, 3 seeds, all methods
    python benchmarks/bench_explore.py --steps 100 --seeds 1 --methods ive,random
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from ive.runs.config import ExploreConfig
from ive.runs.explore import explore

METHODS = {
    "ive": {},
    "random": {"agent": "random"},
    "no-memory": {"use_memory": False},
    "no-verifier": {"use_verifier": False},
    "rule": {"explorer": "rule"},
}


def run_one(job: tuple[str, int, int, str]) -> dict:
    method, seed, steps, root = job
    config = ExploreConfig(steps=steps, seed=seed, save_frames=False, **METHODS[method])
    start = time.perf_counter()
    try:
        result = explore(config, Path(root) / f"{method}-{seed}")
    except Exception as error:  # one broken run must not hide the others' figures
        return {"method": method, "seed": seed, "error": f"{type(error).__name__}: {error}"}
    m = result.metrics
    return {
        "method": method,
        "seed": seed,
        "unique": m["unique_scene_graphs"],
        "entropy": m["state_entropy"],
        "per_interaction": m["new_unique_per_interaction"],
        "failures": m["failures"],
        "seconds": time.perf_counter() - start,
        "s_per_interaction": m["seconds_per_interaction"],
        "phases": m["seconds_by_phase"],
        "interactions": m["interactions"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, help="also write the per-run results here")
    args = parser.parse_args()
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {list(METHODS)}")
    with tempfile.TemporaryDirectory() as root:
        jobs = [(m, s, args.steps, root) for m in methods for s in range(args.seeds)]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            results = list(pool.map(run_one, jobs))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    for failed in (r for r in results if "error" in r):
        print(f"FAILED {failed['method']} seed {failed['seed']}: {failed['error']}")
    results = [r for r in results if "error" not in r]
    print(f"vima5, {args.steps} interactions, seeds 0..{args.seeds - 1}, {args.workers} worker processes")
    print(f"{'method':<12} {'unique':>14} {'entropy':>13} {'new/inter.':>10} {'fail':>6} {'s/inter.':>9}  x random")
    by_method = {m: runs for m in methods if (runs := [r for r in results if r["method"] == m])}
    random_unique = statistics.mean(r["unique"] for r in by_method["random"]) if "random" in by_method else None
    for method, runs in by_method.items():
        unique = [r["unique"] for r in runs]
        entropy = [r["entropy"] for r in runs]
        ratio = f"{statistics.mean(unique) / random_unique:.2f}" if random_unique else "-"
        print(
            f"{method:<12} {_mean_sd(unique, 1):>14} {_mean_sd(entropy, 2):>13} "
            f"{statistics.mean(r['per_interaction'] for r in runs):>10.2f} "
            f"{statistics.mean(r['failures'] for r in runs):>6.1f} "
            f"{statistics.median(r['s_per_interaction'] for r in runs):>9.3f}  {ratio}"
        )
    print("\nwhere the time goes (median seconds per interaction by phase; 'record' = store, oracle, frames):")
    for method, runs in by_method.items():
        phases = sorted({p for r in runs for p in r["phases"]})
        parts = []
        for phase in phases:
            seconds = statistics.median(r["phases"].get(phase, 0) / r["interactions"] for r in runs)
            parts.append(f"{phase} {seconds:.3f}")
        record = statistics.median(r["s_per_interaction"] - sum(r["phases"].values()) / r["interactions"] for r in runs)
        print(f"  {method:<12} " + ", ".join(parts) + f", record {record:.3f}")


def _mean_sd(values: list[float], digits: int) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.{digits}f} ± {sd:.{digits}f}"


if __name__ == "__main__":
    main()
