"""Procedural object geometry for the tabletop: VimaBench-like shapes as unions of convex prisms, and colours.

Each shape is a list of convex pieces (a polygon at the bottom, the matching polygon at the top), so a
concave outline (ring, bowl, star, cross, heart, letters) collides as a compound of convex hulls and
renders as the union of the same pieces. This module is pure NumPy: it knows nothing of PyBullet,
scenes or agents.

Sizes follow VimaBench: each outline is built in its own proportions, then scaled per axis to the
bounding box in `SIZES`, whose source is given per shape. VimaBench scales its "kitting" meshes
(vima_bench/tasks/assets/kitting/*.obj, 20 units across) by (0.003 k, 0.003 k, 0.001 k / 1.1) with k
the per-shape factor of replace_fns.py's `_kit_obj_scale_map` (1.6 or 1.8), so a k = 1.6 shape is
0.096 m across and 0.0291 m tall, a k = 1.8 one 0.108 m and 0.0327 m; the box below is the mesh's own
extent times that scale, its long side matched to ive's long side (the shapes are laid at a random
yaw, so which axis is which does not matter).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ive.registry import Registry

_K16 = "kitting mesh, k = 1.6"
_K18 = "kitting mesh, k = 1.8"

SIZES: dict[str, tuple[tuple[float, float, float], str]] = {
    "block": ((0.07, 0.07, 0.07), "objects.py BLOCK size_range (0.07 m cube)"),
    "bowl": ((0.17, 0.1617, 0.06), "objects.py BOWL size_range 0.17 m across; ive's 0.06 m height"),
    "ring": ((0.096, 0.096, 0.0291), f"ring.obj 20 x 20, {_K16}; hole 0.423 of the outer radius"),
    "heart": ((0.095, 0.1034, 0.0327), f"heart.obj 19.16 x 17.59, {_K18}"),
    "star": ((0.1089, 0.1036, 0.0327), f"star.obj 19.18 x 20.17, {_K18}"),
    "cross": ((0.096, 0.096, 0.0291), f"cross.obj 20 x 20, {_K16}"),
    "round": ((0.096, 0.096, 0.0291), f"round.obj 20 x 20, {_K16}"),
    "triangle": ((0.096, 0.096, 0.0291), f"triangle.obj 20 x 20, {_K16}"),
    "pentagon": ((0.1029, 0.0978, 0.0328), f"pentagon.obj 19.05 x 18.12, {_K18}"),
    "hexagon": ((0.108, 0.0935, 0.0327), f"hexagon.obj 17.32 x 20, {_K18}"),
    "diamond": ((0.12, 0.096, 0.0291), f"diamond.obj 25 x 20, {_K16}"),
    "pan": ((0.16, 0.2411, 0.03), "REFERENCE-FACTS (0.16 x 0.24 x 0.03 m; VimaBench's pan is a scanned mesh)"),
    "letter T": ((0.108, 0.108, 0.0327), f"capital_letter_t.obj 20 x 20, {_K18}"),
    "letter E": ((0.1021, 0.0575, 0.0327), f"capital_letter_e.obj 10.65 x 18.91, {_K18}"),
    "letter V": ((0.1021, 0.0845, 0.0327), f"capital_letter_v.obj 15.65 x 18.91, {_K18}"),
    "L-shaped block": ((0.096, 0.096, 0.0291), f"right_angle.obj 20 x 20, {_K16}"),
}
"""Each shape's bounding box (x, y, z in m, in ive's axes) and where the size comes from (VimaBench's
vima_bench/tasks/components/encyclopedia/objects.py and its kitting meshes)."""

FLAT_HEIGHT = 0.035
"""Thickness the outlines are built with before `SIZES` scales them."""


@dataclass(frozen=True, eq=False)
class Piece:
    """One convex prism: `bottom[i]` and `top[i]` are matching corners (k, 3), counter-clockwise from above."""

    bottom: np.ndarray
    top: np.ndarray

    @property
    def vertices(self) -> np.ndarray:
        return np.concatenate([self.bottom, self.top])


@dataclass(frozen=True, eq=False)
class ShapeGeometry:
    """A shape's convex pieces in its body frame (origin at the centre of its bounding box)."""

    name: str
    pieces: tuple[Piece, ...]

    @property
    def vertices(self) -> np.ndarray:
        return np.concatenate([p.vertices for p in self.pieces])

    @property
    def size(self) -> np.ndarray:
        v = self.vertices
        return v.max(axis=0) - v.min(axis=0)

    @property
    def footprint_radius(self) -> float:
        """Radius of the smallest origin-centred circle holding the outline (for placement)."""
        return float(np.linalg.norm(self.vertices[:, :2], axis=1).max())


