"""Substrate reactions, normal tractions, Gaussian filtering and radial profiles.

docs/physics.md §4 and §1. Units: lengths in um, forces in nN, so tractions are nN/um^2 = kPa
(in a dimensionless scene, force / length^2 of that scene).

Sign conventions
----------------
Let ``W(x)`` be the tissue energy and ``grad = dW/dx`` (N, 3) its gradient (nN).

* The *internal force* of the tissue on node ``i`` is ``f_i = -dW/dx_i``.
* On the rigid substrate a basal node is held at ``z = 0`` (free in x, y). At equilibrium
  the free components vanish (``f_i,x = f_i,y = 0``) and the substrate supplies the
  reaction ``R_i = -f_i,z e_z`` on the tissue, so that ``f_i + R_i = 0``.
* By Newton's third law the tissue loads the substrate with ``-R_i = f_i,z e_z``. This is the
  ``force_z`` returned here: **negative when the tissue pushes down** (into the substrate).
* The normal traction is that load per lumped nodal area, positive along ``-z``:
  ``t_n,i = -f_i,z / A_i = (dW/dz_i) / A_i``, **positive when the tissue pushes into the
  substrate**. Example: a uniform pressure ``p`` pushing the basal face down gives
  ``f_i,z = -p A_i`` and ``t_n,i = +p`` at every node.

``A_i`` is the lumped area: one third of the areas of the basal triangles adjacent to node
``i`` (:func:`lumped_areas`), so ``sum_i A_i`` is the basal area exactly.

All functions are pure; tensors in, tensors out, on the device and dtype of the inputs
(numpy inputs are converted, float64 by default).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .geometry import triangle_areas
from .mesh import BASAL, Monolayer

__all__ = ["basal_triangles", "lumped_areas", "basal_reactions", "normal_traction", "force_balance",
           "gaussian_filter_nodes", "radial_profile"]


def _as_tensor(a, like: torch.Tensor | None = None) -> torch.Tensor:
    """Tensor of ``a``; floating point (float64 for non-float input), on ``like``'s device/dtype."""
    t = a if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a))
    if like is not None:
        return t.to(device=like.device, dtype=like.dtype)
    return t if t.is_floating_point() else t.to(torch.float64)


def _check_grad(grad: torch.Tensor, n: int | None = None) -> None:
    if grad.ndim != 2 or grad.shape[1] != 3:
        raise ValueError(f"grad must have shape (N, 3), got {tuple(grad.shape)}")
    if n is not None and grad.shape[0] != n:
        raise ValueError(f"grad has {grad.shape[0]} nodes, the monolayer has {n}")


def _mask(m, n: int, name: str) -> np.ndarray:
    m = np.array(m.detach().cpu() if isinstance(m, torch.Tensor) else m)  # copy: masks may be read-only
    if m.dtype != bool or m.shape != (n,):
        raise ValueError(f"{name} must be a ({n},) bool mask, got dtype {m.dtype} shape {m.shape}")
    return m


def basal_triangles(mono: Monolayer) -> np.ndarray:
    """(T_b, 3) int64 triangles of the basal faces of ``mono`` (wound with normal -z)."""
    return np.asarray(mono.tri)[np.asarray(mono.face_kind)[np.asarray(mono.tri_face)] == BASAL]


def lumped_areas(x: torch.Tensor, tri_basal) -> torch.Tensor:
    """Lumped nodal areas of a (basal) triangulation.

    Parameters
    ----------
    x : (N, 3) node positions (um).
    tri_basal : (T_b, 3) int triangles (e.g. :func:`basal_triangles`).

    Returns
    -------
    (N,) tensor (um^2): ``A_i = sum over triangles t containing i of |t| / 3``; zero for nodes on no triangle.
    ``A.sum()`` equals the total triangle area (to rounding).
    """
    x = _as_tensor(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"x must have shape (N, 3), got {tuple(x.shape)}")
    tri = torch.as_tensor(np.asarray(tri_basal.cpu() if isinstance(tri_basal, torch.Tensor) else tri_basal),
                          dtype=torch.int64, device=x.device)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"tri_basal must have shape (T, 3), got {tuple(tri.shape)}")
    if tri.numel() and (int(tri.min()) < 0 or int(tri.max()) >= x.shape[0]):
        raise ValueError("tri_basal has node indices outside [0, N)")
    a = triangle_areas(x, tri) / 3.0
    out = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
    return out.index_add(0, tri.reshape(-1), a.repeat_interleave(3))


