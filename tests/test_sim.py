"""Behaviour of the tabletop simulator: determinism, suction physics, cameras, oracle, Gymnasium, snapshots."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pybullet
import pytest
from gymnasium.utils.env_checker import check_env
from PIL import Image

from ive.scene.graph import NEAR, STACKED_ON, Relation
from ive.sim import (
    PRESETS,
    SHAPES,
    ObjectSpec,
    PhysicsConfig,
    PickPlaceError,
    SceneError,
    TabletopEnv,
    TabletopGymEnv,
    grid_overlay,
    save_snapshot,
)
from ive.tools.actions import cup_point
from ive.world import BACKGROUND_ID, PickPlaceResult, Robot

BLOCKS = [ObjectSpec("block", "yellow"), ObjectSpec("block", "red"), ObjectSpec("round", "blue")]


@pytest.fixture
def blocks():
    with TabletopEnv(objects=BLOCKS, seed=1) as env:
        yield env


def xy(env: TabletopEnv, name: str) -> tuple[float, float]:
    x, y, _ = env.object_poses()[name].position
    return (x, y)


def seen_point(env: TabletopEnv, name: str) -> tuple[float, float]:
    """A point on the object's top surface as the top camera sees it, nearest the mask's centre."""
    top = env.observe().top
    rows, cols = np.nonzero(top.mask(env.object_ids[name]))
    points = top.pixels_to_world(rows, cols)
    upper = points[points[:, 2] > points[:, 2].max() - 0.005]
    k = np.argmin(np.sum((upper[:, :2] - points[:, :2].mean(axis=0)) ** 2, axis=1))
    return (float(upper[k, 0]), float(upper[k, 1]))


def stack(env: TabletopEnv, top: str, bottom: str, offset: tuple[float, float] = (0.0, 0.0)) -> PickPlaceResult:
    bx, by = xy(env, bottom)
    return env.pick_place(xy(env, top), (bx + offset[0], by + offset[1]))


def test_presets_name_the_papers_objects():
    with TabletopEnv(preset="vima5") as env:
        assert set(env.objects) == {"yellow block", "white heart", "blue ring", "red round", "green star"}
    with TabletopEnv(preset="vima4") as env:
        assert len(env.objects) == 4 and len(set(env.objects)) == 4
    assert set(PRESETS) >= {"vima5", "vima4"}


def test_the_env_is_a_robot(vima5):
    assert isinstance(vima5, Robot)
    observation = vima5.observe()
    assert set(observation.views) == {"top", "front"}
    assert set(observation.objects) == set(vima5.objects)
    assert observation.top.rgb.shape == (128, 256, 3) and observation.top.rgb.dtype == np.uint8
    assert observation.top.depth.dtype == np.float32 and observation.top.segmentation.dtype == np.int32


def test_same_seed_gives_a_bit_identical_scene_and_images():
    with TabletopEnv(n_objects=6, seed=7) as a, TabletopEnv(n_objects=6, seed=7) as b:
        assert a.objects == b.objects
        assert a.object_poses() == b.object_poses()
        for name in ("top", "front"):
            va, vb = a.observe().view(name), b.observe().view(name)
            assert np.array_equal(va.rgb, vb.rgb) and np.array_equal(va.depth, vb.depth)
            assert np.array_equal(va.segmentation, vb.segmentation)
        first, second = a.objects[0], a.objects[1]
        for env in (a, b):
            env.pick_place(xy(env, first), xy(env, second), rotation=0.3)
        assert a.object_poses() == b.object_poses()
        a.reset(11)
        b.reset(11)
        assert a.object_poses() == b.object_poses()


FINGERPRINT = """
import hashlib


def fingerprint(env):
    # A digest of the scene after one pick-place: exact pose bits and both views' images.
    poses = env.object_poses()
    first, second = env.objects[0], env.objects[1]
    env.pick_place(poses[first].position[:2], poses[second].position[:2], rotation=0.3)
    digest = hashlib.sha256(repr(sorted(env.object_poses().items())).encode())
    for view in env.render_views().values():
        for image in (view.rgb, view.depth, view.segmentation):
            digest.update(image.tobytes())
    return digest.hexdigest()
