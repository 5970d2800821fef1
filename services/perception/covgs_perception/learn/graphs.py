"""Graph structures of the constraint kinds, their instances and their errors psi.

A graph instance fills the nodes of a structure with feature indices of one image. Nodes come
in *groups* (the geometric primitives): a point is a group of one node, a line a group of two
interchangeable nodes. Edges are directed (both directions listed) and typed:

* ``INNER`` joins the nodes of one primitive (the grey region of the paper's figure 4),
* ``OUTER`` joins nodes of different primitives (the constraint).

===================  =====  ===================  =======================================
kind                 nodes  groups (tool|target) edges
===================  =====  ===================  =======================================
point_to_point (PP)  2      (0,) | (1,)          0-1 outer
point_to_line (PL)   3      (0,) | (1, 2)        0-1, 0-2 outer; 1-2 inner
line_to_line (LL)    4      (0, 1) | (2, 3)      K2,2 outer (0-2, 0-3, 1-2, 1-3); 0-1, 2-3 inner
===================  =====  ===================  =======================================

Swapping the two nodes of a line maps the edge set onto itself, edge types included, which is
what makes the encoder's readout invariant to that swap (see :mod:`covgs_perception.learn.nn`).

Errors are the psi functions of :mod:`covgs_shared.geometry`, through
:meth:`covgs_shared.task.ConstraintSpec.error`, on the instance's node pixels in node order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from covgs_shared import geometry
from covgs_shared.task import ConstraintSpec

INNER, OUTER = 0, 1


@dataclass(frozen=True)
class GraphStructure:
    """The fixed graph of one constraint kind.

    Attributes:
        kind: ``point_to_point`` | ``point_to_line`` | ``line_to_line``.
        groups: node indices of the tool primitive, then of the target primitive.
        edges: (E, 3) int rows ``(src, dst, type)``, both directions of every undirected edge.
    """

    kind: str
    groups: tuple[tuple[int, ...], tuple[int, ...]]
    edges: np.ndarray

    @property
    def n_nodes(self) -> int:
        return sum(len(g) for g in self.groups)

    @property
    def roles(self) -> np.ndarray:
        """(n_nodes,) int: 0 for a tool node, 1 for a target node."""
        r = np.zeros(self.n_nodes, np.int64)
        r[list(self.groups[1])] = 1
        return r


def _undirected(pairs: list[tuple[int, int, int]]) -> np.ndarray:
    rows = []
    for a, b, t in pairs:
        rows += [(a, b, t), (b, a, t)]
    return np.array(rows, np.int64)


STRUCTURES: dict[str, GraphStructure] = {
    "point_to_point": GraphStructure("point_to_point", ((0,), (1,)), _undirected([(0, 1, OUTER)])),
    "point_to_line": GraphStructure(
        "point_to_line", ((0,), (1, 2)),
        _undirected([(0, 1, OUTER), (0, 2, OUTER), (1, 2, INNER)]),
    ),
    "line_to_line": GraphStructure(
        "line_to_line", ((0, 1), (2, 3)),
        _undirected([(0, 2, OUTER), (0, 3, OUTER), (1, 2, OUTER), (1, 3, OUTER),
                     (0, 1, INNER), (2, 3, INNER)]),
    ),
}


def structure(kind: str) -> GraphStructure:
    try:
        return STRUCTURES[kind]
    except KeyError:
        raise ValueError(f"unknown constraint kind {kind!r}; known: {sorted(STRUCTURES)}") from None


# ----------------------------------------------------------------------------- instances

def point_pairs(tool: np.ndarray, target: np.ndarray) -> np.ndarray:
    """PP instances: every (a, b) with a in ``tool``, b in ``target`` and a != b.

    Shapes: tool (A,), target (B,) feature indices -> (<= A*B, 2), tool-major order.
    """
    a, b = np.meshgrid(np.asarray(tool, np.int64), np.asarray(target, np.int64), indexing="ij")
    keep = a != b
    return np.stack([a[keep], b[keep]], axis=-1)


def lines_among(nodes: np.ndarray, xy: np.ndarray, min_length: float) -> np.ndarray:
    """Line primitives: unordered pairs {a, b} of ``nodes`` at least ``min_length`` pixels apart.

    A line is listed once, as (a, b) with a < b; a line of two near points has a direction that
    pixel noise dominates, hence the minimum length.

    Shapes: nodes (M,) indices, xy (N, 2) -> (L, 2), L <= M (M - 1) / 2.
    """
    nodes = np.unique(np.asarray(nodes, np.int64))
    i, j = np.triu_indices(len(nodes), k=1)
    a, b = nodes[i], nodes[j]
    length = np.linalg.norm(xy[a] - xy[b], axis=-1)
    keep = length >= min_length
    return np.stack([a[keep], b[keep]], axis=-1)


def shared_roles(inst: np.ndarray, other: np.ndarray, groups: tuple[tuple[int, ...], ...]
                 ) -> np.ndarray:
    """Which roles' parts (tool, target) each instance shares with ``other``: the same nodes in
    the role's slots (lines compared as listed, both in index order).

    Shapes: inst (K, k), other (k,) -> (K, roles) bool.
    """
    return np.stack([(inst[:, list(g)] == other[list(g)]).all(axis=1) for g in groups], axis=1)


def line_pairs(tool_lines: np.ndarray, target_lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LL instances: tool line x target line, sharing no feature.

    Shapes: tool_lines (A, 2), target_lines (B, 2) -> instances (K, 4) in node order
    (tool a, tool b, target a, target b) and (K, 2) indices into the two line lists.
    """
    ga, gb = np.meshgrid(np.arange(len(tool_lines)), np.arange(len(target_lines)), indexing="ij")
    ia, ib = ga.reshape(-1), gb.reshape(-1)
    t, g = tool_lines[ia], target_lines[ib]
    disjoint = ((t[:, 0] != g[:, 0]) & (t[:, 0] != g[:, 1])
                & (t[:, 1] != g[:, 0]) & (t[:, 1] != g[:, 1]))
    return np.concatenate([t, g], axis=1)[disjoint], np.stack([ia, ib], -1)[disjoint]


