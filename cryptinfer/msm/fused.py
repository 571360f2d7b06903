"""Fused MSM forward/backward for moduli shared by the batch (one custom autograd Function).

For moduli of shape (M-1,) the whole map ``(T_r, U, sigma_0) -> (u, sigma_rr, sigma_tt,
sigma_rr_mid, sigma_tt_mid)`` is linear with small (M, k) coefficient arrays that depend only
on the material and the grid:

* load ``rhs_i = sum_{o=-1..1} A[i, o] T_{i+o}`` (``A = -int N_i N_j r dr``, geometry only);
* reduced stiffness ``K`` (``diag``, ``off``) and the coupling ``k_bc`` of the far node;
* nodal stresses ``s_j = sum_{o=-2..2} st[j, o] u_{j+o}`` (the 5-point stencil of
  :func:`cryptinfer.msm.fem.stress_operator`), midpoint stresses ``s_e = b_e u_e + a_e u_{e+1}``.

:class:`_SharedMSM` evaluates that chain with a few large kernels on node-first (M, B)
storage: the load reads ``T_r`` (B, M) in place through strided windows (no transpose copy),
the solve runs in place in one padded buffer that becomes ``u``, and each stress output is one
batched matmul over overlapping windows of ``u`` (written once, ``sigma_0`` added in the
same kernel where the rule allows).  Its backward is the transpose chain: adjoint stencils,
one adjoint solve with the same factorisation, and the coefficient gradients
``dL/dst[j, o] = sum_b G[j, b] u[j+o, b]``, ``dL/dK_ij = -a_i x_j`` as window matmuls.  The
gradients w.r.t. ``lam``, ``mu`` follow by ordinary autograd through the small coefficient
formulas (:func:`shared_coefficients`), so they use exactly the same expressions as the
general path.

Solve: a precomputed Thomas factorisation (pivots as host floats, two in-place sweeps of
row ``axpy`` over contiguous B-vectors; best when the batch is large) or the cached
cyclic-reduction factorisation (few kernels; best for small batches or long grids).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import fem
from .tridiag import TridiagFactor, _apply_factor_rows, tridiag_factor_rows

__all__ = ["SharedSolver", "shared_solver", "shared_solve", "shared_coefficients",
           "shared_forward", "THOMAS_MIN_BATCH", "THOMAS_MAX_NODES"]

# Thomas sweeps cost two kernel launches per node; use them only where the batch amortises
# that (measured on CPU: faster than cyclic reduction from B ~ 1000 at M = 200).
THOMAS_MIN_BATCH = 1024
THOMAS_MAX_NODES = 4096


@dataclass(frozen=True)
class SharedSolver:
    """Factorisations of one reduced stiffness ``K`` (n = M-2), detached.

    ``cr``: cyclic-reduction factor (always). ``inv``: (n, 1) tensor of ``1/d'_i`` (Thomas
    pivots); ``fwd``, ``bwd``: host floats ``e_{i-1}/d'_i`` and ``e_i/d'_i`` of the forward
    and back substitution (``None`` when Thomas is not set up, e.g. n too large).
    """

    cr: TridiagFactor
    inv: torch.Tensor | None
    fwd: list | None
    bwd: list | None
    inv_last: float = 1.0

    def use_thomas(self, batch: int) -> bool:
        return self.fwd is not None and batch >= THOMAS_MIN_BATCH


@torch.no_grad()
def shared_solver(diag: torch.Tensor, off: torch.Tensor, cr: TridiagFactor | None = None,
                  thomas: bool | None = None) -> SharedSolver:
    """Factorise ``K`` given as ``diag`` (n,) / (n, 1), ``off`` (n-1,) / (n-1, 1)."""
    d = diag.detach().reshape(-1, 1)
    e = off.detach().reshape(-1, 1)
    if cr is None:
        cr = tridiag_factor_rows(d, e)
    n = d.shape[0]
    if thomas is None:
        thomas = n <= THOMAS_MAX_NODES
    if not thomas:
        return SharedSolver(cr, None, None, None)
    dl = d[:, 0].double().tolist()
    el = e[:, 0].double().tolist()
    piv = [0.0] * n
    piv[0] = dl[0]
    for i in range(1, n):
        piv[i] = dl[i] - el[i - 1] * el[i - 1] / piv[i - 1]
    fwd = [0.0] + [el[i - 1] / piv[i] for i in range(1, n)]
    bwd = [el[i] / piv[i] for i in range(n - 1)] + [0.0]
    inv = torch.tensor([1.0 / p for p in piv], dtype=d.dtype, device=d.device).reshape(n, 1)
    return SharedSolver(cr, inv, fwd, bwd, 1.0 / piv[-1])


def _thomas_sweeps(s: SharedSolver, x: torch.Tensor) -> None:
    """In place: ``x`` (n, B) holds ``D'^{-1} rhs`` on entry and ``K^{-1} rhs`` on exit."""
    # row views made once (``unbind``): indexing ``x[i]`` in the loop costs as much
    # dispatch as the row kernel itself at B = 10 000
    rows = x.unbind(0)
    fwd = s.fwd
    for i in range(1, len(rows)):
        rows[i].add_(rows[i - 1], alpha=-fwd[i])
    _back_rows(s, rows)


