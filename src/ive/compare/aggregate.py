"""A comparison's numbers, each method's Appendix A metrics, costs and curves over its seeds and their ratios to
the baselines, read from the run directories; this module knows nothing of how runs are scheduled, tables or figures.

The metrics are those each run wrote to its metrics.json (`ive.runs.summary`); a run without one is
unfinished and left out of the aggregate. Runs of different lengths (people finish when they like) are
compared at an equal budget: the shortest common one, and the paper's first 50 interactions (over the
runs that have 50), read from the run stores (`ive.runs.summary.metrics_at`); each run's whole length
is reported beside. People's sessions are grouped by mode (``human-novice``, ...), one per participant.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.recorder import CONFIG_FILE, STORE_FILE
from ive.runs.store import RunStore, RunStoreError
from ive.runs.summary import metrics_at, read_metrics

from .jobs import FAILED, RANDOM_METHOD, RL_METHODS, CompareError, JobResult

COMPARISON_FILE = "comparison.json"
"""The comparison's record in OUT: its settings and each job's status, rewritten as jobs finish."""

METRICS: dict[str, str] = {
    "unique_scene_graphs": "unique scene graphs",
    "state_entropy": "entropy",
    "information_gain": "information gain",
    "empowerment": "empowerment (count-based)",
    "empowerment_sampled": "empowerment (sampled)",
}
"""The Appendix A metrics the table and the bars report (entropies in nats), in the paper's order. The
count-based empowerment is estimated from the transitions the agent took; the sampled one from K shared
skills executed from sampled visited states (`ive.methods.evaluate`), under the run's own oracle."""

ORACLE_METRICS: dict[str, str] = {
    "unique_scene_graphs": "unique",
    "state_entropy": "entropy",
    "empowerment_sampled": "empowerment (sampled)",
}
"""What the table reports under every evaluation oracle (`ive runs evaluate`, metrics.json's ``oracles``)."""

BUDGET_METRICS = ("unique_scene_graphs", "state_entropy", "information_gain", "empowerment")
"""The metrics a run's store gives at any budget; sampled empowerment is of whole runs only."""

PAPER_BUDGET = 50
"""The paper's second comparison of people with IVE: over the first 50 transitions."""

HUMAN_PREFIX = "human-"
"""How the methods of people's sessions are named (``human-novice``, ``human-expert``, ``human-hand``)."""

