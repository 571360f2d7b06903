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
  corners (inside a lateral face: the Coons interpolation of the face's four boundary
  curves, :func:`_lateral_coons`) plus an offset along the face normal (one coordinate); a
  face centre follows the mean of its polygon's vertices plus a normal offset.

Constraints are applied per node: fixed nodes do not move; nodes on a rigid plane keep
their z (offsets are projected onto the plane). ``W`` is evaluated on the actual mesh, so
an inner solve is an exact minimisation over this subspace, and the fixed point of the
outer loop is ``B(x*)^T grad W(x*) = 0``: equilibrium of ``W`` over the surfaces, with the
nodes distributed like the refined reference lattice.
"""
from __future__ import annotations

import threading
import warnings
import weakref

import numpy as np
import scipy.sparse as sp
import torch

from ..caching import StructureCache
from ..mesh import Monolayer

__all__ = ["LinearDofs", "slaved_dofs", "lateral_layout"]


def _csr(indptr, indices, data, shape, dtype, device):
    with warnings.catch_warnings():  # "sparse CSR support is in beta": mv is all we use
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(torch.as_tensor(indptr, dtype=torch.int64, device=device),
                                       torch.as_tensor(indices, dtype=torch.int64, device=device),
                                       torch.as_tensor(data, dtype=dtype, device=device), shape)


class _SparseMV(torch.autograd.Function):
    """``A v`` for a constant sparse CSR ``A`` (with its transpose ``At``), differentiable in
    ``v`` to any order (the backward is the same product with ``At``). ``torch.mv`` on CSR
    is much faster than ``torch.sparse.mm`` on COO here, but its own backward is not."""

    @staticmethod
    def forward(ctx, A, At, v):
        ctx.A, ctx.At = A, At
        return torch.mv(A, v)

    @staticmethod
    def backward(ctx, gy):
        return None, None, _SparseMV.apply(ctx.At, ctx.A, gy)


class LinearDofs:
    """Reduced coordinates ``q`` (nq,) with ``x = x_base + (B q).reshape(N, 3)``.

    Offers the same interface as :class:`~cryptinfer.solver.dofs.DofMap`
    (``scatter``, ``gather`` returns zeros, ``restrict``/``lift`` for vectors, ``B`` as a
    scipy matrix for preconditioner assembly).
    """

    def __init__(self, B: sp.csr_matrix, n_nodes: int, dtype, device):
        self.B = B.tocsr()
        self.n_nodes = n_nodes
        self.B.sort_indices()
        Bt = self.B.T.tocsr()
        Bt.sort_indices()
        self._B = _csr(self.B.indptr, self.B.indices, self.B.data, self.B.shape, dtype, device)
        self._Bt = _csr(Bt.indptr, Bt.indices, Bt.data, Bt.shape, dtype, device)

    @property
    def n_free(self) -> int:
        return self.B.shape[1]

    def lift(self, q: torch.Tensor) -> torch.Tensor:
        """(3N,) displacement of the reduced vector ``q`` (nq,)."""
        return _SparseMV.apply(self._B, self._Bt, q)

    def restrict(self, g: torch.Tensor) -> torch.Tensor:
        """(nq,) ``B^T g`` of a full vector ``g`` (3N,)."""
        return _SparseMV.apply(self._Bt, self._B, g)

    def scatter(self, q, x_base):
        return x_base + self.lift(q).reshape(-1, 3)

    def gather(self, x):
        return torch.zeros(self.n_free, dtype=x.dtype, device=x.device)

    #: [(part, first node, first column)]: the position-dependent blocks of ``B``
    #: (:func:`slaved_dofs` sets one; a constant basis has none)
    derivative_parts: list = []

    def basis_derivative(self, g: torch.Tensor):
        """``F(x)`` (n_q,): the part of ``B(x)^T g`` that changes with the positions, for a
        fixed full vector ``g`` (3N,), differentiable in ``x`` (N, 3). Its Jacobian along
        ``B v`` is the term ``(dB[Bv])^T g`` of the derivative of the reduced gradient
        ``B(x)^T grad W(x)``: the offset directions follow the face normals, and where
        ``grad W`` has a part outside the span of ``B`` (the tangential residual) their
        rotation changes the equilibrium condition to first order."""
        gn = g.detach().cpu().numpy().astype(np.float64).reshape(-1)
        parts = self.derivative_parts

        def F(x):
            out = torch.zeros(self.n_free, dtype=x.dtype, device=x.device)
            for part, n0, c0 in parts:
                n = part.n_nodes
                f, cols = part(x[n0:n0 + n], gn[3 * n0:3 * (n0 + n)])
                out = out.index_add(0, cols + c0, f)
            return out
        return F


class _Template:
    """What :func:`slaved_dofs` needs that depends only on the topology and the constraints
    (``fixed``, ``pinned``), not on the positions: built once per monolayer and constraint
    set (:func:`_template`), so an outer step only recomputes normals, offset directions
    and the sparse product."""

    def __init__(self, mono: Monolayer, fixed: np.ndarray, pinned: np.ndarray, held_xy: np.ndarray | None = None,
                 radial: np.ndarray | None = None):
        N, n = mono.n_nodes, mono.n
        tri, tf, F = mono.tri, mono.tri_face, mono.n_faces
        # (node, face) normal accumulation: one row per key, one column per triangle
        uk, inv = np.unique((tri * F + tf[:, None]).ravel(), return_inverse=True)
        self.S = sp.csr_matrix((np.ones(inv.size), (inv, np.repeat(np.arange(len(tri)), 3))),
                               shape=(len(uk), len(tri)))
        self.tri = np.asarray(tri)
        self._S_t = {}
        node_of = uk // F
        self.nfaces = np.bincount(node_of, minlength=N)
        self.start = np.searchsorted(node_of, np.arange(N))
        is_base = np.zeros(N, bool)
        is_base[mono.base_tri] = True
        self.corner = corner = is_base & (self.nfaces >= 2)
        centre = is_base & (self.nfaces == 1)
        # host base triangle and lattice weights of every node (first base triangle holding it)
        L = mono.lattice
        ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        okl = (ii + jj) <= n
        nodes_l = L[:, okl]
        _, first = np.unique(nodes_l.ravel(), return_index=True)
        a = np.broadcast_to((ii / n)[okl], nodes_l.shape).ravel()[first]
        b = np.broadcast_to((jj / n)[okl], nodes_l.shape).ravel()[first]
        ht = np.broadcast_to(np.arange(L.shape[0])[:, None], nodes_l.shape).ravel()[first]
        bt = mono.base_tri[ht]
        w = np.stack([1 - a - b, a, b], 1)
        self.one = (self.nfaces == 1) & ~corner
        # junction nodes: their two nonzero-weight hosts (a junction node lies on a base
        # edge), in base-triangle order (the sign of the tangent is irrelevant; the order
        # keeps results reproducible)
        j = np.nonzero((self.nfaces >= 2) & ~corner)[0]
        self.junc = j
        if len(j):
            hosts = np.where(w[j] > 1e-12, bt[j], -1)
            if (np.sort(hosts, axis=1)[:, 1:] < 0).any():
                raise RuntimeError("junction node with fewer than two host vertices")
            order = np.argsort(np.where(hosts >= 0, np.arange(3)[None, :], 9), axis=1)[:, :2]
            self.hosts = np.take_along_axis(bt[j], order, axis=1)
        else:
            self.hosts = np.zeros((0, 2), np.int64)
        held_xy = np.zeros(N, bool) if held_xy is None else held_xy
        radial = np.zeros(N, bool) if radial is None else radial & ~held_xy
        fixed = fixed | (held_xy & pinned)   # x, y and z held
        self.fixed, self.pinned, self.held_xy = fixed.copy(), pinned.copy(), held_xy.copy()  # the caller may change its masks
        self.radial = radial.copy()
        # in-plane radial direction of every node from the axis (radially sliding nodes keep it)
        X = np.asarray(mono.X, dtype=np.float64)
        self.er = np.zeros((N, 3))
        self.er[:, :2] = X[:, :2] / np.maximum(np.linalg.norm(X[:, :2], axis=1, keepdims=True), 1e-300)
        # columns: vertex coordinates (a radially sliding vertex: e_r in place of x, no y), then offsets
        cmask = np.zeros((N, 3), bool)
        cmask[corner & ~fixed] = True
        cmask[corner & pinned, 2] = False
        cmask[corner & held_xy, :2] = False
        cmask[corner & radial, 1] = False
        ccol = -np.ones((N, 3), np.int64)
        ccol[cmask] = np.arange(cmask.sum())
        # the rim's vertical edges stay vertical: an apical radially sliding vertex shares the
        # radial coordinate of the basal one below it (a sliding rim wall does not tilt; the
        # basal vertex is on a plane, or on a gel's surface with its z free)
        low = pinned | np.asarray(mono.basal, bool)
        top, bot = np.nonzero(corner & radial & ~low & ~fixed)[0], np.nonzero(corner & radial & low & ~fixed)[0]
        if len(top) and len(bot):
            from scipy.spatial import cKDTree
            d, j = cKDTree(np.asarray(mono.X)[bot, :2]).query(np.asarray(mono.X)[top, :2])
            m = d <= 1e-9 * max(mono.width, mono.height)
            ccol[top[m], 0] = ccol[bot[j[m]], 0]
            used = np.unique(ccol[ccol >= 0])
            remap = -np.ones(int(ccol.max()) + 1, np.int64)
            remap[used] = np.arange(len(used))
            ccol = np.where(ccol >= 0, remap[np.maximum(ccol, 0)], -1)
        self.nc = int(ccol.max()) + 1 if (ccol >= 0).any() else 0
        r, c, v = [], [], []
        ci, cd = np.nonzero(cmask)  # vertices
        rad = radial[ci] & (cd == 0)
        r.append(3 * ci[~rad] + cd[~rad]); c.append(ccol[ci[~rad], cd[~rad]]); v.append(np.ones(int((~rad).sum())))
        for d in range(2):
            r.append(3 * ci[rad] + d); c.append(ccol[ci[rad], 0]); v.append(self.er[ci[rad], d])
        # face centres: mean of their polygon's vertices
        fan = centre[mono.base_tri[:, 0]]
        pairs = np.unique(np.concatenate([mono.base_tri[fan][:, [0, 1]], mono.base_tri[fan][:, [0, 2]]]), axis=0)
        pairs = pairs[~fixed[pairs[:, 0]]]
        cnt = np.bincount(pairs[:, 0], minlength=N)
        for d in range(3):
            cols = ccol[pairs[:, 1], d]
            k = (cols >= 0) & ~(radial[pairs[:, 1]] & (d == 0))
            r.append(3 * pairs[k, 0] + d); c.append(cols[k]); v.append(1.0 / cnt[pairs[k, 0]])
        k = radial[pairs[:, 1]] & (ccol[pairs[:, 1], 0] >= 0)
        for d in range(2):   # radially sliding hosts: their e_r column, split on x and y
            r.append(3 * pairs[k, 0] + d); c.append(ccol[pairs[k, 1], 0])
            v.append(self.er[pairs[k, 1], d] / cnt[pairs[k, 0]])
        self.rows, self.cols, self.vals = np.concatenate(r), np.concatenate(c), np.concatenate(v)
        # B = P D: the base nodes' displacements D, plus the lattice interpolation of the
        # other (non-base, non-fixed) nodes on their base triangle's corners
        other = np.nonzero(~is_base & ~fixed)[0]
        wr, wc, wv = [], [], []
        for k in range(3):
            m = w[other, k] > 1e-12
            wr.append(other[m]); wc.append(bt[other[m], k]); wv.append(w[other[m], k])
        W = sp.csr_matrix((np.concatenate(wv), (np.concatenate(wr), np.concatenate(wc))), shape=(N, N))
        base_rows = sp.diags(np.repeat(is_base.astype(float), 3))
        P0 = (sp.kron(W, sp.identity(3), format="csr") @ base_rows + sp.identity(3 * N, format="csr")).tocsr()
        # lateral-face interiors follow their boundary curves (Coons): row_i <- sum_j c_j row_j + e_i,
        # i.e. B = G (P0 D) + O D with G the stencils (identity elsewhere) and O the interiors' own rows
        qn, qs, qw = _lateral_coons(mono, ht, self.one & ~fixed)
        keep = np.ones(N)
        keep[qn] = 0.0
        G = sp.csr_matrix((qw.ravel(), (np.repeat(qn, 8), qs.ravel())), shape=(N, N)) + sp.diags(keep)
        self.G = sp.kron(G, sp.identity(3), format="csr")
        self.own = sp.kron(sp.diags(1.0 - keep), sp.identity(3), format="csr")
        self.P = (self.G @ P0 + self.own).tocsr()
        self.P0 = P0


def _S_t(self, dtype, device):
    """The (node, face) normal accumulation as a torch CSR matrix (cached per dtype, device)."""
    key = (dtype, str(device))
    if key not in self._S_t:
        S = self.S.tocsr()
        S.sort_indices()
        St = S.T.tocsr()
        St.sort_indices()
        self._S_t[key] = (_csr(S.indptr, S.indices, S.data, S.shape, dtype, device),
                          _csr(St.indptr, St.indices, St.data, St.shape, dtype, device))
    return self._S_t[key]


_Template.S_t = _S_t


def _lateral_coons(mono: Monolayer, host: np.ndarray, interior: np.ndarray):
    """Coons-patch stencils of the nodes inside lateral and boundary faces.

    A lateral face is a quad (two bottom corners ``b0, b1``, two top corners ``a0, a1``)
    split along one diagonal into two base triangles. Interpolated on their own base
    triangle (the refinement lattice), its interior nodes are tied to that diagonal and to
    the straight chords between the corners: when the quad becomes a trapezoid, or its
    vertical edges bow, they crowd towards one edge and their triangles degenerate while
    the face itself keeps its shape. A node at reference parameters ``(s, t)`` (``s`` along
    the junction, ``t = z / h``) instead follows the transfinite (Coons) interpolation of
    the face's four boundary curves,

    ``u(s, t) = (1-s) L(t) + s R(t) + (1-t) D(s) + t U(s) - bilinear(u_b0, u_b1, u_a0, u_a1)``,

    with ``L, R, D, U`` the displacements of the boundary nodes at the same lattice
    parameters (vertical edges and bottom and top junctions). It reproduces the reference
    rectangle exactly.

    Returns (nodes (K,), stencil (K, 8) node indices, weights (K, 8)) for the nodes with
    ``interior`` set whose host base triangle ``host`` belongs to a lateral or boundary face.
    """
    from scipy.spatial import cKDTree

    from ..mesh import BOUNDARY, LATERAL

    tface = mono.tri_face[np.searchsorted(mono.tri_parent, np.arange(len(mono.base_tri)))]
    lat = np.isin(mono.face_kind[tface], (LATERAL, BOUNDARY))
    nodes = np.nonzero(interior & lat[host])[0]
    if not len(nodes):
        return nodes, np.zeros((0, 8), np.int64), np.zeros((0, 8))
    X = np.asarray(mono.X)
    corners = -np.ones((len(mono.face_kind), 4), np.int64)
    for t in np.nonzero(lat)[0]:   # the two base triangles of a face share a diagonal
        f = tface[t]
        c = set(corners[f][corners[f] >= 0].tolist()) | set(mono.base_tri[t].tolist())
        corners[f, :len(c)] = sorted(c)
    C = corners[tface[host[nodes]]]                                   # (K, 4), unordered
    C = np.take_along_axis(C, np.argsort(X[C, 2], axis=1), axis=1)    # two bottom, two top
    b0, b1, a0, a1 = C.T
    swap = np.linalg.norm(X[a0, :2] - X[b0, :2], axis=1) > np.linalg.norm(X[a1, :2] - X[b0, :2], axis=1)
    a0, a1 = np.where(swap, a1, a0), np.where(swap, a0, a1)
    e = X[b1, :2] - X[b0, :2]
    sp = (((X[nodes, :2] - X[b0, :2]) * e).sum(1) / (e * e).sum(1))[:, None]
    tz = ((X[nodes, 2] - X[b0, 2]) / (X[a0, 2] - X[b0, 2]))[:, None]
    pts = [X[b0] + tz * (X[a0] - X[b0]), X[b1] + tz * (X[a1] - X[b1]),
           X[b0] + sp * (X[b1] - X[b0]), X[a0] + sp * (X[a1] - X[a0])]
    tree = cKDTree(X)
    tol = 1e-6 * max(mono.width, mono.height)
    edge = []
    for q in pts:
        d, i = tree.query(q)
        if (d > tol).any():
            raise RuntimeError("lateral face without a boundary node at an interior node's lattice parameters")
        edge.append(i)
    s, t = sp[:, 0], tz[:, 0]
    stencil = np.stack(edge + [b0, b1, a0, a1], 1)
    W = np.stack([1 - s, s, 1 - t, t, -(1 - s) * (1 - t), -s * (1 - t), -(1 - s) * t, -s * t], 1)
    return nodes, stencil, W


_TEMPLATES: "weakref.WeakKeyDictionary[Monolayer, StructureCache]" = weakref.WeakKeyDictionary()
_TEMPLATES_LOCK = threading.Lock()


def _template(mono: Monolayer, fixed: np.ndarray, pinned: np.ndarray, held_xy: np.ndarray | None = None,
              radial: np.ndarray | None = None) -> _Template:
    """The template of ``mono`` under the masks ``fixed``, ``pinned``, ``held_xy``, ``radial``
    (N,) bool; the four most recently used constraint sets of each monolayer are kept, in a
    :class:`~cryptinfer.caching.StructureCache` the monolayer holds weakly (it goes with the
    monolayer)."""
    with _TEMPLATES_LOCK:
        per = _TEMPLATES.get(mono)
        if per is None:
            per = _TEMPLATES[mono] = StructureCache(4)
    held_xy = np.zeros(len(fixed), bool) if held_xy is None else held_xy
    radial = np.zeros(len(fixed), bool) if radial is None else radial
    key = (fixed.tobytes(), pinned.tobytes(), held_xy.tobytes(), radial.tobytes())
    # the key is the masks' full bytes, so it is the structure itself: a hit is exact
    return per.get_or_build(key, lambda ref: ref == key, key,
                            lambda: _Template(mono, fixed, pinned, held_xy, radial))


def _tunit(v):
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)


def _offset_basis(x: torch.Tensor, t: _Template, ok_fixed=None):
    """(N, 2, 3) offset directions and (N, 2) validity of every non-vertex node at ``x`` (N, 3).

    Torch throughout, so the directions are differentiable in ``x`` (:meth:`LinearDofs.
    basis_derivative`). The discrete choices (the helper axis of a junction, which
    directions survive a projection) are made at ``x`` unless ``ok_fixed`` = ``(ok, axis)``
    from an earlier call fixes them.
    """
    N, dt, dev = x.shape[0], x.dtype, x.device
    T = lambda a, d=None: torch.as_tensor(np.array(a), device=dev, dtype=d)
    tri = T(t.tri, torch.int64)
    cr = torch.linalg.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]], dim=-1)
    S, St = t.S_t(dt, dev)
    unit = _tunit(torch.stack([_SparseMV.apply(S, St, cr[:, d].contiguous()) for d in range(3)], -1))
    V = torch.zeros((N, 2, 3), dtype=dt, device=dev)
    ok = np.zeros((N, 2), bool)
    one = np.nonzero(t.one)[0]
    V[one, 0] = unit[T(t.start[one], torch.int64)]
    ok[one, 0] = True
    j, h = t.junc, t.hosts
    axis = None if ok_fixed is None else ok_fixed[1]
    if len(j):
        tj = _tunit(x[T(h[:, 1], torch.int64)] - x[T(h[:, 0], torch.int64)])
        if axis is None:
            axis = np.argmin(np.abs(tj.detach().cpu().numpy()), axis=1)
        e = torch.eye(3, dtype=dt, device=dev)[T(axis, torch.int64)]
        u1 = _tunit(torch.linalg.cross(tj, e, dim=-1))
        V[j, 0], V[j, 1] = u1, torch.linalg.cross(tj, u1, dim=-1)
        ok[j] = True
    fixed, pinned = t.fixed, t.pinned
    ok[fixed] = False
    ok_in = None if ok_fixed is None else ok_fixed[0]

    def project(idx, drop, keep_z_only=False):
        """Offsets of nodes ``idx`` without their components along the unit vectors ``drop``
        (k, m, 3), re-orthonormalised; directions that vanish are dropped."""
        a, b = V[idx, 0], V[idx, 1]
        for d in range(drop.shape[1]):
            dd = drop[:, d]
            a = a - dd * (a * dd).sum(-1, keepdim=True)
            b = b - dd * (b * dd).sum(-1, keepdim=True)
        na = torch.linalg.vector_norm(a, dim=-1).detach().cpu().numpy()
        ka = (na > 1e-6) & ok[idx, 0] if ok_in is None else ok_in[idx, 0]
        kat = T(ka)[:, None]
        a = torch.where(kat, _tunit(a), torch.zeros_like(a))
        b = b - a * (a * b).sum(-1, keepdim=True)
        nb = torch.linalg.vector_norm(b, dim=-1).detach().cpu().numpy()
        kb = (nb > 1e-6) & ok[idx, 1] if ok_in is None else ok_in[idx, 1]
        b = torch.where(T(kb)[:, None], _tunit(b), torch.zeros_like(b))
        V[idx, 0], V[idx, 1] = a, b
        ok[idx, 0], ok[idx, 1] = ka, kb

    p = np.nonzero(pinned & ~fixed & ok[:, 0])[0]
    if len(p):   # on the plane: offsets without their z component
        project(p, torch.tensor([[[0.0, 0.0, 1.0]]], dtype=dt, device=dev).expand(len(p), 1, 3))
    r = np.nonzero(t.held_xy & ~fixed & ok[:, 0])[0]
    if len(r):   # x, y held: one offset along z, if either direction has a z component
        Vr = V[r].detach().cpu().numpy()
        k = np.argmax(np.abs(Vr[:, :, 2]), axis=1)
        vz = np.take_along_axis(Vr[:, :, 2], k[:, None], 1)[:, 0]
        kz = (np.abs(vz) > 1e-6) & np.take_along_axis(ok[r], k[:, None], 1)[:, 0]
        if ok_in is not None:
            kz = ok_in[r, 0]
        V[r] = 0.0
        V[r, 0, 2] = T(np.where(kz, 1.0, 0.0), dt)
        ok[r, 0], ok[r, 1] = kz, False
    q = np.nonzero(t.radial & ~fixed & ok[:, 0])[0]
    if len(q):   # held azimuthally: offsets on span(e_r, e_z) (on e_r alone for pinned nodes)
        er = T(t.er[q], dt)
        eth = torch.stack([-er[:, 1], er[:, 0], torch.zeros_like(er[:, 0])], -1)
        project(q, eth[:, None, :])
    return V, ok, axis


def lateral_layout(mono: Monolayer, x: np.ndarray, dofs=None) -> np.ndarray:
    """(N, 3) positions ``x`` with every free node inside a lateral face moved, along its
    face, to the Coons interpolation of the face's boundary nodes (:func:`_lateral_coons`):
    the tangential layout the slaved parametrisation keeps. Used after prolongation, which
    places those nodes on the coarse face's diagonal instead. ``dofs``: the constraints
    (their fixed nodes stay).

    Each moved node keeps its distance from the Coons surface along the face normal at the
    node (area-weighted over its triangles): the prolonged shape of a curved face (a single
    cell's sides, which become a sphere's or a cap's) is kept, where the Coons surface of its
    four boundary curves cuts inside it and would leave the fine level that sagitta to undo.
    A flat face has no normal component to keep. Nodes under a constraint (held in x and y,
    sliding radially, on a plane) get the Coons layout alone: a normal move could leave the
    directions the constraint allows.
    """
    N = mono.n_nodes
    fixed = np.zeros(N, bool) if dofs is None or dofs.fixed is None else dofs.fixed
    pinned = np.zeros(N, bool) if dofs is None or dofs.pinned_z is None else dofs.pinned_z
    held = None if dofs is None else getattr(dofs, "held_xy", None)
    rad = None if dofs is None else getattr(dofs, "radial", None)
    t = _template(mono, np.asarray(fixed, bool), np.asarray(pinned, bool), held, rad)
    x = np.asarray(x, dtype=np.float64)
    G = t.G.tocsr()
    xc = (G @ x.reshape(-1)).reshape(N, 3)
    moved = ((np.diff(G.indptr) != 1) | (G.diagonal() != 1.0)).reshape(N, 3).any(1)
    for mask in (fixed, pinned, held, rad):
        if mask is not None:
            moved &= ~np.asarray(mask, bool)
    tri = np.asarray(mono.tri)
    c = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])
    nrm = np.zeros((N, 3))
    for k in range(3):
        np.add.at(nrm, tri[:, k], c)
    nrm = nrm[moved] / np.maximum(np.linalg.norm(nrm[moved], axis=1, keepdims=True), 1e-300)
    d = x[moved] - xc[moved]
    xc[moved] += (d * nrm).sum(1, keepdims=True) * nrm
    return xc


def slaved_dofs(mono: Monolayer, x: torch.Tensor, fixed=None, pinned_z=None, full=None, held_xy=None,
                radial=None) -> LinearDofs:
    """The slaved parametrisation around positions ``x`` (N, 3); see the module docstring.

    ``fixed`` (N,) bool: nodes held in place; ``pinned_z`` (N,) bool: nodes held at their z;
    ``held_xy`` (N,) bool: nodes held in x and y, free in z (a rim on rollers);
    ``radial`` (N,) bool: nodes held azimuthally around the z axis, free along ``e_r`` (from
    the reference positions) and z (a rim sliding radially);
    ``full`` (N,) bool: nodes that keep all three coordinates as unknowns of their own
    (e.g. basal nodes bonded to a gel, whose elasticity fixes their tangential position).
    Vertices already have three; for other ``full`` nodes the slaved row is replaced (a
    ``full`` node that is also ``radial`` keeps two, along ``e_r`` and z).
    Built with sparse algebra: ``B = (W kron I3) D + D + O`` with ``D`` the displacement of
    the base nodes (vertices: their own coordinates; face centres: the mean of their
    polygon's vertices plus a normal offset), ``W`` the lattice interpolation weights of every
    other node on its base triangle's corners, and ``O`` the nodes' own offsets. What does
    not depend on ``x`` is kept per monolayer and constraint set.
    """
    N = mono.n_nodes
    X = x.detach().cpu().numpy().astype(np.float64)
    fixed = np.zeros(N, bool) if fixed is None else np.asarray(fixed, bool)
    pinned = np.zeros(N, bool) if pinned_z is None else np.asarray(pinned_z, bool)
    t = _template(mono, fixed, pinned, None if held_xy is None else np.asarray(held_xy, bool),
                  None if radial is None else np.asarray(radial, bool))
    fixed = t.fixed
    with torch.no_grad():
        Vt, ok, axis = _offset_basis(torch.as_tensor(X, dtype=torch.float64), t)
    V = Vt.numpy()
    ocol = -np.ones((N, 2), np.int64)
    ocol[ok] = t.nc + np.arange(ok.sum())
    nq = int(t.nc + ok.sum())
    # own offsets of every non-vertex node
    oi, ok_k = np.nonzero(ok)
    r = np.concatenate([t.rows] + [3 * oi + d for d in range(3)])
    c = np.concatenate([t.cols] + [ocol[oi, ok_k]] * 3)
    v = np.concatenate([t.vals] + [V[oi, ok_k, d] for d in range(3)])
    D = sp.csr_matrix((v, (r, c)), shape=(3 * N, nq))
    B = t.P @ D
    A1, bcol = t.P, ocol[oi, ok_k]   # B's x-dependent part is A1 D(x); column of each offset in B
    corner = t.corner
    if full is not None:
        own = np.asarray(full, bool) & ~fixed & ~corner
        if own.any():
            # full nodes are never interpolation hosts of other nodes except face centres of
            # their own (basal) faces, whose nodes are full too: replacing rows is consistent
            keep = sp.diags(np.repeat((~own).astype(float), 3))
            m = np.ones((N, 3), bool)
            m[~own] = False
            m[own & pinned, 2] = False
            rad = own & t.radial
            m[rad, 1] = False   # a radially sliding node: e_r in place of x, no y
            oi, od = np.nonzero(m)
            er_i = rad[oi] & (od == 0)
            rows = np.concatenate([3 * oi[~er_i] + od[~er_i], 3 * oi[er_i], 3 * oi[er_i] + 1])
            cols = np.concatenate([np.nonzero(~er_i)[0], np.nonzero(er_i)[0], np.nonzero(er_i)[0]])
            vals = np.concatenate([np.ones(int((~er_i).sum())), t.er[oi[er_i], 0], t.er[oi[er_i], 1]])
            E = sp.csr_matrix((vals, (rows, cols)), shape=(3 * N, len(oi)))
            # the replaced rows enter the lateral-face stencils with their own coordinates
            B1 = sp.hstack([keep @ (t.P0 @ D), E]).tocsr()
            B = (t.G @ B1 + sp.hstack([t.own @ D, sp.csr_matrix((3 * N, len(oi)))])).tocsc()
            B.eliminate_zeros()
            kept = np.nonzero(np.diff(B.indptr) > 0)[0]
            B = B[:, kept]  # drop the replaced nodes' offset columns
            A1 = (t.G @ keep @ t.P0 + t.own).tocsr()
            pos = -np.ones(B1.shape[1], np.int64)
            pos[kept] = np.arange(len(kept))
            bcol = pos[bcol]
    B = B.tocsr()
    B.eliminate_zeros()
    out = LinearDofs(B, N, x.dtype, x.device)
    oi, ok_k = np.nonzero(ok)
    out.derivative_parts = [(_OffsetPart(t, A1, oi, ok_k, bcol, ok, axis, N), 0, 0)]
    return out


class _OffsetPart:
    """What :meth:`LinearDofs.basis_derivative` needs of one slaved block: ``B = A1 D(x) + ...``
    with the offset directions of ``D(x)`` recomputed, with the discrete choices of the
    build, by :func:`_offset_basis`."""

    def __init__(self, t, A1, oi, ok_k, bcol, ok, axis, n_nodes):
        self.t, self.A1, self.n_nodes = t, A1.tocsr(), n_nodes
        m = bcol >= 0
        self.oi, self.ok_k, self.bcol = oi[m], ok_k[m], bcol[m]
        self.ok, self.axis = ok, axis

    def __call__(self, x: torch.Tensor, g: np.ndarray):
        """(offset values (k,), their columns (k,)): ``a_i . V_ik(x)`` with ``a = A1^T g``."""
        a = torch.as_tensor((self.A1.T @ g).reshape(-1, 3), dtype=x.dtype, device=x.device)
        V, _, _ = _offset_basis(x, self.t, ok_fixed=(self.ok, self.axis))
        oi = torch.as_tensor(self.oi, device=x.device)
        f = (a[oi] * V[oi, torch.as_tensor(self.ok_k, device=x.device)]).sum(-1)
        return f, torch.as_tensor(self.bcol, device=x.device)
