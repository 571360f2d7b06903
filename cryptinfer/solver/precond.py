"""Preconditioners for Newton-CG built from per-element Hessian blocks.

Every energy term describes itself as local element energies
(:class:`~cryptinfer.energy.Elements`); their Hessian blocks come from the terms' closed
forms where every term on the same elements has one (the vertex model's triangles,
:mod:`cryptinfer.energy.local_hessians`), otherwise from autograd (reverse over reverse,
batched over the elements; :func:`element_blocks`). With ``block_kind="gauss-newton"``
(:func:`build_preconditioner`) the triangle terms give Gauss-Newton blocks instead, PSD by
construction (:func:`~cryptinfer.energy.local_hessians.summed_hessian`), and are used as
they are. Every other block is
projected onto the positive semi-definite cone (negative eigenvalues clamped to zero; area
Hessians are indefinite; the blocks of a translation-invariant element energy in the
complement of the translations, the same projection on a smaller problem: 9 x 9 instead of
12 x 12 for gel tetrahedra, 3 x 3 instead of 6 x 6 for junction edges; the vertex model's
triangles carry the volume term too, which is not translation invariant, and keep their
9 x 9 blocks), the blocks are assembled into a sparse matrix ``A`` over the free DOFs, and
the cell-volume rank-one parts ``kappa grad V_c grad V_c^T`` are added exactly through the
Woodbury identity -- never assembled dense.

* ``"lu"``: sparse LU (SuperLU, scipy) of ``A + shift I`` with the Woodbury correction.
  Host-side: on a CUDA device each application copies one vector to and from the host.
  CG iterations stay nearly flat under mesh refinement. What depends only on the sparsity
  pattern is computed once per pattern and kept (a :class:`~cryptinfer.caching.StructureCache`): the map from
  block entries to the CSR storage of ``A`` (assembly is then one ``bincount``), and the
  fill-reducing ordering of the reduced matrix (the factorisation then runs on the
  pre-permuted matrix without ordering): minimum degree, or METIS's nested dissection (:mod:`.ordering`) for a large
  pattern with dense rows (:func:`_ordering`). A low-rank part that names an element-local ``substitute`` (the gel's nodal
  volumetric term, one row per node) enters through the substitute's blocks instead of
  Woodbury.
* ``"amg"``: one smoothed-aggregation multigrid V-cycle (``pyamg``) for the DOFs of an
  elastic solid's interior, combined with the sparse LU above for the rest (the tissue) by
  a symmetric block Gauss-Seidel sweep (:mod:`.amg`); without a solid it is ``"lu"``.
  Host-side like ``"lu"``; its cost grows about linearly with the number of tetrahedra, where the LU of
  a 3D block fills in.
* ``"jacobi"``: the diagonal of ``A + G^T W G`` (pure torch, stays on the device); cheap
  to build, but CG iterations grow with refinement.
* ``"none"``: identity.
"""
from __future__ import annotations

import functools
import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ..caching import StructureCache
from ..energy.base import element_dofs
from ..energy.local_hessians import summed_hessian
from .dofs import DofMap
from .ordering import dense_rows, metis_nested_dissection

__all__ = ["element_blocks", "project_psd", "build_preconditioner", "ElementHessian", "Block", "clear_caches",
           "BLOCK_KINDS", "PRECOND_KINDS"]


class Block(tuple):
    """``(dof_idx (E, 3k) int64, H (E, 3k, 3k))``: element Hessian blocks of one group of
    element energies (unpacks like a pair), flagged ``translation_invariant`` when every
    energy of the group is (see :class:`~cryptinfer.energy.Elements`), and ``psd`` when the
    blocks are positive semi-definite by construction (Gauss-Newton blocks: no projection)."""

    def __new__(cls, dof, H, translation_invariant=False, psd=False):
        obj = super().__new__(cls, (dof, H))
        obj.translation_invariant = bool(translation_invariant)
        obj.psd = bool(psd)
        return obj

    def __getnewargs__(self):
        return (self[0], self[1], self.translation_invariant, self.psd)


