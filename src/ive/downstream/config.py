"""The world model's budgets, sizes and seeds, as frozen dataclasses written to each output's config.json.

`WMConfig` (the DINO-WM-style world model, with its `EncoderConfig`) holds every knob of its training and
evaluation; `WMConfig.tiny()` is the CI size (the policies' config is `bc_config.BCConfig`). `reserved_seed`
gives the layout seeds no run can draw (encoder pre-training, the held-out and test sets). Also the shared
plumbing of downstream outputs: `claim_output`, `save_config`, `load_config`, `require`. This module knows
nothing of torch, runs or simulators.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from ive.runs.config import ConfigError, check_count, check_number

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

LEARN_MODULES = ("torch", "diffusers", "pytorch_msssim")
"""What training needs (the `learn` extra); the LeRobot export needs only pyarrow (and av for --video)."""

LEARN_INSTALL = "pip install 'ive[learn]' (torch==2.13.0 CPU build, diffusers, pytorch-msssim, pyarrow, av)"

EXPORT_MODULES = ("pyarrow", "av")
"""What `ive export` needs (the light `export` extra, also part of `learn`)."""

EXPORT_INSTALL = "pip install 'ive[export]' (pyarrow, av)"


class DownstreamError(ValueError):
    """Downstream input that cannot be used: a run without executed interactions, runs of different worlds,
    a missing extra, an output directory holding another configuration. The message says which and why."""


def require(*modules: str) -> None:
    """DownstreamError naming the install command when one of `modules` (default: the `learn` extra) is missing."""
    missing = [name for name in (modules or LEARN_MODULES) if importlib.util.find_spec(name) is None]
    if missing:
        verb = "is" if len(missing) == 1 else "are"
        install = EXPORT_INSTALL if set(missing) <= set(EXPORT_MODULES) else LEARN_INSTALL
        raise DownstreamError(f"this needs {' and '.join(missing)}, which {verb} not installed: {install}")


# --- seeds ---------------------------------------------------------------------------------------------

SEED_PURPOSES = {"encoder": 1, "heldout": 2, "bc-scene": 3, "unseen": 4, "structured": 5, "control": 6, "behaviour": 7}
"""What each reserved layout seed is for; the code is the seed's bits above 32."""


def reserved_seed(purpose: str, seed: int, index: int) -> int:
    """The layout seed of the `index`-th neutral layout for `purpose`, under the downstream `seed`.

    A run's layouts come from `ive.runs.recorder.episode_seed`, which returns 32-bit values (< 2**32); these
    are ``code * 2**32 + SeedSequence([seed, index], spawn_key=(code,))`` with ``code >= 1``, so they are
    >= 2**32 and no run, of any seed, can ever lay out the same scene.
    """
    code = SEED_PURPOSES[purpose]
    low = int(np.random.SeedSequence([seed, index], spawn_key=(code,)).generate_state(1)[0])
    return (code << 32) + low


# --- configs ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EncoderConfig:
    """The shared codec: the frozen encoder the world model reads frames through (DINOv2's place in DINO-WM)
    and the decoder that draws its tokens, trained once on a neutral frame pool and shared by every explorer.

    Attributes:
        kind: ``patch``: ive's conv patch encoder, pre-trained with the decoder as an autoencoder on the pool's
            distinct frames (neutral pick-places on reserved layouts, `reserved_seed("encoder", ...)`); ``dinov2``:
            a DINOv2 ViT (S/14 by default) loaded from `weights` (Meta's `dinov2_vits14`), only the decoder trained.
        weights: a codec file (``codec.pt`` of an earlier output) to reuse, or the DINOv2 checkpoint.
        token_dim: channels of a patch token (``patch``); DINOv2's are its width (384 for ViT-S).
        patch: pixels per patch side (16 on the 128 x 256 views: 8 x 16 = 128 tokens).
        layouts, steps_per_layout: the neutral pool: reserved layouts, random pick-places on each.
        steps, batch_size, learning_rate: the codec's training: the autoencoder's (``patch``), or the decoder's
            alone on the frozen DINOv2 tokens (``dinov2``). The default (1,800 steps of 8 frames) costs about 10 CPU
            minutes and was chosen on held-out pool layouts (BENCHMARKS.md).
    """

    kind: str = "patch"
    weights: str | None = None
    token_dim: int = 64
    patch: int = 16
    layouts: int = 60
    steps_per_layout: int = 10
    steps: int = 1800
    batch_size: int = 8
    learning_rate: float = 1e-3

    def __post_init__(self) -> None:
        if self.kind not in ("patch", "dinov2"):
            raise ConfigError(f"encoder kind must be 'patch' or 'dinov2', got {self.kind!r}")
        if self.kind == "dinov2" and not self.weights:
            raise ConfigError("a dinov2 encoder needs --encoder-weights (a dinov2_vits14 checkpoint)")
        if self.patch != 16:
            raise ConfigError(f"the patch encoder's patch is 16 pixels, got {self.patch}")
        for name in ("token_dim", "layouts", "steps_per_layout", "steps", "batch_size"):
            check_count(f"encoder.{name}", getattr(self, name))
        check_number("encoder.learning_rate", self.learning_rate, positive=True)


