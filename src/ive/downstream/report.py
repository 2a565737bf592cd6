"""The downstream protocol's tables (Markdown, and cells for the HTML report) and figures (PNG, drawn on
`matplotlib.figure.Figure`, never pyplot), from the jobs' results.

Every policy table carries chance and oracle replay, every rate its pooled count with a Wilson 95% interval and
its mean +- sd over seeds (explorer seed x training seed), and each method's comparison with ive a Fisher exact
test on the pooled counts and a sign-flip test on the seed-matched differences. The world-model tables lead
with token skill and changed-pixel SSIM beside copying the frame before and the shuffled-action control. The
goal sets are listed, so the tables say which goals they were measured on. Knows nothing of torch or training.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .stats import fisher, mean_sd, paired, wilson

REPORT_FILE = "downstream.md"
SUMMARY_FILE = "downstream.json"
CONTROL = "planner demos"
"""The positive control's row: the learners trained on the ground-truth planner's demonstrations."""
LEARNER_NAMES = {
    "spatial": "spatial action maps",
    "diffusion": "Diffusion Policy",
    "retrieval": "retrieval (nearest transition)",
}
TEST_NAMES = {"fixed": "fixed initial scene", "unseen": "unseen layouts"}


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


@dataclass
class Table:
    """One table: a title, a note under it, its header and rows of cells."""

    title: str
    note: str
    header: list[str]
    rows: list[list[str]] = field(default_factory=list)

    def markdown(self) -> str:
        return f"### {self.title}\n\n{self.note}\n\n" + markdown(self.header, self.rows)


def rate_cell(successes: int, trials: int) -> str:
    """``k/n (p% [lo-hi])``: the pooled rate with its Wilson 95% interval."""
    if not trials:
        return "-"
    low, high = wilson(successes, trials)
    return f"{successes}/{trials} ({100 * successes / trials:.1f}% [{100 * low:.0f}-{100 * high:.0f}])"


def _mean_cell(values: Sequence[float], digits: int = 1, scale: float = 100.0) -> str:
    mean, sd, n = mean_sd([v * scale for v in values])
    if mean is None:
        return "-"
    return fmt(mean, digits, sd) + (f" (n={n})" if n else "")


# --- gathering ----------------------------------------------------------------------------------------------


def _method(explorer: Mapping[str, Any]) -> str:
    return CONTROL if explorer.get("control") else explorer["method"]


def method_order(explorers: Sequence[Mapping[str, Any]]) -> list[str]:
    order = list(dict.fromkeys(_method(e) for e in explorers if not e.get("control")))
    return order + ([CONTROL] if any(e.get("control") for e in explorers) else [])


def policy_rows(results: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Each policy job's result, flattened: method, seeds, learner, variant, budget, and per test its counts."""
    rows = []
    for result in results.values():
        job = result["job"]
        if job["task"] != "bc":
            continue
        explorer = result["explorer"]
        row = {
            "method": _method(explorer), "seed": explorer["seed"], "train_seed": job["train_seed"],
            "budget": job["budget"], "learner": job["learner"], "variant": job["variant"],
            "moved": result.get("moved"), "transitions": result.get("transitions"), "free": result.get("free"),
            "cpu_seconds": result.get("cpu_seconds", 0.0),
        }  # fmt: skip
        for test, record in result.get("tests", {}).items():
            row[test] = record
        rows.append(row)
    return rows


def _select(rows: Iterable[Mapping[str, Any]], **match: Any) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in match.items())]


def _pooled(rows: Sequence[Mapping[str, Any]], test: str) -> tuple[int, int]:
    successes = sum(r[test]["successes"] for r in rows if test in r)
    trials = sum(r[test]["trials"] for r in rows if test in r)
    return successes, trials


def _rates(rows: Sequence[Mapping[str, Any]], test: str) -> dict[tuple[int, int], float]:
    return {(r["seed"], r["train_seed"]): r[test]["successes"] / r[test]["trials"] for r in rows if r.get(test)}


# --- policy tables ---------------------------------------------------------------------------------------------


