"""The exploration memory: visits, transitions, retrieval by edit distance < tau, and its SQLite file."""

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ive.scene import (
    NEAR,
    STACKED_ON,
    Memory,
    MemoryStoreError,
    RelationVocabulary,
    Retrieved,
    SceneGraph,
    SceneGraphError,
    TransitionRecord,
    edit_distance,
)
from ive.scene._index import SceneIndex, cell_meaning, node_cell, pair_cell, pair_cost_table
from test_edit_distance import networkx_distance, scene_graphs

POOL = ["a", "b", "c", "d", "Red Block", "pan", "x1", "x2", "x3"]


def _g(nodes, *edges):
    return SceneGraph(nodes.split(), edges)


A = _g("a b c", ("a", STACKED_ON, "b"))
B = _g("a b c", ("a", STACKED_ON, "b"), ("b", NEAR, "c"))
C = _g("a b c", ("b", STACKED_ON, "a"))
D = _g("a b")


# --- retrieval equals edit distance ------------------------------------------------------------


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(scene_graphs(names=POOL, max_nodes=6), max_size=25),
    st.lists(scene_graphs(names=POOL + ["never stored"], max_nodes=6), min_size=1, max_size=4),
    st.integers(0, 8),
)
@pytest.mark.slow
def test_memory_distances_equal_edit_distance_on_random_memories(graphs, queries, tau):
    memory = Memory()
    for i, graph in enumerate(graphs):
        memory.add(graph, step=i)
        for query in queries if i % 5 == 0 else ():  # also mid-way, before later names arrive
            _check_against_edit_distance(memory, query, tau)
    for query in queries + graphs[:3]:
        _check_against_edit_distance(memory, query, tau)


def _check_against_edit_distance(memory: Memory, query: SceneGraph, tau: int) -> None:
    stored = list(memory)
    assert memory.distances(query).tolist() == [edit_distance(query, g) for g in stored]
    expected = sorted((edit_distance(query, g), i) for i, g in enumerate(stored) if edit_distance(query, g) < tau)
    assert [(r.distance, stored.index(r.graph)) for r in memory.retrieve(query, tau)] == expected


def test_memory_retrieval_matches_networkx():
    memory = Memory()
    for graph in (A, B, C, D):
        memory.add(graph)
    query = _g("a b d", ("b", STACKED_ON, "a"), ("d", NEAR, "a"))
    for found in memory.retrieve(query, tau=100):
        assert found.distance == networkx_distance(query, found.graph)


def test_pair_cost_table_is_the_edit_distance_between_pair_codes():
    # codes: 0 none, 1/2 Stacked On low->high / high->low, 3 Near (always low->high)
    assert pair_cost_table(2).tolist() == [
        [0, 1, 1, 1, 1],
        [1, 0, 2, 1, 2],
        [1, 2, 0, 2, 1],
        [1, 1, 2, 0, 2],
        [1, 2, 1, 2, 0],
    ]


def test_cell_layout_grows_without_moving_old_cells():
    cells = [node_cell(j) for j in range(60)] + [pair_cell(i, j) for j in range(60) for i in range(j)]
    assert sorted(cells) == list(range(len(cells)))  # dense, and each universe is a prefix of the next
    pairs = [(i, j) for j in range(60) for i in range(j)]
    assert all(cell_meaning(pair_cell(i, j)) == (i, j) == cell_meaning(pair_cell(j, i)) for i, j in pairs)
    assert all(cell_meaning(node_cell(j)) == (-1, j) for j in range(60))


# --- retrieval semantics -----------------------------------------------------------------------


def test_retrieve_returns_graphs_closer_than_tau_nearest_first_ties_by_first_visit():
    memory = Memory()
    for graph in (B, C, A, D):
        memory.add(graph)
    found = memory.retrieve(A, tau=3)
    assert [(r.graph, r.distance) for r in found] == [(A, 0), (B, 1), (C, 2), (D, 2)]
    assert [r.graph for r in memory.retrieve(A, tau=2)] == [A, B]  # strictly less than tau
    assert memory.retrieve(A, tau=0) == []
    assert [r.graph for r in memory.retrieve(A, tau=3, limit=3)] == [A, B, C]
    assert memory.retrieve(A, tau=3, limit=0) == []
    assert all(isinstance(r, Retrieved) for r in found)


