"""The labelled region grid A1..E10 drawn over the top camera view, for the model prompts.

Rows ``A``..``E`` run along x (A nearest the robot, from `Workspace.x_min`), columns ``1``..``10``
along y (from `Workspace.y_min`), as in the paper's Region-Based Placement tool. Lines are placed
through the camera model (`CameraView.world_to_pixels`), so any top camera works. This module
knows nothing of PyBullet or agents; it draws with Pillow.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ive.world import DEFAULT_WORKSPACE, GRID_COLUMNS, GRID_ROWS, CameraView, Workspace

LINE_RGB = (255, 255, 255)
LABEL_RGB = (255, 255, 0)


GRID_MIN_HEIGHT = 512
"""The grid overlay is drawn at least this many pixels tall (a small view is enlarged a whole number of
times), so that a model can read its cell labels; lines and label outlines are 1 pixel per 512 rows."""


def grid_overlay(view: CameraView, workspace: Workspace = DEFAULT_WORKSPACE, scale: int | None = None) -> np.ndarray:
    """The view's RGB enlarged `scale` times with grid lines and cell labels; (H*scale, W*scale, 3) uint8.

    `scale` None enlarges a view shorter than `GRID_MIN_HEIGHT` to at least that height (the simulator's
    128 x 256 four times, to 512 x 1024) and leaves a larger one (a model's ``--image-size`` view) as it is.
    Labels are sized to the cells and lines and outlines to the image, so the overlay reads alike at any size.
    """
    height, width = view.shape
    if scale is None:
        scale = max(1, math.ceil(GRID_MIN_HEIGHT / height))
    if scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    image = Image.fromarray(view.rgb).resize((width * scale, height * scale), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(image)
    line = max(1, round(height * scale / GRID_MIN_HEIGHT))
    dx, dy = workspace.cell_size
    for i in range(len(GRID_ROWS) + 1):
        x = workspace.x_min + i * dx
        draw.line(_segment(view, (x, workspace.y_min), (x, workspace.y_max), scale), fill=LINE_RGB, width=line)
    for j in range(GRID_COLUMNS + 1):
        y = workspace.y_min + j * dy
        draw.line(_segment(view, (workspace.x_min, y), (workspace.x_max, y), scale), fill=LINE_RGB, width=line)
    font = _font(max(8, int(min(dx, dy) * 0.3 * _pixels_per_metre(view, workspace) * scale)))
    for cell in workspace.cells():
        x_lo, _, y_lo, _ = workspace.cell_bounds(cell)
        row, col = _pixel(view, (x_lo + dx * 0.12, y_lo + dy * 0.1), scale)
        draw.text((col, row), cell, fill=LABEL_RGB, font=font, stroke_width=line, stroke_fill=(0, 0, 0))
    return np.asarray(image)


def save_grid_overlay(
    view: CameraView, path: str | Path, workspace: Workspace = DEFAULT_WORKSPACE, scale: int | None = None
) -> Path:
    path = Path(path)
    Image.fromarray(grid_overlay(view, workspace, scale)).save(path, optimize=True)
    return path


def _pixel(view: CameraView, xy: tuple[float, float], scale: int) -> tuple[float, float]:
    rows, cols = view.world_to_pixels(np.array([[xy[0], xy[1], 0.0]]))
    return (float(rows[0]) + 0.5) * scale, (float(cols[0]) + 0.5) * scale


def _segment(view: CameraView, a: tuple[float, float], b: tuple[float, float], scale: int) -> list[tuple[float, float]]:
    (ra, ca), (rb, cb) = _pixel(view, a, scale), _pixel(view, b, scale)
    return [(ca, ra), (cb, rb)]


def _pixels_per_metre(view: CameraView, workspace: Workspace) -> float:
    rows, _ = view.world_to_pixels(np.array([[workspace.x_min, 0, 0], [workspace.x_max, 0, 0]]))
    return abs(float(rows[1] - rows[0])) / (workspace.x_max - workspace.x_min)


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has no sized default font
        return ImageFont.load_default()
