"""`ive downstream wm`: a DINO-WM-style world model per explorer over one shared codec, tested open-loop against
copying the frame and against its own predictions under shuffled actions. Knows nothing of how explorers explore.

The model (after DINO-WM, Zhou et al. 2024; `gaoyuezhou/dino_wm`):

- a frozen codec shared by every explorer (`ive.downstream.encoder.shared_codec`): ive's conv patch encoder and
  its decoder, trained once as an autoencoder on a neutral frame pool (or a user's DINOv2 with a decoder trained
  on that pool), so no explorer's data shapes the pixels its model is scored on;
- an action-conditioned ViT predictor over the 8 x 16 patch tokens (`ViTPredictor`), one interaction ahead (one
  frame of history: a pick-place is a whole primitive, the scene is at rest before and after it). The action
  reaches every token twice: DINO-WM's tiled linear embedding of the 5-d action, and where the pick and place
  points fall on the token grid (`ActionSpots`). It predicts the change of the tokens from an identity start
  (`WMConfig.residual`). Trained on cached tokens; a validation loss every `validate_every` steps on a held-out
  split of the explorer's own data picks the checkpoint (`train_world_model`).

The test (`evaluate_world_model`), for each horizon h over a test set's chains of h consecutive transitions:
open-loop rollouts (the predictor is fed its own predicted tokens and the true actions), scored at step h by the
token skill 1 - MSE_pred / MSE_copy (copy: the chain's first frame; positive only if the model beats copying),
the same for the shuffled-action control (the predictor with actions permuted across the test set: what the
model knows without the action), SSIM over the pixels that changed (decoded prediction, copy, shuffled, and the
decoder's ceiling, the true tokens decoded), and whole-frame SSIM and PSNR as secondary scores.

`train_world_models(run_dirs, out)` is the command: the shared codec, each run's first `budget` transitions split
into training and validation (`split_train_val`), one neutral test set, a table and a figure. Imports torch.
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
    TransitionSet,
    equal_budget,
    load_run,
    neutral_set,
    run_slugs,
    run_transition_set,
    shared_world,
)
from .encoder import GRID, ActionSpots, Codec, EncodedSet, load_codec, shared_codec, to_frames, to_tensor
from .progress import OnStage, StageProgress, silent
from .quality import LPIPS, NO_WEIGHTS, changed_mask, psnr, ssim_scores
from .training import step_rng, train

RESULTS_FILE = "wm_results.json"
BEST_FILE = "predictor_best.pt"

__all__ = [
    "ActionSpots",
    "Codec",
    "EncodedSet",
    "ViTPredictor",
    "WMResult",
    "evaluate_world_model",
    "load_codec",
    "load_predictor",
    "predict_frames",
    "rollout",
    "shared_codec",
    "skill",
    "split_train_val",
    "train_world_model",
    "train_world_models",
]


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


@torch.no_grad()
def rollout(
    predictor: nn.Module, tokens: torch.Tensor, actions: torch.Tensor, spots: torch.Tensor, batch: int = 64
) -> torch.Tensor:
    """Open loop: the tokens (N, T, D) after h actions (N, h, 5) with spots (N, h, T, 2), each step fed the
    predictor's own last prediction (DINO-WM's planning rollout). h = 1 is the one-step prediction."""
    predictor.eval()
    parts = []
    for i in range(0, len(tokens), batch):
        state = tokens[i : i + batch]
        for step in range(actions.shape[1]):
            state = predictor(state, actions[i : i + batch, step], spots[i : i + batch, step])
        parts.append(state)
    return torch.cat(parts) if parts else tokens.clone()


# --- training ------------------------------------------------------------------------------------------------


def split_train_val(
    transitions: TransitionSet, fraction: float, block: int, seed: int
) -> tuple[TransitionSet, TransitionSet]:
    """Training and validation rows of one explorer's data: each sequence cut into blocks of `block` consecutive
    transitions, and round(`fraction` x blocks) of them (at least one) drawn with `seed` for validation.

    Blocks rather than single rows, so validation frames are mostly not training frames; a part's sequences are
    cut where a block was taken out, so its chains never cross a gap. DownstreamError if either part would be empty.
    """
    ids = np.zeros(len(transitions), dtype=np.int64)
    current, position = 0, 0
    for i in range(len(transitions)):
        if i > 0 and (transitions.sequence[i] != transitions.sequence[i - 1] or position == block):
            current, position = current + 1, 0
        ids[i] = current
        position += 1
    blocks = current + 1 if len(transitions) else 0
    chosen = round(fraction * blocks)
    if blocks < 2 or chosen >= blocks:
        raise DownstreamError(
            f"{transitions.name}: {len(transitions)} transitions make {blocks} blocks of {block}, too few to hold out "
            f"{fraction:.0%} for validation"
        )
    held = np.random.default_rng([seed, blocks, block]).choice(blocks, size=max(1, chosen), replace=False)
    is_val = np.isin(ids, held)
    return _part(transitions, ~is_val, "train"), _part(transitions, is_val, "validation")


def _part(transitions: TransitionSet, rows: np.ndarray, what: str) -> TransitionSet:
    return transitions.subset(np.flatnonzero(rows), f"{transitions.name} ({what})")  # cuts sequences at gaps


class _Validation:
    """The validation loss of the predictor every `every` steps, and the best weights so far, kept in `path`
    (with the whole history, so a resumed training neither repeats nor forgets a validation)."""

    def __init__(self, model: nn.Module, val: EncodedSet, path: Path, every: int) -> None:
        self.model, self.val, self.path, self.every = model, val, path, every
        self.history: dict[int, float] = {}
        self.best_step: int | None = None
        self.best_state: dict[str, torch.Tensor] = {}
        if path.is_file():
            record = torch.load(path, map_location="cpu", weights_only=False)
            self.history = {int(k): float(v) for k, v in record["history"].items()}
            self.best_step, self.best_state = int(record["step"]), record["state_dict"]
        with torch.no_grad():
            self.copy_mse = float(((val.before - val.after) ** 2).mean())

    def at(self, step: int, last: bool = False) -> None:
        """Validate the weights after `step` updates, when `step` is due (or `last`) and not validated yet."""
        if step in self.history or (step % self.every and not last):
            return
        was_training = self.model.training
        loss = _token_mse(self.model, self.val)
        self.model.train(was_training)
        self.history[step] = loss
        if self.best_step is None or loss < self.history[self.best_step]:
            self.best_step = step
            self.best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        record = {"step": self.best_step, "history": self.history, "state_dict": self.best_state}
        temporary = self.path.with_name(self.path.name + ".partial")
        torch.save(record, temporary)
        temporary.replace(self.path)


@torch.no_grad()
def _token_mse(model: nn.Module, data: EncodedSet, batch: int = 128) -> float:
    model.eval()
    total = 0.0
    for i in range(0, len(data), batch):
        part = slice(i, i + batch)
        predicted = model(data.before[part], data.actions[part], data.spots[part])
        total += float(((predicted - data.after[part]) ** 2).mean(dim=(1, 2)).sum())
    return total / max(1, len(data))


def train_world_model(
    train_set: TransitionSet | EncodedSet,
    val_set: TransitionSet | EncodedSet,
    codec: Codec,
    config: WMConfig,
    directory: Path,
    seed: int,
    on_progress: OnStage = silent,
    stage: str = "predictor",
) -> tuple[ViTPredictor, dict[str, Any]]:
    """Train a predictor on `train_set`'s tokens, validating on `val_set`'s every `config.validate_every` steps,
    and return the weights of the step with the lowest validation loss (step 0, the identity, is validated too:
    a model that never beats copying on validation comes back as copying) and what the training did.

    `seed` seeds the initialisation, dropout and batches, nothing else. Resumable: ``directory/predictor.ckpt``
    and ``directory/predictor_best.pt``; a finished training returns at once.
    """
    data, held = codec.encode_set(train_set), codec.encode_set(val_set)
    if len(data) == 0 or len(held) == 0:
        raise DownstreamError(f"{stage}: {len(data)} training and {len(held)} validation transitions; need both")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = ViTPredictor(codec.token_dim, data.before.shape[1], config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.predictor_lr)
    validation = _Validation(model, held, directory / BEST_FILE, config.validate_every)

    def loss_at(step: int) -> torch.Tensor:
        validation.at(step)  # the weights after `step` updates, before this one
        rows = step_rng(seed, "predictor", step).integers(len(data), size=config.predictor_batch)
        predicted = model(data.before[rows], data.actions[rows], data.spots[rows])
        return F.mse_loss(predicted, data.after[rows])

    checkpoint = directory / "predictor.ckpt"
    log = train(
        stage, {"predictor": model}, optimizer, config.predictor_steps, loss_at, checkpoint, config.checkpoint_every,
        on_progress=on_progress,
    )  # fmt: skip
    validation.at(config.predictor_steps, last=True)
    if validation.best_step is None:  # cannot be: the last step was just validated
        raise DownstreamError(f"{stage}: no validation was recorded")
    model.load_state_dict(validation.best_state)
    model.eval()
    best = validation.history[validation.best_step]
    info = {
        "seed": seed, "train_transitions": len(data), "validation_transitions": len(held),
        "steps": log.steps, "final_loss": log.final_loss, "seconds": log.seconds, "cpu_seconds": log.cpu_seconds,
        "resumed_from": log.resumed_from, "best_step": validation.best_step, "best_validation_mse": best,
        "validation_copy_mse": validation.copy_mse, "best_validation_skill": skill(best, validation.copy_mse),
        "validation": [[step, loss] for step, loss in sorted(validation.history.items())],
    }  # fmt: skip
    return model, info


def load_predictor(directory: Path, codec: Codec, config: WMConfig) -> ViTPredictor:
    """The best-validation predictor a finished `train_world_model` left in `directory`."""
    path = Path(directory) / BEST_FILE
    if not path.is_file():
        raise DownstreamError(f"{directory} holds no trained predictor ({BEST_FILE})")
    model = ViTPredictor(codec.token_dim, GRID[0] * GRID[1], config)
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=False)["state_dict"])
    return model.eval()


# --- the test ------------------------------------------------------------------------------------------------


def skill(mse: float | None, copy_mse: float | None) -> float | None:
    """The token skill 1 - MSE / MSE_copy: 1 is perfect, 0 is copying the first frame, < 0 is worse than copying;
    None where copying is exact (nothing changed)."""
    if mse is None or not copy_mse:
        return None
    return 1 - mse / copy_mse


def shuffled_rows(count: int, seed: int) -> np.ndarray:
    """The shuffled-action control's fixed permutation of a test set's rows."""
    return np.random.default_rng([seed, count, 6]).permutation(count)


def evaluate_world_model(
    predictor: nn.Module,
    codec: Codec,
    test: TransitionSet | EncodedSet,
    config: WMConfig,
    horizons: Sequence[int] | None = None,
    seed: int = 0,
    on_progress: OnStage = silent,
    stage: str = "test",
) -> dict[str, Any]:
    """The predictor's open-loop scores on `test`, per horizon (default `config.horizons`), as plain JSON data:
    ``{"set", "transitions", "horizons": {"1": {...}, "3": {...}}}``.

    Per horizon, over the set's chains of h consecutive transitions, at step h: ``chains``; token MSE
    ``pred_token_mse``, ``copy_token_mse`` (the chain's first frame), ``shuffled_token_mse`` (actions permuted
    across the set with `seed`); ``skill`` = 1 - pred / copy and ``shuffled_skill``. Decoded, over
    ``pixel_chains`` of them (all, or `config.pixel_chains` evenly spread: the same for every model): SSIM over
    the changed pixels ``{pred,copy,shuffled,ceiling}_ssim_changed``, whole-frame ``*_ssim``, ``*_psnr``,
    ``*_lpips`` (with LPIPS weights in `config`) and ``changed_fraction``. A horizon longer than every chain has
    ``chains`` 0 and nothing else.
    """
    data = codec.encode_set(test)
    lpips = _lpips(config)
    permutation = shuffled_rows(len(data), seed)
    scores = {}
    for h in horizons or config.horizons:
        scores[str(h)] = _horizon(
            predictor, codec, data, int(h), permutation, config.pixel_chains, lpips, on_progress, f"{stage} h={h}"
        )
    return {"set": data.source.name, "transitions": len(data), "horizons": scores}


def pixel_rows(chains: int, most: int) -> np.ndarray:
    """Which of `chains` chains the pixel scores decode: all, or `most` evenly spread (the same for every model)."""
    if chains <= most:
        return np.arange(chains)
    return np.linspace(0, chains - 1, most).round().astype(np.int64)


def _horizon(
    predictor: nn.Module, codec: Codec, data: EncodedSet, h: int, permutation: np.ndarray, most: int,
    lpips: LPIPS | None, on_progress: OnStage, stage: str, batch: int = 32,
) -> dict[str, Any]:  # fmt: skip
    starts = data.source.chains(h)
    if not len(starts):
        return {"chains": 0}
    steps = starts[:, None] + np.arange(h)
    first, truth = data.before[starts], data.after[starts + h - 1]
    predicted = {
        "pred": rollout(predictor, first, data.actions[steps], data.spots[steps]),
        "shuffled": rollout(predictor, first, data.actions[permutation[steps]], data.spots[permutation[steps]]),
    }
    columns: dict[str, list[np.ndarray]] = {}
    for name, tokens in predicted.items():
        columns[f"{name}_token_mse"] = [((tokens - truth) ** 2).mean(dim=(1, 2)).numpy()]
    pixels = pixel_rows(len(starts), most)
    references = _references(codec, data, h, starts, pixels, lpips)
    with torch.no_grad():
        for i in range(0, len(pixels), batch):
            rows = pixels[i : i + batch]
            first_frames, target = _frames(data, starts[rows], h)
            mask = changed_mask(first_frames, target)
            for name, tokens in predicted.items():
                _score(columns, name, codec.decode(tokens[rows]), target, mask, lpips)
            on_progress(StageProgress(stage, i + len(rows), len(pixels), "chains"))
    metrics = {"chains": len(starts), "pixel_chains": len(pixels), **references}
    metrics.update({name: _mean(parts) for name, parts in columns.items()})
    for name in ("pred", "shuffled"):
        metrics["skill" if name == "pred" else "shuffled_skill"] = skill(
            metrics[f"{name}_token_mse"], metrics["copy_token_mse"]
        )
        if lpips is None:
            metrics[f"{name}_lpips"] = NO_WEIGHTS
    return metrics


def _frames(data: EncodedSet, starts: np.ndarray, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The chains' first frames and their true frames h interactions on, as images."""
    return to_tensor(data.source.before[starts]), to_tensor(data.source.after[starts + h - 1])