def _back_rows(s: SharedSolver, rows) -> None:
    bwd = s.bwd
    for i in range(len(rows) - 2, -1, -1):
        rows[i].add_(rows[i + 1], alpha=-bwd[i])


def _load_forward_sweep(s: SharedSolver, A_free: torch.Tensor, T: torch.Tensor,
                        up: torch.Tensor) -> None:
    """Load vector and Thomas forward substitution in one row loop, in place in ``up``.

    ``T`` (B, M) is first copied transposed into rows 4..M+3 of ``up`` (node j at row j+4),
    so that the load of free node i reads the original tractions at rows i+3..i+5 while its
    forward-substituted value is written to row i+2 (node i's slot); no row is read after it
    has been overwritten. On exit rows 3..M hold ``y = L^{-1} D'^{-1} rhs`` (U term excluded).
    """
    M = T.shape[1]
    up[4:M + 4].copy_(T.t())
    # host-float coefficients and native elementwise kernels: a BLAS mv per row would go to
    # the threaded BLAS, whose per-call thread hand-off stalls badly on a loaded machine
    coef = (A_free * s.inv).tolist()                # rhs_i / d'_i on T_{i-1}, T_i, T_{i+1}
    fwd = s.fwd
    rows = up.unbind(0)
    for i in range(1, M - 1):
        c0, c1, c2 = coef[i - 1]
        y = rows[i + 2]
        torch.mul(rows[i + 3], c0, out=y)
        y.add_(rows[i + 4], alpha=c1).add_(rows[i + 5], alpha=c2)
        if i > 1:
            y.add_(rows[i + 1], alpha=-fwd[i - 1])


def _back_sweep(s: SharedSolver, x: torch.Tensor) -> None:
    _back_rows(s, x.unbind(0))


def _adjoint_forward_sweep(s: SharedSolver, gp: torch.Tensor, present, gu, init: bool):
    """Adjoint right-hand side and Thomas forward substitution in one row loop, in place.

    ``gp`` (M+4, B), node m at row m+2, holds on entry the sparse part of ``dL/du`` (the
    argmin correction of the "min" rule, or zeros); ``present`` lists ``(G, coef)`` of the
    stress outputs with a gradient: nodal ``coef`` (M, 5) with ``s_j = sum_o coef[j, o]
    u_{j+o-2}``, midpoint ``coef`` (M-1, 2) with ``s_e = coef[e, 0] u_e + coef[e, 1] u_{e+1}``;
    ``gu`` is the gradient of ``u`` itself (or None). On exit the free rows hold
    ``L^{-1} D'^{-1} dL/du_free``; returns ``dL/du_{M-1}`` (the far node, for ``U``).
    """
    M = gp.shape[0] - 4
    terms = [[] for _ in range(M)]
    for G, coef in present:
        cl = coef.tolist()
        G = G.unbind(0)
        if coef.shape[1] == 5:
            for j, row in enumerate(cl):
                for o, c in enumerate(row):
                    m = j + o - 2
                    if c != 0.0 and 1 <= m < M:
                        terms[m].append((G[j], c))
        else:
            for e, (cb, ca) in enumerate(cl):
                if e >= 1:
                    terms[e].append((G[e], cb))
                terms[e + 1].append((G[e], ca))
    if gu is not None:
        gu_rows = gu.unbind(0)
        for m in range(1, M):
            terms[m].append((gu_rows[m], 1.0))
    g_far = gp[M + 1].clone()
    for row, c in terms[M - 1]:
        g_far.add_(row, alpha=c)
    inv = s.inv[:, 0].tolist()
    fwd = s.fwd
    rows = gp.unbind(0)
    for m in range(1, M - 1):
        y = rows[m + 2]
        iv = inv[m - 1]
        if init:
            y.mul_(iv)
        for row, c in terms[m]:
            y.add_(row, alpha=c * iv)
        if m > 1:
            y.add_(rows[m + 1], alpha=-fwd[m - 1])
    return g_far


