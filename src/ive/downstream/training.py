"""A resumable training loop: one optimiser over some modules, checkpointed so an interrupted training goes on.

`train(stage, modules, optimizer, steps, loss_at, checkpoint)` runs ``loss_at(step)`` (which draws its own
batch from a generator seeded by the step, so a resumed training sees the batches an uninterrupted one
would) for the steps not done yet, and writes the modules, the optimiser, the schedule, an EMA copy, torch's
random state, the losses and the seconds spent to `checkpoint` every `every` steps, at the end, and when
interrupted. Run it again with the same checkpoint and it continues from the last one written (a finished
training returns at once). Imports torch; knows nothing of what is trained.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .progress import OnStage, StageProgress, silent


@dataclass(frozen=True)
class TrainLog:
    """What a training did: steps, the loss of each, the wall and CPU seconds spent over every session (CPU
    time is what a busy shared machine inflates least), and the step it resumed from (0: none)."""

    steps: int
    losses: tuple[float, ...]
    seconds: float
    resumed_from: int
    cpu_seconds: float = 0.0

    @property
    def final_loss(self) -> float | None:
        tail = self.losses[-max(1, len(self.losses) // 20) :]
        return float(np.mean(tail)) if tail else None


def step_rng(seed: int, stage: str, step: int) -> np.random.Generator:
    """The generator of one training step's batch: a function of the seed, the stage and the step alone."""
    return np.random.default_rng([seed, sum(map(ord, stage)) * 7919 + len(stage), step])


class EMA:
    """An exponential moving average of a module's weights (Diffusion Policy evaluates its EMA copy)."""

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.module = copy.deepcopy(module).eval().requires_grad_(False)
        self.decay = decay

    @torch.no_grad()
    def update(self, module: nn.Module, step: int) -> None:
        decay = min(self.decay, (1 + step) / (10 + step))
        for mine, theirs in zip(self.module.state_dict().values(), module.state_dict().values(), strict=True):
            if mine.dtype.is_floating_point:
                mine.mul_(decay).add_(theirs.detach(), alpha=1 - decay)
            else:
                mine.copy_(theirs)


def train(
    stage: str,
    modules: Mapping[str, nn.Module],
    optimizer: torch.optim.Optimizer,
    steps: int,
    loss_at: Callable[[int], torch.Tensor],
    checkpoint: Path,
    every: int = 100,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    ema: EMA | None = None,
    on_progress: OnStage = silent,
) -> TrainLog:
    """Train `modules` for `steps` optimiser steps of ``loss_at(step)``, resuming from `checkpoint` if it exists."""
    start, losses, seconds, cpu, resumed = 0, [], 0.0, 0.0, 0
    if checkpoint.is_file():
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        for name, module in modules.items():
            module.load_state_dict(state["modules"][name])
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        if ema is not None and state.get("ema") is not None:
            ema.module.load_state_dict(state["ema"])
        torch.set_rng_state(state["torch_rng"])
        start, losses, seconds = int(state["step"]), list(state["losses"]), float(state["seconds"])
        cpu, resumed = float(state.get("cpu_seconds", 0.0)), start
    clock, cpu_clock = time.perf_counter(), time.process_time()

    saved: dict[str, float] = {}

    def save(step: int) -> None:
        elapsed = seconds + time.perf_counter() - clock
        cpu_elapsed = cpu + time.process_time() - cpu_clock
        record = {
            "modules": {name: module.state_dict() for name, module in modules.items()},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "ema": ema.module.state_dict() if ema is not None else None,
            "torch_rng": torch.get_rng_state(),
            "step": step,
            "losses": losses,
            "seconds": elapsed,
            "cpu_seconds": cpu_elapsed,
        }
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        temporary = checkpoint.with_name(checkpoint.name + ".partial")
        torch.save(record, temporary)
        temporary.replace(checkpoint)
        saved.update(seconds=elapsed, cpu_seconds=cpu_elapsed)

    for module in modules.values():
        module.train()
    step = start
    try:
        while step < steps:
            loss = loss_at(step)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            if ema is not None:
                ema.update(next(iter(modules.values())), step)
            losses.append(float(loss.detach()))
            step += 1
            on_progress(StageProgress(stage, step, steps, "steps", losses[-1]))
            if step % every == 0 or step == steps:
                save(step)
    except BaseException:
        if step > start:
            save(step)  # keep what was done: an interrupted training resumes from here
        raise
    for module in modules.values():
        module.eval()
    if start == steps:  # finished before: its recorded times, not the time spent loading it
        on_progress(StageProgress(stage, steps, steps, "steps", losses[-1] if losses else None))
        return TrainLog(steps, tuple(losses), seconds, resumed, cpu)
    # the times the last checkpoint recorded, so a rerun that loads it reports the same
    return TrainLog(steps, tuple(losses), saved["seconds"], resumed, saved["cpu_seconds"])


def cosine_with_warmup(optimizer: torch.optim.Optimizer, warmup: int, total: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up to the base rate, then a cosine decay to zero (Diffusion Policy's schedule)."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + np.cos(np.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
