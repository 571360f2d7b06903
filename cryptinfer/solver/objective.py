"""The objective seen by the solvers: ``f(z)``, its gradient and exact Hessian-vector
products on the free DOFs ``z`` of a :class:`~cryptinfer.solver.dofs.DofMap`."""
from __future__ import annotations

from typing import Callable, Mapping

import torch

from .correction import StiffCorrection
from .dofs import DofMap
from .precond import ElementHessian, element_blocks

__all__ = ["DofMap", "Objective", "HVP_MODES"]

HVP_MODES = ("auto", "reverse", "element", "forward")


class Objective:
    """``f(z) = energy(dofs.scatter(z, x_base), params)`` with gradients and HVPs from autograd.

    HVP modes (all exact Hessian-vector products from autograd):

    * ``"reverse"``: the gradient is built once per Newton step with ``create_graph=True``
      and every product is one backward pass through that graph (double backward).
    * ``"forward"``: ``torch.func.jvp`` of ``torch.func.grad`` (forward-over-reverse),
      recomputed per product.
    * ``"element"``: per-element Hessian blocks (reverse-over-reverse autograd,
      :func:`~cryptinfer.solver.precond.element_blocks`) computed once per Newton step, then
      the blocks are summed into a sparse matrix and each product is one sparse mat-vec
      (:class:`~cryptinfer.solver.precond.ElementHessian`; ``assembled=False``: a batched
      small mat-vec plus a scatter per product); needs an energy whose terms all describe
      themselves as elements (every vertex-model and gel term does).
    * ``"auto"``: element products at the Newton steps whose preconditioner is rebuilt (the
      blocks are computed then anyway, and shared with the preconditioner), double backward
      at the others; :meth:`set_point` is told which (``blocks=True``). Element products
      are used only for an energy whose every term declares ``hessian_from_elements``; any
      other energy (e.g. a plain callable) gets double backward throughout.
    """

    def __init__(self, energy: Callable, params: Mapping, dofs: DofMap, x_base: torch.Tensor,
                 hvp_mode: str = "auto", assembled: bool = True):
        if hvp_mode not in HVP_MODES:
            raise ValueError(f"hvp_mode must be one of {HVP_MODES}, got {hvp_mode!r}")
        self.energy, self.params, self.dofs, self.x_base = energy, params, dofs, x_base
        self.hvp_mode, self.assembled = hvp_mode, assembled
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
            x = self.x(self._z)
            self.blocks = element_blocks(self.energy, x, self.params)
            self.lowrank = self.energy.low_rank(x, self.params)
            self._op = ElementHessian(self.blocks, self.lowrank, self.dofs, assembled=self.assembled)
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
            # on the first call (a fixed cost per process), for the same product
            if not g.requires_grad:   # an energy linear in x (a dead load alone): H = 0
                return torch.zeros_like(v)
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

    def stiff_correction(self, z: torch.Tensor):
        """The second-order correction of the energy's stiff penalties at ``z``
        (:class:`~cryptinfer.solver.correction.StiffCorrection`), or None when no term offers
        its function values."""
        corrected = getattr(self.energy, "corrected_low_rank", None)
        if corrected is None:
            return None
        with torch.no_grad():
            parts = corrected(self.x(z.detach()), self.params)
        return StiffCorrection(self, z, parts) if parts else None

    def release(self) -> None:
        self._graph = None
        self._op = None
        self.blocks = self.lowrank = None
