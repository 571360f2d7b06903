"""Closed-form Hessians of the vertex model's triangle energies (per element, batched).

The preconditioner and the element HVP need the exact 9 x 9 Hessian of every triangle's
local energy at each build (:func:`~cryptinfer.solver.precond.element_blocks`). Autograd
gets them with one backward pass per block row through the double-backward graph; the
formulas below give the same blocks to round-off (``tests/test_local_hessians.py``) from a
few batched 3 x 3 products, assembled block by block (no small batched matmuls: in torch
each costs more than the formulas themselves). Terms on the same triangles are summed as
blocks and mapped to node coordinates once (:func:`summed_hessian`); a build costs less than
half of autograd's (docs/solver.md, "Design choices").

Notation, for a triangle with corners ``x0, x1, x2`` (..., 3): edges ``a = x1 - x0``,
``b = x2 - x0``, ``c = a x b`` (twice the vector area), ``s = |c|``, ``n = c / s``;
``[v]`` is the cross-product matrix (``[v] w = v x w``). Then ``dc = J (da, db)`` with
``J = (-[b], [a])`` (3 x 6), and the Hessian of ``u . c`` for a fixed vector ``u`` is
``K(u) = ((0, -[u]), ([u], 0))`` (6 x 6), since ``c`` is bilinear in ``(a, b)``.

* area ``A = s / 2``: ``d2A = (J^T (I - n n^T) J / s + K(n)) / 2`` in ``(a, b)``;
* membrane strain energy (:func:`~cryptinfer.energy.terms.membrane_psi`), with
  ``tr C = h0 a.a + h1 a.b + h2 b.b`` and ``L = ln(s / sqrt(det G))`` (log area ratio):
  ``d2 psi = A_ref (mu/2 d2 trC + (lam L - mu) d2L + lam dL dL^T)``,
  ``dL = J^T n / s``, ``d2L = J^T (I - 2 n n^T) J / s^2 + K(n) / s``;
* tetrahedral volume term ``(W x0 - Wo) . c / 6`` (:class:`~cryptinfer.energy.VolumePenalty`):
  in ``(x0, a, b)``, ``((0, W J / 6), (W J^T / 6, K(W x0 - Wo) / 6))``.

The blocks of ``J`` are ``J_a^T n = b x n =: j_a``, ``J_b^T n = n x a =: j_b``,
``J_a^T J_b = a b^T - (a.b) I``, and (``a``, ``b`` are orthogonal to ``n``)
``J_a^T J_a = |b|^2 I - b b^T = j_a j_a^T + |b|^2 n n^T``, likewise ``J_b^T J_b``. The blocks in
``(x0, a, b)`` are mapped to node coordinates ``(x0, x1, x2)`` (:func:`_node_blocks`).
Units: Hessians of an energy in nN um per um^2.
"""
from __future__ import annotations

from functools import cached_property

import torch

__all__ = ["cross_matrix", "TriangleHessian", "area_hessian", "membrane_hessian", "tetvol_hessian",
           "summed_hessian"]


