"""Observation operator: from an equilibrium to what a traction microscope reports.

A TFM radial profile is the azimuthal average of a traction field that the measurement has
already smoothed (its resolution is a Gaussian of some width, um), sampled at the data's own
radii. :func:`bin_edges` turns those radii into bins (edges midway between neighbouring
radii), and :func:`observe_normal_traction` filters the model's nodal normal traction at the
measurement's width (:func:`cryptinfer.traction.gaussian_filter_nodes`) and averages the
smoothed field over each bin's annulus. Everything is torch, so the observation is differentiable in the
equilibrium positions and the tissue's energy gradient.

Units and signs: radii in um, tractions in kPa, normal traction positive when the tissue
pushes into the substrate (-z), as everywhere in the package (docs/physics.md).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..mesh import Monolayer
from ..traction import gaussian_filter_nodes, normal_traction

__all__ = ["bin_edges", "observe_normal_traction", "observe_gel_normal_traction", "model_radius"]


def bin_edges(r) -> np.ndarray:
    """(M+1,) radial bin edges (um) around the data radii ``r`` (M,), strictly increasing, M >= 2.

    Inner edges lie midway between neighbouring radii; the first edge is
    ``max(0, r_0 - (r_1 - r_0) / 2)`` and the last ``r_{M-1} + (r_{M-1} - r_{M-2}) / 2``.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.ndim != 1 or r.size < 2 or not np.all(np.diff(r) > 0) or r[0] < 0 or not np.isfinite(r).all():
        raise ValueError(f"data radii must be a finite, non-negative, strictly increasing (M >= 2,) array, got {r!r}")
    mid = 0.5 * (r[1:] + r[:-1])
    return np.concatenate(([max(0.0, r[0] - (r[1] - r[0]) / 2)], mid, [r[-1] + (r[-1] - r[-2]) / 2]))


def model_radius(mono: Monolayer) -> float:
    """Radius (um) of the modelled patch: the largest distance of a cell centre from the axis."""
    return float(np.linalg.norm(mono.cell_centres, axis=1).max())


def _bin_samples(edges: np.ndarray, n_r: int = 4, n_theta: int = 36):
    """Polar sample points of each bin (midpoint rule in r and theta) and their area weights."""
    k = len(edges) - 1
    t = (np.arange(n_r) + 0.5) / n_r
    r = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * t[None, :]       # (K, n_r)
    th = 2 * np.pi * (np.arange(n_theta) + 0.5) / n_theta
    pts = np.stack([r[:, :, None] * np.cos(th), r[:, :, None] * np.sin(th)], -1)  # (K, n_r, n_theta, 2)
    w = np.broadcast_to(r[:, :, None], pts.shape[:3])
    return pts.reshape(k, -1, 2), w.reshape(k, -1)


def observe_normal_traction(grad: torch.Tensor, x: torch.Tensor, mono: Monolayer, r_data, filter_width: float,
                            on_support=None) -> torch.Tensor:
    """The model's normal-traction profile (kPa) at the data radii, as the instrument sees it.

    The nodal normal traction (:func:`cryptinfer.traction.normal_traction`) is smoothed by the
    area-weighted Gaussian of the measurement's resolution, evaluated on polar sample points
    of every data bin (4 radii x 36 angles, midpoint rule) and averaged with area weights
    ``r dr dtheta``: the bin mean of the smoothed field, independent of where mesh nodes sit.

    Parameters
    ----------
    grad : (N, 3) gradient ``dW/dx`` of the tissue energy at equilibrium (nN).
    x : (N, 3) equilibrium positions (um).
    mono : the monolayer (basal nodes, basal triangles).
    r_data : (M,) data radii (um), strictly increasing; bins from :func:`bin_edges`.
    filter_width : Gaussian standard deviation of the measurement's resolution (um), > 0.
    on_support : (N,) bool, nodes also held by another support (the clamped rim): no weight.

    Returns
    -------
    (M,) tensor, dtype/device of ``grad`` (positive = pushing into the substrate),
    differentiable in ``grad`` and ``x``. Bins beyond the patch raise ValueError.
    """
    tr = normal_traction(grad, x, mono, on_support=on_support)
    return bin_average(tr["points"], tr["traction"], tr["weight"], r_data, filter_width, model_radius(mono))


