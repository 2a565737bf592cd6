"""Read the three modules' replies into typed results, as models really write them.

Public and model-free: `parse_describer_reply`, `parse_explorer_reply`, `parse_verifier_reply`
(and `read_graph`, the lenient scene-graph reader beneath them). This module knows nothing of
model backends or of how a reply was obtained; it is text in, typed results out.

What "lenient" means here, for every reply:

- tags in any case and spacing (``<Start_Graph>``, ``< start_graph >``, ``<start\\_graph>``);
  a missing end tag ends the block at the next ``<start_...>``/``<end_...>`` tag or the end of
  the reply (a truncated reply keeps what it has); ``</start_graph>`` and ``</graph>`` also close;
- markdown code fences and prose around the blocks are ignored; when a block appears more than
  once (the model echoed the template, then answered), the last one that can be read wins;
- objects outside the global list, relations outside the vocabulary and malformed skills are
  dropped, each reported as one line in the result's problems.

A reply that cannot be used at all raises `ReplyParseError`, whose message says what was expected
and what came instead, so that it can be appended to a re-ask.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from ive.scene.graph import DEFAULT_RELATIONS, Relation, RelationVocabulary, SceneGraph, SceneGraphError
from ive.tools import DEFAULT_TOOLS, Skill, ToolRegistry, parse_skills

from .types import Proposal, Verdict

log = logging.getLogger(__name__)


class ReplyParseError(ValueError):
    """A model reply with nothing usable in it; the message is written to be sent back to the model."""

    def __init__(self, message: str, reply: str = "") -> None:
        excerpt = _clip(reply)
        super().__init__(f"{message}; the reply began {excerpt!r}" if excerpt else message)
        self.reply = reply


@dataclass(frozen=True)
class GraphReading:
    """A scene graph read from a reply, and what was dropped to read it."""

    graph: SceneGraph
    problems: tuple[str, ...] = ()


# --- tagged blocks ---------------------------------------------------------------------------------

_FENCE = re.compile(r"^\s*```[\w-]*\s*$", re.MULTILINE)
_ANY_TAG = re.compile(r"<\s*/?\s*(?:start|end)[ _]\w*\s*>", re.IGNORECASE)


def _clean(text: str) -> str:
    """Drop code-fence lines and markdown escapes of underscores."""
    return _FENCE.sub("", text).replace("\\_", "_")


def blocks(text: str, name: str) -> list[str]:
    """The contents of every ``<start_NAME> ... <end_NAME>`` block in `text`, in order."""
    text = _clean(text)
    words = r"[ _]".join(re.escape(w) for w in name.split("_"))
    start = re.compile(rf"<\s*start[ _]{words}\s*>", re.IGNORECASE)
    end = re.compile(rf"<\s*(?:end[ _]{words}|/\s*(?:start[ _])?{words})\s*>", re.IGNORECASE)
    found = []
    for match in start.finditer(text):
        rest = text[match.end() :]
        stop = end.search(rest)
        other = _ANY_TAG.search(rest)
        cut = min(m.start() for m in (stop, other) if m is not None) if (stop or other) else len(rest)
        found.append(rest[:cut].strip())
    return found


# --- scene graphs ----------------------------------------------------------------------------------

_NODES = re.compile(r"^[\s\-*#>]*\**\s*nodes?\s*\**\s*:\s*\**(?P<body>.*)$", re.IGNORECASE | re.MULTILINE)
_RELATIONS = re.compile(
    r"^[\s\-*#>]*\**\s*(?:relations?|edges?)\s*\**\s*:\s*\**(?P<body>.*)$", re.IGNORECASE | re.MULTILINE
)
_ANGLE_TRIPLE = re.compile(r"<([^<>]*)>")
_PAREN_TRIPLE = re.compile(r"\(([^()]*,[^()]*)\)")
_QUOTES = "\"'`\u2018\u2019\u201c\u201d*[](){} "
_ELLIPSIS = {"...", "\u2026", "etc", "etc."}


def _key(text: str) -> str:
    text = text.strip().strip(_QUOTES).replace("_", " ").replace("-", " ")
    return " ".join(text.lower().split())


class _GraphReader:
    """Read one ``Nodes: / Relations:`` body over known objects, dropping (and noting) what does not fit."""

    def __init__(self, objects: Iterable[str], relations: RelationVocabulary) -> None:
        self.objects = tuple(objects)
        self.known = {_key(name): name for name in self.objects}
        self.relations = relations
        self.problems: list[str] = []

    def read(self, body: str, keep_nodes: Sequence[str] | None) -> SceneGraph:
        nodes_match, relations_match = _NODES.search(body), _RELATIONS.search(body)
        if nodes_match is None and relations_match is None:
            raise ReplyParseError("expected 'Nodes: ...' and 'Relations: ...' lines in the scene graph", body)
        nodes = self.nodes(nodes_match.group("body")) if nodes_match else []
        edges = self.edges(body[relations_match.start("body") :]) if relations_match else []
        nodes += [end for edge in edges for end in (edge.subject, edge.object)]
        if keep_nodes is not None:
            return SceneGraph(keep_nodes, self.keep(edges, set(keep_nodes)), self.relations)
        if not nodes:
            raise ReplyParseError(f"expected a scene graph over the objects {list(self.objects)}, found none", body)
        return SceneGraph(nodes, edges, self.relations)

    def nodes(self, line: str) -> list[str]:
        names = []
        for part in line.split(","):
            key = _key(part)
            if not key or key in _ELLIPSIS:
                continue
            if key in self.known:
                names.append(self.known[key])
            else:
                self.problems.append(f"dropped node {part.strip()!r}: not one of the objects {list(self.objects)}")
        return names

    def edges(self, text: str) -> list[Relation]:
        fragments = _ANGLE_TRIPLE.findall(text) or _PAREN_TRIPLE.findall(text)
        by_pair: dict[frozenset[str], Relation] = {}
        for fragment in fragments:
            if _key(fragment) in _ELLIPSIS:
                continue
            edge = self.edge(fragment)
            if edge is not None:
                self.add(by_pair, edge)
        return list(by_pair.values())

    def edge(self, fragment: str) -> Relation | None:
        try:
            graph = SceneGraph.parse(f"Relations: <{fragment}>", objects=self.objects, relations=self.relations)
        except SceneGraphError as error:
            self.problems.append(f"dropped relation <{fragment.strip()}>: {error}")
            return None
        return graph.edges[0] if graph.edges else None

    def add(self, by_pair: dict[frozenset[str], Relation], edge: Relation) -> None:
        """One relation per pair: a directed relation beats (implies) a symmetric one, else the first wins."""
        pair = frozenset((edge.subject, edge.object))
        current = by_pair.get(pair)
        symmetric = self.relations.symmetric
        if current is None or (current.relation in symmetric and edge.relation not in symmetric):
            by_pair[pair] = edge
        elif current != edge and not (edge.relation in symmetric and current.relation not in symmetric):
            self.problems.append(f"dropped relation {edge}: the pair already has {current}")

    def keep(self, edges: list[Relation], nodes: set[str]) -> list[Relation]:
        kept = []
        for edge in edges:
            if {edge.subject, edge.object} <= nodes:
                kept.append(edge)
            else:
                self.problems.append(f"dropped relation {edge}: it names an object not in the current scene")
        return kept


def read_graph(
    text: str,
    objects: Iterable[str],
    relations: RelationVocabulary = DEFAULT_RELATIONS,
    keep_nodes: Sequence[str] | None = None,
) -> GraphReading:
    """Read one scene graph body (``Nodes: ...`` / ``Relations: <a, Near, b>, ...``) leniently.

    Names are matched to `objects` ignoring case, quotes, underscores and spacing; unknown names
    and relations, self-relations and a second relation on a pair are dropped and reported. With
    `keep_nodes` the graph's nodes are exactly those (the Explorer's desired graph keeps the
    current object set) and relations naming anything else are dropped.

    Raises:
        ReplyParseError: no ``Nodes:``/``Relations:`` lines, or no known object at all.
    """
    reader = _GraphReader(objects, relations)
    graph = reader.read(_clean(text), keep_nodes)
    return GraphReading(graph, tuple(reader.problems))


def _first_readable(
    candidates: Sequence[str], read: Callable[[str], GraphReading]
) -> tuple[GraphReading | None, list[str]]:
    """The result of `read` on the last candidate it accepts, and the errors of those it refused."""
    errors: list[str] = []
    for candidate in reversed(candidates):
        try:
            return read(candidate), errors
        except ReplyParseError as error:
            errors.append(str(error))
    return None, errors


# --- the Scene Describer ---------------------------------------------------------------------------


def read_describer_reply(
    text: str, objects: Iterable[str], relations: RelationVocabulary = DEFAULT_RELATIONS
) -> GraphReading:
    """Like `parse_describer_reply`, also returning what was dropped from the graph."""
    objects = tuple(objects)
    candidates = blocks(text, "graph")
    if not candidates:
        last_nodes = list(_NODES.finditer(_clean(text)))
        candidates = [_clean(text)[last_nodes[-1].start() :]] if last_nodes else []
    if not candidates:
        raise ReplyParseError("expected the final scene graph between <start_graph> and <end_graph>", text)
    reading, errors = _first_readable(candidates, lambda body: read_graph(body, objects, relations))
    if reading is None:
        raise ReplyParseError(f"the scene graph could not be read ({errors[0]})", text)
    return reading


def parse_describer_reply(
    text: str, objects: Iterable[str], relations: RelationVocabulary = DEFAULT_RELATIONS
) -> SceneGraph:
    """The Scene Describer's final graph, from its ``<start_graph> ... <end_graph>`` block.

    Without the tags, the text from the last ``Nodes:`` line is read. Dropped names and relations
    are logged (use `read_describer_reply` to get them).

    Raises:
        ReplyParseError: no scene graph over the known objects could be read.
    """
    reading = read_describer_reply(text, objects, relations)
    for problem in reading.problems:
        log.info("describer reply: %s", problem)
    return reading.graph


# --- the Explorer ----------------------------------------------------------------------------------


def parse_explorer_reply(
    text: str,
    objects: Iterable[str],
    current: SceneGraph | None = None,
    tools: ToolRegistry = DEFAULT_TOOLS,
    max_skills: int | None = None,
    relations: RelationVocabulary = DEFAULT_RELATIONS,
) -> Proposal:
    """The Explorer's `Proposal`: scratch pad, desired scene graph and action sequence.

    The desired graph is read from ``<start_desired_scene_graph>`` (or ``<start_graph>``, which the
    prompt also names) and keeps the current object set: `current`'s nodes if given, else `objects`.
    Skills come from ``<start_action_sequence>`` (from the whole reply, with a problem noted, when
    that tag is missing) and are cut to `max_skills`. A missing or unreadable desired graph leaves
    ``desired=None`` with a problem noted; everything dropped is in ``Proposal.problems``.

    Raises:
        ReplyParseError: no usable skill in the reply.
    """
    objects = tuple(objects)
    problems: list[str] = []
    keep = current.nodes if current is not None else objects
    desired = _desired_graph(text, objects, keep, relations, problems)
    skills = _action_sequence(text, objects, tools, problems)
    if max_skills is not None and len(skills) > max_skills:
        problems.append(f"kept the first {max_skills} of {len(skills)} skills (at most {max_skills} allowed)")
        skills = skills[:max_skills]
    return Proposal(desired, skills, _reasoning(text), tuple(problems))


def _desired_graph(
    text: str, objects: tuple[str, ...], keep: Sequence[str], relations: RelationVocabulary, problems: list[str]
) -> SceneGraph | None:
    candidates = blocks(text, "desired_scene_graph") + blocks(text, "graph")
    if not candidates:
        problems.append("no desired scene graph: expected it between <start_desired_scene_graph> and its end tag")
        return None
    reading, errors = _first_readable(candidates, lambda body: read_graph(body, objects, relations, keep))
    if reading is None:
        problems.append(f"the desired scene graph could not be read: {errors[0]}")
        return None
    problems.extend(f"desired scene graph: {p}" for p in reading.problems)
    return reading.graph


def _action_sequence(
    text: str, objects: tuple[str, ...], tools: ToolRegistry, problems: list[str]
) -> tuple[Skill, ...]:
    candidates = blocks(text, "action_sequence")
    if not candidates:
        problems.append("no <start_action_sequence> block; read the skills from the whole reply")
        candidates = [_without_blocks(_clean(text))]
    first_errors: list[str] = []
    for candidate in reversed(candidates):
        parsed = parse_skills(candidate, objects, tools)
        errors = [f"action sequence: {error}" for error in parsed.errors]
        if parsed.skills:
            problems.extend(errors)
            return parsed.skills
        first_errors = first_errors or errors
    detail = "; ".join(e.removeprefix("action sequence: ") for e in first_errors[:3]) or "no skill calls found"
    raise ReplyParseError(
        f"expected skills such as {[spec.signature for spec in tools]} between <start_action_sequence> and "
        f"<end_action_sequence>, one per line ({detail})",
        text,
    )


def _without_blocks(text: str) -> str:
    """The reply without its scratch pad and graph blocks, where skill-like prose would mislead."""
    for name in ("scratch_pad", "desired_scene_graph", "graph"):
        words = r"[ _]".join(name.split("_"))
        text = re.sub(rf"<\s*start[ _]{words}\s*>.*?(<\s*end[ _]{words}\s*>|$)", "", text, flags=re.I | re.S)
    return text


def _reasoning(text: str) -> str:
    pads = blocks(text, "scratch_pad")
    if pads:
        return pads[-1]
    first_tag = _ANY_TAG.search(_clean(text))
    return _clean(text)[: first_tag.start() if first_tag else None].strip()


# --- the Verifier ----------------------------------------------------------------------------------

_YES_NO = re.compile(r"\b(yes|no)\b", re.IGNORECASE)
_DECISION_LINE = re.compile(
    r"\bdecision\**\s*[:\-]+\s*(?:->\s*)?\**\s*(yes|no)\b(?!\s*(?:or|/)\s*(?:yes|no))", re.IGNORECASE
)
_RISKY = re.compile(r"^[\s\-*\[]*\**risky\**\s*[:\-]\s*(?P<text>.+)$", re.IGNORECASE | re.MULTILINE)
_SUGGESTION = re.compile(r"[^.!\n]*\b(?:suggest\w*|recommend\w*)\b[^.!\n]*[.!]?", re.IGNORECASE)
_DECLUTTER = re.compile(r"declutter", re.IGNORECASE)
_NEGATION = re.compile(r"\b(?:no|not|without|n't|never|nor)\b[^.!\n]{0,30}$", re.IGNORECASE)
_TEMPLATE_ECHO = re.compile(r"^\s*\[if (?:yes|no)\b[^\]]*\]\s*$", re.IGNORECASE | re.MULTILINE)


def parse_verifier_reply(text: str) -> Verdict:
    """The Verifier's `Verdict` from its ``<start_decision>`` and ``<start_reason>`` blocks.

    The decision is the YES or NO inside ``<start_decision>`` (a block saying both, like the
    template's ``YES or NO``, is skipped); without the tag, the last ``Decision: YES/NO`` in the
    reply. The reason is the ``<start_reason>`` text; its ``risky: ...`` line (or, failing that, a
    sentence that suggests or recommends something other than decluttering) is the suggestion; a
    non-negated mention of decluttering in it sets ``declutter``.

    Raises:
        ReplyParseError: no YES or NO decision could be found.
    """
    approved = _decision(text)
    reasons = blocks(text, "reason")
    reason = _TEMPLATE_ECHO.sub("", reasons[-1]).strip().strip("\"'`") if reasons else ""
    return Verdict(approved, reason, _suggestion(reason, approved), _recommends_declutter(reason))


def _decision(text: str) -> bool:
    for block in reversed(blocks(text, "decision")):
        answers = {word.lower() for word in _YES_NO.findall(block)}
        if len(answers) == 1:
            return answers == {"yes"}
    lines = _DECISION_LINE.findall(_clean(text))
    if lines:
        return lines[-1].lower() == "yes"
    raise ReplyParseError("expected YES or NO between <start_decision> and <end_decision>", text)


def _suggestion(reason: str, approved: bool) -> str:
    risky = _RISKY.search(reason)
    if risky:
        return risky.group("text").strip().strip("\"'`")
    for match in _SUGGESTION.finditer(reason):
        sentence = match.group(0).strip()
        if not _DECLUTTER.search(sentence):
            return sentence
    return reason if approved else ""


def _recommends_declutter(reason: str) -> bool:
    return any(not _NEGATION.search(reason[: match.start()]) for match in _DECLUTTER.finditer(reason))


def _clip(text: str, limit: int = 160) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