@torch.no_grad()
def _references(
    codec: Codec, data: EncodedSet, h: int, starts: np.ndarray, pixels: np.ndarray, lpips: LPIPS | None,
    batch: int = 32,
) -> dict[str, Any]:  # fmt: skip
    """The scores no predictor changes, once per set and horizon: copying the first frame, the decoder's ceiling."""
    key = (h, len(starts), len(pixels), lpips is not None)
    if key in data.references:
        return data.references[key]
    last = starts + h - 1
    columns = {"copy_token_mse": [((data.before[starts] - data.after[last]) ** 2).mean(dim=(1, 2)).numpy()]}
    for i in range(0, len(pixels), batch):
        rows = pixels[i : i + batch]
        first, target = _frames(data, starts[rows], h)
        mask = changed_mask(first, target)
        columns.setdefault("changed_fraction", []).append(mask.float().mean(dim=(1, 2)).numpy())
        _score(columns, "copy", first, target, mask, lpips)
        _score(columns, "ceiling", codec.decode(data.after[last[rows]]), target, mask, lpips)
    references: dict[str, Any] = {name: _mean(parts) for name, parts in columns.items()}
    if lpips is None:
        references.update(copy_lpips=NO_WEIGHTS, ceiling_lpips=NO_WEIGHTS)
    data.references[key] = references
    data.store()
    return references


