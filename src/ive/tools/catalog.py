"""The tools ive knows by name, and the default tool box: the paper's three Action Types.

A run names its tools (`--tools relation,grid,arrange,rotate`); `tool_box` builds them over the
run's workspace. `register_tool` adds a tool a user wrote, so it can be named the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from ive.registry import Registry
from ive.tools.align import AlignTool
from ive.tools.arrange import ArrangeTool
from ive.tools.grid import GridTool
from ive.tools.relation import RelationTool
from ive.tools.rotate import RotateTool
from ive.tools.skills import ParsedSkills, ToolRegistry
from ive.tools.tool import Tool, ToolBox
from ive.world import DEFAULT_WORKSPACE, Workspace

ToolFactory = Callable[[Workspace], Tool]
"""Builds a tool over a workspace (the grid tool needs its cells; most tools ignore it)."""


def _describe(factory: ToolFactory) -> str:
    """A tool's line for `ive list tools`: its call form and what it does, from the tool built by default."""
    spec = factory(DEFAULT_WORKSPACE).spec
    return f"{spec.signature}: {spec.description[0]}" if spec.description else spec.signature


TOOLS: Registry[ToolFactory] = Registry("tool", _describe)
"""Every tool a config or `--tools` can name, by name, with its factory (`ive list tools`)."""

TOOLS.register("relation", lambda workspace: RelationTool())
TOOLS.register("grid", lambda workspace: GridTool(workspace))
TOOLS.register("arrange", lambda workspace: ArrangeTool())
TOOLS.register("rotate", lambda workspace: RotateTool())
TOOLS.register("align", lambda workspace: AlignTool())

PAPER_TOOLS = ("relation", "grid", "arrange")
"""The paper's Action Types: relation-based placement, region-based placement and the arranger."""


def register_tool(name: str, factory: ToolFactory) -> None:
    """Make a tool known by `name` (for configs and `--tools`); a name registers once."""
    TOOLS.register(name, factory, stacklevel=2)


def known_tools() -> tuple[str, ...]:
    return tuple(TOOLS)


def tool_box(names: Iterable[str] = PAPER_TOOLS, workspace: Workspace = DEFAULT_WORKSPACE) -> ToolBox:
    """The tools `names` (in that order) over `workspace`; ValueError naming the known tools otherwise."""
    tools = []
    for name in names:
        if name not in TOOLS:
            raise ValueError(f"unknown tool {name!r}; known tools: {', '.join(TOOLS)}")
        try:
            tool = TOOLS[name](workspace)
        except Exception as error:  # a plugin's factory: name it, never a traceback
            raise ValueError(f"the tool {name!r} could not be built: {type(error).__name__}: {error}") from None
        if tool.name != name:
            raise ValueError(f"the tool registered as {name!r} calls itself {tool.name!r}")
        tools.append(tool)
    return ToolBox(tools)


DEFAULT_TOOLS = tool_box()
"""The paper's three tools over the default workspace: what the agent uses unless told otherwise."""


def parse_skills(text: str, objects: Iterable[str], tools: ToolRegistry = DEFAULT_TOOLS) -> ParsedSkills:
    """Read the Explorer's action sequence into typed skills and recorded errors (see `ive.tools.skills`)."""
    return tools.parse(text, objects)