COSTS: dict[str, str] = {
    "model_calls": "model calls",
    "prompt_tokens": "prompt tokens",
    "completion_tokens": "completion tokens",
    "cost_usd": "cost (USD)",
    "seconds_per_interaction": "s / interaction",
}
"""What a method costs per run: the model backend's accounting and the wall clock."""


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation over seeds (`sd` is None with fewer than two values)."""

    mean: float | None
    sd: float | None
    n: int

    @classmethod
    def of(cls, values: Iterable[float | None]) -> Stat:
        present = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
        if not present:
            return cls(None, None, 0)
        sd = float(np.std(present, ddof=1)) if len(present) > 1 else None
        return cls(float(np.mean(present)), sd, len(present))


@dataclass(frozen=True)
class BudgetStats:
    """A method's runs over their first `interactions` interactions: the metrics (mean ± sd over the runs
    that have that many; each `Stat.n` says how many) and how many runs were too short for it (`short`)."""

    interactions: int
    metrics: Mapping[str, Stat]
    short: int = 0


@dataclass(frozen=True)
class MethodSummary:
    """One method over its finished seeds (a person's mode: over its participants): the metrics, their ratios
    to the baselines, costs and curves.

    `metrics` are at `budget` interactions when the comparison's runs differ in length (None: every run has
    the same length, and `metrics` are of the whole runs, as `whole` always is); `budgets` holds the further
    budgets compared (the paper's first 50). `lengths` are the runs' interactions, `interactions` their mean
    ± sd. `ratios[reference][metric]` is the ratio of means at the same budget (None when the reference's mean
    is 0 or missing).
    """

    method: str
    seeds: tuple[int, ...]
    metrics: Mapping[str, Stat]
    costs: Mapping[str, Stat]
    ratios: Mapping[str, Mapping[str, float | None]]
    growth_curves: tuple[tuple[float, ...], ...]
    entropy_curves: tuple[tuple[float, ...], ...]
    oracles: Mapping[str, Mapping[str, Stat]] = field(default_factory=dict)
    oracle_growth: Mapping[str, tuple[tuple[float, ...], ...]] = field(default_factory=dict)
    interactions: Stat = Stat(None, None, 0)
    budget: int | None = None
    whole: Mapping[str, Stat] = field(default_factory=dict)
    budgets: tuple[BudgetStats, ...] = ()
    participants: tuple[str, ...] = ()
    lengths: tuple[int, ...] = ()

    @property
    def runs(self) -> int:
        return len(self.seeds)

    @property
    def people(self) -> bool:
        """Whether the runs are people's sessions (n counts participants, not seeds)."""
        return self.method.startswith(HUMAN_PREFIX)


@dataclass(frozen=True)
class ComparisonResult:
    """A comparison directory after `compare`: what became of each job, the summaries and the files written."""

    out: Path
    jobs: tuple[JobResult, ...]
    summaries: tuple[MethodSummary, ...]
    table_md: Path
    table_csv: Path
    figures: tuple[Path, ...]

    @property
    def failed(self) -> tuple[JobResult, ...]:
        return tuple(job for job in self.jobs if job.status == FAILED)


@dataclass(frozen=True)
class Comparison:
    """A comparison directory as `comparison.json` describes it: its settings and each job's record."""

    out: Path
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    preset: str | None
    episode_length: int
    backend: str
    jobs: tuple[dict[str, Any], ...]
    header: Mapping[str, Any]

    def run_dirs(self) -> list[tuple[str, int, Path]]:
        return [(job["method"], int(job["seed"]), self.out / job["dir"]) for job in self.jobs]


def load_comparison(out: Path) -> Comparison:
    """Read `out/comparison.json`; raises CompareError when `out` is not a comparison directory."""
    path = Path(out) / COMPARISON_FILE
    if not path.is_file():
        raise CompareError(f"no {COMPARISON_FILE} in {out}: is it a directory written by `ive compare`?")
    try:
        record = json.loads(path.read_text())
        return Comparison(
            out=Path(out),
            methods=tuple(record["methods"]),
            seeds=tuple(record["seeds"]),
            steps=int(record["steps"]),
            preset=record.get("preset"),
            episode_length=int(record.get("episode_length", 100)),
            backend=record.get("backend", "process"),
            jobs=tuple(record["jobs"]),
            header={k: v for k, v in record.items() if k != "jobs"},
        )
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise CompareError(f"{path} is not a readable comparison record: {error}") from None


def summarize_comparison(out: Path) -> tuple[Comparison, list[MethodSummary]]:
    """The comparison in `out` and its per-method summaries, recomputed from the run directories."""
    comparison = load_comparison(out)
    return comparison, summarize_runs(comparison.run_dirs(), comparison.methods)


def summarize_runs(runs: Sequence[tuple[str, int, Path]], methods: Sequence[str]) -> list[MethodSummary]:
    """Aggregate the finished runs (those with metrics.json) of each method over its seeds."""
    return summarize_metrics(runs, load_run_metrics(runs), methods)


def load_run_metrics(runs: Iterable[tuple[str, int, Path]]) -> dict[Path, dict[str, Any]]:
    """Each run's metrics.json by run directory; runs without a file, or with an unreadable one, are left out."""
    loaded: dict[Path, dict[str, Any]] = {}
    for _, _, run_dir in runs:
        metrics = read_metrics(Path(run_dir))
        if metrics is not None:
            loaded[Path(run_dir)] = metrics
    return loaded


def summarize_metrics(
    runs: Sequence[tuple[str, int, Path]], metrics: Mapping[Path, Mapping[str, Any]], methods: Sequence[str]
) -> list[MethodSummary]:
    """`summarize_runs` from metrics already read (`load_run_metrics`): runs missing from `metrics` are unfinished,
    and so are runs that stopped at a limit of their model calls (``stopped``): neither is aggregated.

    When the runs differ in length, every method is compared at the shortest run's budget (`metrics`), and
    also over the paper's first 50 interactions where some run is longer (`budgets`), each read from the run
    stores; `whole` keeps each run at its own length."""
    by_method: dict[str, list[tuple[int, Mapping[str, Any], Path]]] = {m: [] for m in methods}
    for method, seed, run_dir in runs:
        if Path(run_dir) in metrics and not metrics[Path(run_dir)].get("stopped"):
            by_method.setdefault(method, []).append((seed, metrics[Path(run_dir)], Path(run_dir)))
    lengths = [_length(r) for records in by_method.values() for _, r, _ in records]
    budget = min(lengths) if len(set(lengths)) > 1 else None
    people = any(m.startswith(HUMAN_PREFIX) and records for m, records in by_method.items())
    longer = bool(lengths) and max(lengths) > PAPER_BUDGET and budget != PAPER_BUDGET
    extra = [PAPER_BUDGET] if longer and (people or budget is not None) else []
    reader = _BudgetReader()
    summaries = []
    for method, records in by_method.items():
        records.sort(key=lambda item: item[0])
        values = [r for _, r, _ in records]
        whole = {key: Stat.of(metric_value(r, key) for r in values) for key in METRICS}
        stats = whole if budget is None else at_budget(records, budget, reader).metrics
        costs = {key: Stat.of(r.get(key) for r in values) for key in COSTS}
        growth = tuple(tuple(float(x) for x in r.get("growth_curve", [])) for r in values)
        entropy = tuple(tuple(float(x) for x in r.get("entropy_curve", [])) for r in values)
        oracles, oracle_growth = _by_oracle(values)
        seeds = tuple(s for s, _, _ in records)
        summaries.append(
            MethodSummary(
                method, seeds, stats, costs, {}, growth, entropy, oracles, oracle_growth,
                interactions=Stat.of(_length(r) for r in values),
                budget=budget,
                whole=whole,
                budgets=tuple(at_budget(records, b, reader) for b in extra),
                participants=tuple(_participant(d) for _, _, d in records) if method.startswith(HUMAN_PREFIX) else (),
                lengths=tuple(_length(r) for r in values),
            )
        )  # fmt: skip
    by_name = {s.method: s for s in summaries}
    references = [by_name[method] for method in references_of(summaries)]
    return [replace(s, ratios={ref.method: _ratios(s, ref) for ref in references}) for s in summaries]


def at_budget(
    records: Sequence[tuple[int, Mapping[str, Any], Path]], interactions: int, reader: _BudgetReader | None = None
) -> BudgetStats:
    """The metrics of runs (seed, metrics.json, directory) over their first `interactions` interactions: a run
    of exactly that length as its metrics.json has it, a longer one read from its store, a shorter one left
    out (`BudgetStats.short`). Sampled empowerment is of whole runs and is not given at a budget."""
    reader = reader or _BudgetReader()
    values = []
    short = 0
    for _, record, run_dir in records:
        length = _length(record)
        if length < interactions:
            short += 1
        else:
            values.append(record if length == interactions else reader(run_dir, interactions))
    stats = {key: Stat.of(metric_value(v, key) if key in BUDGET_METRICS else None for v in values) for key in METRICS}
    return BudgetStats(interactions, stats, short)


class _BudgetReader:
    """`metrics_at` of a run directory's store, read once per (run, budget); {} for a store that does not read."""

    def __init__(self) -> None:
        self._read: dict[tuple[Path, int], Mapping[str, Any]] = {}

    def __call__(self, run_dir: Path, interactions: int) -> Mapping[str, Any]:
        key = (Path(run_dir), interactions)
        if key not in self._read:
            try:
                with RunStore.open(Path(run_dir) / STORE_FILE) as store:
                    self._read[key] = metrics_at(store, interactions)
            except (RunStoreError, ValueError):
                self._read[key] = {}
        return self._read[key]


def _length(record: Mapping[str, Any]) -> int:
    value = record.get("interactions")
    return int(value) if isinstance(value, int | float) and not isinstance(value, bool) else 0


def _participant(run_dir: Path) -> str:
    """The participant id a person's session recorded (its config's), else the directory's name."""
    try:
        agent = ExploreConfig.load(Path(run_dir) / CONFIG_FILE).agent
    except ConfigError:
        return Path(run_dir).name
    return getattr(agent, "participant", "") or Path(run_dir).name


def metric_value(metrics: Mapping[str, Any], key: str, oracle: str | None = None) -> float | None:
    """One metric of a run's metrics.json: under its own oracle by default, or under `oracle` (from its
    ``oracles`` evaluation); sampled empowerment from ``empowerment_sampled``. None where it is missing."""
    if key == "empowerment_sampled":
        sampled = metrics.get("empowerment_sampled") or {}
        return (sampled.get("by_oracle") or {}).get(oracle or metrics.get("oracle") or "coarse")
    if oracle is None:
        return metrics.get(key)
    return ((metrics.get("oracles") or {}).get(oracle) or {}).get(key)


def oracles_of(summaries: Sequence[MethodSummary]) -> list[str]:
    """The oracles any summarised run was evaluated under, in `ive.sim.oracle.ORACLES` order where known."""
    found = dict.fromkeys(name for s in summaries for name in s.oracles)
    return list(found)


def _by_oracle(values: Sequence[Mapping[str, Any]]) -> tuple[dict[str, dict[str, Stat]], dict[str, tuple]]:
    names = list(dict.fromkeys(name for r in values for name in (r.get("oracles") or {})))
    stats = {
        name: {key: Stat.of(metric_value(r, key, name) for r in values) for key in ORACLE_METRICS} for name in names
    }
    growth = {
        name: tuple(
            tuple(float(x) for x in (r.get("oracles") or {}).get(name, {}).get("growth_curve", [])) for r in values
        )
        for name in names
    }
    return stats, growth


def headroom_taken(method: Stat, random: Stat, steps: int) -> float | None:
    """(method - random) / (steps - random) of mean unique graphs: the share of the interactions random
    wasted that the method turned into new graphs (1: every interaction a new graph)."""
    if method.mean is None or random.mean is None or steps <= random.mean:
        return None
    return (method.mean - random.mean) / (steps - random.mean)


def _ratios(summary: MethodSummary, reference: MethodSummary) -> dict[str, float | None]:
    return {key: _ratio(summary.metrics[key].mean, reference.metrics[key].mean) for key in METRICS}


def _ratio(value: float | None, reference: float | None) -> float | None:
    if value is None or reference is None or reference == 0:
        return None
    return value / reference


def references_of(summaries: Sequence[MethodSummary]) -> list[str]:
    """The baselines the ratios are taken to: the random tool selector and the RL baselines, where run."""
    present = {s.method for s in summaries if s.runs}
    return [m for m in (RANDOM_METHOD, *RL_METHODS) if m in present]
