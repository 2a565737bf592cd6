"""The shared codec of the world model: the frozen encoder it reads frames through, the decoder that draws its
tokens, and where an action falls on the token grid. Trained once on a neutral frame pool and shared by every
explorer, so no explorer's data shapes the pixels its world model is scored on.

- `PatchEncoder`: four strided convolutions, 16-pixel patches, a 128 x 256 view -> 8 x 16 = 128 tokens of
  `token_dim` channels, layer-normalised; pre-trained as an autoencoder with a `PatchDecoder` on the pool.
- `DinoV2Encoder`: a DINOv2 ViT-S/14 built here and loaded from a user's checkpoint (Meta's
  ``dinov2_vits14_pretrain.pth`` layout); the view is resized to 112 x 224 so it gives the same 8 x 16 grid
  (384 channels). Only the decoder is then trained on the pool.
- `PatchDecoder`: transposed convolutions from tokens back to the view, sigmoid output.
- `ActionSpots`: where a pick-place's pick and place points fall on the token grid, from the view's camera model.
- `Codec` (the three together) and `shared_codec(pool, config, out, spots=...)`, which trains one once, writes
  ``out/codec.pt`` and reloads it when present; `Codec.encode_set` encodes a `TransitionSet` once (cached in
  memory and in ``out/tokens/``, so other processes that test on the same set reuse it).

Imports torch; knows nothing of explorers, runs or predictors.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import DownstreamError, EncoderConfig, WMConfig
from .data import TransitionSet, normalize_actions
from .progress import OnStage, silent
from .training import TrainLog, step_rng, train

GRID = (8, 16)
"""Patch tokens of a 128 x 256 view: rows x columns."""

CODEC_FILE = "codec.pt"
TOKENS_DIR = "tokens"
"""Beside the codec file: the encoded sets (tokens, copy and ceiling scores), one file per set and codec."""


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    """uint8 frames (N, H, W, 3) -> float (N, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255)


def to_frames(images: torch.Tensor) -> np.ndarray:
    """float images (N, 3, H, W) in [0, 1] -> uint8 frames (N, H, W, 3)."""
    return (images.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()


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


# The holders below exist so the parameters' names are Meta's checkpoint keys (``blocks.0.attn.qkv.weight``).


class _Attention(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))


class _Mlp(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.fc2 = nn.Linear(4 * dim, dim)


class _PatchEmbed(nn.Module):
    def __init__(self, width: int, patch: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, width, patch, patch)


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim)
        self.ls2 = _LayerScale(dim)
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
    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, width: int = 384, depth: int = 12, heads: int = 6, patch: int = 14, positions: int = 1370):
        super().__init__()
        self.token_dim = width
        self.patch = patch
        self.patch_embed = _PatchEmbed(width, patch)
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


# --- where an action falls ------------------------------------------------------------------------------------


class ActionSpots:
    """Where an action's pick and place points fall on the token grid: a Gaussian bump each, from the pinhole
    camera model (`intrinsics`, `world_from_camera`) of a view of `shape` pixels."""

    def __init__(
        self, intrinsics: np.ndarray, world_from_camera: np.ndarray, shape: tuple[int, int], sigma: float = 0.75
    ) -> None:
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        self.world_from_camera = np.asarray(world_from_camera, dtype=np.float64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.sigma = float(sigma)
        self.cell = (self.shape[0] / GRID[0], self.shape[1] / GRID[1])
        rows, cols = np.meshgrid(np.arange(GRID[0]) + 0.5, np.arange(GRID[1]) + 0.5, indexing="ij")
        self.centres = np.stack([rows.ravel(), cols.ravel()], axis=1)  # (T, 2) in token units

    @classmethod
    def for_world(cls, world: Any, world_seed: int, view: str = "top") -> ActionSpots:
        """The spots of `view` in the world a `WorldConfig` builds (its camera model, read once)."""
        from ive.methods import make_world

        env = make_world(world, world_seed)
        try:
            camera = env.observe().view(view)
        finally:
            env.close()
        return cls(camera.intrinsics, camera.world_from_camera, camera.shape)

    @classmethod
    def default(cls, view: str = "top") -> ActionSpots:
        """The spots of `view` in ive's tabletop (its cameras are the same in every preset and layout)."""
        from ive.runs.config import WorldConfig

        return cls.for_world(WorldConfig(), 0, view)

    def record(self) -> dict[str, Any]:
        return {
            "intrinsics": self.intrinsics.tolist(), "world_from_camera": self.world_from_camera.tolist(),
            "shape": list(self.shape), "sigma": self.sigma,
        }  # fmt: skip

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> ActionSpots:
        return cls(
            np.array(record["intrinsics"]), np.array(record["world_from_camera"]), record["shape"], record["sigma"]
        )

    def same_camera(self, other: ActionSpots) -> bool:
        same_model = np.allclose(self.intrinsics, other.intrinsics)
        same_pose = np.allclose(self.world_from_camera, other.world_from_camera)
        return self.shape == other.shape and self.sigma == other.sigma and same_model and same_pose

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        """(N, 5) raw actions -> (N, T, 2) bumps of the pick and place points."""
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, 5)
        camera_from_world = np.linalg.inv(self.world_from_camera)
        bumps = []
        for columns in ((0, 1), (2, 3)):
            points = np.concatenate([actions[:, columns], np.zeros((len(actions), 1)), np.ones((len(actions), 1))], 1)
            uvw = (points @ camera_from_world.T)[:, :3] @ self.intrinsics.T
            rows, cols = uvw[:, 1] / uvw[:, 2] - 0.5, uvw[:, 0] / uvw[:, 2] - 0.5
            where = np.stack([(rows + 0.5) / self.cell[0], (cols + 0.5) / self.cell[1]], axis=1)  # (N, 2)
            distance = ((self.centres[None] - where[:, None]) ** 2).sum(-1)
            bumps.append(np.exp(-distance / (2 * self.sigma**2)))
        return np.stack(bumps, axis=-1).astype(np.float32)


