"""Slaved parametrisation: the mesh follows the cell vertices, the energy decides the shape.

``W`` depends on the shape of the cell surfaces, not on where nodes sit inside a face. With
every coordinate free, the discrete ``W`` exerts small tangential forces whose minimiser is
degenerate (interior nodes of a curved face slide into its corners because that lowers the
discrete area); a proximal regulariser only slows that drift. Here those tangential
directions are removed from the unknowns instead. Around the configuration ``x_k`` of an
outer step, positions are ``x = x_k + B_k q`` with reduced coordinates ``q``:

* cell vertices (tessellation corners): three coordinates each;
* junction nodes: the linear interpolation of their junction's two end vertices plus an
  offset perpendicular to the junction (two coordinates);
* face-interior nodes: the barycentric (lattice) interpolation of their base triangle's
  corners plus an offset along the face normal (one coordinate); a face centre follows the
  mean of its polygon's vertices plus a normal offset.

Constraints are applied per node: fixed nodes do not move; nodes on a rigid plane keep
their z (offsets are projected onto the plane). ``W`` is evaluated on the actual mesh, so
an inner solve is an exact minimisation over this subspace, and the fixed point of the
outer loop is ``B(x*)^T grad W(x*) = 0``: equilibrium of ``W`` over the surfaces, with the
nodes distributed like the refined reference lattice.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from ..mesh import Monolayer

__all__ = ["LinearDofs", "slaved_dofs"]


class LinearDofs:
    """Reduced coordinates ``q`` (nq,) with ``x = x_base + (B q).reshape(N, 3)``.

    Offers the same interface as :class:`~cryptinfer.solver.objective.DofMap`
    (``scatter``, ``gather`` returns zeros, ``restrict``/``lift`` for vectors, ``B`` as a
    scipy matrix for preconditioner assembly).
    """

    def __init__(self, B: sp.csr_matrix, n_nodes: int, dtype, device):
        self.B = B.tocsr()
        self.n_nodes = n_nodes
        coo = self.B.tocoo()
        idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.int64, device=device)
        vals = torch.as_tensor(coo.data, dtype=dtype, device=device)
        self._B = torch.sparse_coo_tensor(idx, vals, self.B.shape).coalesce()
        self._Bt = torch.sparse_coo_tensor(idx.flip(0), vals, (self.B.shape[1], self.B.shape[0])).coalesce()

    @property
    def n_free(self) -> int:
        return self.B.shape[1]

    def lift(self, q: torch.Tensor) -> torch.Tensor:
        """(3N,) displacement of the reduced vector ``q`` (nq,)."""
        return torch.sparse.mm(self._B, q[:, None])[:, 0]

    def restrict(self, g: torch.Tensor) -> torch.Tensor:
        """(nq,) ``B^T g`` of a full vector ``g`` (3N,)."""
        return torch.sparse.mm(self._Bt, g[:, None])[:, 0]

    def scatter(self, q, x_base):
        return x_base + self.lift(q).reshape(-1, 3)

    def gather(self, x):
        return torch.zeros(self.n_free, dtype=x.dtype, device=x.device)


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-300)


def slaved_dofs(mono: Monolayer, x: torch.Tensor, fixed=None, pinned_z=None) -> LinearDofs:
    """The slaved parametrisation around positions ``x`` (N, 3); see the module docstring.

    ``fixed`` (N,) bool: nodes held in place; ``pinned_z`` (N,) bool: nodes held at their z.
    """
    N, n = mono.n_nodes, mono.n
    X = x.detach().cpu().numpy().astype(np.float64)
    fixed = np.zeros(N, bool) if fixed is None else np.asarray(fixed, bool)
    pinned = np.zeros(N, bool) if pinned_z is None else np.asarray(pinned_z, bool)
    # faces per node and per-(node, face) normals
    tri, tf = mono.tri, mono.tri_face
    cr = np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]])
    F = mono.n_faces
    key = (tri * F + tf[:, None]).ravel()
    uk, inv = np.unique(key, return_inverse=True)
    acc = np.zeros((len(uk), 3))
    np.add.at(acc, inv, np.repeat(cr, 3, axis=0))
    node_of = uk // F
    nfaces = np.bincount(node_of, minlength=N)
    start = np.searchsorted(node_of, np.arange(N))
    unit = _unit(acc)
    base_nodes = np.unique(mono.base_tri)
    is_base = np.zeros(N, bool)
    is_base[base_nodes] = True
    corner = is_base & (nfaces >= 2)
    centre = is_base & (nfaces == 1)
    # host weights from the lattice: first base triangle holding each node
    L = mono.lattice
    T0 = L.shape[0]
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    ok = (ii + jj) <= n
    nodes_l = L[:, ok]  # (T0, P)
    a = np.broadcast_to((ii / n)[ok], nodes_l.shape)
    b = np.broadcast_to((jj / n)[ok], nodes_l.shape)
    tt = np.broadcast_to(np.arange(T0)[:, None], nodes_l.shape)
    flat = nodes_l.ravel()
    _, first = np.unique(flat, return_index=True)
    host_t, host_a, host_b = tt.ravel()[first], a.ravel()[first], b.ravel()[first]
    bt = mono.base_tri[host_t]  # (N, 3) corners of the host base triangle
    w = np.stack([1 - host_a - host_b, host_a, host_b], 1)

    cols = {}
    rows_B, cols_B, vals_B = [], [], []

    def new_col():
        c = len(cols)
        cols[c] = c
        return c

    # 1. corners: own free coordinates
    corner_cols = -np.ones((N, 3), dtype=np.int64)
    for i in np.nonzero(corner & ~fixed)[0]:
        for d in range(3):
            if d == 2 and pinned[i]:
                continue
            corner_cols[i, d] = new_col()

    def offsets(i, basis):
        if fixed[i]:
            return []
        if pinned[i]:
            basis = [v * np.array([1.0, 1.0, 0.0]) for v in basis]
            out = []
            for v in basis:
                for u in out:
                    v = v - u * (u @ v)
                if np.linalg.norm(v) > 1e-6:
                    out.append(v / np.linalg.norm(v))
            basis = out
        return basis

    # 2. face centres: mean of polygon vertices + normal offset
    centre_rows = {}  # node -> list of (col, 3-vector) describing its displacement
    polygon = {}
    for t in range(T0):
        c0, c1, c2 = mono.base_tri[t]
        if centre[c0]:
            polygon.setdefault(c0, set()).update([c1, c2])
    def disp_of_corner(j):
        return [(corner_cols[j, d], np.eye(3)[d]) for d in range(3) if corner_cols[j, d] >= 0]

    for c, verts in polygon.items():
        entries = []
        if not fixed[c]:
            verts = sorted(verts)
            for j in verts:
                entries += [(col, vec / len(verts)) for col, vec in disp_of_corner(j)]
            nrm = unit[start[c]]
            for v in offsets(c, [nrm]):
                entries.append((new_col(), v))
        centre_rows[c] = entries

    def disp_of_base(j):
        return disp_of_corner(j) if corner[j] else centre_rows.get(j, [])

    # 3. other nodes: interpolated host displacement + offsets
    node_rows = {}
    for i in range(N):
        if corner[i]:
            node_rows[i] = disp_of_corner(i)
            continue
        if centre[i]:
            node_rows[i] = centre_rows[i]
            continue
        if fixed[i]:
            node_rows[i] = []
            continue
        entries = []
        for k in range(3):
            if w[i, k] > 1e-12:
                entries += [(col, vec * w[i, k]) for col, vec in disp_of_base(bt[i, k])]
        normals = unit[start[i]:start[i] + nfaces[i]]
        if nfaces[i] == 1:
            basis = [normals[0]]
        else:
            hosts = bt[i][w[i] > 1e-12]
            t = _unit(X[hosts[1]] - X[hosts[0]]) if len(hosts) == 2 else None
            if t is None:
                crs = np.cross(normals[:, None], normals[None])
                k = np.argmax(np.linalg.norm(crs, axis=-1))
                t = _unit(crs.reshape(-1, 3)[k])
            e = np.eye(3)[np.argmin(np.abs(t))]
            u1 = _unit(np.cross(t, e))
            basis = [u1, np.cross(t, u1)]
        for v in offsets(i, basis):
            entries.append((new_col(), v))
        node_rows[i] = entries
    for i, entries in node_rows.items():
        for col, vec in entries:
            for d in range(3):
                if abs(vec[d]) > 0:
                    rows_B.append(3 * i + d)
                    cols_B.append(col)
                    vals_B.append(vec[d])
    B = sp.csr_matrix((vals_B, (rows_B, cols_B)), shape=(3 * N, len(cols)))
    B.sum_duplicates()
    return LinearDofs(B, N, x.dtype, x.device)