@dataclass(frozen=True)
class WMConfig:
    """A DINO-WM-style world model: shared frozen codec -> action-conditioned ViT predictor, and its test.

    Attributes:
        seed: the training seed (the predictor's initialisation and batches); no test set depends on it.
        data_seed: seeds what is not training: the neutral pool and test set, the train/validation split and the
            shuffled-action control's permutation.
        view: the camera view modelled (``top``).
        budget: executed transitions each explorer contributes (its first ones, split into training and
            validation); None: the smallest explorer's count.
        encoder: the shared codec (encoder and decoder).
        action_embedding: dims of the action encoding tiled onto every patch token (DINO-WM: 10).
        depth, heads, head_dim, mlp_dim, dropout: the ViT predictor (DINO-WM: 6, 16, 64, 2048, 0.1). No dropout
            by default: on one CPU thread it costs 70% more per step and validation did not miss it.
        residual: the predictor outputs a change added to the current tokens (an identity start).
        predictor_steps, predictor_batch, predictor_lr: AdamW training (DINO-WM: batch 32, 5e-4). The defaults
            (2,600 steps of 4) cost about 110 CPU seconds and beat 1,500 steps of 32 (6x the cost) on the
            validation splits of random and IVE runs (BENCHMARKS.md).
        decoder_steps, decoder_batch, decoder_lr: more training of the codec's decoder alone, its encoder frozen,
            after its training (0: none; DINO-WM's decoder: 3e-4).
        validation_fraction, validation_block: the validation split of each explorer's budget: that share of its
            blocks of `validation_block` consecutive transitions, drawn with `data_seed`.
        validate_every: predictor steps between validation losses; the best one's weights are kept.
        horizons: open-loop rollout lengths tested (1: one step ahead).
        pixel_chains: the most test chains per horizon decoded for the pixel scores (evenly spread, the same for
            every model); the token scores use every chain.
        heldout_layouts, heldout_steps_per_layout: the neutral test set (reserved layouts; transitions in which the
            robot picked something).
        checkpoint_every: training steps between checkpoints.
        lpips_weights: a torchvision VGG16 state dict for LPIPS (None: LPIPS is reported "n/a: no weights").
        lpips_linear: LPIPS's linear layers (``vgg.pth`` of the lpips package; found there when it is installed).
        examples: test transitions drawn in the figure.
    """

    seed: int = 0
    data_seed: int = 0
    view: str = "top"
    budget: int | None = None
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    action_embedding: int = 16
    depth: int = 4
    heads: int = 4
    head_dim: int = 32
    mlp_dim: int = 256
    dropout: float = 0.0
    residual: bool = True
    predictor_steps: int = 2600
    predictor_batch: int = 4
    predictor_lr: float = 1e-3
    decoder_steps: int = 0
    decoder_batch: int = 16
    decoder_lr: float = 3e-4
    validation_fraction: float = 0.15
    validation_block: int = 8
    validate_every: int = 100
    horizons: tuple[int, ...] = (1, 3)
    pixel_chains: int = 256
    heldout_layouts: int = 50
    heldout_steps_per_layout: int = 15
    checkpoint_every: int = 100
    lpips_weights: str | None = None
    lpips_linear: str | None = None
    examples: int = 4

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", _build(EncoderConfig, self.encoder, "encoder"))
        if isinstance(self.horizons, list):
            object.__setattr__(self, "horizons", tuple(self.horizons))
        if self.view not in ("top", "front"):
            raise ConfigError(f"view must be 'top' or 'front', got {self.view!r}")
        if self.budget is not None:
            check_count("budget", self.budget, 2)
        check_count("data_seed", self.data_seed, 0, 2**32 - 1)
        for name in ("action_embedding", "depth", "heads", "head_dim", "mlp_dim", "predictor_steps"):
            check_count(name, getattr(self, name))
        check_count("decoder_steps", self.decoder_steps, 0)
        for name in ("predictor_batch", "decoder_batch", "heldout_layouts", "validation_block", "validate_every"):
            check_count(name, getattr(self, name))
        for name in ("heldout_steps_per_layout", "checkpoint_every", "examples", "pixel_chains"):
            check_count(name, getattr(self, name))
        for name in ("predictor_lr", "decoder_lr"):
            check_number(name, getattr(self, name), positive=True)
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0 < self.validation_fraction < 1:
            raise ConfigError(f"validation_fraction must be in (0, 1), got {self.validation_fraction}")
        if not self.horizons or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.horizons):
            raise ConfigError(f"horizons must be whole numbers >= 1, got {self.horizons!r}")

    @property
    def rollout_horizon(self) -> int:
        """The longest open-loop rollout tested."""
        return max(self.horizons)

    @classmethod
    def tiny(cls, **changes: Any) -> WMConfig:
        """A size for CI: the codec, one predictor and its test in seconds on one CPU thread."""
        encoder = EncoderConfig(token_dim=32, layouts=3, steps_per_layout=5, steps=20, batch_size=8)
        base = cls(
            encoder=encoder, depth=1, heads=2, head_dim=16, mlp_dim=64, predictor_steps=60, predictor_batch=16,
            predictor_lr=2e-3, validation_block=4, validate_every=20, horizons=(1, 2), heldout_layouts=2,
            heldout_steps_per_layout=4, checkpoint_every=20, examples=2,
        )  # fmt: skip
        return replace(base, **changes)


