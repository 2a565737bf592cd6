"""`ive report`: one self-contained HTML page per run or comparison, checked as HTML and in headless Chromium.

The browser checks drive Debian's Chromium through Playwright (the shared `browser` fixture of
tests/conftest.py): console errors and uncaught exceptions, every request the page makes, whether each image
decoded, and a screenshot whose figure regions must hold the figures' colours. Each check is also run on a
page built to fail it, so a check that cannot fail would be noticed.
"""

from __future__ import annotations

import base64
import html
import io
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ive.compare import compare
from ive.methods import config_for, explore
from ive.report import REPORT_FILE, ReportError, comparison_page, write_report
from ive.runs.store import CallRecord, CycleRecord, RunStore

TAB_BLUE, TAB_ORANGE = (31, 119, 180), (255, 127, 14)
WIDTH, HEIGHT = 1280, 1600


@pytest.fixture(scope="module")
def comparison(tmp_path_factory) -> Path:
    """A 2 methods x 2 seeds comparison with frames, two episodes per run, and every report written."""
    out = tmp_path_factory.mktemp("report") / "cmp"
    compare(["ive", "random"], 2, 3, "vima5", out, workers=0, save_frames=True, episode_length=2, empowerment_states=2)
    write_report(out, runs=True)
    return out


@pytest.mark.slow
def test_a_comparison_report_is_one_self_contained_file(comparison: Path):
    page = (comparison / REPORT_FILE).read_text()
    assert_self_contained(page)
    assert page.count('<img src="data:image/png;base64,') == 3  # growth, entropy, bars
    for text in ("Exploration metrics", "unique scene graphs ÷ random", "Cost per run", "ive/seed1/report.html"):
        assert html.escape(text) in page
    for method in ("ive", "random"):
        for seed in (0, 1):
            assert (comparison / method / f"seed{seed}" / REPORT_FILE).is_file()


@pytest.mark.slow
def test_a_comparison_report_reads_each_runs_metrics_once(comparison: Path, monkeypatch: pytest.MonkeyPatch):
    reads: list[Path] = []
    read_text = Path.read_text

    def counting(self: Path, *args, **kwargs) -> str:
        if self.name == "metrics.json":
            reads.append(self.parent)
        return read_text(self, *args, **kwargs)

    monkeypatch.setattr(Path, "read_text", counting)
    comparison_page(comparison)
    assert sorted(reads) == sorted(comparison / m / f"seed{s}" for m in ("ive", "random") for s in (0, 1))


@pytest.mark.slow
def test_a_run_report_has_a_timeline_entry_for_every_cycle_and_interaction(comparison: Path):
    run_dir = comparison / "ive" / "seed0"
    page = (run_dir / REPORT_FILE).read_text()
    assert_self_contained(page)
    with RunStore.open(run_dir / "run.sqlite") as store:
        cycles, steps, episodes = list(store.cycles()), list(store.steps()), store.episodes()
    assert page.count("<details><summary><b>cycle ") == len(cycles)
    for cycle in cycles:
        for attempt in cycle.record["attempts"]:
            if attempt["desired_graph"]:
                assert html.escape(attempt["desired_graph"]) in page  # the Explorer's imagined graph
            for skill in attempt["skills"]:
                assert html.escape(skill) in page
            if attempt["verdict"] is not None:
                assert ("Verifier: YES" if attempt["verdict"]["approved"] else "Verifier: NO") in page
    for step in steps:
        assert f"<b>interaction {step.step}</b>" in page
        assert html.escape(step.eval_graph) in page and html.escape(step.agent_graph) in page
    assert len(episodes) == 2 and page.count('<div class="episode">') == 2
    thumbnails = re.findall(r'<img src="data:image/(?:png|jpeg);base64,[^"]+" alt="(top|front) camera"', page)
    assert len(thumbnails) == 2 * (len(steps) + len(episodes))  # both views after each interaction and at starts
    assert "Unique evaluation scene graphs" in page and "complete" in page


