"""A run's metrics and plots, computed from its store: metrics.json, growth.png, entropy.png.

The metrics are those of `ive.metrics` (the paper's Appendix A) on the **evaluation** scene graphs,
never the agent's own; the action of an interaction is its pick cell > place cell, the same for every
method. Everything here is recomputable from `ive runs steps DIR`.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Hashable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ive.metrics import Step, state_entropy, summarize, visited_states
from ive.runs.config import ExploreConfig
from ive.runs.store import CycleRecord, EpisodeRecord, RunStore, StepRecord
from ive.scene.graph import SceneGraph, parse_recorded

METRICS_FILE = "metrics.json"
"""The run's metrics, in its run directory (`write_metrics`, `read_metrics`)."""

FALLBACK_SOURCE = "failed:arrange"
"""A cycle's source when no module produced a usable plan and the loop's fallback arranged an object."""


def fallback_cycles(cycles: Sequence[CycleRecord]) -> int:
    """Cycles that ran the fallback because the modules produced no usable plan (`FALLBACK_SOURCE`)."""
    return sum(1 for cycle in cycles if cycle.record.get("source") == FALLBACK_SOURCE)


def failure_counts(store: RunStore) -> dict[str, int]:
    """What a run's summary line shows of its failures, from its store (also for a run that stopped or has
    no interactions yet): interactions, failed skills, model calls, failed model calls, fallback cycles."""
    steps = list(store.steps())
    totals = store.call_totals()
    return {
        "interactions": len(steps),
        "failures": sum(1 for s in steps if not s.succeeded),
        "model_calls": totals["model_calls"],
        "failed_model_calls": totals["failed_model_calls"],
        "model_fallback_cycles": fallback_cycles(list(store.cycles())),
    }


def interactions_of(steps: Sequence[StepRecord], episodes: Sequence[EpisodeRecord]) -> list[Step]:
    """The run as metric interactions: (evaluation graph before, action, evaluation graph after, episode)."""
    starts = {e.episode: parse_recorded(e.eval_graph) for e in episodes}
    interactions = []
    previous: tuple[int, SceneGraph] | None = None
    for step in steps:
        after = parse_recorded(step.eval_graph)
        before = previous[1] if previous is not None and previous[0] == step.episode else starts[step.episode]
        interactions.append(Step(before, step.action_key, after, step.episode))
        previous = (step.episode, after)
    return interactions


def entropy_curve(interactions: list[Step]) -> list[float]:
    """State entropy of the visits so far, after each interaction (nats)."""
    curve = []
    for i in range(1, len(interactions) + 1):
        curve.append(state_entropy(visited_states(interactions[:i])))
    return curve


def compute_metrics(store: RunStore, config: ExploreConfig) -> dict[str, Any]:
    """The metrics of the run in `store` (see `metrics_of`); its method name is the one the store records."""
    steps, cycles, episodes = list(store.steps()), list(store.cycles()), list(store.episodes())
    method, stopped = store.get_meta("method", ""), stopped_message(store)
    return metrics_of(config, steps, cycles, episodes, store.call_totals(), method=method, stopped=stopped)


def metrics_at(store: RunStore, interactions: int) -> dict[str, Any]:
    """The Appendix A metrics (unique scene graphs, entropy, information gain, count-based empowerment) of
    the run's first `interactions` interactions, on its evaluation graphs: what a comparison at an equal
    budget reads of a longer run (the paper also compares people with IVE over the first 50 transitions)."""
    steps: list[StepRecord] = []
    for step in store.steps():
        if len(steps) == interactions:
            break
        steps.append(step)
    return summarize(interactions_of(steps, list(store.episodes()))).to_dict()


def stopped_message(store: RunStore) -> str | None:
    """Why the run in `store` stopped before its budget when it was asked to (a limit reached), or None."""
    stopped = store.get_meta("stopped")
    if not isinstance(stopped, dict):
        return None
    return str(stopped.get("message") or "") or None


