"""The energy terms of the vertex model (docs/physics.md §2-3).

Every term reads its parameters from the ``params`` mapping at call time:

==================  =============================  =====================================
term                parameters                     energy
==================  =============================  =====================================
SurfaceTension      ``gamma`` (F, 2) tension per   ``sum_t Gamma_t A_t``, Gamma_t = sum of
                    (face, owner), nN/um = mN/m;   the owners' tensions of t's face,
                    ``tension_factor`` (T,) opt.   times the factor (a laser cut)
VolumePenalty       ``kappa`` (), ``V0`` (C,),     ``sum_c kappa/2 (V_c - V0_c)^2
                    ``vol_multiplier`` (C,) opt.   + lambda_c (V_c - V0_c)`` (augmented
                                                   Lagrangian when lambda is updated)
LineTension         ``line_tension`` (E,) nN       ``sum_e lambda_e l_e`` on junction edges
MembraneRegulariser ``X_ref`` (N, 3), ``reg_mu``,  2D compressible neo-Hookean membrane per
                    ``reg_lam`` () nN/um           triangle, reference metric from X_ref
==================  =============================  =====================================

Owners absent from a face (``face_cells == -1``) contribute nothing whatever their entry in
``gamma``. Energies are in nN um; x in um.
"""
from __future__ import annotations

import math

import torch

from ..geometry import TriangleGeometry, cell_volumes, edge_lengths, triangle_vectors, volume_gradient_coo
from .base import Elements, EnergyTerm, LowRank
from .local_hessians import area_hessian, membrane_hessian, tetvol_hessian
from .topology import Topology

__all__ = ["SurfaceTension", "VolumePenalty", "LineTension", "MembraneRegulariser",
           "triangle_tensions", "membrane_psi"]


def triangle_tensions(gamma: torch.Tensor, topo: Topology, factor: torch.Tensor | None = None) -> torch.Tensor:
    """(T,) summed tension ``Gamma_t`` of every triangle from per-(face, owner) ``gamma`` (F, 2),
    times the per-triangle ``factor`` (T,) if given (``cryptinfer.cuts``: ablated triangles)."""
    g = gamma[topo.tri_face]
    G = torch.where(topo.tri_cells >= 0, g, torch.zeros_like(g)).sum(-1)
    return G if factor is None else G * factor


def _area_local(xe, G):
    x0, x1, x2 = xe.unbind(-2)
    return G * 0.5 * torch.linalg.vector_norm(torch.linalg.cross(x1 - x0, x2 - x0, dim=-1), dim=-1)


class SurfaceTension(EnergyTerm):
    """Surface tension times area over all triangles (docs/physics.md §2)."""

    hessian_from_elements = True
    shares_geometry = True

    name = "surface_tension"

    def __init__(self, topo: Topology):
        self.topo = topo

    def energy(self, x, params, geo=None):
        geo = TriangleGeometry(x) if geo is None else geo
        G = triangle_tensions(params["gamma"], self.topo, params.get("tension_factor"))
        return (G * geo.areas(self.topo.tri)).sum()

    def elements(self, x, params):
        G = triangle_tensions(params["gamma"], self.topo, params.get("tension_factor"))
        return [Elements(self.topo.tri, _area_local, (G,), translation_invariant=True, hessian=area_hessian)]


def _tetvol_local(xe, W, Wo):
    # sum_k w_k (x0 - o_k) . ((x1 - x0) x (x2 - x0)) / 6, the triangle's tetrahedra against its
    # owners' origins o_k, as (W x0 - Wo) . c / 6 with W = sum_k w_k, Wo = sum_k w_k o_k:
    # (x0 - o) . (x1 - o) x (x2 - o) = (x0 - o) . c (triple products with a repeated vector vanish)
    x0, x1, x2 = xe.unbind(-2)
    c = torch.linalg.cross(x1 - x0, x2 - x0, dim=-1)
    return ((W[..., None] * x0 - Wo) * c).sum(-1) / 6.0


