"""The VLM-backed Describer, Explorer and Verifier: what they send, re-asking on unusable replies, bounded failure."""

import io

import numpy as np
import pytest
from PIL import Image

from ive.agent import (
    Describer,
    Explorer,
    ExplorerContext,
    Feedback,
    ModuleFailed,
    Proposal,
    RecordsCalls,
    Transition,
    Verdict,
    Verifier,
    VerifierContext,
    VLMDescriber,
    VLMExplorer,
    VLMVerifier,
)
from ive.agent.loop import ExplorationLoop, LoopConfig
from ive.models.base import ModelError
from ive.scene import NEAR, STACKED_ON, SceneGraph
from ive.scene.memory import Memory
from ive.testing import ScriptedChatModel, StillRobot
from ive.tools import ARRANGE_TOOL, DEFAULT_TOOLS, RELATION_TOOL, ActionTools, ToolRegistry
from ive.world import CameraView, Observation

OBJECTS = ["yellow block", "white heart", "red round"]
CURRENT = SceneGraph(OBJECTS, [("yellow block", NEAR, "white heart")])
DESIRED = CURRENT.with_edges([("yellow block", STACKED_ON, "red round")])
PLAN = (DEFAULT_TOOLS.skill("relation", "yellow block", STACKED_ON, "red round"),)

GRAPH_REPLY = (
    "<start_graph>\nNodes: yellow block, white heart, red round\n"
    "Relations: <yellow block, Near, white heart>\n<end_graph>"
)
EXPLORER_REPLY = """<start_scratch_pad>
A stack of the block on the round is new.
<end_scratch_pad>
<start_desired_scene_graph>
Nodes: yellow block, white heart, red round
Relations: <yellow block, Stacked On, red round>
<end_desired_scene_graph>
<start_action_sequence>
move(yellow block, Stacked On, red round)
<end_action_sequence>"""
VERIFIER_REPLY = "<start_decision>\nNO\n<end_decision>\n<start_reason>\nred round is tipped over.\n<end_reason>"


def camera(name: str, shade: int) -> CameraView:
    return CameraView(
        name,
        np.full((8, 12, 3), shade, np.uint8),
        np.ones((8, 12), np.float32),
        np.full((8, 12), -1, np.int32),
        np.eye(3),
        np.eye(4),
    )


OBSERVATION = Observation(
    {"front": camera("front", 40), "top": camera("top", 200)}, {n: i for i, n in enumerate(OBJECTS)}
)


def decoded(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)))


def explorer_context(**kwargs) -> ExplorerContext:
    return ExplorerContext(CURRENT, OBSERVATION, **kwargs)


# --- the modules implement the protocols ------------------------------------------------------------


def test_vlm_modules_implement_the_module_protocols(scripted_model):
    model = scripted_model
    describer, explorer, verifier = (
        VLMDescriber(model, OBJECTS),
        VLMExplorer(model, OBJECTS),
        VLMVerifier(model, OBJECTS),
    )
    assert isinstance(describer, Describer) and isinstance(explorer, Explorer) and isinstance(verifier, Verifier)
    assert all(isinstance(m, RecordsCalls) for m in (describer, explorer, verifier))


# --- the Scene Describer ----------------------------------------------------------------------------


def test_describer_sends_the_prompt_and_both_views_as_png():
    model = ScriptedChatModel([GRAPH_REPLY])
    graph = VLMDescriber(model, OBJECTS).describe(OBSERVATION)
    assert graph == CURRENT
    (request,) = model.requests
    assert request.module == "describer" and len(request.messages) == 1
    message = request.messages[0]
    assert message.role == "user"
    assert "`yellow block, white heart, red round`" in message.text and "Object 3: red round" in message.text
    assert [image.label for image in message.images] == ["top", "front"]
    top = decoded(message.images[0].png)
    assert top.shape == (8, 12, 3) and (top == 200).all()


def test_describer_records_every_call_for_accounting():
    seen = []
    model = ScriptedChatModel([GRAPH_REPLY])
    describer = VLMDescriber(model, OBJECTS, on_call=seen.append)
    describer.describe(OBSERVATION)
    (call,) = describer.last_calls
    assert seen == [call]
    assert call.ok and call.attempt == 1 and call.module == "describer"
    assert call.completion.usage.total_tokens == 120 and call.request is model.requests[0]


def test_an_unusable_reply_is_reasked_with_the_parse_error():
    model = ScriptedChatModel(["I see some objects on a table.", GRAPH_REPLY])
    describer = VLMDescriber(model, OBJECTS)
    assert describer.describe(OBSERVATION) == CURRENT
    first, second = describer.last_calls
    assert not first.ok and "start_graph" in first.error and second.ok
    roles = [m.role for m in model.requests[1].messages]
    assert roles == ["user", "assistant", "user"]
    reask = model.requests[1].messages[2]
    assert first.error in reask.text and not reask.images
    assert model.requests[1].messages[1].text == "I see some objects on a table."


