"""Where a training step of the downstream learners spends its time, at the protocol's default sizes: the
Diffusion Policy's image encoder, its 1-D UNet and the optimiser (with the EMA), and the world model's ViT
predictor, each timed alone on random inputs of the real shapes, one torch thread (as the protocol's job
processes run). What to cut to bring the protocol's cost down is read from here.

    python benchmarks/bench_learners.py              # 5 repeats of 10 steps each, about a minute
    python benchmarks/bench_learners.py --repeats 3

Prints CPU milliseconds per step (median of the repeats) and each part's share of the Diffusion Policy's step.
Needs the extra `learn`.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from ive.downstream.bc_config import BCConfig
from ive.downstream.config import WMConfig
from ive.downstream.encoder import GRID
from ive.downstream.policy import ACTION_DIM, DiffusionPolicy
from ive.downstream.topdown import CHANNELS
from ive.downstream.training import EMA
from ive.downstream.wm import ViTPredictor


def per_step(step: Callable[[], None], steps: int, repeats: int) -> float:
    """Median CPU milliseconds of one call of `step` over `repeats` runs of `steps` calls (after a warm-up)."""
    for _ in range(3):
        step()
    times = []
    for _ in range(repeats):
        start = time.process_time()
        for _ in range(steps):
            step()
        times.append((time.process_time() - start) / steps * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    bc = BCConfig()
    dp = bc.diffusion
    policy = DiffusionPolicy(dp, goal_conditioned=True)
    optimizer = torch.optim.AdamW(policy.parameters(), dp.learning_rate, weight_decay=dp.weight_decay)
    ema = EMA(policy, dp.ema_decay)
    rows, cols = bc.map_size
    current, goal = torch.rand(dp.batch_size, CHANNELS, rows, cols), torch.rand(dp.batch_size, CHANNELS, rows, cols)
    actions = torch.rand(dp.batch_size, dp.horizon, ACTION_DIM) * 2 - 1
    generator = torch.Generator().manual_seed(0)

    def whole() -> None:
        optimizer.zero_grad()
        policy.loss(current, goal, actions, generator).backward()
        optimizer.step()
        ema.update(policy, 100)

    def encoder() -> None:
        policy.zero_grad()
        policy.condition(current, goal).sum().backward()

    condition = policy.condition(current, goal).detach()

    def unet() -> None:
        policy.zero_grad()
        steps = torch.randint(0, dp.diffusion_steps, (dp.batch_size,), generator=generator)
        noise = torch.randn(actions.shape, generator=generator)
        noisy = policy.train_scheduler.add_noise(actions, noise, steps)
        (policy.unet(noisy, steps, condition) - noise).pow(2).mean().backward()

    def update() -> None:
        optimizer.step()
        ema.update(policy, 100)

    wm = WMConfig()
    tokens, token_dim = GRID[0] * GRID[1], wm.encoder.token_dim
    predictor = ViTPredictor(token_dim, tokens, wm)
    wm_optimizer = torch.optim.AdamW(predictor.parameters(), lr=wm.predictor_lr)
    before, after = (
        torch.randn(wm.predictor_batch, tokens, token_dim),
        torch.randn(wm.predictor_batch, tokens, token_dim),
    )
    moves, spots = torch.rand(wm.predictor_batch, 5), torch.rand(wm.predictor_batch, tokens, 2)

    def world_model() -> None:
        wm_optimizer.zero_grad()
        torch.nn.functional.mse_loss(predictor(before, moves, spots), after).backward()
        wm_optimizer.step()

    parts = {
        "diffusion policy: whole step": whole,
        "  image encoder, forward + backward": encoder,
        "  1-D UNet, forward + backward": unet,
        "  AdamW + EMA update": update,
        "world model: ViT predictor step": world_model,
    }
    measured = {name: per_step(step, args.steps, args.repeats) for name, step in parts.items()}
    total = measured["diffusion policy: whole step"]
    sizes = {
        "encoder": sum(p.numel() for p in policy.encoder.parameters()),
        "unet": sum(p.numel() for p in policy.unet.parameters()),
        "predictor": sum(p.numel() for p in predictor.parameters()),
    }
    print(f"one torch thread; {args.repeats} repeats of {args.steps} steps; CPU ms per step (median)")
    print(f"diffusion policy: batch {dp.batch_size}, maps {rows}x{cols} (pooled {dp.pool}x), horizon {dp.horizon}, "
          f"UNet {tuple(dp.down_dims)}; parameters: encoder {sizes['encoder']:,}, UNet {sizes['unet']:,}")  # fmt: skip
    print(f"world model: batch {wm.predictor_batch}, {tokens} tokens of {token_dim}; parameters {sizes['predictor']:,}")
    for name, ms in measured.items():
        share = f"  ({ms / total:.0%} of the policy's step)" if name.startswith("  ") else ""
        print(f"{name:<40} {ms:8.1f}{share}")
    policy_seconds = total * dp.train_steps / 1000
    wm_seconds = measured["world model: ViT predictor step"] * wm.predictor_steps / 1000
    print(f"training alone: diffusion policy {dp.train_steps} steps {policy_seconds:.0f} CPU s, "
          f"world model {wm.predictor_steps} steps {wm_seconds:.0f} CPU s")  # fmt: skip


if __name__ == "__main__":
    main()
