"""The paper's three prompts as templates: their placeholders, loud rendering, and the blocks that fill them."""

import re

import pytest

from ive.agent.prompting import (
    PLACEHOLDER,
    TEMPLATES,
    PromptError,
    action_history_block,
    action_sequence_example,
    allowed_relations,
    feedback_block,
    load_template,
    objects_block,
    placeholders,
    qna_block,
    relations_block,
    relations_example,
    render,
    scene_graph_history_block,
    transition_history_block,
)
from ive.agent.types import Feedback, Proposal, Transition, Verdict
from ive.scene import NEAR, STACKED_ON, RelationVocabulary, SceneGraph
from ive.scene.graph import DEFAULT_RELATIONS
from ive.tools import DEFAULT_TOOLS, parse_skills

OBJECTS = ["yellow block", "white heart", "red round"]
G0 = SceneGraph(OBJECTS, [("yellow block", NEAR, "white heart")])
G1 = SceneGraph(OBJECTS, [("yellow block", STACKED_ON, "red round")])
SKILLS = parse_skills("move(yellow block, Stacked On, red round)", OBJECTS).skills


def full_values(template: str) -> dict[str, str]:
    return {name.lower(): f"[{name} value]" for name in placeholders(template)}


def test_each_prompt_has_the_papers_placeholders():
    ours = {"ALLOWED_RELATIONS", "RELATIONS_EXAMPLE"}  # ive's: the paper's relation text, or another task's
    assert placeholders("describer") == {"GLOBAL_OBJECTS_HERE", "QNA_FOR_OBJECT_RELATION", *ours}
    assert placeholders("explorer") == {
        "NUM_STEPS_HERE",
        "GLOBAL_OBJECTS_HERE",
        "ACTION_TYPES",
        "CURRENT_SCENE_GRAPH",
        "SCENEGRAPH_HISTORY",
        "ACTION_HISTORY",
        "ACTION_SEQUENCE_EXAMPLE",
        "SCENEGRAPH_RELATIONS",
        *ours,
    }
    assert placeholders("verifier") == {"ACTION_TYPES", "TRANSITION_HISTORY"}


@pytest.mark.parametrize(
    ("template", "sentence"),
    [
        ("describer", "You are an expert image analyzer tasked with identifying the **exact** placement"),
        ("describer", "Do not assign more than one relation for the same object pair `(new_object, existing_object)`"),
        ("explorer", "You are an expert spatial planner. Given the Current Image, your job is to generate a sequence"),
        ("explorer", "- You should provide at most `<NUM_STEPS_HERE>` actions."),
        ("explorer", "<start_desired_scene_graph>\nNodes: obj_a, obj_b, ...\n"),
        ("explorer", "   - The suction can only reliably pick the topmost exposed surface."),
        ("verifier", "You are a spatial reasoning expert responsible for **verifying action plans**"),
        ("verifier", "<start_decision>\nYES or NO\n<end_decision>\n<start_reason>\n"),
        ("verifier", "Recommend decluttering of current layout before further scene exploration."),
    ],
)
def test_templates_keep_the_papers_text(template, sentence):
    assert sentence in load_template(template)


PAPER_RELATION_LINES = (
    "    - **Stacked On**: Object A is physically resting on Object B. This requires clear direct contact-Object A is "
    "visibly supported by Object B from below.\n"
    "    - **Near**: Object A is positioned close to Object B without being stacked. Use this only when the objects "
    "are almost touching.\n"
)


def test_the_papers_relations_fill_the_relation_slots_word_for_word():
    assert allowed_relations(DEFAULT_RELATIONS) + "\n" == PAPER_RELATION_LINES
    assert (
        relations_example(DEFAULT_RELATIONS)
        == "<obj_a, Near, obj_b>, <obj_b, Near obj_c>, <obj_d, Stacked On, obj_c>, ..."
    )
    tangram = RelationVocabulary((STACKED_ON, "Edge Contact"), frozenset({"Edge Contact"}))
    assert "**Edge Contact**: Object A lies flat beside Object B" in allowed_relations(tangram)
    assert (
        relations_example(tangram)
        == "<obj_a, Edge Contact, obj_b>, <obj_b, Edge Contact, obj_c>, <obj_d, Stacked On, obj_c>, ..."
    )


@pytest.mark.parametrize("template", TEMPLATES)
def test_rendering_fills_every_placeholder_and_sends_no_credit_comment(template):
    text = render(template, **full_values(template))
    assert not PLACEHOLDER.search(text)
    assert "%%" not in text and "CREDITS" not in text
    for name in placeholders(template):
        assert f"[{name} value]" in text


