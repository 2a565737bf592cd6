"""What ive.sim's teleported carry changes: the same seeded skills run with a teleport and with a swept carry.

ive.sim carries a held object by teleporting it (and what rests on it) over the place point
(`PhysicsConfig.carry = "teleport"`), so nothing on the way is pushed and riders never slide. This
runs each of N seeded skills twice from one resting scene: once as ive.sim does, once with the carry
swept with physics running (`carry = "swept"`: up to `--travel-height` m, across at 0.6 m/s while
turning, down until contact), and counts the skills whose outcome differs: the tool's verdict, the
failure kind, the evaluation graph after, and objects the robot reports disturbed. Scenes: vima5 on
seed `i`, after `i % 4` earlier random skills (so stacks occur), copied pose for pose into both worlds.
Skills: the random tool selector's draw (`ToolBox.sample`). Also the median time of a pick-place.
Run: ``python benchmarks/bench_carry.py [--skills 200] [--travel-height 0.32]`` (a few minutes).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter

import numpy as np

from ive.sim import PhysicsConfig, TabletopEnv
from ive.tools import DEFAULT_TOOLS, ActionTools


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--skills", type=int, default=200)
    parser.add_argument("--preset", default="vima5")
    parser.add_argument("--travel-height", type=float, default=0.32, help="swept carry height above the table (m)")
    args = parser.parse_args()
    teleport = TabletopEnv(preset=args.preset, seed=0)
    swept = TabletopEnv(
        preset=args.preset, seed=0, physics=PhysicsConfig(carry="swept", travel_height=args.travel_height)
    )
    differ: Counter[str] = Counter()
    seconds: dict[str, list[float]] = {"teleport": [], "swept": []}
    run = 0
    for i in range(args.skills):
        rng = np.random.default_rng([2026, i])
        teleport.reset(i)
        warmup = ActionTools(teleport, seed=i)
        for _ in range(i % 4):
            warmup.execute(DEFAULT_TOOLS.sample(teleport.objects, rng))
        poses = {name: (pose.position, pose.orientation) for name, pose in teleport.object_poses().items()}
        swept.reset(i)
        for world in (teleport, swept):
            world.restore_poses(poses)  # one resting scene in both, pose for pose
        skill = DEFAULT_TOOLS.sample(teleport.objects, rng)
        outcomes = {}
        for name, world in (("teleport", teleport), ("swept", swept)):
            start = time.perf_counter()
            outcome = ActionTools(world, seed=i).execute(skill)
            if outcome.result is not None and outcome.result.picked is not None:
                seconds[name].append(time.perf_counter() - start)
            outcomes[name] = (outcome, world.evaluation_graph().to_text())
        (a, graph_a), (b, graph_b) = outcomes["teleport"], outcomes["swept"]
        if a.result is None and b.result is None:
            continue  # refused at planning in both: nothing was carried
        run += 1
        differ["verdict"] += a.succeeded != b.succeeded
        differ["failure kind"] += a.failure != b.failure
        differ["evaluation graph"] += graph_a != graph_b
        differ["disturbed objects"] += set(a.disturbed) != set(b.disturbed)
        differ["any of these"] += (
            a.succeeded != b.succeeded or graph_a != graph_b or set(a.disturbed) != set(b.disturbed)
        )
    teleport.close()
    swept.close()
    print(
        f"{args.skills} seeded skills on {args.preset}, {run} carried in both worlds; swept carry at "
        f"{args.travel_height} m above the table"
    )
    print("| outcome that differs (swept vs teleport) | skills | share |")
    print("|---|---:|---:|")
    for key, count in differ.items():
        print(f"| {key} | {count} | {count / max(run, 1):.1%} |")
    for name, values in seconds.items():
        median = statistics.median(values) * 1000
        print(f"{name}: median {median:.1f} ms per executed skill (perception, pick-place, check)")


if __name__ == "__main__":
    main()
