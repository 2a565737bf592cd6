"""The top-down image the policies see: the top camera's RGB-D re-projected onto the workspace as an orthographic
colour and height map, so that a pixel is a fixed patch of table and a pick or place point is one pixel.

This is how Transporter Networks (Zeng et al. 2020) present a tabletop to a pick-place learner: the camera's
perspective is undone with its depth and camera model, every map pixel covers the same area, and an action's
point maps to a pixel and back by an affine map (`TopDownGrid`). Rows follow x (as the top view's), columns
follow y. Channels: red, green, blue in [0, 1] and height above the table in units of `HEIGHT_SCALE` metres.
Pure NumPy; knows nothing of runs, models or the simulator (it reads a `CameraView`, as a real camera gives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ive.world import DEFAULT_WORKSPACE, CameraView, Workspace

HEIGHT_SCALE = 0.1
"""Metres of height per unit of the height channel (objects here are under 0.1 m tall, stacks of two about it)."""

CHANNELS = 4


@dataclass(frozen=True)
class TopDownGrid:
    """The map's pixels over the workspace: `size` = (rows along x, columns along y)."""

    size: tuple[int, int] = (64, 128)
    workspace: Workspace = DEFAULT_WORKSPACE

    @property
    def pitch(self) -> tuple[float, float]:
        """Metres per pixel along x and along y."""
        ws = self.workspace
        return ((ws.x_max - ws.x_min) / self.size[0], (ws.y_max - ws.y_min) / self.size[1])

    def pixel(self, x: float | np.ndarray, y: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, column) of workspace points, clipped to the map."""
        dx, dy = self.pitch
        rows = np.clip(np.floor((np.asarray(x) - self.workspace.x_min) / dx), 0, self.size[0] - 1).astype(np.int64)
        cols = np.clip(np.floor((np.asarray(y) - self.workspace.y_min) / dy), 0, self.size[1] - 1).astype(np.int64)
        return rows, cols

    def point(self, row: float | np.ndarray, col: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The workspace (x, y) of pixel centres."""
        dx, dy = self.pitch
        return self.workspace.x_min + (np.asarray(row) + 0.5) * dx, self.workspace.y_min + (np.asarray(col) + 0.5) * dy


def topdown(view: CameraView, grid: TopDownGrid = TopDownGrid()) -> np.ndarray:
    """(rows, cols, 4) float32: the highest point seen in each map pixel, its colour and its height.

    Map pixels that no camera pixel falls in (the perspective camera sees the sides of tall objects) take
    the value of their nearest filled neighbour along the row, so the map has no holes.
    """
    directions, origin = _rays(view)
    points = view.depth.reshape(-1, 1).astype(np.float64) * directions + origin
    inside = (
        (points[:, 0] >= grid.workspace.x_min) & (points[:, 0] < grid.workspace.x_max)
        & (points[:, 1] >= grid.workspace.y_min) & (points[:, 1] < grid.workspace.y_max)
    )  # fmt: skip
    points, colours = points[inside], view.rgb.reshape(-1, 3)[inside]
    r, c = grid.pixel(points[:, 0], points[:, 1])
    cell = r * grid.size[1] + c
    z = points[:, 2] - grid.workspace.table_z
    order = np.lexsort((z, cell))  # by cell, then height: the last of each cell is its highest point
    cell, z, colours = cell[order], z[order], colours[order]
    last = np.r_[cell[1:] != cell[:-1], True]
    out = np.full((grid.size[0] * grid.size[1], CHANNELS), np.nan, dtype=np.float32)
    out[cell[last], :3] = colours[last] / 255.0
    out[cell[last], 3] = np.maximum(z[last], 0.0) / HEIGHT_SCALE
    return _fill_holes(out.reshape(grid.size[0], grid.size[1], CHANNELS))


_RAYS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def _rays(view: CameraView) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, the workspace displacement per metre of z-depth, and the camera's origin: a pixel's point is
    ``depth * direction + origin`` (what `CameraView.pixels_to_world` computes, with the camera model's part
    done once per camera)."""
    key = view.intrinsics.tobytes() + view.world_from_camera.tobytes() + np.array(view.shape).tobytes()
    if key not in _RAYS:
        height, width = view.shape
        rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        k = view.intrinsics
        camera = np.stack(
            [(cols.ravel() + 0.5 - k[0, 2]) / k[0, 0], (rows.ravel() + 0.5 - k[1, 2]) / k[1, 1], np.ones(rows.size)],
            axis=1,
        )
        rotation, origin = view.world_from_camera[:3, :3], view.world_from_camera[:3, 3]
        _RAYS[key] = (camera @ rotation.T, origin[None].astype(np.float64))
    return _RAYS[key]


def _fill_holes(image: np.ndarray) -> np.ndarray:
    """Replace NaN pixels by the nearest filled pixel in the same row (then column), in place."""
    for axis in (1, 0):
        empty = np.isnan(image[..., 0])
        if not empty.any():
            break
        moved = np.moveaxis(image, axis, 1)
        holes = np.moveaxis(empty, axis, 1)
        index = np.where(~holes, np.arange(holes.shape[1])[None], 0)
        np.maximum.accumulate(index, axis=1, out=index)
        filled = np.take_along_axis(moved, index[..., None].repeat(CHANNELS, axis=-1), axis=1)
        moved[holes] = filled[holes]
    return np.nan_to_num(image, nan=0.0)
