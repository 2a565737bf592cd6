"""People as a method (`ive.methods.human`) and the server of `ive play` / `ive view` (`ive.play`), without a
browser: a person's interactions are recorded exactly like an agent's, bad input is the parser's message
and records nothing, a session stopped at any moment (pause, kill -9) resumes with nothing lost, one that
finishes early has its metrics, and the JSON endpoints never crash on bad requests.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from ive.agent.symbolic import PerceptionDescriber
from ive.methods import RunError, config_for, explore, method_name, methods, parse_method
from ive.methods.human import (
    ENDED_META,
    PROTOCOLS,
    HumanAgent,
    Objective,
    attach_channel,
    detach_channel,
    ended,
    expert_objectives,
    hand_point,
    hand_target,
    hand_tools,
    objectives_for,
    study_log,
)
from ive.play import PlayServer, PlaySession, RunReader, create_app
from ive.play.reader import graph_record
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.recorder import pick_place_key
from ive.runs.store import RunStore
from ive.scene.graph import NEAR, STACKED_ON, SceneGraph
from ive.sim import TabletopEnv
from ive.world import DEFAULT_WORKSPACE

STACK = "move(green star, Stacked On, yellow block)"
VIMA5 = ("yellow block", "white heart", "blue ring", "red round", "green star")


def start(out: Path, mode: str = "novice", **options) -> PlaySession:
    session = PlaySession.start(config_for(f"human-{mode}", **{"steps": 50, **options}), out)
    session.wait_ready()
    return session


def stored(out: Path):
    with RunStore.open(out / "run.sqlite") as store:
        return list(store.steps()), list(store.cycles()), store.episodes(), store.get_meta(ENDED_META)


# --- the methods ------------------------------------------------------------------------------------------


def test_the_three_human_baselines_are_methods_like_any_other():
    for mode in ("novice", "expert", "hand"):
        assert f"human-{mode}" in methods()
        agent = parse_method(f"human-{mode}")
        assert agent == HumanAgent(mode=mode) and method_name(agent) == f"human-{mode}"
        config = config_for(f"human-{mode}", steps=400)
        assert ExploreConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ConfigError, match="mode must be one of novice, expert, hand"):
        HumanAgent(mode="wizard")
    with pytest.raises(ConfigError, match="combines with no other method"):
        parse_method("human-novice+no-memory")


def test_a_human_method_with_no_person_at_the_page_fails_at_once(tmp_path: Path):
    begun = time.perf_counter()
    with pytest.raises(RunError, match="ive play --resume"):
        explore(config_for("human-novice", steps=5), tmp_path / "run")
    assert time.perf_counter() - begun < 10


# --- recording --------------------------------------------------------------------------------------------


def test_a_persons_interactions_are_recorded_like_the_loops(tmp_path: Path):
    out = tmp_path / "run"
    with start(out) as session:
        first = session.channel.submit(STACK)
        two = session.channel.submit("move(red round, B3); arrange(blue ring)")
        assert first.accepted and [o["step"] for o in first.outcomes] == [0]
        assert two.accepted and len(two.outcomes) + len(two.dropped) == 2
        steps, cycles, episodes, _ = stored(out)
    assert [s.skill for s in steps][0] == STACK and len(steps) == 1 + len(two.outcomes)
    assert [s.cycle for s in steps] == [0, *[1] * len(two.outcomes)]  # one cycle per command
    assert cycles[1].record["source"] == "human" and cycles[1].record["command"].startswith("move(red round, B3);")
    assert SceneGraph.parse(steps[0].agent_graph).relation_between("green star", "yellow block").relation == STACKED_ON
    assert steps[0].agent_before == episodes[0].agent_graph and steps[1].agent_before == steps[0].agent_graph
    outcome = steps[0].outcome
    assert outcome["succeeded"] and outcome["picked"] == "green star"
    assert steps[0].action_key == pick_place_key(outcome["command"]["pick_xy"], outcome["command"]["place_xy"],
                                                 DEFAULT_WORKSPACE)  # fmt: skip
    for step in steps:
        assert (out / "frames" / f"step{step.step:05d}_top.png").is_file()


def test_the_perceived_graph_is_the_perception_describers(tmp_path: Path):
    out = tmp_path / "run"
    with start(out) as session:
        session.channel.submit(STACK)
        observation = session.channel.state().observation
        seen = PerceptionDescriber(VIMA5, DEFAULT_WORKSPACE).describe(observation)
    (step,) = stored(out)[0]
    assert step.agent_graph == seen.to_text()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("move(purple cat, B3)", "expected one of the objects"),
        ("move(red round, Z9)", "expected a grid cell A1..E10, got 'Z9'"),
        ("move(red round", "expected ')' closing the call"),
        ("I would like to move things", "expected a skill such as move(obj_a, RELATION, obj_b)"),
        ("move(red round, B3); move(red round, Q1)", "expected a grid cell"),
    ],
)
def test_bad_input_is_answered_with_the_parsers_message_and_records_nothing(tmp_path: Path, text: str, message: str):
    out = tmp_path / "run"
    with start(out) as session:
        reply = session.channel.submit(text)
        assert not reply.accepted and message in " ".join(reply.errors)
        assert session.channel.submit(STACK).accepted  # nothing broke
    steps, cycles, _, _ = stored(out)
    assert [s.skill for s in steps] == [STACK] and len(cycles) == 1


def test_moved_by_hand_an_object_goes_where_it_is_put_with_no_robot(tmp_path: Path):
    out = tmp_path / "run"
    with start(out, mode="hand") as session:
        refused = session.channel.submit(STACK)
        assert not refused.accepted and "expected one of the tools ['hand']" in refused.errors[0]
        outside = session.channel.submit("hand(green star, 120, 10, 0)")
        assert "expected X in [0.0, 100.0], got '120'" in outside.errors[0]
        metres = session.channel.submit("hand(green star, 0.62, 0.31)")
        assert not metres.accepted and "expected a grid cell A1..E10, got '0.62'" in metres.errors[0]
        assert session.channel.submit("hand(green star, D9, 90)").accepted  # a cell of the grid
        assert session.channel.submit("hand(red round, 12.5, 41, 0)").accepted  # cm right and down in the top view
    cell, point = stored(out)[0]
    assert cell.skill == "hand(green star, D9, 90)" and cell.succeeded
    assert np.allclose(cell.poses["green star"].position[:2], DEFAULT_WORKSPACE.cell_center("D9"), atol=0.005)
    assert cell.outcome["command"]["rotation"] == pytest.approx(np.pi / 2)
    assert cell.action_key.endswith(">D9")
    # 12.5 cm right of the grid's left edge (column 2), 41 cm down from its top edge (row E): x 0.66 m, y -0.375 m
    assert np.allclose(point.poses["red round"].position[:2], (0.66, -0.375), atol=0.005)
    assert point.action_key.endswith(">E2")


def test_hand_modes_examples_are_hand_moves_and_its_axes_are_the_top_views():
    tools = hand_tools(DEFAULT_WORKSPACE)
    examples = [f"{spec.verb}({', '.join(spec.example)})" for spec in tools.specs]
    assert examples == ["hand(green star, C7, 90)", "hand(green star, 62.5, 31, 0)"]
    assert all(tools.parse(text, VIMA5).skills for text in examples)
    top = TabletopEnv(preset="vima5")
    try:
        view = top.observe().top
        for right, down in ((0, 0), (100, 0), (0, 50), (62.5, 31)):
            (skill,) = tools.parse(f"hand(red round, {right}, {down}, 0)", VIMA5).skills
            x, y, _ = hand_target(skill, DEFAULT_WORKSPACE)
            rows, cols = view.world_to_pixels(np.array([[x, y, 0.0]]))
            assert cols[0] == pytest.approx(right / 100 * 256 - 0.5, abs=0.6)  # X runs to the right of the image
            assert rows[0] == pytest.approx(down / 50 * 128 - 0.5, abs=0.6)  # Y runs down it
            assert hand_point(x, y, DEFAULT_WORKSPACE) == (right, down)
    finally:
        top.close()


# --- the study: what is recorded, what is shown ---------------------------------------------------------


def test_every_attempt_is_recorded_rejected_ones_with_their_error_and_think_time(tmp_path: Path):
    out = tmp_path / "run"
    with start(out, participant="p-0042") as session:
        assert not session.channel.state().started  # the start screen is up
        assert session.channel.start().accepted and session.channel.state().started
        assert not session.channel.submit("move(purple cat, B3)", think_s=2.5).accepted  # an unknown object
        assert not session.channel.submit("move(red round, Z9)", think_s=1.25).accepted  # a bad cell
        assert not session.channel.submit("move(red round", think_s=-3).accepted  # unparsable; no think time
        assert session.channel.submit(STACK, think_s=4.0).accepted
    with RunStore.open(out / "run.sqlite") as store:
        log = study_log(store)
        (cycle,) = store.cycles()
    assert [e["event"] for e in log] == ["start", "attempt", "attempt", "attempt", "attempt", "pause"]
    assert log[0]["participant"] == "p-0042" and log[0]["shown"] == "study" and log[0]["mode"] == "novice"
    attempts = log[1:5]
    assert [a["text"] for a in attempts] == ["move(purple cat, B3)", "move(red round, Z9)", "move(red round", STACK]
    assert [a["accepted"] for a in attempts] == [False, False, False, True]
    assert "expected one of the objects" in attempts[0]["errors"][0]
    assert "expected a grid cell A1..E10, got 'Z9'" in attempts[1]["errors"][0]
    assert "expected ')' closing the call" in attempts[2]["errors"][0]
    assert [a["think_s"] for a in attempts[:2]] + [attempts[3]["think_s"]] == [2.5, 1.25, 4.0]
    assert 0 <= attempts[2]["think_s"] == attempts[2]["waited_s"] < 5  # the page's was no time: the server's
    assert attempts[3]["cycle"] == cycle.cycle and attempts[3]["steps"] == [0]
    assert cycle.record["think_s"] == 4.0 and all(e["active_s"] >= 0 for e in log)


def test_ive_runs_steps_prints_the_think_time_and_runs_attempts_the_study_log(tmp_path: Path):
    from typer.testing import CliRunner

    from ive.cli import app

    out = tmp_path / "run"
    with start(out) as session:
        session.channel.submit(STACK, think_s=3.5)
        session.channel.submit("move(red round, B3); arrange(blue ring)", think_s=7.0)
    lines = [json.loads(line) for line in CliRunner().invoke(app, ["runs", "steps", str(out)]).output.splitlines()]
    assert lines[0]["think_s"] == 3.5 and lines[1]["think_s"] == 7.0
    assert all(line["think_s"] is None for line in lines[2:])  # the rest of a command was issued with it
    log = CliRunner().invoke(app, ["runs", "attempts", str(out)])
    events = [json.loads(line) for line in log.output.splitlines()]
    assert [e["event"] for e in events] == ["start", "attempt", "attempt", "pause"] and events[2]["think_s"] == 7.0
    agent = tmp_path / "random"
    explore(config_for("random", steps=2, save_frames=False), agent)
    refused = CliRunner().invoke(app, ["runs", "attempts", str(agent)])
    assert refused.exit_code == 2 and "holds no study log" in " ".join(refused.output.split())


def test_pauses_and_resumes_are_recorded_and_the_clock_goes_on(tmp_path: Path):
    out = tmp_path / "run"
    with start(out) as session:
        session.channel.start()
        session.channel.submit(STACK)
    resumed = PlaySession.resume(out)
    resumed.wait_ready()
    with resumed:
        assert not resumed.channel.state().started  # a new sitting: the start screen again
        assert resumed.channel.state().record["sittings"] == 1
        resumed.channel.start()
        resumed.channel.submit("arrange(blue ring)")
        assert resumed.channel.finish().accepted
    with RunStore.open(out / "run.sqlite") as store:
        log = study_log(store)
        record = ended(store)
    assert [e["event"] for e in log] == ["start", "attempt", "pause", "resume", "attempt", "end"]
    assert log[3]["interactions"] == 1 and log[3]["active_s"] == log[2]["active_s"]  # a pause is not play
    assert record["active_s"] >= log[2]["active_s"] and record["participant"] == ""


@pytest.mark.slow
def test_the_time_limit_ends_the_session_as_finished(tmp_path: Path):
    out = tmp_path / "run"
    session = start(out, time_limit=0.02)  # 1.2 s of play
    session.channel.start()
    assert session.channel.submit(STACK).accepted
    assert session.done.wait(20) and session.error is None
    *_, record = stored(out)
    assert record["reason"] == "the time limit is reached" and record["interactions"] == 1
    assert session.channel.state().status == "finished" and session.channel.state().time_left == 0
    assert (out / "metrics.json").is_file()


def test_a_consent_line_must_be_agreed_to_before_the_first_move(tmp_path: Path):
    out = tmp_path / "run"
    with start(out, consent="I agree that my moves are recorded for research.") as session:
        refused = session.channel.submit(STACK)
        assert not refused.accepted and "has not agreed yet" in refused.errors[0]
        assert not session.channel.start(consented=False).accepted
        assert session.channel.start(consented=True).accepted
        assert session.channel.submit(STACK).accepted
    with RunStore.open(out / "run.sqlite") as store:
        first = study_log(store)[0]
    assert first["consented"] is True and first["consent"].startswith("I agree")
    config = json.loads((out / "config.json").read_text())
    assert config["agent"]["consent"].startswith("I agree") and config["agent"]["shown"] == "study"


@pytest.mark.slow
def test_a_study_session_sends_nothing_an_evaluation_oracle_computes(tmp_path: Path):
    from starlette.testclient import TestClient

    for mode, options in (("novice", {}), ("expert", {}), ("hand", {}), ("novice", {"shown": "demo"})):
        out = tmp_path / f"{mode}-{options.get('shown', 'study')}"
        skill = "hand(green star, D9, 0)" if mode == "hand" else STACK
        with start(out, mode=mode, **options) as session:
            session.channel.submit(skill)
            client = TestClient(create_app(out, session), base_url="http://127.0.0.1:8765")
            info = client.get("/api/info").json()
            timeline = client.get("/api/timeline?after=0").text
            demo = options.get("shown") == "demo"
            assert info["shown"] == ("demo" if demo else "study") and info["protocol"] == PROTOCOLS[mode].to_dict()
            for field in ("eval_graph", "unique_eval", "unique_agent", '"new"'):
                assert (field in timeline) == demo, (mode, field)
            assert ("agent_graph" in timeline) == (demo or mode == "expert")  # the expert is judged on it
            client.app.state.play.close()
    view = TestClient(create_app(tmp_path / "novice-study"), base_url="http://127.0.0.1:8765")
    assert "eval_graph" in view.get("/api/timeline?after=0").text  # `ive view` is the researcher's: everything
    view.app.state.play.close()


def test_a_session_recorded_before_study_mode_loads_as_a_demo():
    old = {"type": "human", "mode": "expert", "objectives_seed": 3, "tools": ["relation", "grid", "arrange"]}
    agent = ExploreConfig.from_dict({"agent": old}).agent
    assert agent.shown == "demo" and agent.participant == "" and agent.image_size == (256, 512)
    assert config_for("human-expert").agent.shown == "study"
    with pytest.raises(ConfigError, match="participant must be a pseudonymous id"):
        HumanAgent(participant="Alice Smith")
    with pytest.raises(ConfigError, match="time_limit must be minutes"):
        HumanAgent(time_limit=0)


def test_the_person_sees_the_views_larger_while_perception_keeps_the_simulators(tmp_path: Path):
    from PIL import Image
    from starlette.testclient import TestClient

    out = tmp_path / "run"
    with start(out) as session:
        session.channel.submit(STACK)
        client = TestClient(create_app(out, session), base_url="http://127.0.0.1:8765")
        shown = Image.open(io.BytesIO(client.get("/views/step00000_top.png").content))
        earlier = Image.open(io.BytesIO(client.get("/views/episode000_start_front.png").content))
        saved = Image.open(io.BytesIO(client.get("/frames/step00000_top.png").content))
        assert shown.size == earlier.size == (512, 256) and saved.size == (256, 128)
        assert session.channel.state().observation.top.shape == (128, 256)  # what perception and the tools read
        client.app.state.play.close()


def test_the_page_draws_the_edges_of_any_relation_vocabulary():
    text = "Nodes: red round, blue ring\nRelations: <red round, To The Left Of (close), blue ring>"
    assert graph_record(text)["edges"] == [["red round", "To The Left Of (close)", "blue ring"]]


# --- the expert's objectives ----------------------------------------------------------------------------


def test_the_experts_objectives_are_seeded_stacks_arrangements_and_regions():
    objectives = objectives_for(VIMA5, 0)
    assert objectives == objectives_for(VIMA5, 0) and objectives != objectives_for(VIMA5, 1)
    assert [o.kind for o in objectives] == ["stack", "stack", "arrangement", "arrangement", "region", "region"]
    assert len(objectives_for(VIMA5[:2], 3)) == 4  # no tower or line-up of three with two objects


def test_an_expert_without_a_stacking_tool_gets_no_stack_objectives():
    from ive.methods.human import can_stack
    from ive.tools import PAPER_TOOLS

    assert can_stack(PAPER_TOOLS) and not can_stack(("align", "grid", "arrange"))  # the tangram's tools
    kinds = [o.kind for o in objectives_for(VIMA5, 0, stacking=False)]
    assert kinds == ["arrangement", "arrangement", "region", "region"]
    assert objectives_for(VIMA5, 0) == objectives_for(VIMA5, 0, stacking=True)


def test_on_the_tangram_an_experts_arrangements_ask_for_edge_contacts():
    from ive.perception import EDGE_CONTACT, TANGRAM_MODEL_RELATIONS
    from ive.runs.config import WorldConfig

    pieces = ("red large triangle", "blue square", "green medium triangle")
    human = HumanAgent(mode="expert", tools=("align", "grid", "arrange"))
    objectives = expert_objectives(pieces, human, WorldConfig(preset="tangram"))
    arrangements = [o for o in objectives if o.kind == "arrangement"]
    assert [r[1] for o in arrangements for r in o.relations] == [EDGE_CONTACT] * 3
    assert "against" in arrangements[0].text and NEAR not in arrangements[0].text
    (a, _, b) = arrangements[0].relations[0]
    touching = SceneGraph(pieces, [(b, EDGE_CONTACT, a)], relations=TANGRAM_MODEL_RELATIONS)
    assert arrangements[0].holds(touching, {})  # a contact has no direction
    vima5 = expert_objectives(VIMA5, HumanAgent(mode="expert"), WorldConfig(preset="vima5"))
    assert vima5 == objectives_for(VIMA5, 0)  # the paper's scene: Near, as before


def test_objectives_are_judged_on_the_perceived_graph_and_cells():
    nodes = ("a", "b", "c")
    stack = Objective("stack", "a on b", (("a", STACKED_ON, "b"),))
    near = Objective("arrangement", "b near a", (("b", NEAR, "a"),))
    region = Objective("region", "c in row E", (), "c", ("E1", "E2"))
    graph = SceneGraph(nodes, [("a", STACKED_ON, "b")])
    assert stack.holds(graph, {}) and not near.holds(graph, {})
    assert not stack.holds(SceneGraph(nodes, [("b", STACKED_ON, "a")]), {})  # the other way up
    assert near.holds(SceneGraph(nodes, [("a", NEAR, "b")]), {})  # Near is symmetric
    assert region.holds(graph, {"c": "E2"}) and not region.holds(graph, {"c": "D2"})


def test_an_objective_the_person_makes_hold_is_ticked_and_remembered_on_resume(tmp_path: Path):
    out = tmp_path / "run"
    with start(out, mode="expert", objectives_seed=15) as session:  # seed 15's first: the star on the block
        stack = session.channel.state().objectives[0].objective
        assert stack.relations == (("green star", STACKED_ON, "yellow block"),)
        assert not session.channel.state().objectives[0].reached
        assert session.channel.submit(STACK).accepted
        status = {s.objective.text: s for s in session.channel.state().objectives}
        assert status[stack.text].reached and status[stack.text].holds
    resumed = PlaySession.resume(out)
    resumed.wait_ready()
    with resumed:
        status = {s.objective.text: s for s in resumed.channel.state().objectives}
        assert status[stack.text].reached


# --- ending, pausing, resuming ------------------------------------------------------------------------------


def test_a_session_that_finishes_before_its_cap_has_its_metrics(tmp_path: Path):
    out = tmp_path / "run"
    session = start(out, steps=400)
    assert not session.channel.finish().accepted  # nothing to finish before the first interaction
    session.channel.submit(STACK)
    session.channel.submit("move(red round, B3)")
    assert session.channel.finish().accepted
    assert session.done.wait(20) and session.error is None
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interactions"] == 2 and metrics["method"] == "human-novice"
    *_, record = stored(out)
    assert record["interactions"] == 2 and record["cap"] == 400 and record["reason"] == "finished by the person"
    with RunStore.open(out / "run.sqlite") as store:
        assert ended(store) == record
    assert session.channel.submit(STACK).errors == ("the session is finished",)


def test_a_paused_session_resumes_with_the_world_as_it_was_left(tmp_path: Path):
    out = tmp_path / "run"
    with start(out, episode_length=3) as session:
        for text in (STACK, "move(red round, B3)"):
            session.channel.submit(text)
    steps, _, _, record = stored(out)
    assert record is None and (out / "metrics.json").is_file()  # paused, not ended; metrics so far
    resumed = PlaySession.resume(out)
    resumed.wait_ready()
    with resumed:
        state = resumed.channel.state()
        assert state.steps_done == 2 and state.status == "waiting"
        env = TabletopEnv(preset="vima5")
        try:
            env.restore_poses({n: (p.position, p.orientation) for n, p in steps[-1].poses.items()})
            assert np.array_equal(env.observe().top.rgb, state.observation.top.rgb)  # the scene as it was left
        finally:
            env.close()
        resumed.channel.submit("arrange(white heart)")  # the 3rd interaction ends episode 0
        resumed.channel.submit("arrange(blue ring)")
    steps, _, episodes, _ = stored(out)
    assert [s.step for s in steps] == [0, 1, 2, 3] and [s.episode for s in steps] == [0, 0, 0, 1]
    assert [e.first_step for e in episodes] == [0, 3]


@pytest.mark.slow
def test_a_killed_server_loses_nothing_and_play_resume_continues(tmp_path: Path):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-c", _PLAY_SCRIPT, "play", "--out", str(out), "--port", "0", "--steps", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        url = process.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), process.stderr.read()
        for text in (STACK, "move(red round, B3)"):
            assert post(url + "api/skill", {"text": text})["reply"]["accepted"]
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait(10)
    steps, *_ = stored(out)
    assert [s.skill for s in steps] == [STACK, "move(red round, B3)"]
    resumed = PlaySession.resume(out)
    resumed.wait_ready()
    with resumed:
        assert resumed.channel.submit("arrange(blue ring)").outcomes[0]["step"] == 2
    assert [s.step for s in stored(out)[0]] == [0, 1, 2]


_PLAY_SCRIPT = """
import sys, typer
from ive.play.cli import play, view
app = typer.Typer()
app.command()(play)
app.command()(view)
app()
"""


@pytest.mark.slow
def test_ive_play_prints_its_address_and_pauses_on_ctrl_c(tmp_path: Path):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-c", _PLAY_SCRIPT, "play", "--mode", "expert", "--out", str(out), "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    url = process.stdout.readline().strip()
    assert url.startswith("http://127.0.0.1:")
    assert post(url + "api/skill", {"text": STACK})["reply"]["accepted"]
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=30)
    assert process.returncode == 0, err
    assert "paused after 1 interaction" in " ".join(err.split()) and f"ive play --resume {out}" in " ".join(err.split())
    again = subprocess.run(
        [sys.executable, "-c", _PLAY_SCRIPT, "play", "--out", str(out), "--port", "0"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert again.returncode == 2 and "already holds a run" in " ".join(again.stderr.split())
    bad = subprocess.run([sys.executable, "-c", _PLAY_SCRIPT, "play", "--mode", "wizard", "--port", "0"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "--mode must be one of novice, expert, hand" in " ".join(bad.stderr.split())


@pytest.mark.slow
def test_a_busy_port_creates_nothing_so_a_retry_with_port_0_starts(tmp_path: Path):
    from typer.testing import CliRunner

    from ive.cli import app

    out = tmp_path / "run"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        busy = CliRunner().invoke(app, ["play", "--out", str(out), "--port", str(taken.getsockname()[1])])
    assert busy.exit_code == 2 and "pass --port 0 for any free port" in " ".join(busy.output.split())
    assert not out.exists()  # nothing half-made to refuse the retry
    process = subprocess.Popen(
        [sys.executable, "-c", _PLAY_SCRIPT, "play", "--out", str(out), "--port", "0", "--participant", "p-7"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    url = process.stdout.readline().strip()
    assert url.startswith("http://127.0.0.1:"), process.stderr.read()
    assert post(url + "api/start", {})["reply"]["accepted"]
    assert post(url + "api/skill", {"text": STACK, "think_ms": 1500})["reply"]["accepted"]
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=30)
    assert process.returncode == 0, err
    assert json.loads((out / "config.json").read_text())["agent"]["participant"] == "p-7"
    with RunStore.open(out / "run.sqlite") as store:
        assert [e["event"] for e in study_log(store)] == ["start", "attempt", "pause"]
        assert study_log(store)[1]["think_s"] == 1.5


# --- the server -----------------------------------------------------------------------------------------


def get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=30) as answer:
        return json.loads(answer.read())


def page_token(url: str) -> str:
    """The session token the server wrote into its page (what play.js sends with every POST)."""
    root = url[: url.index("/", len("http://")) + 1]
    with urllib.request.urlopen(root, timeout=30) as answer:
        return re.search(r'<meta name="ive-token" content="([^"]+)">', answer.read().decode()).group(1)


def post(url: str, body: object, raw: bytes | None = None) -> dict:
    """POST as the page does: JSON, with the page's token."""
    headers = {"Content-Type": "application/json", "X-IVE-Token": page_token(url)}
    data = raw if raw is not None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=30) as answer:
            return json.loads(answer.read())
    except urllib.error.HTTPError as error:
        return {"status": error.code, **json.loads(error.read())}