def _summed(fns, sizes):
    """``f(xe, *args) = sum_i fns[i](xe, *args_i)`` with the members' args concatenated."""
    def fn(xe, *args):
        total, i = 0.0, 0
        for f, k in zip(fns, sizes):
            total = total + f(xe, *args[i:i + k])
            i += k
        return total
    return fn


def _merged(elements, gauss_newton: bool = False):
    """Group element sets that share one ``idx`` tensor into a single summed local energy:
    ``[(idx, fn, args, translation_invariant, hessian, psd)]``, translation-invariant when
    every member is; ``hessian`` is the sum of the members' closed forms (None unless all
    have one). ``gauss_newton``: where every member has Gauss-Newton blocks
    (:func:`~cryptinfer.energy.local_hessians.summed_hessian`), ``hessian`` sums those and
    ``psd`` is True.

    Terms are summed before the PSD projection rather than projected one by one: the sum of
    indefinite parts can be PSD where the parts are not, and projecting them apart (or
    leaving the volume's blocks out) costs more CG iterations (docs/solver.md).
    """
    groups = {}
    for el in elements:
        groups.setdefault(id(el.idx), []).append(el)
    out = []
    for els in groups.values():
        ti = all(e.translation_invariant for e in els)
        hess = [e.hessian for e in els]
        sizes = [len(e.args) for e in els]
        gn = summed_hessian(hess, sizes, gauss_newton=True) if gauss_newton and None not in hess else None
        if len(els) == 1:
            out.append((els[0].idx, els[0].fn, els[0].args, ti, gn or hess[0], gn is not None))
            continue
        h = gn or (None if None in hess else (summed_hessian(hess, sizes) or _summed(hess, sizes)))
        out.append((els[0].idx, _summed([e.fn for e in els], sizes), tuple(a for e in els for a in e.args), ti, h,
                    gn is not None))
    return out


@functools.lru_cache(maxsize=32)
def _difference_map(k: int, dtype, device) -> torch.Tensor:
    """(3(k-1), 3k) ``T`` with ``T x = (x_1 - x_0, ..., x_{k-1} - x_0)`` (node-major xyz)."""
    T = torch.zeros(3 * (k - 1), 3 * k, dtype=dtype, device=device)
    eye = torch.eye(3, dtype=dtype, device=device)
    for a in range(1, k):
        T[3 * (a - 1):3 * a, :3] = -eye
        T[3 * (a - 1):3 * a, 3 * a:3 * a + 3] = eye
    return T


_ASSEMBLY = StructureCache(4)      # tuple of DOF index tensors -> COO -> CSR map of A
_ORDERING = StructureCache(4)      # CSC pattern of the reduced A -> fill-reducing permutation


def clear_caches() -> None:
    """Forget the kept assembly maps (with their index tensors on each device the element
    products used), orderings and low-rank merges
    (:meth:`~cryptinfer.energy.base.LowRank.coalesced`; they hold arrays the size of the blocks)."""
    from ..energy.base import _COALESCE
    _ASSEMBLY.clear()
    _ORDERING.clear()
    _COALESCE.clear()