def basal_reactions(grad: torch.Tensor, basal_mask) -> torch.Tensor:
    """z force (nN) that the tissue exerts on the substrate at each basal node.

    Parameters
    ----------
    grad : (N, 3) gradient ``dW/dx`` of the tissue energy at equilibrium (nN).
    basal_mask : (N,) bool, nodes held at ``z = 0`` by the substrate.

    Returns
    -------
    (N_b,) tensor ``f_i,z = -dW/dz_i`` for the basal nodes in increasing node order.
    Negative = the tissue pushes down into the substrate. The reaction of the substrate on
    the tissue is its negative (``+dW/dz_i``); see the module docstring for the derivation.
    """
    grad = _as_tensor(grad)
    _check_grad(grad)
    m = torch.as_tensor(_mask(basal_mask, grad.shape[0], "basal_mask"), device=grad.device)
    return -grad[m, 2]


def normal_traction(grad: torch.Tensor, x: torch.Tensor, mono: Monolayer,
                    filter_width: float | None = None, on_support=None) -> dict:
    """Normal traction on the basal nodes (kPa, positive when the tissue pushes along -z).

    Parameters
    ----------
    grad : (N, 3) gradient ``dW/dx`` at equilibrium (nN).
    x : (N, 3) equilibrium positions (um); areas are measured there.
    mono : the monolayer (``basal`` mask and basal triangles).
    filter_width : if given, also return the Gaussian-filtered traction
        (:func:`gaussian_filter_nodes` with this width, um, area weighted).
    on_support : (N,) bool, basal nodes also held by another support (the fixed outer
        boundary): their reaction includes the clamp's, so they get zero ``weight`` in the
        filter (and should in profiles); their raw traction is kept.

    Returns
    -------
    dict with
        nodes : (N_b,) int64, basal node indices;
        points : (N_b, 2) in-plane positions (um);
        force_z : (N_b,) nN, ``-dW/dz`` (force of the tissue on the substrate, negative down);
        area : (N_b,) um^2, lumped areas;
        traction : (N_b,) kPa, ``-force_z / area`` (positive = pushing into the substrate);
        weight : (N_b,) um^2, ``area`` with zeros on ``on_support`` nodes;
        traction_filtered : (N_b,) kPa, only if ``filter_width`` is given.
    """
    grad = _as_tensor(grad)
    _check_grad(grad, mono.n_nodes)
    x = _as_tensor(x, like=grad)
    if x.shape != grad.shape:
        raise ValueError(f"x must have shape {tuple(grad.shape)}, got {tuple(x.shape)}")
    basal = np.asarray(mono.basal, dtype=bool)
    nodes = torch.as_tensor(np.nonzero(basal)[0], dtype=torch.int64, device=grad.device)
    fz = basal_reactions(grad, basal)
    area = lumped_areas(x, basal_triangles(mono))[nodes]
    if (area <= 0).any():
        raise ValueError("a basal node has zero lumped area (degenerate basal triangulation)")
    wgt = area
    if on_support is not None:
        sup = torch.as_tensor(_mask(on_support, mono.n_nodes, "on_support"), device=grad.device)[nodes]
        wgt = torch.where(sup, torch.zeros_like(area), area)
    out = {"nodes": nodes, "points": x[nodes, :2], "force_z": fz, "area": area, "traction": -fz / area, "weight": wgt}
    if filter_width is not None:
        out["traction_filtered"] = gaussian_filter_nodes(out["points"], out["traction"], wgt, filter_width)
    return out


