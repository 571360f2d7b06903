"""Gradients of an equilibrium with respect to the scene's parameters (implicit function theorem).

An equilibrium ``x*(theta)`` of the energy ``W(x; theta)`` satisfies, in the reduced
coordinates ``q`` of the solver (``x = x* + B q``, :mod:`cryptinfer.solver.slaved`),

    r(x*, theta) = B(x*)^T grad_x W(x*; theta) = 0.

The basis ``B`` depends on the positions: the offset directions of the slaved nodes follow
the face normals. Differentiating along ``dx = B dq``,

    K dq = -B^T (d grad_x W / d theta) dtheta,    K = B^T H B + C,

with ``H`` the Hessian of ``W`` alone (no regulariser: it vanishes at the fixed point of the
proximal loop) and ``C dq = (dB[B dq])^T grad_x W``, the rotation of the offset directions
paired with the part of ``grad_x W`` outside the span of ``B`` (the tangential residual of
the discretisation). ``C`` is small but first order: without it the gradients of the
default crypt at refinement 2 are off by 2e-3; with it they match central finite
differences of full relaxes to 1e-6 (``tests/test_implicit.py``). ``C`` and ``C^T`` come
from autograd of the offset directions (:meth:`cryptinfer.solver.slaved.LinearDofs.
basis_derivative`); ``K`` is not symmetric, so every solve is GMRES
(:func:`cryptinfer.solver.gmres.gmres`), preconditioned by the relax's own preconditioner
(:attr:`Equilibrium.precond`: the sparse LU, or on a gel the multigrid, docs/inference.md)
built at the equilibrium, to a relative residual of ``rtol``.

* **forward sensitivities** (:meth:`Equilibrium.sensitivity`): one solve ``K s = -B^T
  g_theta`` per parameter; the Jacobian of any observable follows by the chain rule
  (:meth:`Equilibrium.jacobian`);
* **adjoint** (:meth:`Equilibrium.vjp`): for a scalar ``L(x*)``, one solve ``K^T lam = B^T
  dL/dx`` and ``dL/dtheta = -lam^T B^T g_theta``; :func:`equilibrium_positions` wraps it
  as a ``torch.autograd.Function`` so that ``loss.backward()`` reaches ``theta``.

``g_theta = d(grad_x W)/d theta`` is never formed: each product with it is one mixed
second derivative by autograd. On a gel the gel's stress-free reference (the
rigid-substrate start) is data, not a function of ``theta``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import torch

from ..solver.gmres import gmres
from ..solver.objective import Objective
from ..solver.precond import build_preconditioner
from .parameters import SceneParameters

__all__ = ["Equilibrium", "equilibrium_positions", "AdjointError", "PRECONDS"]

#: the preconditioners of the sensitivity and adjoint solves
PRECONDS = ("lu", "amg")


class AdjointError(RuntimeError):
    """A sensitivity or adjoint solve did not converge (the equilibrium is not a strict minimum)."""


@dataclass
class Equilibrium:
    """A converged equilibrium with what its derivatives need.

    Attributes
    ----------
    x : (N, 3) equilibrium positions (um), detached; on a gel the joint tissue + gel vector.
    model : the model whose ``energy`` is ``W`` (a VertexModel, or a TissueOnGel).
    parameters : the ``theta -> params`` map (:class:`~.parameters.SceneParameters`).
    theta0 : the parameter values at which ``x`` is the equilibrium (floats).
    basis : the reduced coordinates at ``x`` (``LinearDofs`` or ``DofMap``).
    precond_blocks : "gauss-newton" or "projected", the preconditioner's element blocks.
    precond : the preconditioner of every solve, "lu" (sparse LU) or "amg" (the gel block by
        smoothed-aggregation multigrid, :mod:`cryptinfer.solver.amg`; on the rigid substrate
        the same as "lu"); :meth:`from_simulation` takes the relax's own.
    rtol, maxiter : GMRES stopping rule of every solve.
    """

    x: torch.Tensor
    model: object
    parameters: SceneParameters
    theta0: dict
    basis: object
    precond_blocks: str = "gauss-newton"
    precond: str = "lu"
    rtol: float = 1e-10
    maxiter: int = 2000
    stats: dict = field(default_factory=lambda: {"solves": 0, "iterations": 0})

    def __post_init__(self):
        if self.precond not in PRECONDS:
            raise ValueError(f"precond must be one of {PRECONDS} (a preconditioner that GMRES can solve to "
                             f"rtol {self.rtol:g} with), got {self.precond!r}")

    @classmethod
    def from_simulation(cls, sim, theta0: Mapping[str, float] | None = None, **kw) -> "Equilibrium":
        """The equilibrium of a :func:`cryptinfer.scene.run.simulate` result (converged).

        ``theta0``: the parameter values the relax used, if not the scene's own.
        """
        res = sim.result
        if not res.success:
            raise ValueError(f"the relax did not converge ({res.message}): no equilibrium to differentiate")
        coupled = sim.coupled
        model = coupled if coupled is not None else sim.model
        pm = SceneParameters(sim.scene, sim.mono, sim.model, coupled)
        th = {k: float(v) for k, v in pm.theta(theta0).items()}
        if coupled is not None:
            dofs = coupled.dofs()
        else:
            dofs = sim.model.rigid_substrate_dofs(rim=sim.scene.substrate.rim)
        x = res.x.detach().clone()
        opts = res.options if isinstance(res.options, dict) else {}
        par = opts.get("parametrisation", "slaved")
        basis = dofs if par == "full" else model.reduced_dofs(x, dofs)
        newton = opts.get("newton", {}) or {}
        blocks = newton.get("precond_blocks", "gauss-newton")
        # the relax's preconditioner; a result without options (read back from an archive)
        # takes the one its scene resolves to
        kind = newton.get("precond")
        if not kind:
            from ..scene.pipeline import relax_options
            kind = relax_options(sim.scene).newton.precond
        kw.setdefault("precond", "amg" if kind == "amg" else "lu")
        return cls(x=x, model=model, parameters=pm, theta0=th, basis=basis,
                   precond_blocks=blocks if blocks in ("gauss-newton", "projected") else "gauss-newton", **kw)

    # -- building blocks ----------------------------------------------------------------------
    def theta(self, requires_grad: bool = False) -> dict[str, torch.Tensor]:
        """``theta0`` as 0-d tensors."""
        return self.parameters.theta(self.theta0, requires_grad=requires_grad)

    def force(self, x: torch.Tensor, theta: Mapping[str, torch.Tensor], energy=None) -> torch.Tensor:
        """(N, 3) ``grad_x W(x; theta)`` (nN), differentiable in ``x`` and ``theta``.

        ``energy``: a term (or energy) other than the model's whole ``W``, e.g. the tissue's
        energy alone on a gel; it is given the same parameter mapping. Parameters missing
        from ``theta`` take the values the equilibrium was computed at (``theta0``).
        """
        E = self.model.energy if energy is None else energy
        if not callable(E):
            E = E.energy  # a single term
        if not x.requires_grad:
            x = x.detach().requires_grad_(True)
        full = self.theta()   # parameters missing from ``theta`` take the equilibrium's values
        full.update(theta)
        params = self.parameters(full)
        (g,) = torch.autograd.grad(E(x, params), x, create_graph=True)
        return g

    def _operator(self):
        if getattr(self, "_op", None) is None:
            params = self.parameters(self.theta())
            W = self.model.energy
            obj = Objective(W, params, self.basis, self.x, hvp_mode="reverse")
            obj.set_point(torch.zeros(self.basis.n_free, dtype=self.x.dtype, device=self.x.device))
            M = build_preconditioner(self.precond, W, self.x, params, self.basis, block_kind=self.precond_blocks)
            if getattr(self.basis, "derivative_parts", None):
                xx = self.x.detach().clone().requires_grad_(True)
                g0 = self.force(self.x, self.theta()).detach()
                y = self.basis.basis_derivative(g0.reshape(-1))(xx)
                u = torch.zeros_like(y, requires_grad=True)
                (gx,) = torch.autograd.grad(y, xx, u, create_graph=True)
                lift = lambda v: self.basis.lift(v).reshape(-1, 3)

                def C(v):
                    return torch.autograd.grad(gx, u, lift(v), retain_graph=True)[0]

                def Ct(w):
                    return self.basis.restrict(torch.autograd.grad(y, xx, w, retain_graph=True)[0].reshape(-1))
            else:   # a basis that does not depend on x: K = B^T H B
                C = Ct = None
            self._op = (obj, M, C, Ct)
        return self._op

    def solve(self, b: torch.Tensor, transpose: bool = False, scale: float = 0.0) -> torch.Tensor:
        """(n_q,) solution of ``K y = b`` (``K^T y = b`` with ``transpose``), ``K = B^T H B + C``.

        Converged when the residual is below ``rtol`` times ``|b|`` or times ``scale``: the
        norm of the full-space vector that ``b`` projects (a projection that nearly
        vanishes, such as ``B^T d(grad W)/d gamma_max`` at an equilibrium, is solved to the
        accuracy its full vector allows, not below round-off).
        """
        obj, M, C, Ct = self._operator()
        if float(b.abs().max()) == 0.0:
            return torch.zeros_like(b)
        extra = Ct if transpose else C
        op = obj.hvp if extra is None else (lambda v: obj.hvp(v) + extra(v))
        y, it, status = gmres(op, b, M, self.rtol, maxiter=self.maxiter, atol=self.rtol * float(scale))
        self.stats["solves"] += 1
        self.stats["iterations"] += it
        if status != "converged":
            raise AdjointError(f"the linear solve with the equilibrium's Hessian ended with {status} after {it} GMRES "
                               f"iterations (rtol {self.rtol:g}, preconditioner {self.precond!r}): the equilibrium "
                               f"is not a strict minimum of W in its reduced coordinates")
        return y

    def _mixed(self, u: torch.Tensor, theta: Mapping[str, torch.Tensor]) -> tuple:
        """``u . grad_x W(x*; theta)`` and its gradient w.r.t. ``theta`` (tuple in key order)."""
        g = self.force(self.x, theta)
        s = torch.dot(g.reshape(-1), u.reshape(-1))
        keys = list(theta)
        gr = torch.autograd.grad(s, [theta[k] for k in keys], allow_unused=True)
        return tuple(torch.zeros_like(theta[k]) if v is None else v for k, v in zip(keys, gr))

    # -- derivatives ----------------------------------------------------------------------------
    def vjp(self, v: torch.Tensor, names=None) -> dict[str, torch.Tensor]:
        """Adjoint: ``dL/dtheta`` for ``dL/dx* = v`` (N, 3); one solve for every parameter.

        Returns a dict over ``names`` (default all) of 0-d tensors (units of L per unit of
        the parameter, :data:`~.parameters.UNITS`).
        """
        names = list(self.parameters.names if names is None else names)
        v = v.detach().reshape(-1)
        lam = self.solve(self.basis.restrict(v), transpose=True, scale=float(torch.linalg.vector_norm(v)))
        u = self.basis.lift(lam).reshape(-1, 3)
        for k in names:
            if k not in self.theta0:
                raise ValueError(f"unknown parameter {k!r}; this equilibrium has {', '.join(self.theta0)}")
        th = self.theta(requires_grad=True)   # all of them, at theta0: the force must be the equilibrium's
        gr = dict(zip(th, self._mixed(u, th)))
        return {k: -gr[k] for k in names}

    def sensitivity(self, name: str) -> torch.Tensor:
        """Forward sensitivity ``dx*/dtheta_name`` (N, 3), um per unit of the parameter; one solve.

        ``-B^T g_theta`` is the gradient with respect to ``t`` of ``-B^T grad W(x*; theta0 +
        t e_name)`` at ``t = 0``, i.e. an HVP-like mixed product by double backward.
        """
        th = self.theta()
        t = torch.zeros((), dtype=self.x.dtype, device=self.x.device, requires_grad=True)
        th = dict(th, **{name: th[name] + t})
        g = self.force(self.x, th).reshape(-1)
        w = torch.zeros_like(g, requires_grad=True)
        (dgt,) = torch.autograd.grad(torch.dot(g, w), t, create_graph=True, allow_unused=True)
        if dgt is None or not dgt.requires_grad:   # the parameter does not enter the force
            return torch.zeros_like(self.x)
        (gt,) = torch.autograd.grad(dgt, w)
        dq = self.solve(-self.basis.restrict(gt.detach()), scale=float(torch.linalg.vector_norm(gt)))
        return self.basis.lift(dq).reshape(-1, 3)

    def jacobian(self, observable: Callable, names) -> torch.Tensor:
        """(M, P) Jacobian of ``observable(x, theta) -> (M,)`` along the equilibrium, by
        forward sensitivities (one solve per parameter in ``names``).

        ``observable`` may use :meth:`force` (reactions, tractions); it is differentiated in
        both its arguments: ``dy/dtheta = dy/dx . dx*/dtheta + (partial dy/dtheta)``.
        """
        names = list(names)
        cols = []
        for k in names:
            dx = self.sensitivity(k)
            x = self.x.detach().clone().requires_grad_(True)
            th = self.theta(requires_grad=True)
            y = observable(x, th).reshape(-1)
            u = torch.zeros_like(y, requires_grad=True)
            gx, gk = torch.autograd.grad(y, [x, th[k]], u, create_graph=True, allow_unused=True)
            s = 0.0
            if gx is not None:
                s = s + (gx * dx).sum()
            if gk is not None:
                s = s + gk
            if not torch.is_tensor(s) or not s.requires_grad:
                cols.append(torch.zeros_like(y.detach()))
                continue
            (col,) = torch.autograd.grad(s, u, allow_unused=True)
            cols.append(torch.zeros_like(y.detach()) if col is None else col.detach())
        return torch.stack(cols, 1)


class _EquilibriumPositions(torch.autograd.Function):
    @staticmethod
    def forward(ctx, eq, keys, *values):
        ctx.eq, ctx.keys = eq, keys
        return eq.x.clone()

    @staticmethod
    def backward(ctx, gx):
        need = [k for k, n in zip(ctx.keys, ctx.needs_input_grad[2:]) if n]
        with torch.enable_grad():
            d = ctx.eq.vjp(gx, names=need) if need else {}
        return (None, None, *[d.get(k) for k in ctx.keys])


def equilibrium_positions(eq: Equilibrium, theta: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """(N, 3) equilibrium positions as a differentiable function of ``theta``.

    ``theta`` must hold the values the equilibrium was computed at (checked to 1e-12
    relative); its tensors that require grad receive ``dL/dtheta`` from ``loss.backward()``
    through one adjoint solve. Use it with :meth:`Equilibrium.force` for observables that
    involve reactions::

        th = eq.theta(requires_grad=True)
        x = equilibrium_positions(eq, th)
        loss = observable(x, eq.force(x, th))
        loss.backward()          # th["gamma_max"].grad, th["lateral"].grad, ...
    """
    keys = tuple(theta)
    for k in keys:
        v, v0 = float(torch.as_tensor(theta[k]).detach()), eq.theta0[k]
        if not math.isclose(v, v0, rel_tol=1e-12, abs_tol=1e-300):
            raise ValueError(f"theta[{k!r}] = {v!r} is not the value the equilibrium was computed at ({v0!r}); relax "
                             f"again at the new parameters")
    return _EquilibriumPositions.apply(eq, keys, *[theta[k] for k in keys])
