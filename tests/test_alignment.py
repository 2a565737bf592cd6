"""The edge-alignment geometry of the tangram tool: outlines from masks, the turn for parallel and anti-parallel
edge pairs, contact and overlap, and a known pair put flush (synthetic masks; no simulator)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ive.perception.polygons import centroid, edges, grown, mask_outline, outline, signed_area
from ive.sim.tangram import SIDE, TANGRAM_SET, tangram_polygons
from ive.tools.alignment import (
    STANDOFF,
    best_alignment,
    contact_length,
    overlap_area,
    rotate,
    wrap,
)

PITCH = 0.001  # m per pixel of the synthetic top view
PIECES = tangram_polygons()


def top_view(polygons: list[np.ndarray], size: int = 400) -> tuple[list[np.ndarray], np.ndarray]:
    """What a camera straight above a flat table sees: each polygon's mask (the pixels whose centre falls
    inside it, as a renderer's segmentation labels them) and the per-pixel points, PITCH apart."""
    from matplotlib.path import Path as Outline

    rows, cols = np.mgrid[0:size, 0:size]
    points = np.stack([(cols - size / 2) * PITCH, (rows - size / 2) * PITCH, np.zeros((size, size))], axis=-1)
    centres = points[..., :2].reshape(-1, 2)
    masks = [Outline(polygon).contains_points(centres).reshape(size, size) for polygon in polygons]
    return masks, points


def test_the_seven_pieces_tile_the_square_at_their_classic_proportions():
    areas = [signed_area(PIECES[kind]) for kind in TANGRAM_SET]
    assert all(a > 0 for a in areas)  # counter-clockwise
    assert sum(areas) == pytest.approx(SIDE**2)
    lengths = {kind: sorted(round(e.length / SIDE, 4) for e in edges(p)) for kind, p in PIECES.items()}
    q = round(math.sqrt(2) / 4, 4)
    assert lengths["small triangle"] == [q, q, 0.5]
    assert lengths["square"] == [q] * 4
    assert lengths["parallelogram"] == [q, q, 0.5, 0.5]
    assert lengths["large triangle"] == [round(1 / math.sqrt(2), 4)] * 2 + [1.0]
    assert all(np.allclose(centroid(p), (0, 0), atol=1e-12) for p in PIECES.values())


@pytest.mark.parametrize("kind", sorted(PIECES))
def test_each_pieces_outline_from_its_mask_has_its_corners_and_edges(kind: str):
    turned = rotate(PIECES[kind], 0.37, (0.0, 0.0))
    (mask,), points = top_view([turned])
    corners = mask_outline(mask)
    assert corners is not None and len(corners) == len(PIECES[kind])
    polygon = outline(mask, points, PITCH)
    assert signed_area(polygon) > 0
    found = sorted(e.length for e in edges(polygon))
    true = sorted(e.length for e in edges(turned))
    assert np.allclose(found, true, atol=3 * PITCH), (found, true)  # corners are found to about a pixel
    assert math.dist(centroid(polygon), centroid(turned)) < 2 * PITCH


def test_growing_a_polygon_moves_every_edge_outward_by_the_distance():
    square = PIECES["square"]
    side = edges(square)[0].length
    assert sorted(e.length for e in edges(grown(square, 0.002))) == pytest.approx([side + 0.004] * 4)
    triangle = PIECES["small triangle"]
    bigger = grown(triangle, 0.003)
    for old, new in zip(edges(triangle), edges(bigger), strict=True):
        assert abs(wrap(old.angle - new.angle)) < 1e-9
        offset = np.dot(np.subtract(new.start, old.start), old.outward)
        assert offset == pytest.approx(0.003)


def test_an_empty_mask_has_no_outline():
    assert mask_outline(np.zeros((20, 20), bool)) is None