def test_a_missing_placeholder_fails_loudly_naming_it():
    values = full_values("explorer")
    del values["action_history"]
    with pytest.raises(PromptError, match="ACTION_HISTORY"):
        render("explorer", **values)


def test_an_unknown_placeholder_fails_loudly_naming_it():
    with pytest.raises(PromptError, match="TRANSITION_HISTORY"):
        render("describer", **full_values("describer"), transition_history="x")


def test_an_unknown_template_fails_loudly():
    with pytest.raises(PromptError, match="no prompt template 'planner'"):
        render("planner")


def test_a_value_that_looks_like_a_placeholder_is_not_substituted_again():
    text = render("verifier", action_types="<TRANSITION_HISTORY>", transition_history="history")
    assert "<TRANSITION_HISTORY>" in text and text.count("history") >= 1


def test_placeholder_names_accept_any_case():
    assert render("reask", PARSE_ERROR="bad") == render("reask", parse_error="bad")


def test_qna_block_asks_the_papers_question_for_every_object():
    text = qna_block(["red cube", "blue cylinder", "green base"])
    assert text.splitlines()[:4] == [
        "Object 1: red cube",
        "-" * 32,
        "What are the closest 0~3 objects from red cube? What are their relations from red cube's perspective?",
        "Answer:",
    ]
    assert "Object 3: green base" in text
    assert text.count("Answer:") == 3


def test_relation_and_object_blocks():
    assert relations_block(RelationVocabulary()) == "[Stacked On, Near]"
    assert objects_block(OBJECTS) == "yellow block, white heart, red round"


def test_action_types_come_from_the_registered_tools():
    text = render(
        "explorer",
        **{**full_values("explorer"), "action_types": DEFAULT_TOOLS.action_types_block()},
    )
    assert "`move(obj_a, RELATION, obj_b)`" in text and "`arrange(obj_a)`" in text
    assert action_sequence_example(DEFAULT_TOOLS).splitlines() == [
        "move(obj_a, RELATION, obj_b)",
        "move(obj_a, GRID_ID)",
        "arrange(obj_a)",
        "...",
    ]


def test_scene_graph_history_lists_retrieved_graphs_with_their_distance():
    text = scene_graph_history_block([(G1, 1.0), (G0, 2.5)])
    assert text.index("Scene Graph 1 (edit distance 1)") < text.index("Scene Graph 2 (edit distance 2.5)")
    assert "<yellow block, Stacked On, red round>" in text
    assert "None" in scene_graph_history_block([])


def test_action_history_numbers_the_steps():
    text = action_history_block([SKILLS, ()])
    assert text == "Step 1:\nmove(yellow block, Stacked On, red round)\nStep 2:\n(no actions)"
    assert action_history_block([]) == "None"


def test_transition_history_alternates_graphs_and_actions():
    text = transition_history_block([Transition(G0, SKILLS, G1, "ok"), Transition(G1, SKILLS, G1, "nothing changed")])
    labels = re.findall(r"(Scene Graph \d|Action \d)", text)
    assert labels == ["Scene Graph 1", "Action 1", "Scene Graph 2", "Action 2", "Scene Graph 3"]
    assert "Outcome: nothing changed" in text


def test_transition_history_shows_a_scene_that_changed_between_steps():
    text = transition_history_block([Transition(G0, SKILLS, G1), Transition(G0, SKILLS, G1)])
    assert re.findall(r"Scene Graph \d", text) == [f"Scene Graph {i}" for i in range(1, 5)]


def test_feedback_block_quotes_the_rejected_plan_and_the_reason():
    verdict = Verdict(False, "red round is unstable", "move white heart first", declutter=True)
    text = feedback_block([Feedback(Proposal(G1, SKILLS), verdict)])
    assert "move(yellow block, Stacked On, red round)" in text
    assert "Reason: red round is unstable" in text and "Suggestion: move white heart first" in text
    assert "declutter" in text


def test_transition_history_reads_the_memorys_transitions_too():
    from ive.scene.memory import Memory

    memory = Memory()
    memory.add_transition(G0, ("move(yellow block, Stacked On, red round)",), G1, {"ok": False, "reason": "toppled"})
    text = transition_history_block(memory.transitions(last=5))
    assert "-> Action 1:\nmove(yellow block, Stacked On, red round)" in text
    assert "Outcome: ok: False; reason: toppled" in text


def test_scene_graph_history_reads_the_memorys_retrieval_too():
    from ive.scene.memory import Memory

    memory = Memory()
    memory.add(G1)
    text = scene_graph_history_block(memory.retrieve(G0, tau=10))
    assert text.startswith("Scene Graph 1 (edit distance ") and G1.to_text() in text
