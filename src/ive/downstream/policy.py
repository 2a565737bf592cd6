"""A small goal-conditioned Diffusion Policy (Chi et al. 2023; `real-stanford/diffusion_policy`), sized for a CPU.

- `ImageEncoder`: a conv net with GroupNorm (Diffusion Policy swaps BatchNorm for GroupNorm), ending in a
  spatial softmax (keypoint coordinates, what a pick-place needs) and an average pool. Its input is the
  top-down map (`ive.downstream.topdown`: colour and height); with a goal, the current map, the goal map and
  their difference (12 channels), so the change asked for is in plain sight. Without one, the map alone.
- `ConditionalUnet1D`: Diffusion Policy's 1D temporal UNet over the action chunk (FiLM conditioning on the
  image features and the diffusion step's sinusoidal embedding; Conv1d + GroupNorm + Mish blocks).
- `DiffusionPolicy`: DDPM training (100 steps, squaredcos_cap_v2, epsilon prediction, clipped samples) and
  DDIM sampling, both `diffusers` schedulers; actions are normalised to [-1, 1] (`data.normalize_actions`).

Imports torch and diffusers; knows nothing of runs or the simulator.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .bc_config import DiffusionConfig
from .topdown import CHANNELS

ACTION_DIM = 5


class SpatialSoftmax(nn.Module):
    """Expected (x, y) image coordinates of each of `keypoints` learned feature maps, in [-1, 1]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.conv(x)
        n, k, h, w = maps.shape
        attention = F.softmax(maps.flatten(2), dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device)
        xs = torch.linspace(-1, 1, w, device=x.device)
        expected_y = (attention.sum(dim=3) * ys).sum(dim=2)
        expected_x = (attention.sum(dim=2) * xs).sum(dim=2)
        return torch.cat([expected_x, expected_y], dim=1)


class ImageEncoder(nn.Module):
    """(N, C, H, W) images in [0, 1] -> (N, features): spatial-softmax keypoints and the feature map pooled to a
    4 x 8 grid (where things are, which a global average would blur away). Two coordinate planes join the
    input (CoordConv), so where a pixel is, which a pick-place action is about, is one filter away."""

    def __init__(self, in_channels: int, features: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels + 2, 32, 5, 2, 2), nn.GroupNorm(8, 32), nn.Mish(),
            nn.Conv2d(32, 64, 3, 2, 1), nn.GroupNorm(8, 64), nn.Mish(),
            nn.Conv2d(64, 64, 3, 1, 1), nn.GroupNorm(8, 64), nn.Mish(),
            nn.Conv2d(64, 64, 3, 1, 1), nn.GroupNorm(8, 64), nn.Mish(),
        )  # fmt: skip
        self.keypoints = SpatialSoftmax(64, 32)
        self.grid = nn.Sequential(nn.Conv2d(64, 16, 1), nn.AdaptiveAvgPool2d((4, 8)), nn.Flatten())
        self.out = nn.Sequential(nn.Linear(64 + 16 * 32, features), nn.Mish())

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        n, _, h, w = images.shape
        rows = torch.linspace(-1, 1, h, device=images.device).view(1, 1, h, 1).expand(n, 1, h, w)
        cols = torch.linspace(-1, 1, w, device=images.device).view(1, 1, 1, w).expand(n, 1, h, w)
        x = self.net(torch.cat([images, rows, cols], dim=1))
        return self.out(torch.cat([self.keypoints(x), self.grid(x)], dim=1))


# --- Diffusion Policy's 1D conditional UNet -----------------------------------------------------------------


class _SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        frequencies = torch.exp(torch.arange(half, device=t.device) * -scale)
        angles = t.float()[:, None] * frequencies[None]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


def _conv_block(cin: int, cout: int, kernel: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(8, cout), nn.Mish())