def _score(
    columns: dict[str, list[np.ndarray]], name: str, image: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
    lpips: LPIPS | None,
) -> None:  # fmt: skip
    whole, changed = ssim_scores(image, target, mask)
    columns.setdefault(f"{name}_ssim_changed", []).append(changed.numpy())
    columns.setdefault(f"{name}_ssim", []).append(whole.numpy())
    columns.setdefault(f"{name}_psnr", []).append(psnr(image, target).numpy())
    if lpips is not None:
        columns.setdefault(f"{name}_lpips", []).append(lpips(image, target).numpy())


def _mean(parts: list[np.ndarray]) -> float | None:
    values = np.concatenate(parts).astype(np.float64)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if len(finite) else None


def predict_frames(
    predictor: nn.Module,
    codec: Codec,
    test: TransitionSet | EncodedSet,
    starts: Sequence[int] | np.ndarray,
    horizon: int,
) -> np.ndarray:
    """The decoded open-loop predictions (N, H, W, 3) uint8 `horizon` steps on from the chains at `starts`."""
    data = codec.encode_set(test)
    first = np.asarray(starts, dtype=np.int64)
    if not len(first):
        return np.zeros((0, *data.source.before.shape[1:]), np.uint8)
    steps = first[:, None] + np.arange(horizon)
    tokens = rollout(predictor, data.before[first], data.actions[steps], data.spots[steps])
    return to_frames(codec.decode(tokens))


