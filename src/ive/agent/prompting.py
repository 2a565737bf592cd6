"""Load the prompt templates in `prompts/` and fill their placeholders with text blocks.

The templates are the paper's prompts as text files (a researcher edits them without reading
Python); this module only substitutes ``<UPPER_CASE>`` placeholders and builds the blocks that go
into them from scene graphs, skills and transitions. It knows nothing of models or replies.

Placeholders by template (the paper's appendix "Prompts for IVE"):

- ``describer``: GLOBAL_OBJECTS_HERE, QNA_FOR_OBJECT_RELATION, and ive's ALLOWED_RELATIONS, RELATIONS_EXAMPLE
- ``explorer``: NUM_STEPS_HERE, GLOBAL_OBJECTS_HERE, ACTION_TYPES, CURRENT_SCENE_GRAPH,
  SCENEGRAPH_HISTORY, ACTION_HISTORY, ACTION_SEQUENCE_EXAMPLE, SCENEGRAPH_RELATIONS, and ive's
  ALLOWED_RELATIONS, RELATIONS_EXAMPLE (the paper's Stacked On / Near text for its relations; `allowed_relations`)
- ``verifier``: ACTION_TYPES, TRANSITION_HISTORY
- ive's own additions: ``explorer_feedback`` (VERIFIER_FEEDBACK), ``verifier_plan``
  (CURRENT_SCENE_GRAPH, DESIRED_SCENE_GRAPH, ACTION_SEQUENCE), ``reask`` (PARSE_ERROR), and for a
  text-only model (`ive.agent.scene_text`) ``scene_as_text`` (TABLE, OBJECT_PLACES, OCCUPIED_CELLS,
  PERCEIVED_SCENE_GRAPH) and ``scene_as_text_describer`` (TABLE, OBJECT_PLACES, CLOSE_CM, CLOSE_PAIRS)
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from functools import cache
from importlib import resources

from ive.scene.graph import NEAR, STACKED_ON, RelationVocabulary, SceneGraph
from ive.scene.memory import Retrieved, TransitionRecord
from ive.tools.skills import Skill, ToolRegistry

from .types import Feedback, Transition

PLACEHOLDER = re.compile(r"<([A-Z][A-Z0-9]*(?:_[A-Z0-9]+)*)>")
"""A placeholder is an upper-case name in angle brackets; ``<start_graph>`` and ``<obj_a, ...>`` are not."""

COMMENT_PREFIX = "%%"
"""Template lines starting with this are comments (credits, notes) and are never sent to a model."""

TEMPLATES = (
    "describer",
    "explorer",
    "verifier",
    "explorer_feedback",
    "verifier_plan",
    "reask",
    "scene_as_text",
    "scene_as_text_describer",
)


class PromptError(ValueError):
    """A template that cannot be rendered: unknown template, missing or unknown placeholder values."""


@cache
def load_template(name: str) -> str:
    """The text of template `name` (``"explorer"`` reads ``prompts/explorer.txt``), comments removed."""
    path = resources.files("ive.agent").joinpath("prompts", f"{name}.txt")
    if not path.is_file():
        raise PromptError(f"no prompt template {name!r}; have {list(TEMPLATES)}")
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    return "".join(line for line in lines if not line.startswith(COMMENT_PREFIX))


def placeholders(name: str) -> frozenset[str]:
    """The placeholder names template `name` uses, such as ``{"ACTION_TYPES", "TRANSITION_HISTORY"}``."""
    return frozenset(PLACEHOLDER.findall(load_template(name)))


def render(template_name: str, **values: str) -> str:
    """Template `template_name` with every placeholder replaced by its value.

    Keys are placeholder names in any case (``current_scene_graph=`` fills ``<CURRENT_SCENE_GRAPH>``).
    Substitution is one pass, so a value that itself contains ``<SOMETHING>`` is left as written.

    Raises:
        PromptError: naming the placeholders left unfilled and the values no placeholder takes.
    """
    template = load_template(template_name)
    given = {key.upper(): str(value) for key, value in values.items()}
    wanted = placeholders(template_name)
    missing, unknown = sorted(wanted - given.keys()), sorted(given.keys() - wanted)
    if missing or unknown:
        raise PromptError(
            f"cannot render {template_name!r}: missing values for {missing}, unknown placeholders {unknown}; "
            f"it takes {sorted(wanted)}"
        )
    return PLACEHOLDER.sub(lambda match: given[match.group(1)], template)


# --- blocks ----------------------------------------------------------------------------------------

NONE_YET = "None"


def objects_block(objects: Iterable[str]) -> str:
    """The Global Object Names: ``yellow block, white heart, blue ring``."""
    return ", ".join(objects)


def qna_block(objects: Iterable[str]) -> str:
    """The describer's QnA section for `objects`, with the answers left for the model (paper's example)."""
    rule = "-" * 32
    parts = []
    for number, name in enumerate(objects, start=1):
        parts += [
            f"Object {number}: {name}",
            rule,
            f"What are the closest 0~3 objects from {name}? What are their relations from {name}'s perspective?",
            "Answer:",
            rule,
        ]
    return "\n".join(parts)


RELATION_DEFINITIONS: dict[str, str] = {
    STACKED_ON: (
        "Object A is physically resting on Object B. This requires clear direct contact-Object A is visibly "
        "supported by Object B from below."
    ),
    NEAR: (
        "Object A is positioned close to Object B without being stacked. Use this only when the objects are almost "
        "touching."
    ),
    "Edge Contact": (
        "Object A lies flat beside Object B with one of its straight edges against one of Object B's, touching "
        "along most of the shorter edge (tangram pieces fitted together). Pieces merely close have no relation."
    ),
}
"""What each relation means, as the prompts define it to a model: the paper's words for Stacked On and Near, ive's
for the tangram's Edge Contact (`ive.perception.TANGRAM_MODEL_RELATIONS`); add one for a vocabulary of your own."""

