"""Action Tools: the skill language the Explorer writes and the tools that execute it on a robot.

- `skills`: pure text: parameters, `ToolSpec`, `Skill`, the tolerant parser (`ToolRegistry`).
- `tool`: `Tool` (one tool as one object: spec, placement, check, imagined effect, the skills it
  offers) and `ToolBox` (the tools of a run; explorers, the grammar and the executor ask it).
- `relation`, `grid`, `arrange`: the paper's three tools; `rotate`: a fourth, off by default.
- `catalog`: the tools known by name, `DEFAULT_TOOLS` (the paper's three), `parse_skills`.
- `actions`: `ActionTools`, which executes a skill on an `ive.world.Robot` from perception.

A new tool is one `Tool` subclass added to a `ToolBox` (or named with `register_tool`); nothing
else changes (README, "Extending ive").
"""

from ive.tools.actions import ActionTools
from ive.tools.arrange import ARRANGE_TOOL, ArrangeTool
from ive.tools.catalog import DEFAULT_TOOLS, PAPER_TOOLS, known_tools, parse_skills, register_tool, tool_box
from ive.tools.grid import GRID_TOOL, GridTool
from ive.tools.outcomes import Failure, FailureKind, SkillOutcome
from ive.tools.relation import RELATION_TOOL, RELATIONS, RelationTool
from ive.tools.rotate import ROTATE_TOOL, RotateTool
from ive.tools.skills import (
    CellParam,
    ChoiceParam,
    NumberParam,
    ObjectParam,
    Param,
    ParsedSkills,
    Skill,
    SkillError,
    SkillErrorKind,
    ToolRegistry,
    ToolSpec,
    format_skills,
)
from ive.tools.tool import AtPoint, Beside, Cleared, Effect, InPlace, Offset, OnTop, Tool, ToolBox, Touching
from ive.world import DIRECTIONS

__all__ = [
    "ARRANGE_TOOL",
    "DEFAULT_TOOLS",
    "DIRECTIONS",
    "GRID_TOOL",
    "PAPER_TOOLS",
    "RELATIONS",
    "RELATION_TOOL",
    "ROTATE_TOOL",
    "ActionTools",
    "ArrangeTool",
    "AtPoint",
    "Beside",
    "CellParam",
    "ChoiceParam",
    "Cleared",
    "Effect",
    "Failure",
    "FailureKind",
    "GridTool",
    "InPlace",
    "NumberParam",
    "ObjectParam",
    "Offset",
    "OnTop",
    "Param",
    "ParsedSkills",
    "RelationTool",
    "RotateTool",
    "Skill",
    "SkillError",
    "SkillErrorKind",
    "SkillOutcome",
    "Tool",
    "ToolBox",
    "ToolRegistry",
    "ToolSpec",
    "Touching",
    "format_skills",
    "known_tools",
    "parse_skills",
    "register_tool",
    "tool_box",
]