# --- the codec ------------------------------------------------------------------------------------------------


@dataclass(eq=False)
class EncodedSet:
    """A `TransitionSet` as the predictor reads it: tokens (N, T, D) before and after, actions in [-1, 1] (N, 5)
    and their spots (N, T, 2); `source` keeps the frames for the pixel scores, `references` the scores that no
    predictor changes (copying, the decoder's ceiling), and `file` where both are cached, if anywhere."""

    source: TransitionSet
    before: torch.Tensor
    after: torch.Tensor
    actions: torch.Tensor
    spots: torch.Tensor
    references: dict[Any, dict[str, Any]] = field(default_factory=dict, repr=False)
    file: Path | None = None

    def __len__(self) -> int:
        return len(self.actions)

    def store(self) -> None:
        """Write the tokens and references to `file` (when there is one), for the next process to read."""
        if self.file is None:
            return
        self.file.parent.mkdir(parents=True, exist_ok=True)
        temporary = self.file.with_name(f"{self.file.name}.{os.getpid()}.partial")
        torch.save({"before": self.before, "after": self.after, "references": self.references}, temporary)
        temporary.replace(self.file)


@dataclass(eq=False)
class Codec:
    """The frozen encoder and decoder every explorer's world model shares, and the action spots of its view.

    `encode` / `decode` map uint8 frames to tokens and tokens to images; `encode_set` encodes a transition set
    once: the result is kept by the set's content (the `cached_sets` used last in memory, and every one in
    `cache`, a folder, when given), so every predictor trained or tested on a set reuses its tokens and the
    predictor-free scores of copying and of the decoder's ceiling.
    """

    encoder: nn.Module
    decoder: nn.Module
    spots: ActionSpots
    kind: str
    token_dim: int
    info: dict[str, Any] = field(default_factory=dict)
    cache: Path | None = None
    cached_sets: int = 8
    _sets: OrderedDict[str, EncodedSet] = field(default_factory=OrderedDict, repr=False)

    def __post_init__(self) -> None:
        digest = hashlib.blake2b(digest_size=8)
        for module in (self.encoder, self.decoder):
            for tensor in module.state_dict().values():
                digest.update(tensor.detach().contiguous().numpy().tobytes())
        self.identity = digest.hexdigest()

    @torch.no_grad()
    def encode(self, frames: np.ndarray, batch: int = 64) -> torch.Tensor:
        """Tokens (N, 128, D) of uint8 frames (N, H, W, 3), in batches."""
        parts = [self.encoder(to_tensor(frames[i : i + batch])) for i in range(0, len(frames), batch)]
        return torch.cat(parts) if parts else torch.zeros(0, GRID[0] * GRID[1], self.token_dim)

    @torch.no_grad()
    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Images (N, 3, H, W) in [0, 1] of tokens (N, 128, D)."""
        return self.decoder(tokens)

    def encode_set(self, transitions: TransitionSet | EncodedSet) -> EncodedSet:
        """`transitions` encoded, each distinct frame once, cached by content (and by this codec's weights)."""
        if isinstance(transitions, EncodedSet):
            return transitions
        key = fingerprint(transitions)
        if key in self._sets:
            self._sets.move_to_end(key)
            return self._sets[key]
        actions = torch.from_numpy(normalize_actions(transitions.actions))
        spots = torch.from_numpy(self.spots(transitions.actions))
        file = self.cache / f"{self.identity}-{key}.pt" if self.cache is not None else None
        if file is not None and file.is_file():
            stored = torch.load(file, map_location="cpu", weights_only=False)
            encoded = EncodedSet(transitions, stored["before"], stored["after"], actions, spots, stored["references"])
            encoded.file = file
        else:
            before, after = self._tokens(transitions)
            encoded = EncodedSet(transitions, before, after, actions, spots, file=file)
            encoded.store()
        self._sets[key] = encoded
        while len(self._sets) > self.cached_sets:
            self._sets.popitem(last=False)
        return encoded

    def _tokens(self, transitions: TransitionSet) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens before and after: a row's before is the row above's after when it continues its sequence."""
        after = self.encode(transitions.after)
        follows = np.zeros(len(transitions), dtype=bool)
        for i in range(1, len(transitions)):
            same = transitions.sequence[i] == transitions.sequence[i - 1]
            follows[i] = same and np.array_equal(transitions.before[i], transitions.after[i - 1])
        before = torch.empty_like(after)
        rows = np.flatnonzero(follows)
        before[rows] = after[rows - 1]
        rest = np.flatnonzero(~follows)
        if len(rest):
            before[rest] = self.encode(transitions.before[rest])
        return before, after


def fingerprint(transitions: TransitionSet) -> str:
    """A digest of a set's frames and actions: equal sets, equal digests."""
    digest = hashlib.blake2b(digest_size=16)
    for array in (transitions.before, transitions.after, transitions.actions, transitions.sequence):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def distinct_frames(pool: TransitionSet) -> np.ndarray:
    """A set's views, each once: every transition's after, and the before of each sequence's first one."""
    firsts = [i for i in range(len(pool)) if i == 0 or pool.sequence[i] != pool.sequence[i - 1]]
    return np.concatenate([pool.before[firsts], pool.after])


def shared_codec(
    pool: TransitionSet, config: WMConfig, out: Path, on_progress: OnStage = silent, spots: ActionSpots | None = None
) -> Codec:
    """The codec every explorer's world model shares, trained once on `pool`'s distinct frames into
    ``out/codec.pt`` and reloaded from there when present (or from `config.encoder.weights`, a codec file).

    ``patch``: a `PatchEncoder` and `PatchDecoder` trained together as an autoencoder (`config.encoder.steps`);
    ``dinov2``: the user's DINOv2, frozen, and the decoder alone on its tokens (`config.encoder.steps`); then, for
    either, `config.decoder_steps` more of the decoder alone. `spots` default to the simulator's camera of
    `config.view` (`ActionSpots.default`). Resumable (checkpoints in ``out/checkpoints``). DownstreamError when
    the file there was trained with another configuration, on another pool or for another camera.
    """
    spots = spots or ActionSpots.default(config.view)
    out = Path(out)
    if config.encoder.kind == "patch" and config.encoder.weights:
        return load_codec(Path(config.encoder.weights), spots, out / TOKENS_DIR)
    path = out / CODEC_FILE
    record = _codec_record(config, pool)
    if path.is_file():
        codec = load_codec(path, spots, out / TOKENS_DIR)
        if codec.info.get("trained") != record:
            raise DownstreamError(f"{path} was trained on another pool or configuration: choose another --out")
        return codec
    codec = _train_codec(pool, config, out, spots, on_progress)
    codec.info["trained"] = record
    save_codec(path, codec, config.encoder)
    return codec


def _train_codec(pool: TransitionSet, config: WMConfig, out: Path, spots: ActionSpots, on_progress: OnStage) -> Codec:
    enc, seed = config.encoder, config.data_seed
    torch.manual_seed(seed)
    frames = distinct_frames(pool)
    images = to_tensor(frames)
    encoder: nn.Module
    if enc.kind == "dinov2":
        dino = DinoV2Encoder.from_checkpoint(Path(enc.weights or ""))
        encoder, token_dim = dino, dino.token_dim
    else:
        encoder, token_dim = PatchEncoder(enc.token_dim), enc.token_dim
    decoder = PatchDecoder(token_dim)
    checkpoints = out / "checkpoints"
    logs: dict[str, TrainLog] = {}
    if enc.kind == "patch":
        logs["autoencoder"] = _train_autoencoder(encoder, decoder, images, enc, seed, checkpoints, on_progress)
    encoder.eval().requires_grad_(False)
    phases = [("decoder", enc.steps, enc.batch_size, enc.learning_rate)] if enc.kind == "dinov2" else []
    if config.decoder_steps:
        phases.append(("decoder-only", config.decoder_steps, config.decoder_batch, config.decoder_lr))
    if phases:
        tokens = _encode_images(encoder, images)
        for name, steps, batch, lr in phases:
            logs[name] = _train_decoder(decoder, tokens, images, name, steps, batch, lr, seed, checkpoints, on_progress)
    decoder.eval().requires_grad_(False)
    info = {
        "frames": len(frames), "layouts": int(len(np.unique(pool.layouts))),
        "seconds": sum(log.seconds for log in logs.values()),
        "cpu_seconds": sum(log.cpu_seconds for log in logs.values()),
        **{f"{name}_loss": log.final_loss for name, log in logs.items()},
        **{f"{name}_steps": log.steps for name, log in logs.items()},
    }  # fmt: skip
    return Codec(encoder, decoder, spots, enc.kind, token_dim, info, out / TOKENS_DIR)


def _codec_record(config: WMConfig, pool: TransitionSet) -> dict[str, Any]:
    """What makes a codec: its encoder's config, its decoder-only training and the pool (by content)."""
    return {
        "encoder": asdict(config.encoder), "decoder_steps": config.decoder_steps, "decoder_batch": config.decoder_batch,
        "decoder_lr": config.decoder_lr, "data_seed": config.data_seed, "pool": fingerprint(pool),
    }  # fmt: skip


def _train_autoencoder(
    encoder: nn.Module, decoder: nn.Module, images: torch.Tensor, enc: EncoderConfig, seed: int, checkpoints: Path,
    on_progress: OnStage,
) -> TrainLog:  # fmt: skip
    optimizer = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=enc.learning_rate)

    def loss_at(step: int) -> torch.Tensor:
        batch = images[step_rng(seed, "encoder", step).integers(len(images), size=enc.batch_size)]
        return F.mse_loss(decoder(encoder(batch)), batch)

    modules = {"encoder": encoder, "decoder": decoder}
    return train(
        "codec", modules, optimizer, enc.steps, loss_at, checkpoints / "codec.ckpt", 100, on_progress=on_progress
    )