"""


def _fingerprint(env: TabletopEnv) -> str:
    namespace: dict = {}
    exec(FINGERPRINT, namespace)
    return namespace["fingerprint"](env)


def test_same_seed_gives_the_same_scene_bit_for_bit_in_another_process():
    code = FINGERPRINT + (
        "from ive.sim import TabletopEnv\nwith TabletopEnv(n_objects=6, seed=7) as env:\n    print(fingerprint(env))\n"
    )
    env_vars = {**os.environ, "PYTHONHASHSEED": "12345"}  # and other string hashing than this process
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env_vars)
    with TabletopEnv(n_objects=6, seed=7) as env:
        assert other.stdout.strip() == _fingerprint(env)


def test_processes_that_exit_without_cleanup_share_one_mesh_directory_and_leave_no_other(tmp_path):
    # Worker processes (multiprocessing, Ray) end in os._exit, which skips atexit: nothing may rely on it.
    code = "import os\nfrom ive.sim import TabletopEnv\nTabletopEnv(preset='vima5', seed=0).observe()\nos._exit(0)\n"
    for _ in range(2):
        subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "TMPDIR": str(tmp_path)})
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len(left) == 1 and left[0].startswith("ive-sim-meshes-"), left
    meshes = list((tmp_path / left[0]).iterdir())
    assert meshes and all(m.suffix == ".obj" for m in meshes)  # whole files only, no partial ones


def test_reset_is_history_free_acting_after_it_repeats_a_fresh_run():
    with TabletopEnv(n_objects=6, seed=7) as fresh, TabletopEnv(n_objects=6, seed=2) as used:
        used.pick_place(xy(used, used.objects[0]), xy(used, used.objects[1]))
        used.reset(7)
        assert _fingerprint(used) == _fingerprint(fresh)


def test_reset_with_a_seed_returns_to_the_same_scene_after_acting():
    with TabletopEnv(n_objects=5, seed=3) as env:
        start = env.object_poses()
        env.pick_place(xy(env, env.objects[0]), (0.5, 0.0))
        env.reset(3)
        assert env.object_poses() == start


def test_different_seeds_give_different_scenes():
    with TabletopEnv(n_objects=5, seed=1) as a, TabletopEnv(n_objects=5, seed=2) as b:
        assert a.object_poses() != b.object_poses()


@pytest.mark.parametrize("seed", range(4))
def test_random_scenes_start_collision_free_inside_the_workspace(seed):
    with TabletopEnv(n_objects=8, seed=seed) as env:
        assert len(set(env.objects)) == 8
        assert all(c.b == "table" for c in env.contacts()), env.contacts()
        for pose in env.object_poses().values():
            assert env.workspace.contains(pose.position[0], pose.position[1])
        assert len(env.evaluation_graph().edges) == len([e for e in env.evaluation_graph() if e.relation == NEAR])


def test_every_shape_survives_being_picked_and_put_back():
    shapes = list(SHAPES)
    for chunk in (shapes[:8], shapes[8:]):
        objects = [ObjectSpec(s, "red") for s in chunk]
        with TabletopEnv(objects=objects, seed=5) as env:
            for name, pose in env.object_poses().items():
                grip = seen_point(env, name)
                back = cup_point(pose.position[:2], grip, pose.position[:2], 0.4)  # the cup's point that puts it back
                result = env.pick_place(grip, back, rotation=0.4)
                assert result.picked == name and result.toppled == () and result.left_workspace == ()
                assert result.rest_position == pytest.approx(pose.position, abs=0.01)


def test_a_block_dropped_into_a_bowl_is_stacked_on_it():
    with TabletopEnv(objects=[ObjectSpec("block", "red"), ObjectSpec("bowl", "blue"), BLOCKS[0]], seed=2) as env:
        stack(env, "red block", "blue bowl")
        assert Relation("red block", STACKED_ON, "blue bowl") in env.evaluation_graph().edges


def test_objects_put_in_the_pan_are_stacked_on_it():
    """The pan's floor is only 8 mm thick: the oracle's lift threshold must be below that."""
    objects = [ObjectSpec("pan", "gray"), ObjectSpec("block", "red"), ObjectSpec("round", "blue")]
    with TabletopEnv(objects=objects, seed=2) as env:
        pan = env.object_poses()["gray pan"]
        x, y, z, w = pan.orientation
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        centre = (pan.position[0] + 0.04 * math.sin(yaw), pan.position[1] - 0.04 * math.cos(yaw))  # of its round part
        for name in ("red block", "blue round"):
            result = env.pick_place(xy(env, name), centre)
            assert result.picked == name
            assert Relation(name, STACKED_ON, "gray pan") in env.evaluation_graph().edges
            env.pick_place(xy(env, name), (0.3, -0.4 if name == "red block" else 0.4))


def test_a_block_placed_on_another_is_stacked_on_in_the_oracle(blocks):
    result = stack(blocks, "yellow block", "red block")
    assert result.picked == "yellow block"
    assert result.rest_position is not None and result.rest_position[2] > 0.09
    assert Relation("yellow block", STACKED_ON, "red block") in blocks.evaluation_graph().edges
    assert result.left_workspace == () and result.toppled == ()


def test_picking_at_the_bottom_of_a_stack_brings_the_top_one(blocks):
    stack(blocks, "yellow block", "red block")
    bottom_before = blocks.object_poses()["red block"].position
    result = blocks.pick_place(xy(blocks, "red block"), (0.4, 0.3))
    assert result.picked == "yellow block"
    assert blocks.object_poses()["red block"].position == pytest.approx(bottom_before, abs=0.005)


def test_pulling_a_block_from_under_another_brings_the_top_one_along(blocks):
    stack(blocks, "yellow block", "red block", offset=(0.0, 0.025))
    rx, ry = xy(blocks, "red block")
    result = blocks.pick_place((rx, ry - 0.03), (0.35, -0.35))  # the uncovered part of the red block
    assert result.picked == "red block"
    assert "yellow block" in result.moved
    assert Relation("yellow block", STACKED_ON, "red block") in blocks.evaluation_graph().edges
    held = 0.03  # the cup held the red block 3 cm off its centre, and places it so
    assert xy(blocks, "yellow block") == pytest.approx((0.35, -0.35 + held + 0.025), abs=0.02)


def test_a_block_dropped_half_over_an_edge_falls_off_it(blocks):
    result = stack(blocks, "yellow block", "red block", offset=(0.0, 0.06))
    assert "yellow block" in result.toppled
    assert Relation("yellow block", STACKED_ON, "red block") not in blocks.evaluation_graph().edges


def test_an_object_put_off_the_table_is_reported(blocks):
    result = blocks.pick_place(xy(blocks, "blue round"), (0.9, 0.0))
    assert result.picked == "blue round"
    assert result.left_workspace == ("blue round",)


def test_an_object_riding_on_one_put_off_the_table_is_reported_too(blocks):
    stack(blocks, "yellow block", "red block")
    result = blocks.pick_place(xy(blocks, "red block"), (0.9, 0.2))  # the uncovered part is not reachable
    assert result.picked == "yellow block"  # the top one: the suction meets it first
    stack(blocks, "yellow block", "red block", offset=(0.0, -0.025))
    ry = xy(blocks, "red block")[1]
    result = blocks.pick_place((xy(blocks, "red block")[0], ry + 0.03), (0.9, 0.2))
    assert result.picked == "red block"
    assert set(result.left_workspace) == {"red block", "yellow block"}
    assert "yellow block" in result.moved


def test_a_block_toppling_over_the_workspace_edge_is_reported(blocks):
    red, yellow = (blocks.object_poses()[name].position for name in ("red block", "yellow block"))
    square = (0.0, 0.0, 0.0, 1.0)  # both blocks square to the axes, so red's edge is at y = 0.46 + 0.035
    blocks.restore_poses({"red block": ((0.5, 0.46, red[2]), square), "yellow block": (yellow, square)})
    result = blocks.pick_place(xy(blocks, "yellow block"), (0.5, 0.505))  # its centre of mass beyond red's edge
    assert result.picked == "yellow block"
    assert "yellow block" in result.toppled and result.left_workspace == ("yellow block",)
    assert blocks.object_poses()["yellow block"].position[1] > blocks.workspace.y_max


def test_picking_empty_table_picks_nothing_and_changes_nothing(vima5):
    before = vima5.object_poses()
    result = vima5.pick_place((0.26, -0.49), (0.5, 0.0))
    assert result.picked is None and not result.picked_something
    assert vima5.object_poses() == before


@pytest.mark.parametrize("point", [(float("nan"), 0.0), (2.0, 0.0), (0.5, -1.5)])
def test_out_of_reach_commands_are_rejected_with_a_clear_error(vima5, point):
    with pytest.raises(PickPlaceError, match="pick point"):
        vima5.pick_place(point, (0.5, 0.0))


def test_bad_scene_requests_are_rejected():
    with pytest.raises(SceneError, match="n_objects"):
        TabletopEnv(n_objects=9)
    with pytest.raises(SceneError, match="preset"):
        TabletopEnv(preset="vima99")
    with pytest.raises(ValueError, match="unknown shape"):
        ObjectSpec("teapot", "red")


def _assert_pixels_inside_extents(env: TabletopEnv, tolerance: float = 0.0005) -> None:
    """Back-projected pixel centres lie on the object's surface (half a pixel off would be 2 mm)."""
    observation = env.render_views()
    poses = env.object_poses()
    ids = env.object_ids
    for view in observation.values():
        for name, object_id in ids.items():
            rows, cols = np.nonzero(view.mask(object_id))
            if len(rows) == 0:
                continue
            points = view.pixels_to_world(rows, cols)
            lo = np.array(poses[name].extent_min) - tolerance
            hi = np.array(poses[name].extent_max) + tolerance
            outside = ~np.all((points >= lo) & (points <= hi), axis=1)
            assert not outside.any(), f"{view.name}: {outside.sum()} pixels of {name} map outside its extent"


