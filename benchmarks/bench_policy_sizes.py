"""How the policies' training length and sampling were chosen: each learner trained for several step counts on the
data of a protocol directory (the planner's demonstrations and explorers' runs), scored on the protocol's
validation goals only (reserved layouts that no reported test uses), with the CPU seconds each took.

    python benchmarks/bench_policy_sizes.py --protocol bench-downstream                  # after bench_downstream
    python benchmarks/bench_policy_sizes.py --protocol bench-downstream --learner diffusion --steps 1000,2000
    python benchmarks/bench_policy_sizes.py --protocol bench-downstream --learner diffusion --steps 2000 \
        --data control-seed0 --unet 32,64,128                                          # a narrower UNet

Reads OUT/tests/goals/validation.pkl and OUT/data/maps/*.npz written by `ive downstream run`; writes nothing but
its checkpoints (under --scratch). Needs the extra `learn`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from ive.downstream.bc import DiffusionController, MapData, SpatialController, train_diffusion, train_spatial
from ive.downstream.bc_config import BCConfig
from ive.downstream.goals import evaluate
from ive.downstream.testsets import load_goal_set
from ive.downstream.topdown import TopDownGrid
from ive.methods import make_world
from ive.runs.config import WorldConfig


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", type=Path, required=True, help="an `ive downstream run` output directory")
    parser.add_argument("--learner", choices=("spatial", "diffusion"), default="spatial")
    parser.add_argument("--steps", default="150,300,600,1000", help="comma-separated training lengths")
    parser.add_argument("--data", default="control-seed0,ive-seed0,random-seed0", help="maps under OUT/data/maps")
    parser.add_argument("--trials", type=int, default=1)
    parser.add_argument("--sample", choices=("both", "yes", "no"), default="both", help="spatial: draw or argmax")
    parser.add_argument("--unet", help="diffusion: the UNet's widths, e.g. 32,64,128 (default: the protocol's)")
    parser.add_argument("--scratch", type=Path, help="where checkpoints go (default: a temporary directory)")
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    goals = load_goal_set(args.protocol / "tests" / "goals", "validation")
    if goals is None:
        raise SystemExit(f"no validation goals under {args.protocol}/tests: run `ive downstream run` there first")
    world = make_world(WorldConfig(preset="vima5"), 0)
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="policy-sizes-"))
    base = BCConfig()
    grid = TopDownGrid(base.map_size)
    print(f"validation: {len(goals.goals)} goals x {args.trials} trials on {len(goals.layouts)} reserved layouts")
    learner = args.learner if args.learner == "spatial" or not args.unet else f"diffusion, UNet {args.unet}"
    print("| data | learner | steps | sampled | train CPU s | final loss | validation success |")
    print("|---|---|---|---|---|---|---|")
    for name in args.data.split(","):
        data = MapData.load(args.protocol / "data" / "maps" / f"{name}.npz").prefix(base.budget or 400)
        for steps in (int(s) for s in args.steps.split(",")):
            clock = time.process_time()
            if args.learner == "spatial":
                config = replace(base, spatial=replace(base.spatial, train_steps=steps))
                policy, log = train_spatial(data, config, True, 0, scratch / f"spatial-{name}-{steps}.ckpt")
                modes = {"both": (True, False), "yes": (True,), "no": (False,)}[args.sample]
                controllers = {mode: SpatialController(policy, grid, mode) for mode in modes}
            else:
                widths = tuple(int(w) for w in args.unet.split(",")) if args.unet else base.diffusion.down_dims
                config = replace(base, diffusion=replace(base.diffusion, train_steps=steps, down_dims=widths))
                tag = "-".join(map(str, widths))
                policy, log = train_diffusion(data, config, True, 0, scratch / f"diffusion-{name}-{steps}-{tag}.ckpt")
                controllers = {True: DiffusionController(policy, grid)}
            cpu = time.process_time() - clock
            for sampled, controller in controllers.items():
                rollouts = evaluate(controller, world, goals.goals, args.trials, seed=0)
                k = sum(r.success for r in rollouts)
                print(f"| {name} | {learner} | {steps} | {'yes' if sampled else 'no'} | {cpu:.0f} | "
                      f"{log.final_loss:.3f} | {k}/{len(rollouts)} |", flush=True)  # fmt: skip
    world.close()


if __name__ == "__main__":
    main()
