"""`ive downstream wm`: a DINO-WM-style world model per explorer, tested on one shared, neutral held-out set.

The model (after DINO-WM, Zhou et al. 2024; `gaoyuezhou/dino_wm`):

- a frozen patch encoder (`ive.downstream.encoder`): ive's conv encoder pre-trained once as an autoencoder
  on neutral frames from reserved layout seeds and shared by every explorer, as DINOv2 is, or a user's
  DINOv2 checkpoint;
- an action-conditioned ViT predictor over the 8 x 16 patch tokens, teacher-forced one interaction ahead
  (one frame of history: a pick-place is a whole primitive, the scene is at rest before and after it).
  The action reaches every token twice: DINO-WM's tiled linear embedding of the 5-d action, and where the
  pick and place points fall in the token grid (a Gaussian bump each, from the camera model), so a few
  hundred transitions suffice to learn where things change. It predicts the change of the tokens
  (`WMConfig.residual`), from an identity start;
- a decoder trained on the explorer's true (frozen) tokens only, as DINO-WM's is.

Each explorer trains on the same number of executed transitions (`data.equal_budget`). The test set is
neutral: random object-directed pick-places on reserved layouts (`data.neutral_set`) that picked something.
Reported per explorer: SSIM and PSNR of the decoded prediction, token MSE, the same for copying the frame
before and for decoding the true tokens (the decoder's ceiling), SSIM over the pixels the interaction
changed, the token skill 1 - MSE_pred / MSE_copy (positive only if the model beats copying), and LPIPS
when VGG16 weights are supplied. Imports torch.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import DownstreamError, WMConfig, claim_output, require
from .data import (
    ExplorerRun,
    NeutralSet,
    equal_budget,
    load_run,
    neutral_set,
    normalize_actions,
    run_slugs,
    shared_world,
)
from .encoder import GRID, DinoV2Encoder, PatchDecoder, encode, load_encoder, pretrain_encoder, to_tensor
from .progress import OnStage, StageProgress, silent
from .quality import LPIPS, NO_WEIGHTS, changed_mask, masked_ssim, psnr, ssim
from .training import TrainLog, step_rng, train

RESULTS_FILE = "wm_results.json"


# --- the predictor -------------------------------------------------------------------------------------------


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int, head_dim: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
        self.out = nn.Sequential(nn.Linear(heads * head_dim, dim), nn.Dropout(dropout))
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, count, _ = x.shape
        q, k, v = self.qkv(x).reshape(n, count, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        attended = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        return self.out(attended.transpose(1, 2).reshape(n, count, -1))


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, head_dim: int, mlp_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = _Attention(dim, heads, head_dim, dropout)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(mlp_dim, dim), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ViTPredictor(nn.Module):
    """Next patch tokens from the current ones and an action: (N, T, D), (N, 5), (N, T, 2) -> (N, T, D).

    Each token is concatenated with the action's tiled embedding (`action_embedding` dims) and with the
    action's place on the grid (`spots`: pick and place bumps), plus a learned position embedding.
    """

    def __init__(self, token_dim: int, tokens: int, config: WMConfig) -> None:
        super().__init__()
        dim = token_dim + config.action_embedding + 2
        self.residual = config.residual
        self.action_encoder = nn.Linear(5, config.action_embedding)
        self.positions = nn.Parameter(torch.randn(1, tokens, dim) * 0.02)
        self.blocks = nn.ModuleList(
            _Block(dim, config.heads, config.head_dim, config.mlp_dim, config.dropout) for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, token_dim)
        if self.residual:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)

    def forward(self, tokens: torch.Tensor, actions: torch.Tensor, spots: torch.Tensor) -> torch.Tensor:
        tiled = self.action_encoder(actions)[:, None].expand(-1, tokens.shape[1], -1)
        x = torch.cat([tokens, tiled, spots], dim=-1) + self.positions
        for block in self.blocks:
            x = block(x)
        out = self.head(self.norm(x))
        return tokens + out if self.residual else out


class ActionSpots:
    """Where an action's pick and place points fall on the token grid, from the view's camera model."""

    def __init__(self, world: Any, view: str, grid: tuple[int, int] = GRID, sigma: float = 0.75) -> None:
        self.camera = world.observe().view(view)
        height, width = self.camera.shape
        self.cell = (height / grid[0], width / grid[1])
        rows, cols = np.meshgrid(np.arange(grid[0]) + 0.5, np.arange(grid[1]) + 0.5, indexing="ij")
        self.centres = np.stack([rows.ravel(), cols.ravel()], axis=1)  # (T, 2) in token units
        self.sigma = sigma

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        """(N, 5) raw actions -> (N, T, 2) bumps of the pick and place points."""
        actions = np.asarray(actions, dtype=np.float64)
        bumps = []
        for columns in ((0, 1), (2, 3)):
            points = np.concatenate([actions[:, columns], np.zeros((len(actions), 1))], axis=1)
            rows, cols = self.camera.world_to_pixels(points)
            where = np.stack([(rows + 0.5) / self.cell[0], (cols + 0.5) / self.cell[1]], axis=1)  # (N, 2)
            distance = ((self.centres[None] - where[:, None]) ** 2).sum(-1)
            bumps.append(np.exp(-distance / (2 * self.sigma**2)))
        return np.stack(bumps, axis=-1).astype(np.float32)


# --- one explorer ------------------------------------------------------------------------------------------


@dataclass
class _Split:
    """Tokens and frames of a set of transitions, ready for the predictor."""

    before: torch.Tensor
    after: torch.Tensor
    actions: torch.Tensor
    spots: torch.Tensor
    frames_before: np.ndarray
    frames_after: np.ndarray


def _split(
    encoder: nn.Module, before: np.ndarray, after: np.ndarray, actions: np.ndarray, spots: ActionSpots
) -> _Split:
    return _Split(
        encode(encoder, before), encode(encoder, after), torch.from_numpy(normalize_actions(actions)),
        torch.from_numpy(spots(actions)), before, after,
    )  # fmt: skip


def train_predictor(
    data: _Split, token_dim: int, config: WMConfig, directory: Path, on_progress: OnStage, stage: str
) -> tuple[ViTPredictor, TrainLog]:
    torch.manual_seed(config.seed)
    model = ViTPredictor(token_dim, data.before.shape[1], config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.predictor_lr)

    def loss_at(step: int) -> torch.Tensor:
        rows = step_rng(config.seed, "predictor", step).integers(len(data.actions), size=config.predictor_batch)
        predicted = model(data.before[rows], data.actions[rows], data.spots[rows])
        return F.mse_loss(predicted, data.after[rows])

    log = train(
        stage, {"predictor": model}, optimizer, config.predictor_steps, loss_at, directory / "predictor.ckpt",
        config.checkpoint_every, on_progress=on_progress,
    )  # fmt: skip
    return model, log


def train_decoder(
    frames: np.ndarray, tokens: torch.Tensor, token_dim: int, config: WMConfig, directory: Path, on_progress: OnStage,
    stage: str,
) -> tuple[PatchDecoder, TrainLog]:  # fmt: skip
    """A decoder trained on true tokens only (DINO-WM's decoder never sees the predictor's output)."""
    torch.manual_seed(config.seed + 1)
    decoder = PatchDecoder(token_dim)
    optimizer = torch.optim.Adam(decoder.parameters(), lr=config.decoder_lr)
    images = to_tensor(frames)

    def loss_at(step: int) -> torch.Tensor:
        rows = step_rng(config.seed, "decoder", step).integers(len(images), size=config.decoder_batch)
        return F.mse_loss(decoder(tokens[rows]), images[rows])

    log = train(
        stage, {"decoder": decoder}, optimizer, config.decoder_steps, loss_at, directory / "decoder.ckpt",
        config.checkpoint_every, on_progress=on_progress,
    )  # fmt: skip
    return decoder, log


@torch.no_grad()
def evaluate(
    predictor: ViTPredictor, decoder: PatchDecoder, test: _Split, lpips: LPIPS | None = None, batch: int = 32
) -> tuple[dict[str, Any], np.ndarray]:
    """The metrics of one explorer's model on the held-out set, and its decoded predictions (uint8)."""
    columns: dict[str, list[torch.Tensor]] = {}
    decoded = []
    for i in range(0, len(test.actions), batch):
        part = slice(i, i + batch)
        before_img, after_img = to_tensor(test.frames_before[part]), to_tensor(test.frames_after[part])
        predicted = predictor(test.before[part], test.actions[part], test.spots[part])
        images = {"pred": decoder(predicted), "ceiling": decoder(test.after[part]), "copy": before_img}
        mask = changed_mask(before_img, after_img)
        for name, image in images.items():
            columns.setdefault(f"{name}_ssim", []).append(ssim(image, after_img))
            columns.setdefault(f"{name}_psnr", []).append(psnr(image, after_img))
            columns.setdefault(f"{name}_ssim_changed", []).append(masked_ssim(image, after_img, mask))
            if lpips is not None:
                columns.setdefault(f"{name}_lpips", []).append(lpips(image, after_img))
        columns.setdefault("pred_token_mse", []).append(((predicted - test.after[part]) ** 2).mean(dim=(1, 2)))
        columns.setdefault("copy_token_mse", []).append(((test.before[part] - test.after[part]) ** 2).mean(dim=(1, 2)))
        columns.setdefault("changed_fraction", []).append(mask.float().mean(dim=(1, 2)))
        decoded.append((images["pred"].clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy())
    values = {name: torch.cat(parts).numpy().astype(np.float64) for name, parts in columns.items()}
    metrics: dict[str, Any] = {"transitions": len(test.actions)}
    for name, array in values.items():
        metrics[name] = float(np.nanmean(array))
        metrics[name + "_sd"] = float(np.nanstd(array))
    metrics["skill"] = 1 - metrics["pred_token_mse"] / metrics["copy_token_mse"]
    metrics["skill_changed_ssim"] = metrics["pred_ssim_changed"] - metrics["copy_ssim_changed"]
    if lpips is None:
        for name in ("pred", "ceiling", "copy"):
            metrics[f"{name}_lpips"] = NO_WEIGHTS
    return metrics, np.concatenate(decoded)


# --- the whole job -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WMResult:
    """What `train_world_models` wrote: one row of metrics per explorer, the table and the figure."""

    out: Path
    rows: tuple[dict[str, Any], ...]
    table: Path
    figure: Path
    shared: dict[str, Any]


def train_world_models(
    train_dirs: Sequence[Path], out: Path, config: WMConfig | None = None, on_progress: OnStage = silent
) -> WMResult:
    """Train and test one world model per run in `train_dirs` (equal budgets), into `out`; resumable.

    Rerunning with the same arguments skips what is done and continues an interrupted training from its
    last checkpoint. DownstreamError if `out` holds a different configuration or the runs differ in world.
    """
    require()
    config = config or WMConfig()
    torch.set_num_threads(1)
    runs = [load_run(Path(d)) for d in train_dirs]
    budget = equal_budget(runs, config.budget)
    world, world_seed = shared_world(runs)
    out = Path(out)
    claim_output(out, config, [str(r.run_dir.resolve()) for r in runs], budget, "world-model")
    shared: dict[str, Any] = {"budget": budget, "world": world.scene}

    clock = time.perf_counter()
    encoder, token_dim, encoder_info = _encoder(config, world, world_seed, out, on_progress)
    shared["encoder"] = encoder_info
    heldout = _cached_set(out / "neutral" / "heldout.npz", world, world_seed, "heldout", config, on_progress)
    from ive.methods import make_world

    env = make_world(world, world_seed)
    try:
        spots = ActionSpots(env, config.view)
    finally:
        env.close()
    test = _split(encoder, heldout.before, heldout.after, heldout.actions, spots)
    shared["heldout"] = {"transitions": len(heldout), "layouts": int(len(np.unique(heldout.layouts)))}
    shared["shared_seconds"] = time.perf_counter() - clock
    lpips = _lpips(config)

    rows, predictions = [], {}
    for run, slug in zip(runs, run_slugs(runs), strict=True):
        row, decoded = _one_explorer(
            run, slug, budget, encoder, token_dim, spots, test, lpips, config, out, on_progress
        )
        rows.append(row)
        predictions[row["label"] if row["label"] not in predictions else slug] = decoded
    (out / RESULTS_FILE).write_text(json.dumps({"shared": shared, "rows": rows}, indent=2) + "\n")
    from .report import wm_figure, wm_table

    table = wm_table(rows, shared, out / "wm_table.md")
    examples = _examples(heldout, config.examples)
    figure = wm_figure(heldout, predictions, examples, out / "wm_predictions.png")
    return WMResult(out, tuple(rows), table, figure, shared)


def _one_explorer(
    run: ExplorerRun, slug: str, budget: int, encoder: nn.Module, token_dim: int, spots: ActionSpots, test: _Split,
    lpips: LPIPS | None, config: WMConfig, out: Path, on_progress: OnStage,
) -> tuple[dict[str, Any], np.ndarray]:  # fmt: skip
    directory = out / "explorers" / slug
    directory.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()
    transitions = run.transitions[:budget]
    before, after = run.transition_frames(transitions, config.view)
    actions = np.array([t.action for t in transitions], np.float32)
    data = _split(encoder, before, after, actions, spots)
    prepare = time.perf_counter() - clock
    predictor, predictor_log = train_predictor(data, token_dim, config, directory, on_progress, f"{slug} predictor")
    frames, tokens = _distinct(transitions, before, after, data)
    decoder, decoder_log = train_decoder(frames, tokens, token_dim, config, directory, on_progress, f"{slug} decoder")
    clock = time.perf_counter()
    on_progress(StageProgress(f"{slug} test", 0, len(test.actions), "transitions"))
    metrics, decoded = evaluate(predictor, decoder, test, lpips)
    on_progress(StageProgress(f"{slug} test", len(test.actions), len(test.actions), "transitions"))
    evaluation = time.perf_counter() - clock
    row = {
        "label": run.label, "method": run.method, "seed": run.seed, "run": str(run.run_dir), "slug": slug,
        "budget": budget, "picked": int(sum(t.picked for t in transitions)), "frames": len(frames),
        **metrics,
        "predictor_steps": predictor_log.steps, "predictor_seconds": predictor_log.seconds,
        "predictor_loss": predictor_log.final_loss, "predictor_cpu_seconds": predictor_log.cpu_seconds,
        "decoder_steps": decoder_log.steps, "decoder_seconds": decoder_log.seconds,
        "decoder_cpu_seconds": decoder_log.cpu_seconds, "decoder_loss": decoder_log.final_loss,
        "prepare_seconds": prepare, "eval_seconds": evaluation,
    }  # fmt: skip
    row["wall_seconds"] = prepare + predictor_log.seconds + decoder_log.seconds + evaluation
    (directory / "metrics.json").write_text(json.dumps(row, indent=2) + "\n")
    return row, decoded


def _distinct(
    transitions: Sequence[Any], before: np.ndarray, after: np.ndarray, data: _Split
) -> tuple[np.ndarray, torch.Tensor]:
    """The explorer's views once each (each episode's first view, then every view after) with their tokens."""
    firsts = [i for i, t in enumerate(transitions) if i == 0 or t.before != transitions[i - 1].after]
    return np.concatenate([before[firsts], after]), torch.cat([data.before[firsts], data.after])


def _encoder(config: WMConfig, world: Any, world_seed: int, out: Path, on_progress: OnStage):
    """The frozen encoder: a user's DINOv2, an encoder file to reuse, or one pre-trained here (once)."""
    enc = config.encoder
    if enc.kind == "dinov2":
        model = DinoV2Encoder.from_checkpoint(Path(enc.weights or ""))
        return model, model.token_dim, {"kind": "dinov2", "weights": enc.weights}
    path = Path(enc.weights) if enc.weights else out / "encoder.pt"
    if not path.is_file():
        if enc.weights:
            raise DownstreamError(f"no encoder file at {enc.weights}")
        neutral = _cached_set(out / "neutral" / "encoder.npz", world, world_seed, "encoder", config, on_progress)
        pretrain_encoder(neutral, enc, out, config.seed, on_progress)
    model, record = load_encoder(path)
    return model, int(record["token_dim"]), {"kind": record["kind"], "file": str(path), **record.get("info", {})}


def _cached_set(
    path: Path, world: Any, world_seed: int, purpose: str, config: WMConfig, on_progress: OnStage
) -> NeutralSet:
    if path.is_file():
        return NeutralSet.load(path)
    if purpose == "encoder":
        layouts, steps = config.encoder.layouts, config.encoder.steps_per_layout
    else:
        layouts, steps = config.heldout_layouts, config.heldout_steps_per_layout
    made = neutral_set(world, world_seed, purpose, config.seed, layouts, steps, config.view, on_progress)
    made.save(path)
    return made


def _lpips(config: WMConfig) -> LPIPS | None:
    if not config.lpips_weights:
        return None
    return LPIPS(Path(config.lpips_weights), Path(config.lpips_linear) if config.lpips_linear else None)


def _examples(heldout: NeutralSet, count: int) -> list[int]:
    """Held-out transitions for the figure: evenly spread over the set."""
    count = min(count, len(heldout))
    return [int(round(i)) for i in np.linspace(0, len(heldout) - 1, count)] if count else []
