"""The NumPy index behind `Memory`: scene graphs as byte columns, and their edit distance to a query all at once.

It knows object names, relation codes and arrays; it knows nothing of SQLite, visits or transitions.

Encoding. Every object name ever stored gets a universe index j (in order of first appearance). A
graph is a vector of uint8 *cells*, laid out so that the universe can grow without re-encoding:

    cell j(j+1)/2          presence of node j (1 or 0)
    cell j(j+1)/2 + 1 + i  the pair {i, j}, i < j: 0 no edge, 1 + 2r relation r from the lower-named
                           object to the higher-named one, 2 + 2r relation r the other way

Symmetric relations are stored subject < object, so they always take the odd code. The cells of all
stored graphs form one (cells x rows) matrix, one contiguous line per cell. A graph's key is its
cell vector up to its last non-zero cell, so equal graphs have equal keys whatever the universe size.

Distance. With c the query's cells and x a stored graph's, edit distance per cell is
T[c][x] = 0 if equal, 1 if one is empty or both point the same way, 2 if they point opposite ways.
Summing T over every cell costs a pass per cell of the universe; instead, with n + e the number of
non-zero cells of the stored graph (its nodes plus edges, kept per row),

    d = (n + e) + |V_q| + sum over query nodes j of (-2 x_j) + sum over query edges p of T'[c_p][x_p]

where T'[c][x] = T[c][x] - [x != 0] (a query edge against no edge adds 1, against itself -1). Query
nodes and edges outside the universe meet only empty cells and add 1 each. The cost of a retrieval is
one pass over the stored rows per node and edge of the *query*, independent of the universe size.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from .graph import Relation, RelationVocabulary, SceneGraph, SceneGraphError

_MIN_ROWS = 64
_TERMS_PER_GROUP = 63  # each term moves a sum by at most 2, so 63 of them fit int8


def node_cell(j: int) -> int:
    """Cell of node j's presence."""
    return j * (j + 1) // 2


def pair_cell(i: int, j: int) -> int:
    """Cell of the unordered pair {i, j} of universe indices."""
    if i > j:
        i, j = j, i
    return j * (j + 1) // 2 + 1 + i


def cells_for(universe: int) -> int:
    """Cells needed for a universe of that many names."""
    return universe * (universe + 1) // 2


def cell_meaning(cell: int) -> tuple[int, int]:
    """(i, j) for the pair cell {i, j}, or (-1, j) for node j's presence cell."""
    j = (math.isqrt(8 * cell + 1) - 1) // 2
    offset = cell - node_cell(j)
    return (offset - 1, j) if offset else (-1, j)


@dataclass(frozen=True)
class Encoded:
    """A graph's non-zero cells (for names in the universe) and how much of it lies outside it."""

    cells: tuple[int, ...]
    values: tuple[int, ...]
    outside_nodes: int = 0
    outside_edges: int = 0

    @property
    def key(self) -> bytes:
        """The cell vector up to its last non-zero cell; defined only when nothing lies outside."""
        if not self.cells:
            return b""
        vector = np.zeros(max(self.cells) + 1, np.uint8)
        vector[list(self.cells)] = self.values
        return vector.tobytes()