def policy_tables(
    rows: Sequence[Mapping[str, Any]], methods: Sequence[str], budget: int, learners: Sequence[str],
    baselines: Mapping[str, Mapping[str, Any]], reference: str = "ive",
) -> list[Table]:  # fmt: skip
    """Table 1 per learner: goal success on both test kinds, goal-conditioned and goal-free, every baseline."""
    tables = []
    for learner in learners:
        header = ["method", "seeds x training seeds"]
        for test in ("fixed", "unseen"):
            header += [f"{TEST_NAMES[test]}: goal-conditioned", "mean ± sd over seeds (%)"]
            if learner != "retrieval":
                header.append("goal-free")  # "-" where the learner trains no goal-free variant
            header.append(f"vs {reference}: Fisher p / seeds ahead, p")
        table = Table(
            f"Goal-conditioned success, {LEARNER_NAMES[learner]}, {budget} executed transitions per explorer",
            "Success: the evaluation graph (default oracle) equals the goal graph within the planner's pick-places "
            "plus one; the goal is shown as its top view. Pooled k/n over seeds x goals x trials with Wilson 95% "
            "intervals; mean ± sd of the per-seed rates. Fisher's exact test on the pooled counts against "
            f"{reference}; then the seed-matched differences ({reference} minus this method): how many seeds "
            f"{reference} leads, and the exact sign-flip p-value.",
            header,
        )
        for method in methods:
            goal = _select(rows, method=method, learner=learner, variant="goal", budget=budget)
            free = _select(rows, method=method, learner=learner, variant="free", budget=budget)
            ref = _select(rows, method=reference, learner=learner, variant="goal", budget=budget)
            cells = [method, str(len(goal))]
            for test in ("fixed", "unseen"):
                k, n = _pooled(goal, test)
                cells += [rate_cell(k, n), _mean_cell(list(_rates(goal, test).values()))]
                if learner != "retrieval":
                    cells.append(rate_cell(*_pooled(free, test)))
                cells.append(_comparison(ref, goal, test) if method != reference else "")
            table.rows.append(cells)
        for name in ("chance", "oracle replay"):
            cells = [name + " (no learning)", "-"]
            for test in ("fixed", "unseen"):
                k, n = _baseline(baselines, test, name)
                cells += [rate_cell(k, n), "-"] + (["-"] if learner != "retrieval" else []) + [""]
            table.rows.append(cells)
        tables.append(table)
    return tables


def _baseline(baselines: Mapping[str, Mapping[str, Any]], test: str, name: str) -> tuple[int, int]:
    sets = [v for k, v in baselines.items() if (k.startswith("fixed") if test == "fixed" else k == test)]
    return sum(s[name]["successes"] for s in sets), sum(s[name]["trials"] for s in sets)


def _comparison(reference: Sequence[Mapping[str, Any]], other: Sequence[Mapping[str, Any]], test: str) -> str:
    k1, n1 = _pooled(reference, test)
    k2, n2 = _pooled(other, test)
    if not n1 or not n2:
        return "-"
    a, b = _rates(reference, test), _rates(other, test)
    common = sorted(set(a) & set(b))
    p = fisher(k1, n1, k2, n2)
    if not common:
        return f"{p:.3g}"
    diff = paired([a[s] for s in common], [b[s] for s in common])
    sign = f"{diff.p:.3g}" if diff.p is not None else "-"
    return f"{p:.3g} / {diff.above} of {diff.n}, {sign}"


def free_table(
    rows: Sequence[Mapping[str, Any]], methods: Sequence[str], budget: int, learners: Sequence[str]
) -> Table:
    """Table 1's non-conditional columns: the goal-free policies' achieved tasks and entropy from the fixed scene."""
    header = ["method"]
    learners = [learner for learner in learners if learner != "retrieval"]
    for learner in learners:
        header += [f"{LEARNER_NAMES[learner]}: # achieved tasks", "entropy (nats)"]
    table = Table(
        f"Goal-free policies, {budget} executed transitions per explorer",
        "Rollouts without a goal from each explorer seed's fixed scene: the distinct evaluation graphs reached "
        "other than the start ('# of achieved tasks') and the entropy of the graphs visited, mean ± sd over seeds.",
        header,
    )
    for method in methods:
        cells = [method]
        for learner in learners:
            free = [r["free"] for r in _select(rows, method=method, learner=learner, variant="free", budget=budget)]
            free = [f for f in free if f]
            tasks = mean_sd([f["achieved_tasks"] for f in free])
            entropy = mean_sd([f["entropy"] for f in free])
            cells += [fmt(tasks[0], 1, tasks[1]), fmt(entropy[0], 3, entropy[1])]
        table.rows.append(cells)
    return table


