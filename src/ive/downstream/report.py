"""Tables (Markdown) and figures (PNG, drawn on `matplotlib.figure.Figure`, never pyplot) of the downstream results.

`wm_table` / `bc_table` write one row per explorer run; `summary_table` writes the paper's Tables 1 and 2
(mean +- sd over seeds, per method) from many; `wm_figure` is a grid of predicted vs true frames and
`bc_figure` the goal images beside the scenes the policy reached. Knows nothing of torch or training.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .data import NeutralSet


def fmt(value: Any, digits: int = 3, sd: Any = None) -> str:
    """A cell: a number to `digits` places (with +- sd when given), a string as it is, '-' for nothing."""
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    text = f"{value:.{digits}f}"
    if sd is not None and not (isinstance(sd, float) and math.isnan(sd)):
        text += f" ± {sd:.{digits}f}"
    return text


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


# --- world model ----------------------------------------------------------------------------------------------

WM_HEADER = (
    "explorer", "transitions (picked)", "SSIM", "copy SSIM", "decoder ceiling SSIM", "PSNR", "copy PSNR",
    "SSIM changed px (pred / copy / ceiling)", "token MSE (pred / copy)", "skill 1-MSE/MSE_copy", "LPIPS",
    "train + test s",
)  # fmt: skip


def wm_row(row: Mapping[str, Any]) -> list[str]:
    return [
        row["label"],
        f"{row['budget']} ({row['picked']})",
        fmt(row["pred_ssim"], 3, row.get("pred_ssim_sd")),
        fmt(row["copy_ssim"]),
        fmt(row["ceiling_ssim"]),
        fmt(row["pred_psnr"], 2),
        fmt(row["copy_psnr"], 2),
        f"{fmt(row['pred_ssim_changed'])} / {fmt(row['copy_ssim_changed'])} / {fmt(row['ceiling_ssim_changed'])}",
        f"{fmt(row['pred_token_mse'], 4)} / {fmt(row['copy_token_mse'], 4)}",
        fmt(row["skill"]),
        fmt(row["pred_lpips"]),
        fmt(row["wall_seconds"], 0),
    ]


def wm_table(rows: Sequence[Mapping[str, Any]], shared: Mapping[str, Any], path: Path) -> Path:
    """The world models' test on the shared held-out set, one row per explorer run."""
    held = shared.get("heldout", {})
    note = (
        f"World model (DINO-WM style), next-frame prediction on {held.get('transitions', '?')} neutral held-out "
        f"transitions ({held.get('layouts', '?')} unused layouts); {shared.get('budget', '?')} executed transitions "
        f"per explorer. 'copy' repeats the frame before; the ceiling decodes the true next tokens.\n\n"
    )
    path.write_text(note + markdown(WM_HEADER, [wm_row(r) for r in rows]))
    return path


def wm_figure(heldout: NeutralSet, predictions: Mapping[str, np.ndarray], examples: Sequence[int], path: Path) -> Path:
    """Rows of held-out transitions: the frame before, the true frame after, each explorer's decoded prediction.
    A red box marks where the interaction changed the scene."""
    from matplotlib.figure import Figure

    columns = 2 + len(predictions)
    figure = Figure(figsize=(2.6 * columns, 1.5 * max(1, len(examples)) + 0.4), layout="constrained")
    axes = figure.subplots(max(1, len(examples)), columns, squeeze=False)
    titles = ["before", "true after", *(f"{label}" for label in predictions)]
    for r, index in enumerate(examples):
        box = _changed_box(heldout.before[index], heldout.after[index])
        images = [heldout.before[index], heldout.after[index], *(p[index] for p in predictions.values())]
        for c, image in enumerate(images):
            ax = axes[r][c]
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


# --- policy ---------------------------------------------------------------------------------------------------

BC_HEADER = (
    "explorer", "transitions", "goal success", "rate", "achieved tasks (no goal)", "entropy (nats)",
    "train steps", "train + test s",
)  # fmt: skip


def bc_row(row: Mapping[str, Any]) -> list[str]:
    goal, free = row.get("goal") or {}, row.get("free") or {}
    successes = goal.get("successes")
    trials = goal.get("trials")
    steps = "/".join(str((row.get(v) or {}).get("train_steps", "-")) for v in ("goal", "free") if row.get(v))
    return [
        row["label"],
        str(row["budget"]),
        f"{successes}/{trials}" if successes is not None else "-",
        fmt(100 * successes / trials, 1) + "%" if successes is not None and trials else "-",
        str(free.get("achieved_tasks", "-")),
        fmt(free.get("entropy")),
        steps or "-",
        fmt(row.get("wall_seconds"), 0),
    ]