def _train_decoder(
    decoder: nn.Module, tokens: torch.Tensor, images: torch.Tensor, stage: str, steps: int, batch: int, lr: float,
    seed: int, checkpoints: Path, on_progress: OnStage,
) -> TrainLog:  # fmt: skip
    """The decoder on frozen tokens (DINO-WM's decoder never sees the predictor's output)."""
    optimizer = torch.optim.Adam(decoder.parameters(), lr=lr)

    def loss_at(step: int) -> torch.Tensor:
        rows = step_rng(seed, stage, step).integers(len(images), size=batch)
        return F.mse_loss(decoder(tokens[rows]), images[rows])

    checkpoint = checkpoints / f"{stage}.ckpt"
    return train(stage, {"decoder": decoder}, optimizer, steps, loss_at, checkpoint, 100, on_progress=on_progress)


@torch.no_grad()
def _encode_images(encoder: nn.Module, images: torch.Tensor, batch: int = 64) -> torch.Tensor:
    return torch.cat([encoder(images[i : i + batch]) for i in range(0, len(images), batch)])


def save_codec(path: Path, codec: Codec, config: EncoderConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "kind": codec.kind, "token_dim": codec.token_dim, "config": asdict(config), "info": codec.info,
        "spots": codec.spots.record(), "decoder": codec.decoder.state_dict(),
        "encoder": codec.encoder.state_dict() if codec.kind == "patch" else None,
    }  # fmt: skip
    temporary = path.with_name(path.name + ".partial")
    torch.save(record, temporary)
    temporary.replace(path)


