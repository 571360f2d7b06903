"""Second-order correction of stiff penalties in Newton-CG's line search.

A stiff penalty ``kappa/2 phi(x)^2`` (the cell volumes, ``phi = V - V0``, with ``kappa`` four
orders above the tensions) makes the quadratic model of a Newton step wrong at small
steps: the model sees ``phi`` change linearly along the step, the energy sees its curvature
as well, ``phi(z + t p) = phi(z) + t phi'(z) p + O(t^2 |p|^2)``, and that second-order
change is charged at the full stiffness ``kappa``. Steps that the model calls good then
raise the energy, the line search cuts them and Newton's quadratic convergence is lost
(without the correction, 4.4x the Newton steps on the default crypt at refinement 1 and 6x
on a cell relaxing to its Young's-law cap; docs/solver.md). This is the Maratos effect of constrained optimisation, and its
standard remedy (Nocedal & Wright, *Numerical Optimization*, 2nd ed., §15.3 and §18.3) is
a second-order correction: after the trial step, a minimum-norm displacement ``d`` along
the penalty gradients restores the functions to their linear prediction,

    G^T d = phi(z) + t G^T p - phi(z + t p),    d = G (G^T G)^{-1} r,

with ``G`` (n_free, C) the gradients of the functions in the solver's coordinates at ``z``.
Surface Evolver projects onto its volume constraints after each move in the same way.
The energy and its minimiser are unchanged: the correction only picks the trial point.

Only :class:`~cryptinfer.energy.base.LowRank` parts that carry their function values
(``values``) and have no element substitute are corrected, and a correction larger than the
step itself (max norm) is not used. ``G^T G`` is a sparse (C, C) matrix (cells that share a
face couple); it is solved by conjugate gradients to 1e-2 with a Jacobi preconditioner (its
diagonal over the free coordinates of a :class:`~cryptinfer.solver.dofs.DofMap`; over all
coordinates for a slaved basis, whose ``B^T`` mixes them), in torch on the energy's device.
"""
from __future__ import annotations

import torch

__all__ = ["StiffCorrection"]


class _Part:
    """One low-rank part: ``phi0`` (C,), the COO gradient (rows, dofs, vals) and its size."""

    __slots__ = ("phi0", "rows", "dofs", "vals", "n", "diag", "active")

    def __init__(self, lr, n_full, free_mask=None):
        self.phi0 = lr.values.detach()
        self.n = int(lr.n_rows)
        # coalesce (cell, dof) duplicates once: the entries of a cell's gradient cancel in sums
        self.rows, self.dofs, vals = lr.coalesced(n_full)
        vals = self.vals = vals.detach()
        # the diagonal of G^T G over the coordinates that move (exact for a DofMap, the
        # full-coordinate one for a slaved basis): CG's Jacobi preconditioner
        w = vals * vals if free_mask is None else torch.where(free_mask[self.dofs], vals * vals, torch.zeros_like(vals))
        d = torch.zeros(self.n, dtype=vals.dtype, device=vals.device).index_add_(0, self.rows, w)
        self.active = d > 0          # a function no free coordinate moves is not corrected
        self.diag = d.clamp_min(torch.finfo(d.dtype).tiny)

    def G(self, y, n_full):
        """(3N,) ``G y`` for ``y`` (C,)."""
        out = torch.zeros(n_full, dtype=y.dtype, device=y.device)
        return out.index_add_(0, self.dofs, self.vals * y[self.rows])

    def Gt(self, w):
        """(C,) ``G^T w`` for a full vector ``w`` (3N,)."""
        out = torch.zeros(self.n, dtype=w.dtype, device=w.device)
        return out.index_add_(0, self.rows, self.vals * w[self.dofs])


class StiffCorrection:
    """The correction of :mod:`.correction` at one Newton point.

    ``obj``: the :class:`~cryptinfer.solver.objective.Objective`; ``z`` (n_free,) the point;
    ``parts``: its energy's low-rank parts at ``x(z)`` that offer ``values``.
    """

    def __init__(self, obj, z: torch.Tensor, parts, rtol: float = 1e-2, maxiter: int = 100):
        self.obj = obj
        self.n_full = 3 * obj.dofs.n_nodes
        free = getattr(obj.dofs, "free", None)   # a DofMap's free coordinates (None: a slaved basis)
        mask = None
        if free is not None:
            mask = torch.zeros(self.n_full, dtype=torch.bool, device=free.device)
            mask[free] = True
        self.parts = [_Part(lr, self.n_full, mask) for lr in parts]
        self.rtol, self.maxiter = rtol, maxiter

    def _values(self, zt):
        x = self.obj.x(zt)
        with torch.no_grad():
            return self.obj.energy.low_rank_values(x, self.obj.params)

    def __call__(self, zt: torch.Tensor, tp: torch.Tensor) -> torch.Tensor:
        """The corrected trial point for the trial ``zt = z + tp`` (both (n_free,))."""
        dofs = self.obj.dofs
        with torch.no_grad():
            dx = dofs.lift(tp)
            d = torch.zeros_like(zt)
            for part, phi in zip(self.parts, self._values(zt)):
                r = torch.where(part.active, part.phi0 + part.Gt(dx) - phi, torch.zeros_like(phi))
                if not torch.isfinite(r).all():
                    return zt
                y = self._solve(part, r)
                d = d + dofs.restrict(part.G(y, self.n_full))
            # a second-order correction is smaller than the step; one that is not (far from
            # where the linear prediction holds) is not used
            if not bool(torch.isfinite(d).all()) or float(d.abs().max()) > float(tp.abs().max()):
                return zt
            return zt + d

    def _solve(self, part, r):
        """``(G_q^T G_q) y = r`` by CG, ``G_q = B^T G``, preconditioned by ``part.diag``."""
        dofs = self.obj.dofs

        def S(v):
            return part.Gt(dofs.lift(dofs.restrict(part.G(v, self.n_full))))

        y = torch.zeros_like(r)
        res = r.clone()
        s = res / part.diag
        d = s.clone()
        rs = torch.dot(res, s)
        tol = self.rtol * torch.linalg.vector_norm(r)
        for _ in range(self.maxiter):
            Sd = S(d)
            dSd = torch.dot(d, Sd)
            if not dSd > 0:
                break
            a = rs / dSd
            y = y + a * d
            res = res - a * Sd
            if torch.linalg.vector_norm(res) <= tol:
                break
            s = res / part.diag
            rs_new = torch.dot(res, s)
            d = s + (rs_new / rs) * d
            rs = rs_new
        return y
