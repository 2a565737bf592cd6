"""GBNF grammars for constrained decoding of the three modules' replies (llama.cpp, vLLM).

A grammar is built from the scene's object names, the allowed relations and the skill forms, so a
constrained model can only write the tags, names and skills the parsers accept. The paper's free
scratch pad is hard to constrain: it becomes a few bounded lines of free text. This module knows
the reply formats of the paper's prompts, but nothing of the agent's parsers or of any backend.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from ive.scene.graph import DEFAULT_RELATIONS
from ive.tools.relation import RELATIONS
from ive.tools.skills import CellParam, ChoiceParam, NumberParam, ObjectParam
from ive.world import Workspace

OBJECT = "object"
"""A skill argument slot that takes an object name; later object slots differ from the first."""

NUMBER = "number"
"""A skill argument slot that takes a number (``90``, ``-12.5``)."""

PLACEMENT_RELATIONS = RELATIONS
"""The paper's relations for ``move(obj_a, RELATION, obj_b)`` (Appendix, Action Types): the relation tool's."""

GRID_CELLS = Workspace.cells()
"""The paper's grid cells A1..E10 for ``move(obj_a, GRID_ID)``."""


@dataclass(frozen=True)
class SkillForm:
    """One skill's surface syntax, ``name(arg, arg, ...)``.

    Each argument is `OBJECT`, `NUMBER`, or a tuple of the literal words allowed there (relations,
    cells).
    ``move(obj_a, RELATION, obj_b)`` is ``SkillForm("move", (OBJECT, PLACEMENT_RELATIONS, OBJECT))``.
    """

    name: str
    args: tuple[str | tuple[str, ...], ...]

    def __post_init__(self) -> None:
        for arg in self.args:
            if arg not in (OBJECT, NUMBER) and not (isinstance(arg, tuple) and arg):
                raise ValueError(
                    f"skill {self.name!r}: an argument is OBJECT, NUMBER or a non-empty tuple of words, not {arg!r}"
                )


PAPER_SKILL_FORMS = (
    SkillForm("move", (OBJECT, PLACEMENT_RELATIONS, OBJECT)),
    SkillForm("move", (OBJECT, GRID_CELLS)),
    SkillForm("arrange", (OBJECT,)),
)
"""The paper's three skill forms; `ive.tools`' registry supersedes this when given."""


# --- GBNF building blocks -------------------------------------------------------------------------


