"""Closed-form Hessians of the gel's tetrahedron energies (per element, batched).

The preconditioner and the element HVP need the 12 x 12 Hessian of every tetrahedron's local
energy at each build (:func:`~cryptinfer.solver.precond.element_blocks`); autograd gets them
with nine backward passes through a double-backward graph, the formulas below from a few
batched products (``tests/test_local_hessians.py`` checks them against autograd; the gain is
in docs/solver.md, "Design choices").

Notation, for a tetrahedron with corners ``x_0 .. x_3`` (node-major xyz, as everywhere in
the package): ``F = I + H`` its deformation gradient, ``b_a`` the gradients of its linear
shape functions on the reference tetrahedron (rows of ``D^-1`` for ``a = 1, 2, 3``, and
``b_0 = -(b_1 + b_2 + b_3)``), so that ``F = sum_a x_a b_a^T`` and ``dF / dx_a = e_i b_a^T``;
``c_a = F^-T b_a``, the same gradients on the current tetrahedron. With ``d lnJ / dF = F^-T``
and ``d2 lnJ / dF_ij dF_kl = -F^-1_jk F^-1_li``, the 3 x 3 block ``(a, b)`` of each energy is

* neo-Hookean shear part ``V (mu/2 (tr C - 3) - mu ln J)``:
  ``V mu ((b_a . b_b) I + c_b c_a^T)``;
* whole neo-Hookean ``V psi`` (``volumetric="element"``), adding ``V lam/2 (ln J)^2``:
  ``V (mu (b_a . b_b) I + (mu - lam ln J) c_b c_a^T + lam c_a c_b^T)``;
* weighted current volume ``w v`` (the nodal volumetric term's element part), with the
  reference taken at the current shape (``F = I``, ``c_a`` the current shape gradients):
  ``w v (c_a c_b^T - c_b c_a^T)``;
* the shear part and the weighted volume together (the nodal formulation's element on each
  tetrahedron; ``c_a`` are the current shape gradients in both, ``v = J V``):
  ``V mu (b_a . b_b) I + (V mu - w v) c_b c_a^T + w v c_a c_b^T``, one set of products
  for the two.

Units: Hessians of an energy in nN um per um^2 (moduli in kPa, lengths in um).
"""
from __future__ import annotations

import torch

__all__ = ["nh_shear_hessian", "nh_full_hessian", "weighted_volume_hessian", "nh_shear_wvol_hessian"]


def _shape_gradients(Dinv: torch.Tensor) -> torch.Tensor:
    """(E, 4, 3) rows ``b_a`` from the inverse edge matrices ``D^-1`` (E, 3, 3)."""
    return torch.cat([-Dinv.sum(-2, keepdim=True), Dinv], dim=-2)


def _current(xe, Xe, Dinv):
    """``(b, c, J)``: reference and current shape gradients (E, 4, 3) and ``det F`` (E,)."""
    b = _shape_gradients(Dinv)
    F = torch.eye(3, dtype=xe.dtype, device=xe.device) + torch.einsum("eai,eaj->eij", xe - Xe, b)
    return b, b @ torch.linalg.inv(F), torch.linalg.det(F)


def _blocks(c, cc_ba_coef, bb=None, bb_coef=None, cc_ab_coef=None):
    """(E, 12, 12) from ``coef_1 c_b c_a^T + coef_2 (b_a . b_b) I + coef_3 c_a c_b^T`` (each
    coefficient (E,)); built in place, one (E, 4, 3, 4, 3) array."""
    E = c.shape[0]
    out = torch.einsum("ebi,eak->eaibk", cc_ba_coef[:, None, None] * c, c)
    if cc_ab_coef is not None:
        out += torch.einsum("eai,ebk->eaibk", cc_ab_coef[:, None, None] * c, c)
    if bb is not None:
        s = bb_coef[:, None, None] * bb
        for i in range(3):
            out[:, :, i, :, i] += s
    return out.reshape(E, 12, 12)


def nh_shear_hessian(xe, Xe, Dinv, V, mu):
    """(E, 12, 12) Hessian of ``V (mu/2 (tr C - 3) - mu ln J)`` at corners ``xe`` (E, 4, 3);
    ``Xe`` (E, 4, 3) reference corners, ``Dinv`` (E, 3, 3), ``V`` (E,) reference volumes,
    ``mu`` (E,) kPa (the arguments of :class:`~cryptinfer.gel.NeoHookean`'s shear elements)."""
    b, c, _ = _current(xe, Xe, Dinv)
    Vmu = V * mu
    return _blocks(c, Vmu, b @ b.transpose(-1, -2), Vmu)


def nh_full_hessian(xe, Xe, Dinv, V, lam, mu):
    """(E, 12, 12) Hessian of ``V psi`` (shear and volumetric parts on the tetrahedron,
    ``volumetric="element"``); arguments as :func:`nh_shear_hessian`, ``lam`` (E,) kPa."""
    b, c, J = _current(xe, Xe, Dinv)
    lnJ = torch.log(J)
    return _blocks(c, V * (mu - lam * lnJ), b @ b.transpose(-1, -2), V * mu, V * lam)


def nh_shear_wvol_hessian(xe, Xe, Dinv, V, mu, w):
    """(E, 12, 12) Hessian of ``V (mu/2 (tr C - 3) - mu ln J) + w v``: :func:`nh_shear_hessian`
    plus :func:`weighted_volume_hessian` from one set of products; arguments as
    :func:`nh_shear_hessian`, ``w`` (E,) weights of the current volumes ``v``."""
    b, c, J = _current(xe, Xe, Dinv)
    Vmu, wv = V * mu, w * J * V
    return _blocks(c, Vmu - wv, b @ b.transpose(-1, -2), Vmu, wv)


def weighted_volume_hessian(xe, w):
    """(E, 12, 12) Hessian of ``w v`` (``v`` the current volume of corners ``xe`` (E, 4, 3),
    ``w`` (E,) weights)."""
    x0 = xe[:, 0]
    Ecur = torch.stack([xe[:, 1] - x0, xe[:, 2] - x0, xe[:, 3] - x0], dim=-1)
    c = _shape_gradients(torch.linalg.inv(Ecur))
    wv = w * torch.linalg.det(Ecur) / 6.0
    P = torch.einsum("eai,ebk->eaibk", wv[:, None, None] * c, c)        # w v c_a c_b^T
    return (P - P.permute(0, 3, 2, 1, 4)).reshape(len(w), 12, 12)
