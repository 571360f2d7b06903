"""Radial grids and per-element Lamé moduli for a crypt inside a softer/stiffer tissue.

A modulus step must sit on a node and the moduli must be given per element: then each
element is homogeneous, ``sigma_rr`` continuity and the ``sigma_tt`` jump at the interface are
captured exactly by the weak form, and the solution converges at second order.  With moduli
given per node (or a step inside an element), the element that straddles the step carries a
mixed modulus, so in a layer one element wide the displacement gradient and both tensions
take a value that belongs to neither material; that layer shrinks with ``h`` but its error
does not, so the maximum tension error near the step does not decrease under refinement.
"""
from __future__ import annotations

import math

import torch

__all__ = ["radial_grid", "element_moduli", "insert_node"]


def radial_grid(r_max: float, n_nodes: int, crypt_radius: float | None = None, *,
                dtype=torch.float64, device=None) -> torch.Tensor:
    """Nodes on ``[0, r_max]`` (um), near-uniform, with a node exactly on ``crypt_radius``.

    Parameters
    ----------
    r_max : float
        Outer radius ``R_out`` (um).
    n_nodes : int
        Number of nodes ``M >= 3``.
    crypt_radius : float, optional
        If given (``0 < crypt_radius < r_max``), the grid is uniform on ``[0, R_c]`` and on
        ``[R_c, r_max]`` with spacings as equal as the node count allows, and
        ``r[k] == crypt_radius`` exactly for one ``k``.

    Returns
    -------
    Tensor (M,)
    """
    n = int(n_nodes)
    if n < 3:
        raise ValueError(f"n_nodes: expected >= 3, got {n_nodes}")
    if not (r_max > 0 and math.isfinite(r_max)):
        raise ValueError(f"r_max: expected a positive finite radius in um, got {r_max}")
    if crypt_radius is None:
        return torch.linspace(0.0, r_max, n, dtype=dtype, device=device)
    if not (0.0 < crypt_radius < r_max):
        raise ValueError(f"crypt_radius: expected 0 < crypt_radius < r_max = {r_max}, got "
                         f"{crypt_radius}")
    n_el = n - 1
    k = min(max(1, round(n_el * crypt_radius / r_max)), n_el - 1)
    inner = torch.linspace(0.0, crypt_radius, k + 1, dtype=dtype, device=device)
    outer = torch.linspace(crypt_radius, r_max, n_el - k + 1, dtype=dtype, device=device)
    return torch.cat((inner, outer[1:]))


def element_moduli(r, mu: float = 1.0, lam_mu_ratio: float = 10.0,
                   crypt_radius: float | None = None, crypt_factor: float = 1.0,
                   lam_crypt_factor: float | None = None, *, rtol: float = 1e-9):
    """Per-element Lamé moduli, optionally stiffer (or softer) inside the crypt.

    Parameters
    ----------
    r : Tensor (M,)
        Radial grid (um), from 0.
    mu : float
        Shear modulus outside the crypt (2D, mN/m; with ``U = 0`` only ratios matter).
    lam_mu_ratio : float
        ``lam = lam_mu_ratio * mu`` outside (default 10, as in the study).
    crypt_radius : float, optional
        Crypt radius (um). Must coincide with a node (within ``rtol * r_max``), else
        ValueError: use :func:`radial_grid` or :func:`insert_node` first.
    crypt_factor : float
        ``mu`` inside the crypt is ``crypt_factor * mu``.
    lam_crypt_factor : float, optional
        ``lam`` inside is ``lam_crypt_factor * lam`` (default: ``crypt_factor``).

    Returns
    -------
    lam, mu : Tensor (M-1,) each, mN/m; element ``e`` spans ``[r_e, r_{e+1}]``.
    """
    r = torch.as_tensor(r)
    n_el = r.shape[0] - 1
    if mu <= 0 or lam_mu_ratio * mu + mu <= 0:
        raise ValueError(f"mu, lam_mu_ratio: need mu > 0 and lam + mu > 0, got mu = {mu}, "
                         f"lam_mu_ratio = {lam_mu_ratio}")
    mu_e = torch.full((n_el,), float(mu), dtype=r.dtype, device=r.device)
    lam_e = mu_e * float(lam_mu_ratio)
    if crypt_radius is not None:
        k = int(torch.argmin((r - crypt_radius).abs()))
        if abs(float(r[k]) - crypt_radius) > rtol * float(r[-1]):
            raise ValueError(
                f"crypt_radius: no node at r = {crypt_radius} um (nearest r[{k}] = "
                f"{float(r[k])}); a modulus step must sit on a node: build the grid with "
                f"radial_grid(..., crypt_radius=) or insert_node(r, ..., crypt_radius)")
        fl = crypt_factor if lam_crypt_factor is None else lam_crypt_factor
        if crypt_factor <= 0 or fl <= 0:
            raise ValueError("crypt_factor, lam_crypt_factor: expected > 0")
        mu_e[:k] *= float(crypt_factor)
        lam_e[:k] *= float(fl)
    return lam_e, mu_e


