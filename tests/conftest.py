"""The fixtures every test module shares: ive's tabletop, finished tiny runs, and the fakes of `ive.testing`
(a loopback OpenAI-compatible server, a scripted chat model, a robot whose world never changes)."""

from __future__ import annotations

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
