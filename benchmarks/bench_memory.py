"""Benchmark of `ive.scene.Memory` retrieval against networkx graph edit distance, on one core.

Prints: retrieval latency over 1e3 .. 1e6 stored 5-object scene graphs (Stacked On / Near), the time
of `networkx.graph_edit_distance` per pair measured in the same run, the speed-up per pair, a check
that the distances are identical, and the memory held per stored graph. It knows nothing of the agent.

    python benchmarks/bench_memory.py            # full run (1e6 graphs; about a minute)
    python benchmarks/bench_memory.py --quick    # up to 1e5 graphs, fewer networkx pairs

The stored graphs are distinct random 5-object scenes: each of the 10 pairs holds no edge, Stacked On
either way, or Near (4^10 = 1,048,576 scenes in all). They are bulk-loaded through the index's
encoding (`Memory._add_encoded`) so that filling 1e6 takes seconds; retrieval goes through the
public `Memory.retrieve`. Targets (issue 2): 1e6 in < 50 ms, >= 10,000x networkx per pair, identical
distances, < 300 bytes per stored graph.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import gc  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402

from ive.scene import NEAR, STACKED_ON, Memory, SceneGraph, edit_distance  # noqa: E402
from ive.scene._index import node_cell, pair_cell  # noqa: E402

OBJECTS = ("blue ring", "green star", "red round", "white heart", "yellow block")  # sorted: index = name order
PAIRS = [(i, j) for j in range(5) for i in range(j)]
TAU = 3


@dataclass(frozen=True)
class Scale:
    """Figures for one memory size."""

    graphs: int
    fill_s: float
    retrieve_ms: float
    scan_ms: float
    matches: float
    bytes_per_graph: float


def random_codes(count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` distinct scenes as (count x 10) pair codes in {0 none, 1/2 Stacked On up/down, 3 Near}."""
    numbers = rng.choice(4**10, size=count, replace=False)
    return ((numbers[:, None] // 4 ** np.arange(10)) % 4).astype(np.uint8)


def cells_of(codes: np.ndarray) -> np.ndarray:
    """The index's cell layout for 5 objects, all present: node cells 1, pair cells the codes."""
    cells = np.zeros((len(codes), node_cell(5)), np.uint8)
    cells[:, [node_cell(j) for j in range(5)]] = 1
    cells[:, [pair_cell(i, j) for i, j in PAIRS]] = codes
    return cells


def scene_of(codes: np.ndarray) -> SceneGraph:
    """The SceneGraph those 10 pair codes describe."""
    edges = []
    for (i, j), code in zip(PAIRS, codes.tolist(), strict=True):
        low, high = OBJECTS[i], OBJECTS[j]
        if code == 1:
            edges.append((low, STACKED_ON, high))
        elif code == 2:
            edges.append((high, STACKED_ON, low))
        elif code == 3:
            edges.append((low, NEAR, high))
    return SceneGraph(OBJECTS, edges)


def median_ms(run, repeats: int) -> float:
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def measure(count: int, queries: list[SceneGraph], rng: np.random.Generator) -> tuple[Scale, Memory]:
    cells = cells_of(random_codes(count, rng))
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    start = time.perf_counter()
    memory = Memory()
    memory._add_encoded(OBJECTS, cells)
    fill = time.perf_counter() - start
    del cells
    gc.collect()
    held = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    repeats = 7 if count >= 10**6 else 15
    retrieve = statistics.median(median_ms(lambda q=q: memory.retrieve(q, TAU), repeats) for q in queries)
    scan = statistics.median(median_ms(lambda q=q: memory.distances(q), repeats) for q in queries)
    matches = statistics.mean(len(memory.retrieve(q, TAU)) for q in queries)
    return Scale(count, fill, retrieve, scan, matches, held / count), memory


def named(graph: SceneGraph) -> nx.DiGraph:
    g = graph.to_networkx()
    for node in g.nodes:
        g.nodes[node]["name"] = node
    return g


def networkx_distance(a: SceneGraph, b: SceneGraph) -> float:
    return nx.graph_edit_distance(
        named(a),
        named(b),
        node_subst_cost=lambda x, y: 0 if x["name"] == y["name"] else 10_000,
        edge_subst_cost=lambda e1, e2: 0 if e1["relation"] == e2["relation"] else 1,
    )


def compare_networkx(memory: Memory, queries: list[SceneGraph], pairs: int, rng: np.random.Generator):
    """networkx seconds per pair, and whether networkx, edit_distance and the memory all agree."""
    stored = rng.choice(len(memory), size=pairs, replace=False)
    agree, seconds = True, []
    for k, row in enumerate(stored.tolist()):
        query = queries[k % len(queries)]
        graph = memory._index.decode(row)
        start = time.perf_counter()
        reference = networkx_distance(query, graph)
        seconds.append(time.perf_counter() - start)
        agree &= reference == edit_distance(query, graph) == int(memory.distances(query)[row])
    return statistics.median(seconds), agree


def check_sample(memory: Memory, queries: list[SceneGraph], sample: int, rng: np.random.Generator) -> bool:
    """The batched distances equal `edit_distance` on a random sample of stored graphs."""
    rows = rng.choice(len(memory), size=min(sample, len(memory)), replace=False).tolist()
    for query in queries:
        batched = memory.distances(query)
        if any(int(batched[r]) != edit_distance(query, memory._index.decode(r)) for r in rows):
            return False
    return True


def add_rate(path: str | None, count: int) -> float:
    """Microseconds per public `Memory.add` of a new 5-object scene, in memory or committed to SQLite."""
    graphs = [scene_of(codes) for codes in random_codes(count, np.random.default_rng(1))]
    memory = Memory() if path is None else Memory.open(path)
    start = time.perf_counter()
    for step, graph in enumerate(graphs):
        memory.add(graph, step=step)
    elapsed = time.perf_counter() - start
    memory.close()
    return 1e6 * elapsed / count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="up to 1e5 graphs and 10 networkx pairs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    sizes = [10**3, 10**4, 10**5] if args.quick else [10**3, 10**4, 10**5, 10**6]
    queries = [scene_of(codes) for codes in random_codes(5, rng)]

    print(
        f"numpy {np.__version__}, networkx {nx.__version__}, Python {platform.python_version()}, "
        f"{platform.machine()}, {os.cpu_count()} CPUs visible, BLAS/OMP threads = 1"
    )
    print(f"queries: 5 random 5-object scenes, tau = {TAU} (retrieve = scan + threshold + sort + rebuild results)")
    columns = ("graphs", "fill s", "retrieve ms", "scan ms", "ns/pair", "matches", "B/graph")
    print(" ".join(f"{name:>{width}}" for name, width in zip(columns, (9, 7, 12, 8, 8, 8, 8), strict=True)))
    scales = []
    for count in sizes:
        scale, memory = measure(count, queries, rng)
        scales.append(scale)
        per_pair = 1e6 * scale.retrieve_ms / count
        print(
            f"{count:>9,} {scale.fill_s:>7.2f} {scale.retrieve_ms:>12.2f} {scale.scan_ms:>8.2f} {per_pair:>8.1f} "
            f"{scale.matches:>8.1f} {scale.bytes_per_graph:>8.1f}"
        )

    pairs = 10 if args.quick else 30
    nx_seconds, agree = compare_networkx(memory, queries, pairs, rng)
    sample_ok = check_sample(memory, queries, 2000, rng)
    largest = scales[-1]
    per_pair_s = largest.retrieve_ms / 1e3 / largest.graphs
    print(f"networkx.graph_edit_distance: median {1e3 * nx_seconds:.2f} ms per pair over {pairs} pairs")
    print(
        f"speed-up per pair at {largest.graphs:,} graphs: {nx_seconds / per_pair_s:,.0f}x "
        f"(networkx {1e3 * nx_seconds:.2f} ms vs memory {1e9 * per_pair_s:.1f} ns)"
    )
    with tempfile.TemporaryDirectory() as folder:
        on_disk = add_rate(os.path.join(folder, "memory.sqlite"), 2000)
    print(
        f"Memory.add of a new scene: {add_rate(None, 20000):.1f} us in memory, "
        f"{on_disk:.1f} us committed to SQLite (WAL, synchronous=NORMAL)"
    )
    print(
        f"distances identical to networkx on {pairs} pairs: {agree}; "
        f"to edit_distance on 2000 stored graphs x {len(queries)} queries: {sample_ok}"
    )
    met = [
        (f"retrieve over {largest.graphs:,} < 50 ms", largest.retrieve_ms < 50),
        (">= 10,000x networkx per pair", nx_seconds / per_pair_s >= 1e4),
        ("identical distances", agree and sample_ok),
        ("< 300 bytes per stored graph", largest.bytes_per_graph < 300),
    ]
    print("targets: " + "; ".join(f"{name}: {'met' if ok else 'NOT met'}" for name, ok in met))


if __name__ == "__main__":
    main()
