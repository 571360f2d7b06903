"""Tetrahedral gel block extruded from a surface triangulation (docs/physics.md §5).

The gel's top surface is exactly a given triangulation of the plane ``z = 0`` (for a crypt:
the tissue's basal triangles, with the same node numbers), and the block is built by
extruding it downward in ``layers`` layers whose thicknesses grow geometrically by
``grading`` from the top (thin near the interface, where the tissue loads it).

Every prism (top triangle times layer) is split into three tetrahedra by the rule of the
smallest node number: with the prism's top corners sorted by their *column* number
``v0 < v1 < v2`` (a column is one top node and the nodes below it) the tetrahedra are

    (v0, v1, v2, v2'),  (v0, v1, v1', v2'),  (v0, v0', v1', v2')

(primes: the layer below). A quadrilateral side face shared by two prisms is then cut by
the diagonal from its lower-numbered top corner to the other column's bottom corner, in
both prisms, so neighbouring prisms conform whatever the triangulation. Tetrahedra are
wound to positive volume.

Numbering: the joint position vector holds the ``n_offset`` nodes that already exist first
(the tissue's, then any top nodes of the gel's own, such as a margin beyond the patch,
:func:`margin_triangulation`); the top layer reuses their indices (``top_nodes``) and the
nodes of layer ``l = 1..layers`` below column ``j`` get index
``n_offset + (l - 1) * n_columns + j``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

__all__ = ["GelMesh", "boundary_loop", "extrude_gel", "layer_depths", "margin_triangulation", "mean_edge",
           "rectangle_triangulation"]


def _ro(a):
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def layer_depths(thickness: float, layers: int, grading: float = 1.0, min_top: float | None = None) -> np.ndarray:
    """(layers + 1,) depths of the layer interfaces below the top, from 0 to ``thickness``.

    Layer ``l`` (0 = top) has thickness ``t0 * g**l``; ``g >= 1`` makes the top layer the
    thinnest. ``g = grading``, except where that would make the top layer thinner than
    ``min_top``: then ``g`` is the ratio in ``[1, grading)`` whose top layer is ``min_top``
    thick (uniform layers, ``g = 1``, when even they are thinner, ``thickness / layers <=
    min_top``). Lengths in the unit of ``thickness`` (um in scenes).
    """
    if not (np.isfinite(thickness) and thickness > 0):
        raise ValueError(f"gel thickness must be positive, got {thickness!r}")
    if int(layers) != layers or layers < 1:
        raise ValueError(f"gel layers must be an integer >= 1, got {layers!r}")
    if not (np.isfinite(grading) and grading >= 1.0):
        raise ValueError(f"gel grading must be >= 1 (thin layers at the top), got {grading!r}")
    if min_top is not None and not (np.isfinite(min_top) and min_top > 0):
        raise ValueError(f"min_top must be a positive thickness, got {min_top!r}")
    L = int(layers)
    g = float(grading)

    def top(g):  # thickness of the top layer at ratio g
        return thickness / (g ** np.arange(L, dtype=np.float64)).sum()

    if min_top is not None and top(g) < min_top:
        if thickness / L <= min_top:
            g = 1.0
        else:  # top(g) falls monotonically from thickness / L at g = 1
            g = float(brentq(lambda q: top(q) - min_top, 1.0, g, xtol=1e-14, rtol=1e-12))
    t = g ** np.arange(L, dtype=np.float64)
    return np.concatenate([[0.0], np.cumsum(t) / t.sum() * thickness])


def mean_edge(X: np.ndarray, tri: np.ndarray) -> float:
    """Mean edge length of the triangles ``tri`` (T, 3) over positions ``X`` (N, 3), each
    edge counted once per triangle (unit of ``X``)."""
    X, tri = np.asarray(X, dtype=np.float64), np.asarray(tri, dtype=np.int64)
    return float(np.mean([np.linalg.norm(X[tri[:, i]] - X[tri[:, (i + 1) % 3]], axis=1) for i in range(3)]))


@dataclass(frozen=True, eq=False)
class GelMesh:
    """Immutable gel mesh in the joint numbering (see the module docstring).

    Attributes (Nc columns, G = layers * Nc new nodes, K tetrahedra)
    ----------
    X : (n_offset + G, 3) float64 reference positions of *all* joint nodes (the first
        ``n_offset`` rows are the given positions, unchanged).
    tets : (K, 4) int64 joint node indices, positive reference volume.
    tet_layer : (K,) int64 layer of each tetrahedron (0 = top).
    top_tri : (Tt, 3) int64 the top triangulation (joint indices).
    top_nodes : (Nc,) int64 joint indices of the columns' top nodes (interface nodes).
    columns : (n_offset + G,) int64 column of every gel node, -1 for non-gel joint nodes.
    bottom, side, top : (n_offset + G,) bool node masks (gel bottom face, gel lateral
        sides including their top and bottom rows, interface nodes).
    depths : (layers + 1,) depths of the layer interfaces (um).
    n_offset : int, nodes given before the extrusion (the tissue's and any extra top
        nodes); the layers' nodes follow.
    """

    X: np.ndarray
    tets: np.ndarray
    tet_layer: np.ndarray
    top_tri: np.ndarray
    top_nodes: np.ndarray
    columns: np.ndarray
    bottom: np.ndarray
    side: np.ndarray
    top: np.ndarray
    depths: np.ndarray
    n_offset: int

    @property
    def n_nodes(self) -> int:
        """Joint node count (tissue + gel)."""
        return self.X.shape[0]

    @property
    def n_tets(self) -> int:
        return self.tets.shape[0]

    @property
    def layers(self) -> int:
        return len(self.depths) - 1

    @property
    def grading(self) -> float:
        """Thickness ratio of the second layer to the top one (1.0 for a single layer)."""
        d = np.diff(self.depths)
        return float(d[1] / d[0]) if len(d) > 1 else 1.0

    @property
    def gel_nodes(self) -> np.ndarray:
        """(Nc * (layers + 1),) joint indices of every gel node (interface included)."""
        return np.nonzero(self.columns >= 0)[0]

    def summary(self) -> str:
        return (f"gel: {self.n_tets} tetrahedra, {len(self.gel_nodes)} nodes ({len(self.top_nodes)} on the "
                f"interface), {self.layers} layers, thickness {self.depths[-1]:g}, top layer {self.depths[1]:.3g}, "
                f"grading {self.grading:.3g}")


def extrude_gel(X_top: np.ndarray, top_tri: np.ndarray, thickness: float, layers: int,
                grading: float = 1.0, min_top: float | None = None) -> GelMesh:
    """Extrude the triangulation ``top_tri`` of the plane ``z = 0`` into a tetrahedral block.

    Parameters
    ----------
    X_top : (n_offset, 3) positions of the existing nodes; the rows used by ``top_tri``
        must lie on ``z = 0`` (um).
    top_tri : (Tt, 3) int indices into ``X_top`` (any winding).
    thickness, layers, grading, min_top : see :func:`layer_depths`; the block spans
        ``-thickness <= z <= 0``.
    """
    X_top = np.asarray(X_top, dtype=np.float64)
    top_tri = np.asarray(top_tri, dtype=np.int64)
    if X_top.ndim != 2 or X_top.shape[1] != 3:
        raise ValueError(f"X_top must have shape (N, 3), got {X_top.shape}")
    if top_tri.ndim != 2 or top_tri.shape[1] != 3 or len(top_tri) == 0:
        raise ValueError(f"top_tri must have shape (T, 3) with T >= 1, got {top_tri.shape}")
    if top_tri.min() < 0 or top_tri.max() >= len(X_top):
        raise ValueError("top_tri indexes outside X_top")
    depths = layer_depths(thickness, layers, grading, min_top)
    n0 = len(X_top)
    top_nodes = np.unique(top_tri)
    if np.abs(X_top[top_nodes, 2]).max() > 1e-9 * max(1.0, np.abs(X_top[top_nodes, :2]).max()):
        raise ValueError("the top triangulation must lie on z = 0")
    nc, L = len(top_nodes), int(layers)
    col = -np.ones(n0, np.int64)
    col[top_nodes] = np.arange(nc)
    tri_c = np.sort(col[top_tri], axis=1)  # columns, sorted: the splitting rule

    def node(l, c):  # joint index of column c at layer interface l
        return top_nodes[c] if l == 0 else n0 + (l - 1) * nc + c

    tets, tl = [], []
    for l in range(L):
        a, b, c = (node(l, tri_c[:, k]) for k in range(3))
        a2, b2, c2 = (node(l + 1, tri_c[:, k]) for k in range(3))
        tets += [np.stack(t, 1) for t in ((a, b, c, c2), (a, b, b2, c2), (a, a2, b2, c2))]
        tl += [np.full(len(tri_c), l)] * 3
    tets = np.concatenate(tets)
    tet_layer = np.concatenate(tl)
    xy = X_top[top_nodes, :2]
    X_new = np.concatenate([np.column_stack([xy, np.full(nc, -depths[l])]) for l in range(1, L + 1)])
    X = np.concatenate([X_top, X_new])
    e = X[tets[:, 1:]] - X[tets[:, :1]]
    vol = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    if (np.abs(vol) <= 1e-14 * thickness**3).any():
        raise ValueError("degenerate tetrahedra: the top triangulation has zero-area triangles")
    columns = -np.ones(len(X), np.int64)
    columns[top_nodes] = np.arange(nc)
    columns[n0:] = np.tile(np.arange(nc), L)
    # side columns: nodes on boundary edges of the top triangulation (edges used once)
    ed = np.sort(np.concatenate([tri_c[:, [0, 1]], tri_c[:, [1, 2]], tri_c[:, [0, 2]]]), axis=1)
    ue, cnt = np.unique(ed, axis=0, return_counts=True)
    side_col = np.zeros(nc, bool)
    side_col[ue[cnt == 1].ravel()] = True
    gel = columns >= 0
    side = gel & side_col[np.where(gel, columns, 0)]
    bottom = np.zeros(len(X), bool)
    bottom[n0 + (L - 1) * nc:] = True
    top = np.zeros(len(X), bool)
    top[top_nodes] = True
    return GelMesh(X=_ro(X), tets=_ro(tets), tet_layer=_ro(tet_layer), top_tri=_ro(top_tri.copy()),
                   top_nodes=_ro(top_nodes), columns=_ro(columns), bottom=_ro(bottom), side=_ro(side),
                   top=_ro(top), depths=_ro(depths), n_offset=n0)


def rectangle_triangulation(nx: int, ny: int, Lx: float, Ly: float):
    """Structured triangulation of ``[0, Lx] x [0, Ly]`` at ``z = 0``: ``(X (N, 3), tri (2 nx ny, 3))``.

    Nodes are numbered ``i + (nx + 1) j``; each grid cell is cut by its rising diagonal.
    """
    if nx < 1 or ny < 1:
        raise ValueError(f"nx and ny must be >= 1, got {nx}, {ny}")
    xs, ys = np.linspace(0.0, Lx, nx + 1), np.linspace(0.0, Ly, ny + 1)
    X = np.column_stack([np.tile(xs, ny + 1), np.repeat(ys, nx + 1), np.zeros((nx + 1) * (ny + 1))])
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    a = (i + (nx + 1) * j).ravel()
    b, c, d = a + 1, a + nx + 2, a + nx + 1
    tri = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return X, tri


def boundary_loop(tri: np.ndarray) -> np.ndarray:
    """(M,) node indices of the one boundary loop of the triangulation ``tri`` (T, 3), in
    walking order (edges used by one triangle; either direction). A triangulation whose
    boundary is not one simple closed curve raises ``ValueError``."""
    tri = np.asarray(tri, dtype=np.int64)
    ed = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]]), axis=1)
    ue, cnt = np.unique(ed, axis=0, return_counts=True)
    b = ue[cnt == 1]
    nodes, deg = np.unique(b, return_counts=True)
    if len(b) < 3 or (deg != 2).any():
        raise ValueError("the triangulation's boundary is not a simple closed curve")
    nbr = {int(v): [] for v in nodes}
    for a, c in b:
        nbr[int(a)].append(int(c))
        nbr[int(c)].append(int(a))
    loop = [int(b[0, 0]), int(b[0, 1])]
    while True:
        u, v = nbr[loop[-1]]
        nxt = u if u != loop[-2] else v
        if nxt == loop[0]:
            break
        loop.append(nxt)
    if len(loop) != len(nodes):
        raise ValueError(f"the triangulation's boundary has several loops ({len(nodes)} nodes, "
                         f"the first loop {len(loop)})")
    return np.asarray(loop, dtype=np.int64)


def margin_triangulation(xy: np.ndarray, loop: np.ndarray, width: float, h0: float | None = None,
                         ratio: float = 1.5, offset: int | None = None):
    """Triangulate the annulus between the closed curve ``xy[loop]`` around the z axis and the
    circle of radius ``max |xy[loop]| + width``: a traction-free gel surface beyond a patch.

    The new nodes lie on rows along the rays from the axis through the loop's nodes: row
    ``k`` at ``p + s_k (R e_r - p)`` for a loop node ``p`` (``e_r`` its radial direction,
    ``R`` the outer radius), so the annulus conforms to the loop node for node and its last
    row is the circle. Rows are graded outward: along each ray the spacings grow by ``ratio``
    from about ``h0`` (default: the loop's mean edge length), their count chosen so that they
    span ``width``, scaled to the ray's own distance to the circle. Every quad between two rays is cut by
    the diagonal that leaves both triangles positively oriented (the shorter if both do).

    Parameters
    ----------
    xy : (N, 2) or (N, 3) positions (um; only x and y are used).
    loop : (M,) indices into ``xy`` of the curve, in walking order; the curve must be
        star-shaped around the axis (its polar angle strictly monotone along ``loop``).
    width : radial width of the annulus beyond the loop's farthest node (um), > 0.
    h0, ratio : first row's distance (um) and the growth of the row spacing (>= 1).
    offset : index of the first new node (default ``len(xy)``).

    Returns ``(X_new (M K, 3), tri (2 M K, 3))``: the new nodes (row by row, ``z = 0``), and
    the triangles, in the numbering ``loop`` node indices for the loop and
    ``offset + (k - 1) M + i`` for row ``k`` of ray ``i``, counter-clockwise (+z normal).
    """
    xy = np.asarray(xy, dtype=np.float64)[:, :2]
    loop = np.asarray(loop, dtype=np.int64)
    if not (np.isfinite(width) and width > 0):
        raise ValueError(f"margin width must be positive, got {width!r}")
    if not (np.isfinite(ratio) and ratio >= 1.0):
        raise ValueError(f"margin row ratio must be >= 1, got {ratio!r}")
    p = xy[loop]
    M = len(loop)
    r = np.linalg.norm(p, axis=1)
    if (r <= 0).any():
        raise ValueError("the patch boundary passes through the crypt axis")
    th = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
    dth = np.diff(np.concatenate([th, th[:1] + np.sign(th[-1] - th[0]) * 2 * np.pi]))
    if not ((dth > 0).all() or (dth < 0).all()):
        raise ValueError("the patch boundary is not star-shaped around the crypt axis (its polar angle turns "
                         "back): no radial margin can be laid around it")
    if dth[0] < 0:   # counter-clockwise order
        loop, p = loop[::-1].copy(), p[::-1].copy()
    r = np.linalg.norm(p, axis=1)
    R = float(r.max()) + float(width)
    h0 = float(np.linalg.norm(np.roll(p, -1, 0) - p, axis=1).mean()) if h0 is None else float(h0)
    steps = [h0]
    while sum(steps) < width * (1 - 1e-9):
        steps.append(steps[-1] * ratio)
    if len(steps) > 1 and sum(steps) - width > 0.5 * steps[-1]:   # the last row would sit closer than half a step
        steps.pop()
    s = np.cumsum(steps) / sum(steps)   # (K,) fractions of the way to the circle, last = 1
    K = len(s)
    off = len(xy) if offset is None else int(offset)
    target = R * p / r[:, None]
    X_new = np.concatenate([p + sk * (target - p) for sk in s])
    X_new = np.column_stack([X_new, np.zeros(len(X_new))])

    def ids(k):
        return loop if k == 0 else off + (k - 1) * M + np.arange(M)

    def pos(k):
        return p if k == 0 else X_new[(k - 1) * M: k * M, :2]

    def orient(a, b, c):
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    tris = []
    for k in range(K):
        i0, i1 = ids(k), ids(k + 1)
        q0, q1 = pos(k), pos(k + 1)
        j = np.roll(np.arange(M), -1)
        a, b, c, d = q0, q1, q1[j], q0[j]      # quad a b c d, counter-clockwise (out along ray i, back along ray j)
        ok1 = (orient(a, b, c) > 0) & (orient(a, c, d) > 0)    # diagonal a-c
        ok2 = (orient(a, b, d) > 0) & (orient(b, c, d) > 0)    # diagonal b-d
        if not (ok1 | ok2).all():
            raise ValueError("the margin's rows cross: the patch boundary is too far from star-shaped")
        shorter1 = np.linalg.norm(c - a, axis=1) <= np.linalg.norm(d - b, axis=1)
        use1 = ok1 & (shorter1 | ~ok2)
        A, B, C, D = i0, i1, i1[j], i0[j]
        t = np.where(use1[:, None], np.stack([A, B, C], 1), np.stack([A, B, D], 1))
        u = np.where(use1[:, None], np.stack([A, C, D], 1), np.stack([B, C, D], 1))
        tris += [t, u]
    return X_new, np.concatenate(tris).astype(np.int64)
