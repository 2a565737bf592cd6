"""The paper's ablation baselines as Explorers: the random tool selector and the rule-based explorer.

They plug into the same loop as the IVE modules (paper, Figure 6); nothing here knows about
simulators or models, and neither names a tool: both ask the run's `ToolBox`.

- `RandomExplorer` (``--agent random``): one uniformly random skill per cycle, no planning: a
  uniform tool, a uniform object, uniform arguments (`ToolBox.sample`).
- `RuleExplorer` (``--explorer rule``): rules generate the target graph (one random change to the
  current graph, of those the tool box can make: put a random object On, Near or away from another, or,
  with a tool box that aligns pieces, against it), and the skill writer turns the change into a skill of
  the tool box whose effect makes it (`ToolBox.achieving`), as the paper's rule-based variant keeps the
  model for writing skills.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.agent.types import ExplorerContext, Proposal
from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.scene.stacks import is_topmost, top_of_stack
from ive.tools import DEFAULT_TOOLS, Beside, Cleared, OnTop, Skill, ToolBox, Touching

CHANGES = {"stack": OnTop, "near": Beside, "away": Cleared, "touch": Touching}
"""The rule explorer's changes to a graph, and the effect a skill must have to make each; it draws among those
its tool box has a skill for (``touch``: the tangram's align)."""


class RandomExplorer:
    """The random tool selector: uniform random skills, one per cycle, no imagination."""

    name = "random"

    def __init__(self, objects: Sequence[str], tools: ToolBox = DEFAULT_TOOLS, seed: int = 0) -> None:
        self.objects = tuple(objects)
        self.tools = tools
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: Sequence[int] | int) -> None:
        self.rng = np.random.default_rng(seed)

    def propose(self, context: ExplorerContext) -> Proposal:
        return Proposal(None, (self.random_skill(),), "uniformly random skill")

    def random_skill(self) -> Skill:
        return self.tools.sample(self.objects, self.rng)


class RuleExplorer:
    """Rule-based explorer: a rule picks the target graph, a skill writer turns it into skills."""

    name = "rule"

    def __init__(self, objects: Sequence[str], seed: int = 0, tools: ToolBox = DEFAULT_TOOLS) -> None:
        self.objects = tuple(objects)
        self.tools = tools
        self.rng = np.random.default_rng(seed)
        some = self.objects[0] if self.objects else ""
        self.changes = tuple(c for c in CHANGES if tools.achieving(CHANGES[c], some, self.objects))
        """The changes the tool box can make (the tangram's: away and touch, no stack nor beside)."""

    def reseed(self, seed: Sequence[int] | int) -> None:
        self.rng = np.random.default_rng(seed)

    def propose(self, context: ExplorerContext) -> Proposal:
        current = context.current
        movable = [n for n in current.nodes if is_topmost(current, n)]
        if len(current.nodes) < 2 or not movable:
            return Proposal(None, (), "no object can move", ("nothing to propose",))
        moved = movable[int(self.rng.integers(len(movable)))]
        others = [n for n in current.nodes if n != moved]
        other = others[int(self.rng.integers(len(others)))]
        change = self.changes[int(self.rng.integers(len(self.changes)))]
        if change == "stack" and top_of_stack(current, other) == moved:
            change = "near"  # `moved` already tops the stack through `other`: stacking changes nothing
        skill = self.write_skill(current, moved, other, change)
        if skill is None:  # the tool box has no skill for this change: try the others in turn
            for change in self.changes:
                if (skill := self.write_skill(current, moved, other, change)) is not None:
                    break
        if skill is None:
            return Proposal(None, (), f"no tool moves {moved} on, near or away from {other}", ("nothing to propose",))
        desired = self.target_graph(current, moved, other, change)
        return Proposal(desired, (skill,), f"rule: {change} {moved} / {other}")

    @staticmethod
    def target_graph(current: SceneGraph, moved: str, other: str, change: str) -> SceneGraph:
        kept = [e for e in current.edges if moved not in (e.subject, e.object)]
        if change == "stack":
            kept.append(Relation(moved, STACKED_ON, top_of_stack(current, other)))
        elif change in ("near", "touch"):
            kept.append(Relation(moved, NEAR, other))
        return current.with_edges(kept)

    def write_skill(self, current: SceneGraph, moved: str, other: str, change: str) -> Skill | None:
        """A skill of the tool box that makes `change` (a random one where several do), or None."""
        target = None if change == "away" else other
        options = self.tools.achieving(CHANGES[change], moved, current.nodes, target)
        if len(options) <= 1:
            return options[0] if options else None
        return options[int(self.rng.integers(len(options)))]