class SceneIndex:
    """Encoded scene graphs of one relation vocabulary, with batched edit distance to a query.

    Rows are numbered in order of addition. Memory: one byte per cell of the universe per row plus
    four bytes per row, the arrays growing by doubling.
    """

    def __init__(self, relations: RelationVocabulary) -> None:
        if 1 + 2 * len(relations.names) > 255:
            raise ValueError(f"at most 127 relation types fit a byte code, got {len(relations.names)}")
        self.relations = relations
        self._relation_code = {name: i for i, name in enumerate(relations.names)}
        self._tables = _query_tables(len(relations.names))
        self.names: list[str] = []
        self._name_index: dict[str, int] = {}
        self._cells = np.zeros((0, _MIN_ROWS), np.uint8)
        self._size = np.zeros(_MIN_ROWS, np.int32)
        self.rows = 0
        self._keys: dict[bytes, int] = {}

    # --- encoding -------------------------------------------------------------------------------

    def encode(self, nodes: Iterable[str], edges: Iterable[Relation], grow: bool) -> Encoded:
        """Encode a canonical graph; `grow` adds unknown names to the universe, else counts them outside."""
        nodes = list(nodes)
        if grow:
            for name in nodes:
                self._learn(name)
        cells: dict[int, int] = {}
        outside_nodes = 0
        for name in nodes:
            j = self._name_index.get(name)
            if j is None:
                outside_nodes += 1
            else:
                cells[node_cell(j)] = 1
        outside_edges = 0
        for edge in edges:
            code = self._edge_code(edge)
            i, j = self._name_index.get(edge.subject), self._name_index.get(edge.object)
            if i is None or j is None:
                outside_edges += 1
            else:
                cells[pair_cell(i, j)] = code
        ordered = sorted(cells)
        return Encoded(tuple(ordered), tuple(cells[c] for c in ordered), outside_nodes, outside_edges)

    def _edge_code(self, edge: Relation) -> int:
        r = self._relation_code.get(edge.relation)
        if r is None:
            raise SceneGraphError(
                f"relation {edge.relation!r} in {edge} is not in this memory's vocabulary {list(self.relations.names)}"
            )
        return 1 + 2 * r if edge.subject < edge.object else 2 + 2 * r

    def _learn(self, name: str) -> None:
        if name in self._name_index:
            return
        self._name_index[name] = len(self.names)
        self.names.append(name)
        needed = cells_for(len(self.names))
        if needed > self._cells.shape[0]:
            grown = np.zeros((max(needed, 2 * self._cells.shape[0]), self._cells.shape[1]), np.uint8)
            grown[: self._cells.shape[0]] = self._cells
            self._cells = grown

    def learn_names(self, names: Iterable[str]) -> None:
        """Add names to the universe (in this order) without storing a graph."""
        for name in names:
            self._learn(name)

    def decode(self, row: int) -> SceneGraph:
        """The stored graph of a row, rebuilt from its cells."""
        column = self._cells[: cells_for(len(self.names)), row]
        nodes: list[str] = []
        edges: list[Relation] = []
        for cell in np.flatnonzero(column).tolist():
            i, j = cell_meaning(cell)
            if i < 0:
                nodes.append(self.names[j])
            else:
                edges.append(self._decode_edge(self.names[i], self.names[j], int(column[cell])))
        return SceneGraph(nodes, edges, self.relations)

    def _decode_edge(self, a: str, b: str, code: int) -> Relation:
        low, high = sorted((a, b))
        relation = self.relations.names[(code - 1) // 2]
        return Relation(low, relation, high) if code % 2 else Relation(high, relation, low)

    # --- rows -----------------------------------------------------------------------------------

    def find(self, encoded: Encoded) -> int | None:
        """Row of an encoded graph, or None when it was never added."""
        if encoded.outside_nodes or encoded.outside_edges:
            return None
        return self._keys.get(encoded.key)

    def append(self, encoded: Encoded) -> int:
        """Store a new graph (encoded with grow=True) and return its row."""
        key = encoded.key
        if encoded.outside_nodes or encoded.outside_edges or key in self._keys:
            raise ValueError("append needs a new graph encoded with grow=True")
        self._reserve(self.rows + 1)
        row = self.rows
        self._cells[list(encoded.cells), row] = encoded.values
        self._size[row] = len(encoded.cells)
        self._keys[key] = row
        self.rows += 1
        return row

    def extend(self, cells: np.ndarray) -> int:
        """Store many new graphs given directly as a (graphs x cells) uint8 matrix over known names.

        For bulk loading (benchmarks, rebuilding); every row must be a distinct graph not yet stored,
        valid under this encoding. Returns the first new row.
        """
        cells = np.ascontiguousarray(cells, dtype=np.uint8)
        count, width = cells.shape
        if width > cells_for(len(self.names)):
            raise ValueError(f"{width} cells given, the universe of {len(self.names)} names has fewer")
        keys = _row_keys(cells)
        first = self.rows
        fresh = dict(zip(keys, range(first, first + count), strict=True))
        if len(fresh) != count or any(key in self._keys for key in keys):
            raise ValueError("extend needs distinct graphs that are not yet stored")
        self._reserve(first + count)
        self._cells[:width, first : first + count] = cells.T
        self._size[first : first + count] = np.count_nonzero(cells, axis=1)
        self._keys.update(fresh)
        self.rows += count
        return first

    def _reserve(self, rows: int) -> None:
        capacity = self._cells.shape[1]
        if rows <= capacity:
            return
        capacity = max(rows, 2 * capacity)
        grown = np.zeros((self._cells.shape[0], capacity), np.uint8)
        grown[:, : self.rows] = self._cells[:, : self.rows]
        self._cells = grown
        size = np.zeros(capacity, np.int32)
        size[: self.rows] = self._size[: self.rows]
        self._size = size

    # --- distance -------------------------------------------------------------------------------

    def distances(self, query: Encoded, query_size: int) -> np.ndarray:
        """Edit distance from the query to every stored row, as int32, in row order.

        `query_size` is |V_q| (the query's node count, inside the universe or not). Cost: one pass
        over the rows per node and edge of the query, in int8 (a node adds at most 2 to the range of
        the sum, an edge 1; groups of terms that fit int8 are summed, then added to the base).
        """
        n = self.rows
        distance = self._size[:n] + np.int32(query_size + query.outside_edges)
        terms = list(zip(query.cells, query.values, strict=True))
        for start in range(0, len(terms), _TERMS_PER_GROUP):
            distance += self._partial_sum(terms[start : start + _TERMS_PER_GROUP], n)
        return distance

    def _partial_sum(self, terms: list[tuple[int, int]], n: int) -> np.ndarray:
        """Sum over `terms` of -2 x (node cells) or T'[c][x] (pair cells), in int8."""
        total = np.zeros(n, np.int8)
        scratch = np.empty(n, np.int8)
        for cell, value in terms:
            line = self._cells[cell, :n]
            if cell_meaning(cell)[0] < 0:
                line = line.view(np.int8)
                total -= line
                total -= line
            else:
                np.take(self._tables[value], line, out=scratch)
                total += scratch
        return total

    def nbytes(self) -> int:
        """Bytes held by the arrays (capacity included), not the key dictionary."""
        return self._cells.nbytes + self._size.nbytes


def _query_tables(relation_count: int) -> np.ndarray:
    """T'[c][x] = T[c][x] - [x != 0] for every query code c (row 0 unused), as int8."""
    codes = 1 + 2 * relation_count
    table = np.zeros((codes, codes), np.int8)
    for c in range(1, codes):
        for x in range(codes):
            table[c, x] = _pair_cost(c, x) - (x != 0)
    return table


def _pair_cost(a: int, b: int) -> int:
    """Edit distance between two pair codes: 0 equal, 1 insert/delete/relabel, 2 opposite directions."""
    if a == b:
        return 0
    if a == 0 or b == 0 or a % 2 == b % 2:
        return 1
    return 2


def pair_cost_table(relation_count: int) -> np.ndarray:
    """The full K x K table T of `_pair_cost` (K = 1 + 2R), for tests and documentation."""
    codes = 1 + 2 * relation_count
    return np.array([[_pair_cost(a, b) for b in range(codes)] for a in range(codes)], np.int8)


def _row_keys(cells: np.ndarray) -> Sequence[bytes]:
    """Each row's key: its bytes up to its last non-zero cell."""
    count, width = cells.shape
    if width == 0:
        return [b""] * count
    nonzero = cells != 0
    ends = np.where(nonzero.any(axis=1), width - np.argmax(nonzero[:, ::-1], axis=1), 0).tolist()
    buffer = cells.tobytes()
    return [buffer[r * width : r * width + end] for r, end in enumerate(ends)]
