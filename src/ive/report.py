"""`ive report`: one self-contained HTML file for a run directory or a comparison directory.

The page opens from disk with no server and no network: images are embedded as data URIs, the
styles are inline, there is no script, and nothing refers to another host. A run's report shows its
metrics and plots, then a timeline with one collapsible entry per cycle of the loop: what the
Explorer imagined (desired scene graph, skills, reasoning), what the Verifier decided and why, what
was executed and how it went, both camera frames as thumbnails, the agent's and the evaluation
scene graphs with what changed, and the model calls with their tokens. A comparison's report shows
the table and figures of `ive.compare` and links each run's report. This module reads run stores
and comparison records; it knows nothing of how they were made.
"""

from __future__ import annotations

import base64
import html
import io
import json
import sqlite3
import tempfile
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from PIL import Image

from ive import __version__
from ive.compare import (
    COMPARISON_FILE,
    COSTS,
    FAILED,
    METRICS,
    CompareError,
    Comparison,
    MethodSummary,
    cost_cell,
    load_comparison,
    load_run_metrics,
    metric_cell,
    ratio_cell,
    references_of,
    summarize_metrics,
)
from ive.methods import method_name
from ive.methods.loop import usd
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.recorder import CONFIG_FILE, STORE_FILE
from ive.runs.store import CallRecord, CycleRecord, EpisodeRecord, RunStore, RunStoreError, StepRecord
from ive.runs.summary import METRICS_FILE, metrics_of, plot_entropy, plot_growth, read_metrics, stopped_message
from ive.scene.graph import SceneGraphError, parse_recorded

REPORT_FILE = "report.html"
THUMBNAIL_WIDTH = 192
"""Frames wider than this are shrunk (JPEG) before embedding, so a 400-step report stays a few MB."""
EMBED_AS_IS_BYTES = 24_000
"""A frame PNG this small is embedded unchanged (the simulator's flat renders are 2-5 kB)."""
TEXT_LIMIT = 4_000
"""Prompts and replies longer than this are cut in the report (the run store keeps them whole)."""


class ReportError(ValueError):
    """A path that is neither a run directory nor a comparison directory, or a run whose store is damaged."""


def write_report(path: Path, runs: bool = False) -> Path:
    """Write `path/report.html` for the run or comparison directory `path`; returns the file written.

    With `runs`, a comparison's report also writes the report of each of its runs, and links them
    (runs whose report already exists are linked either way).
    """
    path = Path(path)
    if (path / COMPARISON_FILE).is_file():
        page = comparison_page(path, runs=runs)
    elif (path / "protocol.json").is_file():
        page = protocol_page(path)
    elif (path / STORE_FILE).is_file():
        try:
            page = run_page(path)
        except RunStoreError as error:
            raise ReportError(str(error)) from None
        except (sqlite3.DatabaseError, ValueError) as error:  # rows that do not read (a store damaged inside)
            raise ReportError(f"{path / STORE_FILE} is damaged: {error}") from None
    else:
        raise ReportError(
            f"{path} is neither a run directory (no {STORE_FILE}), a comparison directory (no {COMPARISON_FILE}) "
            "nor a downstream protocol's (no protocol.json)"
        )
    target = path / REPORT_FILE
    target.write_text(page, encoding="utf-8")
    return target


# --- page scaffolding ------------------------------------------------------------------------------