def shared_solve(s: SharedSolver, b: torch.Tensor) -> torch.Tensor:
    """``K^{-1} b`` for ``b`` (n, B) (node-first), out of place; no autograd.

    With Thomas pivots the first pass writes ``D'^{-1} b`` into the new buffer (no separate
    copy), then two in-place sweeps; otherwise the cyclic-reduction factor.
    """
    if s.use_thomas(b.shape[1]):
        x = torch.mul(b, s.inv)
        _thomas_sweeps(s, x)
        return x
    return _apply_factor_rows(s.cr, b)


def _solve_inplace(s: SharedSolver, x: torch.Tensor, prescaled: bool) -> None:
    """In place ``x <- K^{-1} x`` for ``x`` (n, B); ``prescaled``: rows already times 1/d'."""
    if s.use_thomas(x.shape[1]):
        if not prescaled:
            x.mul_(s.inv)
        _thomas_sweeps(s, x)
    else:
        x.copy_(_apply_factor_rows(s.cr, x))


def shared_coefficients(g: fem.Geometry, lam_rows: torch.Tensor, mu_rows: torch.Tensor,
                        jumps: torch.Tensor | None) -> dict:
    """Small coefficient arrays of the linear map, differentiable w.r.t. ``lam``, ``mu``.

    ``lam_rows``, ``mu_rows`` (M-1, 1). Returns ``A`` (M, 3) load stencil (no grad),
    ``diag`` (n,), ``off`` (n-1,), ``k_bc`` (), ``rr_st``, ``tt_st`` (M, 5) nodal stencils,
    ``rr_m``, ``tt_m`` (M-1, 2) midpoint coefficients of ``(u_e, u_{e+1})``.
    """
    diag, off, k_bc = fem.assemble(g, lam_rows, mu_rows)
    op = fem.stress_operator(g, lam_rows, mu_rows, jumps)
    w_ll, w_lr, w_rr = (w[:, 0] for w in (g.w_ll, g.w_lr, g.w_rr))
    M = g.r.shape[0]
    A = g.r.new_zeros((M, 3))
    A[1:, 0] = -w_lr
    A[:-1, 2] = -w_lr
    A[1:-1, 1] = -(w_rr[:-1] + w_ll[1:])
    A[0, 1] = -w_ll[0]
    A[-1, 1] = -w_rr[-1]
    return {"A": A, "diag": diag[:, 0], "off": off[:, 0], "k_bc": k_bc.reshape(()),
            "rr_st": op["rr_st"][:, :, 0].t(), "tt_st": op["tt_st"][:, :, 0].t(),
            "rr_m": torch.stack((op["rr_b"][:, 0], op["rr_a"][:, 0]), 1),
            "tt_m": torch.stack((op["tt_b"][:, 0], op["tt_a"][:, 0]), 1)}


def _windows(buf: torch.Tensor, first: int, rows: int, width: int) -> torch.Tensor:
    """Overlapping views ``W[j] = buf[first + j : first + j + width]`` as (rows, width, B)."""
    B = buf.shape[1]
    return buf.as_strided((rows, width, B), (B, B, 1), buf.storage_offset() + first * B)


def _wide_rows(st: torch.Tensor) -> torch.Tensor:
    """Rows of a (M, 5) stencil with a nonzero +-2 coefficient (structural: jumps, ends)."""
    with torch.no_grad():
        return torch.nonzero((st[:, 0] != 0) | (st[:, 4] != 0))[:, 0]


