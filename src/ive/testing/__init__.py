"""Test support for `ive` and for those who extend it: a robot checker and the shared fakes.

- `check_robot(robot)`: exercises an `ive.world.Robot` (and `GroundTruth`) the way Gymnasium's
  ``check_env`` exercises an environment, and raises `RobotCheckError` saying what is wrong.
- `ScriptedChatModel`: an `ive.models.ChatModel` answering from a script, recording its requests.
- `StillRobot` and `painted_observation`: a `Robot` whose world never changes, and the small,
  geometrically consistent scene it shows by default.
- `FakeOpenAIServer` and `Reply`: an OpenAI-compatible chat server on 127.0.0.1 with scripted
  replies and failure modes (500, 429, hang, broken bodies, empty, huge and ghost-object replies; a
  drip, a flood, a gzip bomb and replies of the wrong shape, `Reply.reshaped` with `WRONG_SHAPES`);
  `free_port` and `refuses_connections` for tests that need a port nobody uses.

Importing it loads only numpy, the standard library and `ive`'s protocol modules (no simulator, no
model SDK). Nothing in `ive` imports it: it sits beside the package, for tests.
"""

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

__all__ = [
    "MISSING",
    "ODD_BUT_USABLE",
    "PAINTED_OBJECTS",
    "WRONG_SHAPES",
    "Answer",
    "FakeOpenAIServer",
    "Reply",
    "RobotCheckError",
    "ScriptedChatModel",
    "ScriptedReply",
    "StillRobot",
    "check_robot",
    "free_port",
    "painted_observation",
    "refuses_connections",
]