@pytest.mark.slow
def test_model_calls_and_tokens_show_in_their_cycle(comparison: Path, tmp_path: Path):
    run_dir = tmp_path / "run"
    shutil.copytree(comparison / "ive" / "seed1", run_dir)
    with RunStore.open(run_dir / "run.sqlite") as store:
        cycle = store.next_cycle()
        record = {"retrieved": [], "executed": [], "source": "failed:arrange", "attempts": [
            {"desired_graph": None, "skills": [], "reasoning": "", "problems": [], "verdict": None,
             "error": "explorer reply had no skills"}]}  # fmt: skip
        call = CallRecord(cycle=cycle, step=None, module="explorer", attempt=0, model="gpt-4o",
                          prompt="[user] imagine a <novel> scene", image_sha256=("ab12cd34",), response="no idea",
                          prompt_tokens=1234, completion_tokens=56, latency_s=1.5, cost_usd=0.0042)  # fmt: skip
        store.record_cycle(CycleRecord(cycle, store.count_steps(), record), [call])
    page = write_report(run_dir).read_text()
    assert f"<b>cycle {cycle}</b> · no interaction" in page
    assert "1 model call, 1,290 tokens" in page
    assert "imagine a &lt;novel&gt; scene" in page and "<novel>" not in page  # escaped, never markup
    assert "explorer reply had no skills" in page and "0.00420" in page and "ab12cd34" in page


def test_an_interrupted_run_reports_what_it_has(tmp_path: Path):
    out = tmp_path / "run"

    def interrupt(progress):
        if progress.step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        explore(config_for("random", steps=5, save_frames=False), out, interrupt)
    page = write_report(out).read_text()
    assert "interrupted: 2 of 5 interactions" in page and "(so far)" in page
    assert "Frames were not saved" in page
    assert_self_contained(page)


def test_a_directory_that_is_no_run_is_refused(tmp_path: Path):
    with pytest.raises(ReportError, match="neither a run directory"):
        write_report(tmp_path)


def assert_self_contained(page: str) -> None:
    """Nothing in the page asks for another file from a server: no scripts, fonts, styles or images by URL."""
    assert "<script" not in page and "@import" not in page and "@font-face" not in page
    for url in re.findall(r'(?:src|href)="([^"]*)"', page) + re.findall(r"url\(([^)]*)\)", page):
        assert url.startswith("data:") or not re.match(r"^[a-z][a-z0-9+.-]*:|^//", url), url


# --- headless Chromium -----------------------------------------------------------------------------

IMAGES_JS = """() => new Promise(done => requestAnimationFrame(() => done([...document.images].map(i => ({
    alt: i.alt, complete: i.complete, width: i.naturalWidth, box: i.getBoundingClientRect().toJSON(),
    shown: i.getClientRects().length > 0})))))"""


@dataclass
class Loaded:
    """What a page did in the browser: its console errors, its requests, its images, and a screenshot."""

    errors: list[str]
    requests: list[str]
    images: list[dict]
    screenshot: Image.Image = field(repr=False)


def load(browser, page_file: Path, open_first_details: bool = False) -> Loaded:
    """Open `page_file` in a new WIDTH x HEIGHT page and collect what it did: uncaught exceptions, console
    errors (failed loads included), every request, each image's state, and a screenshot."""
    errors: list[str] = []
    requests: list[str] = []
    page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
    try:
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.on("console", lambda message: errors.append(message.text) if message.type in ("error", "assert") else None)
        page.on("request", lambda request: requests.append(request.url))
        page.goto(page_file.resolve().as_uri(), wait_until="load")
        if open_first_details:
            page.evaluate("document.querySelector('details:not(.inner)').open = true")
        images = page.evaluate(IMAGES_JS)
        shot = page.screenshot()
    finally:
        page.close()
    return Loaded(errors, requests, images, Image.open(io.BytesIO(shot)).convert("RGB"))


def offsite_requests(loaded: Loaded) -> list[str]:
    return [url for url in loaded.requests if not url.startswith(("file:", "data:", "about:"))]