def test_the_turn_makes_the_edge_pair_anti_parallel_or_parallel():
    square = PIECES["square"]
    source = rotate(square, 0.5, (0.0, 0.0)) + (0.15, 0.02)
    target = square
    from ive.tools.alignment import alignments

    found = alignments(source, target)
    for kind in (True, False):
        a = next(c for c in found if c.anti_parallel is kind and c.source_edge == 0 and c.target_edge == 2)
        placed_edge, target_edge = edges(a.polygon)[0], edges(target)[2]
        gap = wrap(placed_edge.angle - target_edge.angle - (math.pi if kind else 0.0))
        assert abs(gap) < 1e-9
        assert np.allclose(
            a.polygon, rotate(source, a.rotation, centroid(source)) + np.subtract(a.centre, centroid(source))
        )


def test_contact_and_overlap_of_two_pieces_side_by_side():
    square = PIECES["square"]
    side = edges(square)[0].length
    beside = square + (side + 0.001, 0.0)  # right next to it, 1 mm apart
    assert contact_length(square, beside) == pytest.approx(side, abs=1e-9)
    assert contact_length(square, square + (side + 0.01, 0.0)) == 0.0  # 1 cm apart: no contact
    assert contact_length(square, beside + (0.0, side / 2)) == pytest.approx(side / 2, abs=1e-9)
    assert overlap_area(beside, [square]) < 0.05 * side**2
    assert overlap_area(square + (side / 2, 0.0), [square]) == pytest.approx(side**2 / 2, rel=0.1)


def test_two_small_triangles_are_put_flush_along_their_hypotenuses():
    small = PIECES["small triangle"]
    hypotenuse = max(e.length for e in edges(small))
    source = rotate(small, 2.1, (0.0, 0.0)) + (0.12, -0.08)
    best = best_alignment(source, small)
    assert best is not None
    assert best.contact == pytest.approx(hypotenuse, rel=0.02)  # the longest edge, flush along all of it
    assert best.overlap < 0.02 * signed_area(small)
    assert best.anti_parallel
    together = signed_area(small) * 2 + STANDOFF * hypotenuse  # a square (held STANDOFF apart), nothing sticking out
    hull = cv2.convexHull(np.vstack([small, best.polygon]).astype(np.float32))[:, 0, :]
    assert signed_area(hull) == pytest.approx(together, rel=0.02)


def test_an_obstacle_where_the_best_contact_would_be_sends_the_piece_to_another_edge():
    small = PIECES["small triangle"]
    source = rotate(small, 2.1, (0.0, 0.0)) + (0.12, -0.08)
    free = best_alignment(source, small)
    blocker = PIECES["square"] + np.asarray(centroid(free.polygon))  # sits where the free placement would go
    blocked = best_alignment(source, small, obstacles=[blocker])
    assert blocked is not None and overlap_area(blocked.polygon, [blocker, small]) < 0.02 * signed_area(small)
    assert (blocked.target_edge, blocked.source_edge) != (free.target_edge, free.source_edge) or not np.allclose(
        blocked.centre, free.centre, atol=1e-3
    )


def test_a_placement_planned_from_masks_is_flush_for_the_true_pieces():
    large, medium = PIECES["large triangle"], PIECES["medium triangle"]
    source_true = rotate(medium, -0.8, (0.0, 0.0)) + (0.1, 0.1)
    (mask_s, mask_t), points = top_view([source_true, large])
    seen = outline(mask_s, points, PITCH)
    found = best_alignment(seen, outline(mask_t, points, PITCH))
    assert found is not None
    about = centroid(seen)  # the plan turns the seen outline about its centroid and moves that to `centre`
    placed_true = rotate(source_true, found.rotation, about) + np.subtract(found.centre, about)
    longest = max(e.length for e in edges(medium))  # its hypotenuse, as long as the large one's leg
    assert contact_length(placed_true, large, tolerance=0.005) > 0.9 * longest
    assert overlap_area(placed_true, [large]) < 0.03 * signed_area(medium)