def test_reasking_is_bounded_then_the_step_fails_with_every_attempt_recorded():
    seen = []
    model = ScriptedChatModel(["no graph"] * 5)
    describer = VLMDescriber(model, OBJECTS, max_reasks=2, on_call=seen.append)
    with pytest.raises(ModuleFailed, match="describer: no usable reply in 3 attempts") as failure:
        describer.describe(OBSERVATION)
    assert len(model.requests) == 3 and len(model.replies) == 2
    assert [c.attempt for c in failure.value.calls] == [1, 2, 3]
    assert failure.value.calls == describer.last_calls == tuple(seen)
    assert all(c.completion.text == "no graph" for c in failure.value.calls)


def test_a_model_error_is_a_recorded_failure_not_a_crash():
    model = ScriptedChatModel([ModelError("server at 127.0.0.1:8080 is unreachable")])
    describer = VLMDescriber(model, OBJECTS)
    with pytest.raises(ModuleFailed, match="unreachable") as failure:
        describer.describe(OBSERVATION)
    (call,) = failure.value.calls
    assert call.completion is None and "unreachable" in call.error
    assert len(model.requests) == 1


def test_last_calls_are_those_of_the_latest_invocation():
    model = ScriptedChatModel(["?", GRAPH_REPLY, GRAPH_REPLY])
    describer = VLMDescriber(model, OBJECTS)
    describer.describe(OBSERVATION)
    assert len(describer.last_calls) == 2
    describer.describe(OBSERVATION)
    assert len(describer.last_calls) == 1


# --- the Explorer ------------------------------------------------------------------------------------


def test_explorer_renders_its_context_into_the_prompt():
    model = ScriptedChatModel([EXPLORER_REPLY])
    context = explorer_context(retrieved=[(DESIRED, 1.0)], action_history=[PLAN])
    proposal = VLMExplorer(model, OBJECTS, max_skills=3).propose(context)
    assert proposal.skills == PLAN and proposal.desired == DESIRED
    assert proposal.reasoning == "A stack of the block on the round is new."
    text = model.requests[0].messages[0].text
    assert "You should provide at most `3` actions." in text
    assert f"`{CURRENT.to_text()}`" in text
    assert "Scene Graph 1 (edit distance 1):\n" + DESIRED.to_text() in text
    assert "Step 1:\nmove(yellow block, Stacked On, red round)" in text
    assert "`move(obj_a, GRID_ID)`" in text and "among [Stacked On, Near] only" in text
    assert "Verifier Feedback" not in text
    assert model.requests[0].module == "explorer"


def test_explorer_sends_the_grid_overlay_when_the_tools_use_cells():
    grid = np.zeros((6, 6, 3), np.uint8)
    model = ScriptedChatModel([EXPLORER_REPLY])
    VLMExplorer(model, OBJECTS).propose(explorer_context(grid_image=grid))
    images = model.requests[0].messages[0].images
    assert [i.label for i in images] == ["top", "front", "grid"] and decoded(images[2].png).shape == (6, 6, 3)
    assert "grid overlay" in model.requests[0].messages[0].text


def test_explorer_takes_the_grid_overlay_from_a_renderer():
    drawn = []

    def renderer(observation):
        drawn.append(observation)
        return np.zeros((4, 4, 3), np.uint8)

    model = ScriptedChatModel([EXPLORER_REPLY])
    VLMExplorer(model, OBJECTS, grid_renderer=renderer).propose(explorer_context())
    assert drawn == [OBSERVATION] and model.requests[0].messages[0].images[-1].label == "grid"


def test_explorer_without_cell_tools_sends_no_grid():
    model = ScriptedChatModel([EXPLORER_REPLY])
    tools = ToolRegistry((RELATION_TOOL, ARRANGE_TOOL))
    VLMExplorer(model, OBJECTS, tools=tools).propose(explorer_context(grid_image=np.zeros((4, 4, 3), np.uint8)))
    message = model.requests[0].messages[0]
    assert [i.label for i in message.images] == ["top", "front"]
    assert "GRID_ID" not in message.text


def test_explorer_replans_with_the_verifiers_feedback():
    model = ScriptedChatModel([EXPLORER_REPLY])
    rejected = Feedback(
        Proposal(DESIRED, PLAN), Verdict(False, "red round is tipped over.", "arrange(red round) first")
    )
    VLMExplorer(model, OBJECTS).propose(explorer_context(feedback=[rejected]))
    text = model.requests[0].messages[0].text
    assert "## Verifier Feedback" in text and "Reason: red round is tipped over." in text
    assert "Suggestion: arrange(red round) first" in text


def test_explorer_records_what_it_dropped_from_a_used_reply():
    model = ScriptedChatModel(
        [EXPLORER_REPLY.replace("<end_action_sequence>", "move(green star, B3)\n<end_action_sequence>")]
    )
    explorer = VLMExplorer(model, OBJECTS)
    proposal = explorer.propose(explorer_context())
    assert proposal.skills == PLAN and any("green star" in p for p in proposal.problems)
    assert explorer.last_calls[0].problems == proposal.problems