def figure_problems(loaded: Loaded, captions: list[str], colours: list[tuple[int, int, int]]) -> list[str]:
    """Why the figures with these captions are not visibly there (empty when they are).

    Each must have decoded, be laid out at a useful size, and its screenshot region must be mostly
    drawn (not blank) and hold the method colours of the plot lines or bars.
    """
    problems = []
    pixels = np.asarray(loaded.screenshot, dtype=float)
    for caption in captions:
        image = next((i for i in loaded.images if i["alt"].startswith(caption)), None)
        if image is None:
            problems.append(f"no image {caption!r}")
            continue
        if not image["complete"] or image["width"] == 0:
            problems.append(f"{caption!r} did not decode")
        box = image["box"]
        if box["width"] < 300 or box["height"] < 150 or box["y"] + box["height"] > HEIGHT:
            problems.append(f"{caption!r} is not shown at a useful size in the first screen: {box}")
            continue
        top, left = int(box["y"]), int(box["x"])
        region = pixels[top : top + int(box["height"]), left : left + int(box["width"])]
        drawn = (region.min(axis=-1) < 235).mean()
        if drawn < 0.03:
            problems.append(f"{caption!r} region is blank ({drawn:.1%} drawn)")
        for colour in colours:
            close = ((region - np.array(colour)) ** 2).sum(axis=-1) < 40**2
            if close.sum() < 150:
                problems.append(f"{caption!r} region has only {close.sum()} pixels of colour {colour}")
    return problems


@pytest.mark.slow
def test_the_comparison_report_renders_its_figures_in_chromium(comparison: Path, browser):
    loaded = load(browser, comparison / REPORT_FILE)
    assert loaded.errors == []
    assert offsite_requests(loaded) == []
    page = np.asarray(loaded.screenshot)
    assert (page.min(axis=-1) < 200).mean() > 0.05, "the screenshot is nearly blank"
    captions = ["Unique scene graphs over interactions", "Unique scene graphs, entropy", "Entropy of visited"]
    assert figure_problems(loaded, captions[:2], [TAB_BLUE, TAB_ORANGE]) == []
    assert all(i["complete"] and i["width"] > 0 for i in loaded.images)


@pytest.mark.slow
def test_a_run_report_renders_and_its_timeline_opens_in_chromium(comparison: Path, browser):
    loaded = load(browser, comparison / "ive" / "seed0" / REPORT_FILE, open_first_details=True)
    assert loaded.errors == [] and offsite_requests(loaded) == []
    assert figure_problems(loaded, ["Unique evaluation scene graphs"], [TAB_BLUE]) == []
    assert figure_problems(loaded, ["Entropy of visited graphs"], [TAB_ORANGE]) == []
    frames = [i for i in loaded.images if i["alt"].endswith("camera")]
    assert frames and all(i["complete"] and i["width"] == 256 for i in frames)
    shown = [i for i in frames if i["shown"]]
    assert len(shown) >= 2 * 2 + 2 * 2  # two episode starts and the opened cycle's two interactions, two views each
    assert all(i["box"]["width"] <= 140 for i in shown)  # thumbnails, not full frames


@pytest.mark.slow
def test_the_browser_checks_fail_on_a_broken_page(comparison: Path, browser, tmp_path: Path):
    page = (comparison / REPORT_FILE).read_text()
    broken = tmp_path / "broken.html"
    corrupt = re.sub(r'src="data:image/png;base64,[^"]{64}', 'src="data:image/png;base64,AAAA', page)
    broken.write_text(corrupt.replace("</body>", '<img src="http://127.0.0.1:9/x.png" alt="offsite">'
                                                 "<script>missing_function()</script></body>"))  # fmt: skip
    loaded = load(browser, broken)
    assert any("missing_function" in error for error in loaded.errors)
    assert offsite_requests(loaded) == ["http://127.0.0.1:9/x.png"]
    problems = figure_problems(loaded, ["Unique scene graphs over interactions"], [TAB_BLUE, TAB_ORANGE])
    assert any("did not decode" in p for p in problems)
    white = io.BytesIO()
    Image.new("RGB", (600, 400), "white").save(white, format="PNG")
    blank_figures = tmp_path / "blank-figures.html"
    uri = "data:image/png;base64," + base64.b64encode(white.getvalue()).decode()
    blank_figures.write_text(re.sub(r'src="data:image/png;base64,[^"]+"', f'src="{uri}"', page))
    problems = figure_problems(load(browser, blank_figures), ["Unique scene graphs over interactions"], [TAB_BLUE])
    assert any("is blank" in p for p in problems) and any("pixels of colour" in p for p in problems), problems
    blank = tmp_path / "blank.html"
    blank.write_text("<!DOCTYPE html><html><body></body></html>")
    assert (np.asarray(load(browser, blank).screenshot).min(axis=-1) < 200).mean() < 0.01