def _lpips(config: WMConfig) -> LPIPS | None:
    if not config.lpips_weights:
        return None
    return LPIPS(Path(config.lpips_weights), Path(config.lpips_linear) if config.lpips_linear else None)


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
    """Train one world model per run in `train_dirs` over one shared codec and test each on one neutral test set.

    Each run contributes its first `budget` executed transitions (equal for every run), split into training and
    validation by `split_train_val` (`config.validation_fraction` of its blocks of `config.validation_block`,
    drawn with `config.data_seed`). The codec is trained once on a neutral pool (``neutral_set(..., "encoder",
    ...)``), the test set is ``neutral_set(..., "heldout", ...)``, both from `config.data_seed`; `config.seed`
    seeds the trainings only. Rerunning with the same arguments skips what is done and continues an interrupted
    training. DownstreamError if `out` holds a different configuration or the runs differ in world.
    """
    require()
    config = config or WMConfig()
    torch.set_num_threads(1)
    runs = [load_run(Path(d)) for d in train_dirs]
    budget = equal_budget(runs, config.budget)
    world, world_seed = shared_world(runs)
    out = Path(out)
    claim_output(out, config, [str(r.run_dir.resolve()) for r in runs], budget, "world-model")
    shared: dict[str, Any] = {"budget": budget, "world": world.scene, "horizons": list(config.horizons)}

    clock = time.perf_counter()
    spots = ActionSpots.for_world(world, world_seed, config.view)
    enc = config.encoder
    pool = _cached_set(out / "neutral" / "encoder.npz", world, world_seed, "encoder", enc.layouts,
                       enc.steps_per_layout, config, on_progress)  # fmt: skip
    codec = shared_codec(pool, config, out, on_progress, spots=spots)
    test = _cached_set(out / "neutral" / "heldout.npz", world, world_seed, "heldout", config.heldout_layouts,
                       config.heldout_steps_per_layout, config, on_progress)  # fmt: skip
    shared["codec"] = {"kind": codec.kind, "token_dim": codec.token_dim, **codec.info}
    shared["codec"].pop("trained", None)
    shared["heldout"] = {"transitions": len(test), "layouts": int(len(np.unique(test.layouts)))}
    shared["shared_seconds"] = time.perf_counter() - clock

    rows, predictors = [], {}
    for run, slug in zip(runs, run_slugs(runs), strict=True):
        row, predictor = _one_explorer(run, slug, budget, codec, test, config, out, on_progress)
        rows.append(row)
        predictors[row["label"] if row["label"] not in predictors else slug] = predictor
    (out / RESULTS_FILE).write_text(json.dumps({"shared": shared, "rows": rows}, indent=2) + "\n")
    from .wm_report import wm_figure, wm_table

    table = wm_table(rows, shared, out / "wm_table.md")
    panels = _figure_panels(codec, test, predictors, config)
    figure = wm_figure(test, panels, out / "wm_predictions.png")
    return WMResult(out, tuple(rows), table, figure, shared)