def kind_table(
    rows: Sequence[Mapping[str, Any]], methods: Sequence[str], budget: int, learner: str,
    goal_kinds: Mapping[str, Sequence[str]], coverage: Mapping[str, Mapping[str, Any]],
) -> Table:  # fmt: skip
    """Which goals each explorer's policy reaches, by goal kind (both test kinds pooled), beside how many test goal
    graphs its data contain (coverage): what separates 'the data contain it' from 'a policy learnt it'."""
    kinds = sorted({k for ks in goal_kinds.values() for k in ks})
    header = ["method", *(f"{k}" for k in kinds), "test goals in the data (fixed / unseen)"]
    table = Table(
        f"Success by goal kind, {LEARNER_NAMES[learner]} (goal-conditioned), and coverage",
        "Pooled successes / rollouts per goal kind over both test kinds and all seeds. Coverage: the share of "
        "the test goal graphs that appear as an evaluation graph anywhere in the explorer's budgeted data "
        "(mean over seeds).",
        header,
    )
    for method in methods:
        counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        for row in _select(rows, method=method, learner=learner, variant="goal", budget=budget):
            for test in ("fixed", "unseen"):
                record = row.get(test)
                if not record:
                    continue
                for goal, _trial, success, _used in record["rollouts"]:
                    kind = goal_kinds[record["set"]][goal]
                    counts[kind][0] += int(success)
                    counts[kind][1] += 1
        cover = coverage.get(method, {})
        cells = [method, *(f"{counts[k][0]}/{counts[k][1]}" if counts[k][1] else "-" for k in kinds)]
        cells.append(f"{fmt(cover.get('fixed'), 2)} / {fmt(cover.get('unseen'), 2)}")
        table.rows.append(cells)
    return table


def scaling_rows(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], learner: str) -> dict[str, Any]:
    """Per method and budget: the goal-conditioned rate per test (mean, sd over seeds) and the moved count."""
    curves: dict[str, Any] = {}
    for method in methods:
        points = []
        for budget in sorted({r["budget"] for r in _select(rows, method=method, learner=learner)}):
            chosen = _select(rows, method=method, learner=learner, variant="goal", budget=budget)
            if not chosen:
                continue
            point = {"budget": budget, "moved": mean_sd([r["moved"] for r in chosen])[0]}
            for test in ("fixed", "unseen"):
                point[test] = mean_sd(list(_rates(chosen, test).values()))[:2]
            points.append(point)
        if len(points) > 1:
            curves[method] = points
    return curves


def scaling_table(curves: Mapping[str, Any], learner: str) -> Table:
    table = Table(
        f"Data scaling, {LEARNER_NAMES[learner]} (goal-conditioned)",
        "Success rate (%, mean ± sd over seeds) at equal executed-transition budgets; 'moved' is the mean number "
        "of those transitions in which the robot held an object.",
        ["method", "budget", "moved", "fixed initial scene", "unseen layouts"],
    )
    for method, points in curves.items():
        for p in points:
            fixed, unseen = p["fixed"], p["unseen"]
            table.rows.append([
                method, str(p["budget"]), fmt(p["moved"], 0), fmt(_pct(fixed[0]), 1, _pct(fixed[1])),
                fmt(_pct(unseen[0]), 1, _pct(unseen[1])),
            ])  # fmt: skip
    return table


def _pct(value: float | None) -> float | None:
    return None if value is None else 100 * value