@pytest.mark.slow
def test_the_endpoints_answer_bad_requests_and_never_crash(tmp_path: Path):
    out = tmp_path / "run"
    with start(out) as session, PlayServer(create_app(out, session)) as server:
        url = server.url
        assert post(url + "api/skill", None, raw=b"not json")["status"] == 400
        assert post(url + "api/skill", {"text": 3})["status"] == 400
        assert post(url + "api/locate", {"view": "top", "x": "left"})["status"] == 400
        assert post(url + "api/locate", {"view": "side", "x": 1, "y": 1})["status"] == 404
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(url + "frames/../../etc/passwd", timeout=10)
        found = post(url + "api/locate", {"view": "top", "x": 1.0, "y": 1.0})
        assert found["cell"] == "A1" and found["object"] is None
        info = get(url + "api/info")
        assert info["objects"] == list(VIMA5) and not info["readonly"] and len(info["views"]["top"]["labels"]) == 50
        assert get(url + "api/timeline?after=x&wait=nan")["total"] == 1  # bad numbers read as defaults
        click = {"input": "click on the top view at (1, 1): cell A1, no object", "error": "click an object first"}
        assert "has not started" in post(url + "api/rejected", click)["reply"]["errors"][0]  # nothing before Start
        answer = post(url + "api/skill", {"text": STACK, "known": 1, "via": "typed"})
        assert answer["reply"]["accepted"] and [p["skill"] for p in answer["positions"]] == [STACK]
        assert post(url + "api/rejected", {"input": "click"})["status"] == 400  # what the page said is missing
        assert post(url + "api/rejected", {"input": 3, "error": "x"})["status"] == 400
        refused = post(url + "api/rejected", {**click, "think_ms": 900, "via": "click"})["reply"]
        assert not refused["accepted"] and refused["errors"] == ["click an object first"]
        assert post(url + "api/skill", {"text": "arrange(red round)", "via": "telepathy"})["reply"]["accepted"]
        assert session.channel.state().record["rejected"] == 1 and session.channel.state().steps_done == 2
    with RunStore.open(out / "run.sqlite") as store:
        attempts = [e for e in study_log(store) if e["event"] == "attempt"]
    assert [(a["via"], a["accepted"]) for a in attempts] == [("typed", True), ("click", False), (None, True)]
    assert attempts[1]["text"] == click["input"] and attempts[1]["errors"] == [click["error"]]
    assert attempts[1]["think_s"] == 0.9 and attempts[1]["cycle"] is None and attempts[1]["steps"] == []


