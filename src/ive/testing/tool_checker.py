"""`check_tool`: exercise an action tool (an `ive.tools.Tool`) and say precisely what is wrong.

Beside `check_robot`, for a tool of one's own: run ``check_tool(MyTool())`` once after writing it and in
its CI. It reads the tool only through `ive.tools.Tool`'s members, in the order a run uses them; each
part is a public function too, for a test that wants one:

- `check_tool_spec`: the call form (`ive.tools.ToolSpec`) and its name, and its example, which must parse.
- `check_tool_skills`: the skills it offers each object, in a fixed order, each written so that the
  Explorer's parser reads it back as the same skill (`check_skill_reads_back`: the text a model is shown
  and writes back), and `sample` / `candidates` drawing from them, reproducibly (`check_tool_draws`).
- `check_tool_effects`: what each skill means (an `ive.tools.Effect`), its kind and its turn.
- `check_tool_in`: with a robot, each of a few skills executed through `ive.tools.ActionTools` (plan,
  pick-place, check) to a `SkillOutcome` of that skill, never an exception.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Sequence
from typing import Any

import numpy as np

from ive.tools import ActionTools, Effect, ObjectParam, Skill, SkillOutcome, Tool, ToolBox, ToolRegistry, ToolSpec
from ive.world import Robot

from .robots import PAINTED_OBJECTS

EFFECT_TYPES = typing.get_args(Effect)
"""The kinds of effect a tool may mean (`ive.tools.Effect`)."""


class ToolCheckError(AssertionError):
    """A tool that breaks the `ive.tools.Tool` contract. The message says which member and what came instead."""


def check_tool(
    tool: Tool, robot: Robot | None = None, *, objects: Sequence[str] | None = None, executions: int = 3, seed: int = 0
) -> None:
    """Check `tool` in the order a run uses it, raising `ToolCheckError` at the first problem.

    Args:
        tool: the tool to check.
        robot: a world to execute some of its skills in (its `objects` are then the scene's); None checks
            everything but execution.
        objects: the scene's object names when there is no robot (default: `ive.testing.PAINTED_OBJECTS`).
        executions: how many of its skills to execute in `robot` (the first of each object, in turn).
        seed: the seed of the random draws (`sample`, `candidates`, the placement's own choices).
    """
    names = tuple(robot.objects) if robot is not None else tuple(objects or PAINTED_OBJECTS)
    check_tool_spec(tool)
    skills = check_tool_skills(tool, names, seed=seed)
    check_tool_effects(tool, [skill for offered in skills.values() for skill in offered])
    if robot is not None:
        check_tool_in(tool, robot, [offered[0] for offered in skills.values() if offered][:executions], seed=seed)


def check_tool_spec(tool: Tool) -> ToolSpec:
    """`tool.spec` is a `ToolSpec` named as the tool is, and its example (if any) parses to a skill of it."""
    spec = _call(tool, "spec", lambda: tool.spec)
    if not isinstance(spec, ToolSpec):
        raise ToolCheckError(f"{_name(tool)}.spec must be an ive.tools.ToolSpec, got {type(spec).__name__}")
    if tool.name != spec.name:
        raise ToolCheckError(f"{_name(tool)}.name is {tool.name!r} but its spec is named {spec.name!r}")
    if spec.example:
        example = f"{spec.verb}({', '.join(spec.example)})"
        pairs = zip(spec.params, spec.example, strict=True)
        objects = tuple(value for param, value in pairs if isinstance(param, ObjectParam))
        parsed = ToolRegistry([spec]).parse(example, objects)
        if parsed.errors or len(parsed.skills) != 1:
            raise ToolCheckError(f"{spec.name}'s example {example!r} does not parse: {_errors(parsed)}")
    return spec


def check_tool_skills(tool: Tool, objects: Sequence[str], *, seed: int = 0) -> dict[str, list[Skill]]:
    """The skills `tool` offers each of `objects`, checked: Skills of this tool moving that object, distinct,
    the same list when asked twice, each read back by the parser as itself (target included); `sample` and
    `candidates` draw from them, the same for the same seed. Returns them by object."""
    registry = ToolRegistry([tool.spec])
    offered: dict[str, list[Skill]] = {}
    for obj in objects:
        who = f"{_name(tool)}.skills({obj!r}, ...)"
        skills = _call(tool, "skills", lambda obj=obj: tool.skills(obj, objects))
        if not isinstance(skills, list) or not all(isinstance(skill, Skill) for skill in skills):
            raise ToolCheckError(f"{who} must return a list of Skill, got {skills!r}")
        if tool.skills(obj, objects) != skills:
            raise ToolCheckError(f"{who} changed between two calls: its order must be fixed")
        if len(set(skills)) != len(skills):
            raise ToolCheckError(f"{who} offers a skill twice: {skills}")
        for skill in skills:
            if skill.tool != tool.name or skill.obj != obj:
                raise ToolCheckError(f"{who} offered {skill!r}, not a skill of tool {tool.name!r} moving {obj!r}")
            check_skill_reads_back(registry, skill, objects)
        offered[obj] = skills
        check_tool_draws(tool, obj, objects, skills, seed=seed)
    return offered


def check_tool_draws(tool: Tool, obj: str, objects: Sequence[str], skills: Sequence[Skill], *, seed: int = 0) -> None:
    """`sample` and `candidates` for `obj` return what `skills` (its offer) holds, the same for the same seed;
    `sample` returns a skill whenever there is one."""
    for draw in ("sample", "candidates"):
        who = f"{_name(tool)}.{draw}({obj!r}, ...)"
        first = _draw(tool, draw, obj, objects, seed)
        if first != _draw(tool, draw, obj, objects, seed):
            raise ToolCheckError(f"{who} differs for the same seed: draw from its `rng` only")
        if draw == "sample" and first is None and skills:
            raise ToolCheckError(f"{who} returned None though skills() offers {list(skills)}")
        drawn = [first] if draw == "sample" else list(first)
        stray = [skill for skill in drawn if skill is not None and skill not in skills]
        if stray:
            raise ToolCheckError(f"{who} returned {stray}, which skills() does not offer")


def check_skill_reads_back(registry: ToolRegistry, skill: Skill, objects: Sequence[str]) -> None:
    """`str(skill)`, the text a model is shown and writes, parses (under `registry`) to the same skill, with
    the same target: a skill made without its tool's spec (`Skill(...)` rather than `spec.skill(...)`)
    writes the tool's name for its verb and fails here."""
    parsed = registry.parse(str(skill), objects)
    if parsed.errors or parsed.skills != (skill,):
        raise ToolCheckError(
            f"the skill {skill!r} writes itself as {str(skill)!r}, which reads back as {list(parsed.skills)} "
            f"{_errors(parsed)}: make skills with the tool's spec (self.spec.skill(obj, ...))"
        )
    if parsed.skills[0].target != skill.target:
        raise ToolCheckError(
            f"the skill {str(skill)!r} has target {skill.target!r}, but reads back with {parsed.skills[0].target!r}"
        )


def check_tool_effects(tool: Tool, skills: Sequence[Skill]) -> None:
    """Every skill's `effect` is an `ive.tools.Effect`, its `kind` a non-empty str, its `rotation` a finite
    number of radians."""
    for skill in skills:
        effect = _call(tool, "effect", lambda skill=skill: tool.effect(skill))
        if not isinstance(effect, EFFECT_TYPES):
            names = ", ".join(t.__name__ for t in EFFECT_TYPES)
            raise ToolCheckError(f"{_name(tool)}.effect({str(skill)!r}) must be one of {names}, got {effect!r}")
        kind = _call(tool, "kind", lambda skill=skill: tool.kind(skill))
        if not isinstance(kind, str) or not kind:
            raise ToolCheckError(f"{_name(tool)}.kind({str(skill)!r}) must be a non-empty str, got {kind!r}")
        turn = _call(tool, "rotation", lambda skill=skill: tool.rotation(skill))
        if isinstance(turn, bool) or not isinstance(turn, int | float) or not math.isfinite(turn):
            raise ToolCheckError(f"{_name(tool)}.rotation({str(skill)!r}) must be a finite float (rad), got {turn!r}")


def check_tool_in(tool: Tool, robot: Robot, skills: Sequence[Skill], *, seed: int = 0) -> list[SkillOutcome]:
    """Each of `skills` executed in `robot` through `ActionTools` (the tool's `place`, the pick-place and its
    `check`) ends in a `SkillOutcome` of that skill, succeeded or with its failure named, never an exception.
    Returns the outcomes."""
    actions = ActionTools(robot, seed=seed, tools=ToolBox([tool]))
    outcomes = []
    for skill in skills:
        try:
            outcome = actions.execute(skill)
        except Exception as error:
            raise ToolCheckError(
                f"executing {str(skill)!r} raised {type(error).__name__}: {error} (place and check must return a "
                "DropPoint, a Failure, a message or None, never raise)"
            ) from error
        if not isinstance(outcome, SkillOutcome) or outcome.skill != skill:
            raise ToolCheckError(f"executing {str(skill)!r} gave {outcome!r}, not its SkillOutcome")
        if not outcome.succeeded and not outcome.message:
            raise ToolCheckError(f"executing {str(skill)!r} failed ({outcome.failure}) without saying why")
        outcomes.append(outcome)
    return outcomes


def _draw(tool: Tool, draw: str, obj: str, objects: Sequence[str], seed: int) -> Any:
    return _call(tool, draw, lambda: getattr(tool, draw)(obj, objects, np.random.default_rng(seed)))


def _call(tool: Tool, member: str, call: Any) -> Any:
    try:
        return call()
    except ToolCheckError:
        raise
    except Exception as error:
        raise ToolCheckError(f"{_name(tool)}.{member} raised {type(error).__name__}: {error}") from error


def _errors(parsed: Any) -> str:
    return "; ".join(str(error) for error in parsed.errors) or "(no errors)"


def _name(tool: Tool) -> str:
    return type(tool).__name__