def scaling_figure(curves: Mapping[str, Any], title: str, path: Path, keys: Sequence[tuple[str, str]]) -> Path:
    """One panel per (key, label): each method's mean over seeds against the budget, ± sd as a band."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.2 * len(keys), 3.2), layout="constrained")
    axes = figure.subplots(1, len(keys), squeeze=False)[0]
    for ax, (key, label) in zip(axes, keys, strict=True):
        for method, points in curves.items():
            xs = [p["budget"] for p in points]
            means = [p[key][0] for p in points]
            sds = [p[key][1] or 0.0 for p in points]
            if any(m is None for m in means):
                continue
            line = ax.plot(xs, means, marker="o", label=method)[0]
            low = [m - s for m, s in zip(means, sds, strict=True)]
            high = [m + s for m, s in zip(means, sds, strict=True)]
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.2)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("executed transitions")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    figure.suptitle(title, fontsize=10)
    figure.savefig(path, dpi=110)
    return path


# --- world-model tables ------------------------------------------------------------------------------------------


def wm_rows(results: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for result in results.values():
        job = result["job"]
        if job["task"] != "wm":
            continue
        explorer = result["explorer"]
        rows.append({
            "method": _method(explorer), "seed": explorer["seed"], "train_seed": job["train_seed"],
            "budget": job["budget"], "moved": result.get("moved"), "tests": result.get("tests", {}),
            "cpu_seconds": result.get("cpu_seconds", 0.0),
        })  # fmt: skip
    return rows


WM_COLUMNS = (
    ("skill", "token skill 1-MSE/MSE_copy", 3),
    ("shuffled_skill", "shuffled-action skill", 3),
    ("pred_ssim_changed", "changed-px SSIM", 3),
    ("copy_ssim_changed", "copy", 3),
    ("shuffled_ssim_changed", "shuffled", 3),
    ("ceiling_ssim_changed", "decoder ceiling", 3),
    ("pred_ssim", "whole-frame SSIM", 3),
    ("copy_ssim", "copy", 3),
)


def wm_metric(test: Mapping[str, Any], horizon: int, key: str) -> float | None:
    """A metric of one test set's result at `horizon` (the result's ``horizons`` map, keyed by the step)."""
    value = test.get("horizons", {}).get(str(horizon), {}).get(key)
    return float(value) if isinstance(value, int | float) else None


def wm_tables(
    rows: Sequence[Mapping[str, Any]], methods: Sequence[str], budget: int, sets: Sequence[str],
    horizons: Sequence[int], reference: str = "ive",
) -> list[Table]:  # fmt: skip
    """Table 2 per test set and horizon: each method's metrics as mean ± sd over seeds, the paired difference."""
    tables = []
    for name in sets:
        for horizon in horizons:
            header = ["method", "n", *(label for _, label, _ in WM_COLUMNS), f"skill vs {reference}: seeds ahead, p"]
            table = Table(
                f"World model on the {name} set, {horizon}-step open-loop prediction, {budget} transitions",
                "Mean ± sd over explorer seeds x training seeds. Token skill: 1 - MSE(prediction) / MSE(copying the "
                "first frame), on the shared encoder's tokens (positive only if the model beats copying); "
                "shuffled: the same model given the test set's actions in a shuffled order (how much it uses "
                "the action); changed-px SSIM: over the pixels the interactions changed, after the shared decoder; "
                "the decoder ceiling decodes the true tokens.",
                header,
            )
            ref = {(r["seed"], r["train_seed"]): r for r in _select(rows, method=reference, budget=budget)}
            for method in methods:
                chosen = [r for r in _select(rows, method=method, budget=budget) if name in r["tests"]]
                if not chosen:
                    continue
                cells = [method, str(len(chosen))]
                for key, _, digits in WM_COLUMNS:
                    mean, sd, _ = mean_sd([wm_metric(r["tests"][name], horizon, key) for r in chosen])
                    cells.append(fmt(mean, digits, sd))
                cells.append(_wm_paired(ref, chosen, name, horizon) if method != reference else "")
                table.rows.append(cells)
            tables.append(table)
    return tables


def _wm_paired(ref: Mapping[tuple[int, int], Mapping[str, Any]], rows: Sequence[Mapping[str, Any]], name: str,
               horizon: int) -> str:  # fmt: skip
    pairs = []
    for r in rows:
        other = ref.get((r["seed"], r["train_seed"]))
        if other is None or name not in other["tests"]:
            continue
        a, b = wm_metric(other["tests"][name], horizon, "skill"), wm_metric(r["tests"][name], horizon, "skill")
        if a is not None and b is not None:
            pairs.append((a, b))
    if not pairs:
        return "-"
    diff = paired([a for a, _ in pairs], [b for _, b in pairs])
    return f"{fmt(diff.mean, 3)}: {diff.above} of {diff.n}, p {fmt(diff.p, 3)}"


def wm_matrix(
    rows: Sequence[Mapping[str, Any]], methods: Sequence[str], budget: int, horizon: int = 1, key: str = "skill"
) -> Table:
    """Train-on-A, test-on-B: each method's models scored on each method's held-out behaviour (token skill, or
    with `key` ``pred_token_mse`` the prediction's token MSE x 1000, which stays readable where copying is
    nearly exact)."""
    tested = sorted({n.split(" ", 1)[1] for r in rows for n in r["tests"] if n.startswith("behaviour ")})
    mse = key == "pred_token_mse"
    what = "token MSE x 1000 (lower is better)" if mse else "token skill"
    table = Table(
        f"World model, trained on A (rows), tested on B's held-out behaviour (columns), {horizon}-step {what}",
        "Each method's behaviour: a run from seed 1000 on layouts no training run saw, every executed transition; "
        "mean ± sd over seeds x training seeds. Where a behaviour rarely moves anything (the RL explorers' picks "
        "mostly hold nothing), copying the frame is nearly exact and the skill, a ratio to copying's error, "
        "swings far below 0 for any predicted change; the token MSE beside it is the plain error.",
        ["trained on \\ tested on", *tested],
    )
    for method in methods:
        chosen = _select(rows, method=method, budget=budget)
        if not chosen:
            continue
        cells = [method]
        for other in tested:
            values = [wm_metric(r["tests"].get(f"behaviour {other}", {}), horizon, key) for r in chosen]
            if mse:
                values = [None if v is None else 1000 * v for v in values]
            mean, sd, _ = mean_sd(values)
            cells.append(fmt(mean, 3, sd))
        table.rows.append(cells)
    return table