STYLE = """
:root { color-scheme: light; }
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
       color: #222; background: #fff; margin: 0 auto; max-width: 1240px; padding: 16px 24px 48px; }
h1 { font-size: 22px; margin: 4px 0 2px; } h2 { font-size: 18px; margin: 28px 0 8px; border-bottom: 1px solid #ddd; }
h3 { font-size: 15px; margin: 18px 0 6px; } h4 { font-size: 13px; margin: 10px 0 4px; color: #444; }
.sub { color: #666; margin: 0 0 12px; }
a { color: #3b3b6d; }
table { border-collapse: collapse; margin: 6px 0 10px; font-size: 13px; }
th, td { border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f4f4f4; } td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
.cards { display: flex; flex-wrap: wrap; gap: 8px; margin: 8px 0; }
.card { border: 1px solid #ddd; border-radius: 6px; padding: 6px 12px; min-width: 110px; background: #fafafa; }
.card b { display: block; font-size: 18px; } .card span { color: #666; font-size: 12px; }
.figures { display: flex; flex-wrap: wrap; gap: 12px; }
.figures figure { margin: 0; flex: 1 1 420px; } .figures img { width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #666; font-size: 12px; }
pre { background: #f7f7f7; border: 1px solid #e5e5e5; padding: 6px 8px; margin: 4px 0; white-space: pre-wrap;
      word-break: break-word; font-size: 12px; }
details { border: 1px solid #e0e0e0; border-radius: 5px; margin: 4px 0; background: #fff; }
details > summary { cursor: pointer; padding: 4px 10px; list-style-position: inside; }
details[open] > summary { background: #f4f4f4; border-bottom: 1px solid #e0e0e0; }
details > .body { padding: 6px 12px 10px; }
details.inner { border-style: dashed; }
.badge { display: inline-block; border-radius: 3px; padding: 0 6px; font-size: 12px; color: #fff; margin-right: 4px; }
.yes { background: #1b5e20; } .no { background: #8e0000; } .info { background: #555; } .new { background: #4a3b00; }
.ok { color: #1b5e20; font-weight: 600; } .fail { color: #8e0000; font-weight: 600; }
.added { color: #1b5e20; } .removed { color: #8e0000; text-decoration: line-through; }
.thumbs img { width: 128px; image-rendering: auto; border: 1px solid #ccc; margin-right: 4px; }
.step { border-top: 1px solid #eee; padding-top: 6px; margin-top: 6px; }
.grid2 { display: grid; grid-template-columns: 1fr 1fr; gap: 8px; }
.episode { margin-top: 20px; padding: 6px 10px; background: #f4f4f4; border-left: 4px solid #888; }
.muted { color: #777; }
"""


def _page(title: str, body: Iterable[str]) -> str:
    generated = datetime.now(UTC).isoformat(timespec="seconds")
    return "\n".join(
        [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f"<title>{_e(title)}</title>",
            f"<style>{STYLE}</style>",
            "</head><body>",
            *body,
            f'<p class="muted">Written by ive {_e(__version__)} on {generated}. This file is self-contained.</p>',
            "</body></html>",
        ]
    )


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _pre(text: str, limit: int = TEXT_LIMIT) -> str:
    text = text if len(text) <= limit else text[:limit] + f"\n… ({len(text) - limit:,} more characters in the store)"
    return f"<pre>{_e(text)}</pre>"