def force_balance(grad: torch.Tensor, mono: Monolayer, fixed_mask) -> dict:
    """Global force balance between the tissue and its supports.

    Basal nodes that are not fixed carry a z reaction only; ``fixed_mask`` nodes carry all
    three components. With ``f = -grad`` the internal forces (nN):

    * ``basal_total = sum_{basal, not fixed} f_i,z e_z`` (3,)
    * ``fixed_total = sum_{fixed} f_i`` (3,)
    * ``free_total`` (3,): the sum of ``f`` over the remaining (free) DOFs; zero at an
      equilibrium in the full free coordinates.
    * ``total = sum_i f_i`` (3,): zero at any ``x`` for a translation-invariant energy.
    * ``residual = basal_total + fixed_total`` (3,) (``= total - free_total``): the loads on the
      supports; ~0 at equilibrium of a translation-invariant energy (the reactions balance).
    * ``relative = |residual| / scale`` with ``scale = sum_{basal} |f_z| + sum_{fixed} |f_i|``
      (0 if the scale is 0); ``scale`` is returned too.

    Parameters
    ----------
    grad : (N, 3) gradient ``dW/dx`` (nN).
    mono : the monolayer (its ``basal`` mask).
    fixed_mask : (N,) bool, nodes with all coordinates held.
    """
    grad = _as_tensor(grad)
    _check_grad(grad, mono.n_nodes)
    N = grad.shape[0]
    fixed = _mask(fixed_mask, N, "fixed_mask")
    basal = np.asarray(mono.basal, dtype=bool) & ~fixed
    f = -grad
    z3 = torch.zeros(3, dtype=grad.dtype, device=grad.device)
    bm = torch.as_tensor(basal, device=grad.device)
    fm = torch.as_tensor(fixed, device=grad.device)
    basal_total = z3.clone()
    basal_total[2] = f[bm, 2].sum()
    fixed_total = f[fm].sum(0)
    total = f.sum(0)
    residual = basal_total + fixed_total
    free_total = total - residual
    scale = f[bm, 2].abs().sum() + torch.linalg.vector_norm(f[fm], dim=1).sum()
    rel = torch.linalg.vector_norm(residual) / scale if float(scale) > 0 else torch.zeros((), dtype=grad.dtype,
                                                                                             device=grad.device)
    return {"basal_total": basal_total, "fixed_total": fixed_total, "free_total": free_total, "total": total,
            "residual": residual, "scale": scale, "relative": rel}


def _plane_inputs(points, values, weights):
    values = _as_tensor(values)
    points = _as_tensor(points, like=values)
    weights = _as_tensor(weights, like=values)
    if values.ndim != 1:
        raise ValueError(f"values must have shape (P,), got {tuple(values.shape)}")
    P = values.shape[0]
    if points.shape != (P, 2):
        raise ValueError(f"points must have shape ({P}, 2), got {tuple(points.shape)}")
    if weights.shape != (P,):
        raise ValueError(f"weights must have shape ({P},), got {tuple(weights.shape)}")
    if (weights < 0).any():
        raise ValueError("weights must be non-negative")
    return points, values, weights