# --- saving and loading ----------------------------------------------------------------------------------

C = TypeVar("C", bound="DataclassInstance")


def config_dict(config: Any) -> dict[str, Any]:
    """The config as JSON-ready data."""
    return json.loads(json.dumps(asdict(config)))


def save_config(config: Any, path: Path, extra: dict[str, Any] | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**config_dict(config), **(extra or {})}, indent=2) + "\n")


def claim_output(out: Path, config: Any, runs: list[str], budget: int, job: str) -> None:
    """Write ``out/config.json`` for a job on `runs`, or check that the one there is this job's, so that a
    rerun resumes it and never mixes two jobs in one directory (DownstreamError if it differs)."""
    record = {**config_dict(config), "runs": runs, "resolved_budget": budget}
    path = Path(out) / "config.json"
    if path.is_file():
        try:
            existing = json.loads(path.read_text())
        except json.JSONDecodeError:
            existing = None
        if existing != record:
            raise DownstreamError(f"{out} holds another {job} job (its config.json differs): choose another --out")
        return
    save_config(config, path, {"runs": runs, "resolved_budget": budget})


def load_config(config_type: type[C], path: Path) -> C:
    """The config `save_config` wrote (extra keys it added are ignored)."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ConfigError(f"cannot read {path}: {error}") from None
    names = {f.name for f in fields(config_type)}
    return _build(config_type, {k: v for k, v in record.items() if k in names}, config_type.__name__)


def _build(config_type: type, record: dict[str, Any], what: str) -> Any:
    names = {f.name for f in fields(config_type)}
    unknown = set(record) - names
    if unknown:
        raise ConfigError(f"{what}: unknown fields {sorted(unknown)}; expected some of {sorted(names)}")
    try:
        return config_type(**record)
    except TypeError as error:
        raise ConfigError(f"{what}: {error}") from None