def _table(headers: Sequence[str], rows: Iterable[Sequence[Any]], numeric: Sequence[bool] = ()) -> str:
    """An HTML table; cells are escaped unless passed as `_Raw`."""

    def cell(tag: str, value: Any, i: int) -> str:
        cls = ' class="num"' if i < len(numeric) and numeric[i] else ""
        content = value.html if isinstance(value, _Raw) else _e(value)
        return f"<{tag}{cls}>{content}</{tag}>"

    head = "".join(cell("th", h, i) for i, h in enumerate(headers))
    body = "".join("<tr>" + "".join(cell("td", v, i) for i, v in enumerate(row)) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


@dataclass(frozen=True)
class _Raw:
    html: str


def data_uri(path: Path) -> str:
    """A file as a `data:` URI (PNG, SVG or JPEG by suffix)."""
    kind = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
    mime = kind.get(path.suffix.lower(), "application/octet-stream")
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def thumbnail_uri(path: Path) -> str:
    """A camera frame for the timeline: small PNGs as they are, larger ones shrunk to a JPEG thumbnail."""
    if path.stat().st_size <= EMBED_AS_IS_BYTES:
        return data_uri(path)
    with Image.open(path) as stored:
        image = stored.convert("RGB")
        if image.width > THUMBNAIL_WIDTH:
            height = max(1, round(image.height * THUMBNAIL_WIDTH / image.width))
            image = image.resize((THUMBNAIL_WIDTH, height), Image.Resampling.LANCZOS)
        buffer = io.BytesIO()
        image.save(buffer, format="JPEG", quality=75)
    return f"data:image/jpeg;base64,{base64.b64encode(buffer.getvalue()).decode('ascii')}"


def _figure(path: Path, caption: str, width: int = 560) -> str:
    """An embedded PNG figure, `width` CSS pixels wide at most (it shrinks with the window)."""
    return (
        f'<figure style="max-width: {width}px"><img src="{data_uri(path)}" alt="{_e(caption)}">'
        f"<figcaption>{_e(caption)}</figcaption></figure>"
    )


def _cards(items: Iterable[tuple[str, Any]]) -> str:
    return (
        '<div class="cards">'
        + "".join(f'<div class="card"><b>{_e(v)}</b><span>{_e(k)}</span></div>' for k, v in items)
        + "</div>"
    )


def _number(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


# --- a run -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Run:
    """Everything a run's report shows, read once from its directory."""

    out: Path
    config: ExploreConfig | None
    meta: Mapping[str, Any]
    episodes: tuple[EpisodeRecord, ...]
    cycles: tuple[CycleRecord, ...]
    steps: tuple[StepRecord, ...]
    calls: tuple[CallRecord, ...]
    metrics: Mapping[str, Any] | None
    complete: bool


def _read_run(out: Path) -> _Run:
    try:
        config = ExploreConfig.load(out / CONFIG_FILE)
    except ConfigError:
        config = None
    with RunStore.open(out / STORE_FILE) as store:
        meta = {key: store.get_meta(key) for key in ("method", "started", "version", "stopped", "limit_changes")}
        if config is None and store.config:
            try:
                config = ExploreConfig.from_dict(store.config)
            except ConfigError:
                config = None
        episodes = tuple(store.episodes())
        cycles = tuple(store.cycles())
        steps = tuple(store.steps())
        calls = tuple(store.model_calls())
        metrics = read_metrics(out)
        if metrics is None and steps and config is not None:  # an interrupted run: its metrics so far
            method = store.get_meta("method") or method_name(config.agent)
            stopped = stopped_message(store)
            metrics = metrics_of(config, steps, cycles, episodes, store.call_totals(), method=method, stopped=stopped)
    complete = (
        metrics is not None
        and config is not None
        and metrics.get("interactions") == config.steps
        and (out / METRICS_FILE).is_file()
    )
    return _Run(out, config, meta, episodes, cycles, steps, calls, metrics, complete)


def run_page(out: Path) -> str:
    """The HTML report of the run directory `out`, complete or interrupted."""
    run = _read_run(Path(out))
    method = run.meta.get("method") or (method_name(run.config.agent) if run.config else "run")
    total = run.config.steps if run.config else len(run.steps)
    status = "complete" if run.complete else f"interrupted: {len(run.steps)} of {total} interactions"
    stopped = run.meta.get("stopped")
    if not run.complete and isinstance(stopped, dict) and stopped.get("message"):
        status = f"stopped at a limit ({stopped['message']}): {len(run.steps)} of {total} interactions"
    body = [
        f"<h1>Run report: {_e(method)}</h1>",
        f'<p class="sub">{_e(run.out.resolve().name)} · {_e(status)} · started {_e(run.meta.get("started") or "?")}'
        f" · ive {_e(run.meta.get('version') or '?')}</p>",
    ]
    body += _run_summary(run)
    body += _run_figures(run)
    body += _run_config(run)
    body += _timeline(run)
    return _page(f"ive run report: {method}", body)


def _run_summary(run: _Run) -> list[str]:
    m = run.metrics
    if m is None:
        return ["<h2>Metrics</h2>", "<p>The run has no interactions yet.</p>"]
    cost = m.get("cost_usd")
    cards = [
        ("unique scene graphs", m.get("unique_scene_graphs")),
        ("entropy (nats)", _number(m.get("state_entropy"))),
        ("information gain (nats)", _number(m.get("information_gain"))),
        ("empowerment (nats)", _number(m.get("empowerment"))),
        ("interactions", m.get("interactions")),
        ("episodes", m.get("episodes")),
        ("failed skills", m.get("failures")),
        ("model calls", m.get("model_calls", 0)),
        ("failed model calls", m.get("failed_model_calls", 0)),
        ("fallback cycles (no usable plan)", m.get("model_fallback_cycles", 0)),
        ("tokens (prompt + completion)", f"{m.get('prompt_tokens', 0):,} + {m.get('completion_tokens', 0):,}"),
        ("cost (USD)", "–" if cost is None else f"{cost:.4f}"),
        ("s / interaction", _number(m.get("seconds_per_interaction"))),
    ]
    rows = [
        (key, _number(value))
        for key, value in m.items()
        if key not in ("growth_curve", "entropy_curve", "information_gain_per_episode") and not isinstance(value, dict)
    ]
    rows += [(key, json.dumps(value)) for key, value in m.items() if isinstance(value, dict)]
    return [
        "<h2>Metrics</h2>",
        '<p class="sub">Appendix A metrics on the evaluation scene graphs (never shown to the agent).</p>',
        *_modules_line(run),
        _cards(cards),
        '<details class="inner"><summary>All metrics</summary><div class="body">',
        _table(("metric", "value"), rows, (False, True)),
        "</div></details>",
    ]


def _modules_line(run: _Run) -> list[str]:
    """Which implementation or model backend each module used, and the run's limits, as one line."""
    modules = (run.metrics or {}).get("modules") or dict(getattr(run.config.agent, "modules", {}) if run.config else {})
    if not modules:
        return []
    agent = run.config.agent if run.config else None
    used = getattr(agent, "backends", {}) or {}
    parts = [
        f"{_e(module)}: <b>{_e(choice)}</b>" + ("" if module in used or choice == "none" else " (offline)")
        for module, choice in modules.items()
    ]
    limits = (run.metrics or {}).get("limits") or {}
    if limits.get("max_calls") is not None:
        parts.append(f"at most {limits['max_calls']:,} model calls")
    if limits.get("max_cost") is not None:
        parts.append(f"at most {usd(limits['max_cost'])}")
    changes = run.meta.get("limit_changes") or []
    if changes:
        parts.append(f"limits changed on resume {len(changes)}×")
    return [f'<p class="sub">{" · ".join(parts)}</p>']


def _run_figures(run: _Run) -> list[str]:
    if run.metrics is None:
        return []
    growth, entropy = run.out / "growth.png", run.out / "entropy.png"
    parts = ["<h2>Figures</h2>", '<div class="figures">']
    if growth.is_file() and entropy.is_file() and run.complete:
        parts += [_figure(growth, "Unique evaluation scene graphs"), _figure(entropy, "Entropy of visited graphs")]
    else:  # an interrupted run has no plots yet: draw them from its metrics so far
        with tempfile.TemporaryDirectory() as scratch:
            g = plot_growth(dict(run.metrics), Path(scratch) / "growth.png")
            h = plot_entropy(dict(run.metrics), Path(scratch) / "entropy.png")
            parts += [_figure(g, "Unique evaluation scene graphs (so far)"), _figure(h, "Entropy (so far)")]
    parts.append("</div>")
    return parts


def _run_config(run: _Run) -> list[str]:
    if run.config is None:
        return []
    rows = [(key, json.dumps(value)) for key, value in run.config.to_dict().items()]
    return [
        '<details class="inner"><summary>Configuration (config.json)</summary><div class="body">',
        _table(("field", "value"), rows),
        "</div></details>",
    ]


def _timeline(run: _Run) -> list[str]:
    frames = run.out / "frames"
    steps_by_cycle: dict[int, list[StepRecord]] = defaultdict(list)
    for step in run.steps:
        steps_by_cycle[step.cycle].append(step)
    calls_by_cycle: dict[int, list[CallRecord]] = defaultdict(list)
    for call in run.calls:
        calls_by_cycle[call.cycle].append(call)
    starts = sorted(run.episodes, key=lambda e: e.first_step)
    seen: set[str] = set()
    previous_eval: dict[int, str] = {e.episode: e.eval_graph for e in run.episodes}
    parts = [
        "<h2>Timeline</h2>",
        f'<p class="sub">{len(run.cycles)} cycles, {len(run.steps)} interactions. Each cycle: the Explorer imagines '
        "a scene graph and skills, the Verifier decides, the skills are executed. Open a cycle for its details."
        + ("" if frames.is_dir() else " Frames were not saved for this run.")
        + "</p>",
    ]
    for cycle in run.cycles:
        steps = steps_by_cycle.get(cycle.cycle, [])
        first = steps[0].step if steps else cycle.first_step
        while starts and starts[0].first_step <= first:
            episode = starts.pop(0)
            parts.append(_episode_header(episode, frames))
            seen.add(episode.eval_graph)
        parts.append(_cycle_entry(cycle, steps, calls_by_cycle.get(cycle.cycle, []), frames, seen, previous_eval))
    return parts


def _episode_header(episode: EpisodeRecord, frames: Path) -> str:
    stem = f"episode{episode.episode:03d}_start"
    return (
        f'<div class="episode"><b>Episode {episode.episode}</b> · layout seed {episode.seed} · from interaction '
        f"{episode.first_step}"
        + _thumbs(frames, stem)
        + '<div class="grid2"><div><h4>agent scene graph at the start</h4>'
        + _pre(episode.agent_graph or "(none)")
        + "</div><div><h4>evaluation scene graph at the start</h4>"
        + _pre(episode.eval_graph)
        + "</div></div></div>"
    )


def _thumbs(frames: Path, stem: str) -> str:
    images = []
    for view in ("top", "front"):
        path = frames / f"{stem}_{view}.png"
        if path.is_file():
            images.append(f'<img src="{thumbnail_uri(path)}" alt="{_e(view)} camera" title="{_e(view)} camera">')
    return f'<div class="thumbs">{"".join(images)}</div>' if images else ""


def _cycle_entry(
    cycle: CycleRecord,
    steps: Sequence[StepRecord],
    calls: Sequence[CallRecord],
    frames: Path,
    seen: set[str],
    previous_eval: dict[int, str],
) -> str:
    record = cycle.record
    attempts = record.get("attempts", [])
    succeeded = sum(s.succeeded for s in steps)
    news = []
    step_html = []
    for step in steps:
        is_new = step.eval_graph not in seen
        seen.add(step.eval_graph)
        news.append(is_new)
        before = previous_eval.get(step.episode, "")
        previous_eval[step.episode] = step.eval_graph
        step_html.append(_step_entry(step, frames, before, is_new))
    tokens = sum(c.prompt_tokens + c.completion_tokens for c in calls)
    span = "no interaction" if not steps else (
        f"step {steps[0].step}" if len(steps) == 1 else f"steps {steps[0].step}–{steps[-1].step}"
    )  # fmt: skip
    summary = [
        f"<b>cycle {cycle.cycle}</b> · {span}",
        _source_badge(record.get("source", "")),
        _verdicts_badges(attempts),
        f"{succeeded}/{len(steps)} skills succeeded" if steps else "",
        f"+{sum(news)} new graph{'s' * (sum(news) != 1)}" if steps else "",
        f"{len(calls)} model call{'s' * (len(calls) != 1)}, {tokens:,} tokens" if calls else "",
    ]
    body = ['<div class="body">']
    body += [_attempt_entry(i, a, len(attempts)) for i, a in enumerate(attempts)]
    retrieved = record.get("retrieved", [])
    if retrieved:
        rows = [(_number(r.get("distance")), _Raw(_pre(r.get("graph", "")))) for r in retrieved]
        body.append(f'<details class="inner"><summary>retrieved from memory ({len(retrieved)})</summary>')
        body.append('<div class="body">' + _table(("edit distance", "scene graph"), rows) + "</div></details>")
    executed = record.get("executed", [])
    body.append(
        f"<h4>executed ({_e(record.get('source', '?'))})</h4>"
        + ("<ol>" + "".join(f"<li>{_e(s)}</li>" for s in executed) + "</ol>" if executed else "<p>nothing</p>")
    )
    body += step_html
    if calls:
        body.append(_calls_entry(calls))
    seconds = record.get("seconds")
    if seconds:
        timing = ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items())
        body.append(f'<p class="muted">time in this cycle: {_e(timing)}</p>')
    body.append("</div>")
    head = " · ".join(part for part in summary if part)
    return f"<details><summary>{head}</summary>{''.join(body)}</details>"


def _source_badge(source: str) -> str:
    kind = "yes" if source in ("approved", "unverified") else "no" if source.startswith("failed") else "info"
    return f'<span class="badge {kind}">{_e(source or "?")}</span>'


def _verdicts_badges(attempts: Sequence[Mapping[str, Any]]) -> str:
    marks = []
    for attempt in attempts:
        verdict = attempt.get("verdict")
        if verdict is None:
            marks.append("error" if attempt.get("error") else "unverified")
        else:
            marks.append("YES" if verdict.get("approved") else "NO")
    return f"Verifier: {', '.join(marks)}" if marks else ""


def _attempt_entry(index: int, attempt: Mapping[str, Any], count: int) -> str:
    title = f"imagined plan {index + 1} of {count}" if count > 1 else "imagined plan"
    parts = [f'<div class="step"><h4>{_e(title)}</h4>']
    desired = attempt.get("desired_graph")
    parts.append('<div class="grid2"><div><b>desired (imagined) scene graph</b>')
    parts.append(_pre(desired) if desired else "<p class=muted>none</p>")
    parts.append("</div><div><b>skills</b>")
    skills = attempt.get("skills") or []
    parts.append("<ol>" + "".join(f"<li>{_e(s)}</li>" for s in skills) + "</ol>" if skills else "<p>none</p>")
    reasoning = attempt.get("reasoning")
    if reasoning:
        parts.append(f"<b>reasoning</b>{_pre(reasoning)}")
    parts.append("</div></div>")
    problems = attempt.get("problems") or []
    if problems:
        parts.append("<b>problems with the proposal</b><ul>" + "".join(f"<li>{_e(p)}</li>" for p in problems) + "</ul>")
    verdict = attempt.get("verdict")
    if verdict is not None:
        approved = bool(verdict.get("approved"))
        line = f'<span class="badge {"yes" if approved else "no"}">Verifier: {"YES" if approved else "NO"}</span>'
        if verdict.get("declutter"):
            line += '<span class="badge info">declutter</span>'
        if verdict.get("reason"):
            line += f" {_e(verdict['reason'])}"
        if verdict.get("suggestion"):
            line += f' <span class="muted">suggestion: {_e(verdict["suggestion"])}</span>'
        parts.append(f"<p>{line}</p>")
    elif not attempt.get("error"):
        parts.append('<p><span class="badge info">not verified</span></p>')
    if attempt.get("error"):
        parts.append(f'<p class="fail">error: {_e(attempt["error"])}</p>')
    parts.append("</div>")
    return "".join(parts)


def _step_entry(step: StepRecord, frames: Path, eval_before: str, is_new: bool) -> str:
    outcome = step.outcome
    if step.succeeded:
        result = '<span class="ok">succeeded</span>'
    else:
        result = f'<span class="fail">failed: {_e(outcome.get("failure") or "?")}</span>'
    message = outcome.get("message")
    if message and message != "ok":
        result += f" <span class=muted>{_e(message)}</span>"
    moved = [f"{k}: {', '.join(outcome[k])}" for k in ("toppled", "left_workspace", "disturbed") if outcome.get(k)]
    if moved:
        result += f' <span class="muted">({_e("; ".join(moved))})</span>'
    new = '<span class="badge new">new evaluation graph</span>' if is_new else ""
    return (
        f'<div class="step"><b>interaction {step.step}</b> · <code>{_e(step.skill)}</code> · {result} {new}'
        f' <span class="muted">· action {_e(step.action_key)} · {step.seconds:.2f} s</span>'
        + _thumbs(frames, f"step{step.step:05d}")
        + '<div class="grid2"><div><b>agent scene graph after</b>'
        + _graph_change(step.agent_before, step.agent_graph)
        + "</div><div><b>evaluation scene graph after</b>"
        + _graph_change(eval_before, step.eval_graph)
        + "</div></div></div>"
    )


def _graph_change(before: str, after: str) -> str:
    """The graph after an interaction, with the relations it gained and lost."""
    if not after:
        return '<p class="muted">(none)</p>'
    try:
        old = set(parse_recorded(before).edges) if before else set()
        new = set(parse_recorded(after).edges)
    except SceneGraphError:
        return _pre(after)
    changes = [f'<div class="added">+ {_e(r)}</div>' for r in sorted(new - old)]
    changes += [f'<div class="removed">− {_e(r)}</div>' for r in sorted(old - new)]
    return _pre(after) + ("".join(changes) if changes else '<div class="muted">no change</div>')


def _calls_entry(calls: Sequence[CallRecord]) -> str:
    rows = []
    for c in calls:
        detail = (
            '<details class="inner"><summary>prompt and reply</summary><div class="body"><b>prompt</b>'
            + _pre(c.prompt)
            + (f"<i>images: {_e(', '.join(c.image_sha256))}</i>" if c.image_sha256 else "")
            + "<b>reply</b>"
            + _pre(c.response or "(none)")
            + "</div></details>"
        )
        rows.append(
            (
                c.module,
                c.attempt,
                c.model,
                c.prompt_tokens,
                c.completion_tokens,
                f"{c.latency_s:.2f}",
                "–" if c.cost_usd is None else f"{c.cost_usd:.5f}",
                "yes" if c.cached else "",
                c.error,
                _Raw(detail),
            )
        )
    headers = ("module", "attempt", "model", "prompt tokens", "completion tokens", "latency (s)", "cost (USD)",
               "cached", "error", "")  # fmt: skip
    return "<h4>model calls</h4>" + _table(headers, rows, (False, True, False, True, True, True, True))


# --- a comparison ----------------------------------------------------------------------------------


def comparison_page(out: Path, runs: bool = False) -> str:
    """The HTML report of the comparison directory `out` (and, with `runs`, each run's report)."""
    try:
        comparison = load_comparison(Path(out))
    except CompareError as error:
        raise ReportError(str(error)) from None
    metrics = load_run_metrics(comparison.run_dirs())  # read once: for the tables and for the runs
    summaries = summarize_metrics(comparison.run_dirs(), metrics, comparison.methods)
    if runs:
        for _, _, run_dir in comparison.run_dirs():
            if (run_dir / STORE_FILE).is_file():
                write_report(run_dir)
    h = comparison.header
    seeds = len(comparison.seeds)
    body = [
        "<h1>Comparison report</h1>",
        f'<p class="sub">{len(comparison.methods)} methods × {seeds} seed{"s" * (seeds != 1)} · '
        f"{comparison.steps} interactions · preset {_e(comparison.preset or 'random objects')} · episodes of "
        f"{comparison.episode_length} · run with {_e(comparison.backend)} · updated {_e(h.get('updated', '?'))}</p>",
    ]
    body += _comparison_figures(comparison.out)
    body += _comparison_tables(summaries)
    body += _downstream_section(comparison.out)
    body += _jobs_table(comparison, metrics)
    return _page("ive comparison report", body)


def _comparison_figures(out: Path) -> list[str]:
    figures = [
        ("growth.png", "Unique scene graphs over interactions (mean ± sd over seeds)", 560),
        ("entropy.png", "Entropy of visited scene graphs over interactions", 560),
        ("bars.png", "Unique scene graphs, entropy, information gain and empowerment (mean ± sd over seeds)", 1180),
    ]
    present = [(out / name, caption, width) for name, caption, width in figures if (out / name).is_file()]
    if not present:
        return ["<h2>Figures</h2>", "<p>No run has finished yet, so there are no figures.</p>"]
    links = " · ".join(f'<a href="{_e(p.with_suffix(".svg").name)}">{_e(p.stem)}.svg</a>' for p, _, _ in present)
    return [
        "<h2>Figures</h2>",
        '<div class="figures">',
        *(_figure(path, caption, width) for path, caption, width in present),
        "</div>",
        f'<p class="muted">Vector versions beside this file: {links}</p>',
    ]


def protocol_page(out: Path) -> str:
    """The HTML report of an ``ive downstream run`` directory: its tables and figures, and its runs' metrics."""
    body = ["<h1>Downstream protocol report</h1>", f'<p class="sub">{_e(out)}</p>']
    body += _downstream_section(out, folder=out, link="downstream.md")
    if (out / "runs" / COMPARISON_FILE).is_file():
        comparison = load_comparison(out / "runs")
        metrics = load_run_metrics(comparison.run_dirs())
        body += _comparison_tables(summarize_metrics(comparison.run_dirs(), metrics, comparison.methods))
    return _page("ive downstream report", body)


def _downstream_section(out: Path, folder: Path | None = None, link: str = "downstream/downstream.md") -> list[str]:
    """The downstream protocol's tables and figures, when ``ive compare --downstream`` (or ``ive downstream
    compare``) has written them under ``out/downstream`` (or `folder`); nothing otherwise."""
    from ive.downstream.report import SUMMARY_FILE

    folder = folder or out / "downstream"
    try:
        summary = json.loads((folder / SUMMARY_FILE).read_text())
        tables = [(t["title"], t["note"], t["header"], t["rows"]) for t in summary["tables"]]
        figures = [folder / name for name in summary.get("figures", [])]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, KeyError, TypeError) as error:
        return ["<h2>Downstream models</h2>", f"<p>{_e(folder / SUMMARY_FILE)} cannot be read: {_e(error)}</p>"]
    parts = [
        "<h2>Downstream models</h2>",
        '<p class="sub">The paper\'s Tables 1 and 2 from the downstream protocol: policies and a world model trained '
        "on each run's experience at equal budgets, over explorer and training seeds, beside chance, oracle replay "
        'and the planner-demonstration control. All of it in <a href="downstream/downstream.md">downstream.md</a>, '
        "with the goal sets.</p>",
    ]
    for title, note, header, rows in tables:
        parts += [f"<h3>{_e(title)}</h3>", f'<p class="sub">{_e(note)}</p>']
        parts.append(_table(header, rows, [False, *([True] * (len(header) - 1))]))
    parts += [
        '<div class="figures">',
        *(_figure(path, path.stem.replace("_", " "), 900) for path in figures if path.is_file()),
        "</div>",
    ]
    return parts


