"""Reading the three modules' replies as models really write them: clean, sloppy, truncated, hallucinated."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ive.agent import (
    Proposal,
    ReplyParseError,
    parse_describer_reply,
    parse_explorer_reply,
    parse_verifier_reply,
    read_describer_reply,
    read_graph,
)
from ive.agent.parsing import blocks
from ive.scene import NEAR, STACKED_ON, Relation, SceneGraph
from ive.tools import DEFAULT_TOOLS

OBJECTS = ["yellow block", "white heart", "blue ring", "red round"]
CURRENT = SceneGraph(OBJECTS, [("yellow block", NEAR, "white heart")])

# --- the Scene Describer -------------------------------------------------------------------------

DESCRIBER_WELL_FORMED = """[Step 1: Fill the Answer in QnA Section]
Object 1: yellow block
--------------------------------
What are the closest 0~3 objects from yellow block? What are their relations from yellow block's perspective?
Answer: The yellow block is near the white heart.
--------------------------------
[Step 2: Iterative Scene Graph Construction]
Iteration 1:
- Added yellow block.
Iteration 2:
- Added white heart.
- <white heart, Near, yellow block>
[Step 3: Final Scene Graph Output]
<start_graph>
Nodes: yellow block, white heart, blue ring, red round
Relations: <yellow block, Near, white heart>, <blue ring, Stacked On, red round>
<end_graph>
"""


def test_describer_reads_the_final_graph_not_the_iterations():
    graph = parse_describer_reply(DESCRIBER_WELL_FORMED, OBJECTS)
    assert set(graph.nodes) == set(OBJECTS)
    assert set(graph.edges) == {
        Relation("white heart", NEAR, "yellow block"),
        Relation("blue ring", STACKED_ON, "red round"),
    }


def test_describer_reads_lower_case_fenced_replies_without_end_tag():
    reply = (
        "Here is the graph:\n```\n<START_GRAPH>\nnodes: Yellow_Block, RED ROUND\n"
        "relations: <yellow_block, stacked on, red_round>\n```"
    )
    graph = parse_describer_reply(reply, OBJECTS)
    assert graph.edges == (Relation("yellow block", STACKED_ON, "red round"),)
    assert set(graph.nodes) == {"yellow block", "red round"}


def test_describer_drops_and_reports_hallucinated_objects():
    reply = (
        "<start_graph>\nNodes: yellow block, green star, red round\n"
        "Relations: <green star, Near, red round>, <yellow block, Near, red round>\n<end_graph>"
    )
    reading = read_describer_reply(reply, OBJECTS)
    assert reading.graph == SceneGraph(["yellow block", "red round"], [("yellow block", NEAR, "red round")])
    assert any("green star" in p for p in reading.problems)
    assert len(reading.problems) == 2


def test_describer_takes_the_answer_after_an_echoed_template():
    reply = (
        "<start_graph>\nNodes: obj_a, obj_b, ...\nRelations: <obj_a, Near, obj_b>, ...\n<end_graph>\n"
        "My answer:\n<start_graph>\nNodes: blue ring, red round\nRelations: <blue ring, Near, red round>\n<end_graph>"
    )
    assert parse_describer_reply(reply, OBJECTS).edges == (Relation("blue ring", NEAR, "red round"),)


def test_describer_without_tags_reads_from_the_last_nodes_line():
    reply = "I looked carefully.\n**Nodes:** blue ring, red round\n**Relations:** <blue ring, Near red round>"
    assert parse_describer_reply(reply, OBJECTS).edges == (Relation("blue ring", NEAR, "red round"),)


def test_describer_keeps_an_empty_relation_list():
    graph = parse_describer_reply("<start_graph>\nNodes: blue ring, red round\nRelations:\n<end_graph>", OBJECTS)
    assert graph.edges == () and set(graph.nodes) == {"blue ring", "red round"}


def test_describer_drops_a_relation_outside_the_vocabulary_and_a_second_one_on_a_pair():
    reply = (
        "<start_graph>\nNodes: blue ring, red round, yellow block\nRelations: <blue ring, Left Of, red round>, "
        "<yellow block, Stacked On, red round>, <red round, Stacked On, yellow block>\n<end_graph>"
    )
    reading = read_describer_reply(reply, OBJECTS)
    assert reading.graph.edges == (Relation("yellow block", STACKED_ON, "red round"),)
    assert len(reading.problems) == 2


def test_a_directed_relation_implies_the_symmetric_one():
    reading = read_graph("Relations: <blue ring, Near, red round>, <blue ring, Stacked On, red round>", OBJECTS)
    assert reading.graph.edges == (Relation("blue ring", STACKED_ON, "red round"),)
    assert reading.problems == ()


@pytest.mark.parametrize(
    "reply",
    [
        "",
        "I cannot see any objects in this image.",
        "<start_graph>\nNodes: obj_a, obj_b\nRelations: <obj_a, Near, obj_b>\n<end_graph>",
        "<start_graph>\n",
    ],
)
def test_describer_reply_without_a_usable_graph_raises_a_message_for_the_reask(reply):
    with pytest.raises(ReplyParseError, match="start_graph|scene graph"):
        parse_describer_reply(reply, OBJECTS)


# --- the Explorer --------------------------------------------------------------------------------

EXPLORER_WELL_FORMED = """<start_scratch_pad>
Explain your reasoning:
- The blue ring has never been stacked on the yellow block.
<end_scratch_pad>
Predict (Desired) Future Scene Graph:
<start_desired_scene_graph>
Nodes: yellow block, white heart, blue ring, red round
Relations: <yellow block, Near, white heart>, <blue ring, Stacked On, yellow block>
<end_desired_scene_graph>
Next Action Sequence:
<start_action_sequence>
move(blue ring, Stacked On, yellow block)
move(red round, B8)
<end_action_sequence>
"""


def test_explorer_reads_scratch_pad_desired_graph_and_skills():
    proposal = parse_explorer_reply(EXPLORER_WELL_FORMED, OBJECTS, CURRENT)
    assert proposal.skills == (
        DEFAULT_TOOLS.skill("relation", "blue ring", STACKED_ON, "yellow block"),
        DEFAULT_TOOLS.skill("grid", "red round", "B8"),
    )
    assert proposal.desired == CURRENT.with_edges(
        [("yellow block", NEAR, "white heart"), ("blue ring", STACKED_ON, "yellow block")]
    )
    assert proposal.reasoning.startswith("Explain your reasoning:\n- The blue ring")
    assert proposal.problems == ()


def test_explorer_accepts_start_graph_as_the_prompt_also_says():
    reply = EXPLORER_WELL_FORMED.replace("desired_scene_graph", "graph")
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert Relation("blue ring", STACKED_ON, "yellow block") in proposal.desired.edges


def test_explorer_desired_graph_keeps_the_current_object_set():
    reply = EXPLORER_WELL_FORMED.replace(
        "Nodes: yellow block, white heart, blue ring, red round", "Nodes: blue ring, yellow block"
    )
    current = SceneGraph(["yellow block", "blue ring", "red round"])
    proposal = parse_explorer_reply(reply, OBJECTS, current)
    assert proposal.desired.nodes == current.nodes
    assert Relation("blue ring", STACKED_ON, "yellow block") in proposal.desired.edges
    assert any("white heart" in p and "not in the current scene" in p for p in proposal.problems)


def test_explorer_sloppy_markdown_reply():
    reply = """Sure! Here's my plan.