@pytest.mark.slow
def test_view_is_read_only_and_follows_a_run_still_being_written(tmp_path: Path):
    out = tmp_path / "run"
    begun = threading.Event()

    def slowly(progress) -> None:
        begun.set()
        time.sleep(0.1)

    writer = threading.Thread(target=explore, args=(config_for("random", steps=8), out, slowly), daemon=True)
    writer.start()
    assert begun.wait(30)
    app = create_app(out)
    with PlayServer(app) as server:
        totals = []
        known = 0
        while known < 9:
            answer = get(server.url + f"api/timeline?after={known}&wait=5")
            known = answer["total"]
            totals.append(known)
        assert len(set(totals)) > 1 and answer["live"] is None
        assert post(server.url + "api/skill", {"text": STACK})["status"] == 403
        writer.join(30)
        assert get(server.url + "api/timeline?after=9&wait=0")["finished"]
    app.state.play.close()


def test_a_run_without_frames_is_rendered_from_its_poses(tmp_path: Path):
    out = tmp_path / "run"
    explore(config_for("random", steps=2, save_frames=False), out)
    app = create_app(out)
    with PlayServer(app) as server, urllib.request.urlopen(server.url + "frames/step00001_top.png") as answer:
        assert answer.headers["Content-Type"] == "image/png" and answer.read()[:4] == b"\x89PNG"
    app.state.play.close()


