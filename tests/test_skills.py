"""The skill language: models' action sequences become typed skills or recorded errors."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ive.scene import SceneGraph
from ive.tools import (
    DEFAULT_TOOLS,
    RELATIONS,
    NumberParam,
    ObjectParam,
    Skill,
    SkillErrorKind,
    ToolRegistry,
    ToolSpec,
    format_skills,
    parse_skills,
)
from ive.world import Workspace

OBJECTS = ("yellow block", "red round", "red cross", "white cup", "blue ball")


def one(text: str) -> Skill:
    parsed = parse_skills(text, OBJECTS)
    assert not parsed.errors, parsed.errors
    assert len(parsed.skills) == 1, parsed.skills
    return parsed.skills[0]


def error_kind(text: str) -> SkillErrorKind:
    parsed = parse_skills(text, OBJECTS)
    assert not parsed.skills, parsed.skills
    assert len(parsed.errors) == 1, parsed.errors
    return parsed.errors[0].kind


# --- the three forms --------------------------------------------------------------------------


def test_the_papers_three_forms_are_typed_skills():
    assert one("move(yellow block, Stacked On, red round)") == Skill(
        "relation", "yellow block", ("Stacked On", "red round")
    )
    assert one("move(yellow block, B8)") == Skill("grid", "yellow block", ("B8",))
    assert one("arrange(yellow block)") == Skill("arrange", "yellow block")


def test_canonical_text_is_the_papers_call_syntax():
    assert str(DEFAULT_TOOLS.skill("relation", "yellow block", "Stacked On", "red round")) == (
        "move(yellow block, Stacked On, red round)"
    )
    assert str(DEFAULT_TOOLS.skill("grid", "yellow block", "B8")) == "move(yellow block, B8)"
    assert str(DEFAULT_TOOLS.skill("arrange", "yellow block")) == "arrange(yellow block)"


def test_a_skills_text_is_its_own_whatever_registry_was_built_last():
    """The text comes from the skill's own tool (its vocabulary), not from a registry built elsewhere."""
    move = DEFAULT_TOOLS.skill("grid", "yellow block", "B8")
    ToolRegistry([ToolSpec("grid", "put", (ObjectParam("obj_a"),))])  # another vocabulary reuses the name
    assert str(move) == "move(yellow block, B8)"
    assert str(Skill("grid", "yellow block", ("B8",))) == "grid(yellow block, B8)"  # no spec: its tool's name
    assert Skill("grid", "yellow block", ("B8",)) == move  # the same call, however it was made
    with pytest.raises(ValueError, match="takes 1 argument"):
        DEFAULT_TOOLS.skill("grid", "yellow block", "B8", "C9")


def test_target_is_the_reference_object_of_a_relation_skill():
    behind = DEFAULT_TOOLS.skill("relation", "yellow block", "Behind", "red round")
    assert behind.target == "red round"
    assert DEFAULT_TOOLS.skill("grid", "yellow block", "B8").target is None
    assert DEFAULT_TOOLS.skill("arrange", "yellow block").target is None
    assert behind.objects == ("yellow block", "red round")
    assert one("move(yellow block, Behind, red round)").target == "red round"  # parsed skills know it too


# --- as models actually write them -------------------------------------------------------------

A_MODEL_ANSWER = """<start_action_sequence>
move(red cross, To The Left Of, white cup)
move(yellow block, Stacked On, red round)
arrange(blue ball)
<end_action_sequence>"""

NUMBERED_AND_DECORATED = """Here is my plan:
1. `move(red_cross, To_The_Left_Of, white_cup)`
2) **move(Yellow Block, STACKED ON, Red Round)** -- this makes a two-level stack
- arrange( "blue ball" )   # clear the area first
* move('white cup', b3)
Step 5: move(yellow block , in front of , red cross)
That should produce the desired scene graph."""


def test_a_model_answer_in_the_papers_wrapper():
    parsed = parse_skills(A_MODEL_ANSWER, OBJECTS)
    assert parsed.ok
    assert [str(s) for s in parsed.skills] == [
        "move(red cross, To The Left Of, white cup)",
        "move(yellow block, Stacked On, red round)",
        "arrange(blue ball)",
    ]