def metrics_of(
    config: ExploreConfig,
    steps: Sequence[StepRecord],
    cycles: Sequence[CycleRecord],
    episodes: Sequence[EpisodeRecord],
    call_totals: Mapping[str, Any],
    method: str = "",
    stopped: str | None = None,
) -> dict[str, Any]:
    """The metrics of a run from its records (for a caller that has read them already): Appendix A on the
    evaluation graphs, new unique graphs per interaction, failures, time by phase, model-call totals and
    model failures (``failed_model_calls``; ``model_fallback_cycles``, cycles with no usable plan), which
    implementation or backend each module used (``modules``), the run's limits and, for a run that stopped
    at one, why (``stopped``; None for a run that went to its budget).
    `method` is the run's method name (`ive.methods.method_name`), as its store's meta records it."""
    interactions = interactions_of(steps, episodes)
    if not interactions:
        raise ValueError("the run has no interactions yet: nothing to summarise")
    summary = summarize(interactions).to_dict()
    seen: set[Hashable] = set()  # the metrics' states: evaluation graphs
    started: set[int] = set()
    new = 0  # interactions that led to a graph never visited before (episode starts count as visited)
    for interaction in interactions:
        if interaction.episode not in started:
            started.add(interaction.episode)
            seen.add(interaction.state)
        new += interaction.next_state not in seen
        seen.add(interaction.next_state)
    failures = [s for s in steps if not s.succeeded]
    phases: Counter[str] = Counter()
    for cycle in cycles:
        phases.update(cycle.record.get("seconds", {}))
    wall = sum(s.seconds for s in steps)
    agent_graphs = {s.agent_graph for s in steps if s.agent_graph}
    return {
        "method": method,
        "offline": config.offline,
        "model": config.agent.model_label,
        "modules": dict(getattr(config.agent, "modules", {}) or {}),
        "limits": {name: getattr(config.agent, name) for name in type(config.agent).limit_fields},
        "stopped": stopped,
        "preset": config.world.preset,
        "oracle": config.world.oracle,
        "seed": config.seed,
        **summary,
        "new_unique_per_interaction": new / len(interactions),
        "entropy_curve": entropy_curve(interactions),
        "agent_unique_scene_graphs": len(agent_graphs),
        "failures": len(failures),
        "failure_kinds": dict(Counter(s.outcome.get("failure") or "unknown" for s in failures)),
        "cycles": len(cycles),
        "wall_s": wall,
        "seconds_per_interaction": wall / len(steps),
        "seconds_by_phase": dict(phases),
        **call_totals,
        "model_fallback_cycles": fallback_cycles(cycles),
    }


def write_metrics(out: Path, config: ExploreConfig, store: RunStore) -> tuple[dict[str, Any], list[Path]]:
    """Write metrics.json and the plots of the run in `store` into its run directory `out`; returns the
    metrics and plot paths. `store` is the run's open store (the caller's connection, not a second one)."""
    metrics = compute_metrics(store, config)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics, [plot_growth(metrics, out / "growth.png"), plot_entropy(metrics, out / "entropy.png")]


def read_metrics(run_dir: Path) -> dict[str, Any] | None:
    """The metrics.json of the run directory `run_dir` as `write_metrics` wrote it, or None when there
    is no such file or it does not hold valid JSON (a run still going, or one killed while writing it).

    Other errors (an unreadable file, bytes that are not UTF-8) propagate, as they would from reading it.
    """
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None


def plot_growth(metrics: dict[str, Any], path: Path) -> Path:
    title = f"Unique evaluation scene graphs ({metrics['method']}, seed {metrics['seed']})"
    return _plot_curve(metrics["growth_curve"], "unique scene graphs", title, "tab:blue", metrics["method"], path)


def plot_entropy(metrics: dict[str, Any], path: Path) -> Path:
    title = f"Entropy of visited evaluation graphs ({metrics['method']})"
    return _plot_curve(metrics["entropy_curve"], "state entropy (nats)", title, "tab:orange", metrics["method"], path)


def _plot_curve(curve: Sequence[float], ylabel: str, title: str, colour: str, label: str, path: Path) -> Path:
    """One curve over interactions 1..n, saved as a small PNG (on a `Figure` of its own: no pyplot, no backend)."""
    from matplotlib.figure import Figure  # here, not at import: importing ive loads no matplotlib

    figure = Figure(figsize=(5, 3.2), dpi=120)
    axes = figure.subplots()
    axes.plot(range(1, len(curve) + 1), curve, color=colour, label=label)
    axes.set_xlabel("interactions")
    axes.set_ylabel(ylabel)
    axes.set_title(title, fontsize=9)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path)
    return path