def test_explorer_reasks_until_a_skill_is_usable():
    model = ScriptedChatModel(
        ["<start_action_sequence>\nmove(obj_a, RELATION, obj_b)\n<end_action_sequence>", EXPLORER_REPLY]
    )
    explorer = VLMExplorer(model, OBJECTS)
    assert explorer.propose(explorer_context()).skills == PLAN
    assert "obj_a" in model.requests[1].messages[2].text


def test_explorer_gives_up_after_its_reasks():
    model = ScriptedChatModel(["nothing to do"] * 2)
    with pytest.raises(ModuleFailed, match="explorer") as failure:
        VLMExplorer(model, OBJECTS, max_reasks=1).propose(explorer_context())
    assert len(failure.value.calls) == 2


# --- the Verifier -----------------------------------------------------------------------------------


def test_verifier_sees_the_plan_and_the_last_h_transitions():
    model = ScriptedChatModel([VERIFIER_REPLY])
    transitions = [Transition(CURRENT, PLAN, DESIRED, f"outcome {i}") for i in range(4)]
    context = VerifierContext(CURRENT, OBSERVATION, Proposal(DESIRED, PLAN), transitions)
    verdict = VLMVerifier(model, OBJECTS, history=2).verify(context)
    assert verdict == Verdict(False, "red round is tipped over.", "", False)
    request = model.requests[0]
    text = request.messages[0].text
    assert request.module == "verifier" and [i.label for i in request.messages[0].images] == ["top", "front"]
    assert "outcome 2" in text and "outcome 3" in text and "outcome 1" not in text
    plan = text[text.index("## Desired Scene Graph") :]
    assert (
        DESIRED.to_text() in plan and "## Proposed Action Sequence\nmove(yellow block, Stacked On, red round)" in plan
    )
    assert "`move(obj_a, RELATION, obj_b)`" in text


def test_verifier_shows_no_desired_graph_when_the_explorer_gave_none():
    model = ScriptedChatModel(["<start_decision>YES<end_decision>"])
    verdict = VLMVerifier(model, OBJECTS).verify(VerifierContext(CURRENT, OBSERVATION, Proposal(None, PLAN)))
    assert verdict.approved
    assert "## Desired Scene Graph\nNone" in model.requests[0].messages[0].text


def test_verifier_reasks_then_fails_boundedly():
    model = ScriptedChatModel(["hmm", "hmm"])
    with pytest.raises(ModuleFailed, match="verifier: no usable reply in 2 attempts"):
        VLMVerifier(model, OBJECTS, max_reasks=1).verify(VerifierContext(CURRENT, OBSERVATION, Proposal(None, PLAN)))


def test_sampling_settings_reach_every_request():
    model = ScriptedChatModel(["?", GRAPH_REPLY])
    VLMDescriber(model, OBJECTS, temperature=0.7, max_tokens=300, grammar="root ::= x").describe(OBSERVATION)
    assert {(r.temperature, r.max_tokens, r.grammar) for r in model.requests} == {(0.7, 300, "root ::= x")}


# --- the modules in the loop ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("replies", "calls", "source"),
    [
        (
            [GRAPH_REPLY, EXPLORER_REPLY, "hmm", "hmm"],
            [("describer", 1), ("explorer", 1), ("verifier", 1), ("verifier", 2)],
            "fallback:arrange",
        ),
        (
            [GRAPH_REPLY, "nothing to do", "nothing to do"],
            [("describer", 1), ("explorer", 1), ("explorer", 2)],
            "failed:arrange",
        ),
    ],
    ids=["verifier-fails", "explorer-fails"],
)
def test_the_loop_records_each_call_of_a_failing_module_once(replies, calls, source):
    model = ScriptedChatModel(list(replies))
    robot = StillRobot(OBSERVATION)
    loop = ExplorationLoop(
        robot,
        VLMDescriber(model, OBJECTS),
        VLMExplorer(model, OBJECTS, max_reasks=1),
        VLMVerifier(model, OBJECTS, max_reasks=1),
        ActionTools(robot),
        Memory(),
        LoopConfig(max_replans=0),
    )
    plan = loop.cycle(0, lambda interaction, plan: None)
    assert plan.source == source
    assert not model.replies
    assert [call.request for call in plan.calls] == model.requests
    assert [(call.module, call.attempt) for call in plan.calls] == calls
    assert robot.picks == []  # a cycle with budget 0 executes nothing


def test_an_explorer_without_reseed_is_refused_by_name_before_the_loop_runs():
    class ProposesOnly:  # what an explorer written before `reseed` joined the protocol looks like
        def propose(self, context):
            raise AssertionError("never asked")

    model = ScriptedChatModel([])
    robot = StillRobot(OBSERVATION)
    with pytest.raises(TypeError, match="ProposesOnly is no ive.agent.types.Explorer: it has no reseed"):
        ExplorationLoop(robot, VLMDescriber(model, OBJECTS), ProposesOnly(), None, ActionTools(robot), Memory())
