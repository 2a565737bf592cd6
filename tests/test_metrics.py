"""Exploration metrics of Appendix A: hand-computed cases, closed forms, and the bounds they must respect."""

import json
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ive.metrics import (
    ExplorationSummary,
    InformationGain,
    Step,
    channel_capacity,
    empowerment,
    episodes_of,
    growth_curve,
    information_gain,
    state_entropy,
    summarize,
    unique_scene_graphs,
    visited_states,
)
from ive.scene import NEAR, STACKED_ON, SceneGraph

APART = SceneGraph(["a", "b"])
NEAR_AB = SceneGraph(["a", "b"], [("a", NEAR, "b")])
NEAR_BA = SceneGraph(["b", "a"], [("b", NEAR, "a")])
A_ON_B = SceneGraph(["a", "b"], [("a", STACKED_ON, "b")])


def binary_entropy(p: float) -> float:
    return -p * math.log(p) - (1 - p) * math.log(1 - p)


def entropy_of(distributions: np.ndarray) -> np.ndarray:
    """Entropy of each row, with 0 log 0 = 0."""
    safe = np.where(distributions > 0, distributions, 1.0)
    return -(distributions * np.log(safe)).sum(axis=-1)


def mutual_information(channel: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """I(s'; a) = H(s') - H(s' | a) for each row of `inputs` (distributions over actions), from the definition."""
    return entropy_of(inputs @ channel) - inputs @ entropy_of(channel)


# --- unique scene graphs and growth -----------------------------------------------------------------


def test_equal_scene_graphs_count_as_one_unique_scene():
    assert unique_scene_graphs([APART, NEAR_AB, NEAR_BA, A_ON_B, APART]) == 3


def test_growth_curve_counts_unique_states_after_each_visit():
    curve = growth_curve([APART, NEAR_AB, NEAR_BA, A_ON_B, APART])
    assert curve.tolist() == [1, 2, 2, 3, 3]
    assert growth_curve([]).tolist() == []


@given(st.lists(st.integers(0, 5), max_size=40))
def test_growth_curve_never_falls_grows_by_at_most_one_and_ends_at_the_unique_count(states):
    curve = growth_curve(states)
    assert len(curve) == len(states)
    if states:
        assert curve[0] == 1 and curve[-1] == unique_scene_graphs(states)
        assert set(np.diff(curve).tolist()) <= {0, 1}


# --- state entropy ----------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 3, 7])
def test_uniform_visits_over_k_states_have_entropy_log_k(k):
    assert state_entropy(list(range(k)) * 3) == pytest.approx(math.log(k))


def test_a_single_state_has_zero_entropy():
    assert state_entropy([NEAR_AB, NEAR_BA, NEAR_AB]) == 0.0


def test_entropy_is_in_nats_of_the_visit_frequencies():
    # p = (1/2, 1/4, 1/4): H = 1.5 log 2
    assert state_entropy([APART, APART, NEAR_AB, A_ON_B]) == pytest.approx(1.5 * math.log(2))


def test_entropy_of_no_states_is_an_error():
    with pytest.raises(ValueError, match="at least one state"):
        state_entropy([])


@given(st.lists(st.integers(0, 8), min_size=1, max_size=60))
def test_entropy_lies_between_zero_and_log_of_the_unique_count(states):
    h = state_entropy(states)
    assert 0.0 <= h <= math.log(unique_scene_graphs(states)) + 1e-12


# --- information gain -------------------------------------------------------------------------------


def test_information_gain_matches_a_hand_computation_over_four_episodes():
    episodes = [
        [(APART, "a"), (APART, "a"), (NEAR_AB, "b")],  # N: (APART,a)=2, (NEAR,b)=1
        [(APART, "a"), (A_ON_B, "c")],  # (APART,a) 2 -> 3, (A_ON_B,c) 0 -> 1
        [],
        [(NEAR_BA, "b")],  # (NEAR,b) 1 -> 2: NEAR_BA is NEAR_AB
    ]
    gain = information_gain(episodes)
    expected = [math.log(3 * 2) / 3, math.log(4 / 3 * 2) / 2, None, math.log(3 / 2)]
    assert gain.per_episode[2] is None
    assert [gain.per_episode[i] for i in (0, 1, 3)] == pytest.approx([expected[i] for i in (0, 1, 3)])
    assert gain.mean == pytest.approx((expected[0] + expected[1] + expected[3]) / 3)


def test_an_episode_of_new_pairs_each_taken_once_gains_log_2():
    gain = information_gain([[(0, "x"), (1, "x"), (0, "y")]])
    assert gain.per_episode == pytest.approx((math.log(2),))


def test_repeating_an_episode_gains_less_each_time():
    values = information_gain([[(0, "x"), (1, "y")]] * 4).per_episode
    assert all(later < earlier for earlier, later in zip(values, values[1:], strict=False))


def test_no_episodes_or_only_empty_ones_have_no_mean_gain():
    assert information_gain([]).mean is None
    assert information_gain([[], []]) == InformationGain((None, None), None)


@given(st.lists(st.lists(st.tuples(st.integers(0, 3), st.sampled_from("xyz")), max_size=8), max_size=5), st.randoms())
def test_information_gain_ignores_order_within_an_episode_and_lies_in_0_log_2(episodes, rng):
    shuffled = [rng.sample(episode, len(episode)) for episode in episodes]
    gain, reordered = information_gain(episodes), information_gain(shuffled)
    assert gain.per_episode == pytest.approx(reordered.per_episode)
    assert all(0.0 < v <= math.log(2) + 1e-12 for v in gain.per_episode if v is not None)


# --- empowerment ------------------------------------------------------------------------------------


def test_a_deterministic_two_action_state_has_empowerment_log_2():
    result = empowerment([(APART, "stack", A_ON_B), (APART, "near", NEAR_AB), (APART, "stack", A_ON_B)])
    assert result.mean == pytest.approx(math.log(2))
    assert result.per_state == {APART: pytest.approx(math.log(2))} and result.visits == {APART: 3}


def test_two_actions_with_the_same_outcome_give_zero_empowerment():
    assert empowerment([(APART, "stack", A_ON_B), (APART, "stack again", A_ON_B)]).mean == 0.0


def test_a_state_with_one_action_has_zero_empowerment_even_when_it_is_noisy():
    assert empowerment([(APART, "push", A_ON_B), (APART, "push", NEAR_AB)]).mean == 0.0


def test_a_binary_symmetric_channel_has_capacity_log_2_minus_binary_entropy():
    # each action hits its own outcome 3 times in 4: crossover p = 1/4
    transitions = [(0, "left", "L")] * 3 + [(0, "left", "R")] + [(0, "right", "R")] * 3 + [(0, "right", "L")]
    assert empowerment(transitions).mean == pytest.approx(math.log(2) - binary_entropy(0.25), abs=1e-8)


def test_a_z_channel_reaches_its_closed_form_capacity_at_a_non_uniform_input():
    # input 0 -> outcome 0 always; input 1 -> outcome 1 with probability 1 - p. C = log(1 + (1 - p) p^(p / (1 - p)))
    for p in (0.1, 0.5, 0.8):
        capacity = channel_capacity(np.array([[1.0, 0.0], [p, 1 - p]]))
        assert capacity == pytest.approx(math.log(1 + (1 - p) * p ** (p / (1 - p))), abs=1e-8)


def test_a_deterministic_state_is_worth_log_of_the_outcomes_it_can_reach_not_of_its_actions():
    transitions = [(APART, "stack", A_ON_B), (APART, "stack twice", A_ON_B), (APART, "near", NEAR_AB)]
    assert empowerment(transitions).mean == pytest.approx(math.log(2))


def test_blahut_arimoto_cut_short_underestimates_capacity():
    channel = np.array([[1.0, 0.0], [0.5, 0.5]])
    assert 0.0 < channel_capacity(channel, max_iterations=1) < math.log(1.25)


def test_empowerment_averages_states_weighted_by_their_visits():
    deterministic = [(APART, "stack", A_ON_B), (APART, "near", NEAR_AB)] * 2  # log 2, 4 visits
    single_action = [(A_ON_B, "unstack", APART)] * 4  # 0, 4 visits
    result = empowerment(deterministic + single_action)
    assert result.mean == pytest.approx(math.log(2) / 2)
    assert result.visits == {APART: 4, A_ON_B: 4}


def test_no_transitions_have_no_empowerment():
    assert empowerment([]).mean is None


def test_a_channel_that_is_not_a_distribution_is_an_error():
    with pytest.raises(ValueError, match="probability distribution"):
        channel_capacity(np.array([[0.5, 0.2]]))


@st.composite
def transitions_from_one_state(draw):
    actions = draw(st.integers(1, 4))
    outcomes = draw(st.integers(1, 4))
    pairs = st.tuples(st.integers(0, actions - 1), st.integers(0, outcomes - 1))
    return [("s", f"a{a}", f"s{o}") for a, o in draw(st.lists(pairs, min_size=1, max_size=30))]


@settings(deadline=None)
@given(transitions_from_one_state())
def test_empowerment_is_at_most_log_of_actions_and_of_next_states(transitions):
    value = empowerment(transitions).mean
    actions = len({a for _, a, _ in transitions})
    outcomes = len({s for _, _, s in transitions})
    assert 0.0 <= value <= min(math.log(actions), math.log(outcomes)) + 1e-9


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4))
@example([0.0, 1.175494351e-38, 0.0, 0.0])  # a row one ulp from one-hot is not deterministic
@example([0.0, 1e-05, 0.0, 0.0])  # nearly identical rows: converges slowly, stops at max_iterations
def test_blahut_arimoto_matches_a_grid_search_over_two_action_inputs(rows):
    channel = np.array([[rows[0], 1 - rows[0]], [rows[1], 1 - rows[1]]])
    capacity = channel_capacity(channel)
    w = np.linspace(0, 1, 20001)
    grid = float(mutual_information(channel, np.stack([w, 1 - w], axis=1)).max())
    # Both are lower bounds of the capacity: the grid misses the optimum by its spacing, and
    # Blahut-Arimoto cut short by max_iterations is within the 1e-5 nats its docstring promises.
    assert grid - 1e-5 <= capacity <= grid + 1e-5


