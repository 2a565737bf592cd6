"""The world model's frozen patch encoder (DINOv2's place in DINO-WM) and the decoder that turns tokens into frames.

- `PatchEncoder`: four strided convolutions, 16-pixel patches, a 128 x 256 view -> 8 x 16 = 128 tokens of
  `token_dim` channels, layer-normalised; pre-trained once as an autoencoder (`pretrain_encoder`, with a
  `PatchDecoder`) on neutral frames from reserved layout seeds, then frozen and shared by every explorer.
- `DinoV2Encoder`: a DINOv2 ViT-S/14 built here and loaded from a user's checkpoint (Meta's
  ``dinov2_vits14_pretrain.pth`` layout); the view is resized to 112 x 224 so it gives the same 8 x 16 grid
  (384 channels).
- `PatchDecoder`: transposed convolutions from tokens back to the view, sigmoid output.

An encoder file (``encoder.pt``) holds the kind, the sizes and the weights; `load_encoder` reads it.
Imports torch; knows nothing of runs or explorers.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import DownstreamError, EncoderConfig
from .data import NeutralSet
from .progress import OnStage, silent
from .training import TrainLog, step_rng, train

GRID = (8, 16)
"""Patch tokens of a 128 x 256 view: rows x columns."""


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    """uint8 frames (N, H, W, 3) -> float (N, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255)


class PatchEncoder(nn.Module):
    """A 128 x 256 RGB view -> (N, 128, token_dim) patch tokens (16 x 16 pixels each), layer-normalised."""

    def __init__(self, token_dim: int = 64) -> None:
        super().__init__()
        self.token_dim = token_dim
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 4, 2, 1), nn.GELU(),
            nn.Conv2d(32, 64, 4, 2, 1), nn.GroupNorm(8, 64), nn.GELU(),
            nn.Conv2d(64, 128, 4, 2, 1), nn.GroupNorm(8, 128), nn.GELU(),
            nn.Conv2d(128, token_dim, 2, 2),
        )  # fmt: skip

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        z = self.net(images)  # (N, D, 8, 16)
        tokens = z.flatten(2).transpose(1, 2)
        return F.layer_norm(tokens, (self.token_dim,))


class PatchDecoder(nn.Module):
    """(N, 128, token_dim) tokens -> (N, 3, 128, 256) images in [0, 1]."""

    def __init__(self, token_dim: int = 64, grid: tuple[int, int] = GRID) -> None:
        super().__init__()
        self.grid = grid
        self.net = nn.Sequential(
            nn.Conv2d(token_dim, 128, 3, 1, 1), nn.GroupNorm(8, 128), nn.GELU(),
            nn.ConvTranspose2d(128, 128, 4, 2, 1), nn.GroupNorm(8, 128), nn.GELU(),
            nn.ConvTranspose2d(128, 64, 4, 2, 1), nn.GroupNorm(8, 64), nn.GELU(),
            nn.ConvTranspose2d(64, 32, 4, 2, 1), nn.GELU(),
            nn.ConvTranspose2d(32, 3, 4, 2, 1),
        )  # fmt: skip

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        n, count, dim = tokens.shape
        z = tokens.transpose(1, 2).reshape(n, dim, *self.grid)
        return torch.sigmoid(self.net(z))


# --- DINOv2 -------------------------------------------------------------------------------------------------


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = nn.Module()
        self.attn.qkv = nn.Linear(dim, 3 * dim)
        self.attn.proj = nn.Linear(dim, dim)
        self.ls1 = nn.Module()
        self.ls1.gamma = nn.Parameter(torch.ones(dim))
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(dim, 4 * dim)
        self.mlp.fc2 = nn.Linear(4 * dim, dim)
        self.ls2 = nn.Module()
        self.ls2.gamma = nn.Parameter(torch.ones(dim))
        self.heads = heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, count, dim = x.shape
        qkv = self.attn.qkv(self.norm1(x)).reshape(n, count, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        attended = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(n, count, dim)
        x = x + self.ls1.gamma * self.attn.proj(attended)
        return x + self.ls2.gamma * self.mlp.fc2(F.gelu(self.mlp.fc1(self.norm2(x))))


class DinoV2Encoder(nn.Module):
    """DINOv2 ViT (S/14: width 384, depth 12, 6 heads) giving its normalised patch tokens on an 8 x 16 grid."""

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, width: int = 384, depth: int = 12, heads: int = 6, patch: int = 14, positions: int = 1370):
        super().__init__()
        self.token_dim = width
        self.patch = patch
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, width, patch, patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1, positions, width))
        self.mask_token = nn.Parameter(torch.zeros(1, width))
        self.blocks = nn.ModuleList(_Block(width, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(width, eps=1e-6)
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_checkpoint(cls, path: Path) -> DinoV2Encoder:
        """A DINOv2 from Meta's checkpoint layout; its sizes are read from the weights."""
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, ValueError) as error:
            raise DownstreamError(f"cannot load DINOv2 weights from {path}: {error}") from None
        try:
            width = state["cls_token"].shape[-1]
            depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
            patch = state["patch_embed.proj.weight"].shape[-1]
            model = cls(width, depth, max(1, width // 64), patch, state["pos_embed"].shape[1])
            model.load_state_dict(state, strict=True)
        except (KeyError, ValueError, RuntimeError) as error:
            raise DownstreamError(f"{path} is not a DINOv2 ViT checkpoint: {error}") from None
        return model.eval().requires_grad_(False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        rows, cols = GRID
        x = F.interpolate(images, size=(rows * self.patch, cols * self.patch), mode="bilinear", antialias=True)
        x = self.patch_embed.proj((x - self.mean) / self.std).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(len(x), -1, -1), x], dim=1) + self._positions(rows, cols)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1:]

    def _positions(self, rows: int, cols: int) -> torch.Tensor:
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        side = int(round(patch_pos.shape[1] ** 0.5))
        grid = patch_pos.reshape(1, side, side, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(rows, cols), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)], dim=1)