def _one_explorer(
    run: ExplorerRun, slug: str, budget: int, codec: Codec, test: TransitionSet, config: WMConfig, out: Path,
    on_progress: OnStage,
) -> tuple[dict[str, Any], ViTPredictor]:  # fmt: skip
    directory = out / "explorers" / slug
    metrics_file = directory / "metrics.json"
    if metrics_file.is_file():  # claim_output guarantees it is this job's
        return json.loads(metrics_file.read_text()), load_predictor(directory, codec, config)
    clock = time.perf_counter()
    data = run_transition_set(run, run.transitions[:budget], config.view)
    train_set, val_set = split_train_val(data, config.validation_fraction, config.validation_block, config.data_seed)
    prepare = time.perf_counter() - clock
    predictor, info = train_world_model(
        train_set, val_set, codec, config, directory, config.seed, on_progress, f"{slug} predictor"
    )
    clock, cpu = time.perf_counter(), time.process_time()
    scores = evaluate_world_model(
        predictor, codec, test, config, config.horizons, config.data_seed, on_progress, f"{slug} test"
    )
    evaluation, evaluation_cpu = time.perf_counter() - clock, time.process_time() - cpu
    row = {
        "label": run.label, "method": run.method, "seed": run.seed, "run": str(run.run_dir), "slug": slug,
        "budget": budget, "picked": int(data.moved.sum()),
        **scores["horizons"]["1" if "1" in scores["horizons"] else next(iter(scores["horizons"]))],
        "test": scores, "training": info,
        "predictor_steps": info["steps"], "predictor_seconds": info["seconds"],
        "predictor_cpu_seconds": info["cpu_seconds"], "predictor_loss": info["final_loss"],
        "decoder_steps": 0, "decoder_seconds": 0.0, "decoder_cpu_seconds": 0.0,  # the codec is shared
        "prepare_seconds": prepare, "eval_seconds": evaluation, "eval_cpu_seconds": evaluation_cpu,
    }  # fmt: skip
    row["wall_seconds"] = prepare + info["seconds"] + evaluation
    metrics_file.write_text(json.dumps(row, indent=2) + "\n")
    return row, predictor