def test_retrieve_from_an_empty_memory_and_with_unknown_objects():
    assert Memory().retrieve(A, tau=10) == []
    memory = Memory()
    memory.add(A)
    query = _g("a b c ghost", ("ghost", NEAR, "a"), ("a", STACKED_ON, "b"))
    assert [r.distance for r in memory.retrieve(query, tau=10)] == [2]
    assert query not in memory and memory.visits(query) == 0


def test_retrieve_rejects_a_negative_limit():
    with pytest.raises(ValueError, match="limit"):
        Memory().retrieve(A, tau=1, limit=-1)


# --- visits and transitions --------------------------------------------------------------------


def test_add_counts_visits_with_first_and_last_step():
    memory = Memory()
    assert memory.add(A, step=3) == 1
    assert memory.add(B) == 1
    assert memory.add(A, step=7) == 2
    assert memory.add(SceneGraph(["c", "b", "a"], [("a", STACKED_ON, "b")]), step=5) == 3  # the same scene
    assert len(memory) == 2 and A in memory and C not in memory and "A" not in memory
    assert memory.visits(A) == 3 and memory.visits(C) == 0
    (found,) = memory.retrieve(A, tau=1)
    assert (found.visits, found.first_step, found.last_step) == (3, 3, 7)
    assert memory.retrieve(B, tau=1)[0].first_step is None


def test_add_rejects_bad_steps_and_relations_outside_the_vocabulary():
    memory = Memory()
    with pytest.raises(ValueError, match="step"):
        memory.add(A, step=-1)
    odd = SceneGraph(["a", "b"], [("a", "Inside", "b")], RelationVocabulary(("Inside",), frozenset()))
    with pytest.raises(SceneGraphError, match="Inside"):
        memory.add(odd)
    with pytest.raises(SceneGraphError, match="Inside"):
        memory.retrieve(odd, tau=1)
    assert len(memory) == 0


def test_a_memory_holds_any_relation_vocabulary():
    relations = RelationVocabulary(("Inside", "Left Of", "Touching"), frozenset({"Touching"}))
    memory = Memory(relations)
    g = SceneGraph(["box", "cup", "pen"], [("cup", "Inside", "box"), ("pen", "Touching", "cup")], relations)
    h = SceneGraph(["box", "cup"], [("box", "Left Of", "cup")], relations)
    memory.add(g)
    memory.add(h)
    assert [(r.graph, r.distance) for r in memory.retrieve(h, tau=10)] == [(h, 0), (g, edit_distance(h, g))]


def test_transitions_keep_the_history_in_order():
    memory = Memory()
    first = memory.add_transition(A, ["pick a", "place a on c"], B, "ok", step=0)
    memory.add_transition(B, ("push b",), C, {"ok": False, "reason": "blocked"}, step=1)
    memory.add_transition(C, [], D, "no-op")
    assert first == TransitionRecord(A, ("pick a", "place a on c"), B, "ok", 0)
    assert [t.after for t in memory.transitions()] == [B, C, D]
    assert [t.before for t in memory.transitions(last=2)] == [B, C]
    assert memory.transitions(last=0) == [] and len(memory.transitions(last=10)) == 3
    assert memory.transitions()[1].outcome == {"ok": False, "reason": "blocked"}
    assert len(memory) == 0  # transitions do not count visits


def test_add_transition_rejects_a_bare_string_of_skills_and_unserialisable_outcomes():
    memory = Memory()
    with pytest.raises(TypeError, match="one string"):
        memory.add_transition(A, "pick a", B, "ok")
    with pytest.raises(TypeError, match="JSON"):
        memory.add_transition(A, ["pick a"], B, {"when": object()})
    assert memory.transitions() == []


# --- growth and bulk loading -------------------------------------------------------------------


def test_index_grows_with_new_object_names_and_many_graphs():
    rng = np.random.default_rng(0)
    memory = Memory()
    graphs = []
    for i in range(300):
        names = [f"o{k}" for k in rng.choice(40, size=rng.integers(1, 6), replace=False)]
        edges = [(names[k], STACKED_ON, names[k + 1]) for k in range(len(names) - 1) if rng.random() < 0.5]
        graphs.append(SceneGraph(names, edges))
        memory.add(graphs[-1], step=i)
    stored = list(memory)
    assert set(stored) == set(graphs)
    for query in graphs[::37]:
        assert memory.distances(query).tolist() == [edit_distance(query, g) for g in stored]


