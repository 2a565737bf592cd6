"""Test support for `ive` and for those who extend it: a robot checker and the shared fakes.

- `check_robot(robot)`: exercises an `ive.world.Robot` (and `GroundTruth`) the way Gymnasium's
  ``check_env`` exercises an environment, and raises `RobotCheckError` saying what is wrong.
- `check_tool(tool, robot=None)` and `check_explorer(explorer)`: the same for an action tool
  (`ToolCheckError`) and an Explorer (`ExplorerCheckError`); their parts (`check_tool_skills`,
  `check_reseed`, ...) are public too.
- `ScriptedChatModel`: an `ive.models.ChatModel` answering from a script, recording its requests.
- `StillRobot` and `painted_observation`: a `Robot` whose world never changes, and the small,
  geometrically consistent scene it shows by default.
- `FakeOpenAIServer` and `Reply`: an OpenAI-compatible chat server on 127.0.0.1 with scripted
  replies and failure modes (500, 429, hang, broken bodies, empty, huge and ghost-object replies; a
  drip, a flood, a gzip bomb and replies of the wrong shape, `Reply.reshaped` with `WRONG_SHAPES`);
  `free_port` and `refuses_connections` for tests that need a port nobody uses.

Importing it loads numpy, the standard library and `ive`'s protocol, tool and perception modules (no
simulator, no model SDK). Nothing in `ive` imports it: it sits beside the package, for tests.
"""

from .explorer_checker import (
    ExplorerCheckError,
    check_explorer,
    check_explorer_members,
    check_proposal,
    check_replan,
    check_reseed,
    default_context,
)
from .models import ScriptedChatModel, ScriptedReply
from .robot_checker import RobotCheckError, check_robot
from .robots import PAINTED_OBJECTS, StillRobot, painted_observation
from .server import (
    MISSING,
    ODD_BUT_USABLE,
    WRONG_SHAPES,
    Answer,
    FakeOpenAIServer,
    Reply,
    free_port,
    refuses_connections,
)
from .tool_checker import (
    ToolCheckError,
    check_skill_reads_back,
    check_tool,
    check_tool_draws,
    check_tool_effects,
    check_tool_in,
    check_tool_skills,
    check_tool_spec,
)

__all__ = [
    "MISSING",
    "ODD_BUT_USABLE",
    "PAINTED_OBJECTS",
    "WRONG_SHAPES",
    "Answer",
    "ExplorerCheckError",
    "FakeOpenAIServer",
    "Reply",
    "RobotCheckError",
    "ScriptedChatModel",
    "ScriptedReply",
    "StillRobot",
    "ToolCheckError",
    "check_explorer",
    "check_explorer_members",
    "check_proposal",
    "check_replan",
    "check_reseed",
    "check_robot",
    "check_skill_reads_back",
    "check_tool",
    "check_tool_draws",
    "check_tool_effects",
    "check_tool_in",
    "check_tool_skills",
    "check_tool_spec",
    "default_context",
    "free_port",
    "painted_observation",
    "refuses_connections",
]
