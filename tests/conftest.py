"""Fixtures over the shared fakes of `ive.testing`: a loopback OpenAI-compatible server, a scripted
chat model and a robot whose world never changes."""

from __future__ import annotations

from collections.abc import Iterator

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