def load_codec(path: Path, spots: ActionSpots | None = None, cache: Path | None = None) -> Codec:
    """The codec a ``codec.pt`` (or a folder holding one) holds, a DINOv2 one reloading its checkpoint, caching
    encoded sets in `cache` (default: ``tokens/`` beside the file); DownstreamError if it is not one, or if `spots`
    are given and the file was made for another camera."""
    path = Path(path)
    if path.is_dir():
        path = path / CODEC_FILE
    cache = cache if cache is not None else path.parent / TOKENS_DIR
    try:
        record = torch.load(path, map_location="cpu", weights_only=False)
        kind, token_dim = record["kind"], int(record["token_dim"])
        saved_spots = ActionSpots.from_record(record["spots"])
        if kind == "dinov2":
            encoder: nn.Module = DinoV2Encoder.from_checkpoint(Path(record["config"]["weights"]))
        else:
            encoder = PatchEncoder(token_dim)
            encoder.load_state_dict(record["encoder"])
        decoder = PatchDecoder(token_dim)
        decoder.load_state_dict(record["decoder"])
    except (OSError, RuntimeError, KeyError, TypeError, EOFError) as error:
        raise DownstreamError(f"{path} is not a codec file written by ive downstream wm: {error}") from None
    if spots is not None and not spots.same_camera(saved_spots):
        raise DownstreamError(f"{path} was made for another camera (another world or view)")
    encoder.eval().requires_grad_(False)
    decoder.eval().requires_grad_(False)
    return Codec(encoder, decoder, saved_spots, kind, token_dim, dict(record.get("info", {})), cache)
