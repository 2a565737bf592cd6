"""A comparison as text, the Markdown table (metrics, ratios to the baselines, costs, failed jobs) and the CSV;
this module knows nothing of how runs are scheduled or drawn.

The cells are also `ive.report`'s, so the HTML page and table.md say the same.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .aggregate import (
    BUDGET_METRICS,
    COSTS,
    METRICS,
    ORACLE_METRICS,
    PAPER_BUDGET,
    MethodSummary,
    Stat,
    headroom_taken,
    oracles_of,
    references_of,
)
from .jobs import DEMO_MARK, FAILED, STOPPED, JobResult


def format_stat(stat: Stat, digits: int = 2) -> str:
    """`mean ± sd`, `mean` alone for one seed, `–` for none."""
    if stat.mean is None:
        return "–"
    if stat.sd is None:
        return f"{stat.mean:.{digits}f}"
    return f"{stat.mean:.{digits}f} ± {stat.sd:.{digits}f}"


def format_ratio(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}×"


def format_cost(key: str, stat: Stat) -> str:
    """A cost cell: dollars to 4 places, seconds to 3, counts with thousands separators."""
    if stat.mean is None:
        return "–"
    if key == "cost_usd":
        return f"{stat.mean:.4f}"
    if key == "seconds_per_interaction":
        return f"{stat.mean:.3f}"
    return f"{stat.mean:,.0f}"


def metric_cell(summary: MethodSummary, key: str) -> str:
    """A metric's table cell: unique scene graphs to 1 place, the entropies (nats) to 3."""
    return format_stat(summary.metrics[key], 1 if key == "unique_scene_graphs" else 3)


def ratio_cell(summary: MethodSummary, reference: str, key: str) -> str:
    """The cell of a metric's ratio to the baseline `reference`."""
    return format_ratio(summary.ratios.get(reference, {}).get(key))


def cost_cell(summary: MethodSummary, key: str) -> str:
    """A cost's table cell."""
    return format_cost(key, summary.costs[key])


def interactions_cell(summary: MethodSummary) -> str:
    """The interactions a row's metrics are over: the compared budget, or the runs' length (mean ± sd)."""
    if summary.budget is not None:
        return str(summary.budget)
    return format_stat(summary.interactions, 0)


def table_rows(summaries: Sequence[MethodSummary]) -> list[dict[str, Any]]:
    """One flat record per method: metric means and sds (at the compared budget, ``budget``; whole runs as
    ``whole_*``; the paper's first 50 as ``at50_*``), ratios to each baseline, mean costs per run, and the
    participants of a person's mode."""
    references = references_of(summaries)
    rows = []
    for s in summaries:
        row: dict[str, Any] = {"method": s.method, "runs": s.runs, "seeds": " ".join(map(str, s.seeds))}
        row["participants"] = " ".join(s.participants)
        row["budget"] = s.budget
        row["interactions_mean"] = s.interactions.mean
        row["interactions_sd"] = s.interactions.sd
        for key in METRICS:
            row[f"{key}_mean"] = s.metrics[key].mean
            row[f"{key}_sd"] = s.metrics[key].sd
        if s.budget is not None:
            for key in METRICS:
                row[f"whole_{key}_mean"] = s.whole[key].mean
                row[f"whole_{key}_sd"] = s.whole[key].sd
        for budget in s.budgets:
            row[f"at{budget.interactions}_runs"] = budget.metrics["unique_scene_graphs"].n
            for key in BUDGET_METRICS:
                row[f"at{budget.interactions}_{key}_mean"] = budget.metrics[key].mean
                row[f"at{budget.interactions}_{key}_sd"] = budget.metrics[key].sd
        for ref in references:
            for key in METRICS:
                row[f"{key}_vs_{ref}"] = s.ratios.get(ref, {}).get(key)
        for key in COSTS:
            row[f"{key}_mean"] = s.costs[key].mean
        for oracle, stats in s.oracles.items():
            for key in ORACLE_METRICS:
                row[f"{oracle}_{key}_mean"] = stats[key].mean
                row[f"{oracle}_{key}_sd"] = stats[key].sd
        rows.append(row)
    return rows


