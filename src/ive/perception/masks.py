"""Binary-mask operations on images, in NumPy only: erosion, a distance transform, convex filling.

Pure array code: nothing here knows about cameras, objects or robots.
"""

from __future__ import annotations

import numpy as np


def erode(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """Erode `mask` `steps` times by a 3 x 3 square (pixels beyond the image count as False)."""
    current = np.asarray(mask, dtype=bool)
    for _ in range(steps):
        current = _erode_once(current)
    return current


def _erode_once(mask: np.ndarray) -> np.ndarray:
    padded = np.pad(mask, 1, constant_values=False)
    h, w = mask.shape
    out = mask.copy()
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            out &= padded[dr : dr + h, dc : dc + w]
    return out


def clearance(mask: np.ndarray, max_steps: int = 64) -> np.ndarray:
    """Chessboard distance transform: for each True pixel, how many 3 x 3 erosions it survives, plus one.

    A pixel with value k has a (2k - 1)-pixel square of True pixels centred on it, so placing an
    object of half-size r pixels there needs a value above r. Capped at `max_steps` (cost
    O(max_steps * H * W)); pixels beyond the image count as not free.
    """
    current = np.asarray(mask, dtype=bool)
    distance = np.zeros(current.shape, dtype=np.int32)
    for _ in range(max_steps):
        if not current.any():
            break
        distance += current
        current = _erode_once(current)
    return distance


def fill_convex(mask: np.ndarray) -> np.ndarray:
    """The convex hull of a mask's pixels, filled (an object's whole footprint from its visible part)."""
    rows, cols = np.nonzero(mask)
    if len(rows) < 3:
        return np.asarray(mask, dtype=bool).copy()
    hull = _hull(_row_extremes(rows, cols))
    if len(hull) < 3:
        return np.asarray(mask, dtype=bool).copy()
    r_lo, r_hi, c_lo, c_hi = rows.min(), rows.max(), cols.min(), cols.max()
    rr, cc = np.mgrid[r_lo : r_hi + 1, c_lo : c_hi + 1]
    inside = np.ones(rr.shape, dtype=bool)
    for (r0, c0), (r1, c1) in zip(hull, np.roll(hull, -1, axis=0), strict=True):
        # counter-clockwise hull in (row, col): keep points on the left of (or on) every edge
        inside &= (r1 - r0) * (cc - c0) - (c1 - c0) * (rr - r0) >= -0.5
    out = np.asarray(mask, dtype=bool).copy()
    out[r_lo : r_hi + 1, c_lo : c_hi + 1] |= inside
    return out


def _row_extremes(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The leftmost and rightmost pixel of every row (row-major `np.nonzero` order), sorted: the only
    pixels that can be hull vertices, so the hull costs O(rows), not O(pixels)."""
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    ends = np.r_[starts[1:], len(rows)] - 1
    points = np.concatenate([np.stack([rows[starts], cols[starts]], 1), np.stack([rows[ends], cols[ends]], 1)])
    return np.unique(points, axis=0).astype(np.float64)


def _hull(points: np.ndarray) -> np.ndarray:
    """Andrew's monotone chain on sorted unique points; vertices in order, no repeats."""

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for p in points:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in points[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def dilate(mask: np.ndarray, steps: int = 1) -> np.ndarray:
    """Dilate `mask` `steps` times by a 3 x 3 square."""
    current = np.asarray(mask, dtype=bool)
    for _ in range(steps):
        padded = np.pad(current, 1, constant_values=False)
        h, w = current.shape
        grown = current.copy()
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                grown |= padded[dr : dr + h, dc : dc + w]
        current = grown
    return current
