"""Perception from depth, masks and the camera model: geometry, the agent's relations, drop points.

Scenes here are rendered synthetically (axis-aligned boxes seen by a near-orthographic top camera
built like the simulator's), so these tests need no simulator.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ive.perception import (
    CELL_MARGIN,
    DETAILED_RELATIONS,
    DROP_OFFSET,
    PLACE_GAP,
    RELATION_OFFSET,
    RESOLUTIONS,
    TOUCH_MARGIN,
    arrange_drop,
    cell_drop,
    describe_relations,
    detailed_relations_from,
    perceive,
    project,
    rests_over,
    side_drop,
    side_nominal,
    side_window,
    stack_drop,
)
from ive.perception.masks import _hull, _row_extremes, clearance, dilate, erode, fill_convex
from ive.scene.graph import NEAR, STACKED_ON, Relation, SceneGraph
from ive.world import BACKGROUND_ID, DEFAULT_WORKSPACE, CameraView, Observation, Workspace

H, W, HEIGHT = 128, 256, 10.0
F = H * HEIGHT / 0.5  # 0.5 m of x over 128 rows, like the simulator's top camera


def top_camera() -> tuple[np.ndarray, np.ndarray]:
    k = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]], axis=1)
    pose[:3, 3] = (0.5, 0.0, HEIGHT)
    return k, pose


def render(boxes: dict[str, tuple[float, float, float, float, float]], frames: dict | None = None) -> Observation:
    """Boxes name -> (x0, x1, y0, y1, z_top); frames name -> (x0, x1, y0, y1, z_top, wall): hollow squares."""
    k, pose = top_camera()
    rows, cols = np.mgrid[0:H, 0:W]
    rays = np.stack([(cols + 0.5 - W / 2) / F, (rows + 0.5 - H / 2) / F, np.ones((H, W))], axis=-1) @ pose[:3, :3].T
    depth = np.full((H, W), HEIGHT, dtype=np.float32)
    seg = np.full((H, W), BACKGROUND_ID, dtype=np.int32)
    shapes = [(n, b, None) for n, b in boxes.items()] + [(n, f[:5], f[5]) for n, f in (frames or {}).items()]
    ids = {name: i for i, (name, _, _) in enumerate(shapes)}
    for name, (x0, x1, y0, y1, z), wall in sorted(shapes, key=lambda s: -s[1][4]):
        s = HEIGHT - z
        x, y = 0.5 + s * rays[..., 0], s * rays[..., 1]
        inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        if wall is not None:
            inside &= ~((x >= x0 + wall) & (x <= x1 - wall) & (y >= y0 + wall) & (y <= y1 - wall))
        hit = inside & (seg == BACKGROUND_ID)
        seg[hit], depth[hit] = ids[name], s
    view = CameraView("top", np.zeros((H, W, 3), np.uint8), depth, seg, k, pose)
    return Observation({"top": view}, ids)


BLOCK = (0.40, 0.48, -0.10, -0.02, 0.04)
PITCH = 0.5 / H


# --- masks ----------------------------------------------------------------------------------------


def test_erosion_dilation_and_clearance_of_a_square():
    mask = np.zeros((20, 20), bool)
    mask[5:15, 5:15] = True
    assert erode(mask).sum() == 64 and dilate(mask).sum() == 144
    d = clearance(mask)
    assert d.max() == 5 and d[9, 9] == 5 and d[5, 5] == 1 and d[0, 0] == 0


def test_convex_fill_covers_a_rings_hole_and_keeps_its_outline():
    ring = np.zeros((20, 20), bool)
    ring[5:15, 5:15] = True
    ring[8:12, 8:12] = False
    filled = fill_convex(ring)
    assert filled.sum() == 100 and filled[5:15, 5:15].all()


# --- geometry --------------------------------------------------------------------------------------


def test_object_geometry_comes_from_depth_and_masks():
    perception = perceive(render({"block": BLOCK}))
    g = perception.geometry("block")
    assert g.visible and g.top_height == pytest.approx(0.04, abs=1e-4)
    assert np.allclose(g.bbox, BLOCK[:4], atol=1.5 * PITCH)
    assert np.allclose(g.mask_midpoint, (0.44, -0.06), atol=PITCH)
    x, y, z = g.pick_point
    assert BLOCK[0] < x < BLOCK[1] and BLOCK[2] < y < BLOCK[3] and z == pytest.approx(0.04, abs=1e-4)
    assert np.allclose((x, y), g.mask_midpoint, atol=2 * PITCH)
    assert perception.pixel_pitch == pytest.approx(PITCH, rel=0.01)


def test_ground_is_the_table_outside_objects():
    perception = perceive(render({"block": BLOCK}))
    assert perception.ground.sum() == H * W - perception.geometry("block").pixel_count
    free = perception.free_space(ignore=["block"])
    assert free.sum() == perception.in_workspace.sum()


def test_a_covered_object_is_seen_as_partly_hidden_and_an_absent_one_as_invisible():
    obs = render({"base": (0.40, 0.56, 0.0, 0.16, 0.03), "top": (0.44, 0.52, 0.04, 0.12, 0.07)})
    perception = perceive(obs)
    assert perception.geometry("base").covered_fraction == pytest.approx(0.25, abs=0.05)
    assert perception.geometry("top").covered_fraction == pytest.approx(0.0, abs=0.01)
    hidden = render({"big": (0.40, 0.56, 0.0, 0.16, 0.07), "small": (0.45, 0.50, 0.05, 0.10, 0.03)})
    assert not perceive(hidden).geometry("small").visible


def test_an_object_showing_only_a_sliver_has_no_room_for_the_suction_cup():
    sliver = perceive(render({"base": (0.40, 0.56, 0.0, 0.16, 0.03), "top": (0.40, 0.552, 0.0, 0.16, 0.07)}))
    assert sliver.geometry("base").visible and not sliver.geometry("base").pickable
    assert sliver.geometry("top").pickable
    strip = perceive(render({"base": (0.40, 0.56, 0.0, 0.16, 0.03), "top": (0.40, 0.53, 0.0, 0.16, 0.07)}))
    base = strip.geometry("base")
    assert base.pickable and 0.53 < base.pick_point[0] < 0.56  # on the 3 cm strip left uncovered


def test_workspace_bounds_hold_alike_for_points_and_pixel_arrays():
    ws = DEFAULT_WORKSPACE
    assert ws.contains(0.25, 0.5) is True and ws.contains(0.75, -0.5) is True  # edges included
    assert ws.contains(0.2499, 0.0) is False and ws.contains(0.5, float("nan")) is False
    assert ws.contains(np.float64(0.5), np.float64(0.0)) is True
    narrow = Workspace(x_min=0.3, x_max=0.7, y_min=-0.4, y_max=0.4)  # the synthetic view shows the default one only
    perception = perceive(render({"block": BLOCK}), narrow)
    x, y = perception.points[..., 0], perception.points[..., 1]
    assert perception.in_workspace.dtype == bool and perception.in_workspace.shape == (H, W)
    assert 0 < perception.in_workspace.sum() < H * W
    expected = [
        [narrow.contains(float(a), float(b)) for a, b in zip(xr, yr, strict=True)] for xr, yr in zip(x, y, strict=True)
    ]
    assert np.array_equal(perception.in_workspace, expected)
    assert np.array_equal(narrow.contains(x, y), expected)


def test_perceiving_the_same_observation_again_reuses_its_perception():
    obs = render({"block": BLOCK})
    first = perceive(obs)
    assert perceive(obs) is first
    assert perceive(obs, DEFAULT_WORKSPACE, "top") is first
    narrow = Workspace(x_min=0.3, x_max=0.7)
    assert perceive(obs, narrow) is not first and perceive(obs, narrow) is perceive(obs, narrow)
    assert perceive(obs, narrow).in_workspace.sum() < first.in_workspace.sum()
    again = render({"block": BLOCK})  # the same scene, observed anew: measured anew
    assert perceive(again) is not first
    assert perceive(again).geometry("block").pixel_count == first.geometry("block").pixel_count


def test_a_shared_perception_cannot_be_written_in_place():
    perception = perceive(render({"block": BLOCK}))
    block = perception.geometry("block")
    for array in (perception.points, perception.ground, perception.in_workspace, block.mask, block.points):
        with pytest.raises(ValueError, match="read-only"):
            array[...] = 0
    assert perception.free_space().flags.writeable  # what callers derive from it is theirs to change


# --- the agent's relations ----------------------------------------------------------------------------


def test_stacked_on_is_seen_from_the_top_view():
    obs = render({"base": (0.40, 0.56, 0.0, 0.16, 0.03), "top": (0.44, 0.52, 0.04, 0.12, 0.07)})
    assert describe_relations(obs).edges == (Relation("top", STACKED_ON, "base"),)


def test_an_overhanging_stack_is_still_stacked():
    obs = render({"base": (0.40, 0.48, 0.0, 0.08, 0.03), "top": (0.44, 0.52, 0.03, 0.11, 0.07)})
    assert describe_relations(obs).edges == (Relation("top", STACKED_ON, "base"),)


def test_a_ring_over_a_small_object_is_stacked_on_it():
    obs = render({"small": (0.43, 0.51, 0.02, 0.10, 0.03)}, frames={"ring": (0.42, 0.52, 0.01, 0.11, 0.05, 0.02)})
    assert describe_relations(obs).edges == (Relation("ring", STACKED_ON, "small"),)


def test_a_tall_object_beside_a_low_one_is_near_not_stacked():
    obs = render({"low": (0.40, 0.48, 0.0, 0.08, 0.02), "tall": (0.40, 0.48, 0.09, 0.17, 0.10)})
    assert describe_relations(obs).edges == (Relation("low", NEAR, "tall"),)


def test_near_is_a_gap_under_a_fraction_of_the_smaller_objects_size():
    """The agent's own measure (8 cm objects: Near under 0.3 x 4 cm = 1.2 cm), not an oracle's fixed one."""
    touching = render({"a": (0.40, 0.48, 0.0, 0.08, 0.03), "b": (0.40, 0.48, 0.085, 0.165, 0.03)})
    close = render({"a": (0.40, 0.48, 0.0, 0.08, 0.03), "b": (0.40, 0.48, 0.10, 0.18, 0.03)})
    apart = render({"a": (0.40, 0.48, 0.0, 0.08, 0.03), "b": (0.40, 0.48, 0.16, 0.24, 0.03)})
    far = render({"a": (0.40, 0.48, 0.0, 0.08, 0.03), "b": (0.40, 0.48, 0.19, 0.27, 0.03)})
    assert describe_relations(touching).edges == (Relation("a", NEAR, "b"),)
    assert describe_relations(close).edges == () and describe_relations(far).edges == ()
    detailed = {name: detailed_relations_from(perceive(obs), ["a", "b"]) for name, obs in
                (("touching", touching), ("close", close), ("apart", apart), ("far", far))}  # fmt: skip
    assert detailed["touching"].edges == (Relation("a", "To The Left Of (touching)", "b"),)  # a has the smaller y
    assert detailed["close"].edges == (Relation("a", "To The Left Of (close)", "b"),)
    assert detailed["apart"].edges == (Relation("a", "To The Left Of (apart)", "b"),)
    assert detailed["far"].edges == ()


def test_a_detailed_graph_reads_at_every_coarser_resolution():
    graph = SceneGraph(
        ["a", "b", "c", "d"],
        [("a", STACKED_ON, "b"), ("a", "Behind (close)", "c"), ("b", "In Front Of (apart)", "d")],
        DETAILED_RELATIONS,
    )
    assert project(graph, "stacks").edges == (Relation("a", STACKED_ON, "b"),)
    assert project(graph, "touching").edges == (Relation("a", STACKED_ON, "b"),)
    assert set(project(graph, "close").edges) == {Relation("a", STACKED_ON, "b"), Relation("a", NEAR, "c")}
    assert len(project(graph, "apart").edges) == 3
    assert set(project(graph, "direction").edges) == {Relation("a", STACKED_ON, "b"), Relation("a", "Behind", "c")}
    assert project(graph, "detail") == graph
    assert [len(project(graph, r).edges) for r in RESOLUTIONS] == [1, 1, 2, 3, 2, 3]


def test_a_three_level_stack_rests_each_on_the_one_below():
    obs = render(
        {"c": (0.40, 0.60, 0.0, 0.20, 0.03), "b": (0.44, 0.56, 0.04, 0.16, 0.06), "a": (0.47, 0.53, 0.07, 0.13, 0.09)}
    )
    edges = set(describe_relations(obs).edges)
    assert Relation("a", STACKED_ON, "b") in edges and Relation("b", STACKED_ON, "c") in edges
    assert Relation("a", STACKED_ON, "c") not in edges


# --- drop points ------------------------------------------------------------------------------------


def test_stacked_on_drops_at_the_mask_midpoint_one_centimetre_above_the_top():
    perception = perceive(render({"block": BLOCK}))
    drop = stack_drop(perception, perception.geometry("block"))
    assert np.allclose(drop.xy, (0.44, -0.06), atol=PITCH)
    assert drop.z == pytest.approx(0.04 + DROP_OFFSET, abs=1e-4)


def test_arrange_picks_free_space_away_from_objects_and_edges_reproducibly():
    obs = render({"block": BLOCK, "other": (0.55, 0.65, 0.10, 0.20, 0.03)})
    perception = perceive(obs)
    moved = perception.geometry("block")
    drops = [arrange_drop(perception, moved, np.random.default_rng(s)) for s in range(20)]
    again = [arrange_drop(perception, moved, np.random.default_rng(s)) for s in range(20)]
    assert drops == again and len({d.xy for d in drops}) > 10
    ws = DEFAULT_WORKSPACE
    for d in drops:
        assert ws.x_min + moved.radius < d.x < ws.x_max - moved.radius
        assert ws.y_min + moved.radius < d.y < ws.y_max - moved.radius
        gap_x = max(0.0, 0.55 - d.x, d.x - 0.65) - moved.radius
        gap_y = max(0.0, 0.10 - d.y, d.y - 0.20) - moved.radius
        assert max(gap_x, gap_y) > 0.0  # the placed block's square does not reach the other object


def test_arrange_finds_nothing_free_on_a_full_table():
    obs = render({"block": BLOCK, "slab": (0.25, 0.75, -0.5, 0.5, 0.01)})
    perception = perceive(obs)
    assert arrange_drop(perception, perception.geometry("block"), np.random.default_rng(0)) is None


def test_a_free_cell_gets_its_centre_and_an_occupied_one_a_free_spot_inside():
    perception = perceive(render({"block": (0.40, 0.44, -0.10, -0.06, 0.04), "other": (0.55, 0.59, 0.10, 0.14, 0.03)}))
    moved = perception.geometry("block")
    assert cell_drop(perception, moved, "B3").xy == DEFAULT_WORKSPACE.cell_center("B3")
    drop = cell_drop(perception, moved, "D7")  # D7: x 0.55-0.65, y 0.1-0.2; `other` fills its lower-left quarter
    assert drop is not None and DEFAULT_WORKSPACE.cell_at(*drop.xy) == "D7"
    assert drop.xy != DEFAULT_WORKSPACE.cell_center("D7")
    assert max(drop.x - 0.59, drop.y - 0.14) > moved.radius


def test_the_moved_objects_own_cell_counts_as_free():
    perception = perceive(render({"block": (0.46, 0.54, -0.04, 0.04, 0.04)}))
    moved = perception.geometry("block")
    assert cell_drop(perception, moved, "C5").xy == DEFAULT_WORKSPACE.cell_center("C5")


def test_a_cell_at_the_edge_keeps_a_big_object_inside_the_cell_and_the_workspace():
    perception = perceive(render({"slab": (0.50, 0.63, 0.10, 0.23, 0.035)}))
    moved = perception.geometry("slab")
    drop = cell_drop(perception, moved, "A1")  # its centre is too near the edges for a 13 cm object
    assert drop is not None and drop.xy != DEFAULT_WORKSPACE.cell_center("A1")
    x_lo, x_hi, y_lo, y_hi = DEFAULT_WORKSPACE.cell_bounds("A1")
    assert x_lo + CELL_MARGIN - PITCH <= drop.x <= x_hi - CELL_MARGIN + PITCH
    assert y_lo + CELL_MARGIN - PITCH <= drop.y <= y_hi - CELL_MARGIN + PITCH
    assert drop.x - moved.radius >= DEFAULT_WORKSPACE.x_min - PITCH
    assert drop.y - moved.radius >= DEFAULT_WORKSPACE.y_min - PITCH


def test_a_cell_holding_another_objects_centre_has_nothing_free():
    perception = perceive(render({"block": BLOCK, "other": (0.535, 0.665, 0.035, 0.165, 0.035)}))
    assert cell_drop(perception, perception.geometry("block"), "D6") is None  # D6: x 0.55-0.65, y 0-0.1


# --- beside a target -----------------------------------------------------------------------------

TARGET = (0.46, 0.54, -0.04, 0.04, 0.03)
SMALL = (0.30, 0.36, -0.40, -0.34, 0.03)  # 6 cm: half-size 3 cm


@pytest.mark.parametrize(("axis", "sign"), [(0, -1), (0, 1), (1, -1), (1, 1)])
def test_beside_a_target_is_the_papers_offset_from_its_box_when_free(axis, sign):
    perception = perceive(render({"target": TARGET, "small": SMALL}))
    target, moved = perception.geometry("target"), perception.geometry("small")
    drop = side_drop(perception, moved, target, axis, sign)
    edge = target.bbox[2 * axis + (sign > 0)]
    assert drop is not None and drop.xy == side_nominal(moved, target, axis, sign)
    assert (drop.x, drop.y)[axis] == pytest.approx(edge + sign * RELATION_OFFSET)
    assert (drop.x, drop.y)[1 - axis] == pytest.approx(target.mask_midpoint[1 - axis])
    assert drop.z == DEFAULT_WORKSPACE.table_z


def test_beside_a_target_whose_side_is_taken_is_the_nearest_free_spot_still_on_that_side():
    blocker = (0.47, 0.53, 0.10, 0.16, 0.03)  # on the nominal spot 8 cm beyond the target's +y edge
    perception = perceive(render({"target": TARGET, "small": SMALL, "blocker": blocker}))
    target, moved = perception.geometry("target"), perception.geometry("small")
    drop = side_drop(perception, moved, target, 1, +1)
    assert drop is not None
    gap = drop.y - target.bbox[3] - moved.size[1] / 2
    assert PLACE_GAP / 2 - PITCH <= gap <= RELATION_OFFSET - PLACE_GAP / 2 + PITCH
    assert abs(drop.x - target.mask_midpoint[0]) <= drop.y - target.mask_midpoint[1]  # y dominant
    reach = max(blocker[0] - drop.x, drop.x - blocker[1], blocker[2] - drop.y, drop.y - blocker[3])
    assert reach >= moved.radius + TOUCH_MARGIN - PITCH  # clear of the blocker


def test_beside_a_target_at_the_edge_is_out_of_reach_and_beside_a_walled_one_nothing_is_free():
    at_edge = perceive(render({"target": (0.26, 0.34, -0.04, 0.04, 0.03), "small": SMALL}))
    args = (at_edge.geometry("small"), at_edge.geometry("target"), 0, -1)
    assert side_drop(at_edge, *args) is None and not side_window(at_edge, *args).any()
    walled = perceive(render({"target": TARGET, "small": SMALL, "wall": (0.25, 0.445, -0.30, 0.30, 0.01)}))
    args = (walled.geometry("small"), walled.geometry("target"), 0, -1)
    assert side_drop(walled, *args) is None and side_window(walled, *args).any()


# --- a stack that hides its base ----------------------------------------------------------------------


def test_a_wide_object_hiding_a_small_one_is_seen_lying_over_it():
    before = perceive(render({"block": (0.47, 0.53, -0.03, 0.03, 0.07), "slab": (0.30, 0.42, 0.20, 0.32, 0.03)}))
    on_it = perceive(render({"block": (0.47, 0.53, -0.03, 0.03, 0.07), "slab": (0.44, 0.56, -0.06, 0.06, 0.10)}))
    assert not on_it.geometry("block").visible
    assert rests_over(on_it.geometry("slab"), before.geometry("block"), on_it)
    beside = perceive(render({"block": (0.47, 0.53, -0.03, 0.03, 0.07), "slab": (0.44, 0.56, 0.10, 0.22, 0.03)}))
    assert not rests_over(beside.geometry("slab"), before.geometry("block"), beside)
    replaced = perceive(render({"block": (0.30, 0.36, 0.3, 0.36, 0.07), "slab": (0.44, 0.56, -0.06, 0.06, 0.03)}))
    assert not rests_over(replaced.geometry("slab"), before.geometry("block"), replaced)  # on the table there


# --- masks: the hull from row extremes -------------------------------------------------------------


@given(st.integers(0, 2**32 - 1), st.floats(0.005, 0.4))
def test_convex_fill_equals_the_hull_of_every_pixel(seed, density):
    mask = np.random.default_rng(seed).random((24, 32)) < density
    rows, cols = np.nonzero(mask)
    filled = fill_convex(mask)
    assert (filled | mask).sum() == filled.sum()  # it covers the mask
    if len(rows) >= 3:
        every = _hull(np.unique(np.stack([rows, cols], axis=1), axis=0).astype(np.float64))
        assert np.array_equal(_hull(_row_extremes(rows, cols)), every)
    assert np.array_equal(fill_convex(filled), filled)  # and is convex: filling again changes nothing
