"""A comparison as text, the Markdown table (metrics, ratios to the baselines, costs, failed jobs) and the CSV;
this module knows nothing of how runs are scheduled or drawn.

The cells are also `ive.report`'s, so the HTML page and table.md say the same.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .aggregate import COSTS, METRICS, ORACLE_METRICS, MethodSummary, Stat, headroom_taken, oracles_of, references_of
from .jobs import FAILED, STOPPED, JobResult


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


def table_rows(summaries: Sequence[MethodSummary]) -> list[dict[str, Any]]:
    """One flat record per method: metric means and sds, ratios to each baseline, mean costs per run."""
    references = references_of(summaries)
    rows = []
    for s in summaries:
        row: dict[str, Any] = {"method": s.method, "runs": s.runs, "seeds": " ".join(map(str, s.seeds))}
        for key in METRICS:
            row[f"{key}_mean"] = s.metrics[key].mean
            row[f"{key}_sd"] = s.metrics[key].sd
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
    """The section of unique graphs, entropy and sampled empowerment under every oracle, with the share of
    random's wasted interactions each method turned into new graphs ("headroom taken")."""
    oracles = oracles_of(summaries)
    if not oracles:
        return []
    random = next((s for s in summaries if s.method == "random" and s.runs), None)
    lines = ["", "## Under every evaluation oracle", "",
             "Each run's logged states evaluated again under each oracle (`ive runs evaluate`); unique scene graphs "
             "and entropy (nats) mean ± sd over seeds, sampled empowerment (nats), and headroom taken: "
             "(method − random) / (interactions − random) of mean unique graphs.", ""]  # fmt: skip
    for oracle in oracles:
        lines += [f"### {oracle}", "", "| method | unique | entropy | empowerment (sampled) | headroom taken |",
                  "|---|---:|---:|---:|---:|"]  # fmt: skip
        for s in summaries:
            stats = s.oracles.get(oracle)
            if stats is None:
                lines.append(f"| {s.method} | – | – | – | – |")
                continue
            baseline = random.oracles.get(oracle) if random is not None else None
            taken = (
                headroom_taken(stats["unique_scene_graphs"], baseline["unique_scene_graphs"], steps)
                if baseline
                else None
            )
            cells = [
                format_stat(stats["unique_scene_graphs"], 1),
                format_stat(stats["state_entropy"], 3),
                format_stat(stats["empowerment_sampled"], 3),
                "–" if taken is None else f"{taken:.2f}",
            ]
            lines.append(f"| {s.method} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines[:-1]


def markdown_table(
    summaries: Sequence[MethodSummary], header: Mapping[str, Any], jobs: Sequence[JobResult | Mapping[str, Any]] = ()
) -> str:
    """The comparison as Markdown: metrics (mean ± sd over seeds), ratios to the baselines, costs, failures."""
    methods = len(summaries)
    seeds = header.get("seeds", [])
    lines = [
        f"# Comparison: {methods} method{'s' * (methods != 1)} × {len(seeds)} seed{'s' * (len(seeds) != 1)}, "
        f"{header.get('steps')} interactions, preset {header.get('preset') or 'random objects'}",
        "",
        "Mean ± sample sd over the seeds with a finished run (n). Metrics of the paper's Appendix A on the "
        "evaluation scene graphs; entropy, information gain and empowerment in nats.",
        "",
        "| method | n | " + " | ".join(METRICS.values()) + " |",
        "|---|---:|" + "---:|" * len(METRICS),
    ]
    for s in summaries:
        cells = [metric_cell(s, key) for key in METRICS]
        lines.append(f"| {s.method} | {s.runs} | " + " | ".join(cells) + " |")
    references = references_of(summaries)
    if references:
        lines += ["", "## Ratios to the baselines", "", "Ratio of the method's mean to the baseline's mean."]
    for ref in references:
        lines += ["", f"### ÷ {ref}", "", "| method | " + " | ".join(f"{m} ÷ {ref}" for m in METRICS.values()) + " |"]
        lines.append("|---|" + "---:|" * len(METRICS))
        for s in summaries:
            cells = [ratio_cell(s, ref, key) for key in METRICS]
            lines.append(f"| {s.method} | " + " | ".join(cells) + " |")
    lines += ["", "## Cost per run", "", "Means over seeds: model calls and tokens of the whole run, seconds per "
              "interaction of wall clock (simulation, perception and model latency).", ""]  # fmt: skip
    lines.append("| method | " + " | ".join(COSTS.values()) + " |")
    lines.append("|---|" + "---:|" * len(COSTS))
    for s in summaries:
        lines.append(f"| {s.method} | " + " | ".join(cost_cell(s, key) for key in COSTS) + " |")
    lines += oracle_lines(summaries, int(header.get("steps") or 0))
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
