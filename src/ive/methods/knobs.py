"""The knobs of every registered agent config, as typed options a command line can offer.

A method's knobs are its agent config's fields (`ive.runs.AgentConfig`): their types, defaults and the
docstring line that explains each (Google style ``Attributes:``). `agent_knobs` reads them from every
registered config kind, a plugin's included, so ``ive explore`` and ``ive compare`` offer a plugin method's
field as a flag (``--min-height``) with its help, and nobody edits the CLI. `read_knob` turns a flag's
text into the field's value; the config itself checks the value when it is built.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from ive.runs.config import AGENT_CONFIGS, AgentConfig, ConfigError

from .registry import METHODS, MethodError, ignored_fields, named_methods, parse_method


@dataclass(frozen=True)
class Knob:
    """One agent config field as an option.

    Attributes:
        field: the field's name (``min_height``).
        kind: how its text reads: ``bool``, ``int``, ``float``, ``str``, ``ints`` or ``strs`` (comma-separated).
        optional: whether the field takes None (its default may be None).
        help: one line, from the config's docstring (the first kind's that documents it).
        configs: the agent config kinds that have it, with each kind's default.
    """

    field: str
    kind: str
    optional: bool
    help: str
    configs: tuple[tuple[str, Any], ...]

    @property
    def flag(self) -> str:
        return flag_of(self.field)

    def default_text(self) -> str:
        """The defaults, per config kind where they differ: ``3`` or ``loop: 3; stacker: 2``."""
        shown = {kind: _show(default) for kind, default in self.configs}
        if len(set(shown.values())) == 1:
            return next(iter(shown.values()))
        return "; ".join(f"{kind}: {value}" for kind, value in shown.items())


def agent_knobs(skip: Iterable[str] = ()) -> list[Knob]:
    """Every field of every registered agent config kind that a method runs unattended (a person's session is
    configured at the page), but `skip`, merged by name, in registration order. A field whose type no flag
    can carry (a mapping, say) is left out."""
    skipped = set(skip)
    unattended = {type(method.agent) for method in METHODS.values() if method.unattended}
    found: dict[str, dict[str, Any]] = {}
    for kind, config_type in AGENT_CONFIGS.items():
        if config_type not in unattended:
            continue
        docs = field_docs(config_type)
        hints = typing.get_type_hints(config_type)
        default = _defaults(config_type)
        for spec in dataclasses.fields(config_type):
            if not spec.init or spec.name in skipped or spec.name not in default:
                continue
            shape = _shape(hints.get(spec.name, Any))
            if shape is None:
                continue
            entry = found.setdefault(spec.name, {"shape": shape, "help": "", "configs": []})
            if entry["shape"] != shape:
                continue  # the same name, another type: the first kind's reading wins, the other keeps its default
            entry["help"] = entry["help"] or docs.get(spec.name, "")
            entry["configs"].append((kind, default[spec.name]))
    return [
        Knob(name, entry["shape"][0], entry["shape"][1], entry["help"], tuple(entry["configs"]))
        for name, entry in found.items()
    ]


def flag_of(field: str) -> str:
    """The flag of an agent field: ``--min-height`` for ``min_height``."""
    return "--" + field.replace("_", "-")


def check_knobs(
    method: str, knobs: Mapping[str, Any], flag: Callable[[str], str] = flag_of, *, lacking_ok: bool = False
) -> None:
    """MethodError for a knob the method's agent does not have (unless `lacking_ok`: a comparison gives a knob
    to the methods that have it), or one that would make it another method: a field its registered name sets
    (--explorer for ``rule``, --algorithm for ``sac-rnd``) set otherwise, so the name would not read back to
    the config."""
    agent = parse_method(method)
    ignored = ignored_fields(method)
    for field, value in knobs.items():
        if not hasattr(agent, field) or field in ignored:
            if lacking_ok:
                continue
            raise MethodError(f"{flag(field)} does not apply to the method {method!r}")
        for named in named_methods(method):
            fixed = named.overrides
            if field in fixed and value != fixed[field]:
                raise MethodError(
                    f"{flag(field)} is what the method {named.name!r} sets ({field}={fixed[field]!r}): name the "
                    "method you mean instead (ive list methods)"
                )


def comma_list(text: str) -> tuple[str, ...]:
    """The comma-separated names in `text` (``"relation, grid,"`` -> ``("relation", "grid")``), empty ones left out."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def read_knob(knob: Knob, text: str) -> Any:
    """The value `text` (as typed after the flag) gives `knob`'s field; ConfigError saying what was expected."""
    text = text.strip()
    if knob.optional and text.lower() == "none":
        return None
    try:
        if knob.kind == "bool":
            lowered = text.lower()
            if lowered in ("1", "true", "yes", "on"):
                return True
            if lowered in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if knob.kind == "int":
            return int(text)
        if knob.kind == "float":
            return float(text)
        if knob.kind == "ints":
            return tuple(int(part) for part in text.split(",") if part.strip())
        if knob.kind == "strs":
            return comma_list(text)
        return text
    except ValueError:
        expected = {
            "bool": "true or false",
            "int": "a whole number",
            "float": "a number",
            "ints": "whole numbers, comma-separated",
        }
        raise ConfigError(f"{knob.flag} takes {expected.get(knob.kind, knob.kind)}, got {text!r}") from None


