"""The scene as text, for a model that cannot see: what the two camera views show, measured by perception.

A text-only model (``--scene-as-text``, `ive.methods.LoopAgent.scene_as_text`) is sent this in place
of the camera views. The Scene Describer gets the measured geometry only (where each object is, its
size and height, which pairs are close or overlap), so it still judges Stacked On and Near itself;
the Explorer and the Verifier get where each object is, the grid cells the objects occupy (what the
grid overlay image shows) and the scene graph perception reads (what the images show of the
relations). Left, right, front and behind are those of the images (`ive.world.DIRECTIONS`): row A of
the grid is the table's back edge, row E its front edge, nearest the front camera.

It reads `ive.world.Observation` through `ive.perception` and fills the ``scene_as_text*`` templates;
it knows nothing of simulators or models.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ive.perception import ObjectGeometry, Perception, bbox_gap, perceive, relations_from
from ive.world import DEFAULT_WORKSPACE, Observation, Workspace

from .prompting import render

CLOSE_CM = 5.0
"""Pairs of objects closer than this (cm, between their footprints' bounding boxes) are listed for the describer."""

CELL_REACH_M = 0.01
"""An object is over a grid cell besides its centre's when its footprint's box reaches this far (m) into it."""


@dataclass(frozen=True)
class SceneText:
    """Writes an observation as text for a text-only model (see the module docstring).

    Attributes:
        objects: the scene's object names, in the order the text lists them.
        workspace: the table region and its grid (cells A1..E10).
        close_cm: the describer is told of pairs closer than this many centimetres.
    """

    objects: Sequence[str]
    workspace: Workspace = DEFAULT_WORKSPACE
    close_cm: float = CLOSE_CM

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        if not self.close_cm > 0:
            raise ValueError(f"close_cm must be positive, got {self.close_cm}")

    def geometry(self, observation: Observation) -> str:
        """The describer's scene: each object's place, size and height, and the close or overlapping pairs."""
        perception = perceive(observation, self.workspace)
        return render(
            "scene_as_text_describer",
            table=self._table(),
            object_places=self._places(perception),
            close_cm=f"{self.close_cm:g}",
            close_pairs=self._pairs(perception),
        )

    def scene(self, observation: Observation) -> str:
        """The explorer's and verifier's scene: each object's place, the occupied cells, the perceived graph."""
        perception = perceive(observation, self.workspace)
        occupied = [cell for cell in self.workspace.cells() if cell in self._occupied(perception)]
        return render(
            "scene_as_text",
            table=self._table(),
            object_places=self._places(perception),
            occupied_cells=", ".join(occupied) if occupied else "none",
            perceived_scene_graph=relations_from(perception, self.objects).to_text(),
        )

    # --- the blocks -------------------------------------------------------------------------------

    def _table(self) -> str:
        ws = self.workspace
        width, depth = (ws.y_max - ws.y_min) * 100, (ws.x_max - ws.x_min) * 100
        cell_depth, cell_width = (side * 100 for side in ws.cell_size)
        return (
            f"Positions are in cm from the table's left edge (column 1) and from its back edge (row A); the table is "
            f"{width:.0f} cm wide and {depth:.0f} cm deep, each grid cell {cell_width:.0f} x {cell_depth:.0f} cm."
        )

    def _places(self, perception: Perception) -> str:
        return "\n".join(self._place(perception.objects.get(name), name) for name in self.objects)

    def _place(self, seen: ObjectGeometry | None, name: str) -> str:
        if seen is None or not seen.visible:
            return f"- {name}: not seen from above (hidden under another object, or off the table)"
        ws = self.workspace
        x, y = seen.mask_midpoint
        cells = self._cells_of(seen)
        centre = ws.cell_at(x, y)
        where = f"in cell {centre}" if centre else "off the grid"
        others = [cell for cell in cells if cell != centre]
        if others:
            where += f" (also over {', '.join(others)})"
        depth, width = (side * 100 for side in seen.size)
        return (
            f"- {name}: {where}; centre {(y - ws.y_min) * 100:.0f} cm from the left, {(x - ws.x_min) * 100:.0f} cm "
            f"from the back; {width:.0f} x {depth:.0f} cm; top {(seen.top_height - ws.table_z) * 100:.1f} cm above "
            "the table"
        )

    def _pairs(self, perception: Perception) -> str:
        seen = [g for name in self.objects if (g := perception.objects.get(name)) is not None and g.visible]
        lines = [self._pair(a, b) for i, a in enumerate(seen) for b in seen[i + 1 :]]
        return "\n".join(line for line in lines if line) or "(none)"

    def _pair(self, a: ObjectGeometry, b: ObjectGeometry) -> str:
        shared = int((a.footprint & b.footprint).sum())
        if shared:
            overlap = shared / max(1, min(a.footprint_count, b.footprint_count))
            higher, lower = (a, b) if a.top_height >= b.top_height else (b, a)
            rise = (higher.top_height - lower.top_height) * 100
            return (
                f"- {a.name} and {b.name}: footprints overlap ({overlap:.0%} of the smaller); the {higher.name}'s top "
                f"is {rise:.1f} cm above the {lower.name}'s"
            )
        gap = bbox_gap(a, b) * 100
        return f"- {a.name} and {b.name}: {gap:.1f} cm apart" if gap < self.close_cm else ""

    def _occupied(self, perception: Perception) -> set[str]:
        cells: set[str] = set()
        for name in self.objects:
            seen = perception.objects.get(name)
            if seen is not None and seen.visible:
                cells.update(self._cells_of(seen))
        return cells

    def _cells_of(self, seen: ObjectGeometry) -> Sequence[str]:
        """The grid cells the object is over, in grid order: its centre's, and those its footprint's box reaches
        `CELL_REACH_M` into."""
        centre = self.workspace.cell_at(*seen.mask_midpoint)
        return [
            cell
            for cell in self.workspace.cells()
            if cell == centre or _reaches(self.workspace.cell_bounds(cell), seen.bbox, CELL_REACH_M)
        ]


def _reaches(cell: tuple[float, float, float, float], box: tuple[float, float, float, float], depth: float) -> bool:
    """Whether an (x_lo, x_hi, y_lo, y_hi) box reaches at least `depth` into a cell along both axes."""
    return min(cell[1], box[1]) - max(cell[0], box[0]) >= depth and min(cell[3], box[3]) - max(cell[2], box[2]) >= depth
