"""Exploration quality and loop speed of the offline default against its ablations and the random tool selector.

Runs every (method, seed) pair as a real `ive explore` run (no frames) on the vima5 preset and prints unique
evaluation scene graphs, state entropy, new unique graphs per interaction, seconds per interaction, and
where the loop's time goes; then the unique graphs of every method under every evaluation oracle
(`ive.methods.evaluate`, the run's logged states evaluated again), with the share of random's wasted
interactions each method turned into new graphs ("headroom taken"). The paper (Figure 6) reports IVE
about 2.8x the random tool selector.

    python benchmarks/bench_explore.py                 # 400 interactions, 3 seeds, all methods
    python benchmarks/bench_explore.py --steps 100 --seeds 1 --methods ive,random
    python benchmarks/bench_explore.py --first-seed 100  # seeds 100.. (development seeds, not the reported ones)
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from _runs import Job, parse_run_args, run_pairs
from ive.compare import Stat, format_stat
from ive.methods import config_for, explore
from ive.methods.evaluate import LoggedRun, oracle_metrics

METHODS = ("ive", "random", "no-memory", "no-verifier", "rule")


def run_one(job: Job) -> dict:
    method, seed, steps, root = job
    config = config_for(method, steps=steps, seed=seed, save_frames=False)
    start = time.perf_counter()
    try:
        result = explore(config, Path(root) / f"{method}-{seed}")
    except Exception as error:  # one broken run must not hide the others' figures
        return {"method": method, "seed": seed, "error": f"{type(error).__name__}: {error}"}
    m = result.metrics
    oracles = {name: v["unique_scene_graphs"] for name, v in oracle_metrics(LoggedRun.read(result.out)).items()}
    return {
        "oracles": oracles,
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
    args = parse_run_args(__doc__, METHODS)
    methods = args.methods
    results = run_pairs(run_one, args)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    for failed in (r for r in results if "error" in r):
        print(f"FAILED {failed['method']} seed {failed['seed']}: {failed['error']}")
    results = [r for r in results if "error" not in r]
    last = args.first_seed + args.seeds - 1
    print(f"vima5, {args.steps} interactions, seeds {args.first_seed}..{last}, {args.workers} worker processes")
    print(f"{'method':<12} {'unique':>14} {'entropy':>13} {'new/inter.':>10} {'fail':>6} {'s/inter.':>9}  x random")
    by_method = {m: runs for m in methods if (runs := [r for r in results if r["method"] == m])}
    random_unique = statistics.mean(r["unique"] for r in by_method["random"]) if "random" in by_method else None
    for method, runs in by_method.items():
        unique = [r["unique"] for r in runs]
        entropy = [r["entropy"] for r in runs]
        ratio = f"{statistics.mean(unique) / random_unique:.2f}" if random_unique else "-"
        print(
            f"{method:<12} {format_stat(Stat.of(unique), 1):>14} {format_stat(Stat.of(entropy), 2):>13} "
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
    print_oracles(by_method, args.steps)


def print_oracles(by_method: dict[str, list[dict]], steps: int) -> None:
    """Unique graphs (mean ± sd over seeds) of each method under each oracle, and the headroom each takes."""
    oracles = list(next(iter(by_method.values()))[0]["oracles"])
    print("\nunique evaluation graphs under every oracle (mean ± sd; in brackets: headroom taken over random)")
    print("| method | " + " | ".join(oracles) + " |")
    print("|---|" + "---:|" * len(oracles))
    random = by_method.get("random")
    for method, runs in by_method.items():
        cells = []
        for oracle in oracles:
            values = [r["oracles"][oracle] for r in runs]
            cell = format_stat(Stat.of(values), 1)
            if random:
                base = statistics.mean(r["oracles"][oracle] for r in random)
                cell += f" ({(statistics.mean(values) - base) / (steps - base):.2f})" if steps > base else ""
            cells.append(cell)
        print(f"| {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
