"""The skill language the Explorer writes: typed skills, the tools that define them, and a tolerant parser.

A skill is one call such as ``move(yellow block, Stacked On, red round)``, ``move(yellow block, B8)``
or ``arrange(yellow block)`` (the paper's Action Types). Each form is a `ToolSpec` in a
`ToolRegistry`; registering a new spec adds it to the prompt's ``<ACTION_TYPES>`` block and to the
parser with no change elsewhere (the paper: "the model may extend this vocabulary"). The specs of the
tools ive ships live with their tools (`ive.tools.relation`, `grid`, `arrange`, `rotate`).

This module knows nothing of robots, cameras, simulators or models: it is text in, typed skills out.

Parsing rules (`ToolRegistry.parse`; `ive.tools.parse_skills` with the default tools), one skill per
line as models actually write them:

- leading numbering or bullets (``1.``, ``2)``, ``-``, ``*``, ``Step 3:``), backticks, quotes,
  ``**bold**``, underscores for spaces (``red_cross``), any case and stray whitespace are tolerated;
- ``<start_action_sequence>`` / ``<end_action_sequence>`` (any ``<tag>`` alone on a line) and code
  fences are skipped; commentary after the closing parenthesis is ignored;
- several calls on one line are read if separated by ``;``, ``,``, ``->``, ``then``, ``and`` or
  nothing, quotes and brackets around each allowed (``["move(a, B3)", "arrange(b)"]``);
- a line holds a *call* if it starts with a registered verb and ``(`` (``move (`` too), contains the
  verb immediately followed by ``(`` (``First, move(...)``), or starts with ``word(`` for an unknown
  word. Every call becomes a `Skill` or a `SkillError` (unknown object, unknown relation, bad cell,
  wrong arity, object moved relative to itself, unknown tool, malformed call), whose message quotes
  what came, says what was expected and, where it can, what was probably meant; errors are
  recorded, never raised;
- lines with no call syntax (including ``I will move (gently) the cup``) are prose and are ignored.
"""

from __future__ import annotations

import difflib
import math
import re
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum

from ive.world import GRID_COLUMNS, GRID_ROWS

_STRIP_CHARS = " \t\"'`\u2018\u2019\u201c\u201d*[]{}<>"


def normalize_name(text: str) -> str:
    """Case-, spacing-, quote- and underscore-insensitive key for an object name or keyword."""
    text = text.strip(_STRIP_CHARS).replace("_", " ").replace("-", " ")
    return " ".join(text.lower().split())


# --- parameters ------------------------------------------------------------------------------