def test_bulk_loaded_graphs_are_found_like_added_ones():
    added = Memory()
    for graph in (A, B, C):
        added.add(graph)
    index = SceneIndex(added.relations)
    index.learn_names(["a", "b", "c"])
    rows = []
    for graph in (A, B, C):
        encoded = index.encode(graph.nodes, graph.edges, grow=False)
        row = np.zeros(6, np.uint8)
        row[list(encoded.cells)] = encoded.values
        rows.append(row)
    bulk = Memory()
    bulk._add_encoded(["a", "b", "c"], np.array(rows))
    assert list(bulk) == [A, B, C] and B in bulk and bulk.visits(B) == 1
    assert bulk.distances(D).tolist() == added.distances(D).tolist()
    with pytest.raises(ValueError, match="distinct"):
        bulk._add_encoded([], np.array(rows[:1]))


# --- the SQLite file ---------------------------------------------------------------------------


def test_reopening_a_memory_file_restores_everything(tmp_path):
    path = tmp_path / "memory.sqlite"
    names = SceneGraph(["Red Block", "pan, big"], [("Red Block", STACKED_ON, "pan, big")])
    with Memory.open(path) as memory:
        memory.add(A, step=1)
        memory.add_many([B, A, names], step=2)
        memory.add_transition(A, ["pick a"], B, {"ok": True}, step=1)
        expected = [(r.graph, r.distance, r.visits, r.first_step, r.last_step) for r in memory.retrieve(A, 100)]
    with Memory.open(path) as memory:
        assert [(r.graph, r.distance, r.visits, r.first_step, r.last_step) for r in memory.retrieve(A, 100)] == expected
        assert names in memory and memory.visits(A) == 2
        assert memory.transitions() == [TransitionRecord(A, ("pick a",), B, {"ok": True}, 1)]
        memory.add(C, step=3)
    with Memory.open(path) as memory:
        assert list(memory) == [A, B, names, C]


def test_a_memory_file_keeps_its_relation_vocabulary(tmp_path):
    path = tmp_path / "memory.sqlite"
    relations = RelationVocabulary(("Inside",), frozenset())
    Memory.open(path, relations).close()
    with Memory.open(path) as memory:
        assert memory.relations == relations
    with pytest.raises(MemoryStoreError, match="holds relations"):
        Memory.open(path, RelationVocabulary(("Left Of",), frozenset()))


def test_a_file_that_is_not_a_memory_is_a_clear_error(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("not a database at all, just some text " * 20)
    with pytest.raises(MemoryStoreError, match="not a usable memory file"):
        Memory.open(path)


def test_a_failed_batch_leaves_file_and_index_in_agreement(tmp_path):
    path = tmp_path / "memory.sqlite"
    with Memory.open(path) as memory:
        memory.add(A)
        odd = SceneGraph(["a", "b"], [("a", "Inside", "b")], RelationVocabulary(("Inside",), frozenset()))
        with pytest.raises(SceneGraphError):
            memory.add_many([B, A, odd])
        assert list(memory) == [A] and memory.visits(A) == 1
    with Memory.open(path) as memory:
        assert list(memory) == [A] and memory.visits(A) == 1


_WRITER = textwrap.dedent(
    """
    import sys
    from ive.scene import SceneGraph, Memory
    memory = Memory.open(sys.argv[1])
    i = 0
    while True:
        graph = SceneGraph(["a", f"o{i}"], [("a", "Stacked On", f"o{i}")])
        memory.add(graph, step=i)
        memory.add_transition(graph, [f"skill {i}"], graph, {"i": i}, step=i)
        print(i, flush=True)
        i += 1
    """
)


def test_a_killed_process_loses_at_most_the_write_in_progress(tmp_path):
    path = tmp_path / "memory.sqlite"
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        for line in writer.stdout:
            if int(line) >= 200:
                break
        os.kill(writer.pid, signal.SIGKILL)
    finally:
        writer.kill()
        writer.wait()
        writer.stdout.close()
    confirmed = int(line)
    with Memory.open(path) as memory:
        history = memory.transitions()
        steps = [t.step for t in history]
        assert steps == list(range(len(steps))) and len(steps) > confirmed
        assert [t.outcome for t in history] == [{"i": i} for i in steps]
        assert len(memory) in (len(steps), len(steps) + 1)  # at most a graph whose transition was not written
        assert all(memory.visits(t.before) == 1 for t in history)
        memory.add(A)  # the file is still writable