def wm_scaling(rows: Sequence[Mapping[str, Any]], methods: Sequence[str], sets: Sequence[str]) -> dict[str, Any]:
    curves: dict[str, Any] = {}
    for method in methods:
        points = []
        for budget in sorted({r["budget"] for r in _select(rows, method=method)}):
            chosen = _select(rows, method=method, budget=budget)
            point: dict[str, Any] = {
                "budget": budget, "n": len(chosen), "moved": mean_sd([r["moved"] for r in chosen])[0],
            }  # fmt: skip
            for name in sets:
                point[name] = mean_sd([wm_metric(r["tests"].get(name, {}), 1, "skill") for r in chosen])[:2]
            points.append(point)
        if len(points) > 1:
            curves[method] = points
    return curves


def wm_scaling_table(curves: Mapping[str, Any], sets: Sequence[str]) -> Table:
    table = Table(
        "Data scaling, world model (1-step token skill)",
        "Token skill (1 - MSE/MSE_copy) at equal executed-transition budgets, mean ± sd over the models trained "
        "(n: explorer seeds x training seeds at that budget); 'moved' is the mean number of those transitions in "
        "which the robot held an object.",
        ["method", "budget", "n", "moved", *sets],
    )
    for method, points in curves.items():
        for p in points:
            cells = [method, str(p["budget"]), str(p["n"]), fmt(p["moved"], 0)]
            table.rows.append(cells + [fmt(p[name][0], 3, p[name][1]) for name in sets])
    return table


# --- cost --------------------------------------------------------------------------------------------------------


def cost_table(results: Mapping[str, Mapping[str, Any]], seconds: Mapping[str, float]) -> Table:
    totals: dict[str, list[float]] = defaultdict(lambda: [0, 0.0, 0.0])
    for result in results.values():
        job = result["job"]
        if job["task"] == "codec":
            kind = "world model's shared codec"
        else:
            kind = "world model" if job["task"] == "wm" else f"{LEARNER_NAMES[job['learner']]}, {job['variant']}"
        totals[kind][0] += 1
        totals[kind][1] += result.get("cpu_seconds", 0.0)
        totals[kind][2] += result.get("wall_seconds", 0.0)
    table = Table(
        "Cost",
        "CPU seconds of the jobs (each single-threaded), by kind; the stages' wall seconds below. "
        + ", ".join(f"{k}: {v:.0f} s wall" for k, v in seconds.items()),
        ["jobs", "count", "CPU s", "CPU s per job", "wall s"],
    )
    for kind, (count, cpu, wall) in sorted(totals.items()):
        table.rows.append([kind, str(int(count)), f"{cpu:.0f}", f"{cpu / max(1, count):.0f}", f"{wall:.0f}"])
    return table


# --- the report -------------------------------------------------------------------------------------------------


def coverage(context: Any, explorers: Sequence[Any], budget: int) -> dict[str, dict[str, float]]:
    """Per method: the mean share (over its seeds) of test goal graphs found in its budgeted data."""
    from .data import load_run

    found: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for explorer in explorers:
        if explorer.control:
            continue
        run = load_run(Path(explorer.run))
        graphs = {t.graph_after for t in run.transitions[:budget]} | {t.graph_before for t in run.transitions[:budget]}
        for test, name in (("fixed", context.fixed_set_name(explorer)), ("unseen", "unseen")):
            goals = context.goal_set(name).goals
            found[explorer.method][test].append(sum(g.graph in graphs for g in goals) / max(1, len(goals)))
    return {m: {t: sum(v) / len(v) for t, v in tests.items()} for m, tests in found.items()}