def _figure_panels(
    codec: Codec, test: TransitionSet, predictors: dict[str, ViTPredictor], config: WMConfig
) -> dict[int, tuple[np.ndarray, dict[str, np.ndarray]]]:
    """Per horizon, evenly spread chain starts of the test set, the decoder's ceiling (the true tokens decoded)
    and each explorer's decoded rollout from them."""
    data = codec.encode_set(test)
    panels = {}
    for h in sorted({min(config.horizons), max(config.horizons)}):
        chains = test.chains(h)
        count = min(config.examples, len(chains))
        if not count:
            continue
        starts = chains[np.linspace(0, len(chains) - 1, count).round().astype(np.int64)]
        frames = {"decoder ceiling": to_frames(codec.decode(data.after[starts + h - 1]))}
        frames.update({label: predict_frames(p, codec, test, starts, h) for label, p in predictors.items()})
        panels[h] = (starts, frames)
    return panels


def _cached_set(
    path: Path, world: Any, world_seed: int, purpose: str, layouts: int, steps: int, config: WMConfig,
    on_progress: OnStage,
) -> TransitionSet:  # fmt: skip
    if path.is_file():
        return TransitionSet.load(path)
    made = neutral_set(world, world_seed, purpose, config.data_seed, layouts, steps, config.view, on_progress)
    made.save(path)
    return made