class VolumePenalty(EnergyTerm):
    """Cell-volume penalty ``kappa/2 (V - V0)^2``, plus ``lambda (V - V0)`` when a
    multiplier is given (augmented Lagrangian; the outer loop updates
    ``lambda <- lambda + kappa (V - V0)``). ``kappa`` in nN/um^5, ``lambda`` in nN/um^2 (a pressure).
    """

    hessian_from_elements = True
    shares_geometry = True

    name = "volume"

    def __init__(self, topo: Topology):
        self.topo = topo

    def volumes(self, x, geo=None):
        t = self.topo
        return cell_volumes(x, t.tri, t.tri_cells, t.tri_sign, t.n_cells, geo)

    def _pressure_like(self, x, params):
        dV = self.volumes(x) - params["V0"]
        lam = params.get("vol_multiplier")
        return dV, params["kappa"] * dV + (0.0 if lam is None else lam)

    def energy(self, x, params, geo=None):
        dV = self.volumes(x, geo) - params["V0"]
        e = 0.5 * (params["kappa"] * dV * dV).sum()
        lam = params.get("vol_multiplier")
        if lam is not None:
            e = e + (lam * dV).sum()
        return e

    def elements(self, x, params):
        t = self.topo
        with torch.no_grad():
            _, p = self._pressure_like(x, params)
            C = t.n_cells
            cent = torch.zeros(C + 1, 3, dtype=x.dtype, device=x.device)
            cnt = torch.zeros(C + 1, dtype=x.dtype, device=x.device)
            cells = torch.where(t.tri_cells < 0, C, t.tri_cells)
            xt = x[t.tri].mean(1)
            for k in range(2):
                cent.index_add_(0, cells[:, k], xt)
                cnt.index_add_(0, cells[:, k], torch.ones_like(xt[:, 0]))
            cent = cent / cnt.clamp_min(1)[:, None]
            pp = torch.cat([p, p.new_zeros(1)])
            w = pp[cells] * t.tri_sign.to(x.dtype)                   # (T, 2) per owner
            Wo = (w[:, :, None] * cent[cells]).sum(1)                # (T, 3)
        return [Elements(t.tri, _tetvol_local, (w.sum(1), Wo), hessian=tetvol_hessian)]

    def low_rank(self, x, params):
        t = self.topo
        with torch.no_grad():
            rows, dofs, vals = volume_gradient_coo(x, t.tri, t.tri_cells, t.tri_sign)
            kappa = torch.as_tensor(params["kappa"], dtype=x.dtype, device=x.device)
            w = kappa.expand(t.n_cells) if kappa.ndim == 0 else kappa
            V = self.volumes(x)
        return [LowRank(rows, dofs, vals, w, t.n_cells, values=V)]

    def low_rank_values(self, x, params):
        """The cell volumes (C,), the functions of :meth:`low_rank`'s rows."""
        with torch.no_grad():
            return [self.volumes(x)]


def _length_local(xe, lam):
    x0, x1 = xe.unbind(-2)
    return lam * torch.linalg.vector_norm(x1 - x0, dim=-1)


class LineTension(EnergyTerm):
    """Line tension on apical/basal junction edges: ``sum_e lambda_e l_e`` (nN)."""

    hessian_from_elements = True

    name = "line_tension"

    def __init__(self, topo: Topology):
        self.topo = topo

    def energy(self, x, params):
        return (params["line_tension"] * edge_lengths(x, self.topo.edges)).sum()

    def elements(self, x, params):
        return [Elements(self.topo.edges, _length_local, (params["line_tension"],), translation_invariant=True)]


_functorch_wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor", lambda t: False)


def membrane_reference(D1, D2):
    """Reference metric of membrane triangles from reference edge vectors ``D1, D2`` (..., 3).

    Returns ``(H, detG, A_ref, N_ref)``: ``H`` (..., 3) (um^-2) such that ``tr C = H . (g11,
    g12, g22)`` for the current metric ``g = d^T d`` (``H = (G22, -2 G12, G11) / det G``),
    ``det G`` (...,) (um^4), the reference area ``A_ref`` (...,) (um^2) and the reference
    ``N_ref = D1 x D2`` (..., 3) (um^2).
    """
    G11, G12, G22 = (D1 * D1).sum(-1), (D1 * D2).sum(-1), (D2 * D2).sum(-1)
    N_ref = torch.linalg.cross(D1, D2, dim=-1)
    detG = (N_ref * N_ref).sum(-1)          # = G11 G22 - G12^2, without the cancellation
    H = torch.stack((G22, -2.0 * G12, G11), -1) / detG[..., None]
    return H, detG, 0.5 * torch.sqrt(detG), N_ref


def _membrane_density(d1, d2, c, H, detG, A_ref, mu, lam):
    # A_ref psi with tr C = H . (g11, g12, g22), J^2 = |d1 x d2|^2 / det G
    trC = H[..., 0] * (d1 * d1).sum(-1) + H[..., 1] * (d1 * d2).sum(-1) + H[..., 2] * (d2 * d2).sum(-1)
    lnJ = 0.5 * torch.log((c * c).sum(-1) / detG)
    return A_ref * (0.5 * mu * (trC - 2.0) - mu * lnJ + 0.5 * lam * lnJ * lnJ)


