"""The tangram's edge-alignment tool on random layouts: how often it lands a piece flush, and the gap it leaves.

Each trial lays the tangram preset at a new seed (0, 1, ...; the tool's constants were chosen on layouts
100-129, which no figure here uses), draws a random ordered pair of pieces, and executes ``align(a, b)`` with
`ActionTools`. Ground truth then judges it from the pieces' true outlines (`ive.sim.tangram.piece_polygon`,
which no agent reads): *flush* when the gap is under 5 mm along at least 60% of the shorter of the two facing
edges (`flush_contact`). Printed: trials planned and executed, the flush rate with its Wilson 95% interval
(of all trials and of those executed), the median gap, how often the tool's own check agrees with ground
truth, the failures by kind, and the wall time per execution (median of the executed trials).

    python benchmarks/bench_align.py                 # 100 layouts, about a minute
    python benchmarks/bench_align.py --trials 20
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter

import numpy as np

from ive.downstream.stats import wilson
from ive.sim import TabletopEnv
from ive.sim.tangram import flush_contact, piece_polygon
from ive.tools import ActionTools, ToolBox
from ive.tools.align import AlignTool

FLUSH_GAP, FLUSH_SHARE = 0.005, 0.6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100, help="layouts, one alignment each")
    parser.add_argument("--seed", type=int, default=0, help="the pairs' draws")
    args = parser.parse_args()
    tool = AlignTool()
    rng = np.random.default_rng(args.seed)
    flush, executed, agree, gaps, seconds = 0, 0, 0, [], []
    failures: Counter[str] = Counter()
    with TabletopEnv(preset="tangram", seed=0) as env:
        actions = ActionTools(env, env.workspace, seed=args.seed, tools=ToolBox([tool]))
        objects = env.objects
        for layout in range(args.trials):
            env.reset(layout)
            a, b = (objects[i] for i in rng.choice(len(objects), 2, replace=False))
            start = time.perf_counter()
            outcome = actions.execute(tool.spec.skill(a, b))
            if outcome.failure is not None:
                failures[outcome.failure.value] += 1
            if outcome.result is None:  # refused before acting
                continue
            seconds.append(time.perf_counter() - start)
            executed += 1
            poses = env.object_poses()
            share, gap = flush_contact(*(piece_polygon(n.split(" ", 1)[1], poses[n].position, poses[n].orientation)
                                         for n in (a, b)), gap=FLUSH_GAP)  # fmt: skip
            is_flush = share >= FLUSH_SHARE
            flush += is_flush
            agree += is_flush == outcome.succeeded
            gaps.append(gap)
    low, high = wilson(flush, args.trials)
    low_x, high_x = wilson(flush, executed) if executed else (float("nan"), float("nan"))
    print(f"tangram edge alignment: {args.trials} layouts (seeds 0-{args.trials - 1}), pairs from seed {args.seed}")
    print(f"executed            {executed}/{args.trials}")
    print(f"flush, of all       {flush}/{args.trials} = {flush / args.trials:.1%} [{low:.0%}, {high:.0%}]")
    if executed:
        print(f"flush, of executed  {flush}/{executed} = {flush / executed:.1%} [{low_x:.0%}, {high_x:.0%}]")
        finite = [g for g in gaps if np.isfinite(g)]
        median = 1000 * statistics.median(finite)
        print(f"median gap          {median:.1f} mm (of the {len(finite)} executed with facing edges)")
        print(f"tool check agrees   {agree}/{executed} with ground truth")
        print(f"time per execution  {1000 * statistics.median(seconds):.0f} ms (median)")
    print("failures            " + (", ".join(f"{k} {v}" for k, v in failures.most_common()) or "none"))


if __name__ == "__main__":
    main()
