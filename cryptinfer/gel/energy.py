"""Compressible neo-Hookean energy of linear tetrahedra (docs/physics.md §5).

Per unit reference volume

    psi(F) = mu/2 (tr C - 3) - mu ln J + lam/2 (ln J)^2,    C = F^T F,  J = det F,

with ``lam = E nu / ((1 + nu)(1 - 2 nu))`` and ``mu = E / (2 (1 + nu))`` (the source study's
``mu = E/(1+nu)`` is a typo, docs/physics.md §5). Units: E, lam, mu in kPa = nN/um^2, lengths in
um, energies in nN um. An inverted or degenerate tetrahedron (``J <= 0``) has energy
``+inf`` (``ln|J|`` would let a solver "converge" on an inverted mesh); nothing is NaN.

Volumetric formulation (``volumetric=``):

* ``"element"``: the energy above on every tetrahedron (standard linear tetrahedra). They
  lock as ``nu -> 1/2``: with six tetrahedra per node the constraint ``J = 1`` is imposed
  about twice per displacement DOF.
* ``"nodal"`` (default): the ``mu`` part on every tetrahedron and the ``lam`` part on the
  node patches, ``sum_a V_a lam/2 (ln J_a)^2`` with ``V_a = sum_{e ni a} V_e / 4`` and
  ``J_a = v_a / V_a`` (``v_a`` the same sum of current volumes): the average nodal
  pressure tetrahedron of Bonet & Burton (Commun. Numer. Meth. Engng 14, 437-449, 1998), a
  mixed displacement-pressure method with a continuous linear pressure eliminated by a
  lumped projection, one volume constraint per node. Under homogeneous deformation it is
  the same energy as ``"element"``; its small-strain limit is linear elasticity with the
  same ``lam, mu``. The measured locking errors of both are in docs/benchmarks.md.

The Hessian of the nodal term is ``U''(J_a)/V_a g_a g_a^T + U'(J_a) Hess v_a`` with
``g_a = grad v_a``: the second part is element-local (a weighted tetrahedron volume), the
first is reported as a rank-one-per-node part for the element-by-element HVP; the
preconditioner gets an element-local substitute for it (:meth:`NeoHookean.low_rank`).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..energy.base import Elements, EnergyTerm, LowRank, element_dofs
from .tet_hessians import nh_full_hessian, nh_shear_wvol_hessian

__all__ = ["NeoHookean", "NodalForces", "det3", "strain_measures", "lame", "neo_hookean_psi", "tet_volumes", "tet_step_limit"]


def lame(E: float, nu: float) -> tuple[float, float]:
    """Lamé moduli ``(lam, mu)`` (units of ``E``) from Young's modulus and Poisson's ratio."""
    if not (math.isfinite(E) and E > 0):
        raise ValueError(f"Young's modulus E must be positive, got {E!r}")
    if not (math.isfinite(nu) and -1.0 < nu < 0.5):
        raise ValueError(f"Poisson's ratio nu must lie in (-1, 0.5), got {nu!r}")
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def det3(F: torch.Tensor) -> torch.Tensor:
    """(...,) determinant of (..., 3, 3) matrices as the triple product of their columns
    (twice differentiable under ``vmap``; ``torch.linalg.det``'s double backward is not)."""
    c0, c1, c2 = F.unbind(-1)
    return (c0 * torch.linalg.cross(c1, c2, dim=-1)).sum(-1)


def neo_hookean_psi(F: torch.Tensor, lam, mu) -> torch.Tensor:
    """(...,) ``psi(F)`` per unit reference volume of deformation gradients ``F`` (..., 3, 3);
    ``+inf`` where ``det F <= 0``."""
    J = det3(F)
    ok = J > 0
    lnJ = torch.log(torch.where(ok, J, torch.ones_like(J)))
    psi = 0.5 * mu * ((F * F).sum((-1, -2)) - 3.0) - mu * lnJ + 0.5 * lam * lnJ * lnJ
    return torch.where(ok, psi, torch.full_like(psi, math.inf))


def _edges(x, tets):
    x0, x1, x2, x3 = (x[tets[:, k]] for k in range(4))
    return torch.stack([x1 - x0, x2 - x0, x3 - x0], dim=-1)  # (K, 3, 3) columns = edges


def tet_volumes(x: torch.Tensor, tets: torch.Tensor) -> torch.Tensor:
    """(K,) signed volumes of tetrahedra ``tets`` (K, 4) at positions ``x`` (N, 3)."""
    return det3(_edges(x, tets)) / 6.0


def tet_step_limit(x: torch.Tensor, dx: torch.Tensor, tets: torch.Tensor) -> float:
    """Largest ``t`` in (0, inf] with ``det(D + s dD) > 0`` for all ``s < t`` and every tet.

    ``D`` and ``dD`` are the edge matrices of ``x`` and ``dx`` (N, 3). ``det(D + t dD) = 0``
    iff ``-1/t`` is an eigenvalue of ``D^-1 dD``, so a tet's first inversion along the ray is
    ``t = -1 / lambda`` for the most negative real eigenvalue ``lambda``.

    Only the tets that can invert first pay for an eigenvalue problem. With
    ``det(D + t dD) = c0 + c1 t + c2 t^2 + c3 t^3`` (triple products of the edge columns,
    ``c0 > 0`` for a positive tet), a tet with ``c1, c2, c3 >= 0`` never inverts, and no tet
    inverts before ``L = min(c0 / 3|c1|, (c0 / 3|c2|)^(1/2), (c0 / 3|c3|)^(1/3))``, where
    each term of the polynomial is below ``c0 / 3``. The tets of smallest ``L`` give a first
    bound ``U`` on the answer; every tet with ``L < U`` is then solved, which is the same
    result as solving them all.
    """
    with torch.no_grad():
        D, dD = _edges(x, tets), _edges(dx, tets)
        a, b, c = D.unbind(-1)
        p, q, r = dD.unbind(-1)
        bc, qc, br, qr = (torch.linalg.cross(*uv, dim=-1) for uv in ((b, c), (q, c), (b, r), (q, r)))
        c0 = (a * bc).sum(-1)
        c1 = (p * bc).sum(-1) + (a * qc).sum(-1) + (a * br).sum(-1)
        c2 = (p * qc).sum(-1) + (p * br).sum(-1) + (a * qr).sum(-1)
        c3 = (p * qr).sum(-1)
        inf = torch.full_like(c0, math.inf)

        def bound(ck, k):
            return torch.where(ck != 0, (c0 / (3.0 * ck.abs())) ** (1.0 / k), inf)

        # a margin for the coefficients' round-off (float32 too)
        L = torch.minimum(torch.minimum(bound(c1, 1), bound(c2, 2)), bound(c3, 3)) * \
            (1.0 - max(1e-9, 64 * torch.finfo(c0.dtype).eps))
        # a tet already flat or inverted (c0 <= 0) is always solved
        L = torch.where(c0 > 0, L, torch.zeros_like(L))
        can = (c1 < 0) | (c2 < 0) | (c3 < 0) | (c0 <= 0)
        L = torch.where(can, L, inf)

        def first(sel):
            if not len(sel):
                return math.inf
            lam = torch.linalg.eigvals(torch.linalg.solve(D[sel], dD[sel]))
            real = lam.imag.abs() <= 1e-9 * lam.abs().clamp_min(1e-300)
            neg = real & (lam.real < 0)
            return float((-1.0 / lam.real[neg]).min()) if bool(neg.any()) else math.inf

        cand = torch.nonzero(can).reshape(-1)
        if not len(cand):
            return math.inf
        seed = cand[torch.argsort(L[cand])[:32]]
        U = first(seed)
        rest = cand[L[cand] < U]
        return min(U, first(rest[~torch.isin(rest, seed)]))


def strain_measures(H: torch.Tensor):
    """``(tr C - 3, J - 1)`` of displacement gradients ``H = F - I`` (..., 3, 3), computed
    without cancellation: ``tr C - 3 = 2 tr H + |H|^2`` and
    ``J - 1 = tr H + ((tr H)^2 - tr(H H)) / 2 + det H``. At small strain ``eps`` the usual
    ``tr(F^T F) - 3`` loses ``log10(1/eps)`` digits to round-off (in float32 most of them)."""
    trH = torch.diagonal(H, dim1=-2, dim2=-1).sum(-1)
    I1m3 = 2.0 * trH + (H * H).sum((-1, -2))
    Jm1 = trH + 0.5 * (trH * trH - (H * H.transpose(-1, -2)).sum((-1, -2))) + det3(H)
    return I1m3, Jm1


def _H_local(xe, Xe, Dinv):
    u0, u1, u2, u3 = (xe - Xe).unbind(-2)
    return torch.stack([u1 - u0, u2 - u0, u3 - u0], dim=-1) @ Dinv


def _nh_dev_local(xe, Xe, Dinv, V, mu):
    # mu part of psi on one tetrahedron, mu/2 (tr C - 3) - mu ln J, times the reference volume
    I1m3, Jm1 = strain_measures(_H_local(xe, Xe, Dinv))
    return V * (0.5 * mu * I1m3 - mu * torch.log1p(Jm1))


def _nh_full_local(xe, Xe, Dinv, V, lam, mu):
    I1m3, Jm1 = strain_measures(_H_local(xe, Xe, Dinv))
    lnJ = torch.log1p(Jm1)
    return V * (0.5 * mu * I1m3 - mu * lnJ + 0.5 * lam * lnJ * lnJ)


def _wvol_local(xe, w):
    x0, x1, x2, x3 = xe.unbind(-2)
    return w * det3(torch.stack([x1 - x0, x2 - x0, x3 - x0], dim=-1)) / 6.0


def _nh_dev_wvol_local(xe, Xe, Dinv, V, mu, w):
    # the nodal formulation's element: the shear part plus the weighted current volume
    return _nh_dev_local(xe, Xe, Dinv, V, mu) + _wvol_local(xe, w)


class NeoHookean(EnergyTerm):
    """Neo-Hookean gel on tetrahedra ``tets`` (K, 4) with reference positions ``X_ref``.

    Parameters (read from ``params`` at call time, so they can carry gradients)
    ----------
    ``gel_lam``, ``gel_mu`` : 0-d or (K,) Lamé moduli (kPa).

    ``volumetric`` : ``"nodal"`` (default, locking-free) or ``"element"``; see the module
    docstring. ``X_ref`` (N, 3) in um; the reference volumes and inverse edge matrices are
    precomputed (the reference must be non-degenerate).
    """

    hessian_from_elements = True

    name = "gel"

    def __init__(self, tets, X_ref, volumetric: str = "nodal", device=None, dtype=torch.float64):
        if volumetric not in ("nodal", "element"):
            raise ValueError(f"volumetric must be 'nodal' or 'element', got {volumetric!r}")
        self.volumetric = volumetric
        self.tets = torch.tensor(np.asarray(tets), dtype=torch.int64, device=device)
        X = torch.tensor(np.asarray(X_ref), dtype=dtype, device=device)
        Dm = _edges(X, self.tets)
        V = det3(Dm) / 6.0
        if not bool((V > 0).all()):
            raise ValueError("the gel's reference tetrahedra must have positive volume")
        self.X, self.V, self.Dinv = X, V, torch.linalg.inv(Dm)
        nodes, inv = torch.unique(self.tets.reshape(-1), return_inverse=True)
        self.nodes = nodes  # (Ng,) joint indices of gel nodes
        self._slot = inv.reshape(-1, 4)  # (K, 4) position of each corner in ``nodes``
        self.Va = torch.zeros(len(nodes), dtype=dtype, device=device).index_add_(
            0, self._slot.reshape(-1), (V / 4).repeat_interleave(4))
        self.n_a = torch.bincount(self._slot.reshape(-1), minlength=len(nodes)).to(dtype)  # tets per node

    # -- pieces ----------------------------------------------------------------------------
    def displacement_gradients(self, x: torch.Tensor) -> torch.Tensor:
        """(K, 3, 3) ``H = F - I`` of every tetrahedron at ``x`` (N, 3), from ``x - X_ref``."""
        return _edges(x - self.X, self.tets) @ self.Dinv

    def deformation_gradients(self, x: torch.Tensor) -> torch.Tensor:
        """(K, 3, 3) deformation gradient ``F`` of every tetrahedron at ``x`` (N, 3)."""
        return torch.eye(3, dtype=x.dtype, device=x.device) + self.displacement_gradients(x)

    def _jm1(self, x):
        """(K,) ``J_e - 1`` and (Ng,) ``J_a - 1`` of the tets and node patches."""
        _, Jm1 = strain_measures(self.displacement_gradients(x))
        dva = torch.zeros_like(self.Va).index_add(0, self._slot.reshape(-1), (self.V * Jm1 / 4).repeat_interleave(4))
        return Jm1, dva / self.Va

    def nodal_jacobians(self, x: torch.Tensor) -> torch.Tensor:
        """(Ng,) ``J_a = v_a / V_a`` of the node patches (nodes in :attr:`nodes` order)."""
        return 1.0 + self._jm1(x)[1]

    def energy(self, x, params):
        lam, mu = params["gel_lam"], params["gel_mu"]
        I1m3, Jm1 = strain_measures(self.displacement_gradients(x))
        ok = Jm1 > -1.0
        lnJ = torch.log1p(torch.where(ok, Jm1, torch.zeros_like(Jm1)))
        if self.volumetric == "element":
            psi = 0.5 * mu * I1m3 - mu * lnJ + 0.5 * lam * lnJ * lnJ
            return (self.V * torch.where(ok, psi, torch.full_like(psi, math.inf))).sum()
        dev = torch.where(ok, 0.5 * mu * I1m3 - mu * lnJ, torch.full_like(lnJ, math.inf))
        Jm1a = torch.zeros_like(self.Va).index_add(0, self._slot.reshape(-1), (self.V * Jm1 / 4).repeat_interleave(4)) / self.Va
        oka = Jm1a > -1.0
        lnJa = torch.log1p(torch.where(oka, Jm1a, torch.zeros_like(Jm1a)))
        vol = torch.where(oka, 0.5 * self._nodal(lam) * lnJa * lnJa, torch.full_like(lnJa, math.inf))
        return (self.V * dev).sum() + (self.Va * vol).sum()

    def _nodal(self, a):
        """Per-node value of a 0-d or (K,) per-tet modulus (volume-weighted patch mean)."""
        a = torch.as_tensor(a, dtype=self.V.dtype, device=self.V.device)
        if a.ndim == 0:
            return a
        s = torch.zeros_like(self.Va).index_add(0, self._slot.reshape(-1), (a * self.V / 4).repeat_interleave(4))
        return s / self.Va

    def _per_tet(self, a):
        a = torch.as_tensor(a, dtype=self.V.dtype, device=self.V.device)
        return a.expand(len(self.V)) if a.ndim == 0 else a

    def step_limit(self, x, dx, params) -> float:
        """First ``t`` along ``x + t dx`` at which a tetrahedron inverts (:func:`tet_step_limit`)."""
        return tet_step_limit(x, dx, self.tets)

    def elements(self, x, params):
        lam, mu = self._per_tet(params["gel_lam"]), self._per_tet(params["gel_mu"])
        if self.volumetric == "element":
            return [Elements(self.tets, _nh_full_local, (self.X[self.tets], self.Dinv, self.V, lam, mu),
                             translation_invariant=True, hessian=nh_full_hessian)]
        with torch.no_grad():
            Jm1a = self._jm1(x)[1]  # J_a - 1 without cancellation
            Ja = 1.0 + Jm1a
            lam_a = self._nodal(lam).expand_as(Ja)
            dU = lam_a * torch.log1p(Jm1a) / Ja  # U'(J_a), U = lam/2 (ln J)^2
            w = dU[self._slot].sum(1) / 4.0  # weight of each tet volume in sum_a U'(J_a) v_a
        return [Elements(self.tets, _nh_dev_wvol_local, (self.X[self.tets], self.Dinv, self.V, mu, w),
                         translation_invariant=True, hessian=nh_shear_wvol_hessian)]

    def _nodal_curvature(self, x, params):
        with torch.no_grad():
            Ja = self.nodal_jacobians(x)
            lam_a = self._nodal(self._per_tet(params["gel_lam"])).expand_as(Ja)
            return lam_a * (1.0 - torch.log(Ja)) / (Ja * Ja) / self.Va  # U''(J_a) / V_a

    def low_rank(self, x, params):
        """The nodal part ``sum_a (U''_a / V_a) g_a g_a^T`` (one row per gel node), with an
        element-local substitute for preconditioners (a Woodbury update over every gel node
        would be dense): ``sum_e w_e g_e g_e^T``, ``g_e = grad v_e`` and
        ``w_e = sum_{a in e} (U''_a / V_a) n_a / 16`` (``n_a`` tets at node ``a``), which
        equals the nodal part on smooth volume changes (``g_e . v`` uniform over a patch) and
        is stiffer on the oscillating ones (the modes that lock)."""
        if self.volumetric == "element":
            return []
        with torch.no_grad():
            c = self._nodal_curvature(x, params)
            g = self._volume_gradients(x)  # (K, 4, 3)
            K = len(self.tets)
            dof = element_dofs(self.tets)  # (K, 12), the same object at every call
            rows = self._slot[:, :, None].expand(K, 4, 12).reshape(-1)  # node patch a of each corner
            dofs = dof[:, None, :].expand(K, 4, 12).reshape(-1)
            vals = (g.reshape(K, 1, 12) / 4.0).expand(K, 4, 12).reshape(-1)
            w_e = ((c * self.n_a)[self._slot].sum(1) / 16.0).clamp_min(0.0)
            ge = g.reshape(K, 12)
            sub = (dof, w_e[:, None, None] * ge[:, :, None] * ge[:, None, :])  # w_e g_e g_e^T, PSD
        return [LowRank(rows, dofs, vals, c, len(self.nodes), substitute=(sub,))]

    def low_rank_values(self, x, params):
        """None offered: the nodal part has an element substitute (:meth:`low_rank`), and
        Newton-CG's line search corrects only parts without one."""
        return []

    def _volume_gradients(self, x):
        e = _edges(x, self.tets)
        a, b, c = e.unbind(-1)
        g1 = torch.linalg.cross(b, c, dim=-1)
        g2 = torch.linalg.cross(c, a, dim=-1)
        g3 = torch.linalg.cross(a, b, dim=-1)
        return torch.stack([-(g1 + g2 + g3), g1, g2, g3], 1) / 6.0


class NodalForces(EnergyTerm):
    """Dead load: ``W = -sum_i f_i . (x_i - X_i)`` with forces ``params["nodal_forces"]``
    (N, 3) in nN at reference positions ``X`` (N, 3); the potential of loads that do not
    follow the deformation (small-strain tests, known-answer problems). Linear in ``x``: no
    elements (its Hessian is zero)."""

    hessian_from_elements = True

    name = "load"

    def __init__(self, X_ref, device=None, dtype=torch.float64):
        self.X = torch.tensor(np.asarray(X_ref), dtype=dtype, device=device)

    def energy(self, x, params):
        return -(params["nodal_forces"] * (x - self.X)).sum()