def oracle_lines(summaries: Sequence[MethodSummary], steps: int) -> list[str]:
    """The section of unique graphs, entropy and sampled empowerment under every oracle (whole runs), with the
    share of random's wasted interactions each method turned into new graphs ("headroom taken"), given only
    where the method's runs are as long as random's."""
    oracles = oracles_of(summaries)
    if not oracles:
        return []
    random = next((s for s in summaries if s.method == "random" and s.runs), None)
    lines = ["", "## Under every evaluation oracle", "",
             "Each run's logged states evaluated again under each oracle (`ive runs evaluate`), whole runs; unique "
             "scene graphs and entropy (nats) mean ± sd over seeds, sampled empowerment (nats), and headroom taken: "
             "(method − random) / (interactions − random) of mean unique graphs.", ""]  # fmt: skip
    notes: set[str] = set()
    for oracle in oracles:
        lines += [f"### {oracle}", "", "| method | unique | entropy | empowerment (sampled) | headroom taken |",
                  "|---|---:|---:|---:|---:|"]  # fmt: skip
        for s in summaries:
            stats = s.oracles.get(oracle)
            if stats is None:
                lines.append(f"| {s.method} | – | – | – | – |")
                continue
            cells = [
                format_stat(stats["unique_scene_graphs"], 1),
                format_stat(stats["state_entropy"], 3),
                format_stat(stats["empowerment_sampled"], 3),
                _headroom_cell(s, random, oracle, steps, notes),
            ]
            lines.append(f"| {s.method} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += sorted(notes)
    if notes:
        lines.append("")
    return lines[:-1]


_OTHER_LENGTH = (
    "Headroom –: the method's runs are not as long as the random tool selector's, so their counts of new graphs "
    "do not compare; see the metrics at an equal budget above."
)
_BELOW_RANDOM = (
    "A negative headroom (below random): the method made fewer new graphs than the random tool selector did in "
    "as many interactions."
)


def _headroom_cell(s: MethodSummary, random: MethodSummary | None, oracle: str, steps: int, notes: set[str]) -> str:
    baseline = random.oracles.get(oracle) if random is not None else None
    if random is None or not baseline:
        return "–"
    length = _equal_length(s, random, steps)
    if length is None:
        notes.add(_OTHER_LENGTH)
        return "–"
    taken = headroom_taken(s.oracles[oracle]["unique_scene_graphs"], baseline["unique_scene_graphs"], length)
    if taken is None:
        return "–"
    if taken < 0:
        notes.add(_BELOW_RANDOM)
        return f"{taken:.2f} (below random)"
    return f"{taken:.2f}"


def _equal_length(s: MethodSummary, random: MethodSummary, steps: int) -> int | None:
    """The runs' common length when the method's and random's are all equally long (`steps` when neither
    summary knows its lengths), else None."""
    if not s.interactions.n and not random.interactions.n:
        return steps
    lengths = (s.interactions, random.interactions)
    if any(stat.n == 0 or stat.sd not in (None, 0.0) for stat in lengths):
        return None
    if s.interactions.mean != random.interactions.mean:
        return None
    return int(s.interactions.mean or 0)


def budget_lines(summaries: Sequence[MethodSummary]) -> list[str]:
    """The sections a comparison of runs of different lengths adds: the paper's first 50 interactions (over the
    runs that have 50), each run at its own length, and who the participants of each person's mode were."""
    lines: list[str] = []
    budgets = sorted({b.interactions for s in summaries for b in s.budgets})
    for budget in budgets:
        title = "the paper's comparison of people with IVE" if budget == PAPER_BUDGET else "a further budget"
        lines += ["", f"## Over the first {budget} interactions ({title})", "",
                  f"Each run's first {budget} interactions, from its store; runs with fewer are left out (n counts "
                  "those in).", "", "| method | n | " + " | ".join(METRICS[k] for k in BUDGET_METRICS) +
                  " | left out (shorter) |", "|---|---:|" + "---:|" * (len(BUDGET_METRICS) + 1)]  # fmt: skip
        for s in summaries:
            at = next((b for b in s.budgets if b.interactions == budget), None)
            if at is None:
                continue
            cells = [format_stat(at.metrics[k], 1 if k == "unique_scene_graphs" else 3) for k in BUDGET_METRICS]
            n = at.metrics["unique_scene_graphs"].n
            lines.append(f"| {s.method} | {n} | " + " | ".join(cells) + f" | {at.short} |")
    if any(s.budget is not None for s in summaries):
        lines += ["", "## Whole runs (each at its own length)", "",
                  "Every run over all its interactions; rows of different lengths do not compare (more "
                  "interactions, more graphs), which is why the tables above take equal budgets.", "",
                  "| method | n | interactions | " + " | ".join(METRICS.values()) + " |",
                  "|---|---:|---:|" + "---:|" * len(METRICS)]  # fmt: skip
        for s in summaries:
            cells = [format_stat(s.whole[k], 1 if k == "unique_scene_graphs" else 3) for k in METRICS]
            lines.append(f"| {s.method} | {s.runs} | {format_stat(s.interactions, 1)} | " + " | ".join(cells) + " |")
    people = [s for s in summaries if s.participants]
    if people:
        lines += ["", "## People", "", "| method | participants |", "|---|---|"]
        lines += [f"| {s.method} | {', '.join(s.participants)} |" for s in people]
    return lines


def markdown_table(
    summaries: Sequence[MethodSummary], header: Mapping[str, Any], jobs: Sequence[JobResult | Mapping[str, Any]] = ()
) -> str:
    """The comparison as Markdown: metrics (mean ± sd over seeds or participants) at an equal budget, ratios to
    the baselines, costs, further budgets and whole runs when the runs' lengths differ, failures."""
    methods = len(summaries)
    seeds = header.get("seeds", [])
    budget = next((s.budget for s in summaries if s.budget is not None), None)
    if budget is None:
        scope = f"{header.get('steps')} interactions"
    else:
        scope = f"compared at the first {budget} interactions of every run"
    lines = [
        f"# Comparison: {methods} method{'s' * (methods != 1)} × {len(seeds)} seed{'s' * (len(seeds) != 1)}, "
        f"{scope}, preset {header.get('preset') or 'random objects'}",
        "",
        "Mean ± sample sd over the seeds (a person's mode: over its participants) with a finished run (n). Metrics "
        "of the paper's Appendix A on the evaluation scene graphs; entropy, information gain and empowerment in nats.",
    ]
    if budget is not None:
        lengths = [n for s in summaries for n in s.lengths] or [budget]
        lines += [
            "",
            f"The runs differ in length (from {min(lengths)} to {max(lengths)} interactions): every "
            f"run is compared over its first {budget} interactions, the shortest run's budget, read from its store. "
            "Sampled empowerment is of whole runs and is not given at a budget (see the oracle sections). "
            '"Whole runs" below has each run at its own length.',
        ]
    lines += [
        "",
        "| method | n | " + " | ".join(METRICS.values()) + " | interactions |",
        "|---|---:|" + "---:|" * (len(METRICS) + 1),
    ]
    for s in summaries:
        cells = [metric_cell(s, key) for key in METRICS]
        lines.append(f"| {s.method} | {s.runs} | " + " | ".join(cells) + f" | {interactions_cell(s)} |")
    if any(s.method.endswith(DEMO_MARK) for s in summaries):
        lines += ["", "Sessions marked (demo) were shown the evaluation oracle's feedback (`ive play --demo`): they "
                  "are not comparable with the agents or with the study's participants."]  # fmt: skip
    references = references_of(summaries)
    if references:
        lines += ["", "## Ratios to the baselines", "", "Ratio of the method's mean to the baseline's mean, at the "
                  "same budget."]  # fmt: skip
    for ref in references:
        lines += ["", f"### ÷ {ref}", "", "| method | " + " | ".join(f"{m} ÷ {ref}" for m in METRICS.values()) + " |"]
        lines.append("|---|" + "---:|" * len(METRICS))
        for s in summaries:
            cells = [ratio_cell(s, ref, key) for key in METRICS]
            lines.append(f"| {s.method} | " + " | ".join(cells) + " |")
    lines += budget_lines(summaries)
    lines += ["", "## Cost per run", "", "Means over seeds: model calls and tokens of the whole run, seconds per "
              "interaction of wall clock (simulation, perception and model latency).", ""]  # fmt: skip
    lines.append("| method | " + " | ".join(COSTS.values()) + " |")
    lines.append("|---|" + "---:|" * len(COSTS))
    for s in summaries:
        lines.append(f"| {s.method} | " + " | ".join(cost_cell(s, key) for key in COSTS) + " |")
    lines += oracle_lines(summaries, int(header.get("steps") or 0))
    left_out = header.get("left_out") or []
    if left_out:
        lines += ["", "## Sessions left out (not finished)", ""]
        lines += [f"- {entry.get('dir')}: {entry.get('why')}" for entry in left_out]
    failed = [j for j in (_job_record(j) for j in jobs) if j["status"] == FAILED]
    if failed:
        lines += ["", "## Failed jobs", ""]
        for job in failed:
            first = (job["error"] or "no error recorded").splitlines()[0]
            lines.append(f"- {job['method']} seed {job['seed']}: {first}")
    stopped = [j for j in (_job_record(j) for j in jobs) if j["status"] == STOPPED]
    if stopped:
        lines += ["", "## Stopped at a limit (not in the table; rerun with a higher limit to finish them)", ""]
        lines += [f"- {job['method']} seed {job['seed']}: {job['error']}" for job in stopped]
    return "\n".join(lines) + "\n"


def _job_record(job: JobResult | Mapping[str, Any]) -> Mapping[str, Any]:
    return job.to_dict() if isinstance(job, JobResult) else job


def write_tables(
    summaries: Sequence[MethodSummary],
    out: Path,
    header: Mapping[str, Any],
    jobs: Sequence[JobResult | Mapping[str, Any]] = (),
) -> tuple[Path, Path]:
    """Write `out/table.md` and `out/table.csv`."""
    md = out / "table.md"
    md.write_text(markdown_table(summaries, header, jobs))
    rows = table_rows(summaries)
    path = out / "table.csv"
    columns = list(dict.fromkeys(key for row in rows for key in row)) or ["method"]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return md, path