def gbnf_literal(text: str) -> str:
    """`text` as a GBNF string literal."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\r", "\\r")
    return f'"{escaped}"'


def _alternatives(words: Iterable[str]) -> str:
    unique = list(dict.fromkeys(words))
    if not unique:
        raise ValueError("a grammar rule needs at least one alternative")
    return " | ".join(gbnf_literal(word) for word in unique)


def _rule_id(index: int) -> str:
    return f"obj{index}"


class _Rules:
    """An ordered set of GBNF rules; ``text()`` is the grammar."""

    def __init__(self) -> None:
        self._rules: dict[str, str] = {"root": ""}  # root first, its body set last

    def root(self, body: str) -> None:
        self._rules["root"] = body

    def add(self, name: str, body: str) -> str:
        if self._rules.get(name, body) != body:
            raise ValueError(f"grammar rule {name!r} defined twice differently")
        self._rules[name] = body
        return name

    def text(self) -> str:
        if not self._rules["root"]:
            raise ValueError("a grammar needs a root rule")
        return "\n".join(f"{name} ::= {body}" for name, body in self._rules.items()) + "\n"


def _objects_rules(rules: _Rules, objects: Sequence[str]) -> None:
    """``object`` (any name) and ``object-not-K`` (any name but the K-th) rules."""
    if not objects:
        raise ValueError("a grammar needs at least one object name")
    if len({o.lower() for o in objects}) != len(objects):
        raise ValueError(f"object names repeat: {list(objects)}")
    rules.add("object", _alternatives(objects))
    for index, name in enumerate(objects):
        others = [other for other in objects if other != name]
        if others:
            rules.add(f"object-not-{_rule_id(index)}", _alternatives(others))


def _free_lines_rule(rules: _Rules, name: str, max_lines: int, max_chars: int) -> str:
    """0..max_lines lines of free text, each 1..max_chars characters, none starting a tag."""
    rules.add("free-line", f'[^<\\n]{{1,{max_chars}}} "\\n"')
    return rules.add(name, f"free-line{{0,{max_lines}}}")


def _relations_rules(rules: _Rules, objects: Sequence[str], relations: Sequence[str], max_relations: int) -> None:
    """``relations-line``: ``Relations:`` then 0..max_relations ``<a, R, b>`` triples with a != b."""
    rules.add("relation", _alternatives(relations))
    if len(objects) < 2 or max_relations == 0:
        rules.add("relations-line", '"Relations:"')
        return
    triples = [
        f'"<" {gbnf_literal(name)} ", " relation ", " object-not-{_rule_id(index)} ">"'
        for index, name in enumerate(objects)
    ]
    rules.add("triple", " | ".join(f"( {t} )" for t in triples))
    more = f'( ", " triple ){{0,{max_relations - 1}}}' if max_relations > 1 else ""
    rules.add("relations-line", f'"Relations:" ( " " triple {more} )?'.replace("  ", " "))


def _graph_block_rules(
    rules: _Rules,
    tag: str,
    objects: Sequence[str],
    relations: Sequence[str],
    max_relations: int | None,
    all_nodes: bool,
) -> str:
    _objects_rules(rules, objects)
    count = len(objects)
    limit = count * (count - 1) // 2 if max_relations is None else max_relations
    _relations_rules(rules, objects, relations, limit)
    if all_nodes:
        rules.add("nodes-line", gbnf_literal("Nodes: " + ", ".join(objects)))
    else:
        rules.add("nodes-line", f'"Nodes: " object ( ", " object ){{0,{count - 1}}}')
    return rules.add(
        f"{tag.replace('_', '-')}-block",
        f'"<start_{tag}>\\n" nodes-line "\\n" relations-line "\\n<end_{tag}>"',
    )


def _scratch_pad_rule(rules: _Rules, reasoning_lines: int, max_chars: int) -> str:
    if reasoning_lines <= 0:
        return ""
    _free_lines_rule(rules, "reasoning", reasoning_lines, max_chars)
    rules.add("scratch-pad", '"<start_scratch_pad>\\n" reasoning "<end_scratch_pad>\\n"')
    return "scratch-pad "


# --- skills ---------------------------------------------------------------------------------------


def skill_forms_of(tools: object) -> tuple[SkillForm, ...]:
    """The skill forms of `tools`: None for the paper's, `SkillForm`s as given, or read from a registry.

    A registry is `ive.tools.ToolRegistry` (or any iterable of its `ToolSpec`): each spec's verb and
    parameters become a form (object, choice, cell and number parameters). Specs of another kind
    are read through ``name`` and ``args`` attributes (each `OBJECT`, `NUMBER` or words).
    """
    if tools is None:
        return PAPER_SKILL_FORMS
    forms = tuple(_skill_form(spec) for spec in tools)  # type: ignore[attr-defined]
    if not forms:
        raise ValueError("no skill forms: register at least one tool")
    return forms


def _skill_form(spec: object) -> SkillForm:
    if isinstance(spec, SkillForm):
        return spec
    verb, params = getattr(spec, "verb", None), getattr(spec, "params", None)
    if isinstance(verb, str) and params is not None:
        return SkillForm(verb, tuple(_slot_of(param) for param in params))
    name, args = getattr(spec, "name", None), getattr(spec, "args", None)
    if isinstance(name, str) and args is not None:
        return SkillForm(name, tuple(a if a in (OBJECT, NUMBER) else tuple(a) for a in args))
    raise TypeError(f"cannot read a skill form from {spec!r}: expected a ToolSpec, a SkillForm, or name and args")


def _slot_of(param: object) -> str | tuple[str, ...]:
    """The grammar slot of one `ive.tools` parameter."""
    if isinstance(param, ObjectParam):
        return OBJECT
    if isinstance(param, ChoiceParam):
        return tuple(param.choices)
    if isinstance(param, CellParam):
        return GRID_CELLS
    if isinstance(param, NumberParam):
        return NUMBER
    raise TypeError(f"no grammar for skill parameter {param!r}")


def _skill_rules(rules: _Rules, forms: Sequence[SkillForm], objects: Sequence[str]) -> str:
    """``skill``: any form over any object, later object arguments distinct from the first."""
    alternatives = []
    for form_index, form in enumerate(forms):
        word_rules = []
        for arg_index, arg in enumerate(form.args):
            if arg == NUMBER:
                word_rules.append(rules.add("number", '"-"? [0-9]{1,4} ( "." [0-9]{1,3} )?'))
            elif arg != OBJECT:
                word_rules.append(rules.add(f"skill{form_index}-arg{arg_index}", _alternatives(arg)))
        first_object = form.args.index(OBJECT) if OBJECT in form.args else None
        subjects = range(len(objects)) if first_object is not None else [0]  # no object: one alternative
        for subject in subjects:
            parts, words = [], iter(word_rules)
            for arg_index, arg in enumerate(form.args):
                if arg != OBJECT:
                    parts.append(next(words))
                elif arg_index == first_object:
                    parts.append(gbnf_literal(objects[subject]))
                elif len(objects) > 1:
                    parts.append(f"object-not-{_rule_id(subject)}")
                else:
                    parts = []  # a second object is impossible with one object in the scene
                    break
            if parts or not form.args:
                args = ' ", " '.join(parts)
                alternatives.append(f'{gbnf_literal(form.name + "(")} {args} ")"'.replace("  ", " "))
    if not alternatives:
        raise ValueError(f"no skill can be written over objects {list(objects)}")
    return rules.add("skill", " | ".join(f"( {a} )" for a in alternatives))


def _action_block_rule(rules: _Rules, max_skills: int) -> str:
    if max_skills < 1:
        raise ValueError(f"max_skills must be >= 1, got {max_skills}")
    more = f'( skill "\\n" ){{0,{max_skills - 1}}} ' if max_skills > 1 else ""
    return rules.add("action-block", f'"<start_action_sequence>\\n" skill "\\n" {more}"<end_action_sequence>"')


def skill_grammar(tools: object, objects: Sequence[str], max_skills: int = 4) -> str:
    """A grammar for an action-sequence block alone: 1..max_skills skill lines over `objects`.

    `tools` is `ive.tools`' registry, an iterable of `SkillForm`, or None for the paper's forms.
    """
    rules = _Rules()
    rules.root("action-block")
    _action_block_rule(rules, max_skills)
    _objects_rules(rules, objects)
    _skill_rules(rules, skill_forms_of(tools), objects)
    return rules.text()


# --- the three replies ----------------------------------------------------------------------------


def explorer_grammar(
    objects: Sequence[str],
    relations: Sequence[str] = DEFAULT_RELATIONS.names,
    tools: object = None,
    max_skills: int = 4,
    reasoning_lines: int = 3,
    max_line_chars: int = 200,
    max_relations: int | None = None,
) -> str:
    """The Explorer's reply (paper, Appendix, Explorer output format), as GBNF:

    an optional scratch pad of at most `reasoning_lines` free lines, ``Predict (Desired) Future
    Scene Graph:``, a ``<start_desired_scene_graph>`` block listing exactly `objects` and
    0..`max_relations` (default all pairs) triples over them and `relations`, ``Next Action
    Sequence:``, and a ``<start_action_sequence>`` block of 1..`max_skills` skills from `tools`.
    """
    rules = _Rules()
    scratch = _scratch_pad_rule(rules, reasoning_lines, max_line_chars)
    _graph_block_rules(rules, "desired_scene_graph", objects, relations, max_relations, all_nodes=True)
    _skill_rules(rules, skill_forms_of(tools), objects)
    _action_block_rule(rules, max_skills)
    rules.root(
        f'{scratch}"Predict (Desired) Future Scene Graph:\\n" desired-scene-graph-block '
        '"\\nNext Action Sequence:\\n" action-block'
    )
    return rules.text()


def describer_grammar(
    objects: Sequence[str],
    relations: Sequence[str] = DEFAULT_RELATIONS.names,
    reasoning_lines: int = 3,
    max_line_chars: int = 200,
    max_relations: int | None = None,
) -> str:
    """The Scene Describer's final block, as GBNF: a few free lines, then ``<start_graph>`` with
    1..len(`objects`) nodes from `objects` (an object may be hidden) and triples over them."""
    rules = _Rules()
    lines = ""
    if reasoning_lines > 0:
        _free_lines_rule(rules, "reasoning", reasoning_lines, max_line_chars)
        lines = "reasoning "
    _graph_block_rules(rules, "graph", objects, relations, max_relations, all_nodes=False)
    rules.root(f"{lines}graph-block")
    return rules.text()


def verifier_grammar(reasoning_lines: int = 4, reason_lines: int = 3, max_line_chars: int = 200) -> str:
    """The Verifier's reply, as GBNF: an optional scratch pad, ``<start_decision>`` YES or NO
    ``<end_decision>``, then ``<start_reason>`` with 0..`reason_lines` lines ``<end_reason>``."""
    rules = _Rules()
    scratch = _scratch_pad_rule(rules, reasoning_lines, max_line_chars)
    if reason_lines > 0:
        _free_lines_rule(rules, "reason-lines", reason_lines, max_line_chars)
    reason = "reason-lines " if reason_lines > 0 else ""
    rules.add("decision-block", '"<start_decision>\\n" ( "YES" | "NO" ) "\\n<end_decision>\\n"')
    rules.add("reason-block", f'"<start_reason>\\n" {reason}"<end_reason>"')
    rules.root(f"{scratch}decision-block reason-block")
    return rules.text()