class _ResidualBlock(nn.Module):
    """Two conv blocks, FiLM (scale and bias) from the condition between them, a residual connection."""

    def __init__(self, cin: int, cout: int, cond_dim: int, kernel: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([_conv_block(cin, cout, kernel), _conv_block(cout, cout, kernel)])
        self.cond = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()
        self.cout = cout

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        scale, bias = self.cond(cond).view(len(x), 2, self.cout, 1).unbind(1)
        out = self.blocks[1](scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise (N, horizon, action_dim), diffusion step (N,), condition (N, cond) -> predicted noise, same shape."""

    def __init__(self, action_dim: int, cond_dim: int, down_dims: tuple[int, ...], kernel: int, step_dim: int):
        super().__init__()
        self.step_encoder = nn.Sequential(
            _SinusoidalEmbedding(step_dim),
            nn.Linear(step_dim, 4 * step_dim),
            nn.Mish(),
            nn.Linear(4 * step_dim, step_dim),
        )
        cond = step_dim + cond_dim
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList([
                    _ResidualBlock(cin, cout, cond, kernel), _ResidualBlock(cout, cout, cond, kernel),
                    nn.Conv1d(cout, cout, 3, 2, 1) if not last else nn.Identity(),
                ])
            )  # fmt: skip
        mid = dims[-1]
        self.mid = nn.ModuleList([_ResidualBlock(mid, mid, cond, kernel), _ResidualBlock(mid, mid, cond, kernel)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(pairs[1:]):
            self.up.append(
                nn.ModuleList([
                    _ResidualBlock(2 * cout, cin, cond, kernel), _ResidualBlock(cin, cin, cond, kernel),
                    nn.ConvTranspose1d(cin, cin, 4, 2, 1),
                ])
            )  # fmt: skip
        self.final = nn.Sequential(
            _conv_block(down_dims[0], down_dims[0], kernel), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, sample: torch.Tensor, step: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)
        feature = torch.cat([self.step_encoder(step.expand(len(x))), cond], dim=-1)
        skips = []
        for first, second, downsample in _levels(self.down):
            x = second(first(x, feature), feature)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, feature)
        for first, second, upsample in _levels(self.up):
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, feature), feature))
        return self.final(x).transpose(1, 2)


def _levels(levels: nn.ModuleList) -> list[tuple[nn.Module, nn.Module, nn.Module]]:
    """A UNet side's levels as (block, block, resampling) triples (nested ModuleLists keep the checkpoint's keys)."""
    return [(level[0], level[1], level[2]) for level in levels if isinstance(level, nn.ModuleList)]


# --- the policy -------------------------------------------------------------------------------------------------


class DiffusionPolicy(nn.Module):
    """Top-down map (and goal map) -> a chunk of `horizon` normalised pick-place actions, by denoising."""

    def __init__(self, config: DiffusionConfig, goal_conditioned: bool) -> None:
        super().__init__()
        self.config = config
        self.goal_conditioned = goal_conditioned
        self.encoder = ImageEncoder(3 * CHANNELS if goal_conditioned else CHANNELS, config.features)
        self.unet = ConditionalUnet1D(
            ACTION_DIM, config.features, tuple(config.down_dims), config.kernel_size, config.step_embedding
        )
        self.train_scheduler, self.sample_scheduler = schedulers(config)

    def condition(self, current: torch.Tensor, goal: torch.Tensor | None) -> torch.Tensor:
        if self.goal_conditioned:
            if goal is None:
                raise ValueError("a goal-conditioned policy needs a goal image")
            current = torch.cat([current, goal, goal - current], dim=1)
        if self.config.pool > 1:
            current = F.avg_pool2d(current, self.config.pool)
        return self.encoder(current)

    def loss(
        self, current: torch.Tensor, goal: torch.Tensor | None, actions: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """The DDPM epsilon-prediction loss of a batch: noise the action chunks at random steps, predict the noise."""
        cond = self.condition(current, goal)
        noise = torch.randn(actions.shape, generator=generator)
        steps = torch.randint(0, self.config.diffusion_steps, (len(actions),), generator=generator)
        noisy = self.train_scheduler.add_noise(actions, noise, steps)
        return F.mse_loss(self.unet(noisy, steps, cond), noise)

    @torch.no_grad()
    def sample(self, current: torch.Tensor, goal: torch.Tensor | None, generator: torch.Generator) -> torch.Tensor:
        """Action chunks (N, horizon, 5) in [-1, 1] by DDIM from Gaussian noise."""
        cond = self.condition(current, goal)
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(self.config.inference_steps)
        x = torch.randn((len(current), self.config.horizon, ACTION_DIM), generator=generator)
        for t in scheduler.timesteps:
            predicted = self.unet(x, t.reshape(1), cond)
            x = scheduler.step(predicted, t, x, generator=generator).prev_sample
        return x.clamp(-1, 1)


def schedulers(config: DiffusionConfig):
    """The DDPM scheduler that trains and the DDIM one that samples, on the same noise schedule."""
    from diffusers import DDIMScheduler, DDPMScheduler

    common = {
        "num_train_timesteps": config.diffusion_steps,
        "beta_schedule": "squaredcos_cap_v2",
        "clip_sample": True,
        "prediction_type": "epsilon",
    }
    return DDPMScheduler(**common), DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
