"""`check_tool` and `check_explorer`: ive's own tools and explorers pass, and a planted defect of each kind is
caught with a message that names it."""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np
import pytest

from ive.agent.baselines import RandomExplorer, RuleExplorer
from ive.agent.symbolic import SkillEffectModel, SymbolicExplorer
from ive.agent.types import Proposal
from ive.perception import DropPoint
from ive.scene.memory import Memory
from ive.testing import (
    PAINTED_OBJECTS,
    ExplorerCheckError,
    ToolCheckError,
    check_explorer,
    check_reseed,
    check_tool,
    default_context,
)
from ive.tools import DEFAULT_TOOLS, InPlace, ObjectParam, RotateTool, Skill, Tool, ToolBox, ToolSpec, tool_box

# --- tools ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["relation", "grid", "arrange", "rotate", "align"])
def test_every_built_in_tool_passes_and_executes_in_the_simulator(name, vima5):
    check_tool(tool_box([name]).tools[0], vima5, executions=2)


class Wiggle(Tool):
    """A tool that puts an object back where it is; each subclass below plants one defect in it."""

    spec = ToolSpec("wiggle", "shake", (ObjectParam("obj_a"),), ("Shakes an object.",), ("red block",))

    def place(self, perception, moved, skill, rng):
        x, y = moved.mask_midpoint
        return DropPoint(x, y, perception.workspace.table_z)

    def check(self, before, after, skill, plan):
        return None

    def effect(self, skill):
        return InPlace()

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj)]


class WiggleWithoutItsSpec(Wiggle):
    def skills(self, obj, objects):  # the planted defect: a bare Skill writes "wiggle(...)", its verb is "shake"
        return [Skill("wiggle", obj)]


class WiggleDrawingFromTheClock(Wiggle):
    def sample(self, obj, objects, rng):  # the planted defect: a draw that is not the rng's
        return None if random.random() < 0.5 else self.spec.skill(obj)


class WiggleThatRaises(Wiggle):
    def place(self, perception, moved, skill, rng):  # the planted defect: raises instead of returning a Failure
        raise ZeroDivisionError("no room")


def test_a_tool_of_ones_own_passes_when_it_is_right(vima5):
    check_tool(Wiggle(), vima5)


def test_a_skill_made_without_its_tools_spec_is_caught_because_it_does_not_read_back():
    with pytest.raises(ToolCheckError, match=r"writes itself as 'wiggle\(red block\)'.*self\.spec\.skill"):
        check_tool(WiggleWithoutItsSpec())


def test_a_draw_that_is_not_the_rngs_is_caught():
    random.seed(1)
    with pytest.raises(ToolCheckError, match=r"sample\('.*', \.\.\.\) (differs for the same seed|returned None)"):
        check_tool(WiggleDrawingFromTheClock())


def test_a_placement_that_raises_is_caught_in_the_world(vima5):
    check_tool(WiggleThatRaises())  # nothing executes without a robot
    with pytest.raises(ToolCheckError, match=r"executing 'shake\(.*\)' raised ZeroDivisionError: no room"):
        check_tool(WiggleThatRaises(), vima5)


def test_a_spec_named_otherwise_than_its_tool_is_caught():
    class Misnamed(Wiggle):
        @property
        def name(self):
            return "wobble"

    with pytest.raises(ToolCheckError, match=r"Misnamed.name is 'wobble' but its spec is named 'wiggle'"):
        check_tool(Misnamed())


# --- explorers -----------------------------------------------------------------------------------------------


def symbolic(objects=PAINTED_OBJECTS):
    return SymbolicExplorer(objects, SkillEffectModel(), Memory(), DEFAULT_TOOLS, max_skills=3)


@pytest.mark.parametrize(
    "make",
    [
        lambda: RandomExplorer(PAINTED_OBJECTS, DEFAULT_TOOLS, 0),
        lambda: RuleExplorer(PAINTED_OBJECTS, 0, DEFAULT_TOOLS),
        symbolic,
    ],
    ids=["random", "rule", "symbolic"],
)
def test_every_built_in_offline_explorer_passes(make):
    proposal = check_explorer(make(), tools=DEFAULT_TOOLS, max_skills=3)
    assert proposal.skills


class Drifter:
    """An explorer with the planted defect: it draws from a generator that `reseed` does not touch."""

    def __init__(self, objects, tools, seed):
        self.objects, self.tools, self.rng = tuple(objects), tools, np.random.default_rng(seed)

    def reseed(self, seed):
        pass

    def propose(self, context):
        return Proposal(None, (self.tools.sample(self.objects, self.rng),), "a draw reseed does not set")


def test_an_explorer_that_ignores_reseed_is_caught():
    with pytest.raises(ExplorerCheckError, match=r"after reseed\(\[0, 1\]\) it proposed .* resumed run plans"):
        check_explorer(Drifter(PAINTED_OBJECTS, DEFAULT_TOOLS, 0))
    with pytest.raises(ExplorerCheckError, match="after reseed"):
        check_reseed(Drifter(PAINTED_OBJECTS, DEFAULT_TOOLS, 0), default_context())


def test_an_explorer_that_names_an_object_the_scene_lacks_is_caught():
    class Dreamer(Drifter):
        def reseed(self, seed):
            self.rng = np.random.default_rng(seed)

        def propose(self, context):
            return Proposal(None, (DEFAULT_TOOLS.skill("arrange", "purple unicorn"),))

    with pytest.raises(ExplorerCheckError, match=r"'arrange\(purple unicorn\)' names \['purple unicorn'\]"):
        check_explorer(Dreamer(PAINTED_OBJECTS, DEFAULT_TOOLS, 0))


def test_a_plan_longer_than_allowed_or_in_tools_it_lacks_is_caught():
    with pytest.raises(ExplorerCheckError, match="a plan may hold 0 skills at most, this one 1"):
        check_explorer(symbolic(), max_skills=0)
    rotating = ToolBox([RotateTool()])
    explorer = RandomExplorer(PAINTED_OBJECTS, rotating, 0)
    with pytest.raises(ExplorerCheckError, match=r"the tools do not read the skill 'rotate\("):
        check_explorer(explorer, tools=DEFAULT_TOOLS)


def test_an_explorer_without_reseed_is_named():
    class ProposesOnly:
        def propose(self, context):
            return Proposal(None, ())

    with pytest.raises(ExplorerCheckError, match="ProposesOnly is no ive.agent.types.Explorer: it has no reseed"):
        check_explorer(ProposesOnly())