def element_blocks(energy, x: torch.Tensor, params, gauss_newton: bool = False, exact=None):
    """List of :class:`Block` ``(dof_idx (E, 3k) int64, H (E, 3k, 3k))`` exact element Hessian
    blocks at ``x`` (``gauss_newton``: Gauss-Newton blocks, flagged ``psd``, for the groups
    whose every term has them; exact blocks for the others). ``exact``: this function's exact
    blocks at the same ``x``, already computed; with ``gauss_newton`` a group without
    Gauss-Newton blocks reuses its block from there (matched by its DOF tensor) instead of
    computing it again (a gel's tetrahedra, whose products need the exact blocks anyway).

    Terms defined on the same elements (all per-triangle terms) are summed before
    differentiation, so each element gets one block. The local energies are evaluated for
    all elements at once (they broadcast over leading dimensions), and the blocks come from
    reverse-over-reverse autograd: one gradient with ``create_graph`` gives ``g`` (E, 3k), then row ``j`` of every block is the gradient of
    ``sum_e g[e, j]`` (elements do not share variables here), i.e. ``3k`` backward passes in
    all. For a translation-invariant group the rows of nodes ``1..k-1`` suffice
    (``3(k-1)`` passes): with ``R`` their columns of nodes ``1..k-1`` (the Hessian in the
    differences ``x_a - x_0``), ``H = T^T R T`` (:func:`_difference_map`). Against
    ``vmap(hessian(fn))`` (forward-over-reverse through functorch) it gives the same blocks
    to round-off (``tests/test_solver_parts.py``) in less time and without functorch's
    first-call cost of imports and tracing (docs/solver.md). A group whose every member supplies a closed-form ``hessian``
    (:class:`~cryptinfer.energy.Elements`; the vertex model's triangle terms) skips autograd
    and sums those instead.
    """
    out = []
    reuse = {id(b[0]): b for b in exact} if (gauss_newton and exact is not None) else {}
    for idx, fn, args, ti, hess, psd in _merged(energy.elements(x, params), gauss_newton):
        E, k = idx.shape
        if not psd and id(element_dofs(idx)) in reuse:
            out.append(reuse[id(element_dofs(idx))])   # element_dofs: the same object per idx, kept
            continue
        if hess is not None:  # a closed form for every member of the group: no autograd
            with torch.no_grad():
                H = hess(x.detach()[idx], *(a.detach() if torch.is_tensor(a) else a for a in args))
            if H.shape != (E, 3 * k, 3 * k):
                raise ValueError(f"element Hessian returned shape {tuple(H.shape)}, expected ({E}, {3 * k}, {3 * k})")
            out.append(Block(element_dofs(idx), H, ti, psd))
            continue
        first = 3 if (ti and k > 1) else 0
        with torch.enable_grad():
            xe = x.detach()[idx].requires_grad_(True)  # (E, k, 3)
            e = fn(xe, *args)
            if e.shape != (E,):
                raise ValueError(f"element energy returned shape {tuple(e.shape)}, expected ({E},)")
            if not e.requires_grad:  # independent of x: zero Hessian
                out.append(Block(element_dofs(idx), x.new_zeros((E, 3 * k, 3 * k)), ti))
                continue
            g, = torch.autograd.grad(e.sum(), xe, create_graph=True)
            g = g.reshape(E, 3 * k)
            rows = []
            for j in range(first, 3 * k):
                if not g.requires_grad:  # energy linear in x: zero Hessian
                    rows.append(torch.zeros_like(g))
                    continue
                h, = torch.autograd.grad(g[:, j].sum(), xe, retain_graph=j < 3 * k - 1,
                                         allow_unused=True)
                rows.append(torch.zeros_like(g) if h is None else h.reshape(E, 3 * k))
        H = torch.stack(rows, 1).detach()
        if first:
            T = _difference_map(k, H.dtype, H.device)
            H = T.t() @ H[:, :, first:] @ T
        out.append(Block(element_dofs(idx), H, ti))
    return out


