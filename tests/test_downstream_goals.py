"""The policies' test as the protocol fixes it: goals drawn from object names alone, each reached by the ground-truth
planner (the oracle-replay upper bound), chance far below, the top-down map a policy sees, and the statistics
every table carries. No torch needed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import fisher_exact

from ive.downstream.goals import (
    GOAL_KINDS,
    ChancePolicy,
    GoalSpec,
    OracleReplay,
    evaluate,
    holds,
    make_goals,
    only_intended,
    sample_spec,
)
from ive.downstream.stats import fisher, mean_sd, paired, wilson
from ive.downstream.testsets import structured_set
from ive.downstream.topdown import HEIGHT_SCALE, TopDownGrid, topdown
from ive.methods import make_world
from ive.runs.config import WorldConfig
from ive.runs.recorder import episode_seed
from ive.scene.graph import SceneGraph

OBJECTS = ("yellow block", "white heart", "blue ring", "red round", "green star")


@pytest.fixture(scope="module")
def world():
    env = make_world(WorldConfig(preset="vima5"), 0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def goals(world):
    return make_goals(world, episode_seed(0, 0), 10, np.random.default_rng(3))


def test_a_spec_is_a_function_of_the_object_names_and_the_generator_alone():
    first = [sample_spec(OBJECTS, np.random.default_rng(s)) for s in range(40)]
    again = [sample_spec(OBJECTS, np.random.default_rng(s)) for s in range(40)]
    assert first == again
    assert {spec.kind for spec in first} == set(GOAL_KINDS)  # every kind is drawn
    for spec in first:
        moved = [a for a, _, _ in spec.relations]
        assert len(set(moved)) == len(moved)  # no object is moved twice
        assert spec.objects <= set(OBJECTS)


def test_holds_reads_on_as_stacked_on_and_beside_as_any_other_relation():
    graph = SceneGraph.parse("Nodes: a, b, c\nRelations: <a, Stacked On, b>, <c, Near, b>")
    assert holds(GoalSpec("stack-beside", (("a", "on", "b"), ("c", "beside", "b"))), graph)
    assert not holds(GoalSpec("stack", (("b", "on", "a"),)), graph)  # the other way up
    assert not holds(GoalSpec("beside", (("a", "beside", "b"),)), graph)  # a stack is not beside
    start = SceneGraph.parse("Nodes: a, b, c\nRelations: ")
    assert only_intended(GoalSpec("stack", (("a", "on", "b"),)), start, SceneGraph.parse(
        "Nodes: a, b, c\nRelations: <a, Stacked On, b>"))  # fmt: skip
    assert not only_intended(GoalSpec("stack", (("a", "on", "b"),)), start, graph)  # c landed beside b too


def test_every_goal_is_reached_by_the_ground_truth_planner_and_holds_its_spec(world, goals):
    assert len(goals) == 10 and len({g.graph for g in goals}) == 10  # distinct
    start = goals[0].start_graph
    assert all(g.graph != start for g in goals)
    for goal in goals:
        assert holds(goal.spec, SceneGraph.parse(goal.graph)) and goal.steps == len(goal.spec.relations)
        assert goal.view.rgb.shape == (128, 256, 3) and goal.view.depth.shape == (128, 256)
    replay = evaluate(OracleReplay(world), world, goals, trials=2, seed=0)
    assert all(r.success for r in replay)  # the oracle-replay upper bound: the planner reaches every goal


@pytest.mark.slow
def test_chance_picks_objects_and_rarely_reaches_a_goal(world, goals):
    rollouts = evaluate(ChancePolicy(), world, goals, trials=3, seed=0)
    assert len(rollouts) == 30
    assert sum(r.success for r in rollouts) <= 6  # a goal-blind random pick-place is far below the planner
    assert all(1 <= r.actions <= goals[r.goal].steps + 1 for r in rollouts)  # it acted, within the limit


def test_goals_are_the_same_whoever_builds_them(world):
    """The goal set depends on the layout and the generator only: built twice, in between a different scene
    state, it is the same (no explorer's data can reach it)."""
    first = make_goals(world, episode_seed(1, 0), 4, np.random.default_rng(9))
    world.reset(episode_seed(2, 3))
    world.pick_place((0.5, 0.0), (0.6, 0.2))
    second = make_goals(world, episode_seed(1, 0), 4, np.random.default_rng(9))
    assert [g.graph for g in first] == [g.graph for g in second]
    assert [g.actions for g in first] == [g.actions for g in second]


def test_the_structured_set_chains_stacks_built_one_after_another(world):
    made = structured_set(world, test_seed=0, layouts=2, relations_per_layout=3)
    assert len(made) == 6 and set(made.sequence.tolist()) == {0, 1}
    for i in range(len(made) - 1):
        if made.sequence[i] == made.sequence[i + 1]:
            assert np.array_equal(made.after[i], made.before[i + 1])  # consecutive in time
    assert any("Stacked On" in g for g in made.graphs_after)
    assert len(made.chains(3)) == 2 and len(made.chains(4)) == 0
    assert all(layout >= 2**32 for layout in made.layouts.tolist())  # reserved layouts: no run draws them


def test_the_top_down_map_shows_each_object_at_its_position_with_its_height(world):
    world.reset(episode_seed(0, 0))
    grid = TopDownGrid((64, 128))
    image = topdown(world.observe().view("top"), grid)
    assert image.shape == (64, 128, 4) and np.isfinite(image).all()
    for name, pose in world.object_poses().items():
        if name == "blue ring":
            continue  # its centre is the hole
        row, col = grid.pixel(pose.position[0], pose.position[1])
        assert image[row, col, 3] * HEIGHT_SCALE == pytest.approx(pose.extent_max[2], abs=0.01), name
        x, y = grid.point(row, col)
        assert abs(x - pose.position[0]) <= grid.pitch[0] and abs(y - pose.position[1]) <= grid.pitch[1]
    assert np.median(image[..., 3]) * HEIGHT_SCALE < 0.002  # the table is at height 0


def test_wilson_intervals_match_the_formula_and_stay_in_range():
    low, high = wilson(13, 150)
    assert (round(low, 4), round(high, 4)) == (0.0513, 0.1426)  # by hand from the formula
    assert wilson(0, 12)[0] == 0.0 and 0.2 < wilson(0, 12)[1] < 0.3
    assert wilson(12, 12)[1] == 1.0 and wilson(0, 0) == (0.0, 1.0)


def test_fisher_and_the_paired_sign_flip_test():
    assert fisher(7, 12, 1, 12) == pytest.approx(fisher_exact([[7, 5], [1, 11]]).pvalue)
    assert fisher(1, 12, 0, 12) == pytest.approx(1.0)
    result = paired([0.5, 0.6, 0.7, 0.4], [0.1, 0.2, 0.3, 0.0])
    assert result.n == 4 and result.above == 4 and result.mean == pytest.approx(0.4)
    assert result.p == pytest.approx(2 / 16)  # all four the same sign: 2 of the 16 sign patterns are as extreme
    assert paired([0.1, -0.1], [0.0, 0.0]).p == pytest.approx(1.0)
    mean, sd, n = mean_sd([1.0, 3.0, None, float("nan")])
    assert (mean, n) == (2.0, 2) and sd == pytest.approx(math.sqrt(2))
