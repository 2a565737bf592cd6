"""The fixtures every test module shares: ive's tabletop, finished tiny runs, the fakes of `ive.testing`
(a loopback OpenAI-compatible server, a scripted chat model, a robot whose world never changes), and the one
headless browser the page tests drive."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from ive.testing import FakeOpenAIServer, ScriptedChatModel, StillRobot


@pytest.fixture
def fake_server() -> Iterator[FakeOpenAIServer]:
    """A `FakeOpenAIServer` on 127.0.0.1 with nothing scripted yet (``fake_server.script(...)``), closed after."""
    with FakeOpenAIServer() as server:
        yield server


@pytest.fixture
def scripted_model() -> ScriptedChatModel:
    """A `ScriptedChatModel` with no replies yet (append to ``scripted_model.replies``)."""
    return ScriptedChatModel()


@pytest.fixture
def still_robot() -> StillRobot:
    """A `StillRobot` showing the default painted scene (`ive.testing.painted_observation`)."""
    return StillRobot()


@pytest.fixture
def vima5() -> Iterator:
    """ive's tabletop with the vima5 preset at seed 0, fresh for each test (building one takes about 40 ms)."""
    from ive.sim import TabletopEnv

    with TabletopEnv(preset="vima5", seed=0) as env:
        yield env


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``finished_run(method, steps=..., seed=..., ...)``: the directory of an offline run of `method` made with
    `ive.methods.config_for`'s options, made once per session for each set of options (read it, do not write)."""
    from ive.methods import config_for, explore

    made: dict[tuple, Path] = {}

    def make(method: str = "random", **options) -> Path:
        key = (method, *sorted(options.items()))
        if key not in made:
            out = tmp_path_factory.mktemp(f"run-{method}") / "run"
            explore(config_for(method, **options), out)
            made[key] = out
        return made[key]

    return make


CHROMIUM = next((shutil.which(name) for name in ("chromium", "chromium-browser") if shutil.which(name)), None)
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--disable-dev-shm-usage"]  # fmt: skip


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    """Headless Chromium driven by Playwright: Debian's /usr/bin/chromium, so no browser download. Skips with the
    reason when Playwright (the test extra) or Chromium (``apt-get install chromium``) is absent."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install playwright)")
    if CHROMIUM is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium)")
    with sync_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS, headless=True)
        yield chromium
        chromium.close()
