"""Free degrees of freedom and the objective seen by the solvers.

The solvers work on a flat vector ``z`` of the *free* DOFs only. :class:`DofMap` maps it to
node positions ``x`` (N, 3): fixed nodes keep all three coordinates of ``x_fixed``, nodes
on a rigid plane keep their z (they slide in x, y), every other DOF is free.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import torch

__all__ = ["DofMap", "Objective", "HVP_MODES"]

HVP_MODES = ("auto", "reverse", "element", "forward")


@dataclass(frozen=True)
class DofMap:
    """Free-DOF bookkeeping.

    Attributes
    ----------
    free : (n_free,) int64 tensor, flat DOF indices ``3 * node + d`` that are free.
    dof_to_free : (3N,) int64 numpy array, position of a DOF in ``z`` or -1 if constrained.
    n_nodes : int.
    """

    free: torch.Tensor
    dof_to_free: np.ndarray
    n_nodes: int
    fixed: np.ndarray | None = None
    pinned_z: np.ndarray | None = None
    held_xy: np.ndarray | None = None
    radial: np.ndarray | None = None

    @classmethod
    def from_masks(cls, n_nodes: int, fixed=None, pinned_z=None, device=None, held=None,
                   held_xy=None, radial=None) -> "DofMap":
        """``fixed`` (N,) bool: all three coordinates held; ``pinned_z`` (N,) bool: z held;
        ``held_xy`` (N,) bool: x and y held, z free (a rim on rollers); ``held`` (N, 3) bool:
        any other coordinates held (not carried into the slaved parametrisation);
        ``radial`` (N,) bool: held along the azimuthal direction around the z axis, free along
        ``e_r`` and z (a rim sliding radially). A rotated constraint has no place in a mask of
        coordinates: ``free`` keeps x and y of these nodes, and only the slaved
        parametrisation (:mod:`.slaved`) applies it."""
        keep = np.ones((n_nodes, 3), dtype=bool)
        if fixed is not None:
            keep[np.asarray(fixed, dtype=bool)] = False
        if pinned_z is not None:
            keep[np.asarray(pinned_z, dtype=bool), 2] = False
        if held_xy is not None:
            keep[np.asarray(held_xy, dtype=bool), :2] = False
        if held is not None:
            held = np.asarray(held, dtype=bool)
            if held.shape != (n_nodes, 3):
                raise ValueError(f"held must have shape ({n_nodes}, 3), got {held.shape}")
            keep &= ~held
        flat = np.nonzero(keep.reshape(-1))[0]
        d2f = -np.ones(3 * n_nodes, dtype=np.int64)
        d2f[flat] = np.arange(len(flat))
        fx = None if fixed is None else np.asarray(fixed, dtype=bool).copy()
        pz = None if pinned_z is None else np.asarray(pinned_z, dtype=bool).copy()
        hxy = None if held_xy is None else np.asarray(held_xy, dtype=bool).copy()
        rad = None if radial is None or not np.any(radial) else np.asarray(radial, dtype=bool).copy()
        return cls(torch.as_tensor(flat, dtype=torch.int64, device=device), d2f, n_nodes, fx, pz, hxy, rad)

    @property
    def n_free(self) -> int:
        return int(self.free.numel())

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """Free DOFs ``z`` (n_free,) of positions ``x`` (N, 3)."""
        return x.reshape(-1)[self.free]

    def lift(self, z: torch.Tensor) -> torch.Tensor:
        """(3N,) full vector with ``z`` on the free DOFs and zeros elsewhere."""
        return torch.zeros(3 * self.n_nodes, dtype=z.dtype, device=z.device).index_put((self.free,), z)

    def restrict(self, g: torch.Tensor) -> torch.Tensor:
        """(n_free,) free entries of a full vector ``g`` (3N,)."""
        return g[self.free]

    @property
    def B(self):
        """(3N, n_free) scipy selection matrix (``lift`` as a matrix)."""
        import scipy.sparse as sp
        f = self.free.cpu().numpy()
        return sp.csr_matrix((np.ones(len(f)), (f, np.arange(len(f)))), shape=(3 * self.n_nodes, len(f)))

    def scatter(self, z: torch.Tensor, x_base: torch.Tensor) -> torch.Tensor:
        """Positions (N, 3): ``x_base`` with the free DOFs replaced by ``z`` (differentiable in z)."""
        return x_base.reshape(-1).index_put((self.free,), z).reshape(-1, 3)


class Objective:
    """``f(z) = energy(dofs.scatter(z, x_base), params)`` with gradients and HVPs from autograd.

    HVP modes (all exact Hessian-vector products from autograd):

    * ``"reverse"``: the gradient is built once per Newton step with ``create_graph=True``
      and every product is one backward pass through that graph (double backward).
    * ``"forward"``: ``torch.func.jvp`` of ``torch.func.grad`` (forward-over-reverse),
      recomputed per product.
    * ``"element"``: per-element Hessian blocks (reverse-over-reverse autograd,
      :func:`~cryptinfer.solver.precond.element_blocks`) computed once per Newton step, then
      each product is a batched small mat-vec plus a scatter
      (:class:`~cryptinfer.solver.precond.ElementHessian`); needs an energy whose terms all
      describe themselves as elements (every vertex-model and gel term does).
    * ``"auto"``: element products at the Newton steps whose preconditioner is rebuilt (the
      blocks are computed then anyway, and shared with the preconditioner), double backward
      at the others; :meth:`set_point` is told which (``blocks=True``). Element products
      are used only for an energy whose every term declares ``hessian_from_elements``; any
      other energy (e.g. a plain callable) gets double backward throughout.
    """

    def __init__(self, energy: Callable, params: Mapping, dofs: DofMap, x_base: torch.Tensor,
                 hvp_mode: str = "auto"):
        if hvp_mode not in HVP_MODES:
            raise ValueError(f"hvp_mode must be one of {HVP_MODES}, got {hvp_mode!r}")
        self.energy, self.params, self.dofs, self.x_base = energy, params, dofs, x_base
        self.hvp_mode = hvp_mode
        self._elements_exact = bool(getattr(energy, "hessian_from_elements", False))
        if hvp_mode == "element" and not self._elements_exact:
            raise ValueError("hvp_mode='element' needs an energy whose terms all give their Hessian "
                             "as elements (hessian_from_elements)")
        self.nfev = self.ngev = self.nhvp = 0
        self._graph = None
        self.blocks = self.lowrank = None

    def x(self, z):
        return self.dofs.scatter(z, self.x_base)

    def f(self, z: torch.Tensor) -> float:
        self.nfev += 1
        with torch.no_grad():
            return float(self.energy(self.x(z), self.params))

    def f_and_grad(self, z: torch.Tensor):
        self.nfev += 1
        self.ngev += 1
        zz = z.detach().requires_grad_(True)
        e = self.energy(self.x(zz), self.params)
        (g,) = torch.autograd.grad(e, zz)
        return e.item(), g.detach()

    def set_point(self, z: torch.Tensor, blocks: bool = False) -> None:
        """Prepare HVPs at ``z``: the differentiable gradient (double backward) or the element
        Hessian blocks (``hvp_mode="element"``, or ``"auto"`` with ``blocks=True``; they stay
        in ``self.blocks`` / ``self.lowrank`` for a preconditioner until :meth:`release`)."""
        self._z = z.detach()
        self.blocks = self.lowrank = None
        if self.hvp_mode == "element" or (self.hvp_mode == "auto" and blocks and self._elements_exact):
            from .precond import ElementHessian, element_blocks
            x = self.x(self._z)
            self.blocks = element_blocks(self.energy, x, self.params)
            self.lowrank = self.energy.low_rank(x, self.params)
            self._op = ElementHessian(self.blocks, self.lowrank, self.dofs, x.dtype, x.device)
        elif self.hvp_mode in ("reverse", "auto"):
            zz = self._z.clone().requires_grad_(True)
            e = self.energy(self.x(zz), self.params)
            (g,) = torch.autograd.grad(e, zz, create_graph=True)
            self._graph = (zz, g)
        else:
            params, x_base, dofs, energy = self.params, self.x_base, self.dofs, self.energy
            self._gradfn = torch.func.grad(lambda q: energy(dofs.scatter(q, x_base), params))

    def hvp(self, v: torch.Tensor) -> torch.Tensor:
        """Hessian of ``f`` at the point of :meth:`set_point` times ``v`` (n_free,)."""
        self.nhvp += 1
        if self.blocks is not None:
            return self._op(v)
        if self._graph is not None:
            zz, g = self._graph
            # the scalar form: passing ``v`` as grad_outputs makes torch 2.13 import sympy
            # (about 0.4 s) on the first call, for the same product
            (hv,) = torch.autograd.grad(torch.dot(g, v), zz, retain_graph=True)
            return hv.detach()
        _, hv = torch.func.jvp(self._gradfn, (self._z,), (v,))
        return hv.detach()

    def step_limit(self, z: torch.Tensor, p: torch.Tensor) -> float:
        """Largest ``t`` for which the energy's terms know ``f(z + s p)`` stays finite
        (``s < t``); ``inf`` when the energy has no such knowledge."""
        sl = getattr(self.energy, "step_limit", None)
        if sl is None:
            return float("inf")
        x = self.x(z)
        dx = self.dofs.lift(p).reshape(-1, 3)
        return sl(x, dx, self.params)

    def release(self) -> None:
        self._graph = None
        self._op = None
        self.blocks = self.lowrank = None