# --- a whole run ------------------------------------------------------------------------------------

RUN = [
    Step(APART, "near(a, b)", NEAR_AB, episode=0),
    Step(NEAR_AB, "stack(a, b)", A_ON_B, episode=0),
    Step(A_ON_B, "stack(a, b)", A_ON_B, episode=0),
    Step(APART, "stack(a, b)", A_ON_B, episode=1),
    Step(A_ON_B, "stack(a, b)", A_ON_B, episode=1),
]


def test_visited_states_are_each_episodes_first_state_then_every_next_state():
    assert visited_states(RUN) == [APART, NEAR_AB, A_ON_B, A_ON_B, APART, A_ON_B, A_ON_B]


def test_summary_reports_every_metric_of_a_hand_computed_run():
    summary = summarize(RUN)
    # visits: APART 2, NEAR_AB 1, A_ON_B 4 of 7
    p = np.array([2, 1, 4]) / 7
    assert (summary.interactions, summary.episodes, summary.visited_states) == (5, 2, 7)
    assert summary.unique_scene_graphs == 3
    assert summary.growth_curve == (2, 3, 3, 3, 3)
    assert summary.state_entropy == pytest.approx(float(-(p * np.log(p)).sum()))
    # episode 0: three new pairs; episode 1: (APART, stack) new, (A_ON_B, stack) 1 -> 2
    assert summary.information_gain_per_episode == pytest.approx((math.log(2), (math.log(2) + math.log(1.5)) / 2))
    # APART: near -> NEAR_AB, stack -> A_ON_B, 2 visits of 5; the other states have one action each
    assert summary.empowerment == pytest.approx(2 * math.log(2) / 5)
    assert summary.empowered_states == 3


def test_summary_survives_a_json_round_trip():
    summary = summarize(RUN)
    assert ExplorationSummary.from_dict(json.loads(json.dumps(summary.to_dict(), allow_nan=False))) == summary


def test_an_empty_run_has_no_summary():
    with pytest.raises(ValueError, match="at least one interaction"):
        summarize([])


def test_interleaved_episodes_are_an_error_that_names_the_interaction():
    interleaved = [RUN[0], RUN[3], RUN[1]]
    with pytest.raises(ValueError, match="interaction 2 returns to episode 0"):
        episodes_of(interleaved)