def test_numbering_bullets_quotes_underscores_case_and_commentary_are_tolerated():
    parsed = parse_skills(NUMBERED_AND_DECORATED, OBJECTS)
    assert parsed.ok, parsed.errors
    assert [str(s) for s in parsed.skills] == [
        "move(red cross, To The Left Of, white cup)",
        "move(yellow block, Stacked On, red round)",
        "arrange(blue ball)",
        "move(white cup, B3)",
        "move(yellow block, In Front Of, red cross)",
    ]


GPT_STYLE = """<start_scratch_pad>
The red cross is isolated; stacking it on the white cup (move it first) gives a new graph.
I must not move (or touch) the blue ball.
<end_scratch_pad>
<start_action_sequence>
1. move(red_cross, Stacked_On, white_cup)
2. move(yellow_block, To_The_Right_Of, blue_ball)
<end_action_sequence>"""

LLAMA_STYLE = """**Action sequence:**

1. **`move(Red Cross, In Front Of, Yellow Block)`** \u2013 puts the cross beside the block
2. **`arrange(White Cup)`**

These actions should create a novel configuration."""

ONE_LINE_STYLE = (
    'Actions: move("red cross", "Behind", "blue ball"); move(\'white cup\', \'C4\') -> arrange(yellow block)'
)

JSON_STYLE = """```json
{"actions": ["move(red cross, A1)", "move(white cup, Stacked On, red cross)"]}
```"""


@pytest.mark.parametrize(
    ("answer", "expected"),
    [
        (GPT_STYLE, ["move(red cross, Stacked On, white cup)", "move(yellow block, To The Right Of, blue ball)"]),
        (LLAMA_STYLE, ["move(red cross, In Front Of, yellow block)", "arrange(white cup)"]),
        (ONE_LINE_STYLE, ["move(red cross, Behind, blue ball)", "move(white cup, C4)", "arrange(yellow block)"]),
        (JSON_STYLE, ["move(red cross, A1)", "move(white cup, Stacked On, red cross)"]),
    ],
    ids=["gpt-wrapper", "llama-markdown", "one-line", "json"],
)
def test_whole_answers_as_different_models_write_them(answer, expected):
    parsed = parse_skills(answer, OBJECTS)
    assert parsed.ok, parsed.errors
    assert [str(s) for s in parsed.skills] == expected


@pytest.mark.parametrize(
    "line",
    [
        "move(yellow block, Stacked On, red round)",
        "  move (yellow block ,Stacked On,red round)  ",
        "MOVE(YELLOW BLOCK, STACKED ON, RED ROUND)",
        "move(yellow_block, stacked_on, red_round)",
        "move(`yellow block`, `Stacked On`, `red round`)",
        "`move(yellow block, Stacked On, red round)`",
        "move(\u201cyellow block\u201d, \u201cStacked On\u201d, \u201cred round\u201d)",
        "move(the yellow block, Stacked On, the red round)",
        "move(yellow-block, Stacked-On, red-round)",
        "move(obj_a=yellow block, RELATION=Stacked On, obj_b=red round)",
        "3. move(yellow block, Stacked On, red round) to build a tower",
        "First, move(yellow block, Stacked On, red round).",
        "move(yellow block, on top of, red round)",
        "move(yellow block, STACKED_ON, red round)",
    ],
)
def test_one_relation_skill_however_written(line):
    assert one(line) == Skill("relation", "yellow block", ("Stacked On", "red round"))


@pytest.mark.parametrize(
    ("written", "relation"),
    [
        ("IN_FRONT_OF", "In Front Of"),
        ("in front", "In Front Of"),
        ("behind", "Behind"),
        ("TO_LEFT_OF", "To The Left Of"),
        ("to the left of", "To The Left Of"),
        ("left of", "To The Left Of"),
        ("TO_RIGHT_OF", "To The Right Of"),
        ("To The Right Of", "To The Right Of"),
    ],
)
def test_relation_spellings_of_the_paper_and_of_models(written, relation):
    assert one(f"move(red cross, {written}, white cup)").args == (relation, "white cup")