class ArgumentError(ValueError):
    """One argument that is not what its parameter expects; `kind` is a `SkillErrorKind`."""

    def __init__(self, kind: SkillErrorKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Param(ABC):
    """One parameter of a tool's call form; `read` turns the model's text into the canonical value."""

    name: str

    @abstractmethod
    def read(self, text: str, objects: tuple[str, ...]) -> str:
        """The canonical value of `text`; `ArgumentError` if it is not one."""

    def describe(self) -> str | None:
        """An extra line for the action-types block (the allowed values), or None."""
        return None


@dataclass(frozen=True)
class ObjectParam(Param):
    """An object of the scene, matched by name ignoring case, spacing, quotes, underscores and a leading 'the'."""

    def read(self, text: str, objects: tuple[str, ...]) -> str:
        key = normalize_name(text)
        for candidate in (key, key.removeprefix("the ")):  # exact first, so an object may be called "the ..."
            for name in objects:
                if normalize_name(name) == candidate:
                    return name
        close = difflib.get_close_matches(key, [normalize_name(n) for n in objects], n=1, cutoff=0.75)
        hint = f" (did you mean {objects[[normalize_name(n) for n in objects].index(close[0])]!r}?)" if close else ""
        raise ArgumentError(
            SkillErrorKind.UNKNOWN_OBJECT,
            f"expected one of the objects {list(objects)} for {self.name}, got {text!r}{hint}",
        )


@dataclass(frozen=True)
class ChoiceParam(Param):
    """One of a fixed list of keywords (such as the RELATION list), matched ignoring case, spacing and 'the'."""

    choices: tuple[str, ...] = ()
    aliases: tuple[tuple[str, str], ...] = ()
    error_kind: str = "unknown_choice"

    def read(self, text: str, objects: tuple[str, ...]) -> str:
        key = _keyword_key(text)
        for choice in self.choices:
            if _keyword_key(choice) == key:
                return choice
        for alias, choice in self.aliases:
            if alias == key:
                return choice
        raise ArgumentError(
            SkillErrorKind(self.error_kind), f"expected {self.name} in {list(self.choices)}, got {text!r}"
        )

    def describe(self) -> str | None:
        return f"Allowed {self.name} list: `[{', '.join(self.choices)}]`"


def _keyword_key(text: str) -> str:
    words = normalize_name(text).split()
    return "".join(w for w in words if w != "the")


@dataclass(frozen=True)
class CellParam(Param):
    """A cell of the region grid, ``A1``..``E10`` (``b8``, ``B 8``, ``cell B8`` are read as ``B8``)."""

    def read(self, text: str, objects: tuple[str, ...]) -> str:
        key = normalize_name(text).upper().replace(" ", "")
        key = re.sub(r"^(CELL|GRID|REGION)", "", key)
        match = re.fullmatch(rf"([{GRID_ROWS}])0*(\d+)", key)
        if match and 1 <= int(match.group(2)) <= GRID_COLUMNS:
            return f"{match.group(1)}{int(match.group(2))}"
        named = normalize_name(text)
        hint = ""
        if any(normalize_name(o) == named.removeprefix("the ") or named.endswith(normalize_name(o)) for o in objects):
            hint = " (it names an object: a placement beside or on it is move(obj_a, RELATION, obj_b))"
        raise ArgumentError(
            SkillErrorKind.BAD_CELL,
            f"expected a grid cell {GRID_ROWS[0]}1..{GRID_ROWS[-1]}{GRID_COLUMNS}, got {text!r}{hint}",
        )

    def describe(self) -> str | None:
        return f'Allowed {self.name} list: `["{GRID_ROWS[0]}1", "B3", ..., "{GRID_ROWS[-1]}{GRID_COLUMNS}"]`'


@dataclass(frozen=True)
class NumberParam(Param):
    """A number within [low, high], written back in its shortest form (``90``, ``-12.5``)."""

    low: float = float("-inf")
    high: float = float("inf")

    def read(self, text: str, objects: tuple[str, ...]) -> str:
        key = " ".join(text.strip(_STRIP_CHARS).lower().split())  # not normalize_name: it drops a minus sign
        key = key.removesuffix("degrees").removesuffix("deg").removesuffix("\u00b0").strip()
        try:
            value = float(key)
            if not math.isfinite(value):
                raise ValueError(key)
        except ValueError:
            raise ArgumentError(
                SkillErrorKind.BAD_ARGUMENT, f"expected a number for {self.name}, got {text!r}"
            ) from None
        if not self.low <= value <= self.high:
            raise ArgumentError(
                SkillErrorKind.BAD_ARGUMENT, f"expected {self.name} in [{self.low}, {self.high}], got {text!r}"
            )
        return f"{value:g}"


# --- tools -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ToolSpec:
    """One skill form: its registered name, the verb the model writes, its parameters and its prompt text.

    The first parameter is always the object moved (an `ObjectParam`). `description` lines become
    the ``- ...`` bullets of the action-types block; `example` holds the example call's arguments.
    """

    name: str
    verb: str
    params: tuple[Param, ...]
    description: tuple[str, ...] = ()
    example: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.params or not isinstance(self.params[0], ObjectParam):
            raise ValueError(f"tool {self.name!r}: the first parameter must be the object moved (an ObjectParam)")
        if not re.fullmatch(r"[a-z_][a-z0-9_]*", self.verb):
            raise ValueError(f"tool {self.name!r}: verb must be a lowercase identifier, got {self.verb!r}")
        if self.example and len(self.example) != len(self.params):
            raise ValueError(f"tool {self.name!r}: example {self.example} does not match {len(self.params)} parameters")

    @property
    def arity(self) -> int:
        return len(self.params)

    @property
    def signature(self) -> str:
        """The call form as the prompt shows it: ``move(obj_a, RELATION, obj_b)``."""
        return f"{self.verb}({', '.join(p.name for p in self.params)})"

    def read(self, args: list[str], objects: tuple[str, ...]) -> Skill:
        """The `Skill` these argument texts mean; ArgumentError if one does not fit."""
        values = tuple(param.read(text, objects) for param, text in zip(self.params, args, strict=True))
        moved = [v for p, v in zip(self.params, values, strict=True) if isinstance(p, ObjectParam)]
        if len(set(moved)) < len(moved):
            raise ArgumentError(
                SkillErrorKind.SELF_REFERENCE, f"an object cannot be moved relative to itself: {values[0]!r}"
            )
        return self.skill(values[0], *values[1:])

    def skill(self, obj: str, *args: str) -> Skill:
        """The `Skill` that calls this tool on `obj` with `args` (canonical values), written with this
        tool's verb and knowing its target: how a tool makes its skills."""
        if len(args) != self.arity - 1:
            raise ValueError(f"{self.signature} takes {self.arity - 1} argument(s) after the object, got {args!r}")
        target = next((v for p, v in zip(self.params[1:], args, strict=True) if isinstance(p, ObjectParam)), None)
        return Skill(self.name, obj, tuple(args), verb=self.verb, target=target)


@dataclass(frozen=True)
class Skill:
    """One skill the Explorer writes: a registered tool applied to the object it moves.

    Made by its tool's spec (`ToolSpec.skill`, or parsed by `ToolRegistry.parse`), which also gives it
    the tool's `verb` and the skill's `target`, so a skill writes itself from what it holds: ``str(skill)``
    is its call as the Explorer writes it (``move(yellow block, Stacked On, red round)``). Two skills are
    equal when they call the same tool on the same arguments.

    Attributes:
        tool: registered tool name (``"relation"``, ``"grid"``, ``"arrange"``, ``"rotate"`` or an added one).
        obj: the object moved (canonical name from the scene's objects).
        args: the remaining arguments, canonical: ``("Stacked On", "red round")``, ``("B8",)``, ``()``.
        verb: the call's verb (``move``; the tool name when made without a spec).
        target: the reference object (the first object argument after `obj`), else None.
    """

    tool: str
    obj: str
    args: tuple[str, ...] = ()
    verb: str = field(default="", compare=False, repr=False)
    target: str | None = field(default=None, compare=False)

    def __str__(self) -> str:
        return f"{self.verb or self.tool}({', '.join((self.obj, *self.args))})"

    @property
    def objects(self) -> tuple[str, ...]:
        """Every object the skill names: the one moved, then the target if any."""
        return (self.obj,) if self.target is None else (self.obj, self.target)


class SkillErrorKind(StrEnum):
    """Why a line that looks like a call did not become a skill."""

    UNKNOWN_TOOL = "unknown_tool"
    UNKNOWN_OBJECT = "unknown_object"
    UNKNOWN_RELATION = "unknown_relation"
    BAD_CELL = "bad_cell"
    BAD_ARGUMENT = "bad_argument"
    WRONG_ARITY = "wrong_arity"
    SELF_REFERENCE = "self_reference"
    MALFORMED = "malformed"
    UNKNOWN_CHOICE = "unknown_choice"


@dataclass(frozen=True)
class SkillError:
    """A line that could not become a skill: recorded, never raised.

    `message` says what was expected and what came instead, quoting the offending fragment.
    """

    line_no: int
    text: str
    message: str
    kind: SkillErrorKind = SkillErrorKind.MALFORMED

    def __str__(self) -> str:
        return f"line {self.line_no}: {self.message} (in {self.text!r})"


@dataclass(frozen=True)
class ParsedSkills:
    """What `parse_skills` read: the skills in order, and the errors of the lines that failed."""

    skills: tuple[Skill, ...] = ()
    errors: tuple[SkillError, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return not self.errors


# --- the registry and its parser ---------------------------------------------------------------

_LINE_PREFIX = re.compile(
    r"^\s*(?:(?:[-*+\u2022>]|\d+\s*[.):\]]|\(\d+\)|#+|(?:step|action|skill)\s*\d*\s*[:.)\-])\s*)*", re.IGNORECASE
)
_TAG_LINE = re.compile(r"^\s*(?:<[^<>]*>\s*)+$|^\s*```\w*\s*$|^\s*-{3,}\s*$")
_CALL_SEPARATOR = re.compile(r"^[\s\"'`*\])]*(?:(?:[;,]|->|\u2192|\band\b|\bthen\b)[\s\"'`*\[(]*)*", re.IGNORECASE)
"""What may stand between two calls on one line: closing quotes or brackets, then ``;``, ``,``, ``->``,
``and``, ``then`` (or nothing), then opening quotes or brackets."""


class ToolRegistry:
    """The tools the Explorer may call: their prompt text and the parser for their calls."""

    def __init__(self, specs: Iterable[ToolSpec] = ()) -> None:
        self._specs: dict[str, ToolSpec] = {}
        for spec in specs:
            self.register(spec)

    def register(self, spec: ToolSpec) -> None:
        """Add a tool; its call form joins the action-types block and the parser."""
        if spec.name in self._specs:
            raise ValueError(f"a tool named {spec.name!r} is already registered")
        self._specs[spec.name] = spec

    @property
    def specs(self) -> tuple[ToolSpec, ...]:
        return tuple(self._specs.values())

    def get(self, name: str) -> ToolSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise KeyError(f"no tool {name!r}; registered: {list(self._specs)}") from None

    def skill(self, tool: str, obj: str, *args: str) -> Skill:
        """The skill that calls `tool` on `obj` with `args` (`ToolSpec.skill`); KeyError for an unknown tool."""
        return self.get(tool).skill(obj, *args)

    @property
    def verbs(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(spec.verb for spec in self._specs.values()))

    def copy(self) -> ToolRegistry:
        return ToolRegistry(self.specs)

    # --- the prompt ----------------------------------------------------------------------------

    def action_types_block(self) -> str:
        """The prompt's ``<ACTION_TYPES>`` text, in the paper's style, generated from the registered tools."""
        count = len(self._specs)
        lines = ["### Action Types", "", f"Actions are formatted in {_count_word(count)} way{'s' * (count != 1)}:", ""]
        for number, spec in enumerate(self._specs.values(), start=1):
            lines.append(f"{number}. `{spec.signature}`")
            if spec.example:
                lines.append(f"   e.g., `{spec.verb}({', '.join(spec.example)})`")
            lines.extend(f"   - {text}" for text in spec.description)
            lines.extend(f"   - {extra}" for p in spec.params if (extra := p.describe()))
            lines.append("")
        return "\n".join(lines).rstrip() + "\n"

    # --- the parser ----------------------------------------------------------------------------

    def parse(self, text: str, objects: Iterable[str]) -> ParsedSkills:
        """Read an action sequence, one skill per line (see the module docstring for the rules)."""
        names = tuple(objects)
        skills: list[Skill] = []
        errors: list[SkillError] = []
        for line_no, line in enumerate(text.splitlines(), start=1):
            for item in self.parse_line(line, names, line_no):
                if isinstance(item, Skill):
                    skills.append(item)
                else:
                    errors.append(item)
        return ParsedSkills(tuple(skills), tuple(errors))

    def parse_line(self, line: str, objects: Iterable[str], line_no: int = 1) -> list[Skill | SkillError]:
        """The skills (or errors) on one line; empty for blank lines, tags and prose."""
        names = tuple(objects)
        if _TAG_LINE.match(line) or not line.strip():
            return []
        body = _LINE_PREFIX.sub("", line, count=1)
        start = self._find_call(body)
        if start is None:
            return []
        results: list[Skill | SkillError] = []
        rest: str | None = body[start:]
        while rest is not None:
            item, rest = self._read_call(rest, names, line_no, line.strip())
            results.append(item)
            rest = self._next_call(rest)
        return results

    def _find_call(self, body: str) -> int | None:
        """Where the first call on a line starts, or None if the line has no call syntax."""
        verbs = "|".join(re.escape(v) for v in sorted(self.verbs, key=len, reverse=True))
        if verbs:
            # ``move (`` opens a call only at the start of a line: in prose ("move (gently) the cup") it is words
            leading = re.match(rf"[`'\"*\s]*({verbs})\s*\(", body, re.IGNORECASE)
            if leading:
                return leading.start(1)
            known = re.search(rf"(?<![\w-])(?:{verbs})\(", body, re.IGNORECASE)
            if known:
                return known.start()
        unknown = re.match(r"[`'\"*\s]*([A-Za-z_]\w*)\(", body)
        return unknown.start(1) if unknown else None

    def _next_call(self, rest: str) -> str | None:
        separator = _CALL_SEPARATOR.match(rest)
        remainder = rest[separator.end() :] if separator else rest
        verbs = "|".join(re.escape(v) for v in self.verbs)
        return remainder if verbs and re.match(rf"(?:{verbs})\s*\(", remainder, re.IGNORECASE) else None

    def _read_call(
        self, text: str, objects: tuple[str, ...], line_no: int, line: str
    ) -> tuple[Skill | SkillError, str]:
        """Read the call at the start of `text`; returns it and the text after its closing parenthesis."""
        verb, _, after = text.partition("(")
        verb = verb.strip().lower()
        inner, closed, rest = after.partition(")")
        if not closed:
            return SkillError(line_no, line, f"expected ')' closing the call, got {text.strip()!r}"), ""
        args = [_clean_argument(a) for a in inner.split(",")] if inner.strip(_STRIP_CHARS) else []
        return self._read_arguments(verb, args, objects, line_no, line), rest

    def _read_arguments(
        self, verb: str, args: list[str], objects: tuple[str, ...], line_no: int, line: str
    ) -> Skill | SkillError:
        candidates = [s for s in self._specs.values() if s.verb == verb]
        if not candidates:
            message = f"expected one of the tools {list(self.verbs)}, got {verb + '(...)'!r}"
            return SkillError(line_no, line, message, SkillErrorKind.UNKNOWN_TOOL)
        fitting = [s for s in candidates if s.arity == len(args)]
        if not fitting:
            forms = " or ".join(s.signature for s in candidates)
            message = f"expected {forms}, got {len(args)} argument{'s' * (len(args) != 1)} {args}"
            return SkillError(line_no, line, message, SkillErrorKind.WRONG_ARITY)
        first_error: ArgumentError | None = None
        for spec in fitting:
            try:
                return spec.read(args, objects)
            except ArgumentError as error:
                first_error = first_error or error
        assert first_error is not None
        return SkillError(line_no, line, str(first_error), first_error.kind)

    def __iter__(self) -> Iterator[ToolSpec]:
        return iter(self._specs.values())

    def __contains__(self, name: object) -> bool:
        return name in self._specs


def _clean_argument(text: str) -> str:
    text = re.sub(r"^\s*\w+\s*=\s*", "", text)  # keyword form: obj_a=red block
    return " ".join(text.strip(_STRIP_CHARS).replace("_", " ").split())


def _count_word(n: int) -> str:
    words = ("no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
    return words[n] if n < len(words) else str(n)


def format_skills(skills: Iterable[Skill]) -> str:
    """One skill per line, canonical, so that ``parse_skills(format_skills(x), objects).skills == x``."""
    return "\n".join(str(skill) for skill in skills)
