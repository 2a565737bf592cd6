"""A goal-conditioned pick-place learner over spatial action maps (after Transporter Networks, Zeng et al. 2020, and
their goal-conditioned variant, Seita et al. 2021): the sample-efficient learner for tabletop pick-place.

Both action points are pixels of the top-down map (`ive.downstream.topdown`): a fully convolutional network
scores every pixel as the pick point, a second scores every pixel as the place point given the pick (a
Gaussian at the pick pixel is one of its input channels, where Transporter correlates a crop around it).
Each is trained with a cross-entropy over the pixels against the demonstrated point, so the policy is a
distribution over where to act and a convolution's translation equivariance does the generalising: what it
learns about a red disc at one place holds at every other. With a goal the input is the current map, the
goal map and their difference (12 channels), so the change asked for is in plain sight; without one, the
current map alone (the goal-free variant). The turn is not modelled: every place is commanded unturned.

Imports torch; knows nothing of runs, explorers or the simulator.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .topdown import CHANNELS


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.ReLU(),
        nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.ReLU(),
    )  # fmt: skip


class PixelScorer(nn.Module):
    """(N, C, H, W) -> (N, H, W) logits: a small UNet at half the map's resolution (a strided stem, three
    scales with skip connections, CoordConv input) whose head scores each 2 x 2 block of pixels (pixel shuffle),
    so the scores keep the map's full resolution at a quarter of the cost."""

    def __init__(self, in_channels: int, width: int = 32) -> None:
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(in_channels + 2, w, 4, 2, 1), nn.GroupNorm(8, w), nn.ReLU())
        self.down = nn.ModuleList([_block(w, w), _block(w, 2 * w), _block(2 * w, 4 * w)])
        self.up = nn.ModuleList([_block(4 * w + 2 * w, 2 * w), _block(2 * w + w, w)])
        self.head = nn.Conv2d(w, 4, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        rows = torch.linspace(-1, 1, h, device=x.device).view(1, 1, h, 1).expand(n, 1, h, w)
        cols = torch.linspace(-1, 1, w, device=x.device).view(1, 1, 1, w).expand(n, 1, h, w)
        x = self.stem(torch.cat([x, rows, cols], dim=1))
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else F.max_pool2d(x, 2))
            skips.append(x)
        skips.pop()
        for block in self.up:
            skip = skips.pop()
            x = block(torch.cat([F.interpolate(x, size=skip.shape[-2:], mode="nearest"), skip], dim=1))
        return F.pixel_shuffle(self.head(x), 2)[:, 0]


def gaussian_at(pixels: torch.Tensor, size: tuple[int, int], sigma: float = 1.5) -> torch.Tensor:
    """(N, 1, H, W) maps with a unit Gaussian bump at each (row, col) of `pixels` (N, 2)."""
    rows = torch.arange(size[0], dtype=torch.float32).view(1, -1, 1)
    cols = torch.arange(size[1], dtype=torch.float32).view(1, 1, -1)
    r, c = pixels[:, 0].float().view(-1, 1, 1), pixels[:, 1].float().view(-1, 1, 1)
    return torch.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * sigma**2))[:, None]


class SpatialActionPolicy(nn.Module):
    """Top-down maps (N, 4, H, W) of the scene now (and of the goal) -> pick and place pixels."""

    def __init__(self, goal_conditioned: bool, width: int = 32) -> None:
        super().__init__()
        self.goal_conditioned = goal_conditioned
        inputs = 3 * CHANNELS if goal_conditioned else CHANNELS
        self.pick = PixelScorer(inputs, width)
        self.place = PixelScorer(inputs + 1, width)

    def inputs(self, current: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
        if not self.goal_conditioned:
            return current
        if goal is None:
            raise ValueError("a goal-conditioned policy needs a goal map")
        return torch.cat([current, goal, goal - current], dim=1)

    def loss(
        self, current: torch.Tensor, goal: torch.Tensor | None, pick: torch.Tensor, place: torch.Tensor
    ) -> torch.Tensor:
        """Cross-entropy of the demonstrated pick pixel, plus that of the place pixel given the demonstrated pick."""
        x = self.inputs(current, goal)
        size = (x.shape[-2], x.shape[-1])
        pick_logits = self.pick(x).flatten(1)
        place_logits = self.place(torch.cat([x, gaussian_at(pick, size)], dim=1)).flatten(1)
        width = size[1]
        return F.cross_entropy(pick_logits, pick[:, 0] * width + pick[:, 1]) + F.cross_entropy(
            place_logits, place[:, 0] * width + place[:, 1]
        )

    @torch.no_grad()
    def act(
        self, current: torch.Tensor, goal: torch.Tensor | None, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(pick, place) pixels (N, 2) each: the most likely pixel, or a draw from the maps with a `generator`."""
        x = self.inputs(current, goal)
        size = (x.shape[-2], x.shape[-1])
        pick = _choose(self.pick(x).flatten(1), size, generator)
        place = _choose(self.place(torch.cat([x, gaussian_at(pick, size)], dim=1)).flatten(1), size, generator)
        return pick, place


def _choose(logits: torch.Tensor, size: tuple[int, int], generator: torch.Generator | None) -> torch.Tensor:
    if generator is None:
        flat = logits.argmax(dim=1)
    else:
        flat = torch.multinomial(F.softmax(logits, dim=1), 1, generator=generator)[:, 0]
    return torch.stack([flat // size[1], flat % size[1]], dim=1)