@pytest.mark.parametrize(
    ("written", "cell"),
    [("B8", "B8"), ("b8", "B8"), ("E10", "E10"), ("'A1'", "A1"), ("cell C 4", "C4"), ("grid_D05", "D5")],
)
def test_grid_cells_however_written(written, cell):
    assert one(f"move(blue ball, {written})") == Skill("grid", "blue ball", (cell,))


def test_several_calls_on_one_line():
    parsed = parse_skills("move(red cross, A1); arrange(white cup), then move(blue ball, E10)", OBJECTS)
    assert parsed.ok
    assert [s.tool for s in parsed.skills] == ["grid", "arrange", "grid"]


def test_prose_lines_and_tags_are_ignored():
    text = """<start_scratch_pad>
I will move the cup to make space (carefully).
Note: stacking is risky.
```
<end_scratch_pad>
---
"""
    assert parse_skills(text, OBJECTS) == parse_skills("", OBJECTS)
    assert parse_skills(text, OBJECTS).skills == ()


def test_a_code_fenced_sequence():
    text = "```\nmove(red cross, B2)\narrange(white cup)\n```"
    assert [str(s) for s in parse_skills(text, OBJECTS).skills] == ["move(red cross, B2)", "arrange(white cup)"]


# --- malformed lines become recorded errors ------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "kind"),
    [
        ("move(purple cube, Stacked On, red round)", SkillErrorKind.UNKNOWN_OBJECT),
        ("move(yellow block, Stacked On, green plate)", SkillErrorKind.UNKNOWN_OBJECT),
        ("arrange(pan)", SkillErrorKind.UNKNOWN_OBJECT),
        ("move(yellow block, Next To, red round)", SkillErrorKind.UNKNOWN_RELATION),
        ("move(yellow block, Inside, red round)", SkillErrorKind.UNKNOWN_RELATION),
        ("move(yellow block, F3)", SkillErrorKind.BAD_CELL),
        ("move(yellow block, A11)", SkillErrorKind.BAD_CELL),
        ("move(yellow block, A0)", SkillErrorKind.BAD_CELL),
        ("move(yellow block, red round)", SkillErrorKind.BAD_CELL),
        ("move(yellow block)", SkillErrorKind.WRONG_ARITY),
        ("move()", SkillErrorKind.WRONG_ARITY),
        ("move(yellow block, Stacked On, red round, B3)", SkillErrorKind.WRONG_ARITY),
        ("arrange(yellow block, B3)", SkillErrorKind.WRONG_ARITY),
        ("move(yellow block, Stacked On, yellow block)", SkillErrorKind.SELF_REFERENCE),
        ("move(red_cross, behind, Red Cross)", SkillErrorKind.SELF_REFERENCE),
        ("push(yellow block, red round)", SkillErrorKind.UNKNOWN_TOOL),
        ("rotate(yellow block, 90)", SkillErrorKind.UNKNOWN_TOOL),
        ("move(yellow block, Stacked On, red round", SkillErrorKind.MALFORMED),
        ("arrange()", SkillErrorKind.WRONG_ARITY),
        ("move(red cros, B3)", SkillErrorKind.UNKNOWN_OBJECT),
        ("move(yellow block, Behind, )", SkillErrorKind.UNKNOWN_OBJECT),
        ("move(yellow block, , red round)", SkillErrorKind.UNKNOWN_RELATION),
        ("move(yellow block, B3, red round)", SkillErrorKind.UNKNOWN_RELATION),
        ("move(yellow block, 3B)", SkillErrorKind.BAD_CELL),
        ("- move(Yellow_Block, STACKED_ON, yellow block) # tower", SkillErrorKind.SELF_REFERENCE),
        ("Step 2: pick(yellow block)", SkillErrorKind.UNKNOWN_TOOL),
    ],
)
def test_a_line_that_looks_like_a_call_but_fails_is_a_specific_error(line, kind):
    assert error_kind(line) == kind


