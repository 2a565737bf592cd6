"""Graph edit distance between scene graphs whose nodes are identified by name.

Pure functions over `SceneGraph`; the batched form used by `Memory` lives in `ive.scene.memory`.
"""

from __future__ import annotations

from .graph import SceneGraph


def edit_distance(a: SceneGraph, b: SceneGraph) -> int:
    """Graph edit distance with nodes matched by name and unit costs.

    Definition: the cheapest sequence of node insertions/deletions, edge insertions/deletions and
    edge relabellings (each costing 1) that turns `a` into `b`, where an object is never renamed
    into another. With names fixed the optimal node map is the identity, so the distance is

        |V_a symmetric-difference V_b| + sum over ordered pairs (u, v) of
            1 if exactly one graph has an edge u -> v, 1 if both do with different relations, else 0

    (an edge that touches a deleted node is deleted too, at cost 1). This is exactly
    ``networkx.graph_edit_distance(a.to_networkx(), b.to_networkx(), node_subst_cost=0 if same name
    else prohibitive, edge_subst_cost=0 if same relation else 1)`` (Abu-Aisheh et al. 2015), which
    is exponential; this is O(|V| + |E|).

    Memory retrieval in the paper (Method, Memory Retrieval) thresholds this distance at tau.
    """
    cost = len(set(a.nodes) ^ set(b.nodes))
    edges_a = {(e.subject, e.object): e.relation for e in a.edges}
    edges_b = {(e.subject, e.object): e.relation for e in b.edges}
    for pair, relation in edges_a.items():
        other = edges_b.get(pair)
        if other is None or other != relation:
            cost += 1
    cost += sum(1 for pair in edges_b if pair not in edges_a)
    return cost
