"""Exploration metrics of the paper's Appendix A: unique scene graphs, state entropy, information gain, empowerment.

Free functions over plain, hashable states and actions (a `SceneGraph`, a canonical skill string, a tuple);
this module knows nothing of simulators, models, memory or how the states were perceived.

Reference: "Evaluation Metrics for Exploration Capability", Appendix A of the IVE paper, which follows
Lidayan et al. (2025), "Intrinsically-motivated humans and agents in open-world exploration". All logarithms
are natural, so entropies, information gains and empowerments are in nats.

A run is a sequence of `Step`s: per interaction, the evaluation state before the action, the action, the
evaluation state after it, and the episode it belongs to. `summarize(interactions)` computes every metric at once.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

State = Hashable
Action = Hashable

DEFAULT_TOLERANCE = 1e-9
DEFAULT_MAX_ITERATIONS = 10_000

_NO_EPISODE = object()
_TINY = np.finfo(np.float64).tiny


@dataclass(frozen=True)
class Step:
    """One logged step of exploration: in `state` the agent did `action` and the scene became `next_state`.

    `episode` identifies the episode (a reset of the scene starts a new one). Within an episode each interaction
    is expected to start where the previous one ended; the metrics do not check it.
    """

    state: State
    action: Action
    next_state: State
    episode: int = 0


# --- diversity ------------------------------------------------------------------------------------


def unique_scene_graphs(states: Iterable[State]) -> int:
    """The number of distinct states among `states`: |{s : N_s > 0}|.

    Paper, Appendix A, "Unique Scene Graphs". Equal scene graphs are one state however they were written
    (`SceneGraph` hashes canonically). Cost O(n).
    """
    return len(set(states))


def growth_curve(states: Iterable[State]) -> np.ndarray:
    """Number of distinct states seen so far, after each state: ``curve[i] = |{states[0], ..., states[i]}|``.

    The growth curve of unique scene graphs plotted in the paper's exploration figure. Returns an int64 array
    of the same length as `states`; it starts at 1, never decreases and grows by at most 1 per step. Cost O(n).
    """
    seen: set[State] = set()
    curve = []
    for state in states:
        seen.add(state)
        curve.append(len(seen))
    return np.asarray(curve, dtype=np.int64)


def state_entropy(states: Iterable[State]) -> float:
    """Entropy of the state-visitation distribution, in nats (natural logarithm).

    Paper, Appendix A, "State Entropy": with N_s the number of visits to s and p(s) = N_s / sum_s' N_s',

        H(S) = -sum_s p(s) log p(s).

    It is 0 for a single state and log k for k states visited equally often; always 0 <= H <= log(#unique).
    This is the plug-in (maximum-likelihood) estimate; it is biased downward for few visits. Cost O(n).

    Raises ValueError on an empty sequence (the distribution is undefined).
    """
    counts = np.fromiter(Counter(states).values(), dtype=np.float64)
    if counts.size == 0:
        raise ValueError("state_entropy needs at least one state, got none")
    p = counts / counts.sum()
    return float(max(0.0, -np.sum(p * np.log(p))))


# --- information gain -----------------------------------------------------------------------------


@dataclass(frozen=True)
class InformationGain:
    """Information gain per episode and its mean.

    `per_episode[e]` is IG^e, or None for an episode with no interactions (its IG is 0/0). `mean` is the mean
    over the episodes that have a value, or None when none has.
    """

    per_episode: tuple[float | None, ...]
    mean: float | None


def information_gain(episodes: Iterable[Iterable[tuple[State, Action]]]) -> InformationGain:
    """Information gain IG^e of each episode, from the (state, action) pairs it took, in nats.

    Paper, Appendix A, "Information Gain": with N^e_{s,a} the number of times action a was taken in state s in
    episodes 1..e (this one included) and IG_0^e(s, a) = log(1 + N^e_{s,a}),

        IG^e = sum_{(s,a)} [IG_0^e(s,a) - IG_0^{e-1}(s,a)] / sum_{(s,a)} [N^e_{s,a} - N^{e-1}_{s,a}].

    The denominator is the number of interactions in episode e, so IG^e is the mean log-count increase per
    interaction: log 2 when every pair is new and taken once, falling towards 0 as pairs repeat. An empty episode
    has no value (None) and still counts as an episode; the order of pairs within an episode does not matter.
    Cost O(total interactions).
    """
    counts: Counter[tuple[State, Action]] = Counter()
    per_episode: list[float | None] = []
    for episode in episodes:
        taken = Counter(episode)
        interactions = sum(taken.values())
        if interactions == 0:
            per_episode.append(None)
            continue
        gain = sum(math.log1p(counts[pair] + n) - math.log1p(counts[pair]) for pair, n in taken.items())
        counts.update(taken)
        per_episode.append(gain / interactions)
    values = [v for v in per_episode if v is not None]
    return InformationGain(tuple(per_episode), sum(values) / len(values) if values else None)


# --- empowerment ----------------------------------------------------------------------------------


def channel_capacity(
    channel: np.ndarray, tolerance: float = DEFAULT_TOLERANCE, max_iterations: int = DEFAULT_MAX_ITERATIONS
) -> float:
    """Capacity max_{p(a)} I(s'; a) of a discrete channel, in nats, by the Blahut-Arimoto algorithm.

    `channel[a, j]` = p(s'_j | a): one row per action, each row a probability distribution. With
    q(s') = sum_a p(a) p(s'|a) and D(a) = KL(p(.|a) || q), each step sets p(a) <- p(a) exp(D(a)) / Z, starting from
    the uniform p. The capacity is bracketed by log sum_a p(a) exp(D(a)) <= C <= max_a D(a); iteration stops when
    the bracket is narrower than `tolerance` or after `max_iterations` steps, and returns the lower bound (so a run
    cut short by `max_iterations` under-, never over-estimates). A deterministic channel (every row one-hot) is
    answered exactly, log(#outcomes reached), without iterating. Blahut (1972), Arimoto (1972).
    Cost O(iterations * actions * outcomes). Convergence is linear when the optimal input is unique and fully
    supported, but only ~1/iterations when an action's optimal weight is 0 while it ties the others (three actions,
    each with two equally likely outcomes in a cycle); such channels run to `max_iterations` (tens of milliseconds
    for the default 10,000) and are then within about 1e-5 nats of the capacity.

    0 <= C <= min(log #actions, log #outcomes); C = log k for k actions with distinct deterministic outcomes and
    0 when every action has the same outcome distribution.
    """
    q_rows = np.asarray(channel, dtype=np.float64)
    if q_rows.ndim != 2 or q_rows.shape[0] == 0 or q_rows.shape[1] == 0:
        raise ValueError(f"a channel is a non-empty (actions x outcomes) matrix, got shape {q_rows.shape}")
    if np.any(q_rows < 0) or not np.allclose(q_rows.sum(axis=1), 1.0):
        raise ValueError(f"each row of a channel must be a probability distribution, got row sums {q_rows.sum(axis=1)}")
    q_rows = q_rows[:, q_rows.sum(axis=0) > 0]
    if q_rows.shape[0] == 1 or q_rows.shape[1] == 1:
        return 0.0
    if np.all(np.count_nonzero(q_rows, axis=1) == 1):
        return math.log(q_rows.shape[1])  # deterministic: use each reachable outcome equally often
    # D(a) = sum_j Q(a, j) log Q(a, j) - sum_j Q(a, j) log q(j): the first term is fixed, -H(p(.|a)).
    negative_entropy = np.sum(q_rows * np.log(np.where(q_rows > 0, q_rows, 1.0)), axis=1)
    p = np.full(q_rows.shape[0], 1.0 / q_rows.shape[0])
    lower = 0.0
    for _ in range(max_iterations):
        divergence = negative_entropy - q_rows @ np.log(np.maximum(p @ q_rows, _TINY))
        upper = divergence.max()
        weights = p * np.exp(divergence - upper)
        lower = float(np.log(weights.sum()) + upper)
        if upper - lower < tolerance:
            break
        p = weights / weights.sum()
    return max(0.0, lower)


@dataclass(frozen=True)
class Empowerment:
    """Empowerment averaged over visited states, with the per-state estimates it averages.

    `per_state[s]` is the estimated max_{p(a)} I(s'; a | s) and `visits[s]` the number of transitions from s (its
    weight). `mean` is None when there are no transitions.
    """

    mean: float | None
    per_state: dict[State, float] = field(default_factory=dict)
    visits: dict[State, int] = field(default_factory=dict)


def empowerment(
    transitions: Iterable[tuple[State, Action, State]],
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> Empowerment:
    """Empowerment E = max_{p(a)} I(s'; a | s) per state, averaged over states weighted by visits, in nats.

    Paper, Appendix A, "Empowerment":

        E(s) = max_{p(a)} sum_{s', a} p(s'|a, s) p(a) log [ p(s'|a, s) / sum_{a'} p(s'|a', s) p(a') ].

    The paper approximates p(s'|a) from scene-graph transition statistics and leaves the estimator open. Here:

    - p(s'|a, s) is the plug-in estimate N(s, a, s') / N(s, a) from the (s, a, s') triples; the actions are those
      taken in s at least once, the outcomes those observed.
    - E(s) is the capacity of that empirical channel, by Blahut-Arimoto (`channel_capacity`, to `tolerance` or
      `max_iterations`). A state where only one action was ever taken, or every action led to the same s', has 0.
    - The mean is sum_s N(s) E(s) / sum_s N(s), N(s) the number of transitions from s. States only ever reached,
      never acted in, have no estimate and no weight.

    The plug-in capacity is biased upward for few samples (a noisy action seen once looks deterministic), and it
    is bounded by log(#actions taken in s) and log(#outcomes seen from s), so it also depends on how many distinct
    actions were tried. Compare runs with similar numbers of interactions. Cost O(n + sum_s cost of BA at s).
    """
    counts: dict[State, dict[Action, Counter[State]]] = defaultdict(lambda: defaultdict(Counter))
    for state, action, next_state in transitions:
        counts[state][action][next_state] += 1
    per_state: dict[State, float] = {}
    visits: dict[State, int] = {}
    for state, by_action in counts.items():
        per_state[state] = channel_capacity(_empirical_channel(by_action), tolerance, max_iterations)
        visits[state] = sum(sum(outcomes.values()) for outcomes in by_action.values())
    total = sum(visits.values())
    mean = sum(visits[s] * per_state[s] for s in per_state) / total if total else None
    return Empowerment(mean, per_state, visits)


def _empirical_channel(by_action: dict[Action, Counter[State]]) -> np.ndarray:
    """The (actions x outcomes) matrix of N(s, a, s') / N(s, a) for one state s."""
    outcomes = list(dict.fromkeys(s for counter in by_action.values() for s in counter))
    column = {s: j for j, s in enumerate(outcomes)}
    matrix = np.zeros((len(by_action), len(outcomes)))
    for i, counter in enumerate(by_action.values()):
        for next_state, n in counter.items():
            matrix[i, column[next_state]] = n
    return matrix / matrix.sum(axis=1, keepdims=True)


# --- a whole run ----------------------------------------------------------------------------------


def visited_states(interactions: Iterable[Step]) -> list[State]:
    """The states a run visited, in order: each episode's first `state`, then every `next_state`.

    This is the sequence that unique scene graphs, the growth curve and state entropy are computed over in
    `summarize`: the initial state of every episode counts as a visit, and so does every state an interaction led
    to (a state the agent stays in counts once per interaction that left it there).
    """
    states: list[State] = []
    episode: object = _NO_EPISODE
    for interaction in interactions:
        if interaction.episode != episode:
            states.append(interaction.state)
            episode = interaction.episode
        states.append(interaction.next_state)
    return states


def episodes_of(interactions: Iterable[Step]) -> list[list[Step]]:
    """Interactions split into episodes, in run order; an episode is a maximal run of one `episode` id.

    Raises ValueError when an episode id comes back after another episode began (interleaved logs), since the
    order of episodes is what information gain counts over.
    """
    episodes: list[list[Step]] = []
    finished: set[int] = set()
    for i, interaction in enumerate(interactions):
        if episodes and episodes[-1][-1].episode == interaction.episode:
            episodes[-1].append(interaction)
            continue
        if interaction.episode in finished:
            raise ValueError(
                f"interaction {i} returns to episode {interaction.episode!r} after episode "
                f"{episodes[-1][-1].episode!r} began; expected each episode's interactions to be contiguous"
            )
        if episodes:
            finished.add(episodes[-1][-1].episode)
        episodes.append([interaction])
    return episodes


@dataclass(frozen=True)
class ExplorationSummary:
    """Every Appendix A metric of one run, as one JSON-serialisable record (`to_dict`, `from_dict`).

    `growth_curve[i]` is the number of unique states visited once interaction i is done (initial states of the
    episodes begun so far included). Entropies, information gains and empowerment are in nats.
    """

    interactions: int
    episodes: int
    visited_states: int
    unique_scene_graphs: int
    growth_curve: tuple[int, ...]
    state_entropy: float
    information_gain: float | None
    information_gain_per_episode: tuple[float | None, ...]
    empowerment: float | None
    empowered_states: int

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only: `json.dumps(summary.to_dict())` works (tuples become lists)."""
        record = asdict(self)
        record["growth_curve"] = list(self.growth_curve)
        record["information_gain_per_episode"] = list(self.information_gain_per_episode)
        return record

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> ExplorationSummary:
        """The summary `to_dict` wrote, e.g. after a JSON round trip."""
        values = dict(record)
        values["growth_curve"] = tuple(values["growth_curve"])
        values["information_gain_per_episode"] = tuple(values["information_gain_per_episode"])
        return cls(**values)


def summarize(
    interactions: Sequence[Step],
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> ExplorationSummary:
    """All exploration metrics of a run of `Step`s (Appendix A of the paper).

    - unique scene graphs, growth curve and state entropy over `visited_states(interactions)`;
    - information gain over the episodes (`episodes_of`), each episode the (state, action) pairs it took;
    - empowerment over the (state, action, next_state) triples; `tolerance` and `max_iterations` go to
      Blahut-Arimoto.

    Raises ValueError on a run with no interactions.
    """
    if not interactions:
        raise ValueError("summarize needs at least one interaction, got none")
    episodes = episodes_of(interactions)
    visited = visited_states(interactions)
    curve = growth_curve(visited)
    after_each = _indices_of_next_states(interactions)
    gain = information_gain([(i.state, i.action) for i in episode] for episode in episodes)
    power = empowerment(((i.state, i.action, i.next_state) for i in interactions), tolerance, max_iterations)
    return ExplorationSummary(
        interactions=len(interactions),
        episodes=len(gain.per_episode),
        visited_states=len(visited),
        unique_scene_graphs=unique_scene_graphs(visited),
        growth_curve=tuple(int(curve[k]) for k in after_each),
        state_entropy=state_entropy(visited),
        information_gain=gain.mean,
        information_gain_per_episode=gain.per_episode,
        empowerment=power.mean,
        empowered_states=len(power.per_state),
    )


def _indices_of_next_states(interactions: Sequence[Step]) -> list[int]:
    """Position in `visited_states(interactions)` of each interaction's `next_state`."""
    indices = []
    position = -1
    episode: object = _NO_EPISODE
    for interaction in interactions:
        if interaction.episode != episode:
            position += 1
            episode = interaction.episode
        position += 1
        indices.append(position)
    return indices