class ElementHessian:
    """Exact Hessian operator from element blocks plus the low-rank volume part.

    ``H v = sum_e P_e^T H_e P_e v + sum_c w_c g_c (g_c . v)`` on the free DOFs
    (docs/solver.md, "element-by-element" HVP). The blocks are exact Hessians of the element
    energies, so this is the same operator as a double-backward HVP of the whole energy, at a
    fraction of the cost.

    ``assembled=True`` sums the blocks once into a sparse CSR matrix (3N, 3N) on the blocks'
    device (the assembly map is kept per tuple of DOF index tensors, shared with the
    preconditioner's assembly where it sums the same blocks), and each product is one sparse
    mat-vec: a node's entries are stored once instead of once per element that holds it (a
    triangle mesh's 81 entries per triangle against about 30 per node row, a tetrahedral
    mesh's 144 per tet against about 45), so a product reads several times less memory. The sum costs about one product. Without it (or
    where the DOFs are not whole nodes), one batched small mat-vec and a scatter per product.
    The two give the same operator up to the order of summation (round-off).
    """

    def __init__(self, blocks, lowrank, dofs, assembled: bool = False):
        n3 = 3 * dofs.n_nodes
        self.n3, self.dofs = n3, dofs
        self.blocks = blocks
        self.lowrank = []
        for lr in lowrank:
            self.lowrank.append((*lr.coalesced(n3), lr.weights, lr.n_rows))
        self.A = _assembled_csr(blocks, n3) if (assembled and blocks) else None

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        full = self.dofs.lift(v)
        if self.A is not None:
            out = torch.mv(self.A, full)
        else:
            out = torch.zeros_like(full)
            for dof, H in self.blocks:
                out.index_add_(0, dof.reshape(-1), torch.bmm(H, full[dof].unsqueeze(-1)).reshape(-1))
        for rows, cols, vals, w, nr in self.lowrank:
            gv = torch.zeros(nr, dtype=v.dtype, device=v.device).index_add_(0, rows, vals * full[cols])
            out.index_add_(0, cols, vals * (w * gv)[rows])
        return self.dofs.restrict(out)


@functools.lru_cache(maxsize=32)
def _translation_complement(k: int, dtype, device) -> torch.Tensor:
    """(3(k-1), 3k) orthonormal rows spanning the complement of the rigid translations of
    ``k`` nodes (node-major xyz)."""
    P = torch.eye(3 * k, dtype=torch.float64) - torch.kron(torch.full((k, k), 1.0 / k, dtype=torch.float64),
                                                             torch.eye(3, dtype=torch.float64))
    w, Q = torch.linalg.eigh(P)   # eigenvalues 0 (x3, translations) and 1
    return Q[:, w > 0.5].t().contiguous().to(dtype=dtype, device=device)