def test_the_reader_counts_unique_graphs_as_the_metrics_do(tmp_path: Path):
    out = tmp_path / "run"
    result = explore(config_for("random", steps=6, episode_length=3), out)
    reader = RunReader(out)
    reader.refresh()
    kinds = [p.kind for p in reader.positions]
    assert kinds == ["start", "step", "step", "step", "start", "step", "step", "step"]
    assert reader.positions[-1].unique_eval == result.metrics["unique_scene_graphs"]
    assert reader.finished()
    reader.close()


def test_a_channel_is_one_per_run_directory(tmp_path: Path):
    attach_channel(tmp_path)
    try:
        with pytest.raises(RunError, match="already playing"):
            attach_channel(tmp_path)
    finally:
        detach_channel(tmp_path)


def test_a_tangram_session_offers_the_alignment_tool_and_runs_a_typed_align(tmp_path: Path):
    from starlette.testclient import TestClient

    out = tmp_path / "tangram"
    tools = ("relation", "grid", "arrange", "align")
    with start(out, preset="tangram", tools=tools, shown="demo") as session:
        client = TestClient(create_app(out, session), base_url="http://127.0.0.1:8765")
        info = client.get("/api/info").json()
        assert "align" in json.dumps(info) and "red large triangle" in info["objects"]
        reply = session.channel.submit("align(green medium triangle, yellow small triangle)")
        assert reply.accepted, reply.errors
        observation = session.channel.state().observation
        assert session.channel.submit("align(cyan parallelogram, purple square)").accepted
        client.app.state.play.close()
    steps, *_ = stored(out)
    assert steps[-2].skill == "align(green medium triangle, yellow small triangle)"
    assert steps[-2].outcome["picked"] == "green medium triangle"  # executed (flush or not is the tool's benchmark)
    # the person sees the tangram's relations, as its agent does: no Near (the paper's describer saw one here)
    tangram = PerceptionDescriber(info["objects"], DEFAULT_WORKSPACE, vocabulary="tangram").describe(observation)
    assert steps[-2].agent_graph == tangram.to_text() and NEAR not in steps[-2].agent_graph
    assert "<cyan parallelogram, Edge Contact, purple square>" in steps[-1].agent_graph


def test_a_tangram_session_with_an_edge_contact_resumes(tmp_path: Path):
    out = tmp_path / "tangram"
    tools = ("relation", "grid", "arrange", "align")
    with start(out, preset="tangram", tools=tools, shown="demo") as session:
        assert session.channel.submit("align(cyan parallelogram, purple square)").accepted
    (step,) = stored(out)[0]
    assert "Edge Contact" in step.agent_graph
    resumed = PlaySession.resume(out)
    resumed.wait_ready()
    with resumed:
        assert resumed.channel.state().steps_done == 1
        assert resumed.channel.submit("arrange(cyan parallelogram)").accepted
    assert [s.step for s in stored(out)[0]] == [0, 1]