def bc_table(rows: Sequence[Mapping[str, Any]], shared: Mapping[str, Any], path: Path) -> Path:
    scene = shared.get("scene", {})
    note = (
        f"Diffusion Policy: {scene.get('goals', '?')} goals x {scene.get('trials', '?')} trials from one fixed scene "
        f"(reserved layout seed {scene.get('seed', '?')}); success when the evaluation graph equals the goal's "
        f"within {scene.get('max_actions', '?')} pick-places. The goal-free policy: distinct graphs other than the "
        f"start reached in {scene.get('free_rollouts', '?')} rollouts of {scene.get('free_actions', '?')} "
        f"pick-places, and the entropy of the graphs visited. {shared.get('budget', '?')} executed transitions per "
        f"explorer.\n\n"
    )
    path.write_text(note + markdown(BC_HEADER, [bc_row(r) for r in rows]))
    return path


def bc_figure(
    start: np.ndarray, goals: Sequence[Mapping[str, Any]], reached: Mapping[str, Sequence[np.ndarray]], path: Path
) -> Path:
    """The start scene, each goal image, and per explorer the scene its policy reached on the goal's first trial."""
    from matplotlib.figure import Figure

    rows = len(goals)
    columns = 2 + len(reached)
    figure = Figure(figsize=(2.6 * columns, 1.5 * max(1, rows) + 0.5), layout="constrained")
    axes = figure.subplots(max(1, rows), columns, squeeze=False)
    for r, goal in enumerate(goals):
        images = [start, goal["image"], *(frames[r] for frames in reached.values())]
        titles = ["start", "goal", *reached]
        for c, image in enumerate(images):
            ax = axes[r][c]
            ax.imshow(image)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=8)
            if c == 1:
                ax.set_xlabel("\n".join(goal["skills"]), fontsize=5)
            if c >= 2 and goal.get("success", {}).get(titles[c]) is not None:
                ok = goal["success"][titles[c]]
                ax.set_xlabel("reached" if ok else "not reached", fontsize=6, color="green" if ok else "red")
    figure.savefig(path, dpi=110)
    return path


# --- over seeds -----------------------------------------------------------------------------------------------


def mean_sd(values: Sequence[float | None]) -> tuple[float | None, float | None, int]:
    present = [float(v) for v in values if isinstance(v, int | float) and math.isfinite(v)]
    if not present:
        return None, None, 0
    sd = float(np.std(present, ddof=1)) if len(present) > 1 else None
    return float(np.mean(present)), sd, len(present)


SUMMARY_WM = (
    ("pred_ssim", "WM SSIM", 3),
    ("copy_ssim", "copy SSIM", 3),
    ("ceiling_ssim", "decoder ceiling SSIM", 3),
    ("pred_ssim_changed", "SSIM changed px", 3),
    ("copy_ssim_changed", "copy SSIM changed px", 3),
    ("skill", "skill (1-MSE/MSE_copy)", 3),
    ("wall_seconds", "WM train + test s", 0),
)
SUMMARY_BC = (
    ("goal_success_rate", "BC success %", 1),
    ("goal_successes", "BC successes (of trials)", 1),
    ("achieved_tasks", "achieved tasks (no goal)", 1),
    ("entropy", "entropy (nats)", 3),
    ("wall_seconds", "BC train + test s", 0),
)


def flatten_bc(row: Mapping[str, Any]) -> dict[str, Any]:
    goal, free = row.get("goal") or {}, row.get("free") or {}
    flat: dict[str, Any] = {"label": row["label"], "method": row["method"], "seed": row["seed"]}
    if goal:
        flat["goal_successes"] = goal["successes"]
        flat["goal_trials"] = goal["trials"]
        flat["goal_success_rate"] = 100 * goal["successes"] / goal["trials"]
    if free:
        flat["achieved_tasks"] = free["achieved_tasks"]
        flat["entropy"] = free["entropy"]
    flat["wall_seconds"] = row.get("wall_seconds")
    return flat


def summary_table(
    wm_rows: Sequence[Mapping[str, Any]], bc_rows: Sequence[Mapping[str, Any]], methods: Sequence[str]
) -> str:
    """One row per method: the WM and BC figures as mean +- sd over its seeds (the paper's Tables 1 and 2)."""
    return markdown(*summary_cells(wm_rows, bc_rows, methods))


def summary_cells(
    wm_rows: Sequence[Mapping[str, Any]], bc_rows: Sequence[Mapping[str, Any]], methods: Sequence[str]
) -> tuple[list[str], list[list[str]]]:
    """`summary_table`'s header and rows as cells (for the Markdown table and the HTML report)."""
    flat_bc = [flatten_bc(r) for r in bc_rows]
    columns = [(wm_rows, c) for c in SUMMARY_WM if wm_rows] + [(flat_bc, c) for c in SUMMARY_BC if bc_rows]
    header = ["method", "seeds", *(label for _, (_, label, _) in columns)]
    body = []
    for method in methods:
        seeds = sorted({r["seed"] for r in [*wm_rows, *flat_bc] if r["method"] == method})
        cells = [method, ",".join(map(str, seeds))]
        for rows, (key, _, digits) in columns:
            mean, sd, _count = mean_sd([r.get(key) for r in rows if r["method"] == method])
            cells.append(fmt(mean, digits, sd))
        body.append(cells)
    return header, body