def project_psd(H: torch.Tensor, psd_rtol: float = 1e-10, translation_invariant: bool = False) -> torch.Tensor:
    """Nearest symmetric PSD matrices of a batch (E, m, m) (negative eigenvalues -> 0).

    Blocks that are already PSD (a Cholesky factorisation of ``H + psd_rtol tr(H)/m I``
    succeeds; eigenvalues below ``-psd_rtol tr(H)/m`` are not accepted) are returned
    symmetrised as they are; only the others pay for an eigendecomposition.

    ``translation_invariant``: the blocks annihilate rigid translations of their ``m / 3``
    nodes (Hessians of translation-invariant element energies). With ``C`` orthonormal rows
    spanning the complement of the translations (:func:`_translation_complement`),
    ``H = C^T (C H C^T) C``, so the same projection is ``C^T proj(C H C^T) C``: for a
    triangle a 6 x 6 instead of a 9 x 9 eigenproblem (half the time of batched ``eigh``),
    for a tetrahedron 9 x 9 instead of 12 x 12, the same result to round-off
    (``tests/test_solver_parts.py``).
    """
    if translation_invariant and H.shape[-1] > 3:
        C = _translation_complement(H.shape[-1] // 3, H.dtype, H.device)
        return C.t() @ project_psd(C @ H @ C.t(), psd_rtol) @ C
    H = 0.5 * (H + H.transpose(-1, -2))
    m = H.shape[-1]
    tr = torch.diagonal(H, dim1=-2, dim2=-1).sum(-1).abs().clamp_min(torch.finfo(H.dtype).tiny)
    shift = (psd_rtol * tr / m)[:, None, None] * torch.eye(m, dtype=H.dtype, device=H.device)
    _, info = torch.linalg.cholesky_ex(H + shift)
    bad = info != 0
    nbad = int(bad.sum())
    if nbad == 0:
        return H
    if nbad == len(H):   # the vertex model's triangle blocks: no masked copies
        return _clamped(H)
    out = H.clone()
    out[bad] = _clamped(H[bad])
    return out


def _clamped(H: torch.Tensor) -> torch.Tensor:
    """``Q max(w, 0) Q^T`` for symmetric ``H`` (E, m, m) = ``Q w Q^T``."""
    w, Q = torch.linalg.eigh(H)
    return (Q * w.clamp_min(0.0)[..., None, :]) @ Q.transpose(-1, -2)


class _Identity:
    kind = "none"

    def __call__(self, r):
        return r


class _Jacobi:
    kind = "jacobi"

    def __init__(self, dinv):
        self.dinv = dinv

    def __call__(self, r):
        return r * self.dinv


class _SparseLU:
    kind = "lu"

    def __init__(self, lu, Z, S_inv, G, device, dtype, perm=None):
        self.lu, self.Z, self.S_inv, self.G = lu, Z, S_inv, G
        self.device, self.dtype = device, dtype
        self.perm = perm  # ``lu`` factorises A[perm][:, perm] (None: A itself)

    def _solve(self, r):
        if self.perm is None:
            return self.lu.solve(r)
        y = np.empty_like(r)
        y[self.perm] = self.lu.solve(r[self.perm])
        return y

    def solve(self, r: np.ndarray) -> np.ndarray:
        """``M r`` of a float64 numpy vector (n,)."""
        y = self._solve(r)
        if self.G is not None:
            y = y - self.Z @ (self.S_inv @ (self.G @ y))
        return y

    def __call__(self, r):
        y = self.solve(r.detach().cpu().numpy().astype(np.float64))
        return torch.as_tensor(y, dtype=self.dtype, device=self.device)


def _assembly_map(blocks, n3):
    """CSR structure of ``sum_e P_e^T H_e P_e`` (3N, 3N) and the position of every block
    entry (row-major, blocks in order) in its data array: ``(pos, indptr, indices)``, pos
    int32 where the entries fit, the CSR arrays int64; ``None`` where a block's DOFs are not
    the three coordinates of each of its nodes, node-major.

    Built from the node pairs that share an element (``sum_e k_e^2`` of them) rather than
    from every DOF entry (9x as many): the unique, sorted node pairs ``(I, J)`` give each
    DOF row ``3I + a`` the columns ``3J + b`` of all ``J`` paired with ``I``, in order.
    """
    N = n3 // 3
    groups, keys = [], []
    for dof, _ in blocks:
        d = dof.cpu().numpy().astype(np.int64)
        E, m = d.shape
        nodes = d[:, 0::3] // 3                                    # (E, k)
        k = nodes.shape[1]
        if m != 3 * k or not np.array_equal(d, (3 * nodes[:, :, None] + np.arange(3)).reshape(E, m)):
            return None                                            # not whole nodes, node-major xyz
        groups.append((E, k))
        keys.append((nodes[:, :, None] * N + nodes[:, None, :]).reshape(-1))
    pairs, inv = np.unique(np.concatenate(keys), return_inverse=True)
    I, J = pairs // N, pairs % N
    deg = np.bincount(I, minlength=N)                              # partners of each node
    start = np.concatenate(([0], np.cumsum(deg)))                  # first pair of each node
    row_len = np.repeat(3 * deg, 3)                                # DOF row 3I + a: 3 deg(I)
    indptr = np.concatenate(([0], np.cumsum(row_len))).astype(np.int64)
    cols = (3 * J[:, None] + np.arange(3)).reshape(-1)             # columns of node I's rows
    seg = np.repeat(3 * start[:-1], 3)                             # where they start in cols
    q = np.arange(indptr[-1]) - np.repeat(indptr[:-1] - seg, row_len)
    indices = cols[q].astype(np.int64)
    pos, o = [], 0
    for E, k in groups:
        P = inv[o:o + E * k * k].reshape(E, k, k)
        o += E * k * k
        Ip = I[P]
        base = 3 * (P - start[Ip])                                 # offset of J's columns in the row
        rows = indptr[3 * Ip[:, :, None, :] + np.arange(3)[:, None]]   # (E, k, 3, k): row starts
        pos.append((rows + base[:, :, None, :])[..., None] + np.arange(3))  # (E, k, 3, k, 3)
    pos = np.concatenate([p_.reshape(-1) for p_ in pos])
    # the map is kept per pattern: int32 halves it where the entries fit (they do below 2^31)
    return (pos.astype(np.int32) if len(indices) < 2**31 else pos), indptr, indices


def _cached_assembly_map(blocks, n3):
    """:func:`_assembly_map` of ``blocks``, kept per tuple of DOF index tensors (the same
    objects at every build for a given topology, see
    :func:`~cryptinfer.energy.base.element_dofs`); blocks with fresh index tensors just
    recompute it. Returns the cache entry: ``[pos, indptr, indices, {device: torch copies}]``,
    or ``[None]`` where the DOFs are not whole nodes."""
    dof_ids = tuple(dof for dof, _ in blocks)
    key = (n3,) + tuple(id(d) for d in dof_ids)
    amap = _ASSEMBLY.get(key, lambda ref: len(ref) == len(dof_ids) and all(a is b for a, b in zip(ref, dof_ids)))
    if amap is None:
        m = _assembly_map(blocks, n3)
        amap = _ASSEMBLY.put(key, dof_ids, [None] if m is None else [*m, {}])
    return amap


def _assembled_csr(blocks, n3):
    """``sum_e P_e^T H_e P_e`` (3N, 3N) as a torch sparse CSR tensor on the blocks' device
    and dtype; ``None`` when a group's DOFs are not whole nodes (node-major xyz; kept as such
    per pattern, so that it is found out once). The index tensors are kept with the map, per
    device, until :func:`clear_caches`."""
    H0 = blocks[0][1]
    amap = _cached_assembly_map(blocks, n3)
    if amap[0] is None:
        return None
    on = amap[3].get(H0.device)
    if on is None:
        on = amap[3][H0.device] = tuple(torch.as_tensor(a, device=H0.device) for a in amap[:3])
    pos, indptr, indices = on
    data = torch.zeros(len(indices), dtype=H0.dtype, device=H0.device)
    o = 0
    for _, H in blocks:   # group by group: no concatenated copy of every block
        data.index_add_(0, pos[o:o + H.numel()], H.detach().reshape(-1))
        o += H.numel()
    with warnings.catch_warnings():   # "sparse CSR support is in beta": mv is all that is used
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(indptr, indices, data, (n3, n3))


def _assemble(blocks, dofs):
    """``B^T (sum_e P_e^T H_e P_e) B`` as a scipy CSC matrix over the reduced DOFs (the
    block-to-CSR map from :func:`_cached_assembly_map`)."""
    n3 = 3 * dofs.n_nodes
    amap = _cached_assembly_map(blocks, n3)
    if amap[0] is None:
        raise ValueError("element DOFs must be the three coordinates of each node, node-major")
    pos, indptr, indices, _ = amap
    vals = np.concatenate([H.detach().cpu().numpy().reshape(-1) for _, H in blocks])
    data = np.bincount(pos, weights=vals, minlength=len(indices))
    A = sp.csr_matrix((data, indices, indptr), shape=(n3, n3))
    B = dofs.B
    return (B.T @ A @ B).tocsc(), B


_ND_MIN = 8000   # below this size minimum degree is as fast on every pattern measured
_SPLU_OPTS = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})   # SPD: no pivoting