def test_every_object_pixel_maps_back_inside_its_extent():
    with TabletopEnv(n_objects=8, seed=4) as env:
        _assert_pixels_inside_extents(env)
        env.pick_place(xy(env, env.objects[0]), xy(env, env.objects[1]), rotation=0.7)
        _assert_pixels_inside_extents(env)


def test_table_pixels_map_to_the_table_plane(vima5):
    for view in vima5.render_views().values():
        rows, cols = np.nonzero(view.segmentation == BACKGROUND_ID)
        points = view.pixels_to_world(rows, cols)
        assert np.abs(points[:, 2]).max() < 1e-3


def test_top_view_rows_follow_x_and_columns_follow_y(vima5):
    top = vima5.observe().top
    rows, cols = top.world_to_pixels(np.array([[0.25, -0.5, 0.0], [0.75, 0.5, 0.0]]))
    assert rows == pytest.approx([-0.5, 127.5], abs=0.5) and cols == pytest.approx([-0.5, 255.5], abs=0.5)


def test_objects_apart_are_unrelated_and_adjacent_ones_are_near(blocks):
    assert blocks.evaluation_graph().edges == ()
    rx, ry = xy(blocks, "red block")
    blocks.pick_place(xy(blocks, "yellow block"), (rx, ry + 0.09))
    assert blocks.evaluation_graph().edges == (Relation("red block", NEAR, "yellow block"),)


