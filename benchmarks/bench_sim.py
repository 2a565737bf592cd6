"""Speed of the tabletop simulator (reset, one pick-place, both camera views) and what its settings trade.

Run: ``python benchmarks/bench_sim.py [--repeats N] [--iterations 10,20,30] [--image-sizes 128x256,512x1024]
[--only-images]``. Targets (issue 3, 5 objects, default cameras): pick-place < 60 ms, reset < 150 ms,
both views (RGB + depth + segmentation) < 15 ms. VimaBench on the same kind of machine: reset 0.65 s, step 0.43-0.55 s,
views 22 ms. Each figure is the median over `--repeats` runs, as wall-clock time and as this
process's CPU time (the latter is what to compare when other work shares the machine). Reset
includes rendering the first observation.

The image-size part (``--image-sizes``) measures what ``--image-size`` costs per interaction: both views
rendered at each size for the model (the simulator's own 128 x 256 is the baseline, in the same run), their PNG
encoding and bytes, and the grid overlay drawn over the top view.

The fidelity part measures what the physics shortcuts cost: after each of 150 random pick-places
(an object dropped near another, where toppling happens), every object is woken and simulated one
more second; how far objects still move then is what settling froze (see `ive.sim.env`).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from ive.sim import PhysicsConfig, TabletopEnv
from ive.sim._bullet import pybullet as p
from ive.sim.bodies import set_asleep
from ive.sim.env import DEFAULT_PHYSICS
from ive.world import parse_image_size


def timed(fn: Callable[..., object], *args: object) -> tuple[float, float]:
    """(wall, cpu) seconds of one call `fn(*args)`."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn(*args)
    return time.perf_counter() - wall, time.process_time() - cpu


def timed_pick_place(env: TabletopEnv, *command: object) -> tuple[tuple[float, float], bool]:
    """(wall, cpu) seconds of one pick-place, and whether it picked something."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = env.pick_place(*command)
    return (time.perf_counter() - wall, time.process_time() - cpu), result.picked is not None


def summary(label: str, samples: list[tuple[float, float]], target: float | None = None) -> str:
    wall = [w * 1000 for w, _ in samples]
    cpu = [c * 1000 for _, c in samples]
    median = statistics.median(wall)
    verdict = "" if target is None else f"  (target < {target:.0f} ms: {'met' if median < target else 'MISSED'})"
    return (
        f"{label:<44} median {median:7.2f} ms  p90 {np.percentile(wall, 90):7.2f} ms  "
        f"cpu median {statistics.median(cpu):7.2f} ms  n={len(wall)}{verdict}"
    )


def random_drop(env: TabletopEnv, rng: np.random.Generator) -> tuple[tuple[float, float], tuple[float, float], float]:
    """Pick a random object at its centre and drop it within a few cm of another's centre."""
    poses = env.object_poses()
    name = env.objects[int(rng.integers(len(env.objects)))]
    target = poses[env.objects[int(rng.integers(len(env.objects)))]].position
    place = (target[0] + rng.normal(0, 0.03), target[1] + rng.normal(0, 0.03))
    return poses[name].position[:2], place, float(rng.uniform(-1, 1))


def bench(repeats: int, preset: str | None) -> list[str]:
    env = TabletopEnv(preset=preset, n_objects=5, seed=0)
    rng = np.random.default_rng(0)
    resets = [timed(env.reset, i) for i in range(repeats)]
    views = [timed(env.render_views) for _ in range(repeats)]
    picks, uniform, picked, uniform_picked = [], [], 0, 0
    ws = env.workspace
    for i in range(repeats):
        if i % 20 == 0:
            env.reset(1000 + i)
        seconds, hit = timed_pick_place(env, *random_drop(env, rng))
        picks.append(seconds)
        picked += hit
        random_pick = (rng.uniform(ws.x_min, ws.x_max), rng.uniform(ws.y_min, ws.y_max))
        seconds, hit = timed_pick_place(env, random_pick, (0.5, 0.0))
        uniform.append(seconds)
        uniform_picked += hit
    env.close()
    return [
        f"scene: {preset or 'random 5 objects'}",
        summary("reset (+ first observation)", resets, 150),
        summary("both views (rgb+depth+segm)", views, 15),
        summary(f"pick-place onto objects ({picked}/{repeats} picked)", picks, 60),
        summary(f"pick-place, uniform pick ({uniform_picked}/{repeats} picked)", uniform),
    ]