def _ordering(A):
    """A fill-reducing ordering ``perm`` (new -> old) of the SPD matrix ``A`` (CSC).

    Minimum degree on ``A + A^T`` (SuperLU's MMD) unless the pattern is large (``n >=
    8000``) and has dense rows (:func:`~cryptinfer.solver.ordering.dense_rows`: the vertex
    coordinates of a slaved free cell, each coupled to a third of the nodes): then METIS's
    nested dissection (:func:`~cryptinfer.solver.ordering.metis_nested_dissection`), which
    orders and factorises such patterns faster and with less fill; on monolayers (no dense
    rows) minimum degree is as good (docs/benchmarks.md, "Orderings").
    """
    if A.shape[0] >= _ND_MIN and dense_rows(A).any():
        return metis_nested_dissection(A)
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", **_SPLU_OPTS)
    # SuperLU factorises Pr A Pc; column j of A Pc is column perm_c^-1[j] of A
    return np.argsort(lu.perm_c)


def _factorise(A):
    """SuperLU of the SPD matrix ``A`` (CSC): ``(lu, perm)`` with ``lu`` of ``A[perm][:, perm]``.

    The fill-reducing ordering (:func:`_ordering`) is computed once per sparsity pattern, and
    every matrix, the first of its pattern included, is permuted and factorised as it is: a
    factorisation does not depend on what the process solved before (minimum degree's own
    factorisation, reused, rounds differently), so a run gives the same numbers alone and
    after others. A new pattern costs one factorisation more (minimum degree's, for its
    ordering).
    """
    A.sort_indices()
    key = (A.shape[0], A.nnz, hash(A.indptr.tobytes()), hash(A.indices.tobytes()))

    def same(ref):
        return np.array_equal(ref[0], A.indptr) and np.array_equal(ref[1], A.indices)

    perm = _ORDERING.get(key, same)
    if perm is None:
        perm = _ORDERING.put(key, (A.indptr.copy(), A.indices.copy()), _ordering(A))
    return spla.splu(A[perm][:, perm].tocsc(), permc_spec="NATURAL", **_SPLU_OPTS), perm


