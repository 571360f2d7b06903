"""Algebraic multigrid for the elastic solid, alone or as one block of a joint problem.

The gel's sparse LU fills in like a 3D factorisation (its cost per Newton step grows much
faster than the number of tetrahedra, docs/benchmarks.md). Smoothed-aggregation AMG
(``pyamg``, a well-kept library) with the solid's rigid-body modes as its near-null space
costs one V-cycle per application, linear in the size, with CG iterations that stay flat
under refinement.

Which DOFs AMG takes: the *solid interior*, i.e. the reduced DOFs that select one coordinate
of a node that belongs to tetrahedral (4-node) element blocks only. On the punch every free
DOF is of that kind and the preconditioner is one V-cycle. On the tissue bonded to a gel
the tissue's DOFs (its slaved coordinates and the shared basal nodes, which carry the
tissue's triangles) form the other block ``S``, factorised by sparse LU with the cell
volumes through Woodbury as in :mod:`.precond`; the two are combined by a symmetric block
Gauss-Seidel sweep (``S``, then the solid, then ``S``), which keeps the coupling through
the interface and is SPD for SPD blocks.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

__all__ = ["rigid_body_modes", "solid_dofs", "ElasticAMG", "BlockGaussSeidel"]


def rigid_body_modes(x: np.ndarray) -> np.ndarray:
    """(3N, 6) the rigid-body modes of nodes at ``x`` (N, 3), node-major xyz: three
    translations and three infinitesimal rotations about the centroid (not orthonormalised;
    pyamg orthonormalises its candidates per aggregate)."""
    x = np.asarray(x, dtype=np.float64)
    c = x - x.mean(0)
    R = np.zeros((3 * len(x), 6))
    for d in range(3):
        R[d::3, d] = 1.0
    X, Y, Z = c.T
    R[0::3, 3], R[1::3, 3] = -Y, X      # about z
    R[1::3, 4], R[2::3, 4] = -Z, Y      # about x
    R[0::3, 5], R[2::3, 5] = Z, -X      # about y
    return R


def solid_dofs(blocks, B: sp.spmatrix, n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """``(solid, row)``: (n_free,) bool, the reduced DOFs that AMG takes, and (n_free,) int64,
    the full DOF ``3 node + d`` that each single-entry column of ``B`` moves (-1 elsewhere).

    ``blocks``: ``[(dof (E, 3k), H)]`` element blocks; ``B`` (3N, n_free): the reduced basis
    (a selection matrix for plain free DOFs). A reduced DOF is *solid* when its column of
    ``B`` is a single unit entry (it moves one coordinate of one node) and that node belongs
    to 4-node blocks only (tetrahedra, not a triangle or an edge of the tissue)."""
    in_tet = np.zeros(n_nodes, bool)
    other = np.zeros(n_nodes, bool)
    for dof, _ in blocks:
        nodes = (dof[:, 0::3] // 3).cpu().numpy().reshape(-1)
        (in_tet if dof.shape[1] == 12 else other)[nodes] = True
    solid = in_tet & ~other
    Bc = sp.csc_matrix(B)
    nnz = np.diff(Bc.indptr)
    one = nnz == 1
    row = np.full(Bc.shape[1], -1, dtype=np.int64)
    row[one] = Bc.indices[Bc.indptr[:-1][one]]
    val = np.zeros(Bc.shape[1])
    val[one] = Bc.data[Bc.indptr[:-1][one]]
    return one & (val == 1.0) & solid[np.maximum(row, 0) // 3], row


class ElasticAMG:
    """One smoothed-aggregation V-cycle for an SPD block over whole nodes.

    ``A`` (m, m) CSR: the block over the reduced DOFs ``rows`` (m,), the full DOF index
    ``3 node + d`` of each; ``x`` (N, 3) node positions (um). The block is embedded into
    the node-blocked space of its nodes (3 DOFs each, BSR blocks of 3 x 3, which pyamg
    aggregates node by node); held coordinates of those nodes get identity rows of the
    block's mean diagonal, and their entries of the rigid-body modes are zero.
    :meth:`solve` applies it to a float64 numpy vector (m,) on the host.
    """

    #: keyword arguments of ``pyamg.smoothed_aggregation_solver`` (docs/solver.md). The
    #: prolongation smoother's Jacobi weights are local (row-wise Gershgorin) rather than
    #: scaled by a spectral radius, which pyamg estimates from a random start vector: the
    #: hierarchy, and so every iterate, is then the same in every process.
    OPTIONS = dict(max_coarse=100, coarse_solver="splu",
                   smooth=("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}))
    CYCLE = "V"

    def __init__(self, A: sp.spmatrix, rows: np.ndarray, x: torch.Tensor):
        import pyamg
        nodes, local = np.unique(rows // 3, return_inverse=True)
        self.pos = 3 * local + rows % 3                       # position of each DOF in the node-blocked space
        n = 3 * len(nodes)
        P = sp.csr_matrix((np.ones(len(rows)), (self.pos, np.arange(len(rows)))), shape=(n, len(rows)))
        held = np.ones(n, bool)
        held[self.pos] = False
        d = float(A.diagonal().mean())
        Af = (P @ sp.csr_matrix(A) @ P.T + sp.diags(held * d)).tocsr()
        Af.sort_indices()
        R = rigid_body_modes(x.detach().cpu().numpy()[nodes])
        R[held] = 0.0
        self.ml = pyamg.smoothed_aggregation_solver(Af.tobsr(blocksize=(3, 3)), B=R, **self.OPTIONS)
        self.cycle = self.ml.aspreconditioner(cycle=self.CYCLE)
        self.n = n

    def solve(self, r: np.ndarray) -> np.ndarray:
        """(m,) float64 approximate ``A^-1 r`` (one V-cycle)."""
        full = np.zeros(self.n)
        full[self.pos] = r
        return (self.cycle @ full)[self.pos]


class BlockGaussSeidel:
    """``M ~ A^-1`` for ``A = [[A_SS, A_SG], [A_GS, A_GG]]`` over reduced DOFs split into ``S``
    and ``G`` (boolean mask ``solid``): symmetric block Gauss-Seidel,

    ``y_S' = S^-1 r_S``, ``y_G = G^-1 (r_G - A_GS y_S')``, ``y_S = S^-1 (r_S - A_SG y_G)``,

    with ``S^-1`` a direct solve (``direct(r) -> y``, numpy float64) and ``G^-1`` an
    :class:`ElasticAMG` V-cycle. With either block empty it is that block's solve alone.
    ``lowrank = (G, w)``: the matrix is ``A + G^T diag(w) G`` (the cell volumes; ``direct``
    includes their ``S`` part). Applying it: ``(n_free,)`` torch vector in and out, same
    dtype and device.
    """

    kind = "amg"

    def __init__(self, A: sp.spmatrix, solid: np.ndarray, direct, amg: ElasticAMG | None, dtype, device,
                 lowrank=None):
        A = sp.csr_matrix(A)
        self.lowrank = lowrank   # (G (C, n) CSR, w (C,)): the rank-C part of the matrix, or None
        self.S, self.G = np.nonzero(~solid)[0], np.nonzero(solid)[0]
        self.A_SG = A[self.S][:, self.G].tocsr() if len(self.S) and len(self.G) else None
        self.A_GS = self.A_SG.T.tocsr() if self.A_SG is not None else None
        self.direct, self.amg = direct, amg
        self.dtype, self.device = dtype, device
        self.n = A.shape[0]
        self.A = A

    def _apply(self, rn: np.ndarray) -> np.ndarray:
        y = np.empty(self.n)
        if not len(self.S):
            y[:] = self.amg.solve(rn)
        elif not len(self.G):
            y[:] = self.direct(rn)
        else:
            rS, rG = rn[self.S], rn[self.G]
            yS = self.direct(rS)
            yG = self.amg.solve(rG - self.A_GS @ yS)
            y[self.S] = self.direct(rS - self.A_SG @ yG)
            y[self.G] = yG
        return y

    def projected_solve(self, r: torch.Tensor, rtol: float, maxiter: int = 200) -> tuple[torch.Tensor, int]:
        """``(A^-1 r, iterations)``: CG to relative residual ``rtol`` (at most ``maxiter``
        iterations) on this preconditioner's assembled PSD matrix (the PSD-projected or
        Gauss-Newton element blocks, the gel's volumetric substitute, the shift and the
        low-rank part, at the point where it was built), preconditioned by this sweep. A
        descent direction that :func:`~cryptinfer.solver.newton_cg.newton_cg` takes where CG
        on the true Hessian meets negative curvature (one V-cycle alone is a poor step there;
        with the sparse LU, ``-M g`` is this step already)."""
        import scipy.sparse.linalg as spla
        from scipy.sparse.linalg import LinearOperator
        rn = r.detach().cpu().numpy().astype(np.float64)
        A, lr = self.A, self.lowrank
        op = A if lr is None else LinearOperator(A.shape, matvec=lambda v: A @ v + lr[0].T @ (lr[1] * (lr[0] @ v)),
                                                 dtype=np.float64)
        M = LinearOperator(A.shape, matvec=self._apply, dtype=np.float64)
        count = [0]
        y, _ = spla.cg(op, rn, rtol=rtol, maxiter=maxiter, M=M, callback=lambda _: count.__setitem__(0, count[0] + 1))
        return torch.as_tensor(y, dtype=self.dtype, device=self.device), count[0]

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        y = self._apply(r.detach().cpu().numpy().astype(np.float64))
        return torch.as_tensor(y, dtype=self.dtype, device=self.device)
