"""The Region-Based Placement tool: ``move(obj_a, GRID_ID)`` onto a cell of the A1..E10 grid (paper, Appendix).

Place: the cell centre if the object fits there, else the nearest free spot inside the cell
(`ive.perception.drop_points.cell_drop`); *nothing free* when it fits nowhere in the cell. Check:
the object's mask midpoint lies in the cell.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ive.perception import DropPoint, ObjectGeometry, Perception, cell_drop
from ive.tools.outcomes import Failure, FailureKind
from ive.tools.skills import CellParam, ObjectParam, Skill, ToolSpec
from ive.tools.tool import AtPoint, Effect, Tool
from ive.world import DEFAULT_WORKSPACE, Workspace

GRID_TOOL = ToolSpec(
    name="grid",
    verb="move",
    params=(ObjectParam("obj_a"), CellParam("GRID_ID")),
    description=("Moves an object to a grid location on the image.",),
    example=("blue ball", "B3"),
)

CANDIDATE_CELLS = 12
"""How many cells (drawn at random) an imagining explorer considers per object and step."""


class GridTool(Tool):
    """``move(obj_a, GRID_ID)``: put an object in a cell of the region grid over `workspace`."""

    def __init__(self, workspace: Workspace = DEFAULT_WORKSPACE, candidate_cells: int = CANDIDATE_CELLS) -> None:
        self.workspace = workspace
        self.candidate_cells = candidate_cells

    @property
    def spec(self) -> ToolSpec:
        return GRID_TOOL

    def place(
        self, perception: Perception, moved: ObjectGeometry, skill: Skill, rng: np.random.Generator
    ) -> DropPoint | Failure:
        return place_in_cell(perception, moved, skill)

    def check(self, before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> Failure | str | None:
        return check_cell(before, after, skill, plan)

    def effect(self, skill: Skill) -> Effect:
        return AtPoint(self.workspace.cell_center(skill.args[0]))

    def skills(self, obj: str, objects: Sequence[str]) -> list[Skill]:
        return [self.spec.skill(obj, cell) for cell in self.workspace.cells()]

    def candidates(self, obj: str, objects: Sequence[str], rng: np.random.Generator) -> list[Skill]:
        cells = self.workspace.cells()
        chosen = rng.choice(len(cells), size=min(self.candidate_cells, len(cells)), replace=False)
        return [self.spec.skill(obj, cells[i]) for i in sorted(chosen)]


def place_in_cell(perception: Perception, moved: ObjectGeometry, skill: Skill) -> DropPoint | Failure:
    """Region-Based Placement: the cell centre, or a free spot inside the cell."""
    cell = skill.args[0] if skill.args else ""
    if cell not in perception.workspace.cells():
        return Failure(FailureKind.BAD_SKILL, f"expected a grid cell A1..E10, got {skill}")
    drop = cell_drop(perception, moved, cell)
    if drop is None:
        return Failure(FailureKind.NOTHING_FREE, f"no free spot in cell {cell} for {skill.obj!r}")
    return drop


def check_cell(before: Perception, after: Perception, skill: Skill, plan: DropPoint) -> str | None:
    """The moved object's mask midpoint lies in the cell."""
    x, y = after.objects[skill.obj].mask_midpoint
    cell = after.workspace.cell_at(x, y)
    return None if cell == skill.args[0] else f"{skill.obj!r} ended in {cell or 'no cell'} at ({x:.3f}, {y:.3f})"
