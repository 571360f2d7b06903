"""Batched symmetric tridiagonal solver (odd-even cyclic reduction) with an adjoint backward.

The MSM stiffness matrix ``K`` (docs/msm.md) is symmetric positive definite and
tridiagonal.  This module solves ``K x = b`` for many right-hand sides in ``O(B * n)`` work
and ``O(log n)`` sequential steps, which keeps the number of (Python-level) torch kernel
launches small for both regimes that matter: many short systems (``B = 10 000, n = 200``)
and one long system (``n = 20 000``).

Cyclic reduction eliminates the odd-indexed unknowns of the current level; because they are
not adjacent, their block is diagonal, and the Schur complement on the even unknowns is again
symmetric tridiagonal (and SPD, so no pivoting is needed: this is Gaussian elimination on the
odd-even permuted SPD matrix).  The per-level coefficients form the factorisation
(:class:`TridiagFactor`) which can be computed once and reused for any number of solves.

Gradients (:func:`tridiag_solve`): with ``x = K^{-1} b`` and ``K`` symmetric, the adjoint is
``a = K^{-1} g`` (same factorisation), ``dL/db = a``, ``dL/dK_ij = -a_i x_j``; on the stored
entries that is ``dL/d diag_i = -a_i x_i`` and ``dL/d off_i = -(a_i x_{i+1} + a_{i+1} x_i)``.

Layout: the reduction runs along dimension 0 of ``(n, *batch)`` tensors (each level slices
rows, so every kernel reads contiguous rows); the public functions take the usual
``(..., n)`` layout and transpose once.  Device and dtype follow the inputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["TridiagFactor", "tridiag_factor", "tridiag_factor_rows", "tridiag_solve",
           "tridiag_solve_rows", "tridiag_matvec"]


@dataclass(frozen=True)
class TridiagFactor:
    """Cyclic-reduction factorisation of a batch of symmetric tridiagonal matrices.

    Attributes
    ----------
    levels : list of tuples
        Per level ``(inv_d_odd, f_l, f_r, e_l, e_r)``, each of shape ``(n_level_odd, *mb)``
        (``f_r``/``e_r`` one shorter when the level size is even), where ``mb`` is the matrix
        batch shape (possibly ``(1,)`` for a matrix shared by all right-hand sides).
    base : tuple
        The last 1x1 or 2x2 system ``(d0, d1, e0)`` (``d1``/``e0`` are ``None`` for 1x1).
    n : int
        Matrix size.
    batch_shape : torch.Size
        Matrix batch shape ``mb`` (leading dims of ``diag`` as given, before transposition).
    """

    levels: list
    base: tuple
    n: int
    batch_shape: torch.Size


def _factor_rows(d: torch.Tensor, e: torch.Tensor):
    """Factorise in row layout: ``d`` (n, *mb), ``e`` (n-1, *mb)."""
    levels = []
    while d.shape[0] > 2:
        n = d.shape[0]
        n_odd = n // 2
        n_even = n - n_odd
        d_e = d[0::2]
        d_o = d[1::2]
        e_l = e[0::2]  # odd j <-> even j
        e_r = e[1::2]  # odd j <-> even j+1  (length n_even - 1)
        inv_d_o = 1.0 / d_o
        f_l = e_l * inv_d_o
        f_r = e_r * inv_d_o[: n_even - 1]
        d_new = d_e.clone()
        d_new[:n_odd] -= e_l * f_l
        d_new[1:] -= e_r * f_r
        e_new = -e_l[: n_even - 1] * f_r
        levels.append((inv_d_o, f_l, f_r, e_l, e_r))
        d, e = d_new, e_new
    if d.shape[0] == 1:
        base = (d[0], None, None)
    else:
        base = (d[0], d[1], e[0])
    return levels, base


def _solve_rows(levels, base, b: torch.Tensor) -> torch.Tensor:
    """Solve with a row-layout factorisation; ``b`` is (n, *batch), broadcastable."""
    b = b.contiguous()
    saved = []
    for inv_d_o, f_l, f_r, e_l, e_r in levels:
        n = b.shape[0]
        n_odd = n // 2
        n_even = n - n_odd
        b_o = b[1::2]
        b_e = b[0::2].clone()
        b_e[:n_odd].addcmul_(f_l, b_o, value=-1.0)
        b_e[1:].addcmul_(f_r, b_o[: n_even - 1], value=-1.0)
        saved.append(b_o)
        b = b_e
    d0, d1, e0 = base
    if d1 is None:
        x = b / d0
    else:
        det = d0 * d1 - e0 * e0
        x = torch.stack(((d1 * b[0] - e0 * b[1]) / det, (d0 * b[1] - e0 * b[0]) / det))
    for (inv_d_o, f_l, f_r, e_l, e_r), b_o in zip(reversed(levels), reversed(saved)):
        n_odd = b_o.shape[0]
        n_even = x.shape[0]
        t = torch.addcmul(b_o, e_l, x[:n_odd], value=-1.0)
        t[: n_even - 1].addcmul_(e_r, x[1:], value=-1.0)
        t.mul_(inv_d_o)
        out = x.new_empty((n_even + n_odd,) + x.shape[1:])
        out[0::2] = x
        out[1::2] = t
        x = out
    return x


def _check_rows(diag: torch.Tensor, off: torch.Tensor):
    if diag.ndim < 1 or diag.shape[0] < 1:
        raise ValueError(f"diag: expected n >= 1 entries along the solve dimension, got "
                         f"shape {tuple(diag.shape)}")
    n = diag.shape[0]
    if off.shape[0] != n - 1:
        raise ValueError(
            f"off: expected n-1 = {n - 1} entries along the solve dimension to match diag "
            f"(n = {n}), got shape {tuple(off.shape)}")
    if off.shape[1:] != diag.shape[1:]:
        raise ValueError(
            f"off: batch shape {tuple(off.shape[1:])} must equal diag's {tuple(diag.shape[1:])}")


def tridiag_factor_rows(diag: torch.Tensor, off: torch.Tensor) -> TridiagFactor:
    """Factorise symmetric tridiagonal matrices stored along dimension 0 (no autograd).

    Parameters
    ----------
    diag : Tensor, shape (n, *mb)
        Main diagonals ``K_ii`` (node-first layout; ``mb`` is the matrix batch shape, e.g.
        ``(1,)`` for one matrix shared by all right-hand sides, or ``(B,)``).
    off : Tensor, shape (n-1, *mb)
        Off-diagonals ``K_{i,i+1} = K_{i+1,i}``.

    Returns
    -------
    TridiagFactor
        Reusable factorisation (detached from the autograd graph).
    """
    _check_rows(diag, off)
    levels, base = _factor_rows(diag.detach(), off.detach())
    return TridiagFactor(levels=levels, base=base, n=diag.shape[0],
                         batch_shape=diag.shape[1:])


def tridiag_factor(diag: torch.Tensor, off: torch.Tensor) -> TridiagFactor:
    """Factorise symmetric tridiagonal matrices given as ``(..., n)`` diagonals.

    Parameters
    ----------
    diag : Tensor, shape (*mb, n)
    off : Tensor, shape (*mb, n-1)

    Returns
    -------
    TridiagFactor
        Factorisation in node-first layout, for :func:`tridiag_solve` (``factor=``).
    """
    return tridiag_factor_rows(diag.movedim(-1, 0), off.movedim(-1, 0))


def _align(t, nb, nmb):
    """Insert singleton dims after dim 0 so ``(n_l, *mb)`` right-aligns with ``(n_l, *batch)``."""
    if t is None or nb == nmb:
        return t
    return t.reshape((t.shape[0],) + (1,) * (nb - nmb) + tuple(t.shape[1:]))


def _apply_factor_rows(factor: TridiagFactor, b: torch.Tensor) -> torch.Tensor:
    """Solve with ``b`` of shape (n, *batch); ``batch`` must broadcast with the matrix batch."""
    mb = tuple(factor.batch_shape)
    out_batch = torch.broadcast_shapes(mb, b.shape[1:])
    nb = len(out_batch)
    b = _align(b, nb, b.ndim - 1).expand((factor.n,) + tuple(out_batch))
    levels = [tuple(_align(t, nb, len(mb)) for t in lv) for lv in factor.levels]
    d0, d1, e0 = factor.base
    base = tuple(None if t is None else t.reshape((1,) * (nb - len(mb)) + tuple(t.shape))
                 for t in (d0, d1, e0))
    return _solve_rows(levels, base, b)


class _TridiagSolveRows(torch.autograd.Function):
    """x = K^{-1} b along dim 0, K symmetric tridiagonal; backward reuses the factorisation."""

    @staticmethod
    def forward(ctx, diag, off, b, factor):
        if factor is None:
            factor = tridiag_factor_rows(diag, off)
        x = _apply_factor_rows(factor, b)
        ctx.factor = factor
        ctx.save_for_backward(x)
        ctx.shapes = (diag.shape, off.shape, b.shape)
        return x

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        dshape, oshape, bshape = ctx.shapes
        a = _apply_factor_rows(ctx.factor, g)  # adjoint solve: K symmetric, same factors
        gd = go = gb = None
        if ctx.needs_input_grad[0]:
            gd = _reduce_rows(-(a * x), dshape)
        if ctx.needs_input_grad[1]:
            go = _reduce_rows(-(a[:-1] * x[1:] + a[1:] * x[:-1]), oshape)
        if ctx.needs_input_grad[2]:
            gb = _reduce_rows(a, bshape)
        return gd, go, gb, None


def _reduce_rows(g: torch.Tensor, shape) -> torch.Tensor:
    """Sum a node-first gradient (n, *batch) down to the node-first input shape (n, *s)."""
    if tuple(g.shape) == tuple(shape):
        return g
    nb, ns = g.ndim - 1, len(shape) - 1
    aligned = (shape[0],) + (1,) * (nb - ns) + tuple(shape[1:])
    return g.sum_to_size(aligned).reshape(shape)


def tridiag_solve_rows(diag: torch.Tensor, off: torch.Tensor, b: torch.Tensor,
                       factor: TridiagFactor | None = None) -> torch.Tensor:
    """Node-first version of :func:`tridiag_solve`: ``diag`` (n, *mb), ``off`` (n-1, *mb),
    ``b`` (n, *batch) -> ``x`` (n, *broadcast(mb, batch))."""
    _check_rows(diag, off)
    if b.shape[0] != diag.shape[0]:
        raise ValueError(f"b: expected n = {diag.shape[0]} rows, got shape {tuple(b.shape)}")
    return _TridiagSolveRows.apply(diag, off, b, factor)


def tridiag_solve(diag: torch.Tensor, off: torch.Tensor, b: torch.Tensor,
                  factor: TridiagFactor | None = None) -> torch.Tensor:
    """Solve ``K x = b`` for symmetric tridiagonal ``K``; differentiable in all inputs.

    Parameters
    ----------
    diag : Tensor, shape (*mb, n)
        Main diagonal of ``K``. ``mb`` must broadcast against ``b``'s batch shape (use
        ``(n,)`` for one matrix shared by every right-hand side).
    off : Tensor, shape (*mb, n-1)
        Sub/super-diagonal ``K_{i,i+1} = K_{i+1,i}``.
    b : Tensor, shape (*batch, n)
        Right-hand sides.
    factor : TridiagFactor, optional
        Precomputed :func:`tridiag_factor` of ``(diag, off)`` (e.g. cached for a material
        shared by the batch). It is trusted to match ``diag``/``off``.

    Returns
    -------
    Tensor, shape broadcast(mb, batch) + (n,)
        The solution; gradients flow to ``diag``, ``off`` and ``b`` (adjoint solve with
        the same factorisation, ``dL/dK_ij = -a_i x_j``).

    Notes
    -----
    The reduction runs node-first; this wrapper transposes ``b`` (one copy). The MSM layer
    works node-first throughout and calls :func:`tridiag_solve_rows` directly.
    """
    if diag.ndim < 1 or off.shape[-1] != diag.shape[-1] - 1 or b.shape[-1] != diag.shape[-1]:
        raise ValueError(f"expected diag (..., n), off (..., n-1), b (..., n); got "
                         f"{tuple(diag.shape)}, {tuple(off.shape)}, {tuple(b.shape)}")
    x = tridiag_solve_rows(diag.movedim(-1, 0), off.movedim(-1, 0), b.movedim(-1, 0), factor)
    return x.movedim(0, -1)


def tridiag_matvec(diag: torch.Tensor, off: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Return ``K x`` for symmetric tridiagonal ``K`` (shapes as in :func:`tridiag_solve`)."""
    y = diag * x
    if x.shape[-1] > 1:
        y = y + torch.nn.functional.pad(off * x[..., 1:], (0, 1)) \
              + torch.nn.functional.pad(off * x[..., :-1], (1, 0))
    return y
