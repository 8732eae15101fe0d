"""Tiny triangle-mesh primitives (box, prism, cone, sphere, quad) built in numpy.

Everything the generator draws is made of these. A ``Mesh`` carries one colour per triangle so
that a ray hit's primitive id gives its albedo at once, with no texture lookup. Triangle
winding is not relied on: the renderer turns each hit normal towards the ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """Vertices (V, 3) float64, triangles (T, 3) int64, per-triangle RGB albedo (T, 3) float32 in [0, 1]."""

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)

    def transformed(self, T: np.ndarray) -> Mesh:
        """The mesh moved by the 4x4 rigid transform ``T``."""
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.triangles, self.colors)


def concat(meshes: list[Mesh]) -> Mesh:
    """One mesh holding all of ``meshes`` (triangle order is kept, so per-part labels line up)."""
    if not meshes:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32))
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
        np.concatenate([m.colors for m in meshes]).astype(np.float32),
    )


def _colored(vertices, triangles, color) -> Mesh:
    tri = np.asarray(triangles, np.int64)
    col = np.broadcast_to(np.asarray(color, np.float32), (len(tri), 3)).copy()
    return Mesh(np.asarray(vertices, np.float64), tri, col)


# The 12 triangles of a unit cube [0,1]^3, corners indexed by bits (x, y, z).
_BOX_TRIS = np.array(
    [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6],  # z-, z+
     [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],  # y-, y+
     [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]  # x-, x+
)
_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64)


def box(size, center=(0.0, 0.0, 0.0), color=(0.5, 0.5, 0.5), *, yaw: float = 0.0) -> Mesh:
    """An axis-aligned (then yawed about z) box of ``size`` (lx, ly, lz) centred at ``center``."""
    v = (_CORNERS - 0.5) * np.asarray(size, np.float64)
    if yaw:
        c, s = np.cos(yaw), np.sin(yaw)
        v = v @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T
    return _colored(v + np.asarray(center, np.float64), _BOX_TRIS, color)


def quad(x0: float, x1: float, y0: float, y1: float, z: float, color) -> Mesh:
    """A horizontal rectangle at height ``z`` (road surfaces, markings): two triangles."""
    v = [[x0, y0, z], [x1, y0, z], [x0, y1, z], [x1, y1, z]]
    return _colored(v, [[0, 1, 2], [1, 3, 2]], color)


def prism(radius: float, height: float, center_bottom=(0.0, 0.0, 0.0), color=(0.5, 0.5, 0.5),
          *, sides: int = 8, axis: str = "z", top_radius: float | None = None) -> Mesh:
    """A capped n-sided prism (a cheap cylinder), or a frustum/cone when ``top_radius`` differs.

    ``axis`` "z" stands it up (poles, trunks); "y" lays it on its side (wheels).
    """
    top_radius = radius if top_radius is None else top_radius
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], 1)
    bottom = np.c_[ring * radius, np.zeros(sides)]
    top = np.c_[ring * max(top_radius, 1e-4), np.full(sides, height)]
    v = np.concatenate([bottom, top, [[0, 0, 0], [0, 0, height]]])
    i = np.arange(sides)
    j = (i + 1) % sides
    cb, ct = 2 * sides, 2 * sides + 1
    tris = np.concatenate([
        np.stack([i, j, sides + i], 1), np.stack([j, sides + j, sides + i], 1),
        np.stack([np.full(sides, cb), j, i], 1), np.stack([np.full(sides, ct), sides + i, sides + j], 1),
    ])
    if axis == "y":  # z -> y, and centre the length on the given point
        v = v[:, [0, 2, 1]]
        v[:, 1] -= height / 2
    return _colored(v + np.asarray(center_bottom, np.float64), tris, color)


def sphere(radius, center=(0.0, 0.0, 0.0), color=(0.5, 0.5, 0.5), *, subdivisions: int = 1) -> Mesh:
    """An icosphere; ``radius`` may be a 3-tuple for an ellipsoid (tree crowns)."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(subdivisions):
        verts = list(v)
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                cache[key] = len(verts)
                verts.append((verts[a] + verts[b]) / 2)
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        v, f = np.array(verts), np.array(nf)
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * np.asarray(radius, np.float64)
    return _colored(v + np.asarray(center, np.float64), f, color)
