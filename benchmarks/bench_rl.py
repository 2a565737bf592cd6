"""Exploration of the RL baselines (SAC + RND, SAC + RE3) beside the random tool selector, and their training speed.

Runs every (method, seed) pair as a real `ive explore` run (no frames) on the vima5 preset and prints
unique evaluation scene graphs and state entropy (mean +- sd over seeds), and for the RL agents the
training throughput: environment steps per second of the whole online loop (acting, simulating,
intrinsic rewards, gradient steps, checkpoints) and gradient steps per second of SAC's updates alone
(each including the batch's intrinsic rewards and, for RND, the predictor's step). The paper reports
for 5 objects and 400 interactions SAC+RND about 14 and SAC+RE3 about 8 unique scene graphs, entropy
about 1.2; the random tool selector (an ablation of IVE's action tools) about 72.

    python benchmarks/bench_rl.py                          # 400 interactions, 3 seeds, all three methods
    python benchmarks/bench_rl.py --steps 100 --seeds 1 --methods sac-rnd --workers 1

Needs the extra `rl` (torch, stable-baselines3). Each RL run uses one torch thread (`RLSettings`).
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

from _runs import Job, parse_run_args, run_pairs
from ive.compare import Stat, format_stat
from ive.methods import config_for, explore
from ive.runs.store import RunStore

METHODS = ("random", "sac-rnd", "sac-re3")


def run_one(job: Job) -> dict:
    method, seed, steps, root = job
    config = config_for(method, steps=steps, seed=seed, save_frames=False)
    out = Path(root) / f"{method}-{seed}"
    start = time.perf_counter()
    result = explore(config, out)
    seconds = time.perf_counter() - start
    with RunStore.open(out / "run.sqlite") as store:
        stats = store.get_meta("rl_stats")
    m = result.metrics
    return {
        "method": method,
        "seed": seed,
        "interactions": m["interactions"],
        "unique": m["unique_scene_graphs"],
        "entropy": m["state_entropy"],
        "per_interaction": m["new_unique_per_interaction"],
        "failures": m["failures"],
        "seconds": seconds,
        "rl": stats,
    }


def main() -> None:
    args = parse_run_args(__doc__, METHODS)
    methods = args.methods
    if any(m != "random" for m in methods):
        import ive.rl.session  # noqa: F401  (imported before the workers fork: they all run this code)
    load_before = os.getloadavg()
    start = time.perf_counter()
    results = run_pairs(run_one, args)
    total = time.perf_counter() - start
    load_after = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    print(
        f"vima5, {args.steps} interactions, seeds 0..{args.seeds - 1}, {args.workers} worker processes, "
        f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before / {load_after[0]:.1f} after, {total:.0f} s"
    )
    header = f"{'method':<9} {'unique':>14} {'entropy':>13} {'new/inter.':>10} {'run s':>7}"
    print(f"{header} {'env st/s':>9} {'grad st/s':>10}")
    for method in methods:
        runs = [r for r in results if r["method"] == method]
        unique = [r["unique"] for r in runs]
        entropy = [r["entropy"] for r in runs]
        per = statistics.mean(r["per_interaction"] for r in runs)
        secs = statistics.mean(r["seconds"] for r in runs)
        rl = [r["rl"] for r in runs if r["rl"]]
        env_rate = f"{statistics.mean(s['env_steps_per_s'] for s in rl):.2f}" if rl else "-"
        grad_rate = f"{statistics.mean(s['gradient_steps_per_s'] for s in rl):.2f}" if rl else "-"
        print(
            f"{method:<9} {format_stat(Stat.of(unique), 1):>14} {format_stat(Stat.of(entropy), 2):>13} "
            f"{per:>10.3f} {secs:>7.0f} {env_rate:>9} {grad_rate:>10}"
        )
    for method in methods:
        rl = [r["rl"] for r in results if r["method"] == method and r["rl"]]
        if rl:
            phases = {k: statistics.mean(s["seconds"][k] for s in rl) for k in rl[0]["seconds"]}
            grads = statistics.mean(s["gradient_steps"] for s in rl)
            print(f"{method}: {grads:.0f} gradient steps per run; seconds per run by phase: "
                  + ", ".join(f"{k} {v:.1f}" for k, v in phases.items()))  # fmt: skip


if __name__ == "__main__":
    main()
