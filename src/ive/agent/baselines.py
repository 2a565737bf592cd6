"""The paper's ablation baselines as Explorers: the random tool selector and the rule-based explorer.

They plug into the same loop as the IVE modules (paper, Figure 6); nothing here knows about
simulators or models.

- `RandomExplorer` (``--agent random``): one uniformly random skill per cycle, no planning: a
  uniform tool, a uniform object, uniform arguments.
- `RuleExplorer` (``--explorer rule``): rules generate the target graph (one random change to the
  current graph: put a random object On, Near or away from another), and the skill writer turns the
  change into skills, as the paper's rule-based variant keeps the model for writing skills.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.agent.symbolic import is_topmost, top_of_stack
from ive.agent.types import ExplorerContext, Proposal
from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.tools.skills import DEFAULT_TOOLS, RELATIONS, Skill, ToolRegistry
from ive.world import DEFAULT_WORKSPACE

_DIRECTIONS = tuple(r for r in RELATIONS if r != STACKED_ON)


class RandomExplorer:
    """The random tool selector: uniform random skills, one per cycle, no imagination."""

    name = "random"

    def __init__(self, objects: Sequence[str], tools: ToolRegistry = DEFAULT_TOOLS, seed: int = 0) -> None:
        self.objects = tuple(objects)
        self.tools = {spec.name for spec in tools.specs}
        self.rng = np.random.default_rng(seed)

    def reseed(self, seed: Sequence[int] | int) -> None:
        self.rng = np.random.default_rng(seed)

    def propose(self, context: ExplorerContext) -> Proposal:
        return Proposal(None, (self.random_skill(),), "uniformly random skill")

    def random_skill(self) -> Skill:
        tool = sorted(self.tools)[int(self.rng.integers(len(self.tools)))]
        obj = self._pick(self.objects)
        if tool == "relation":
            target = self._pick([o for o in self.objects if o != obj])
            return Skill("relation", obj, (self._pick(RELATIONS), target))
        if tool == "grid":
            return Skill("grid", obj, (self._pick(DEFAULT_WORKSPACE.cells()),))
        return Skill("arrange", obj)

    def _pick(self, options: Sequence[str]) -> str:
        return options[int(self.rng.integers(len(options)))]


class RuleExplorer:
    """Rule-based explorer: a rule picks the target graph, a skill writer turns it into skills."""

    name = "rule"

    def __init__(self, objects: Sequence[str], seed: int = 0) -> None:
        self.objects = tuple(objects)
        self.rng = np.random.default_rng(seed)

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
        change = ("stack", "near", "away")[int(self.rng.integers(3))]
        if change == "stack" and top_of_stack(current, other) == moved:
            change = "near"  # `moved` already tops the stack through `other`: stacking changes nothing
        desired = self.target_graph(current, moved, other, change)
        skill = self.write_skill(current, moved, other, change)
        return Proposal(desired, (skill,), f"rule: {change} {moved} / {other}")

    @staticmethod
    def target_graph(current: SceneGraph, moved: str, other: str, change: str) -> SceneGraph:
        kept = [e for e in current.edges if moved not in (e.subject, e.object)]
        if change == "stack":
            kept.append(Relation(moved, STACKED_ON, top_of_stack(current, other)))
        elif change == "near":
            kept.append(Relation(moved, NEAR, other))
        return current.with_edges(kept)

    def write_skill(self, current: SceneGraph, moved: str, other: str, change: str) -> Skill:
        if change == "stack":
            return Skill("relation", moved, (STACKED_ON, other))
        if change == "near":
            return Skill("relation", moved, (_DIRECTIONS[int(self.rng.integers(len(_DIRECTIONS)))], other))
        return Skill("arrange", moved)