def bin_average(points: torch.Tensor, values: torch.Tensor, weight: torch.Tensor, r_data, filter_width: float,
                patch_radius: float) -> torch.Tensor:
    """(M,) bin means at the data radii of a nodal field smoothed at ``filter_width`` (um).

    points : (K, 2) in-plane node positions (um); values : (K,) the field; weight : (K,)
    area weights (um^2; zero for nodes on a support). The area-weighted Gaussian
    (:func:`cryptinfer.traction.gaussian_filter_nodes`) is evaluated on polar sample points
    of every bin (4 radii x 36 angles, midpoint rule) and averaged with weights ``r dr
    dtheta``. Bins beyond ``patch_radius`` raise ValueError.
    """
    if not (math.isfinite(filter_width) and filter_width > 0):
        raise ValueError(f"filter_width must be positive and finite (um), got {filter_width!r}")
    edges = bin_edges(r_data)
    if edges[-1] > patch_radius:
        raise ValueError(f"the data bins reach r = {edges[-1]:.4g} um, beyond the modelled patch (radius "
                         f"{patch_radius:.4g} um)")
    pts, w = _bin_samples(edges)
    K, S = w.shape
    q = torch.as_tensor(pts.reshape(-1, 2), dtype=values.dtype, device=values.device)
    s = gaussian_filter_nodes(points, values, weight, filter_width, at=q).reshape(K, S)
    wt = torch.as_tensor(w, dtype=values.dtype, device=values.device)
    return (s * wt).sum(1) / wt.sum(1)


def observe_gel_normal_traction(grad_g: torch.Tensor, x: torch.Tensor, coupled, r_data, filter_width: float
                                ) -> torch.Tensor:
    """The normal traction on a gel (kPa) at the data radii, as the instrument sees it.

    The load on interface node ``i`` is ``f_i = grad_g[i]`` (the gel energy's gradient, nN;
    :mod:`cryptinfer.gel.interface`), the normal traction ``t_n = -f_i . n_i / A_i`` with the
    deformed lumped area ``A_i`` and area-weighted normal ``n_i`` out of the gel (positive
    when the tissue pushes into the gel), placed at the node's reference position; nodes of
    the tissue's rim carry no weight. Smoothed and bin-averaged as in
    :func:`bin_average`; differentiable in ``grad_g`` and ``x``.

    grad_g, x : (N, 3) joint vectors (tissue then gel nodes); coupled : the
    :class:`~cryptinfer.gel.TissueOnGel`; r_data : (M,) um. Returns (M,) kPa.
    """
    from ..geometry import triangle_cross
    from ..traction import lumped_areas
    gel, mono = coupled.gel, coupled.mono
    nodes = torch.as_tensor(np.array(gel.top_nodes), dtype=torch.int64, device=x.device)
    tri = torch.as_tensor(np.array(gel.top_tri), dtype=torch.int64, device=x.device)
    c = triangle_cross(x, tri)
    c = c * torch.sign(c[:, 2:3]).detach()
    nsum = torch.zeros_like(x).index_add(0, tri.reshape(-1), c.repeat_interleave(3, 0))[nodes]
    n = nsum / torch.linalg.vector_norm(nsum, dim=-1, keepdim=True)
    A = lumped_areas(x, tri)[nodes]
    tn = -(grad_g[nodes] * n).sum(-1) / A
    X = torch.as_tensor(np.asarray(gel.X)[np.asarray(gel.top_nodes), :2], dtype=x.dtype, device=x.device)
    sup = np.zeros(gel.n_nodes, bool)
    sup[: mono.n_nodes] = mono.boundary
    wgt = torch.where(torch.as_tensor(sup[np.asarray(gel.top_nodes)], device=x.device), torch.zeros_like(A), A)
    return bin_average(X, tn, wgt, r_data, filter_width, model_radius(mono))