def membrane_psi(d1, d2, D1, D2, mu, lam):
    """Areal strain energy of a 2D compressible neo-Hookean membrane triangle.

    ``d1, d2`` (..., 3) current and ``D1, D2`` reference edge vectors from node 0. With
    ``G = D^T D``, ``g = d^T d``: ``tr C = tr(G^-1 g)``, ``J = sqrt(det g / det G)``,
    ``psi = mu/2 (tr C - 2) - mu ln J + lam/2 (ln J)^2``. Returns ``(A_ref * psi, A_ref)``;
    ``psi = 0`` and ``d psi = 0`` at ``d = D``.
    """
    H, detG, A_ref, _ = membrane_reference(D1, D2)
    c = torch.linalg.cross(d1, d2, dim=-1)
    return _membrane_density(d1, d2, c, H, detG, A_ref, mu, lam), A_ref


def _membrane_local(xe, H, detG, A_ref, mu, lam):
    x0, x1, x2 = xe.unbind(-2)
    d1, d2 = x1 - x0, x2 - x0
    return _membrane_density(d1, d2, torch.linalg.cross(d1, d2, dim=-1), H, detG, A_ref, mu, lam)


class MembraneRegulariser(EnergyTerm):
    """Fictitious surface hyperelastic energy controlling the mesh (docs/physics.md §3).

    The reference is ``params["X_ref"]``, the previous converged configuration; the energy
    and its gradient vanish at ``x = X_ref``, so a fixed point of the proximal iteration
    ``x_{k+1} = argmin W + R(.; x_k)`` is an equilibrium of ``W``. A triangle whose normal
    turns by more than 90 degrees from its reference normal, or degenerates, gives ``+inf``:
    line searches back off instead of inverting the mesh. Moduli ``reg_mu``, ``reg_lam``
    in nN/um (tension units), small compared with the cell tensions.
    """

    hessian_from_elements = True
    shares_geometry = True

    name = "regulariser"

    def __init__(self, topo: Topology):
        self.topo = topo
        self._ref = None   # (X_ref, its version, membrane_reference(...)) of the last X_ref

    def reference(self, X_ref: torch.Tensor):
        """:func:`membrane_reference` of the triangles at ``X_ref`` (N, 3), um.

        The reference changes once per outer step of the proximal loop while the energy is
        evaluated many times, so the last one is kept, matched by object and version
        counter. It is neither kept nor reused for an ``X_ref`` that requires grad (so
        gradients w.r.t. it stay exact), for inference-mode tensors (no version counter) or
        under ``torch.func`` transforms. Writes that bypass the version counter
        (``X_ref.data[...] = ...``, through ``.numpy()``) are not seen: pass a new tensor
        instead (the relaxation does, at every outer step).
        """
        keep = not (X_ref.requires_grad or X_ref.is_inference() or _functorch_wrapped(X_ref))
        m = self._ref
        if keep and m is not None and m[0] is X_ref and m[1] == X_ref._version:
            return m[2]
        X0, X1, X2 = triangle_vectors(X_ref, self.topo.tri)
        ref = membrane_reference(X1 - X0, X2 - X0)
        self._ref = (X_ref, X_ref._version, ref) if keep else None
        return ref

    def energy(self, x, params, geo=None):
        geo = TriangleGeometry(x) if geo is None else geo
        tri = self.topo.tri
        H, detG, A_ref, N_ref = self.reference(params["X_ref"])
        d1, d2 = geo.edges(tri)
        c = geo.cross(tri)
        e = _membrane_density(d1, d2, c, H, detG, A_ref, params["reg_mu"], params["reg_lam"])
        with torch.no_grad():
            ok = ((c * N_ref).sum(-1) > 0) & torch.isfinite(e)
        e = torch.where(ok, e, torch.full_like(e, math.inf))
        return e.sum()

    def elements(self, x, params):
        tri = self.topo.tri
        H, detG, A_ref, _ = self.reference(params["X_ref"])
        mu = torch.as_tensor(params["reg_mu"], dtype=x.dtype, device=x.device).expand(len(tri))
        lam = torch.as_tensor(params["reg_lam"], dtype=x.dtype, device=x.device).expand(len(tri))
        return [Elements(tri, _membrane_local, (H, detG, A_ref, mu, lam), translation_invariant=True,
                         hessian=membrane_hessian)]
