"""The camera views as the page draws and clicks them: the labelled grid's geometry, pixels to table points,
the object under a pixel, and frames rendered from recorded poses when a run saved none.

The grid is drawn by the page over each image (SVG), from lines and labels projected here through
the view's camera model (`ive.world.CameraView.world_to_pixels`, as `ive.sim.grid_overlay` draws
it), in the simulator's image pixels: the views a person sees are the same cameras at a larger size, so
the grid scales with them, and clicks are read back in the simulator's pixels, where perception works.
A click or a drag's end becomes a point of the table plane by intersecting the pixel's ray with it;
what a click falls on is read from the view's segmentation image, the same masks perception uses.
Nothing here knows of HTTP.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image

from ive.runs.config import ExploreConfig
from ive.runs.recorder import set_poses
from ive.runs.store import PoseRecord
from ive.world import (
    BACKGROUND_ID,
    GRID_COLUMNS,
    GRID_ROWS,
    CameraView,
    Observation,
    RendersViews,
    Workspace,
    resize_view,
)


def grid_geometry(view: CameraView, workspace: Workspace) -> dict[str, Any]:
    """The A1..E10 grid over `view` in its image pixels: ``{"width", "height", "lines": [[x1, y1, x2, y2]],
    "labels": [{"cell", "x", "y", "size"}]}`` (x to the right, y down, as SVG reads them)."""
    height, width = view.shape
    dx, dy = workspace.cell_size
    lines = []
    for i in range(len(GRID_ROWS) + 1):
        x = workspace.x_min + i * dx
        lines.append(_segment(view, (x, workspace.y_min), (x, workspace.y_max), workspace.table_z))
    for j in range(GRID_COLUMNS + 1):
        y = workspace.y_min + j * dy
        lines.append(_segment(view, (workspace.x_min, y), (workspace.x_max, y), workspace.table_z))
    labels = []
    for cell in workspace.cells():
        x_lo, x_hi, y_lo, y_hi = workspace.cell_bounds(cell)
        col, row = _pixel(view, (x_lo + dx * 0.12, y_lo + dy * 0.1), workspace.table_z)
        corners = [_pixel(view, c, workspace.table_z) for c in ((x_lo, y_lo), (x_hi, y_hi))]
        size = max(3.0, 0.24 * min(abs(corners[0][0] - corners[1][0]), abs(corners[0][1] - corners[1][1])))
        labels.append({"cell": cell, "x": round(col, 2), "y": round(row, 2), "size": round(size, 2)})
    return {"width": width, "height": height, "lines": lines, "labels": labels}


def _pixel(view: CameraView, xy: tuple[float, float], z: float) -> tuple[float, float]:
    rows, cols = view.world_to_pixels(np.array([[xy[0], xy[1], z]]))
    return float(cols[0]) + 0.5, float(rows[0]) + 0.5


def _segment(view: CameraView, a: tuple[float, float], b: tuple[float, float], z: float) -> list[float]:
    (xa, ya), (xb, yb) = _pixel(view, a, z), _pixel(view, b, z)
    return [round(xa, 2), round(ya, 2), round(xb, 2), round(yb, 2)]


def table_point(view: CameraView, x: float, y: float, z: float = 0.0) -> tuple[float, float]:
    """The point of the table plane (height `z`) seen at image point (`x`, `y`) (pixels, SVG axes:
    ``x = column + 0.5`` at a pixel's centre), as workspace (x, y) metres."""
    ray = np.linalg.inv(view.intrinsics) @ np.array([x, y, 1.0])
    rotation, origin = view.world_from_camera[:3, :3], view.world_from_camera[:3, 3]
    direction = rotation @ ray
    if abs(direction[2]) < 1e-12:
        raise ValueError("that pixel looks along the table and meets it nowhere")
    t = (z - origin[2]) / direction[2]
    point = origin + t * direction
    return float(point[0]), float(point[1])


def object_at(observation: Observation, view_name: str, x: float, y: float) -> str | None:
    """The object seen at image point (`x`, `y`) of view `view_name` (its segmentation), or None for none."""
    view = observation.view(view_name)
    height, width = view.shape
    row, col = int(np.floor(y)), int(np.floor(x))
    if not (0 <= row < height and 0 <= col < width):
        return None
    found = int(view.segmentation[row, col])
    if found == BACKGROUND_ID:
        return None
    names = {object_id: name for name, object_id in observation.objects.items()}
    return names.get(found)


def locate(observation: Observation, view_name: str, x: float, y: float, workspace: Workspace) -> dict[str, Any]:
    """What a click at (`x`, `y`) of a view points at: ``{"object", "xy", "cell"}`` (cell None off the grid)."""
    view = observation.view(view_name)
    point = table_point(view, x, y, workspace.table_z)
    return {
        "object": object_at(observation, view_name, x, y),
        "xy": [round(point[0], 4), round(point[1], 4)],
        "cell": workspace.cell_at(*point),
    }


def png(rgb: np.ndarray) -> bytes:
    """`rgb` as PNG bytes, compressed lightly: the page waits for them, the disk does not keep them."""
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


class PoseRenderer:
    """Renders a run's scenes from recorded poses, for runs that saved no frames and for the grid's camera
    models: a world of the run's config built on first use, used under a lock (one physics client)."""

    def __init__(self, config: ExploreConfig) -> None:
        self.config = config
        self._world: Any = None
        self._lock = threading.Lock()
        self.error = ""

    def _built(self) -> Any:
        if self._world is None:
            from ive.methods import make_world

            self._world = make_world(self.config.world, self.config.seed)
        return self._world

    def views(self, poses: Mapping[str, PoseRecord], size: tuple[int, int]) -> dict[str, CameraView] | None:
        """The views of the scene at `poses` rendered at `size` (height, width), what a person is shown: by the
        world at that size where it can (`ive.world.RendersViews`), else resampled; None if no world builds."""
        with self._lock:
            try:
                world = self._built()
                set_poses(world, poses)
                if isinstance(world, RendersViews):
                    return dict(world.render_views(size))
                return {name: resize_view(view, size) for name, view in world.observe().views.items()}
            except Exception as error:  # as `observation`: a world this machine cannot build
                self.error = f"{type(error).__name__}: {error}"
                return None

    def observation(self, poses: Mapping[str, PoseRecord] | None = None) -> Observation | None:
        """The views of the scene at `poses` (the world's first layout if None); None if no world can be built."""
        with self._lock:
            try:
                world = self._built()
                if poses:
                    set_poses(world, poses)
                return world.observe()
            except Exception as error:  # a run of a world this machine cannot build: no grid, no renders
                self.error = f"{type(error).__name__}: {error}"
                return None

    @property
    def workspace(self) -> Workspace:
        world = self._built()
        return world.workspace

    def close(self) -> None:
        with self._lock:
            if self._world is not None:
                self._world.close()
                self._world = None
