"""Uncertainty of MSM tensions: exact linear propagation of traction errors.

Propagation.  For fixed moduli the map ``T_r -> (sigma_rr, sigma_tt)`` with a given ``sigma_0``
is affine, ``sigma = G T_r + g U + sigma_0``; with independent nodal traction errors of
standard deviation ``s_j`` the covariance is ``G S G^T`` with ``S = diag(s^2)``, and the
reported standard deviation is ``sqrt(diag(G S G^T))``.

With the rule ``sigma_0 = -min sigma_rr`` the map is only piecewise affine (the argmin node
``k`` can change with the noise).  :func:`propagate_sd` then treats the argmin node as fixed,
``sigma_i - sigma_rr,k = (G_i - G_{rr,k}) T_r``, which is exact as long as the noise does not
move the minimum to another node (for a well-separated minimum) and gives zero standard
deviation of ``sigma_rr`` at ``k`` by construction.  When the minimum is shallow, prefer the
bootstrap band or Monte Carlo.

The bootstrap over profiles is :func:`cryptinfer.msm.bootstrap.bootstrap_band`.
"""
from __future__ import annotations

import torch

from . import fem
from .moduli import prepare_moduli

__all__ = ["propagate_sd", "linear_operator"]


def linear_operator(r, lam, mu, *, n_gauss: int = 2, jump_rtol: float = 0.25,
                    cols=None):
    """Columns of ``G``: nodal tension response to unit nodal tractions (U = 0, sigma_0 = 0).

    Parameters
    ----------
    r : Tensor (M,) um.   lam, mu : float or (M-1,) mN/m (shared moduli only).
    cols : sequence of int, optional
        Which input nodes (columns); default all ``M``.

    Returns
    -------
    G_rr, G_tt : Tensor (M, len(cols)), mN/m per kPa.
    """
    r = torch.as_tensor(r)
    lam_rows, mu_rows = prepare_moduli(lam, mu, r.shape[0] - 1, r.dtype, r.device)
    if lam_rows.shape[1] != 1:
        raise ValueError("lam/mu: linear_operator needs moduli shared by the batch, shape (M-1,)")
    return _columns(fem.geometry(r, n_gauss), lam_rows, mu_rows, jump_rtol,
                    torch.arange(r.shape[0], device=r.device) if cols is None
                    else torch.as_tensor(cols, device=r.device))


def _columns(g, lam_rows, mu_rows, jump_rtol, cols):
    M = g.r.shape[0]
    t = torch.zeros((M, cols.shape[0]), dtype=g.r.dtype, device=g.r.device)
    t[cols, torch.arange(cols.shape[0], device=g.r.device)] = 1.0
    jumps = fem.material_jumps(lam_rows, mu_rows, jump_rtol)
    jumps = jumps if bool(jumps.any()) else None
    zero = torch.zeros((), dtype=g.r.dtype, device=g.r.device)
    out = fem.solve_rows(g, t, lam_rows, mu_rows, zero, jumps)
    return out["sigma_rr"], out["sigma_tt"]


def propagate_sd(r, T_sd, lam, mu, sigma_0_node=None, *, n_gauss: int = 2,
                 jump_rtol: float = 0.25, max_block: int = 4_000_000,
                 _node_first_moduli: bool = False):
    """Exact standard deviation of the MSM tensions from per-node traction SDs.

    Parameters
    ----------
    r : Tensor (M,)
        Radial grid, um.
    T_sd : Tensor (M,) or (B, M)
        Standard deviation of ``T_r`` at each node (kPa), errors independent between nodes.
    lam, mu : float or Tensor (M-1,) or (B, M-1)
        Element moduli (mN/m), as in :func:`~cryptinfer.msm.msm_solve`.
    sigma_0_node : Tensor (B,) or int, optional
        Argmin node of the "min" rule, held fixed (see module doc); ``None`` or ``-1`` means
        ``sigma_0`` is a given constant (no contribution).
    max_block : int
        Largest number of entries of ``G`` held at once (columns are processed in blocks, so
        memory is ``O(M * block)`` and time ``O(B * M^2)``).

    Returns
    -------
    sd_rr, sd_tt : Tensor, shape of ``T_sd``
        Standard deviation of the nodal ``sigma_rr`` and ``sigma_tt`` (mN/m).
    """
    sd = torch.as_tensor(T_sd)
    if not sd.dtype.is_floating_point:
        sd = sd.to(torch.float64)
    dtype, device = sd.dtype, sd.device
    r = torch.as_tensor(r, dtype=dtype, device=device)
    M = r.shape[0]
    squeeze = sd.ndim == 1
    sd2 = sd.reshape(1, M) if squeeze else sd
    if sd2.ndim != 2 or sd2.shape[1] != M:
        raise ValueError(f"T_sd: expected shape (M,) or (B, M) with M = {M}, got "
                         f"{tuple(sd.shape)}")
    if not bool(torch.isfinite(sd2).all()) or bool((sd2 < 0).any()):
        raise ValueError("T_sd: standard deviations must be finite and >= 0")
    B = sd2.shape[0]
    if _node_first_moduli:
        lam_rows, mu_rows = lam, mu
    else:
        lam_rows, mu_rows = prepare_moduli(lam, mu, M - 1, dtype, device)
    if sigma_0_node is None:
        k = torch.full((B,), -1, dtype=torch.long, device=device)
    else:
        k = torch.as_tensor(sigma_0_node, device=device).reshape(-1).long().expand(B)
    g = fem.geometry(r, n_gauss)
    s = sd2 * sd2
    var_rr = torch.zeros_like(sd2)
    var_tt = torch.zeros_like(sd2)
    block = max(1, min(M, max_block // M))
    fixed = k >= 0
    kk = k.clamp(min=0)
    profiles = [None] if lam_rows.shape[1] == 1 else list(range(B))
    with torch.no_grad():
        for p in profiles:
            lr = lam_rows if p is None else lam_rows[:, p:p + 1]
            mr = mu_rows if p is None else mu_rows[:, p:p + 1]
            rows = slice(None) if p is None else slice(p, p + 1)
            for j0 in range(0, M, block):
                cols = torch.arange(j0, min(M, j0 + block), device=device)
                grr, gtt = _columns(g, lr, mr, jump_rtol, cols)  # (M, c)
                sc = s[rows, j0:j0 + cols.shape[0]]               # (b, c)
                gk = grr[kk[rows]] * fixed[rows, None]            # (b, c): row k of G_rr
                t3 = (gk * gk * sc).sum(1, keepdim=True)
                gks = gk * sc
                var_rr[rows] += sc @ (grr * grr).T - 2.0 * gks @ grr.T + t3
                var_tt[rows] += sc @ (gtt * gtt).T - 2.0 * gks @ gtt.T + t3
    sd_rr = var_rr.clamp(min=0).sqrt()
    sd_tt = var_tt.clamp(min=0).sqrt()
    return (sd_rr[0], sd_tt[0]) if squeeze else (sd_rr, sd_tt)