def test_the_gym_env_passes_the_gymnasium_checker():
    env = TabletopGymEnv(preset="vima5", image_size=(64, 128), rotation=True, max_episode_steps=3)
    try:
        check_env(env, skip_render_check=True)
        observation, _ = env.reset(seed=0)
        assert observation.shape == (64, 128, 3)
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and "picked" in info
    finally:
        env.close()


def test_the_snapshot_writes_both_views_and_the_grid_as_png(tmp_path):
    paths = save_snapshot(tmp_path, preset="vima5", seed=0)
    assert {p.name for p in paths} == {"top.png", "front.png", "top_grid.png"}
    for path in paths:
        with Image.open(path) as image:
            assert image.format == "PNG"


def test_the_grid_overlay_is_drawn_over_the_enlarged_top_view(vima5):
    image = grid_overlay(vima5.observe().top, scale=2)
    assert image.shape == (256, 512, 3) and image.dtype == np.uint8
    assert not np.array_equal(image[::2, ::2], vima5.observe().top.rgb)


def test_rotation_turns_the_placed_object_about_z(blocks):
    yaw = lambda q: math.atan2(2 * (q[3] * q[2] + q[0] * q[1]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))  # noqa: E731
    before = yaw(blocks.object_poses()["blue round"].orientation)
    blocks.pick_place(xy(blocks, "blue round"), (0.5, 0.0), rotation=0.5)
    after = yaw(blocks.object_poses()["blue round"].orientation)
    assert math.remainder(after - before - 0.5, 2 * math.pi) == pytest.approx(0.0, abs=0.05)


