"""`check_explorer`: exercise an Explorer (`ive.agent.types.Explorer`) and say precisely what is wrong.

Beside `check_robot` and `check_tool`, for an explorer of one's own (a method's): run
``check_explorer(MyExplorer(objects, tools, seed=0), tools=tools)`` once after writing it and in its CI.
It reads the explorer only through the protocol the loop uses (``propose`` and ``reseed``), on a scene
of its own or one given; each part is a public function too:

- `check_explorer_members`: it has both members of the protocol.
- `check_proposal`: what ``propose`` returned is a `Proposal` the loop can execute: skills of the scene's
  objects (and, given the tools, skills those tools can read back), at most `max_skills` of them, a
  desired graph over the current graph's objects or none, problems as lines of text.
- `check_reseed`: after ``reseed(seed)`` it proposes the same plan for the same context, however many
  draws came before: what exact resume depends on.
- `check_replan`: given its first plan back as rejected feedback, it still returns a valid proposal.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ive.scene.graph import SceneGraph
from ive.tools import Skill, ToolRegistry

from .robots import PAINTED_OBJECTS, painted_observation
from .tool_checker import ToolCheckError, check_skill_reads_back

if TYPE_CHECKING:  # the agent's types load when a check runs, so that importing ive.testing loads no agent
    from ive.agent.types import ExplorerContext, Proposal


class ExplorerCheckError(AssertionError):
    """An explorer that breaks the `ive.agent.types.Explorer` contract. The message says what came instead."""


def default_context(objects: Sequence[str] = PAINTED_OBJECTS) -> ExplorerContext:
    """A context on the painted scene (`ive.testing.painted_observation`): `objects` on the table, no
    relations between them, no memory, no history."""
    from ive.agent.types import ExplorerContext

    return ExplorerContext(SceneGraph(objects), painted_observation(objects))


def check_explorer(
    explorer: Any,
    *,
    context: ExplorerContext | None = None,
    tools: ToolRegistry | None = None,
    max_skills: int | None = None,
    seed: int = 0,
) -> Proposal:
    """Check `explorer` the way the loop drives it, raising `ExplorerCheckError` at the first problem.

    Args:
        explorer: the explorer, built for the context's objects.
        context: what it is shown (default: `default_context`, on `ive.testing.PAINTED_OBJECTS`).
        tools: the tools it was given, whose parser must read its skills back (None: not checked).
        max_skills: the most skills a plan may hold (None: not checked).
        seed: what it is reseeded with.

    Returns:
        Its first proposal.
    """
    context = context or default_context()
    check_explorer_members(explorer)
    explorer.reseed([seed, 0])
    proposal = check_proposal(_propose(explorer, context), context, tools=tools, max_skills=max_skills)
    check_reseed(explorer, context, seed=seed)
    check_replan(explorer, context, proposal, tools=tools, max_skills=max_skills)
    return proposal


def check_explorer_members(explorer: Any) -> None:
    """`explorer` has ``propose(context)`` and ``reseed(seed)``, both callable (`check_is_explorer`)."""
    from ive.agent.types import check_is_explorer

    try:
        check_is_explorer(explorer)
    except TypeError as error:
        raise ExplorerCheckError(str(error)) from None


def check_proposal(
    proposal: Any, context: ExplorerContext, *, tools: ToolRegistry | None = None, max_skills: int | None = None
) -> Proposal:
    """`proposal` is what the loop can execute for `context` (see the module docstring); returns it."""
    from ive.agent.types import Proposal

    if not isinstance(proposal, Proposal):
        raise ExplorerCheckError(f"propose must return an ive.agent.types.Proposal, got {type(proposal).__name__}")
    if not isinstance(proposal.skills, tuple) or not all(isinstance(skill, Skill) for skill in proposal.skills):
        raise ExplorerCheckError(f"a proposal's skills must be a tuple of Skill, got {proposal.skills!r}")
    objects = set(context.current.nodes)
    for skill in proposal.skills:
        strangers = sorted(set(skill.objects) - objects)
        if strangers:
            raise ExplorerCheckError(f"the skill {str(skill)!r} names {strangers}, which the scene does not hold")
        if tools is not None:
            try:
                check_skill_reads_back(tools, skill, sorted(objects))
            except ToolCheckError as error:
                raise ExplorerCheckError(f"the tools do not read the skill {str(skill)!r} back: {error}") from None
    if max_skills is not None and len(proposal.skills) > max_skills:
        raise ExplorerCheckError(f"a plan may hold {max_skills} skills at most, this one {len(proposal.skills)}")
    desired = proposal.desired
    if desired is not None:
        if not isinstance(desired, SceneGraph):
            raise ExplorerCheckError(f"a proposal's desired graph must be a SceneGraph or None, got {desired!r}")
        if set(desired.nodes) != objects:
            raise ExplorerCheckError(
                f"the desired graph holds {sorted(desired.nodes)}, not the current graph's objects {sorted(objects)}"
            )
    if not isinstance(proposal.reasoning, str) or not all(isinstance(line, str) for line in proposal.problems):
        raise ExplorerCheckError("a proposal's reasoning must be a str and its problems a tuple of str")
    return proposal


def check_reseed(explorer: Any, context: ExplorerContext, *, seed: int = 0, draws: int = 3) -> None:
    """After ``reseed(seed)`` the explorer proposes the same plan for `context` whether `draws` proposals were
    made before or none: its choices come from the seed, not from how often it was asked."""
    explorer.reseed([seed, 1])
    fresh = _propose(explorer, context)
    for _ in range(draws):
        _propose(explorer, context)
    explorer.reseed([seed, 1])
    again = _propose(explorer, context)
    if (again.skills, again.desired) != (fresh.skills, fresh.desired):
        raise ExplorerCheckError(
            f"after reseed({[seed, 1]}) it proposed {[str(s) for s in fresh.skills]}, and after the same reseed "
            f"following {draws} more proposals {[str(s) for s in again.skills]}: it must draw from what reseed "
            "sets (and forget what it cached), or a resumed run plans differently"
        )


def check_replan(
    explorer: Any,
    context: ExplorerContext,
    rejected: Proposal,
    *,
    tools: ToolRegistry | None = None,
    max_skills: int | None = None,
) -> Proposal:
    """With `rejected` given back as the verifier's feedback, ``propose`` still returns a valid proposal."""
    from ive.agent.types import ExplorerContext, Feedback, Verdict

    feedback = (*context.feedback, Feedback(rejected, Verdict(False, "rejected by check_explorer")))
    replanned = ExplorerContext(
        context.current,
        context.observation,
        context.retrieved,
        context.action_history,
        feedback,
        context.grid_image,
    )
    return check_proposal(_propose(explorer, replanned), replanned, tools=tools, max_skills=max_skills)


def _propose(explorer: Any, context: ExplorerContext) -> Proposal:
    from ive.agent.types import ModuleFailed

    try:
        return explorer.propose(context)
    except ModuleFailed as failure:
        raise ExplorerCheckError(f"propose gave up on the check's context: ModuleFailed: {failure}") from failure
    except Exception as error:
        raise ExplorerCheckError(
            f"propose raised {type(error).__name__}: {error} (an explorer that cannot answer raises ModuleFailed)"
        ) from error
