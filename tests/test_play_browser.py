"""`ive play` and `ive view` in headless Chromium (Playwright driving Debian's /usr/bin/chromium): a person's
skills typed (with completion) and clicked, bad input shown as the parser's message, a drag in hand mode,
every step found in the run store, a live run followed, a screenshot check shown to fail on a broken
page, and a short session in each mode in a comparison table beside ive and random.

The page loads nothing from the network: every request it makes is checked to go to 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ive.methods import config_for, explore
from ive.play import PlayServer, PlaySession, create_app
from ive.runs.store import RunStore
from ive.world import BACKGROUND_ID, DEFAULT_WORKSPACE

playwright_api = pytest.importorskip(
    "playwright.sync_api", reason="Playwright is not installed (pip install playwright)"
)

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)
pytestmark = [
    pytest.mark.skipif(
        CHROMIUM is None, reason="headless Chromium is not installed (Debian: apt-get install chromium)"
    ),
    pytest.mark.slow,
]
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run"]  # fmt: skip
STACK = "move(green star, Stacked On, yellow block)"


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    with playwright_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
        yield chromium
        chromium.close()


@dataclass
class Played:
    """A person's session served to a page: its run directory, session, server and the page's requests."""

    out: Path
    session: PlaySession
    server: PlayServer
    page: object
    requests: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    def steps(self) -> list:
        with RunStore.open(self.out / "run.sqlite") as store:
            return list(store.steps())

    def shown(self) -> int:
        return int(self.page.evaluate("document.body.dataset.shown"))

    def wait_shown(self, index: int, timeout: float = 10_000) -> None:
        self.page.wait_for_function(f"Number(document.body.dataset.shown) >= {index}", timeout=timeout)


@contextlib.contextmanager
def playing(browser, out: Path, mode: str = "novice", steps: int = 50, **options) -> Iterator[Played]:
    session = PlaySession.start(config_for(f"human-{mode}", steps=steps, **options), out)
    session.wait_ready()
    with PlayServer(create_app(out, session)) as server:
        page = browser.new_page(viewport={"width": 1400, "height": 1100})
        played = Played(out, session, server, page)
        watch(page, played.requests, played.problems)
        page.goto(server.url)
        played.wait_shown(0)
        try:
            yield played
        finally:
            page.close()
            session.close()


def watch(page, requests: list[str], problems: list[str]) -> None:
    page.on("request", lambda request: requests.append(request.url))
    page.on("pageerror", lambda error: problems.append(f"uncaught: {error}"))
    page.on("console", lambda message: problems.append(message.text) if message.type == "error" else None)


def offsite(requests: list[str]) -> list[str]:
    return [url for url in requests if not url.startswith(("http://127.0.0.1:", "data:"))]


def type_skill(page, keys: list[str]) -> None:
    """Type into the skill box piece by piece; a piece "<Tab>" accepts the completion offered."""
    page.fill("#skill-input", "")
    page.click("#skill-input")
    for piece in keys:
        if piece == "<Tab>":
            page.wait_for_selector("#completions:not([hidden])")
            page.keyboard.press("Tab")
        else:
            page.keyboard.type(piece)
    page.keyboard.press("Enter")


def image_pixels(page, selector: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(page.locator(selector).screenshot())).convert("RGB"), dtype=int)


def page_point(page, view: str, col: float, row: float) -> tuple[float, float]:
    """Where image pixel (row, col) of a view lies on the page."""
    box = page.locator(f"#overlay-{view}").bounding_box()
    return box["x"] + (col + 0.5) / 256 * box["width"], box["y"] + (row + 0.5) / 128 * box["height"]


def object_pixel(session: PlaySession, name: str) -> tuple[float, float]:
    """A pixel (col, row) of the top view well inside `name`'s mask, from the live observation."""
    observation = session.channel.state().observation
    mask = observation.top.segmentation == observation.objects[name]
    rows, cols = np.nonzero(mask)
    centre = np.array([rows.mean(), cols.mean()])
    best = np.argmin((rows - centre[0]) ** 2 + (cols - centre[1]) ** 2)
    return float(cols[best]), float(rows[best])