# --- building blocks ------------------------------------------------------------------------------


def _prism(polygon: np.ndarray, z0: float, z1: float) -> Piece:
    polygon = np.asarray(polygon, dtype=np.float64)
    if _signed_area(polygon) < 0:
        polygon = polygon[::-1]
    k = len(polygon)
    bottom = np.column_stack([polygon, np.full(k, z0)])
    top = np.column_stack([polygon, np.full(k, z1)])
    return Piece(bottom, top)


def _signed_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _regular(n: int, radius: float, phase: float = 0.0, center: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    angles = phase + 2 * math.pi * np.arange(n) / n
    return np.column_stack([center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles)])


def _rect(cx: float, cy: float, sx: float, sy: float, yaw: float = 0.0) -> np.ndarray:
    corners = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    return corners @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _bar(a: tuple[float, float], b: tuple[float, float], width: float) -> np.ndarray:
    """A rectangle of `width` from point a to point b (a letter stroke)."""
    (ax, ay), (bx, by) = a, b
    length = math.hypot(bx - ax, by - ay)
    return _rect((ax + bx) / 2, (ay + by) / 2, length, width, math.atan2(by - ay, bx - ax))


def _flat(polygons: list[np.ndarray], height: float = FLAT_HEIGHT) -> list[Piece]:
    return [_prism(poly, -height / 2, height / 2) for poly in polygons]


def _annulus(r_in: float, r_out: float, z0: float, z1: float, segments: int, flare: float = 0.0) -> list[Piece]:
    """A ring of trapezoid segments; `flare` moves the top outward (a bowl's sloped wall)."""
    pieces = []
    for i in range(segments):
        a0 = 2 * math.pi * i / segments
        a1 = 2 * math.pi * (i + 1) / segments
        ring = [(r_in, a0), (r_out, a0), (r_out, a1), (r_in, a1)]
        bottom = np.array([[r * math.cos(a), r * math.sin(a), z0] for r, a in ring])
        top = np.array([[(r + flare) * math.cos(a), (r + flare) * math.sin(a), z1] for r, a in ring])
        order = [0, 3, 2, 1] if _signed_area(bottom[:, :2]) < 0 else [0, 1, 2, 3]
        pieces.append(Piece(bottom[order], top[order]))
    return pieces


# --- the shapes --------------------------------------------------------------------------------------


def _block() -> list[Piece]:
    s = 0.07
    return [_prism(_rect(0, 0, s, s), -s / 2, s / 2)]


def _bowl() -> list[Piece]:
    h, base = 0.06, 0.01
    pieces = [_prism(_regular(10, 0.06), -h / 2, -h / 2 + base)]
    return pieces + _annulus(0.05, 0.06, -h / 2, h / 2, 10, flare=0.025)


def _ring() -> list[Piece]:
    return _annulus(0.423 * 0.07, 0.07, -FLAT_HEIGHT / 2, FLAT_HEIGHT / 2, 10)


def _heart() -> list[Piece]:
    s = 0.08  # side of the square; lobes are half-discs on its two upper sides
    square = _rect(0, 0, s, s, math.pi / 4)
    r = s / 2
    d = s / (2 * math.sqrt(2))
    lobes = [_regular(12, r, center=(d, sign * d)) for sign in (-1, 1)]
    polygons = [square, *lobes]
    shift = _center_offset(polygons)
    return _flat([p - shift for p in polygons])


def _star() -> list[Piece]:
    outer, inner = 0.07, 0.028
    phase = math.pi / 2
    inner_ring = _regular(5, inner, phase + math.pi / 5)
    tips = _regular(5, outer, phase)
    polygons = [inner_ring]
    for i in range(5):
        polygons.append(np.array([inner_ring[i - 1], tips[i], inner_ring[i]]))
    return _flat(polygons)


def _cross() -> list[Piece]:
    return _flat([_rect(0, 0, 0.14, 0.045), _rect(0, 0, 0.045, 0.14)])


def _round() -> list[Piece]:
    return _flat([_regular(16, 0.065)])


