"""A recorded run replays to the same proposals with no network.

`ive.runs.explore` runs the real loop in the simulator with the VLM Describer, Explorer and Verifier
against a loopback OpenAI-compatible server: a deterministic stand-in for a VLM, answering in the
paper's formats as a function of the request and of how many it has answered (its first Explorer
reply is unusable and its first verdict is NO, so re-asks and replans are recorded too). Every call
is recorded into the run's ``model_cache.sqlite``; then the same run is replayed from that file with
``replay:RUN_DIR`` after the server is shut down, and must make the same proposals, verdicts and
skills, answered entirely from the cache.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from ive.methods import config_for, explore
from ive.models import CACHE_FILENAME, CachedChatModel, from_spec
from ive.runs.store import RunStore
from ive.testing import FakeOpenAIServer, refuses_connections

pytestmark = pytest.mark.slow

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")  # the vima5 preset
CELLS = ("B3", "C7", "D5", "A9")


def _pick(digest: bytes, index: int, choices: tuple[str, ...]) -> str:
    return choices[digest[index] % len(choices)]


def fake_vlm_reply(body: dict, answered: dict[str, int]) -> str:
    """A reply in the paper's format for the module whose prompt this is, chosen by the request's hash;
    `answered` counts the replies given so far per module (the first Explorer reply is unusable, the
    first verdict NO)."""
    messages = body["messages"]
    first = messages[0]["content"]
    prompt = first if isinstance(first, str) else " ".join(p.get("text", "") for p in first if p["type"] == "text")
    digest = hashlib.sha256(json.dumps(body, sort_keys=True).encode()).digest()
    if "expert image analyzer" in prompt:
        a, b = _pick(digest, 0, OBJECTS), _pick(digest, 1, OBJECTS)
        relations = f"<{a}, Near, {b}>" if a != b else ""
        return f"<start_graph>\nNodes: {', '.join(OBJECTS)}\nRelations: {relations}\n<end_graph>"
    if "verifying action plans" in prompt:
        answered["verifier"] = answered.get("verifier", 0) + 1
        decision = "NO" if answered["verifier"] == 1 else "YES"
        reason = "The ring may topple." if decision == "NO" else ""
        return f"<start_decision>\n{decision}\n<end_decision>\n<start_reason>\n{reason}\n<end_reason>"
    if "expert spatial planner" in prompt:
        answered["explorer"] = answered.get("explorer", 0) + 1
        if answered["explorer"] == 1:
            return "I would rather not plan today."  # unusable: the Explorer re-asks with the parse error
        a = _pick(digest, 0, OBJECTS)
        b = _pick(digest, 1, tuple(o for o in OBJECTS if o != a))
        cell = _pick(digest, 2, CELLS)
        return (
            "<start_scratch_pad>\nThe two have never been stacked.\n<end_scratch_pad>\n"
            "Predict (Desired) Future Scene Graph:\n<start_desired_scene_graph>\n"
            f"Nodes: {', '.join(OBJECTS)}\nRelations: <{a}, Stacked On, {b}>\n<end_desired_scene_graph>\n"
            "Next Action Sequence:\n<start_action_sequence>\n"
            f"move({a}, Stacked On, {b})\nmove({b}, {cell})\n<end_action_sequence>"
        )
    raise AssertionError(f"a prompt of no known module: {prompt[:200]!r}")


def fake_vlm() -> FakeOpenAIServer:
    """A loopback OpenAI-compatible server answering with `fake_vlm_reply` (its counts start at zero)."""
    answered: dict[str, int] = {}
    return FakeOpenAIServer(lambda body: fake_vlm_reply(body, answered), usage=(1000, 50))


def plans_of(run_dir: Path) -> list[dict]:
    """Every cycle's attempts (desired graph, skills, verdict) and executed skills, in order (no timings)."""
    with RunStore.open(run_dir / "run.sqlite") as store:
        return [{k: v for k, v in cycle.record.items() if k != "seconds"} for cycle in store.cycles()]


def calls_of(run_dir: Path) -> list:
    with RunStore.open(run_dir / "run.sqlite") as store:
        return list(store.model_calls())


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    run_dir = tmp_path_factory.mktemp("recorded") / "run"
    with fake_vlm() as server:
        config = config_for("ive", steps=4, model=f"openai-compat:fake-vlm@{server.url}", save_frames=False)
        explore(config, run_dir)
        requests, port = len(server.bodies), server.port
        assert server.errors == [], "fake_vlm_reply could not answer a request"
    assert refuses_connections(port), "the fake VLM server should be gone before the replay"
    return run_dir, requests


def test_a_recorded_run_replays_to_the_same_proposals_with_no_network(recorded_run, tmp_path):
    run_dir, requests = recorded_run
    assert (run_dir / CACHE_FILENAME).is_file()
    with CachedChatModel(None, run_dir, mode="replay") as recording:
        assert len(recording) == requests > 0  # every request the server answered was recorded
        assert recording.name == "fake-vlm"

    replay_dir = tmp_path / "replayed"
    explore(config_for("ive", steps=4, model=f"replay:{run_dir}", save_frames=False), replay_dir)

    recorded, replayed = plans_of(run_dir), plans_of(replay_dir)
    assert replayed == recorded
    proposals = [a for cycle in recorded for a in cycle["attempts"] if a["skills"]]
    assert proposals and all(a["desired_graph"] for a in proposals)
    assert any(cycle["executed"] for cycle in recorded)

    live_calls, replay_calls = calls_of(run_dir), calls_of(replay_dir)
    assert len(replay_calls) == len(live_calls) == requests
    assert [(c.module, c.attempt, c.response) for c in replay_calls] == [
        (c.module, c.attempt, c.response) for c in live_calls
    ]
    assert {c.module for c in live_calls} == {"describer", "explorer", "verifier"}
    assert any(c.attempt > 1 for c in live_calls), "the fake VLM's unusable reply should have been re-asked"
    verdicts = [a["verdict"]["approved"] for cycle in recorded for a in cycle["attempts"] if a["verdict"]]
    assert False in verdicts and True in verdicts, "the rejected plan should have been replanned"
    assert not any(c.cached for c in live_calls) and all(c.cached for c in replay_calls)


def test_a_replay_that_diverges_names_the_request_it_has_not_seen(recorded_run):
    from ive.models import ChatRequest, Message, ReplayMissError

    run_dir, _ = recorded_run
    replayer = from_spec(f"replay:{run_dir}")
    with pytest.raises(ReplayMissError, match=r"module explorer, key [0-9a-f]{12}, user message 'A plan nobody asked"):
        replayer.complete(ChatRequest((Message("user", "A plan nobody asked for"),), module="explorer"))