**<start_scratch_pad>**
The red round has not been near the blue ring.
**<end_scratch_pad>**

```
<Start_Desired_Scene_Graph>
Nodes: Yellow Block, White Heart, Blue Ring, Red Round
Relations: <red_round, near, blue_ring>
<End_Desired_Scene_Graph>
```

```
<START_ACTION_SEQUENCE>
1. move(red_round, to the left of, blue_ring)
2. `arrange(white heart)`  # clear space
<END_ACTION_SEQUENCE>
```
Let me know if you want another plan."""
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert proposal.skills == (
        DEFAULT_TOOLS.skill("relation", "red round", "To The Left Of", "blue ring"),
        DEFAULT_TOOLS.skill("arrange", "white heart"),
    )
    assert proposal.desired.edges == (Relation("blue ring", NEAR, "red round"),)
    assert "has not been near" in proposal.reasoning


def test_explorer_truncated_reply_keeps_the_complete_skills_and_reports_the_cut_one():
    reply = EXPLORER_WELL_FORMED.split("move(red round")[0] + "move(red rou"
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert proposal.skills == (DEFAULT_TOOLS.skill("relation", "blue ring", STACKED_ON, "yellow block"),)
    assert any("move(red rou" in p for p in proposal.problems)


def test_explorer_drops_skills_on_hallucinated_objects_and_reports_them():
    reply = EXPLORER_WELL_FORMED.replace(
        "move(red round, B8)", "move(green star, Stacked On, red round)\nmove(red round, Z99)"
    )
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert len(proposal.skills) == 1
    assert len([p for p in proposal.problems if p.startswith("action sequence")]) == 2
    assert any("green star" in p for p in proposal.problems)


def test_explorer_cuts_the_plan_to_at_most_n_skills():
    proposal = parse_explorer_reply(EXPLORER_WELL_FORMED, OBJECTS, CURRENT, max_skills=1)
    assert len(proposal.skills) == 1
    assert any("first 1 of 2" in p for p in proposal.problems)


def test_explorer_without_a_desired_graph_still_proposes_its_skills():
    reply = EXPLORER_WELL_FORMED.split("Predict (Desired)")[0] + "<start_action_sequence>\narrange(red round)\n"
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert proposal.desired is None and proposal.skills == (DEFAULT_TOOLS.skill("arrange", "red round"),)
    assert any("desired scene graph" in p for p in proposal.problems)


def test_explorer_without_the_action_tags_reads_skill_lines_from_the_reply():
    reply = "I will do this:\nmove(blue ring, Stacked On, red round)\nThat makes a new stack."
    proposal = parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert proposal.skills == (DEFAULT_TOOLS.skill("relation", "blue ring", STACKED_ON, "red round"),)
    assert any("no <start_action_sequence>" in p for p in proposal.problems)


def test_explorer_prefers_the_answer_over_the_echoed_template():
    reply = "<start_action_sequence>\nmove(obj_a, RELATION, obj_b)\n...\n<end_action_sequence>\n" + EXPLORER_WELL_FORMED
    assert len(parse_explorer_reply(reply, OBJECTS, CURRENT).skills) == 2


def test_explorer_desired_graph_without_the_current_graph_uses_the_global_objects():
    proposal = parse_explorer_reply(EXPLORER_WELL_FORMED, OBJECTS)
    assert proposal.desired.nodes == tuple(sorted(OBJECTS))


@pytest.mark.parametrize(
    "reply",
    [
        "",
        "I think the scene is already novel; no action is needed.",
        "<start_action_sequence>\n<end_action_sequence>",
        "<start_action_sequence>\nmove(obj_a, RELATION, obj_b)\n<end_action_sequence>",
        "<start_scratch_pad>\nThe blue ring could go on the yellow block because",
    ],
)
def test_explorer_reply_without_a_usable_skill_raises_a_message_for_the_reask(reply):
    with pytest.raises(ReplyParseError, match="start_action_sequence") as error:
        parse_explorer_reply(reply, OBJECTS, CURRENT)
    assert "move(obj_a, RELATION, obj_b)" in str(error.value)


# --- the Verifier --------------------------------------------------------------------------------


def verifier_reply(decision: str, reason: str) -> str:
    return (
        "<start_scratch_pad>\nStep-by-step analysis:\n- The ring lands on the block.\nDecision:\n- -> YES or NO\n"
        f"<end_scratch_pad>\n<start_decision>\n{decision}\n<end_decision>\n<start_reason>\n{reason}\n<end_reason>\n"
    )


def test_verifier_yes_without_issues():
    assert parse_verifier_reply(verifier_reply("YES", "")) == parse_verifier_reply(verifier_reply("Yes.", ""))
    verdict = parse_verifier_reply(verifier_reply("YES", ""))
    assert verdict.approved and verdict.reason == "" and verdict.suggestion == "" and not verdict.declutter


def test_verifier_no_with_the_papers_reason_and_suggestion():
    reason = (
        "Cannot place cup on tray - unstable configuration. Suggest removing the Blue block from the Tray first, "
        "then placing the Red cup on the tray."
    )
    verdict = parse_verifier_reply(verifier_reply("NO", reason))
    assert not verdict.approved and verdict.reason == reason
    assert verdict.suggestion.startswith("Suggest removing the Blue block") and not verdict.declutter


def test_verifier_valid_but_risky_carries_the_targeted_fix():
    verdict = parse_verifier_reply(verifier_reply("YES", '- risky: "Unstable stack: move blue ring before continuing"'))
    assert verdict.approved and verdict.suggestion == "Unstable stack: move blue ring before continuing"


def test_verifier_recommends_declutter_mode():
    verdict = parse_verifier_reply(verifier_reply("NO", '"Scene too cluttered. Recommend temporary declutter mode."'))
    assert not verdict.approved and verdict.declutter
    assert verdict.reason == "Scene too cluttered. Recommend temporary declutter mode."
    assert verdict.suggestion == ""


def test_verifier_a_negated_declutter_is_not_a_recommendation():
    verdict = parse_verifier_reply(
        verifier_reply("NO", "The stack is too tall; no need to declutter, just move red round.")
    )
    assert not verdict.declutter


def test_verifier_lower_case_tags_bold_and_missing_end_tags():
    reply = "**<START_DECISION>** **no**\n<start_reason>the ring is under the block"
    verdict = parse_verifier_reply(reply)
    assert not verdict.approved and verdict.reason == "the ring is under the block"


def test_verifier_without_tags_reads_the_last_decision_line():
    verdict = parse_verifier_reply("Simulating... the plan works.\n\nDecision: YES")
    assert verdict.approved and verdict.reason == ""


def test_verifier_drops_the_echoed_template_brackets():
    reason = "[If YES and no issues: Leave this part empty]"
    assert parse_verifier_reply(verifier_reply("YES", reason)).reason == ""


@pytest.mark.parametrize(
    "reply",
    ["", "The plan looks interesting.", "<start_decision>\nYES or NO\n<end_decision>", "<start_decision>\nmaybe"],
)
def test_verifier_reply_without_a_decision_raises_a_message_for_the_reask(reply):
    with pytest.raises(ReplyParseError, match="YES or NO between <start_decision>"):
        parse_verifier_reply(reply)


# --- blocks ----------------------------------------------------------------------------------------


def test_blocks_end_at_the_end_tag_the_next_tag_or_the_end():
    text = "<start_a>one<end_a> <start_a>two</start_a> <start_a>three <start_b>x<end_b> <start_a> four"
    assert blocks(text, "a") == ["one", "two", "three", "four"]


# --- never a crash -------------------------------------------------------------------------------

_FRAGMENTS = [
    "<start_graph>",
    "<end_graph>",
    "<start_desired_scene_graph>",
    "<start_action_sequence>",
    "<end_action_sequence>",
    "<start_decision>",
    "<start_reason>",
    "Nodes: ",
    "Relations: ",
    "<yellow block, Near, white heart>",
    "<blue ring, Stacked On, blue ring>",
    "<a, b>",
    "move(blue ring, B3)",
    "move(red round, Stacked On",
    "arrange()",
    "YES",
    "no",
    "```",
    "\n",
    ", ",
    "yellow block",
    "green star",
    "...",
]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.sampled_from(_FRAGMENTS), st.text(max_size=8)), max_size=25).map("".join))
def test_any_reply_is_either_read_or_a_reply_parse_error(reply):
    for parse in (
        lambda: parse_describer_reply(reply, OBJECTS),
        lambda: parse_explorer_reply(reply, OBJECTS, CURRENT, max_skills=2),
        lambda: parse_verifier_reply(reply),
    ):
        try:
            result = parse()
        except ReplyParseError:
            continue
        if isinstance(result, Proposal):
            assert 1 <= len(result.skills) <= 2
            assert result.desired is None or result.desired.nodes == CURRENT.nodes