# --- files and pre-training ---------------------------------------------------------------------------------


def save_encoder(path: Path, encoder: nn.Module, config: EncoderConfig, info: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"kind": config.kind, "token_dim": encoder.token_dim, "config": asdict(config), "info": info}
    if config.kind == "patch":
        record["state_dict"] = encoder.state_dict()
    temporary = path.with_name(path.name + ".partial")
    torch.save(record, temporary)
    temporary.replace(path)


def load_encoder(path: Path) -> tuple[nn.Module, dict[str, Any]]:
    """The frozen encoder an ``encoder.pt`` holds (a DINOv2 one reloads its checkpoint), and the file's record."""
    try:
        record = torch.load(path, map_location="cpu", weights_only=False)
        kind = record["kind"]
    except (OSError, RuntimeError, KeyError, TypeError) as error:
        raise DownstreamError(f"{path} is not an encoder file written by ive downstream wm: {error}") from None
    if kind == "dinov2":
        encoder: nn.Module = DinoV2Encoder.from_checkpoint(Path(record["config"]["weights"]))
    else:
        encoder = PatchEncoder(record["token_dim"])
        encoder.load_state_dict(record["state_dict"])
    return encoder.eval().requires_grad_(False), record


@torch.no_grad()
def encode(encoder: nn.Module, frames: np.ndarray, batch: int = 64) -> torch.Tensor:
    """Tokens (N, 128, D) of uint8 frames (N, H, W, 3), in batches."""
    parts = [encoder(to_tensor(frames[i : i + batch])) for i in range(0, len(frames), batch)]
    return torch.cat(parts) if parts else torch.zeros(0)


def pretrain_encoder(
    neutral: NeutralSet, config: EncoderConfig, out: Path, seed: int, on_progress: OnStage = silent
) -> tuple[nn.Module, TrainLog]:
    """Train a `PatchEncoder` with a `PatchDecoder` to reconstruct the neutral frames; write ``out/encoder.pt``.

    The frames are every distinct view of the neutral set (before and after each pick-place). Resumable:
    the checkpoint is ``out/checkpoints/encoder.ckpt``.
    """
    torch.manual_seed(seed)
    frames = _distinct_frames(neutral)
    images = to_tensor(frames)
    encoder, decoder = PatchEncoder(config.token_dim), PatchDecoder(config.token_dim)
    optimizer = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=config.learning_rate)

    def loss_at(step: int) -> torch.Tensor:
        rows = step_rng(seed, "encoder", step).integers(len(images), size=config.batch_size)
        batch = images[rows]
        return F.mse_loss(decoder(encoder(batch)), batch)

    clock = time.perf_counter()
    log = train(
        "encoder", {"encoder": encoder, "decoder": decoder}, optimizer, config.steps, loss_at,
        out / "checkpoints" / "encoder.ckpt", every=100, on_progress=on_progress,
    )  # fmt: skip
    info = {"frames": len(frames), "layouts": int(len(np.unique(neutral.layouts))), "final_loss": log.final_loss}
    info["seconds"] = log.seconds if log.seconds else time.perf_counter() - clock
    save_encoder(out / "encoder.pt", encoder, config, info)
    return encoder.eval().requires_grad_(False), log


def _distinct_frames(neutral: NeutralSet) -> np.ndarray:
    """The neutral set's views, each once: every transition's after, and the first before of each layout."""
    firsts = [0] + [i for i in range(1, len(neutral)) if neutral.layouts[i] != neutral.layouts[i - 1]]
    return np.concatenate([neutral.before[firsts], neutral.after])
