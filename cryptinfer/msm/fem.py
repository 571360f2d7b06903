"""1D linear finite elements for axisymmetric MSM: geometry, assembly, loads, stress recovery.

Physics (docs/msm.md; note Supplementary 2, eqs. (6)-(12)).  On nodes
``0 = r_0 < r_1 < ... < r_{M-1} = R_out`` with linear hat functions ``N_I`` and Lamé moduli
``lam_e``, ``mu_e`` constant on each element ``e = [r_e, r_{e+1}]`` (``C_e = 2 mu_e + lam_e``):

    K_IJ = int C N_I' N_J' r dr + int C/r N_I N_J dr + int lam (N_I N_J' + N_I' N_J) dr
    F_I  = int T_r N_I r dr,   with T_r interpolated linearly from its nodal values,
    K u = -F  on the free nodes 1..M-2,  u_0 = 0 (symmetry: u is odd in r), u_{M-1} = U.

Per element (length ``h``, mid radius ``m``) the first integral is exact,
``C m / h [[1, -1], [-1, 1]]``; the third is exact, ``lam [[-1, 0], [0, 1]]`` (it telescopes to
jump terms ``lam_{e-1} - lam_e`` at nodes); the second is computed by Gauss-Legendre
quadrature, whose points never sit at ``r = 0`` (on the first element the only entries used,
``N_1^2/r`` and ``N_0 N_1/r``, are polynomials, so they are exact; the divergent ``N_0^2/r``
belongs to the constrained row and is never used).  ``F`` uses the exact element matrix
``int N_I N_J r dr``.  ``K`` is symmetric positive definite and tridiagonal.

Stresses (eqs. (6), (7); tension, mN/m): ``sigma_rr = C u' + lam u/r``,
``sigma_tt = C u/r + lam u'``, evaluated at element midpoints (second-order accurate there)
and recovered at nodes to second order: linear interpolation between neighbouring
midpoints; at a material jump between two elements, the mean of the two one-sided linear
extrapolations (``sigma_rr`` is continuous there, ``sigma_tt`` jumps: the nodal value is the
mean of its one-sided limits, the midpoint values are unambiguous); at ``R_out`` a one-sided
extrapolation; at ``r = 0`` an even fit ``s0 + c r^2`` (``u`` odd implies both stresses even)
and ``sigma_rr(0) = sigma_tt(0)`` (isotropy at the axis), set to the mean of the two fits.

Layout: every tensor here is node-first, ``(M, *batch)`` for nodal and ``(M-1, *batch)`` for
element fields, so that the tridiagonal solver reads contiguous rows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .tridiag import TridiagFactor, tridiag_solve_rows

__all__ = ["Geometry", "geometry", "assemble", "load_vector", "element_stresses",
           "material_jumps", "recover_nodal", "stress_operator", "solve_rows"]


@dataclass(frozen=True)
class Geometry:
    """Material-independent element integrals on a radial grid (node-first, shape (M-1, 1)).

    ``h``, ``m``: element length and mid radius (um). ``q_ll, q_lr, q_rr``: quadrature of
    ``int N_a N_b / r dr`` (dimensionless). ``w_ll, w_lr, w_rr``: exact ``int N_a N_b r dr``
    (um^2). ``r``: nodes (M,) (um). Interpolation weights for the nodal recovery are derived
    in :func:`recover_nodal`.
    """

    r: torch.Tensor
    h: torch.Tensor
    m: torch.Tensor
    q_ll: torch.Tensor
    q_lr: torch.Tensor
    q_rr: torch.Tensor
    w_ll: torch.Tensor
    w_lr: torch.Tensor
    w_rr: torch.Tensor
    n_gauss: int


def check_grid(r: torch.Tensor) -> None:
    """Raise ValueError unless ``r`` is a 1D strictly increasing grid starting at 0, M >= 3."""
    if r.ndim != 1 or r.shape[0] < 3:
        raise ValueError(f"r: expected a 1D radial grid with at least 3 nodes, got shape "
                         f"{tuple(r.shape)}")
    if not bool(torch.isfinite(r).all()):
        raise ValueError("r: contains NaN or inf")
    if float(r[0]) != 0.0:
        raise ValueError(f"r: the grid must start at r = 0 (the axis), got r[0] = {float(r[0])}")
    dr = r[1:] - r[:-1]
    if not bool((dr > 0).all()):
        i = int(torch.nonzero(dr <= 0)[0]) + 1
        raise ValueError(f"r: must be strictly increasing; r[{i}] = {float(r[i])} <= "
                         f"r[{i - 1}] = {float(r[i - 1])}")


def geometry(r: torch.Tensor, n_gauss: int = 2) -> Geometry:
    """Element integrals for the grid ``r`` (M,) in um; dtype/device follow ``r``."""
    check_grid(r)
    if not (1 <= int(n_gauss) <= 8):
        raise ValueError(f"n_gauss: expected an integer in 1..8, got {n_gauss}")
    xi, wg = np.polynomial.legendre.leggauss(int(n_gauss))
    xi = torch.as_tensor(0.5 * (xi + 1.0), dtype=r.dtype, device=r.device)  # on (0, 1)
    wg = torch.as_tensor(0.5 * wg, dtype=r.dtype, device=r.device)
    a = r[:-1, None]
    h = (r[1:] - r[:-1])[:, None]
    rg = a + h * xi  # (M-1, G), never 0 (xi > 0)
    nl, nr = 1.0 - xi, xi
    hw = h * wg
    q_ll = (hw * nl * nl / rg).sum(1, keepdim=True)
    q_lr = (hw * nl * nr / rg).sum(1, keepdim=True)
    q_rr = (hw * nr * nr / rg).sum(1, keepdim=True)
    w_ll = h * (a / 3.0 + h / 12.0)
    w_lr = h * (a / 6.0 + h / 12.0)
    w_rr = h * (a / 3.0 + h / 4.0)
    return Geometry(r=r, h=h, m=a + 0.5 * h, q_ll=q_ll, q_lr=q_lr, q_rr=q_rr,
                    w_ll=w_ll, w_lr=w_lr, w_rr=w_rr, n_gauss=int(n_gauss))


def assemble(g: Geometry, lam: torch.Tensor, mu: torch.Tensor):
    """Reduced stiffness on the free nodes 1..M-2.

    Parameters
    ----------
    g : Geometry
    lam, mu : Tensor, shape (M-1, *mb)
        Lamé moduli per element (2D moduli, mN/m; only their ratios matter when U = 0).

    Returns
    -------
    diag : (M-2, *mb), off : (M-3, *mb), k_bc : (*mb)
        ``K_ff`` as diagonal/off-diagonal and the coupling ``K_{M-2, M-1}`` to the far node.
    """
    shp = (g.h.shape[0],) + (1,) * (lam.ndim - 1)
    h, m = g.h.reshape(shp), g.m.reshape(shp)
    c = 2.0 * mu + lam
    s = m / h
    k_ll = c * (s + g.q_ll.reshape(shp)) - lam
    k_rr = c * (s + g.q_rr.reshape(shp)) + lam
    k_lr = c * (g.q_lr.reshape(shp) - s)
    diag = k_rr[:-1] + k_ll[1:]
    off = k_lr[1:-1]
    return diag, off, k_lr[-1]


def load_vector(g: Geometry, t_rows: torch.Tensor) -> torch.Tensor:
    """``F_I = int T_r N_I r dr`` on free nodes: (M, *batch) kPa -> (M-2, *batch) mN/m * um."""
    shp = (g.h.shape[0],) + (1,) * (t_rows.ndim - 1)
    w_ll, w_lr, w_rr = (w.reshape(shp) for w in (g.w_ll, g.w_lr, g.w_rr))
    return (w_rr[:-1] + w_ll[1:]) * t_rows[1:-1] + w_lr[:-1] * t_rows[:-2] \
        + w_lr[1:] * t_rows[2:]


def element_stresses(g: Geometry, u_rows: torch.Tensor, lam: torch.Tensor, mu: torch.Tensor):
    """Midpoint stresses (eqs. (6), (7)): ``u`` (M, *batch) um -> two (M-1, *batch) in mN/m."""
    shp = (g.h.shape[0],) + (1,) * (u_rows.ndim - 1)
    du = (u_rows[1:] - u_rows[:-1]) / g.h.reshape(shp)
    uor = (u_rows[1:] + u_rows[:-1]) / (2.0 * g.m.reshape(shp))
    c = 2.0 * mu + lam
    return c * du + lam * uor, c * uor + lam * du


@torch.no_grad()
def material_jumps(lam: torch.Tensor, mu: torch.Tensor, rtol: float) -> torch.Tensor:
    """Boolean (M-2, *mb): interior node ``i`` separates elements whose ``lam`` or
    ``2 mu + lam`` differ by more than ``rtol`` relative to the smaller one."""
    c = 2.0 * mu + lam

    def rel(x):
        a, b = x[:-1], x[1:]
        return (a - b).abs() > rtol * torch.minimum(a.abs(), b.abs())

    return rel(c) | rel(lam)


def recover_nodal(g: Geometry, s_mid: torch.Tensor, jumps: torch.Tensor | None) -> torch.Tensor:
    """Second-order nodal values from midpoint values: (M-1, *batch) -> (M, *batch).

    ``jumps`` (M-2, *mb) bool marks interior nodes at a material jump (see module doc);
    ``None`` means no jumps. Node 0 uses an even fit (``s(r) = s0 + c r^2``).
    """
    ne = s_mid.shape[0]
    shp = (ne,) + (1,) * (s_mid.ndim - 1)
    r = g.r
    m = g.m.reshape(shp)
    ri = r[1:-1].reshape((ne - 1,) + shp[1:])
    w = (ri - m[:-1]) / (m[1:] - m[:-1])
    interior = s_mid[:-1] + w * (s_mid[1:] - s_mid[:-1])
    m0, m1 = m[0], m[1]
    first = (m1 * m1 * s_mid[0] - m0 * m0 * s_mid[1]) / (m1 * m1 - m0 * m0)
    a_last = (r[-1] - m[-1]) / (m[-1] - m[-2])
    last = s_mid[-1] + a_last * (s_mid[-1] - s_mid[-2])
    if jumps is not None and ne >= 2:
        jumps = jumps.reshape(jumps.shape + (1,) * (s_mid.ndim - jumps.ndim))
        # one-sided limits at interior nodes i = 1..M-2 (index k = i-1)
        left = s_mid[:-1].clone()          # fallback: constant from element i-1
        right = s_mid[1:].clone()          # fallback: constant from element i
        if ne >= 3:
            a_l = (ri[1:] - m[1:-1]) / (m[1:-1] - m[:-2])      # nodes 2..M-2
            ext_l = s_mid[1:-1] + a_l * (s_mid[1:-1] - s_mid[:-2])
            left[1:] = torch.where(jumps[:-1], left[1:], ext_l)
            b_r = (m[1:-1] - ri[:-1]) / (m[2:] - m[1:-1])      # nodes 1..M-3
            ext_r = s_mid[1:-1] + b_r * (s_mid[1:-1] - s_mid[2:])
            right[:-1] = torch.where(jumps[1:], right[:-1], ext_r)
        interior = torch.where(jumps, 0.5 * (left + right), interior)
        first = torch.where(jumps[0], s_mid[0], first)
        last = torch.where(jumps[-1], s_mid[-1], last)
    return torch.cat((first.unsqueeze(0), interior, last.unsqueeze(0)), 0)


def stress_operator(g: Geometry, lam: torch.Tensor, mu: torch.Tensor,
                    jumps: torch.Tensor | None) -> dict:
    """Linear maps from nodal ``u`` to midpoint and nodal stresses (material-dependent).

    Midpoint: ``s_e = a_e u_{e+1} + b_e u_e`` (eqs. (6), (7) with ``u' = (u_{e+1}-u_e)/h``,
    ``u/r = (u_e + u_{e+1})/(2 m)``). Nodal: the recovery of :func:`recover_nodal` (plus the
    axis isotropy) composed with the midpoint map is a 5-point stencil
    ``s_i = sum_{k=-2..2} c_k[i] u_{i+k}`` (offsets +-2 only next to material jumps); its
    coefficients are found by applying the recovery to 5 periodic probe fields. All arrays
    are small, (M, *mb); differentiable w.r.t. ``lam``, ``mu``.

    Returns
    -------
    dict with ``rr_a, rr_b, tt_a, tt_b`` (M-1, *mb) and ``rr_st, tt_st`` (5, M, *mb).
    """
    shp = (g.h.shape[0],) + (1,) * (lam.ndim - 1)
    ih = 1.0 / g.h.reshape(shp)
    i2m = 0.5 / g.m.reshape(shp)
    c = 2.0 * mu + lam
    op = {"rr_a": c * ih + lam * i2m, "rr_b": lam * i2m - c * ih,
          "tt_a": c * i2m + lam * ih, "tt_b": c * i2m - lam * ih}
    M = g.r.shape[0]
    node = torch.arange(M, device=g.r.device)
    probes = (node[:, None] % 5 == torch.arange(5, device=g.r.device)).to(g.r.dtype)
    probes = probes.reshape((M,) + (1,) * (lam.ndim - 1) + (5,))  # (M, 1.., 5)
    ext = lambda t: t.unsqueeze(-1)  # noqa: E731  (M-1, *mb, 1)
    nod = {}
    for key in ("rr", "tt"):
        s_mid = ext(op[key + "_a"]) * probes[1:] + ext(op[key + "_b"]) * probes[:-1]
        nod[key] = recover_nodal(g, s_mid, jumps)
    axis = 0.5 * (nod["rr"][0] + nod["tt"][0])
    for key in ("rr", "tt"):
        n = torch.cat((axis.unsqueeze(0), nod[key][1:]), 0)  # (M, *mb, 5)
        cols = []
        for k in range(-2, 3):
            j = (node + k) % 5
            idx = j.reshape((M,) + (1,) * (n.ndim - 1)).expand(n.shape[:-1] + (1,))
            ck = torch.gather(n, -1, idx).squeeze(-1)
            valid = ((node + k >= 0) & (node + k < M)).to(ck.dtype)
            cols.append(ck * valid.reshape((M,) + (1,) * (ck.ndim - 1)))
        op[key + "_st"] = torch.stack(cols)
    return op


def _apply_stencil(st: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """``sum_k st[k] * u[i+k]`` with ``up`` = ``u`` padded by 2 zero rows on each side.

    Offsets -1, 0, +1 are applied to all rows; offsets +-2 (end nodes, nodes next to a
    material jump) only to the few rows where their coefficient is nonzero.
    """
    M = st.shape[1]
    out = torch.addcmul(st[2] * up[2:M + 2], st[1], up[1:M + 1])
    out = torch.addcmul(out, st[3], up[3:M + 3])
    with torch.no_grad():
        wide = ((st[0] != 0) | (st[4] != 0)).reshape(M, -1).any(1)
        rows = torch.nonzero(wide)[:, 0]
    extra = st[0][rows] * up[rows] + st[4][rows] * up[rows + 4]
    return out.index_add_(0, rows, extra)


def solve_rows(g: Geometry, t_rows: torch.Tensor, lam: torch.Tensor, mu: torch.Tensor,
               U: torch.Tensor, jumps: torch.Tensor | None,
               factor: TridiagFactor | None = None):
    """Solve MSM node-first; returns ``u`` (M, *b) um and nodal/midpoint stresses (mN/m).

    Parameters
    ----------
    t_rows : (M, *batch) radial traction T_r in kPa (exerted by the cells on the substrate,
        positive along +e_r, eq. (8)).
    lam, mu : (M-1, *mb) element moduli.
    U : tensor broadcastable to ``batch`` (um), ``u(R_out) = U``.
    jumps : (M-2, *mb) bool or None, from :func:`material_jumps`.
    factor : optional cached factorisation of the reduced stiffness.

    Returns
    -------
    dict with ``u`` (M, *b), ``sigma_rr``, ``sigma_tt`` (M, *b), ``sigma_rr_mid``,
    ``sigma_tt_mid`` (M-1, *b), before any ``sigma_0`` shift.

    Notes
    -----
    Written for memory traffic (the batch is large): the load, the stresses and their
    recovery are fused multiply-adds with precomputed (M, *mb) coefficients, about 25 passes
    over the (M, B) arrays in total besides the solve.
    """
    diag, off, k_bc = assemble(g, lam, mu)
    shp = (g.h.shape[0],) + (1,) * (t_rows.ndim - 1)
    w_ll, w_lr, w_rr = (w.reshape(shp) for w in (g.w_ll, g.w_lr, g.w_rr))
    rhs = (-(w_rr[:-1] + w_ll[1:])) * t_rows[1:-1]          # rhs = -F
    rhs = torch.addcmul(rhs, -w_lr[:-1], t_rows[:-2])
    rhs = torch.addcmul(rhs, -w_lr[1:], t_rows[2:])
    if U.ndim > 0 or bool(U != 0) or U.requires_grad:
        rhs = torch.cat((rhs[:-1], (rhs[-1] - k_bc * U).unsqueeze(0)), 0)
    u_free = tridiag_solve_rows(diag, off, rhs, factor)
    z = torch.zeros((3,) + tuple(u_free.shape[1:]), dtype=u_free.dtype, device=u_free.device)
    last = (torch.zeros_like(u_free[0]) + U).unsqueeze(0)
    up = torch.cat((z, u_free, last, z[:2]), 0)             # u padded by 2 zero rows each side
    u = up[2:-2]
    op = stress_operator(g, lam, mu, jumps)
    srr_m = torch.addcmul(op["rr_b"] * u[:-1], op["rr_a"], u[1:])
    stt_m = torch.addcmul(op["tt_b"] * u[:-1], op["tt_a"], u[1:])
    srr = _apply_stencil(op["rr_st"], up)
    stt = _apply_stencil(op["tt_st"], up)
    return {"u": u, "sigma_rr": srr, "sigma_tt": stt,
            "sigma_rr_mid": srr_m, "sigma_tt_mid": stt_m}
