"""Action Tools: the skill language the Explorer writes and the tools that execute it on a robot.

`skills` is pure text (parse, format, the prompt's action-types block); `actions` turns a skill
into pick-place points from perception and runs it on an `ive.world.Robot`. A new tool is one
`ToolSpec` registered in a `ToolRegistry` (prompt and parser) and one `ActionTools.register`
(placement and check); nothing else changes.
"""

from ive.tools.actions import (
    DIRECTIONS,
    RELATION_OFFSET,
    ActionTools,
    Check,
    Failure,
    FailureKind,
    Placement,
    SkillOutcome,
)
from ive.tools.skills import (
    ARRANGE_TOOL,
    BEHIND,
    DEFAULT_TOOLS,
    GRID_TOOL,
    IN_FRONT_OF,
    RELATION_TOOL,
    RELATIONS,
    STACKED_ON,
    TO_THE_LEFT_OF,
    TO_THE_RIGHT_OF,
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
    parse_skills,
)

__all__ = [
    "DIRECTIONS",
    "RELATION_OFFSET",
    "ActionTools",
    "Check",
    "Failure",
    "FailureKind",
    "Placement",
    "SkillOutcome",
    "ARRANGE_TOOL",
    "BEHIND",
    "DEFAULT_TOOLS",
    "GRID_TOOL",
    "IN_FRONT_OF",
    "RELATIONS",
    "RELATION_TOOL",
    "STACKED_ON",
    "TO_THE_LEFT_OF",
    "TO_THE_RIGHT_OF",
    "CellParam",
    "ChoiceParam",
    "NumberParam",
    "ObjectParam",
    "Param",
    "ParsedSkills",
    "Skill",
    "SkillError",
    "SkillErrorKind",
    "ToolRegistry",
    "ToolSpec",
    "format_skills",
    "parse_skills",
]