def _comparison_tables(summaries: Sequence[MethodSummary]) -> list[str]:
    metric_rows = [(s.method, s.runs, *(metric_cell(s, k) for k in METRICS)) for s in summaries]
    parts = [
        "<h2>Exploration metrics</h2>",
        '<p class="sub">Mean ± sample sd over the seeds with a finished run (n); entropy, information gain and '
        'empowerment in nats. Also in <a href="table.md">table.md</a> and <a href="table.csv">table.csv</a>.</p>',
        _table(("method", "n", *METRICS.values()), metric_rows, (False, True, True, True, True, True)),
    ]
    references = references_of(summaries)
    if references:
        parts += [
            "<h3>Ratios to the baselines</h3>",
            "<p class=\"sub\">Ratio of the method's mean to the baseline's.</p>",
        ]
    for ref in references:
        headers = ["method", *(f"{m} ÷ {ref}" for m in METRICS.values())]
        rows = [(s.method, *(ratio_cell(s, ref, k) for k in METRICS)) for s in summaries]
        parts.append(_table(headers, rows, (False, *[True] * len(METRICS))))
    cost_rows = [(s.method, *(cost_cell(s, k) for k in COSTS)) for s in summaries]
    parts += [
        "<h3>Cost per run</h3>",
        '<p class="sub">Means over seeds: model calls and tokens of the whole run, seconds per interaction.</p>',
        _table(("method", *COSTS.values()), cost_rows, (False, *[True] * len(COSTS))),
    ]
    return parts