BLOCK_KINDS = ("projected", "gauss-newton")
PRECOND_KINDS = ("lu", "amg", "jacobi", "none")


def build_preconditioner(kind: str, energy, x: torch.Tensor, params, dofs, shift_rel: float = 1e-8,
                         blocks=None, lowrank=None, block_kind: str = "projected"):
    """Preconditioner ``M ~ H^-1`` at ``x`` as a callable on free-DOF vectors (n_free,).

    ``shift_rel`` adds ``shift_rel * mean(diag A)`` to the diagonal so that rigid-body
    modes of a free cell do not make ``A`` singular. ``blocks`` / ``lowrank`` may be passed
    when already computed (exact, unprojected blocks from :func:`element_blocks`).

    ``block_kind``: "projected" (exact element blocks, each projected onto the PSD cone) or
    "gauss-newton" (the closed-form Gauss-Newton blocks of the vertex model's triangle terms,
    PSD by construction, so no eigendecomposition; other groups stay projected exact blocks,
    taken from the passed ``blocks`` where given). Gauss-Newton blocks need fewer products on a held tissue
    and more on a free cell (docs/solver.md, "Design choices").
    """
    if kind == "none":
        return _Identity()
    if kind not in PRECOND_KINDS:
        raise ValueError(f"preconditioner must be one of {PRECOND_KINDS}, got {kind!r}")
    if block_kind not in BLOCK_KINDS:
        raise ValueError(f"block_kind must be one of {BLOCK_KINDS}, got {block_kind!r}")
    if block_kind == "gauss-newton":
        blocks = element_blocks(energy, x, params, gauss_newton=True, exact=blocks)
    elif blocks is None:
        blocks = element_blocks(energy, x, params)
    lowrank = energy.low_rank(x, params) if lowrank is None else lowrank
    blocks = [(b[0], b[1] if getattr(b, "psd", False) else
               project_psd(b[1], translation_invariant=getattr(b, "translation_invariant", False))) for b in blocks]
    if kind in ("lu", "amg"):  # low-rank parts with an element-local (PSD) substitute: too many rows for Woodbury
        blocks += [b for lr in lowrank if lr.substitute is not None for b in lr.substitute]
        lowrank = [lr for lr in lowrank if lr.substitute is None]
    n = dofs.n_free
    if kind == "jacobi" and not isinstance(dofs, DofMap):
        A, B = _assemble(blocks, dofs)
        d = A.diagonal()
        G = _lowrank_matrix(lowrank, B, dofs.n_nodes)
        if G is not None:   # diag(G^T W G)
            w = np.concatenate([lr.weights.detach().cpu().numpy() for lr in lowrank])
            d = d + np.asarray(G.multiply(G).T @ w).ravel()
        d = d + shift_rel * d.mean() + 1e-300
        return _Jacobi(torch.as_tensor(1.0 / d, dtype=x.dtype, device=x.device))
    if kind == "jacobi":
        diag = torch.zeros(3 * dofs.n_nodes, dtype=x.dtype, device=x.device)
        for dof, H in blocks:
            diag.index_add_(0, dof.reshape(-1), torch.diagonal(H, dim1=-2, dim2=-1).reshape(-1))
        for lr in lowrank:
            # sum_c w_c g_c,i^2 (COO entries of one (cell, dof) may repeat: sum them first)
            rows, cols, gsum = lr.coalesced(3 * dofs.n_nodes)
            diag.index_add_(0, cols, lr.weights[rows] * gsum**2)
        d = diag[dofs.free]
        d = d + shift_rel * d.mean() + torch.finfo(x.dtype).tiny
        return _Jacobi(1.0 / d)
    A, B = _assemble(blocks, dofs)
    A = (A + sp.identity(n, format="csc") * (shift_rel * max(float(A.diagonal().mean()), 1e-300))).tocsc()
    G = _lowrank_matrix(lowrank, B, dofs.n_nodes)
    w = np.concatenate([lr.weights.detach().cpu().numpy() for lr in lowrank]) if lowrank else None
    solid, rows = (None, None)
    if kind == "amg":
        from .amg import solid_dofs
        solid, rows = solid_dofs(blocks, B, dofs.n_nodes)
        if G is not None:   # a DOF in a low-rank row (a cell volume) stays with the direct block and its Woodbury
            solid &= np.diff(G.tocsc().indptr) == 0
    if solid is None or not solid.any():   # "lu", or no elastic solid: the sparse LU of everything
        return _direct(A, G, w, x)
    from .amg import BlockGaussSeidel, ElasticAMG
    S, Gi = np.nonzero(~solid)[0], np.nonzero(solid)[0]
    amg = ElasticAMG(A[Gi][:, Gi], rows[Gi], x)
    direct = None
    if len(S):
        direct = _direct(A[S][:, S].tocsc(), None if G is None else G[:, S], w, x).solve
    return BlockGaussSeidel(A, solid, direct, amg, x.dtype, x.device, lowrank=None if G is None else (G, w))