def free_cell(session: PlaySession) -> tuple[str, float, float]:
    """A grid cell whose centre is far from every object in the top view: (cell, col, row)."""
    observation = session.channel.state().observation
    top = observation.top
    taken = np.argwhere(top.segmentation != BACKGROUND_ID)
    best = None
    for cell in DEFAULT_WORKSPACE.cells():
        x, y = DEFAULT_WORKSPACE.cell_center(cell)
        rows, cols = top.world_to_pixels(np.array([[x, y, 0.0]]))
        distance = np.min(np.hypot(taken[:, 0] - rows[0], taken[:, 1] - cols[0]))
        if best is None or distance > best[0]:
            best = (distance, cell, float(cols[0]), float(rows[0]))
    return best[1], best[2], best[3]


# --- the page ------------------------------------------------------------------------------------------


def test_the_page_shows_both_views_with_the_grid_the_graph_and_the_vocabulary(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run") as played:
        page = played.page
        for view in ("top", "front"):
            assert page.evaluate(f"document.getElementById('view-{view}').naturalWidth") == 256
            assert page.locator(f"#overlay-{view} text.cell").count() == 50
            assert page.locator(f"#overlay-{view} line.grid").count() == 6 + 11
        assert page.locator("#agent-graph g.node").count() == 5
        assert "move(obj_a, RELATION, obj_b)" in page.inner_text("#vocabulary")
        assert page.locator("#eval-panel").get_attribute("open") is None  # collapsed
        assert page.locator("#eval-graph g.node").count() == 5
        assert "your turn" in page.inner_text("#status")
        assert not played.problems and not offsite(played.requests)


def test_a_typed_skill_with_completion_changes_the_frames_and_the_scene_graph(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run") as played:
        page = played.page
        before = image_pixels(page, "#view-top")
        type_skill(page, ["move(gr", "<Tab>", "Sta", "<Tab>", "yel", "<Tab>"])
        played.wait_shown(1)
        assert page.evaluate("document.getElementById('view-top').getAttribute('src')") == "/frames/step00000_top.png"
        assert "green star | Stacked On | yellow block" in page.get_attribute("#agent-graph", "data-edges")
        assert page.locator("#agent-graph g.edge[data-relation='Stacked On']").count() == 1
        after = image_pixels(page, "#view-top")
        assert np.abs(after - before).sum(axis=-1).astype(bool).mean() > 0.01  # the star moved on screen
        assert STACK in page.inner_text("#history")
        steps = played.steps()
        assert [s.skill for s in steps] == [STACK] and steps[0].succeeded
        assert not played.problems and not offsite(played.requests)


def test_a_clicked_skill_moves_an_object_to_the_cell_clicked(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run") as played:
        page = played.page
        page.mouse.click(*page_point(page, "top", *object_pixel(played.session, "red round")))
        page.wait_for_function("document.getElementById('selection').textContent.includes('red round')")
        cell, col, row = free_cell(played.session)
        page.mouse.click(*page_point(page, "top", col, row))
        played.wait_shown(1)
        steps = played.steps()
        assert [s.skill for s in steps] == [f"move(red round, {cell})"]
        if steps[0].succeeded:
            x, y = steps[0].poses["red round"].position[:2]
            assert DEFAULT_WORKSPACE.cell_at(x, y) == cell
        # and object, target object, relation
        page.mouse.click(*page_point(page, "top", *object_pixel(played.session, "white heart")))
        page.wait_for_function("document.getElementById('selection').textContent.includes('white heart')")
        page.mouse.click(*page_point(page, "top", *object_pixel(played.session, "yellow block")))
        page.click("#relations button[data-relation='Stacked On']")
        played.wait_shown(2)
        assert played.steps()[-1].skill == "move(white heart, Stacked On, yellow block)"
        assert not played.problems


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("move(purple cat, B3)", "expected one of the objects"),
        ("move(red round, Z9)", "expected a grid cell A1..E10, got 'Z9'"),
        ("move(red round", "expected ')' closing the call"),
        ("dance(red round)", "expected one of the tools"),
    ],
)
def test_bad_input_shows_the_parsers_message_and_records_nothing(browser, tmp_path: Path, text: str, message: str):
    with playing(browser, tmp_path / "run") as played:
        page = played.page
        page.fill("#skill-input", text)
        page.press("#skill-input", "Escape")
        page.press("#skill-input", "Enter")
        page.wait_for_function("document.getElementById('errors').textContent.length > 0")
        assert message in page.inner_text("#errors")
        assert played.steps() == [] and played.shown() == 0
        type_skill(page, [STACK])  # the page goes on working
        played.wait_shown(1)
        assert page.inner_text("#errors") == ""
        assert not played.problems


def test_in_hand_mode_an_object_is_dragged_to_a_point(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run", mode="hand") as played:
        page = played.page
        assert page.is_visible("#hand-controls")
        page.fill("#rotation", "90")
        start = page_point(page, "top", *object_pixel(played.session, "green star"))
        top = played.session.channel.state().observation.top
        rows, cols = top.world_to_pixels(np.array([[0.62, 0.31, 0.0]]))
        end = page_point(page, "top", float(cols[0]), float(rows[0]))
        page.mouse.move(*start)
        page.mouse.down()
        for i in range(1, 6):
            page.mouse.move(start[0] + (end[0] - start[0]) * i / 5, start[1] + (end[1] - start[1]) * i / 5)
        page.mouse.up()
        played.wait_shown(1)
        (step,) = played.steps()
        assert step.skill.startswith("hand(green star, ") and step.skill.endswith(", 90)")
        x, y = step.poses["green star"].position[:2]
        assert abs(x - 0.62) < 0.01 and abs(y - 0.31) < 0.01  # where it was let go (a pixel is 4 mm)
        assert step.outcome["command"]["rotation"] == pytest.approx(np.pi / 2)
        assert not played.problems


def test_every_step_the_page_shows_is_in_the_run_store(browser, tmp_path: Path):
    skills = [STACK, "move(red round, B3)", "arrange(blue ring)", "move(white heart, To The Right Of, red round)"]
    with playing(browser, tmp_path / "run", episode_length=3) as played:
        page = played.page
        for skill in skills:
            page.fill("#skill-input", skill)
            page.press("#skill-input", "Escape")
            page.press("#skill-input", "Enter")
            page.wait_for_function(f"document.getElementById('history').innerText.includes({skill!r})")
        page.click("#finish")
        page.click("#finish-yes")
        page.wait_for_function("document.getElementById('status').textContent === 'finished'")
        played.session.done.wait(10)
        steps = played.steps()
        assert [s.skill for s in steps] == skills
        history = page.locator("#history li code").all_inner_texts()
        assert sorted(history) == sorted(skills)
        assert page.locator("#history li", has_text="episode 1: new layout").count() == 1  # 3 per episode
        assert (played.out / "metrics.json").is_file()
        assert played.session.result.metrics["interactions"] == len(skills)


def test_view_follows_a_run_while_it_is_written(browser, tmp_path: Path):
    out = tmp_path / "random"
    started = threading.Event()

    def slowly(progress) -> None:
        started.set()
        time.sleep(0.25)

    writer = threading.Thread(target=explore, args=(config_for("random", steps=12), out, slowly), daemon=True)
    writer.start()
    assert started.wait(30)
    app = create_app(out)
    with PlayServer(app) as server:
        page = browser.new_page()
        requests: list[str] = []
        problems: list[str] = []
        watch(page, requests, problems)
        page.goto(server.url)
        page.wait_for_function("Number(document.body.dataset.shown) >= 0")
        totals = set()
        while writer.is_alive():
            totals.add(int(page.evaluate("document.body.dataset.total")))
            time.sleep(0.2)
        writer.join()
        page.wait_for_function("Number(document.body.dataset.total) === 13")  # the start and 12 interactions
        page.wait_for_function("Number(document.body.dataset.shown) === 12")
        assert len(totals) >= 3  # it grew while the run was written
        assert page.is_hidden("#command")  # read-only
        page.fill("#slider", "3")  # the step slider goes back
        page.wait_for_function("Number(document.body.dataset.shown) === 3")
        assert page.evaluate("document.getElementById('view-top').getAttribute('src')") == "/frames/step00002_top.png"
        assert not problems and not offsite(requests)
        page.close()
    app.state.play.close()


# --- a screenshot check, and a page built to fail it ------------------------------------------------------


def screenshot_problems(page) -> list[str]:
    """What a person would miss on the page's screenshot: the table and the grid's yellow labels in both
    views, the objects' colours in the perceived graph, the status badge."""
    problems = []
    for view in ("top", "front"):
        pixels = image_pixels(page, f".view[data-view='{view}'] .stage")
        table = (np.abs(pixels - (158, 148, 133)).sum(axis=-1) < 40).mean()
        labels = ((pixels[..., 0] > 200) & (pixels[..., 1] > 190) & (pixels[..., 2] < 120)).mean()
        if table < 0.2:
            problems.append(f"the {view} view shows no table ({table:.0%} of its pixels)")
        if labels < 0.005:
            problems.append(f"the {view} view shows no grid labels ({labels:.2%} yellow)")
    graph = image_pixels(page, "#agent-graph")
    for name, colour in (("green star", (51, 166, 64)), ("red round", (217, 41, 41))):
        if (np.abs(graph - colour).sum(axis=-1) < 30).mean() < 0.002:
            problems.append(f"the perceived graph shows no {name} node")
    if not page.inner_text("#status").strip():
        problems.append("no status")
    return problems


def test_the_screenshot_check_passes_on_the_page_and_fails_on_a_broken_one(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run") as played:
        assert screenshot_problems(played.page) == []
        broken = browser.new_page(viewport={"width": 1400, "height": 1100})
        broken.route("**/static/play.js", lambda route: route.fulfill(body="start = ;", content_type="text/javascript"))
        broken.goto(played.server.url)
        broken.wait_for_timeout(500)
        problems = screenshot_problems(broken)
        broken.close()
    assert any("no table" in p for p in problems) and any("no grid labels" in p for p in problems)
    assert any("graph shows no" in p for p in problems) and "no status" in problems


def test_a_screenshot_of_the_page_for_the_readme(browser, tmp_path: Path):
    """Writes docs/images/play.png when IVE_PLAY_SCREENSHOT names it (a session in expert mode)."""
    import os

    target = os.environ.get("IVE_PLAY_SCREENSHOT")
    if not target:
        pytest.skip("set IVE_PLAY_SCREENSHOT=docs/images/play.png to write the README's screenshot")
    with playing(browser, tmp_path / "run", mode="expert") as played:
        page = played.page
        for skill in (STACK, "move(red round, To The Left Of, blue ring)", "move(white heart, B3)"):
            page.fill("#skill-input", skill)
            page.press("#skill-input", "Escape")
            page.press("#skill-input", "Enter")
            page.wait_for_function("document.getElementById('outcome').textContent.length > 0")
            time.sleep(0.4)
        page.fill("#skill-input", "move(white heart, St")
        page.dispatch_event("#skill-input", "input")
        page.screenshot(path=target, full_page=True)


# --- people beside ive and random --------------------------------------------------------------------------


def test_a_short_session_in_each_mode_appears_in_a_comparison_table_beside_ive_and_random(browser, tmp_path: Path):
    from ive.compare import GIVEN, CompareError, compare

    sessions = {
        "novice": [STACK, "move(red round, B3)", "arrange(white heart)"],
        "expert": ["move(red round, Stacked On, yellow block)", "move(white heart, C5)", "arrange(blue ring)"],
        "hand": ["hand(green star, 0.5, 0.1, 0)", "hand(red round, 0.6, -0.3, 45)", "hand(white heart, 0.4, 0.3, 0)"],
    }
    runs = []
    for mode, skills in sessions.items():
        with playing(browser, tmp_path / f"human-{mode}", mode=mode) as played:
            for skill in skills:
                played.page.fill("#skill-input", skill)
                played.page.press("#skill-input", "Escape")
                played.page.press("#skill-input", "Enter")
                played.page.wait_for_function(f"document.getElementById('history').innerText.includes({skill!r})")
            played.page.click("#finish")
            played.page.click("#finish-yes")
            played.session.done.wait(10)
            assert played.session.result is not None
        runs.append(played.out)
    cmp = tmp_path / "cmp"
    result = compare(["ive", "random"], 1, 3, "vima5", cmp, workers=0, runs=runs, empowerment_states=2)
    methods = ["ive", "random", "human-novice", "human-expert", "human-hand"]
    text = result.table_md.read_text()
    for method in methods:
        assert f"| {method} | 1 |" in text, text
    assert {s.method: s.runs for s in result.summaries} == dict.fromkeys(methods, 1)
    for method in methods[2:]:  # evaluated under every oracle like the rest
        assert all(s.oracles for s in result.summaries if s.method == method)
    record = json.loads((cmp / "comparison.json").read_text())
    assert [j["status"] for j in record["jobs"] if j["method"].startswith("human")] == [GIVEN] * 3
    with pytest.raises(CompareError, match="cannot be scheduled: give finished sessions with --runs"):
        compare(["human-novice"], 1, 3, "vima5", tmp_path / "cmp2", workers=0)
