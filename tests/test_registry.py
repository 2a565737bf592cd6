"""The one registry type: names in order, refused twice, each with where it came from and one line about it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ive.registry import BUILT_IN, Registry, registering_from


class Thing:
    """A thing with a docstring.

    Its first line is what a listing shows."""


def test_a_registry_reads_as_a_mapping_in_registration_order():
    things: Registry[object] = Registry("thing")
    first, second = Thing(), Thing()
    assert things.register("b", first) is first
    things.register("a", second)
    assert list(things) == ["b", "a"] and things["a"] is second and "b" in things and len(things) == 2
    assert dict(things) == {"b": first, "a": second}
    assert things.unknown("c") == "unknown thing 'c'; expected one of b, a"


def test_a_name_registers_once_and_the_refusal_says_who_has_it():
    things: Registry[object] = Registry("thing")
    things.register("a", Thing())
    with pytest.raises(ValueError, match=rf"a thing named 'a' is registered already \({__name__}\)"):
        things.register("a", Thing())


def test_an_entry_says_where_it_came_from_and_what_it_is():
    things: Registry[object] = Registry("thing")
    things.register("mine", Thing())
    with registering_from("plugin my_things (IVE_PLUGINS)"):
        things.register("theirs", Thing())
    entries = {entry.name: entry for entry in things.entries()}
    assert entries["mine"].origin == __name__  # the module that registered it
    assert entries["theirs"].origin == "plugin my_things (IVE_PLUGINS)"
    assert entries["mine"].doc == "A thing with a docstring."


def test_a_value_that_cannot_describe_itself_still_lists():
    def broken(value: object) -> str:
        raise RuntimeError("no words")

    things: Registry[object] = Registry("thing", broken)
    things.register("odd", object())
    assert things.entries()[0].doc == "(no description: RuntimeError: no words)"


def test_ive_lists_every_registry_with_its_built_ins():
    listed = subprocess.run(
        [sys.executable, "-c", "import sys; from ive.cli import app; sys.argv[0] = 'ive'; app()", "list", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    entries = [json.loads(line) for line in listed.stdout.splitlines()]
    by_registry: dict[str, dict[str, dict]] = {}
    for entry in entries:
        by_registry.setdefault(entry["registry"], {})[entry["name"]] = entry
    assert sorted(by_registry) == [
        "methods",
        "models",
        "oracles",
        "presets",
        "shapes",
        "tools",
        "vocabularies",
        "worlds",
    ]
    assert list(by_registry["presets"]) == ["vima5", "vima4", "tangram"]
    assert {"block", "heart", "large triangle", "parallelogram"} <= set(by_registry["shapes"])
    assert {"ive", "random", "rule", "sac-rnd"} <= set(by_registry["methods"])
    assert list(by_registry["tools"]) == ["relation", "grid", "arrange", "rotate", "align"]
    assert {"tangram", "tangram-contact"} <= set(by_registry["oracles"])
    assert list(by_registry["vocabularies"]) == ["objects", "tangram"]
    assert by_registry["oracles"]["coarse"]["doc"] == "Stacked On; Near under 2 cm"
    assert by_registry["tools"]["grid"]["doc"].startswith("move(obj_a, GRID_ID): ")
    assert {"openai", "replay", "llamacpp"} <= set(by_registry["models"])
    assert all(entry["origin"] == BUILT_IN and entry["doc"] for entry in entries)
