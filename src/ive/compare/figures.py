"""A comparison's figures, growth and entropy curves (mean ± sd over seeds) and metric bars, drawn on
`matplotlib.figure.Figure` so no pyplot state or backend is touched; this module knows nothing of jobs or tables."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .aggregate import METRICS, MethodSummary

PALETTE = tuple(to_rgb(colour) for colour in matplotlib.color_sequences["tab10"])
"""One colour per method, in the order the methods were named (the first, usually IVE, is tab:blue)."""


def method_colours(methods: Sequence[str]) -> dict[str, tuple[float, float, float]]:
    return {method: PALETTE[i % len(PALETTE)] for i, method in enumerate(methods)}


def plot_comparison(summaries: Sequence[MethodSummary], out: Path) -> list[Path]:
    """Growth of unique scene graphs, entropy over interactions, and metric bars, as PNG and SVG in `out`."""
    finished = [s for s in summaries if s.runs]
    if not finished:
        return []
    colours = method_colours([s.method for s in summaries])
    paths = []
    for stem, attribute, ylabel, title in (
        ("growth", "growth_curves", "unique scene graphs", "Unique scene graphs over interactions"),
        ("entropy", "entropy_curves", "state entropy (nats)", "Entropy of visited scene graphs"),
    ):
        figure = _plot_curves(finished, colours, attribute, ylabel, title)
        paths += _save(figure, out / stem)
    paths += _save(_plot_bars(finished, colours), out / "bars")
    for oracle in dict.fromkeys(name for s in finished for name in s.oracle_growth):
        curves = [replace(s, growth_curves=s.oracle_growth.get(oracle, ())) for s in finished]
        title = f"Unique scene graphs over interactions, {oracle} oracle"
        paths += _save(
            _plot_curves(curves, colours, "growth_curves", "unique scene graphs", title), out / f"growth-{oracle}"
        )
    return paths


def _plot_curves(summaries, colours, attribute: str, ylabel: str, title: str) -> Figure:
    figure = Figure(figsize=(6.4, 4.0), dpi=130)
    axes = figure.subplots()
    seeds = max(s.runs for s in summaries)
    for s in summaries:
        curves = [c for c in getattr(s, attribute) if c]
        if not curves:
            continue
        length = min(len(c) for c in curves)
        data = np.array([c[:length] for c in curves], dtype=float)
        x = np.arange(1, length + 1)
        mean = data.mean(axis=0)
        axes.plot(x, mean, color=colours[s.method], linewidth=2.0, label=f"{s.method} (n={len(curves)})")
        if len(curves) > 1:
            sd = data.std(axis=0, ddof=1)
            axes.fill_between(x, np.maximum(mean - sd, 0), mean + sd, color=colours[s.method], alpha=0.22)
    axes.set_xlabel("interactions")
    axes.set_ylabel(ylabel)
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    band = " (mean ± sd over seeds)" if seeds > 1 else ""
    axes.set_title(title + band, fontsize=10)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, loc="upper left")
    figure.tight_layout()
    return figure


def _plot_bars(summaries, colours) -> Figure:
    figure = Figure(figsize=(3.0 * len(METRICS), 3.6), dpi=130)
    axes = figure.subplots(1, len(METRICS))
    names = [s.method for s in summaries]
    x = np.arange(len(names))
    for ax, (key, label) in zip(np.atleast_1d(axes), METRICS.items(), strict=True):
        means = [s.metrics[key].mean if s.metrics[key].mean is not None else 0.0 for s in summaries]
        upper = [s.metrics[key].sd or 0.0 for s in summaries]
        lower = [min(sd, mean) for sd, mean in zip(upper, means, strict=True)]  # the metrics are non-negative
        bar_colours = [colours[n] for n in names]
        ax.bar(x, means, yerr=[lower, upper], capsize=3, color=bar_colours, edgecolor="black", linewidth=0.5)
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        ax.set_title(label + ("" if key == "unique_scene_graphs" else " (nats)"), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        for xi, s in zip(x, summaries, strict=True):
            if s.metrics[key].mean is None:
                ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=7)
    figure.tight_layout()
    return figure


def _save(figure: Figure, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    for path in paths:
        figure.savefig(path, metadata={"Date": None} if path.suffix == ".svg" else None)
    return paths