def field_docs(config_type: type) -> dict[str, str]:
    """Each field's line from the ``Attributes:`` sections of `config_type`'s docstring and its bases': the
    entry's text on one line (``a, b: text`` documents both; ``rnd_*: text`` every field starting ``rnd_``)."""
    docs: dict[str, str] = {}
    names = [f.name for f in dataclasses.fields(config_type)] if dataclasses.is_dataclass(config_type) else []
    for cls in reversed(config_type.__mro__):
        for keys, text in _attribute_entries(cls.__dict__.get("__doc__") or ""):
            for key in keys:
                matched = [n for n in names if n.startswith(key[:-1])] if key.endswith("*") else [key]
                docs.update({name: text for name in matched})
    return docs


_ENTRY = re.compile(r"^(?P<keys>[A-Za-z_][\w*]*(?:\s*,\s*[A-Za-z_][\w*]*)*)\s*:\s*(?P<text>.*)$")


def _attribute_entries(doc: str) -> list[tuple[list[str], str]]:
    lines = doc.expandtabs().splitlines()
    entries: list[tuple[list[str], str]] = []
    inside, indent = False, None
    for line in lines:
        stripped = line.strip()
        if stripped == "Attributes:":
            inside, indent = True, None
            continue
        if not inside:
            continue
        if not stripped:
            continue
        depth = len(line) - len(line.lstrip())
        if indent is None:
            indent = depth
        if depth < indent or (stripped.endswith(":") and depth == indent and " " not in stripped):
            inside = False  # the section ended (a dedent, or another section's header)
            continue
        match = _ENTRY.match(stripped) if depth == indent else None
        if match:
            keys = [key.strip() for key in match["keys"].split(",")]
            entries.append((keys, match["text"].strip()))
        elif entries:
            keys, text = entries[-1]
            entries[-1] = (keys, f"{text} {stripped}".strip())
    return entries


def _defaults(config_type: type[AgentConfig]) -> dict[str, Any]:
    try:
        made = config_type()
    except Exception:  # a kind without a default for every field offers no knobs
        return {}
    return {f.name: getattr(made, f.name) for f in dataclasses.fields(config_type) if f.init}


def _shape(hint: Any) -> tuple[str, bool] | None:
    """(kind, optional) of a field's type, or None when no flag can carry it."""
    optional = False
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        if len(args) != 1:
            return None
        hint = args[0]
        origin = typing.get_origin(hint)
    if hint in (bool, int, float, str):
        return (hint.__name__, optional)
    if origin is tuple:
        items = typing.get_args(hint)
        item = items[0] if items and (len(items) == 2 and items[1] is Ellipsis or len(set(items)) == 1) else None
        if item is int:
            return ("ints", optional)
        if item is str:
            return ("strs", optional)
    return None


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return str(value)