def _stencil_adjoint(gp: torch.Tensor, st: torch.Tensor, G: torch.Tensor,
                     wide: torch.Tensor) -> None:
    """``gp[j + o] += st[j, o] * G[j]`` (gp padded by 2 rows: node j is row j + 2)."""
    m = G.shape[0]
    width = st.shape[1]
    if width == 5:
        for o in (1, 2, 3):
            gp[o:o + m].addcmul_(st[:, o:o + 1], G)
        if wide.numel():
            Gw = G[wide]
            gp.index_add_(0, wide, st[wide, 0:1] * Gw)
            gp.index_add_(0, wide + 4, st[wide, 4:5] * Gw)
    else:  # midpoints: rows e, e+1 of u are rows e+2, e+3 of gp
        gp[2:2 + m].addcmul_(st[:, 0:1], G)
        gp[3:3 + m].addcmul_(st[:, 1:2], G)


class _SharedMSM(torch.autograd.Function):
    """Load, solve and stress recovery in one node; see the module docstring."""

    @staticmethod
    def forward(ctx, T, U, s0_given, A, diag, off, k_bc, rr_st, tt_st, rr_m, tt_m, solver,
                want_mid):
        ctx.set_materialize_grads(False)
        B, M = T.shape
        n = M - 2
        T = T.contiguous()
        A_, rr_st_, tt_st_, rr_m_, tt_m_ = (x.detach() for x in (A, rr_st, tt_st, rr_m, tt_m))
        k = float(k_bc)
        thomas = solver.use_thomas(B)
        up = T.new_empty((M + 4, B))                # u padded by 2 zero rows on each side
        U_nonzero = U.ndim > 0 or bool(U != 0)
        if thomas:
            _load_forward_sweep(solver, A_[1:-1], T, up)
            up[:3].zero_()
            up[M + 2:].zero_()
            if U_nonzero:   # rhs_{M-2} -= k_bc U, after the sweep reached the last row
                up[M].add_(U.expand(B), alpha=-k * solver.inv_last)
            _back_sweep(solver, up[3:M + 1])
        else:
            up[:3].zero_()
            up[M + 2:].zero_()
            Tt = T.t().contiguous()                      # (M, B): one transpose pass
            torch.bmm(A_[1:-1].unsqueeze(1), _windows(Tt, 0, n, 3),
                      out=up[3:M + 1].unsqueeze(1))
            del Tt
            if U_nonzero:
                up[M].add_(U.expand(B), alpha=-k)
            up[3:M + 1].copy_(_apply_factor_rows(solver.cr, up[3:M + 1]))
        up[M + 1].copy_(U.expand(B))
        Wn = _windows(up, 0, M, 5)
        srr = torch.bmm(rr_st_.unsqueeze(1), Wn).squeeze(1)
        if s0_given is None:
            mn, node = srr.min(dim=0)
            s0 = mn.neg_()
        else:
            s0 = s0_given.detach().expand(B).clone()
            node = torch.full((B,), -1, dtype=torch.long, device=T.device)
        srr.add_(s0)
        stt = torch.bmm(tt_st_.unsqueeze(1), Wn).squeeze(1).add_(s0)
        if want_mid:
            Wm = _windows(up, 2, M - 1, 2)
            srr_m = torch.bmm(rr_m_.unsqueeze(1), Wm).squeeze(1).add_(s0)
            stt_m = torch.bmm(tt_m_.unsqueeze(1), Wm).squeeze(1).add_(s0)
        else:
            srr_m = stt_m = T.new_empty((0, B))
        u = up[2:M + 2]
        ctx.mark_non_differentiable(node)
        ctx.up = up
        ctx.solver = solver
        ctx.coefs = (A_, rr_st_, tt_st_, rr_m_, tt_m_, k)
        ctx.U_shape = U.shape
        ctx.rule_min = s0_given is None
        ctx.want_mid = want_mid
        ctx.save_for_backward(u, node)
        return u, srr, stt, srr_m, stt_m, s0, node

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gu, grr, gtt, grrm, gttm, gs0, _gnode):
        u, node = ctx.saved_tensors   # version check: outputs not modified in place
        up = ctx.up
        A_, rr_st, tt_st, rr_m, tt_m, k = ctx.coefs
        solver = ctx.solver
        Mp4, B = up.shape
        M = Mp4 - 4
        n = M - 2
        need = ctx.needs_input_grad
        thomas = solver.use_thomas(B)
        gp = up.new_zeros((M + 4, B))
        if gu is not None and not thomas:
            gp[2:M + 2].add_(gu)
        d_s0 = gs0.clone() if gs0 is not None else up.new_zeros(B)
        Wn = _windows(up, 0, M, 5)
        Wm = _windows(up, 2, M - 1, 2)
        grads_st = {}
        present = []
        for name, G, st, W in (("rr_st", grr, rr_st, Wn), ("tt_st", gtt, tt_st, Wn),
                               ("rr_m", grrm, rr_m, Wm), ("tt_m", gttm, tt_m, Wm)):
            if G is None or G.numel() == 0:
                continue
            present.append((G, st))
            d_s0 += G.sum(0)
            grads_st[name] = torch.bmm(G.unsqueeze(1), W.transpose(1, 2)).squeeze(1)
        if ctx.rule_min:
            # s0 = -srr_raw[node_b, b] = -sum_o rr_st[node_b, o] u[node_b + o - 2, b]
            idx = node.unsqueeze(0) + torch.arange(5, device=node.device).unsqueeze(1)
            gp.scatter_add_(0, idx, -(d_s0 * rr_st[node].t()))
            if need[7]:
                vals = -(up.gather(0, idx) * d_s0)      # (5, B)
                g_rr = grads_st.get("rr_st")
                g_rr = up.new_zeros((M, 5)) if g_rr is None else g_rr
                grads_st["rr_st"] = g_rr.index_add_(0, node, vals.t())
        if thomas:
            # adjoint stencils fused with the scaled forward substitution, row by row
            gU_direct = _adjoint_forward_sweep(solver, gp, present, gu, ctx.rule_min)
            gp[:3].zero_()
            gp[M + 1:].zero_()
            a = gp[3:M + 1]
            _back_sweep(solver, a)
        else:
            for G, st in present:
                _stencil_adjoint(gp, st, G, _wide_rows(st) if st.shape[1] == 5 else None)
            gU_direct = gp[M + 1].clone()
            gp[:3].zero_()
            gp[M + 1:].zero_()
            a = gp[3:M + 1]
            _solve_inplace(solver, a, prescaled=False)   # adjoint solve: K symmetric
        gT = gU = gdiag = goff = gk = None
        if need[0]:
            gT = torch.bmm(A_.unsqueeze(1), _windows(gp, 1, M, 3)).squeeze(1).t()
        U = up[M + 1]
        if need[1]:
            gU = gU_direct.add_(a[-1], alpha=-k)
            if len(ctx.U_shape) == 0 or ctx.U_shape[0] != B:
                gU = gU.sum().reshape(ctx.U_shape)
        if need[4] or need[5]:
            c = torch.bmm(a.unsqueeze(1), _windows(up, 2, n, 3).transpose(1, 2)).squeeze(1)
            gdiag = -c[:, 1]
            goff = -(c[:-1, 2] + c[1:, 0])
        if need[6]:
            gk = -(a[-1] * U).sum()
        gs0_in = d_s0 if (need[2] and not ctx.rule_min) else None
        rr_g = grads_st.get("rr_st") if need[7] else None
        tt_g = grads_st.get("tt_st") if need[8] else None
        rrm_g = grads_st.get("rr_m") if need[9] else None
        ttm_g = grads_st.get("tt_m") if need[10] else None
        return (gT, gU, gs0_in, None, gdiag, goff, gk, rr_g, tt_g, rrm_g, ttm_g, None, None)


def shared_forward(T: torch.Tensor, U: torch.Tensor, s0_given, coefs: dict,
                   solver: SharedSolver, want_mid: bool = True):
    """Run the fused map: ``T`` (B, M); ``U`` () or (B,); ``s0_given`` None ("min") or (B,).

    Returns node-first ``u``, ``sigma_rr``, ``sigma_tt`` (M, B), ``sigma_rr_mid``,
    ``sigma_tt_mid`` (M-1, B) (shape (0, B) if not ``want_mid``), ``sigma_0`` (B,) and the
    argmin node (B,) (-1 for a given ``sigma_0``).
    """
    c = coefs
    return _SharedMSM.apply(T, U, s0_given, c["A"], c["diag"], c["off"], c["k_bc"],
                            c["rr_st"], c["tt_st"], c["rr_m"], c["tt_m"], solver,
                            bool(want_mid))