def goal_listing(context: Any, names: Sequence[str]) -> str:
    lines = ["## The goal sets", ""]
    for name in names:
        goal_set = context.goal_set(name)
        lines.append(f"**{name}** ({len(goal_set.goals)} goals):")
        lines.append("")
        for i, goal in enumerate(goal_set.goals):
            relations = goal.graph.split("Relations:", 1)[-1].strip() or "(none)"
            lines.append(f"{i}. {goal.spec.kind}: {goal.spec.text()} (layout {goal.layout}) -> {relations}")
        lines.append("")
    return "\n".join(lines)


def write_protocol_report(
    context: Any,
    explorers: Sequence[Any],
    results: Mapping[str, Mapping[str, Any]],
    seconds: Mapping[str, float] | None = None,
    planned: int | None = None,
) -> tuple[Path, ...]:
    """``OUT/downstream.md`` (every table and the goal sets), ``OUT/downstream.json`` (the tables as cells, for
    ``ive report``) and the scaling figures. With fewer `results` than `planned` jobs the report says it is
    partial."""
    from dataclasses import asdict

    out, config, budget = context.out, context.config, context.budget
    records = [asdict(e) for e in explorers]
    methods = method_order(records)
    tables: list[Table] = []
    files: list[Path] = []
    figures: list[str] = []
    if "bc" in config.tasks:
        baselines = json.loads((context.tests / "baselines.json").read_text())
        rows = policy_rows(results)
        learners = list(config.bc.learners)
        tables += policy_tables(rows, methods, budget, learners, baselines)
        if config.bc.free_learners and "free" in config.bc.variants:
            tables.append(free_table(rows, methods, budget, list(config.bc.free_learners)))
        names = sorted({context.fixed_set_name(e) for e in explorers}) + ["unseen"]
        kinds = {name: [g.spec.kind for g in context.goal_set(name).goals] for name in names}
        cover = coverage(context, explorers, budget)
        for learner in learners:
            tables.append(kind_table(rows, methods, budget, learner, kinds, cover))
        main = learners[0]
        curves = scaling_rows(rows, [m for m in methods if m in config.scaling_methods], main)
        if curves:
            tables.append(scaling_table(curves, main))
            path = scaling_figure(
                {m: [{**p, "fixed": _scaled(p["fixed"]), "unseen": _scaled(p["unseen"])} for p in pts]
                 for m, pts in curves.items()},
                f"Goal success of {LEARNER_NAMES[main]} against the data budget", out / "scaling_bc.png",
                [("fixed", "success % (fixed scene)"), ("unseen", "success % (unseen layouts)")],
            )  # fmt: skip
            files.append(path)
            figures.append(path.name)
    if "wm" in config.tasks:
        rows_wm = wm_rows(results)
        horizons = [1, config.wm.rollout_horizon]
        tables += wm_tables(rows_wm, methods, budget, ["neutral", "structured"], horizons)
        tables.append(wm_matrix(rows_wm, methods, budget))
        tables.append(wm_matrix(rows_wm, methods, budget, key="pred_token_mse"))
        curves_wm = wm_scaling(rows_wm, [m for m in methods if m in config.scaling_methods], ["neutral", "structured"])
        if curves_wm:
            tables.append(wm_scaling_table(curves_wm, ["neutral", "structured"]))
            path = scaling_figure(
                curves_wm, "World-model token skill (1 step) against the data budget", out / "scaling_wm.png",
                [("neutral", "token skill (neutral)"), ("structured", "token skill (structured)")],
            )  # fmt: skip
            files.append(path)
            figures.append(path.name)
    tables.append(cost_table(results, seconds or {}))
    text = "# Downstream protocol\n\n"
    partial = planned is not None and len(results) < planned
    if partial:
        text += (
            f"**Partial: {len(results)} of {planned} jobs finished.** Cells of the jobs still to run are empty; "
            "rerun the protocol's command with the same output directory to finish it.\n\n"
        )
    text += "\n".join(t.markdown() for t in tables)
    if "bc" in config.tasks:
        names = sorted({context.fixed_set_name(e) for e in explorers}) + ["unseen"]
        text += "\n" + goal_listing(context, names)
    report = out / REPORT_FILE
    report.write_text(text)
    summary = out / SUMMARY_FILE
    summary.write_text(json.dumps({
        "budget": budget, "methods": methods, "figures": figures, "partial": partial,
        "tables": [{"title": t.title, "note": t.note, "header": t.header, "rows": t.rows} for t in tables],
    }, indent=1) + "\n")  # fmt: skip
    return (report, summary, *files)


def _scaled(pair: Sequence[float | None]) -> tuple[float | None, float | None]:
    return (_pct(pair[0]), _pct(pair[1]))
