"""`ive play` and `ive view` in headless Chromium (Playwright driving Debian's /usr/bin/chromium): a person's
skills typed (with completion) and clicked, bad input shown as the parser's message, a drag in hand mode,
every step found in the run store, a live run followed, and a screenshot check shown to fail on a broken
page.

Each mode's study session is played end to end, start screen to end screen: nothing an evaluation oracle
computes reaches the page, rejected inputs (the parser's and the page's own) and think times are stored,
the result of a move is in view at 1280x800, one move has one number everywhere, finishing ends on a
thank-you, never an error badge, and the session is a run `ive compare --runs` takes. (Many participants
compared with IVE: tests/test_study.py, driving sessions through the channel the page uses.)

The page loads nothing from the network: every request it makes is checked to go to 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import io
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

pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install playwright)")
pytestmark = pytest.mark.slow  # the `browser` fixture (tests/conftest.py) skips without Chromium
STACK = "move(green star, Stacked On, yellow block)"


@dataclass
class Played:
    """A person's session served to a page: its run directory, session, server and the page's requests."""

    out: Path
    session: PlaySession
    server: PlayServer
    page: object
    requests: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    answers: list = field(default_factory=list)

    def answer_texts(self) -> str:
        """Every JSON answer the page got from the API so far, as one text."""
        texts = []
        for answer in self.answers:
            try:
                texts.append(answer.text())
            except Exception:  # an answer still streaming or gone with its page
                continue
        return "\n".join(texts)

    def steps(self) -> list:
        with RunStore.open(self.out / "run.sqlite") as store:
            return list(store.steps())

    def shown(self) -> int:
        return int(self.page.evaluate("document.body.dataset.shown"))

    def wait_shown(self, index: int, timeout: float = 10_000) -> None:
        self.page.wait_for_function(f"Number(document.body.dataset.shown) >= {index}", timeout=timeout)


@contextlib.contextmanager
def playing(
    browser, out: Path, mode: str = "novice", steps: int = 50, viewport=(1400, 1100), begin: bool = True, **options
) -> Iterator[Played]:
    """A session served to a new page; with `begin`, past its start screen (the Start button pressed)."""
    session = PlaySession.start(config_for(f"human-{mode}", steps=steps, **options), out)
    session.wait_ready()
    with PlayServer(create_app(out, session)) as server:
        session.on_done = lambda: threading.Timer(0.3, server.request_stop).start()  # as `ive play` does
        page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
        played = Played(out, session, server, page)
        watch(page, played.requests, played.problems)
        page.on("response", lambda answer: played.answers.append(answer) if "/api/" in answer.url else None)
        page.goto(server.url)
        played.wait_shown(0)
        if begin:
            page.wait_for_selector("#start-screen:not([hidden])")
            if options.get("consent"):
                page.check("#consent")
            page.click("#start-button")
            page.wait_for_selector("#start-screen", state="hidden")
        try:
            yield played
        finally:
            page.close()
            session.close()


def issue(page, skill: str) -> None:
    """Type a whole skill and send it, as a person who knows the syntax does."""
    page.fill("#skill-input", skill)
    page.press("#skill-input", "Escape")
    page.press("#skill-input", "Enter")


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
    """Where image pixel (row, col) of a view (the simulator's 128 x 256 pixels) lies on the page."""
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
    with playing(browser, tmp_path / "run", shown="demo") as played:
        page = played.page
        for view in ("top", "front"):
            assert page.evaluate(f"document.getElementById('view-{view}').naturalWidth") == 512  # readable: 2x
            assert page.locator(f"#overlay-{view} text.cell").count() == 50
            assert page.locator(f"#overlay-{view} line.grid").count() == 6 + 11
        assert page.locator("#agent-graph g.node").count() == 5
        assert "move(obj_a, RELATION, obj_b)" in page.inner_text("#vocabulary")
        assert page.locator("#eval-panel").get_attribute("open") is None  # a demo shows it, collapsed
        assert page.locator("#eval-graph g.node").count() == 5
        assert "unique graphs" in page.inner_text("#counts")
        assert "your turn" in page.inner_text("#status")
        assert "row A at the top" in page.inner_text(".view[data-view='top'] figcaption")
        assert not played.problems and not offsite(played.requests)


def test_a_typed_skill_with_completion_changes_the_frames_and_the_scene_graph(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run", mode="expert") as played:  # the expert sees the perceived graph
        page = played.page
        before = image_pixels(page, "#view-top")
        type_skill(page, ["move(gr", "<Tab>", "Sta", "<Tab>", "yel", "<Tab>"])
        played.wait_shown(1)
        assert page.evaluate("document.getElementById('view-top').getAttribute('src')") == "/views/step00000_top.png"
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


BAD_INPUT = {
    "move(purple cat, B3)": "expected one of the objects",
    "move(red round, Z9)": "expected a grid cell A1..E10, got 'Z9'",
    "move(red round": "expected ')' closing the call",
    "dance(red round)": "expected one of the tools",
}


def test_bad_input_shows_the_parsers_message_and_records_it_as_a_rejected_attempt_only(browser, tmp_path: Path):
    from ive.methods.human import study_log

    with playing(browser, tmp_path / "run") as played:
        page = played.page
        for text, message in BAD_INPUT.items():
            issue(page, text)
            page.wait_for_function(f"document.getElementById('errors').textContent.includes({message!r})")
            assert played.steps() == [] and played.shown() == 0
        type_skill(page, [STACK])  # the page goes on working
        played.wait_shown(1)
        assert page.inner_text("#errors") == ""
        assert not played.problems
    with RunStore.open(played.out / "run.sqlite") as store:
        attempts = [e for e in study_log(store) if e["event"] == "attempt"]
    assert [(a["text"], a["accepted"]) for a in attempts] == [*((t, False) for t in BAD_INPUT), (STACK, True)]
    assert all(message in a["errors"][0] for a, message in zip(attempts, BAD_INPUT.values(), strict=False))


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
            issue(page, skill)
            page.wait_for_function(f"document.getElementById('history').innerText.includes({skill!r})")
        page.click("#finish")
        page.click("#finish-yes")
        page.wait_for_function("document.getElementById('status').textContent === 'finished'")
        played.session.done.wait(10)
        steps = played.steps()
        assert [s.skill for s in steps] == skills
        history = page.locator("#history li code").all_inner_texts()
        assert sorted(history) == sorted(skills)
        assert page.locator("#history li", has_text="episode 2: new layout").count() == 1  # 3 per episode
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
        assert page.evaluate("document.getElementById('view-top').getAttribute('src')") == "/views/step00002_top.png"
        assert "after interaction 3" in page.inner_text("#position-label")  # step 2, the third interaction
        assert page.locator("#eval-graph g.edge, #eval-graph g.node").count() > 0  # the researcher sees it all
        assert not problems and not offsite(requests)
        page.close()
    app.state.play.close()


# --- a study session, start screen to end screen ------------------------------------------------------------

ORACLE_WORDS = ("unique graph", "new graph", "new scene graph", "valuation graph", "eval-graph", "eval-panel")
"""What the evaluation oracle's feedback looks like on the page: none of it may be in a study's page."""
ORACLE_FIELDS = ("eval_graph", "unique_eval", "unique_agent", '"new"')
"""...and in the API's answers to it."""

STUDY = {
    "novice": ("move(purple cat, B3)", [STACK, "move(yellow block, B3)", "arrange(white heart)"]),
    "expert": ("move(red round, Z9)", [STACK, "move(red round, C5)", "move(white heart, To The Right Of, red round)"]),
    "hand": ("hand(green star, 0.62, 0.31)", ["hand(green star, C6, 0)", "hand(red round, 20, 35, 45)"]),
}
"""Per mode: an input the parser refuses, then the moves (the novice's second fails: the star covers the block)."""


def start_screen(page, mode: str, played: Played) -> None:
    """The start screen says what the mode's protocol says, and nothing starts before consent is given."""
    from ive.methods.human import PROTOCOLS

    page.wait_for_selector("#start-screen:not([hidden])")
    screen = " ".join(page.inner_text("#start-screen").split())
    protocol = PROTOCOLS[mode]
    assert protocol.title in screen and " ".join(protocol.instructions[-1].split()) in screen
    assert f"p-{mode}" in screen and "I agree to take part." in screen and "30 minutes" in screen
    assert "at most 50 interactions" in screen and "no number to reach" in screen
    assert ("There is no goal" in screen) == (mode != "expert")
    assert page.locator("#start-objectives li").count() == (6 if mode == "expert" else 0)
    page.click("#start-button")  # the consent box is not ticked: nothing starts
    assert "tick the box" in page.inner_text("#start-errors") and not played.session.channel.state().started
    page.check("#consent")
    page.click("#start-button")
    page.wait_for_selector("#start-screen", state="hidden")


def classes(page, selector: str) -> list[str]:
    return (page.get_attribute(selector, "class") or "").split()


def refused_gesture(page, mode: str, played: Played) -> str:
    """A click (a drag in hand mode) on an empty spot, which the page refuses itself; returns its message."""
    _, col, row = free_cell(played.session)
    spot = page_point(page, "top", col, row)
    if mode == "hand":
        page.mouse.move(*spot)
        page.mouse.down()
        page.mouse.move(spot[0] + 40, spot[1] + 10)
        page.mouse.up()
    else:
        page.mouse.click(*spot)
    page.wait_for_function("window.ivePlay.refused.length === 1")
    return page.inner_text("#errors")


def result_in_view(page, played: Played, moves: int) -> None:
    """At 1280x800 the latest move's result is in view without scrolling, right under the skill box, a failure
    marked where the eye is, and the move has one number in the header, the slider's label and the history."""
    for selector in ("#view-top", "#view-front", "#outcome", "#skill-input"):
        box = page.locator(selector).bounding_box()
        assert box["y"] >= 0 and box["y"] + box["height"] <= 800 and box["x"] + box["width"] <= 1280, selector
    assert page.evaluate("window.scrollY") == 0
    under = page.locator("#outcome").bounding_box()["y"] - page.locator("#skill-input").bounding_box()["y"]
    assert 0 < under < 80
    counts = page.inner_text("#counts")
    assert f"{moves} interactions so far" in counts and "budget: at most 50" in counts and "/ 50" not in counts
    assert f"after interaction {moves}" in page.inner_text("#position-label")
    assert page.locator("#history li .number").first.inner_text() == str(moves)
    assert page.locator("#history li").count() == moves + 1  # and the episode's start, which has no number


@pytest.mark.parametrize("mode", list(STUDY))
def test_each_modes_study_session_runs_from_its_start_screen_to_a_thank_you(browser, tmp_path: Path, mode: str):
    from ive.compare import given_run
    from ive.methods.human import study_log

    bad, skills = STUDY[mode]
    options = {"participant": f"p-{mode}", "consent": "I agree to take part.", "time_limit": 30}
    with playing(browser, tmp_path / mode, mode=mode, viewport=(1280, 800), begin=False, **options) as played:
        page = played.page
        start_screen(page, mode, played)
        assert page.get_attribute("#skill-input", "placeholder").startswith("e.g. hand(" if mode == "hand" else "e.g. ")
        if mode == "hand":  # its examples are hand moves, on the grid or the top view's axes
            assert "move(" not in page.inner_text("#selection")
            assert "hand(green star, C7, 90)" in page.inner_text("#selection")
        refusal = refused_gesture(page, mode, played)
        issue(page, bad)
        page.wait_for_function("document.getElementById('outcome').textContent.includes('not understood')")
        for index, skill in enumerate(skills, start=1):
            page.wait_for_timeout(400 if index == 2 else 50)  # the second move is thought over longer
            issue(page, skill)
            played.wait_shown(index)
            step = played.steps()[-1]
            outcome = page.inner_text("#outcome")
            assert outcome.startswith(f"Interaction {index}: {skill}") and ("failed (" in outcome) != step.succeeded
            assert ("bad" in classes(page, "#outcome")) != step.succeeded
            assert ("failed" in classes(page, "#scene")) != step.succeeded  # the views say so too
        assert mode != "novice" or not played.steps()[1].succeeded  # a failure was shown
        result_in_view(page, played, len(skills))
        assert page.is_visible("#graph-panel") == (mode == "expert")  # the perceived graph: as the protocol says
        html = page.content()
        assert not [word for word in ORACLE_WORDS if word in html]
        answers = played.answer_texts()
        assert answers and not [name for name in ORACLE_FIELDS if name in answers]
        page.click("#finish")
        page.click("#finish-yes")
        page.wait_for_selector("#end-screen:not([hidden])")
        end = " ".join(page.inner_text("#end-screen").split())
        assert "Thank you" in end and f"{len(skills)} interactions" in end and "2 of them not understood" in end
        assert f"p-{mode}" in end
        assert played.session.done.wait(10) and played.server.wait(10)  # the server goes, as after `ive play`
        page.wait_for_timeout(300)
        assert page.is_visible("#end-screen") and page.inner_text("#status") == "finished"
        assert "failed" not in classes(page, "#status") and not played.problems
    with RunStore.open(played.out / "run.sqlite") as store:
        log = study_log(store)
    attempts = [e for e in log if e["event"] == "attempt"]
    assert [a["text"] for a in attempts][1:] == [bad, *skills]
    gesture, parsed = attempts[:2]
    assert (
        not gesture["accepted"]
        and gesture["errors"] == [refusal]
        and gesture["via"] == ("drag" if mode == "hand" else "click")
    )
    assert not parsed["accepted"] and parsed["errors"] and parsed["cycle"] is None and parsed["via"] == "typed"
    assert all(a["accepted"] for a in attempts[2:])
    assert attempts[3]["think_s"] >= 0.35 and all(0 <= a["think_s"] < 30 for a in attempts)  # the page's clock
    assert log[0]["event"] == "start" and log[0]["consented"] and log[-1]["event"] == "end"
    assert given_run(played.out)[0] == f"human-{mode}"  # a finished run that `ive compare --runs` takes


def test_the_time_limit_is_a_clock_and_ends_on_the_end_screen(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run", time_limit=0.05) as played:  # 3 s of play
        page = played.page
        assert page.is_visible("#clock") and "left" in page.inner_text("#clock")
        issue(page, STACK)
        played.wait_shown(1)
        page.wait_for_selector("#end-screen:not([hidden])", timeout=20_000)
        assert "time limit" in page.inner_text("#end-reason") and not played.problems
    assert [s.skill for s in played.steps()] == [STACK]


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
    if not page.is_visible("#agent-graph"):
        problems.append("the perceived graph is not shown")
    else:
        graph = image_pixels(page, "#agent-graph")
        for name, colour in (("green star", (51, 166, 64)), ("red round", (217, 41, 41))):
            if (np.abs(graph - colour).sum(axis=-1) < 30).mean() < 0.002:
                problems.append(f"the perceived graph shows no {name} node")
    if not page.inner_text("#status").strip():
        problems.append("no status")
    return problems


def test_the_screenshot_check_passes_on_the_page_and_fails_on_a_broken_one(browser, tmp_path: Path):
    with playing(browser, tmp_path / "run", mode="expert") as played:
        assert screenshot_problems(played.page) == []
        broken = browser.new_page(viewport={"width": 1400, "height": 1100})
        broken.route("**/static/play.js", lambda route: route.fulfill(body="start = ;", content_type="text/javascript"))
        broken.goto(played.server.url)
        broken.wait_for_timeout(500)
        problems = screenshot_problems(broken)
        broken.close()
    assert any("no table" in p for p in problems) and any("no grid labels" in p for p in problems)
    assert "the perceived graph is not shown" in problems and "no status" in problems


def test_a_screenshot_of_the_page_for_the_readme(browser, tmp_path: Path):
    """Writes docs/images/play.png when IVE_PLAY_SCREENSHOT names it (a session in expert mode)."""
    import os

    target = os.environ.get("IVE_PLAY_SCREENSHOT")
    if not target:
        pytest.skip("set IVE_PLAY_SCREENSHOT=docs/images/play.png to write the README's screenshot")
    with playing(browser, tmp_path / "run", mode="expert", viewport=(1280, 800)) as played:
        page = played.page
        for skill in (STACK, "move(red round, To The Left Of, blue ring)", "move(white heart, B3)"):
            issue(page, skill)
            page.wait_for_function("document.getElementById('outcome').textContent.length > 0")
            time.sleep(0.4)
        page.fill("#skill-input", "move(white heart, St")
        page.dispatch_event("#skill-input", "input")
        page.screenshot(path=target, full_page=True)