def test_error_messages_say_what_was_expected_and_quote_what_came():
    parsed = parse_skills("1. move(yellow block, Next To, red round)", OBJECTS)
    (error,) = parsed.errors
    assert error.line_no == 1
    assert "'Next To'" in error.message and "Stacked On" in error.message
    assert error.text == "1. move(yellow block, Next To, red round)"
    (error,) = parse_skills("\n\nmove(yellow block, Q7)", OBJECTS).errors
    assert error.line_no == 3 and "'Q7'" in error.message and "A1..E10" in error.message


def test_error_messages_say_what_was_probably_meant():
    (typo,) = parse_skills("move(red cros, B3)", OBJECTS).errors
    assert "did you mean 'red cross'?" in typo.message
    (object_as_cell,) = parse_skills("move(yellow block, red round)", OBJECTS).errors
    assert object_as_cell.kind == SkillErrorKind.BAD_CELL and "move(obj_a, RELATION, obj_b)" in object_as_cell.message
    (itself,) = parse_skills("move(yellow block, Stacked On, Yellow_Block)", OBJECTS).errors
    assert "itself" in itself.message and "'yellow block'" in itself.message
    (arity,) = parse_skills("arrange(yellow block, B3)", OBJECTS).errors
    assert "arrange(obj_a)" in arity.message and "2 arguments" in arity.message


@pytest.mark.parametrize(
    "prose",
    [
        "I will move (gently) the cup out of the way.",
        "Move the yellow block onto the red round.",
        "The blue ball should be arranged last.",
        "Stacking (as before) failed.",
    ],
)
def test_prose_that_mentions_actions_is_not_a_call(prose):
    parsed = parse_skills(prose, OBJECTS)
    assert parsed.skills == () and parsed.errors == ()


@given(st.text(max_size=200))
def test_any_text_parses_to_skills_and_errors_without_raising(text):
    parsed = parse_skills(text, OBJECTS)
    lines = len(text.splitlines())
    assert all(1 <= e.line_no <= lines and e.message for e in parsed.errors)
    assert all(s.obj in OBJECTS for s in parsed.skills)


def test_errors_do_not_stop_the_rest_of_the_sequence():
    text = """<start_action_sequence>
move(yellow block, Stacked On, red round)
move(yellow block, Ontop, blue ball)
move(golden key, B3)
arrange(white cup)
<end_action_sequence>"""
    parsed = parse_skills(text, OBJECTS)
    assert [str(s) for s in parsed.skills] == ["move(yellow block, Stacked On, red round)", "arrange(white cup)"]
    assert [(e.line_no, e.kind) for e in parsed.errors] == [
        (3, SkillErrorKind.UNKNOWN_RELATION),
        (4, SkillErrorKind.UNKNOWN_OBJECT),
    ]


def test_object_names_resolve_to_the_scenes_canonical_spelling():
    parsed = parse_skills("move(Red_Cross, a1)", ["Red Cross", "pan"])
    assert parsed.skills == (Skill("grid", "Red Cross", ("A1",)),)


# --- round trip ---------------------------------------------------------------------------------

_objects = st.sampled_from(OBJECTS)
_relation_skills = st.builds(
    lambda a, r, b: DEFAULT_TOOLS.skill("relation", a, r, b), _objects, st.sampled_from(RELATIONS), _objects
).filter(lambda s: s.obj != s.target)
_grid_skills = st.builds(lambda a, c: DEFAULT_TOOLS.skill("grid", a, c), _objects, st.sampled_from(Workspace.cells()))
_arrange_skills = st.builds(lambda a: DEFAULT_TOOLS.skill("arrange", a), _objects)


@given(st.lists(st.one_of(_relation_skills, _grid_skills, _arrange_skills), max_size=8))
def test_parse_of_format_is_identity(skills):
    parsed = parse_skills(format_skills(skills), OBJECTS)
    assert parsed.ok
    assert list(parsed.skills) == skills


_words = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ", min_size=1, max_size=8)
_names = st.lists(st.lists(_words, min_size=1, max_size=3).map(" ".join), min_size=2, max_size=6).filter(
    lambda names: len({" ".join(n.lower().split()) for n in names}) == len(names)
)