def point_line_pairs(points: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """PL instances: point x line sharing no feature. (A,), (B, 2) -> (K, 3)."""
    ga, gb = np.meshgrid(np.arange(len(points)), np.arange(len(lines)), indexing="ij")
    p, line = np.asarray(points, np.int64)[ga.reshape(-1)], lines[gb.reshape(-1)]
    keep = (p != line[:, 0]) & (p != line[:, 1])
    return np.concatenate([p[keep, None], line[keep]], axis=1)


def exhaustive_instances(kind: str, n: int, xy: np.ndarray, min_length: float,
                         tool_min_length: float = 0.0) -> np.ndarray:
    """Every instance of a frame with ``n`` features (N^2 for PP, N^3 PL, N^4 LL): tests only.
    A tool line is at least ``max(min_length, tool_min_length)`` long."""
    idx = np.arange(n)
    if kind == "point_to_point":
        return point_pairs(idx, idx)
    lines = lines_among(idx, xy, min_length)
    if kind == "point_to_line":
        return point_line_pairs(idx, lines)
    tool = lines_among(idx, xy, max(min_length, tool_min_length))
    return line_pairs(tool, lines)[0]


def orient_lines(xy_nodes: np.ndarray, kind: str) -> np.ndarray:
    """List each line's two points down the image (geometry's canonical orientation), so that
    published pixels do not flip order between frames. (..., k, 2) -> same."""
    out = np.array(xy_nodes, dtype=np.float64, copy=True)
    for g in structure(kind).groups:
        if len(g) == 2:
            a, b = geometry.orient_down(out[..., g[0], :], out[..., g[1], :])
            out[..., g[0], :], out[..., g[1], :] = a, b
    return out


def instance_errors(spec: ConstraintSpec, xy: np.ndarray, inst: np.ndarray) -> np.ndarray:
    """psi of each instance on feature pixels.

    Shapes: xy (N, 2), inst (K, k) -> (K, dim).
    """
    if len(inst) == 0:
        return np.zeros((0, spec.dim))
    return spec.error(np.asarray(xy, np.float64)[inst])