def _jobs_table(comparison: Comparison, run_metrics: Mapping[Path, Mapping[str, Any]]) -> list[str]:
    rows = []
    for job in comparison.jobs:
        run_dir = comparison.out / job["dir"]
        metrics = run_metrics.get(run_dir, {})
        link = (
            _Raw(f'<a href="{_e(Path(job["dir"]) / REPORT_FILE)}">report</a>')
            if (run_dir / REPORT_FILE).is_file()
            else ""
        )
        status = job["status"]
        badge = "no" if status == FAILED else "yes" if status in ("ran", "resumed", "skipped") else "info"
        error = job.get("error") or ""
        error_cell = _Raw(_pre(error, 1500)) if error else ""
        rows.append(
            (
                job["method"],
                job["seed"],
                _Raw(f'<span class="badge {badge}">{_e(status)}</span>'),
                _number(metrics.get("interactions")),
                _number(metrics.get("unique_scene_graphs")),
                _number(metrics.get("state_entropy")),
                f"{job.get('seconds', 0):.1f}",
                _Raw(f"<code>{_e(job['dir'])}</code>"),
                link,
                error_cell,
            )
        )
    headers = ("method", "seed", "status", "interactions", "unique", "entropy", "seconds", "directory", "", "error")
    failed = sum(1 for job in comparison.jobs if job["status"] == FAILED)
    note = f" {failed} failed: rerun `ive compare` with the same options to retry them." if failed else ""
    return [
        "<h2>Runs</h2>",
        f'<p class="sub">Each (method, seed) is its own run directory.{_e(note)}</p>',
        _table(headers, rows, (False, True, False, True, True, True, True)),
    ]