def _recorded(env: TabletopEnv) -> dict:
    """Poses as a run store would keep them: plain lists through JSON."""
    return json.loads(json.dumps({n: (q.position, q.orientation) for n, q in env.object_poses().items()}))


def test_restore_poses_puts_a_fresh_scene_where_a_run_left_off():
    with TabletopEnv(preset="vima5", seed=0) as run, TabletopEnv(preset="vima5", seed=0) as resumed:
        stack(run, "yellow block", "red round")
        stack(run, "green star", "white heart")
        recorded = _recorded(run)
        resumed.restore_poses(recorded)
        for name, pose in resumed.object_poses().items():
            assert math.dist(pose.position, recorded[name][0]) < 0.002
        assert resumed.evaluation_graph() == run.evaluation_graph()
        assert np.array_equal(resumed.observe().top.segmentation, run.observe().top.segmentation)
        # The world goes on from there: the same command does the same thing in both.
        for env in (run, resumed):
            env.pick_place(xy(env, "yellow block"), (0.6, 0.0))
            stack(env, "blue ring", "green star")  # wakes the restored stack under it
        for name, pose in resumed.object_poses().items():
            assert math.dist(pose.position, run.object_poses()[name].position) < 0.002, name
        assert resumed.evaluation_graph() == run.evaluation_graph()


def test_restore_poses_holds_them_and_leaves_unnamed_objects_alone(blocks):
    before = blocks.object_poses()
    turned = (0.0, 0.0, math.sin(0.3), math.cos(0.3))
    blocks.restore_poses({"yellow block": ((0.4, 0.2, before["yellow block"].position[2]), turned)})
    after = blocks.object_poses()
    assert after["yellow block"].position == pytest.approx((0.4, 0.2, before["yellow block"].position[2]), abs=1e-6)
    assert after["yellow block"].orientation == pytest.approx(turned, abs=1e-6)
    assert after["red block"] == before["red block"] and after["blue round"] == before["blue round"]
    blocks.observe()  # observing or asking for ground truth must not run physics
    assert blocks.object_poses() == after


def test_restore_poses_leaves_every_object_at_rest(blocks):
    client, bodies = blocks._client, [o.body for o in blocks._objects]  # white-box: velocities are not observable
    for body in bodies:
        pybullet.resetBaseVelocity(body, (0.3, 0.0, 0.2), (0.0, 1.0, 0.0), physicsClientId=client)
    blocks.restore_poses({"red block": blocks.object_poses()["red block"]})
    for body in bodies:
        linear, angular = pybullet.getBaseVelocity(body, physicsClientId=client)
        assert linear == (0.0, 0.0, 0.0) and angular == (0.0, 0.0, 0.0)


def test_restore_poses_accepts_object_poses_and_rejects_bad_input(blocks):
    poses = blocks.object_poses()
    blocks.restore_poses(poses)
    for name, pose in blocks.object_poses().items():  # exact up to Bullet's quaternion-matrix round trip
        assert pose.position == poses[name].position
        assert pose.orientation == pytest.approx(poses[name].orientation, abs=1e-12)
    with pytest.raises(SceneError, match="unknown object 'purple teapot'"):
        blocks.restore_poses({"purple teapot": ((0.5, 0.0, 0.1), (0, 0, 0, 1))})
    with pytest.raises(SceneError, match="position must be 3 finite numbers"):
        blocks.restore_poses({"red block": ((0.5, 0.0), (0, 0, 0, 1))})
    with pytest.raises(SceneError, match="expected \\(position xyz, orientation xyzw\\)"):
        blocks.restore_poses({"red block": (0.5, 0.0, 0.04)})
    with pytest.raises(SceneError, match="quaternion"):
        blocks.restore_poses({"red block": ((0.5, 0.0, 0.04), (0, 0, 0, 0))})
    with pytest.raises(SceneError, match="unknown object"):  # nothing changes when one entry is bad
        blocks.restore_poses({"red block": ((0.3, 0.3, 0.04), (0, 0, 0, 1)), "teapot": ((0, 0, 0), (0, 0, 0, 1))})
    assert blocks.object_poses()["red block"].position == poses["red block"].position