PAPER_RELATIONS_EXAMPLE = "<obj_a, Near, obj_b>, <obj_b, Near obj_c>, <obj_d, Stacked On, obj_c>, ..."
"""The paper's example relations line, as it wrote it."""


def allowed_relations(relations: RelationVocabulary) -> str:
    """The prompts' "Allowed Relations" list: each relation of `relations` with its definition
    (`RELATION_DEFINITIONS`); for the paper's two, the paper's two lines."""
    return "\n".join(
        f"    - **{name}**: {RELATION_DEFINITIONS.get(name, 'a relation of this task.')}" for name in relations.names
    )


def relations_example(relations: RelationVocabulary) -> str:
    """The example relations line of the output formats: the paper's, or the same shape over `relations`."""
    if tuple(relations.names) == (STACKED_ON, NEAR):
        return PAPER_RELATIONS_EXAMPLE
    side = next((name for name in relations.names if name != STACKED_ON), relations.names[0])
    stack = STACKED_ON if STACKED_ON in relations.names else side
    return f"<obj_a, {side}, obj_b>, <obj_b, {side}, obj_c>, <obj_d, {stack}, obj_c>, ..."


def relations_block(relations: RelationVocabulary) -> str:
    """The scene graphs' relations as the explorer prompt lists them: ``[Stacked On, Near]``."""
    return f"[{', '.join(relations.names)}]"


def graph_block(graph: SceneGraph | None) -> str:
    """A scene graph in the paper's ``Nodes: ... / Relations: ...`` format (``None`` for no graph)."""
    return NONE_YET if graph is None else graph.to_text()


def scene_graph_history_block(retrieved: Sequence[tuple[SceneGraph, float] | Retrieved]) -> str:
    """The retrieved past scene graphs, most similar first, each with its edit distance to G_t."""
    if not retrieved:
        return "None (no similar scene graph has been visited yet)."
    pairs = [(item.graph, item.distance) if isinstance(item, Retrieved) else item for item in retrieved]
    parts = []
    for number, (graph, distance) in enumerate(pairs, start=1):
        parts.append(f"Scene Graph {number} (edit distance {distance:g}):\n{graph.to_text()}")
    return "\n\n".join(parts)


def skills_block(skills: Sequence[Skill | str]) -> str:
    """A skill sequence, one canonical skill per line (``(no actions)`` when empty); text is kept as is."""
    return "\n".join(str(skill) for skill in skills) if skills else "(no actions)"


def outcome_text(outcome: str | Mapping[str, object]) -> str:
    """A transition's outcome as one line: the text itself, or ``key: value`` pairs of a mapping."""
    if isinstance(outcome, str):
        return outcome
    return "; ".join(f"{key}: {value}" for key, value in outcome.items())


def action_history_block(history: Sequence[Sequence[Skill | str]]) -> str:
    """The skill sequences executed at previous steps, oldest first."""
    if not history:
        return NONE_YET
    return "\n".join(f"Step {number}:\n{skills_block(skills)}" for number, skills in enumerate(history, start=1))


def action_sequence_example(tools: ToolRegistry) -> str:
    """The example inside ``<start_action_sequence>``: each registered call form, then ``...``."""
    return "\n".join([*(spec.signature for spec in tools), "..."])


def transition_history_block(transitions: Sequence[Transition | TransitionRecord]) -> str:
    """The paper's Scene Graph_1 -> Action_1 -> Scene Graph_2 -> ... trace, with each step's outcome.

    A transition whose `before` differs from the previous `after` (the describer saw the scene
    differently) starts with its own scene graph, so no state is silently merged.
    """
    if not transitions:
        return "None (no action has been executed yet)."
    lines: list[str] = []
    graphs = 0
    previous: SceneGraph | None = None
    for number, transition in enumerate(transitions, start=1):
        if transition.before != previous:
            graphs += 1
            lines.append(f"Scene Graph {graphs}:\n{transition.before.to_text()}")
        lines.append(f"-> Action {number}:\n{skills_block(transition.skills)}")
        if transition.outcome:
            lines.append(f"Outcome: {outcome_text(transition.outcome)}")
        graphs += 1
        lines.append(f"-> Scene Graph {graphs}:\n{transition.after.to_text()}")
        previous = transition.after
    return "\n".join(lines)


def feedback_block(feedback: Sequence[Feedback]) -> str:
    """The rejected plans of this step with the verifier's reasons, oldest first."""
    parts = []
    for number, item in enumerate(feedback, start=1):
        verdict = item.verdict
        reason = verdict.reason or "(none given)"
        lines = [f"Rejected plan {number}:", skills_block(item.proposal.skills), f"Reason: {reason}"]
        if verdict.suggestion:
            lines.append(f"Suggestion: {verdict.suggestion}")
        if verdict.declutter:
            lines.append("The verifier recommends a temporary shift to decluttering the workspace.")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)
