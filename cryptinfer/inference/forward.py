"""The forward model of a fit: parameters -> equilibrium -> what the instrument measures.

:class:`ForwardModel` builds the scene once (mesh, model, on a gel the rigid-substrate start
and the gel block), then for every parameter vector relaxes warm-started from the nearest
equilibrium computed so far, and observes the normal-traction profile in the data's bins
(:mod:`.observe`), with its Jacobian by forward sensitivities (:mod:`.implicit`).
"""
from __future__ import annotations

import logging
import math
from typing import Mapping, Sequence

import numpy as np

from ..scene import Scene
from ..scene.pipeline import relax_options
from ..scene.run import simulate
from ..solver import relax
from .implicit import AdjointError, Equilibrium
from .observe import bin_edges, model_radius, observe_gel_normal_traction, observe_normal_traction

__all__ = ["ForwardModel", "ForwardError", "require_float64", "FIT_TRACTION_TOL_KPA"]

log = logging.getLogger(__name__)

#: the residual traction (kPa) of every equilibrium a nonlinear fit relaxes to (docs/inference.md)
FIT_TRACTION_TOL_KPA = 1e-8


class ForwardError(RuntimeError):
    """A relax of the forward model did not converge."""


def require_float64(scene) -> None:
    """``ValueError`` naming the scene's file unless its ``[solver] dtype`` is float64: a
    nonlinear fit relaxes to :data:`FIT_TRACTION_TOL_KPA`, far below float32's floor."""
    if scene.solver.dtype != "float64":
        raise ValueError(f"{scene.source}: [solver] dtype = {scene.solver.dtype!r}: a nonlinear fit relaxes to "
                         f"{FIT_TRACTION_TOL_KPA:g} kPa, far below float32's floor; use 'float64'")


class ForwardModel:
    """Normal-traction profile of the scene's model at the data radii, as a function of ``theta``.

    Parameters
    ----------
    scene : the model (rigid substrate or neo-Hookean gel; ``effects.volume = "penalty"``).
    r_data : (M,) data radii (um).
    filter_width : the measurement's Gaussian resolution (um).
    callback : per-outer-step progress of the first relax.
    device : torch device.
    sim : an already converged :func:`~cryptinfer.scene.run.simulate` result of ``scene``
        to start from (default: relax it here).

    Attributes
    ----------
    sim : the first :func:`~cryptinfer.scene.run.simulate` result (at the scene's values).
    n_relax : relaxes run so far (the first included).
    """

    def __init__(self, scene: Scene, r_data, filter_width: float, callback=None, device=None, sim=None):
        if not (math.isfinite(filter_width) and filter_width > 0):
            raise ValueError(f"filter_width must be positive and finite (um), got {filter_width!r}")
        self.scene, self.r, self.filter_width = scene, np.asarray(r_data, dtype=np.float64), float(filter_width)
        bin_edges(self.r)
        require_float64(scene)
        # the optimiser's steps and the implicit gradients need equilibria far tighter than an
        # observable does: whatever the preset, every relax of the fit (the first one included)
        # goes to FIT_TRACTION_TOL_KPA
        tight = scene.updated({"solver.traction_tol_kPa": min(scene.solver.traction_tol_kPa or math.inf,
                                                              FIT_TRACTION_TOL_KPA),
                               "solver.xtol": min(scene.solver.xtol, 1e-8)})
        self.sim = simulate(tight, device=device, callback=callback) if sim is None else sim
        if not self.sim.result.success:
            raise ForwardError(f"the forward relax at the scene's parameters did not converge: "
                               f"{self.sim.result.message}")
        R = model_radius(self.sim.mono)
        if bin_edges(self.r)[-1] > R:
            raise ValueError(f"the data bins reach r = {bin_edges(self.r)[-1]:.4g} um, beyond the modelled patch "
                             f"(radius {R:.4g} um)")
        self.coupled = self.sim.coupled
        self.model = self.coupled if self.coupled is not None else self.sim.model
        first = Equilibrium.from_simulation(self.sim)
        self.parameters = first.parameters
        self.dofs = (self.coupled.dofs() if self.coupled is not None
                     else self.sim.model.rigid_substrate_dofs(rim=scene.substrate.rim))
        self.options = relax_options(tight)
        self._cache: list[Equilibrium] = [first]
        self.n_relax = 1

    @property
    def gel(self) -> bool:
        return self.coupled is not None

    def equilibrium(self, values: Mapping[str, float]) -> Equilibrium:
        """The equilibrium at the scene's parameters overridden by ``values``; relaxed from the
        cached equilibrium nearest in relative parameter distance (reused if identical)."""
        th = {k: float(v) for k, v in self.parameters.theta(values).items()}

        def dist(eq):
            return sum(((th[k] - eq.theta0[k]) / (abs(eq.theta0[k]) + 1e-12)) ** 2 for k in th)

        near = min(self._cache, key=dist)
        if dist(near) == 0.0:
            return near
        params = self.parameters(self.parameters.theta(th))
        res = relax(self.model, params, self.dofs, x0=near.x, options=self.options)
        self.n_relax += 1
        if not res.success:
            raise ForwardError(f"the relax at {self._fmt(values)} did not converge: {res.message}")
        basis = self.model.reduced_dofs(res.x, self.dofs) if self.options.parametrisation == "slaved" else self.dofs
        eq = Equilibrium(x=res.x.detach().clone(), model=self.model, parameters=self.parameters, theta0=th,
                         basis=basis, precond_blocks=near.precond_blocks, precond=near.precond)
        self._cache = (self._cache + [eq])[-8:]
        return eq

    @staticmethod
    def _fmt(values):
        return ", ".join(f"{k} = {v:.6g}" for k, v in values.items())

    def observable(self, eq: Equilibrium):
        """``f(x, theta) -> (M,)`` normal traction (kPa) at the data radii, differentiable in both."""
        mono, r, fw = self.sim.mono, self.r, self.filter_width
        if self.gel:
            term = self.coupled.gel_term
            return lambda x, th: observe_gel_normal_traction(eq.force(x, th, energy=term), x, self.coupled, r, fw)
        tissue = self.sim.model.energy
        return lambda x, th: observe_normal_traction(eq.force(x, th, energy=tissue), x, mono, r, fw,
                                                     on_support=mono.boundary)

    def profile(self, values: Mapping[str, float]) -> np.ndarray:
        """(M,) model normal traction (kPa) at the data radii."""
        eq = self.equilibrium(values)
        x = eq.x.detach().clone().requires_grad_(True)
        return self.observable(eq)(x, eq.theta()).detach().cpu().numpy()

    def profile_and_jacobian(self, values: Mapping[str, float], names: Sequence[str]):
        """``(m, J)``: the profile (M,) kPa and its Jacobian (M, P) in kPa per unit of each
        parameter in ``names``, by forward sensitivities at the equilibrium."""
        eq = self.equilibrium(values)
        x = eq.x.detach().clone().requires_grad_(True)
        f = self.observable(eq)
        m = f(x, eq.theta()).detach().cpu().numpy()
        try:
            J = eq.jacobian(f, list(names)).cpu().numpy()
        except AdjointError as exc:
            raise ForwardError(f"the Jacobian at {self._fmt(values)} could not be computed: {exc}") from None
        return m, J