def bench_image_sizes(sizes: list[tuple[int, int]], repeats: int) -> list[str]:
    """Per size: both views rendered for a model (`TabletopEnv.render_views(size)`), their PNG encoding, and the
    grid overlay over the top view (what one request's images cost); the scene changes between repeats."""
    from ive.agent.images import png_bytes
    from ive.sim import grid_overlay

    env = TabletopEnv(preset="vima5", seed=0)
    lines = ["images a model is shown (vima5, both views; 128x256 is the simulator's own):"]
    for size in sizes:
        env.render_views(size)  # the cameras at this size are built once (their backdrop), then cached
        renders, encodes, grids, nbytes = [], [], [], []
        for i in range(repeats):
            env.reset(i)
            wall, cpu = time.perf_counter(), time.process_time()
            views = env.render_views(size)
            renders.append((time.perf_counter() - wall, time.process_time() - cpu))
            wall, cpu = time.perf_counter(), time.process_time()
            pngs = [png_bytes(view.rgb) for view in views.values()]
            encodes.append((time.perf_counter() - wall, time.process_time() - cpu))
            nbytes.append(sum(len(png) for png in pngs))
            grids.append(timed(grid_overlay, views["top"]))
        label = f"{size[0]}x{size[1]}"
        lines += [
            summary(f"  {label} render both views", renders),
            summary(f"  {label} PNG-encode both ({statistics.median(nbytes) / 1024:.0f} KiB)", encodes),
            summary(f"  {label} grid overlay over the top view", grids),
        ]
    env.close()
    return lines


def fidelity(physics: PhysicsConfig, scenes: int = 6, steps: int = 25) -> str:
    """Drift (mm) of objects in one more simulated second after each primitive, and the step time."""
    rng = np.random.default_rng(0)
    drifts, seconds = [], []
    for seed in range(scenes):
        env = TabletopEnv(preset="vima5" if seed % 2 == 0 else None, seed=seed, physics=physics)
        client, bodies = env._client, [o.body for o in env._objects]  # benchmark-only peek inside
        for _ in range(steps):
            pick, place, rotation = random_drop(env, rng)
            try:
                start = time.process_time()
                if env.pick_place(pick, place, rotation).picked is None:
                    continue
                seconds.append(time.process_time() - start)
            except ValueError:  # a drop point beyond reach
                continue
            before = [p.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
            state = p.saveState(physicsClientId=client)
            set_asleep(client, bodies, False)
            for _ in range(round(1.0 / physics.timestep)):
                p.stepSimulation(physicsClientId=client)
            after = [p.getBasePositionAndOrientation(b, physicsClientId=client)[0] for b in bodies]
            drifts.append(max(math.dist(a, b) for a, b in zip(before, after, strict=True)) * 1000)
            p.restoreState(state, physicsClientId=client)  # go on from the env's own result
            p.removeState(state, physicsClientId=client)
        env.close()
    d = np.array(drifts)
    return (
        f"solver iterations {physics.solver_iterations:>3}: drift in the next second median {np.median(d):5.2f} mm, "
        f"p90 {np.percentile(d, 90):5.2f} mm, max {d.max():6.1f} mm, > 5 mm in {(d > 5).sum()}/{len(d)}; "
        f"step cpu median {statistics.median(seconds) * 1000:5.1f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--iterations", default="", help="solver iteration counts to compare, e.g. 10,20,30")
    parser.add_argument(
        "--image-sizes",
        default="128x256,256x512,512x1024",
        help="sizes of the views a model is shown to time (HxW, comma-separated; empty to skip)",
    )
    parser.add_argument("--only-images", action="store_true", help="time the image sizes alone")
    args = parser.parse_args()
    sizes = [parse_image_size(text) for text in args.image_sizes.split(",") if text.strip()]
    if sizes:
        print("\n".join(bench_image_sizes(sizes, max(5, args.repeats // 3))), flush=True)
        print()
    if args.only_images:
        return
    for preset in ("vima5", None):
        print("\n".join(bench(args.repeats, preset)))
        print()
    counts = [int(v) for v in args.iterations.split(",") if v] or [DEFAULT_PHYSICS.solver_iterations]
    for count in counts:
        print(fidelity(replace(DEFAULT_PHYSICS, solver_iterations=count)), flush=True)


if __name__ == "__main__":
    main()