def cross_matrix(v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) matrices ``[v]`` with ``[v] w = v x w`` for ``v`` (..., 3)."""
    z = torch.zeros_like(v[..., 0])
    v0, v1, v2 = v.unbind(-1)
    return torch.stack((torch.stack((z, -v2, v1), -1),
                        torch.stack((v2, z, -v0), -1),
                        torch.stack((-v1, v0, z), -1)), -2)


def _outer(u, v):
    return u[..., :, None] * v[..., None, :]


def _scaled_eye(c, like):
    return c[..., None, None] * torch.eye(3, dtype=like.dtype, device=like.device)


def _col(c):
    return c[..., None, None]


class _Edges:
    """Per-triangle quantities shared by the formulas (see the module docstring), computed
    on first use."""

    def __init__(self, xe: torch.Tensor):
        self.xe = xe
        self.x0, x1, x2 = xe.unbind(-2)
        self.a, self.b = x1 - self.x0, x2 - self.x0

    @cached_property
    def s(self):
        return torch.linalg.vector_norm(self.c, dim=-1)

    @cached_property
    def c(self):
        return torch.linalg.cross(self.a, self.b, dim=-1)

    @cached_property
    def n(self):
        return self.c / self.s[..., None]

    @cached_property
    def ja(self):
        return torch.linalg.cross(self.b, self.n, dim=-1)

    @cached_property
    def jb(self):
        return torch.linalg.cross(self.n, self.a, dim=-1)

    @cached_property
    def nn(self):
        return _outer(self.n, self.n)

    @cached_property
    def JJab(self):
        return _outer(self.a, self.b) - _scaled_eye((self.a * self.b).sum(-1), self.a)

    @cached_property
    def aa(self):
        return (self.a * self.a).sum(-1)

    @cached_property
    def bb(self):
        return (self.b * self.b).sum(-1)


def _node_blocks(Y11, Y12, Y22, Y01=None, Y02=None) -> torch.Tensor:
    """(..., 9, 9) node-coordinate Hessian from its 3 x 3 blocks in ``(x0, a, b)``
    (``Y00 = 0``; ``Y01 = Y02 = 0`` when None, i.e. a translation-invariant energy)."""
    t = lambda m: m.transpose(-1, -2)
    Y21 = t(Y12)
    X01 = -Y11 - Y21
    X02 = -Y12 - Y22
    X00 = Y11 + Y12 + Y21 + Y22
    if Y01 is not None:
        X01 = X01 + Y01
        X02 = X02 + Y02
        X00 = X00 - Y01 - t(Y01) - Y02 - t(Y02)
    return torch.cat((torch.cat((X00, X01, X02), -1),
                      torch.cat((t(X01), Y11, Y12), -1),
                      torch.cat((t(X02), Y21, Y22), -1)), -2)


def _add(p, q):
    return q if p is None else (p if q is None else p + q)


class TriangleHessian:
    """Closed-form Hessian of a triangle local energy ``fn(xe, *args)``.

    ``blocks(e, *args)`` returns its 3 x 3 blocks ``(Y11, Y12, Y22, Y01, Y02)`` in
    ``(x0, a, b)`` (``Y01``, ``Y02`` None for a translation-invariant energy) from the shared
    :class:`_Edges` ``e``; calling the object, ``h(xe, *args)`` with ``xe`` (..., 3, 3) (node,
    xyz), gives the (..., 9, 9) node-coordinate Hessian (node-major ``(x0, x1, x2)``); its
    docstring is that of ``blocks`` and describes the call. ``gauss_newton`` (optional, same
    signature as ``blocks``): the blocks of a positive semi-definite Gauss-Newton
    approximation (see :func:`summed_hessian`).
    """

    def __init__(self, blocks, gauss_newton=None):
        self.blocks = blocks
        self.gauss_newton = gauss_newton
        self.__doc__ = blocks.__doc__

    def __call__(self, xe: torch.Tensor, *args) -> torch.Tensor:
        return _node_blocks(*self.blocks(_Edges(xe), *args))


def summed_hessian(hessians, sizes, gauss_newton: bool = False):
    """The closed-form Hessian of a sum of triangle energies (each with its ``sizes[i]``
    args, concatenated) as one :class:`TriangleHessian`-like callable: the blocks are summed
    and mapped to node coordinates once. None unless every member is a TriangleHessian.

    ``gauss_newton``: sum the members' Gauss-Newton blocks instead (None unless every member
    has them). They are positive semi-definite by construction, for non-negative tensions and
    moduli (negative ones are clamped to zero): the area keeps ``J^T (I - n n^T) J / (2 s)``
    and drops ``K(n) / 2``; the membrane keeps ``mu/2 d2 trC + lam dL dL^T`` and drops
    ``(lam L - mu) d2L``; the tetrahedral volume term (bilinear, indefinite) drops out, its
    cell's ``kappa grad V grad V^T`` staying exact in the preconditioner's low-rank part.
    """
    if not all(isinstance(h, TriangleHessian) for h in hessians):
        return None
    if gauss_newton and any(h.gauss_newton is None for h in hessians):
        return None
    parts = [h.gauss_newton if gauss_newton else h.blocks for h in hessians]

    def hess(xe, *args):
        e, total, i = _Edges(xe), [None] * 5, 0
        for blocks, k in zip(parts, sizes):
            total = [_add(p, q) for p, q in zip(total, blocks(e, *args[i:i + k]))]
            i += k
        Y11, Y12, Y22, Y01, Y02 = total
        return _node_blocks(Y11, Y12, Y22, Y01, Y02)
    return hess


def _area_blocks(e: _Edges, G):
    """Hessian (..., 9, 9) of ``G * area`` for triangles ``xe`` (..., 3, 3) (node, xyz; um)
    and tensions ``G`` (...,) (nN/um); node-major ``(x0, x1, x2)`` ordering."""
    f = _col(0.5 * G / e.s)
    return (f * _col(e.bb) * e.nn,
            f * (e.JJab - _outer(e.ja, e.jb)) - _col(0.5 * G) * cross_matrix(e.n),
            f * _col(e.aa) * e.nn, None, None)


def _area_gn_blocks(e: _Edges, G):
    """Gauss-Newton blocks of ``G * area`` (:func:`summed_hessian`): the exact blocks without
    ``-G/2 [n]``, with ``G`` clamped at zero."""
    f = _col(0.5 * G.clamp_min(0.0) / e.s)
    return f * _col(e.bb) * e.nn, f * (e.JJab - _outer(e.ja, e.jb)), f * _col(e.aa) * e.nn, None, None


def _membrane_gn_blocks(e: _Edges, H, detG, A_ref, mu, lam):
    """Gauss-Newton blocks of the membrane energy: ``A_ref (mu/2 d2 trC + lam dL dL^T)``
    (:func:`summed_hessian`), with ``mu`` and ``lam`` clamped at zero."""
    m = A_ref * mu.clamp_min(0.0)
    c2 = _col(A_ref * lam.clamp_min(0.0) / (e.s * e.s))
    return (_scaled_eye(m * H[..., 0], e.a) + c2 * _outer(e.ja, e.ja),
            _scaled_eye(0.5 * m * H[..., 1], e.a) + c2 * _outer(e.ja, e.jb),
            _scaled_eye(m * H[..., 2], e.a) + c2 * _outer(e.jb, e.jb), None, None)


def _tetvol_gn_blocks(e: _Edges, W, Wo):
    """Gauss-Newton blocks of the tetrahedral volume term: zero (:func:`summed_hessian`)."""
    Z = torch.zeros_like(e.xe)
    return Z, Z, Z, None, None


def _membrane_blocks(e: _Edges, H, detG, A_ref, mu, lam):
    """Hessian (..., 9, 9) of the membrane local energy ``A_ref psi`` (``_membrane_local``):
    ``xe`` (..., 3, 3) um; ``H`` (..., 3), ``detG``, ``A_ref`` (...,) from
    :func:`~cryptinfer.energy.terms.membrane_reference`; ``mu``, ``lam`` (...,) nN/um."""
    L = torch.log(e.s) - 0.5 * torch.log(detG)
    s2 = e.s * e.s
    k = A_ref * (lam * L - mu)
    c1 = _col(k / s2)                   # on J^T J - 2 J^T n n^T J
    c21 = _col(A_ref * lam / s2) - c1   # (c2 - c1): c2 on J^T n n^T J
    m = A_ref * mu
    return (_scaled_eye(m * H[..., 0], e.a) + c1 * _col(e.bb) * e.nn + c21 * _outer(e.ja, e.ja),
            _scaled_eye(0.5 * m * H[..., 1], e.a) + c1 * e.JJab + (c21 - c1) * _outer(e.ja, e.jb)
            - _col(k / e.s) * cross_matrix(e.n),
            _scaled_eye(m * H[..., 2], e.a) + c1 * _col(e.aa) * e.nn + c21 * _outer(e.jb, e.jb),
            None, None)


def _tetvol_blocks(e: _Edges, W, Wo):
    """Hessian (..., 9, 9) of ``(W x0 - Wo) . ((x1 - x0) x (x2 - x0)) / 6`` (``_tetvol_local``):
    ``xe`` (..., 3, 3) um, ``W`` (...,) (a pressure, nN/um^2) and ``Wo`` (..., 3)."""
    w = _col(W / 6.0)
    Z = torch.zeros_like(e.xe)
    return (Z, -cross_matrix(W[..., None] * e.x0 - Wo) / 6.0, Z,
            -w * cross_matrix(e.b), w * cross_matrix(e.a))


area_hessian = TriangleHessian(_area_blocks, _area_gn_blocks)
membrane_hessian = TriangleHessian(_membrane_blocks, _membrane_gn_blocks)
tetvol_hessian = TriangleHessian(_tetvol_blocks, _tetvol_gn_blocks)