def gaussian_filter_nodes(points, values, weights, width: float, chunk: int | None = None, at=None) -> torch.Tensor:
    """Area-weighted Gaussian smoothing of a nodal field in the plane.

    ``s_i = sum_j K_ij w_j v_j / sum_j K_ij w_j`` with ``K_ij = exp(-|q_i - p_j|^2 / (2 width^2))``,
    evaluated at the nodes themselves (``q = p``) or at the points ``at``.
    A constant field is preserved exactly; the area-weighted integral ``sum w v`` is
    preserved approximately away from the patch boundary (where the kernel is truncated).

    Parameters
    ----------
    points : (P, 2) positions (um). values : (P,) field (any unit). weights : (P,) lumped
        areas (um^2), >= 0. width : kernel standard deviation (um), > 0.
    chunk : rows per block (default: about 2**22 / P); dense O(P^2) in blocks of
        ``chunk * P`` kernel entries, fine up to ~20k points.
    at : optional (Q, 2) evaluation points (um); default the nodes.

    Returns
    -------
    (P,) smoothed field at the nodes, or (Q,) at ``at``; dtype/device of ``values``.
    """
    points, values, weights = _plane_inputs(points, values, weights)
    q = points if at is None else _as_tensor(at, like=values)
    if q.ndim != 2 or q.shape[1] != 2:
        raise ValueError(f"at must have shape (Q, 2), got {tuple(q.shape)}")
    if not (math.isfinite(width) and width > 0):
        raise ValueError(f"width must be positive and finite, got {width!r}")
    P = values.shape[0]
    if P == 0:
        return values.clone()
    if chunk is None:
        chunk = max(1, (1 << 22) // P)
    inv = 1.0 / (2.0 * float(width) ** 2)
    wv = weights * values
    parts = []
    for s in range(0, q.shape[0], chunk):
        K = torch.exp(-torch.cdist(q[s:s + chunk], points).square() * inv)
        parts.append((K @ wv) / (K @ weights))
    return torch.cat(parts) if parts else values.new_zeros(0)


def radial_profile(points, values, weights, centre=(0.0, 0.0), bins=10, r_max: float | None = None,
                   sectors: int = 6) -> dict:
    """Area-weighted azimuthal average of a nodal field around the crypt axis.

    Parameters
    ----------
    points : (P, 2) positions (um). values : (P,) field. weights : (P,) lumped areas (um^2).
    centre : (2,) position of the crypt axis (um).
    bins : number of equal radial bins on ``[0, r_max]``, or a 1D increasing sequence of
        bin edges (um). Points outside the edges are ignored; the last edge is inclusive.
    r_max : outer radius for an integer ``bins`` (default: the largest radius).
    sectors : number of equal azimuthal sectors (``theta = atan2(y, x)`` from ``-pi``) for the
        axisymmetry check, >= 1.

    Returns
    -------
    dict with
        r_edges : (nbins+1,), r_centres : (nbins,) (um);
        mean : (nbins,) ``sum w v / sum w``; std : (nbins,) area-weighted standard deviation
            ``sqrt(sum w (v - mean)^2 / sum w)``;
        count : (nbins,) int64, points per bin; weight : (nbins,) summed weights (um^2);
        sector_means : (sectors, nbins) per-sector weighted means;
        sector_spread : (nbins,) max minus min of the sector means (NaN-ignoring);
    empty bins (or sectors) give NaN means/stds with count 0.
    """
    points, values, weights = _plane_inputs(points, values, weights)
    dt, dev = values.dtype, values.device
    c = _as_tensor(centre, like=values)
    if c.shape != (2,):
        raise ValueError(f"centre must have shape (2,), got {tuple(c.shape)}")
    if int(sectors) != sectors or sectors < 1:
        raise ValueError(f"sectors must be an integer >= 1, got {sectors!r}")
    sectors = int(sectors)
    d = points - c
    r = torch.linalg.vector_norm(d, dim=1)
    theta = torch.atan2(d[:, 1], d[:, 0])
    if isinstance(bins, (int, np.integer)) and not isinstance(bins, bool):
        if bins < 1:
            raise ValueError(f"bins must be >= 1, got {bins}")
        rm = float(r.max()) if r_max is None and r.numel() else (1.0 if r_max is None else float(r_max))
        if not (math.isfinite(rm) and rm > 0):
            raise ValueError(f"r_max must be positive and finite, got {rm!r}")
        edges = torch.linspace(0.0, rm, int(bins) + 1, dtype=dt, device=dev)
    else:
        edges = _as_tensor(bins, like=values).reshape(-1)
        if edges.ndim != 1 or edges.numel() < 2 or not bool((edges[1:] > edges[:-1]).all()):
            raise ValueError("bin edges must be a 1D strictly increasing sequence of >= 2 values")
    nb = edges.numel() - 1
    # bin index in [0, nb); points on the last edge go to the last bin
    idx = torch.bucketize(r, edges, right=True) - 1
    idx = torch.where(r == edges[-1], torch.full_like(idx, nb - 1), idx)
    keep = (idx >= 0) & (idx < nb) & torch.isfinite(values)
    sec = torch.floor((theta + math.pi) / (2 * math.pi) * sectors).to(torch.int64).clamp_(0, sectors - 1)
    i, v, w, s = idx[keep], values[keep], weights[keep], sec[keep]

    def wsum(index, data, n):
        return torch.zeros(n, dtype=dt, device=dev).index_add(0, index, data)

    W = wsum(i, w, nb)
    count = torch.zeros(nb, dtype=torch.int64, device=dev).index_add(0, i, torch.ones_like(i))
    nan = torch.tensor(float("nan"), dtype=dt, device=dev)
    mean = torch.where(W > 0, wsum(i, w * v, nb) / W, nan)
    dev2 = (v - mean[i]).square()
    std = torch.where(W > 0, torch.sqrt(wsum(i, w * dev2, nb) / W), nan)
    flat = s * nb + i
    SW = wsum(flat, w, sectors * nb)
    sector_means = torch.where(SW > 0, wsum(flat, w * v, sectors * nb) / SW, nan).reshape(sectors, nb)
    finite = torch.isfinite(sector_means)
    hi = torch.where(finite, sector_means, torch.full_like(sector_means, -math.inf)).max(0).values
    lo = torch.where(finite, sector_means, torch.full_like(sector_means, math.inf)).min(0).values
    spread = torch.where(finite.any(0), hi - lo, nan)
    return {"r_edges": edges, "r_centres": 0.5 * (edges[1:] + edges[:-1]), "mean": mean, "std": std,
            "count": count, "weight": W, "sector_means": sector_means, "sector_spread": spread}