def _lowrank_matrix(lowrank, B, n_nodes):
    """``G`` (C, n_free) CSR: the rows ``g_c`` of the low-rank parts in the reduced DOFs (None: none)."""
    if not lowrank:
        return None
    Gs = [sp.coo_matrix((lr.vals.cpu().numpy(), (lr.rows.cpu().numpy(), lr.dofs.cpu().numpy())),
                        shape=(lr.n_rows, 3 * n_nodes)).tocsr() @ B for lr in lowrank]
    return sp.vstack(Gs).tocsr()


def _direct(A, G, w, x):
    """:class:`_SparseLU` of ``A + G^T diag(w) G`` (``A`` SPD, CSC; ``G`` (C, n) or None):
    sparse LU of ``A`` and the rank-``C`` part through Woodbury."""
    lu, perm = _factorise(A)
    if G is None or G.shape[0] == 0:
        return _SparseLU(lu, None, None, None, x.device, x.dtype, perm)
    solve = _SparseLU(lu, None, None, None, x.device, x.dtype, perm)._solve
    Z = solve(np.asarray(G.T.todense()))  # (n, C)
    S = np.diag(1.0 / w) + G @ Z
    return _SparseLU(lu, Z, np.linalg.inv(S), G, x.device, x.dtype, perm)