def _pan() -> list[Piece]:
    h, base, r = 0.03, 0.008, 0.08
    pieces = [_prism(_regular(10, r), -h / 2, -h / 2 + base)]
    pieces += _annulus(r - 0.008, r, -h / 2, h / 2, 10)
    pieces.append(_prism(_rect(0, r + 0.04, 0.025, 0.09), -h / 2, -h / 2 + 0.015))
    shift = np.array([0.0, 0.04, 0.0])  # centre the 0.16 x 0.24 bounding box
    return [Piece(p.bottom - shift, p.top - shift) for p in pieces]


def _letter_t() -> list[Piece]:
    w = 0.035
    return _flat([_rect(0.045, 0, w, 0.13), _rect(-0.0175, 0, 0.09, w)])


def _letter_e() -> list[Piece]:
    w = 0.03
    arms = [_rect(x, 0.015, w, 0.1) for x in (0.05, 0.0, -0.05)]
    return _flat([_rect(0, -0.05, 0.13, w), *arms])


def _letter_v() -> list[Piece]:
    w = 0.035
    return _flat([_bar((0.06, -0.055), (-0.055, -0.005), w), _bar((0.06, 0.055), (-0.055, 0.005), w)])


def _l_shape() -> list[Piece]:
    w = 0.04  # two arms of one width meeting at a right angle, as VimaBench's right_angle.obj
    polygons = [_rect(-0.05 + w / 2, 0, w, 0.1), _rect(w / 2, -0.05 + w / 2, 0.1 - w, w)]
    shift = _center_offset(polygons)
    return _flat([p - shift for p in polygons])


def _center_offset(polygons: list[np.ndarray]) -> np.ndarray:
    points = np.concatenate(polygons)
    return (points.max(axis=0) + points.min(axis=0)) / 2


_BUILDERS = {
    "block": _block,
    "bowl": _bowl,
    "ring": _ring,
    "heart": _heart,
    "star": _star,
    "cross": _cross,
    "round": _round,
    "triangle": lambda: _flat([_regular(3, 0.075, math.pi / 2)]),
    "pentagon": lambda: _flat([_regular(5, 0.07, math.pi / 2)]),
    "hexagon": lambda: _flat([_regular(6, 0.068)]),
    "diamond": lambda: _flat([np.array([[0.07, 0], [0, 0.045], [-0.07, 0], [0, -0.045]])]),
    "pan": _pan,
    "letter T": _letter_t,
    "letter E": _letter_e,
    "letter V": _letter_v,
    "L-shaped block": _l_shape,
}

SHAPES: tuple[str, ...] = tuple(_BUILDERS)
"""Names of VimaBench's shapes, which random scenes draw from (`shape_geometry` builds registered ones too)."""


@dataclass(frozen=True)
class ShapeSource:
    """How a shape is built: `build()` gives its convex pieces in metres, in its body frame; a `flat` one (a
    tangram piece) turns about the vertical axis only."""

    build: Callable[[], Sequence[Piece]]
    description: str
    flat: bool = False


SHAPE_SOURCES: Registry[ShapeSource] = Registry("shape", lambda source: source.description)
"""Every shape the simulator can build by name (`ive list shapes`): VimaBench's, then registered ones."""


def _vimabench_shape(name: str) -> Callable[[], list[Piece]]:
    return lambda: _scaled(_BUILDERS[name](), SIZES[name][0])


for _name in _BUILDERS:
    SHAPE_SOURCES.register(_name, ShapeSource(_vimabench_shape(_name), SIZES[_name][1]))


def flat_prism(polygon: np.ndarray, height: float) -> Piece:
    """A convex prism `height` (m) tall over a convex polygon (k, 2) in metres, its base at z = -height / 2."""
    return _prism(np.asarray(polygon, dtype=np.float64), -height / 2, height / 2)


def register_shape(name: str, build: Callable[[], Sequence[Piece]], description: str, *, flat: bool = False) -> None:
    """Make a shape of one's own buildable by name (an `ObjectSpec`'s shape, a preset's), at the size `build`
    gives, moved so its bounding box is centred on the body origin. Random scenes do not draw it. A `flat`
    shape turns about the vertical axis only (`ShapeSource`): a thin piece that a knock would tip onto its
    edge stays lying flat, as a tangram's pieces are meant to."""

    def centred() -> list[Piece]:
        pieces = list(build())
        vertices = np.concatenate([p.vertices for p in pieces])
        offset = (vertices.max(axis=0) + vertices.min(axis=0)) / 2
        return [Piece(p.bottom - offset, p.top - offset) for p in pieces]

    SHAPE_SOURCES.register(name, ShapeSource(centred, description, flat), stacklevel=2)