def insert_node(r, values, r_new: float):
    """Insert a node at ``r_new`` (um) into a grid and linearly interpolate nodal values.

    Parameters
    ----------
    r : Tensor (M,) increasing.
    values : Tensor (..., M) or None
        Nodal fields (e.g. ``T_r`` in kPa, or its standard deviation) to interpolate.
    r_new : float
        Radius to add; if a node is already within ``1e-9 * r_max``, it is moved there.

    Returns
    -------
    r_out : Tensor (M or M+1,), values_out : Tensor (..., M or M+1) or None
    """
    r = torch.as_tensor(r)
    if not (float(r[0]) < r_new < float(r[-1])):
        raise ValueError(f"r_new: expected inside ({float(r[0])}, {float(r[-1])}), got {r_new}")
    k = int(torch.argmin((r - r_new).abs()))
    if abs(float(r[k]) - r_new) <= 1e-9 * float(r[-1]):
        r2 = r.clone()
        r2[k] = r_new
        return r2, values
    j = int(torch.searchsorted(r, torch.tensor(r_new, dtype=r.dtype)))
    r2 = torch.cat((r[:j], torch.tensor([r_new], dtype=r.dtype, device=r.device), r[j:]))
    if values is None:
        return r2, None
    v = torch.as_tensor(values, dtype=r.dtype)
    w = (r_new - float(r[j - 1])) / float(r[j] - r[j - 1])
    vn = v[..., j - 1] * (1 - w) + v[..., j] * w
    return r2, torch.cat((v[..., :j], vn.unsqueeze(-1), v[..., j:]), -1)


def prepare_moduli(lam, mu, n_el: int, dtype, device):
    """Validate ``lam``, ``mu`` and return them node-first, shape (M-1, 1) or (M-1, B).

    Accepts a float, a 0-d tensor, shape (M-1,) (shared by the batch) or (B, M-1) (one row
    per profile). Moduli must be positive and ``lam > -mu`` (so ``2 mu + lam > 0`` and ``K``
    is positive definite).
    """
    out = []
    for name, v in (("lam", lam), ("mu", mu)):
        t = torch.as_tensor(v, dtype=dtype, device=device)
        if t.ndim == 0:
            t = t.expand(n_el)
        if t.shape[-1] != n_el or t.ndim > 2:
            raise ValueError(f"{name}: expected a float, shape (M-1,) = ({n_el},) or "
                             f"(B, {n_el}) (per element), got shape {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}: contains NaN or inf")
        out.append(t)
    lam_t, mu_t = out
    if not bool((mu_t > 0).all()):
        raise ValueError("mu: the shear modulus must be > 0 on every element")
    if not bool((lam_t + mu_t > 0).all()):
        raise ValueError("lam: need lam + mu > 0 on every element (positive definite K)")
    if lam_t.ndim != mu_t.ndim or (lam_t.ndim == 2 and lam_t.shape != mu_t.shape):
        lam_t, mu_t = torch.broadcast_tensors(lam_t, mu_t)
    if lam_t.ndim == 1:
        return lam_t.unsqueeze(1), mu_t.unsqueeze(1)
    return lam_t.transpose(0, 1), mu_t.transpose(0, 1)