@given(_names, st.data())
def test_parse_of_format_is_identity_for_any_scene_names(names, data):
    """Object names as a scene may spell them ("letter T", "the cup", "Stacked"): canonical text reads back."""
    objects = st.sampled_from(names)
    skill = st.one_of(
        st.builds(
            lambda a, r, b: DEFAULT_TOOLS.skill("relation", a, r, b), objects, st.sampled_from(RELATIONS), objects
        ).filter(lambda s: s.obj != s.target),
        st.builds(lambda a, c: DEFAULT_TOOLS.skill("grid", a, c), objects, st.sampled_from(Workspace.cells())),
        st.builds(lambda a: DEFAULT_TOOLS.skill("arrange", a), objects),
    )
    skills = data.draw(st.lists(skill, max_size=6))
    parsed = parse_skills(format_skills(skills), names)
    assert parsed.ok, parsed.errors
    assert list(parsed.skills) == skills


# --- the action-types block and extension --------------------------------------------------------


def test_action_types_block_lists_the_papers_tools():
    block = DEFAULT_TOOLS.action_types_block()
    assert block.startswith("### Action Types")
    assert "1. `move(obj_a, RELATION, obj_b)`" in block
    assert "e.g., `move(white cup, Stacked On, red plate)`" in block
    assert "Allowed RELATION list: `[In Front Of, Behind, To The Left Of, To The Right Of, Stacked On]`" in block
    assert "2. `move(obj_a, GRID_ID)`" in block
    assert "3. `arrange(obj_a)`" in block
    assert "E10" in block


def test_registering_a_tool_extends_the_prompt_and_the_parser():
    rotate = ToolSpec(
        name="rotate",
        verb="rotate",
        params=(ObjectParam("obj_a"), NumberParam("DEGREES", low=-180, high=180)),
        description=("Rotates an object in place about the vertical axis.",),
        example=("red block", "90"),
    )
    tools = ToolRegistry(DEFAULT_TOOLS.specs)
    tools.register(rotate)

    block = tools.action_types_block()
    assert "4. `rotate(obj_a, DEGREES)`" in block and "e.g., `rotate(red block, 90)`" in block
    assert "Actions are formatted in four ways" in block

    parsed = parse_skills(
        "1. rotate(red_cross, 90 degrees)\nrotate(red cross, 400)\nmove(red cross, B2)", OBJECTS, tools
    )
    assert parsed.skills == (Skill("rotate", "red cross", ("90",)), Skill("grid", "red cross", ("B2",)))
    assert [e.kind for e in parsed.errors] == [SkillErrorKind.BAD_ARGUMENT]
    assert str(parsed.skills[0]) == "rotate(red cross, 90)"
    assert parse_skills(format_skills(parsed.skills), OBJECTS, tools).skills == parsed.skills
    negative = parse_skills(
        "rotate(red cross, -45)\nrotate(red cross, -12.5 degrees)\nrotate(red cross, nan)", OBJECTS, tools
    )
    assert [s.args for s in negative.skills] == [("-45",), ("-12.5",)]  # the sign survives
    assert [e.kind for e in negative.errors] == [SkillErrorKind.BAD_ARGUMENT]
    # the default registry is untouched
    assert error_kind("rotate(red cross, 90)") == SkillErrorKind.UNKNOWN_TOOL


def test_a_tool_name_registers_once():
    tools = ToolRegistry()
    spec = ToolSpec("poke", "poke", (ObjectParam("obj_a"),))
    tools.register(spec)
    with pytest.raises(ValueError, match="already registered"):
        tools.register(spec)


def test_a_tool_must_move_an_object_first():
    with pytest.raises(ValueError, match="first parameter"):
        ToolSpec("spin", "spin", (NumberParam("DEGREES"),))


def test_a_reply_matches_object_names_whatever_their_case_spacing_and_hyphens():
    objects = ("red L-shaped block", "green letter E")
    parsed = parse_skills("move(Red L Shaped Block, Stacked On, green_letter_e)", objects)
    assert parsed.skills == (Skill("relation", "red L-shaped block", ("Stacked On", "green letter E")),)
    graph = SceneGraph.parse("Nodes: red l-shaped block, GREEN LETTER E\nRelations:", objects=objects)
    assert graph.nodes == ("green letter E", "red L-shaped block")