def is_flat(shape: str) -> bool:
    """Whether `shape` turns about the vertical axis only (`register_shape`'s ``flat``)."""
    source = SHAPE_SOURCES.get(shape)
    return source is not None and source.flat


COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.16, 0.16),
    "green": (0.20, 0.65, 0.25),
    "blue": (0.15, 0.35, 0.85),
    "yellow": (0.95, 0.85, 0.15),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.55, 0.25, 0.70),
    "pink": (0.95, 0.55, 0.70),
    "cyan": (0.20, 0.80, 0.85),
    "olive": (0.50, 0.50, 0.15),
    "white": (0.95, 0.95, 0.95),
    "brown": (0.50, 0.30, 0.15),
    "gray": (0.50, 0.50, 0.50),
}
"""Colour names and their RGB (0-1); VimaBench's palette plus white, brown and gray."""


class UnknownShapeError(ValueError):
    """A shape or colour name the simulator does not know."""


_CACHE: dict[str, ShapeGeometry] = {}


def shape_geometry(name: str) -> ShapeGeometry:
    """The convex pieces of shape `name` (cached; one of `SHAPE_SOURCES`)."""
    if name not in SHAPE_SOURCES:
        raise UnknownShapeError(f"unknown shape {name!r}; expected one of {list(SHAPE_SOURCES)}")
    if name not in _CACHE:
        _CACHE[name] = ShapeGeometry(name, tuple(SHAPE_SOURCES[name].build()))
    return _CACHE[name]


def _scaled(pieces: list[Piece], size: tuple[float, float, float]) -> list[Piece]:
    """`pieces` scaled per axis about the body origin so their bounding box is `size`."""
    vertices = np.concatenate([p.vertices for p in pieces])
    factor = np.asarray(size) / (vertices.max(axis=0) - vertices.min(axis=0))
    return [Piece(p.bottom * factor, p.top * factor) for p in pieces]


def colour_rgb(name: str) -> tuple[float, float, float]:
    if name not in COLOURS:
        raise UnknownShapeError(f"unknown colour {name!r}; expected one of {list(COLOURS)}")
    return COLOURS[name]


# --- meshes -------------------------------------------------------------------------------------------


def piece_faces(piece: Piece) -> list[list[int]]:
    """Faces of a prism as vertex-index loops into `piece.vertices`, outward-facing (counter-clockwise)."""
    k = len(piece.bottom)
    faces = [list(range(k - 1, -1, -1)), list(range(k, 2 * k))]
    for i in range(k):
        j = (i + 1) % k
        faces.append([i, j, k + j, k + i])
    return faces


def piece_obj_text(piece: Piece) -> str:
    """The piece as a Wavefront OBJ (what PyBullet loads as one convex collision hull)."""
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in piece.vertices]
    lines += ["f " + " ".join(str(i + 1) for i in face) for face in piece_faces(piece)]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """Flat-shaded triangles: vertices (n, 3), normals (n, 3), indices (m,) in triples."""

    vertices: np.ndarray
    normals: np.ndarray
    indices: np.ndarray


def visual_mesh(geometry: ShapeGeometry) -> TriangleMesh:
    """All pieces as one flat-shaded triangle mesh (each face with its own vertices and normal)."""
    vertices: list[np.ndarray] = []
    normals: list[np.ndarray] = []
    indices: list[int] = []
    for piece in geometry.pieces:
        corners = piece.vertices
        centroid = corners.mean(axis=0)
        for face in piece_faces(piece):
            loop = corners[face]
            normal = np.cross(loop[1] - loop[0], loop[2] - loop[0])
            if np.linalg.norm(normal) < 1e-12:
                normal = np.cross(loop[2] - loop[0], loop[-1] - loop[0])
            normal = normal / np.linalg.norm(normal)
            if np.dot(normal, loop.mean(axis=0) - centroid) < 0:
                normal, loop = -normal, loop[::-1]
            base = sum(len(v) for v in vertices)
            vertices.append(loop)
            normals.append(np.tile(normal, (len(loop), 1)))
            for i in range(1, len(loop) - 1):
                indices += [base, base + i, base + i + 1]
    return TriangleMesh(np.concatenate(vertices), np.concatenate(normals), np.asarray(indices, dtype=np.int64))