def test_starting_the_simulator_prints_no_pybullet_banner():
    script = "from ive.sim import TabletopEnv\nwith TabletopEnv(preset='vima4', seed=0) as env: env.reset()"
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "pybullet build time" not in done.stderr + done.stdout


def test_a_hand_moves_any_object_even_one_under_another():
    with TabletopEnv(preset="vima5", seed=0) as env:
        poses = env.object_poses()
        block, star = poses["yellow block"].position, poses["green star"].position
        assert env.pick_place(star[:2], block[:2]).picked == "green star"  # the star now lies on the block
        assert env.evaluation_graph().relation_between("green star", "yellow block").relation == STACKED_ON
        assert env.pick_place(block[:2], (0.6, -0.3)).picked == "green star"  # the cup takes the one on top
        result = env.hand_place("yellow block", (0.6, 0.35), rotation=0.5)
        assert result.picked == "yellow block" and result.place_xy == (0.6, 0.35)
        moved = env.object_poses()["yellow block"].position
        assert math.dist(moved[:2], (0.6, 0.35)) < 0.01
        with pytest.raises(SceneError, match="no object"):
            env.hand_place("purple cat", (0.5, 0.0))


@pytest.mark.parametrize(("place", "rotation"), [((0.45, 0.1), 0.0), ((0.35, -0.3), 1.0), ((0.45, 0.1), math.pi / 2)])
def test_an_object_gripped_off_centre_keeps_its_offset_from_the_cup(place, rotation):
    """The cup's points are the commands: the object lands offset from the cup as it was held, turned with it
    (on free table: a landing on a neighbour moves it on)."""
    with TabletopEnv(preset="vima5", seed=0) as env:
        start = env.object_poses()["white heart"].position
        grip = (start[0] + 0.02, start[1] + 0.01)
        held = (start[0] - grip[0], start[1] - grip[1])
        assert env.pick_place(grip, place, rotation).picked == "white heart"
        end = env.object_poses()["white heart"].position
        c, s = math.cos(rotation), math.sin(rotation)
        expected = (place[0] + c * held[0] - s * held[1], place[1] + s * held[0] + c * held[1])
        assert math.dist(end[:2], expected) < 0.001


def test_a_swept_carry_pushes_what_stands_in_its_way_and_a_teleport_does_not():
    def carry_over_the_block(physics: PhysicsConfig) -> PickPlaceResult:
        with TabletopEnv(objects=BLOCKS, seed=1, physics=physics) as env:
            square = (0.0, 0.0, 0.0, 1.0)
            poses = env.object_poses()
            env.restore_poses(
                {
                    "yellow block": ((0.5, -0.3, poses["yellow block"].position[2]), square),
                    "red block": ((0.5, 0.0, poses["red block"].position[2]), square),  # in the way
                    "blue round": ((0.3, 0.4, poses["blue round"].position[2]), square),
                }
            )
            return env.pick_place((0.5, -0.3), (0.5, 0.3))

    assert carry_over_the_block(PhysicsConfig()).moved == ()
    low = carry_over_the_block(PhysicsConfig(carry="swept", travel_height=0.0))  # at the lift height, 6 cm up
    assert low.picked == "yellow block" and "red block" in low.moved
    high = carry_over_the_block(PhysicsConfig(carry="swept"))  # VimaBench's 0.32 m: over it
    assert high.moved == () and math.dist(high.rest_position[:2], (0.5, 0.3)) < 0.01
