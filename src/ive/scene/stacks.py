"""Stack structure of a scene graph: what rests on what, read from its Stacked On edges.

Free functions over a `SceneGraph` (NetworkX style); they know nothing of geometry or perception.
Each follows Stacked On edges and stops at a cycle, so a malformed graph cannot loop them.
"""

from __future__ import annotations

from ive.scene.graph import STACKED_ON, SceneGraph


def below(graph: SceneGraph, name: str) -> str | None:
    """The object `name` is Stacked On, if any."""
    for edge in graph.edges:
        if edge.relation == STACKED_ON and edge.subject == name:
            return edge.object
    return None


def above(graph: SceneGraph, name: str) -> str | None:
    """The object Stacked On `name`, if any."""
    for edge in graph.edges:
        if edge.relation == STACKED_ON and edge.object == name:
            return edge.subject
    return None


def is_topmost(graph: SceneGraph, name: str) -> bool:
    """Nothing is Stacked On `name` (so a suction cup can reach it)."""
    return above(graph, name) is None


def top_of_stack(graph: SceneGraph, name: str) -> str:
    """The topmost object of the stack that `name` is in (following Stacked On upwards)."""
    seen = {name}
    while (up := above(graph, name)) is not None and up not in seen:
        seen.add(up)
        name = up
    return name


def stack_height(graph: SceneGraph, name: str) -> int:
    """Objects in the stack through `name`, from the table up to its top."""
    bottom, seen = name, {name}
    while (down := below(graph, bottom)) is not None and down not in seen:
        seen.add(down)
        bottom = down
    height, node = 1, bottom
    while (up := above(graph, node)) is not None and up not in seen | {bottom}:
        seen.add(up)
        node = up
        height += 1
    return height
