"""The triangulated monolayer: immutable topology of prismatic cells with curved faces.

Construction (see :func:`build_monolayer`):

1. From a planar :class:`~cryptinfer.mesh.tessellation.Tessellation`, every cell becomes a
   prism of height ``height``: an apical face at ``z = height``, a basal face at ``z = 0``
   and one lateral face per junction edge (shared by the two cells of that edge, or on the
   outer boundary of the patch).
2. A *base* triangulation (refinement 1): apical and basal polygons are fans around the
   polygon centroid, each lateral quad is two triangles.
3. Every base triangle is split on the barycentric lattice with ``n`` segments per edge
   (``n**2`` sub-triangles). Neighbouring faces share their edge nodes, so the mesh is
   conforming; the lattice at ``2n`` is exactly the 4-split of the lattice at ``n``, which
   makes coarse-to-fine prolongation exact midpoint interpolation
   (:func:`prolongation`).

Orientation: every triangle is wound so that its normal points *out of* the first owner
cell of its face (``face_sign[:, 0] = +1``); for the second owner of an internal lateral
face the sign is ``-1``. Cell volumes are then ``V_c = sum_t s_{t,c} x0 . (x1 x x2) / 6``.

Topology arrays are numpy int64 and read-only; positions are float64 in the unit of the
tessellation (micrometres in scenes).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .tessellation import Tessellation, hexagonal_disc, voronoi_disc

__all__ = [
    "APICAL", "BASAL", "LATERAL", "BOUNDARY", "FACE_KIND_NAMES",
    "Monolayer", "build_monolayer", "single_cell", "prolongation", "refine",
]

APICAL, BASAL, LATERAL, BOUNDARY = 0, 1, 2, 3
FACE_KIND_NAMES = ("apical", "basal", "lateral", "boundary")


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Monolayer:
    """Immutable topology and reference geometry of a triangulated monolayer.

    Attributes (N nodes, T triangles, F faces, C cells, E junction edges)
    ----------
    X : (N, 3) float64, reference (undeformed) node positions.
    tri : (T, 3) int64, triangle nodes, wound outward for the face's first owner.
    tri_face : (T,) int64, face of each triangle.
    face_kind : (F,) int64, one of APICAL, BASAL, LATERAL (two owners), BOUNDARY.
    face_cells : (F, 2) int64, owning cells; ``-1`` where a face has one owner.
    face_sign : (F, 2) int64, orientation of the triangle normals relative to each owner's
        outward normal (+1 / -1; 0 where there is no owner).
    cell_centres : (C, 2) float64, in-plane cell centres (tessellation seeds).
    edges : (E, 2) int64, apical and basal junction edges (sub-segments of polygon edges).
    edge_kind : (E,) int64, APICAL or BASAL.
    edge_cells : (E, 2) int64, cells sharing the junction edge (``-1`` if one).
    basal, apical, boundary : (N,) bool, nodes on basal faces, apical faces, outer
        lateral (boundary) faces.
    n : int, segments per junction edge.
    width, height : float, cell width (centre-to-centre) and height.
    lattice : (T0, n+1, n+1) int64, node at lattice point (i, j) of base triangle t
        (``-1`` for i + j > n); used for prolongation.
    base_tri : (T0, 3) int64 corner nodes of the base triangles; ``tri_parent`` (T,) maps
        each triangle to its base triangle.
    """

    X: np.ndarray
    tri: np.ndarray
    tri_face: np.ndarray
    tri_parent: np.ndarray
    face_kind: np.ndarray
    face_cells: np.ndarray
    face_sign: np.ndarray
    cell_centres: np.ndarray
    edges: np.ndarray
    edge_kind: np.ndarray
    edge_cells: np.ndarray
    basal: np.ndarray
    apical: np.ndarray
    boundary: np.ndarray
    lattice: np.ndarray
    base_tri: np.ndarray
    n: int
    width: float
    height: float
    tessellation: Tessellation = field(repr=False)

    # -- sizes ---------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return self.X.shape[0]

    @property
    def n_tri(self) -> int:
        return self.tri.shape[0]

    @property
    def n_faces(self) -> int:
        return self.face_kind.shape[0]

    @property
    def n_cells(self) -> int:
        return self.cell_centres.shape[0]

    # -- derived topology ----------------------------------------------------------------
    @cached_property
    def face_areas_reference(self) -> np.ndarray:
        """(F,) float64 area of every face in the undeformed monolayer ``X`` (um^2 in a
        scene's units), computed once."""
        a, b, c = (self.X[self.tri[:, k]] for k in range(3))
        t = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        return np.bincount(self.tri_face, weights=t, minlength=self.n_faces)

    @property
    def rim_cells(self) -> np.ndarray:
        """(R,) int64 sorted cells on the patch's outermost ring: the owners of a boundary
        (outer lateral) face."""
        return np.unique(self.face_cells[self.face_kind == BOUNDARY, 0]).astype(np.int64)

    @property
    def tri_cells(self) -> np.ndarray:
        """(T, 2) owning cells of each triangle (``-1`` where none)."""
        return self.face_cells[self.tri_face]

    @property
    def tri_sign(self) -> np.ndarray:
        """(T, 2) orientation sign of each triangle for each owner."""
        return self.face_sign[self.tri_face]

    def cell_faces(self, c: int) -> np.ndarray:
        """Faces bounding cell ``c`` (its closed boundary)."""
        return np.nonzero((self.face_cells == c).any(axis=1))[0]

    def summary(self) -> str:
        return (f"Monolayer: {self.n_cells} cells, {self.n_faces} faces, {self.n_tri} triangles, "
                f"{self.n_nodes} nodes (n={self.n}, width={self.width:g}, height={self.height:g})")


def _polygon_centroid(p: np.ndarray) -> np.ndarray:
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    A = cr.sum() / 2.0
    return np.array([((x + xn) * cr).sum() / (6 * A), ((y + yn) * cr).sum() / (6 * A)])


def _base_mesh(tess: Tessellation, height: float):
    """Refinement-1 triangulation of the prisms: nodes, triangles, faces, junction edges."""
    V, C = len(tess.vertices), tess.n_cells
    v2 = tess.vertices
    cen = np.array([_polygon_centroid(v2[l]) for l in tess.cells])
    nodes = np.vstack([
        np.c_[v2, np.zeros(V)], np.c_[v2, np.full(V, height)],
        np.c_[cen, np.zeros(C)], np.c_[cen, np.full(C, height)],
    ])
    bas = lambda i: i
    api = lambda i: V + i
    face_kind = [APICAL] * C + [BASAL] * C
    face_cells = [[c, -1] for c in range(C)] * 2
    face_sign = [[1, 0]] * (2 * C)
    tris, tface, jedges = [], [], []  # jedges: (base corner a, base corner b, kind, cell)
    lateral = {}
    for c, loop in enumerate(tess.cells):
        k = len(loop)
        for m in range(k):
            u, v = int(loop[m]), int(loop[(m + 1) % k])
            tris.append((2 * V + C + c, api(u), api(v)))  # apical fan, normal +z
            tface.append(c)
            tris.append((2 * V + c, bas(v), bas(u)))  # basal fan, normal -z
            tface.append(C + c)
            jedges.append((api(u), api(v), APICAL, c))
            jedges.append((bas(u), bas(v), BASAL, c))
            key = (min(u, v), max(u, v))
            if key in lateral:
                f = lateral[key]
                face_cells[f][1] = c
                face_sign[f] = [1, -1]
                face_kind[f] = LATERAL
            else:
                f = len(face_kind)
                lateral[key] = f
                face_kind.append(BOUNDARY)
                face_cells.append([c, -1])
                face_sign.append([1, 0])
                # quad b_u b_v a_v a_u, outward for c (edge u->v is CCW in c)
                tris.append((bas(u), bas(v), api(v)))
                tface.append(f)
                tris.append((bas(u), api(v), api(u)))
                tface.append(f)
    return (nodes, np.array(tris, dtype=np.int64), np.array(tface, dtype=np.int64),
            np.array(face_kind, dtype=np.int64), np.array(face_cells, dtype=np.int64),
            np.array(face_sign, dtype=np.int64), jedges)


def _lattice_subdivide(nodes0: np.ndarray, tri0: np.ndarray, n: int, scale: float):
    """Split every triangle on the barycentric lattice with n segments per edge."""
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    valid = (ii + jj) <= n
    p0, p1, p2 = (nodes0[tri0[:, k]] for k in range(3))
    a = (ii / n)[None, :, :, None]
    b = (jj / n)[None, :, :, None]
    P = p0[:, None, None, :] + a * (p1 - p0)[:, None, None, :] + b * (p2 - p0)[:, None, None, :]
    pts = P[:, valid]  # (T0, L, 3)
    key = np.round(pts.reshape(-1, 3) / (scale * 1e-7)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    X = pts.reshape(-1, 3)[first]
    lattice = -np.ones((len(tri0), n + 1, n + 1), dtype=np.int64)
    lattice[:, valid] = inv.reshape(len(tri0), -1)
    up = [(i, j) for i in range(n) for j in range(n - i)]
    down = [(i, j) for i in range(n - 1) for j in range(n - 1 - i)]
    ui, uj = np.array(up).T
    sub = [np.stack([lattice[:, ui, uj], lattice[:, ui + 1, uj], lattice[:, ui, uj + 1]], axis=-1)]
    if down:
        di, dj = np.array(down).T
        sub.append(np.stack([lattice[:, di + 1, dj], lattice[:, di + 1, dj + 1], lattice[:, di, dj + 1]], axis=-1))
    tri = np.concatenate(sub, axis=1)  # (T0, n^2, 3)
    parent = np.repeat(np.arange(len(tri0)), tri.shape[1])
    return X, tri.reshape(-1, 3), parent, lattice


def build_monolayer(tess: Tessellation, height: float = 1.0, n: int = 2, width: float | None = None) -> Monolayer:
    """Triangulated prismatic monolayer over a tessellation.

    Parameters
    ----------
    tess : the planar footprint (see :mod:`cryptinfer.mesh.tessellation`).
    height : cell height (same length unit as the tessellation), > 0.
    n : refinement, segments per junction edge (and per lateral/vertical edge), >= 1.
    width : nominal cell width recorded in the result (defaults to the mean distance between
        neighbouring cell centres, or the hexagon width for one cell).
    """
    if not np.isfinite(height) or height <= 0:
        raise ValueError(f"height must be positive and finite, got {height!r}")
    if int(n) != n or n < 1:
        raise ValueError(f"refinement n must be an integer >= 1, got {n!r}")
    n = int(n)
    if width is None:
        v = tess.vertices[tess.cells[0]]
        width = float(np.sqrt(3.0) * np.mean(np.linalg.norm(v - v.mean(0), axis=1)))
    nodes0, tri0, tface0, kind, fcells, fsign, jedges = _base_mesh(tess, float(height))
    scale = max(float(width), float(height))
    X, tri, parent, lattice = _lattice_subdivide(nodes0, tri0, n, scale)
    tri_face = tface0[parent]
    # junction edges: lattice segments along the polygon edge of each fan triangle
    base_edge_of = {}
    for t, (c0, c1, c2) in enumerate(tri0):
        if kind[tface0[t]] in (APICAL, BASAL):
            base_edge_of[(int(c1), int(c2))] = t
    ek, ecells = {}, {}
    for a, b, k_, c in jedges:
        t = base_edge_of.get((a, b), base_edge_of.get((b, a)))
        for s in range(n):
            e = (int(lattice[t, n - s, s]), int(lattice[t, n - s - 1, s + 1]))
            e = (min(e), max(e))
            ek[e] = k_
            ecells.setdefault(e, []).append(c)
    edges = np.array(sorted(ek), dtype=np.int64).reshape(-1, 2)
    edge_kind = np.array([ek[tuple(e)] for e in edges], dtype=np.int64)
    edge_cells = np.array([(sorted(set(ecells[tuple(e)])) + [-1])[:2] for e in edges], dtype=np.int64)
    N = X.shape[0]

    def mask(kinds):
        m = np.zeros(N, dtype=bool)
        m[tri[np.isin(kind[tri_face], kinds)].ravel()] = True
        return m

    return Monolayer(
        X=_ro(X), tri=_ro(tri), tri_face=_ro(tri_face), tri_parent=_ro(parent),
        face_kind=_ro(kind), face_cells=_ro(fcells), face_sign=_ro(fsign),
        cell_centres=_ro(np.asarray(tess.centres, dtype=np.float64)),
        edges=_ro(edges), edge_kind=_ro(edge_kind), edge_cells=_ro(edge_cells),
        basal=_ro(mask([BASAL])), apical=_ro(mask([APICAL])), boundary=_ro(mask([BOUNDARY])),
        lattice=_ro(lattice), base_tri=_ro(np.stack([lattice[:, 0, 0], lattice[:, n, 0], lattice[:, 0, n]], 1)), n=n, width=float(width), height=float(height),
        tessellation=tess,
    )


def single_cell(width: float = 1.0, height: float = 1.0, n: int = 2) -> Monolayer:
    """One hexagonal prismatic cell (the same code path as a monolayer with one cell)."""
    return build_monolayer(hexagonal_disc(0, width), height=height, n=n, width=width)


def hex_monolayer(rings: int, width: float = 1.0, height: float = 1.0, n: int = 2) -> Monolayer:
    """Regular hexagonal monolayer with ``rings`` rings around a central cell."""
    return build_monolayer(hexagonal_disc(rings, width), height=height, n=n, width=width)


def voronoi_monolayer(rings: int, width: float = 1.0, height: float = 1.0, n: int = 2,
                      jitter: float = 0.15, seed: int = 0) -> Monolayer:
    """Jittered-Voronoi monolayer (see :func:`~cryptinfer.mesh.tessellation.voronoi_disc`)."""
    return build_monolayer(voronoi_disc(rings, width, jitter, seed), height=height, n=n, width=width)


def refine(mono: Monolayer) -> Monolayer:
    """The same tissue at refinement ``2 n`` (the 4-split of every triangle)."""
    return build_monolayer(mono.tessellation, mono.height, 2 * mono.n, mono.width)


def prolongation(coarse: Monolayer, fine: Monolayer) -> sp.csr_matrix:
    """Sparse (N_fine, N_coarse) interpolation matrix from refinement n to 2n.

    Fine nodes that are coarse nodes copy them; the others sit at the midpoint of a coarse
    edge and take the mean of its two end nodes. Applied to deformed coarse positions, this
    is the exact position of the 4-split mesh (``x_fine = P @ x_coarse``).
    """
    n = coarse.n
    if fine.n != 2 * n or fine.base_tri.shape != coarse.base_tri.shape:
        raise ValueError(f"fine mesh must be the 2n refinement of the coarse one (n={n}, got {fine.n})")
    Lc, Lf = coarse.lattice, fine.lattice
    rows, cols, vals = [], [], []
    for i2 in range(2 * n + 1):
        for j2 in range(2 * n + 1 - i2):
            f = Lf[:, i2, j2]
            if i2 % 2 == 0 and j2 % 2 == 0:
                pairs = [(Lc[:, i2 // 2, j2 // 2], 1.0)]
            elif i2 % 2 == 1 and j2 % 2 == 0:
                pairs = [(Lc[:, (i2 - 1) // 2, j2 // 2], 0.5), (Lc[:, (i2 + 1) // 2, j2 // 2], 0.5)]
            elif i2 % 2 == 0:
                pairs = [(Lc[:, i2 // 2, (j2 - 1) // 2], 0.5), (Lc[:, i2 // 2, (j2 + 1) // 2], 0.5)]
            else:
                pairs = [(Lc[:, (i2 + 1) // 2, (j2 - 1) // 2], 0.5), (Lc[:, (i2 - 1) // 2, (j2 + 1) // 2], 0.5)]
            for c, w in pairs:
                rows.append(f)
                cols.append(c)
                vals.append(np.full(len(f), w))
    rows, cols, vals = (np.concatenate(a) for a in (rows, cols, vals))
    # each fine node was visited once per base triangle holding it: keep one visit per node
    key = rows * (coarse.n_nodes + 1) + cols
    _, keep = np.unique(key, return_index=True)
    P = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(fine.n_nodes, coarse.n_nodes))
    return P
