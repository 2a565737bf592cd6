"""The world model's table (Markdown) and figure (PNG, on `matplotlib.figure.Figure`, never pyplot), led by what
copying the frame cannot win: the token skill and SSIM over the changed pixels, with the copy and shuffled-action
controls beside every number. Knows nothing of torch or training: it reads the rows `ive.downstream.wm` writes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .data import TransitionSet
from .report import fmt, markdown


def horizon_scores(row: Mapping[str, Any], horizon: int | str) -> Mapping[str, Any]:
    """One horizon's scores of a row (``row["test"]["horizons"][h]``; empty when it was not tested)."""
    return ((row.get("test") or {}).get("horizons") or {}).get(str(horizon)) or {}


def wm_header(horizons: Sequence[int]) -> list[str]:
    header = ["explorer", "train / val (picked)"]
    for h in horizons:
        header += [
            f"token skill h={h} (shuffled)",
            f"SSIM changed px h={h} (copy / shuffled / ceiling)",
            f"token MSE h={h} (copy)",
        ]
    header += [
        f"SSIM h={horizons[0]} (copy / ceiling)",
        f"PSNR h={horizons[0]} (copy)",
        "best val step",
        "train + test s",
    ]
    return header


def wm_cells(row: Mapping[str, Any], horizons: Sequence[int]) -> list[str]:
    training = row.get("training") or {}
    cells = [
        row["label"],
        f"{training.get('train_transitions', '?')} / {training.get('validation_transitions', '?')} ({row['picked']})",
    ]
    for h in horizons:
        s = horizon_scores(row, h)
        if not s.get("chains"):
            cells += ["-", "-", "-"]
            continue
        cells += [
            f"**{fmt(s['skill'])}** ({fmt(s['shuffled_skill'])})",
            f"**{fmt(s['pred_ssim_changed'])}** ({fmt(s['copy_ssim_changed'])} / {fmt(s['shuffled_ssim_changed'])} / "
            f"{fmt(s['ceiling_ssim_changed'])})",
            f"{fmt(s['pred_token_mse'], 4)} ({fmt(s['copy_token_mse'], 4)})",
        ]
    first = horizon_scores(row, horizons[0])
    cells += [
        f"{fmt(first.get('pred_ssim'))} ({fmt(first.get('copy_ssim'))} / {fmt(first.get('ceiling_ssim'))})",
        f"{fmt(first.get('pred_psnr'), 2)} ({fmt(first.get('copy_psnr'), 2)})",
        str(training.get("best_step", "-")),
        fmt(row.get("wall_seconds"), 0),
    ]
    return cells


def wm_table(rows: Sequence[Mapping[str, Any]], shared: Mapping[str, Any], path: Path) -> Path:
    """The world models on the neutral test set, one row per explorer run, per horizon."""
    horizons = [int(h) for h in shared.get("horizons", [1])]
    held = shared.get("heldout", {})
    codec = shared.get("codec", {})
    chains = ", ".join(f"h={h}: {horizon_scores(rows[0], h).get('chains', 0)}" for h in horizons) if rows else ""
    note = (
        f"World model (DINO-WM style) on {held.get('transitions', '?')} neutral test transitions "
        f"({held.get('layouts', '?')} reserved layouts; chains {chains}), open-loop rollouts of h interactions; "
        f"{shared.get('budget', '?')} executed transitions per explorer, split into training and validation (the "
        f"checkpoint of the lowest validation loss is tested). One {codec.get('kind', '?')} codec shared by every "
        f"explorer ({codec.get('frames', '?')} neutral frames). Token skill = 1 - MSE_pred / MSE_copy (copy: the "
        f"chain's first frame; > 0 beats copying); shuffled: the same model with the actions permuted across the "
        f"test set; ceiling: the true tokens decoded.\n\n"
    )
    path.write_text(note + markdown(wm_header(horizons), [wm_cells(r, horizons) for r in rows]))
    return path


def wm_figure(
    test: TransitionSet, panels: Mapping[int, tuple[np.ndarray, Mapping[str, np.ndarray]]], path: Path
) -> Path:
    """Per horizon h, rows of test chains: the first frame, the true frame h interactions later, and the decoded
    frames of `panels` (the decoder's ceiling, each explorer's open-loop prediction). A red box marks where the chain
    changed the scene."""
    from matplotlib.figure import Figure

    labels = list(next(iter(panels.values()))[1]) if panels else []
    columns = 2 + len(labels)
    rows = [(h, r) for h, (starts, _) in panels.items() for r in range(len(starts))]
    figure = Figure(figsize=(2.6 * columns, 1.5 * max(1, len(rows)) + 0.4), layout="constrained")
    axes = figure.subplots(max(1, len(rows)), columns, squeeze=False)
    for line, (h, r) in enumerate(rows):
        starts, predictions = panels[h]
        first, truth = test.before[starts[r]], test.after[starts[r] + h - 1]
        box = _changed_box(first, truth)
        images = [first, truth, *(predictions[label][r] for label in labels)]
        titles = ["start", f"true after {h}", *(f"{label} ({h})" for label in labels)]
        for c, image in enumerate(images):
            ax = axes[line][c]
            ax.imshow(image)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=8)
            if box is not None:
                (r0, c0), (r1, c1) = box
                ax.add_patch(_rectangle(c0, r0, c1 - c0, r1 - r0))
    figure.savefig(path, dpi=110)
    return path


def _changed_box(before: np.ndarray, after: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]] | None:
    changed = np.abs(after.astype(np.int16) - before.astype(np.int16)).max(axis=-1) > 12
    if not changed.any():
        return None
    rows, cols = np.nonzero(changed)
    return (int(rows.min()), int(cols.min())), (int(rows.max()) + 1, int(cols.max()) + 1)


def _rectangle(x: float, y: float, width: float, height: float) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.5, y - 0.5), width, height, fill=False, edgecolor="red", linewidth=1.0)
