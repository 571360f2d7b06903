"""The rigid-substrate fit as one pipeline: scene -> one relax -> observation -> linear fit."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from ..scene import Scene
from ..scene.run import simulate
from .datasets import TractionDataset
from .linear import LinearFit, fit_gamma_max_linear
from .observe import model_radius, observe_normal_traction

__all__ = ["RigidFitError", "RigidFit", "check_data_against_model", "unit_profile", "fit_rigid"]

log = logging.getLogger(__name__)


class RigidFitError(RuntimeError):
    """The forward model could not be evaluated (the relax did not converge)."""


@dataclass(frozen=True)
class RigidFit:
    """What :func:`fit_rigid` returns: ``fit`` (:class:`~.linear.LinearFit`: pooled and
    per-crypt ``gamma_max`` in mN/m and their uncertainties), ``sim`` (the
    :class:`~cryptinfer.scene.pipeline.Simulation` of the one relax), ``filter_width_um`` (the
    observation's Gaussian filter, um) and ``patch_radius_um`` (the modelled patch, um)."""

    fit: LinearFit
    sim: object
    filter_width_um: float
    patch_radius_um: float


def check_data_against_model(data: TractionDataset, scene: Scene) -> None:
    """Raise ValueError if the data reach beyond the modelled patch (before any relax).

    The patch radius is ``rings * cell_width_um`` (the outermost cell centres of a hexagonal
    patch); the last data bin must end inside it.
    """
    from ..msm.io import MSMInputError
    from .observe import bin_edges

    R = scene.tissue.rings * scene.tissue.cell_width_um
    edge = bin_edges(data.r)[-1]
    if edge > R:
        raise MSMInputError(data.sources[0], f"the profile reaches r = {data.r[-1]:.4g} um (last bin to {edge:.4g} um), "
                                             f"beyond the modelled patch (radius {R:.4g} um = {scene.tissue.rings} rings x "
                                             f"{scene.tissue.cell_width_um:g} um): use a scene with more rings or crop "
                                             f"the data", column="r")


def unit_profile(sim, r_data, filter_width: float) -> torch.Tensor:
    """(M,) model normal traction per unit ``gamma_max`` (kPa per mN/m) at the data radii, from a
    :func:`~cryptinfer.scene.run.simulate` result on a rigid substrate."""
    mono, res = sim.mono, sim.result
    g = observe_normal_traction(sim.grad, res.x, mono, r_data, filter_width, on_support=mono.boundary)
    return g / sim.scene.tension.gamma_max_mN_per_m


def fit_rigid(scene: Scene, data: TractionDataset, filter_width: float | None = None, bootstrap: int = 0,
              seed: int = 0, level: float = 0.95, callback=None, device=None) -> RigidFit:
    """Fit ``gamma_max`` to ``data`` with the scene's model on a rigid substrate.

    One relax (the shape does not depend on ``gamma_max``), then the closed-form fit of
    :func:`~cryptinfer.inference.linear.fit_gamma_max_linear`.

    Parameters
    ----------
    scene : a scene with ``[substrate] kind = "rigid"``.
    data : the measured normal-traction profiles.
    filter_width : the measurement's Gaussian resolution (um); default the scene's
        ``traction_filter_width_um``.
    bootstrap, seed, level : see :func:`~cryptinfer.inference.linear.bootstrap_pooled`.
    callback : per-outer-step progress of the relax.

    Returns a :class:`RigidFit`. Raises :class:`RigidFitError` if the relax did not converge.
    """
    if scene.substrate.kind != "rigid":
        raise ValueError("fit_rigid needs [substrate] kind = 'rigid'")
    check_data_against_model(data, scene)
    fw = float(filter_width if filter_width is not None else scene.output.traction_filter_width_um)
    sim = simulate(scene, device=device, callback=callback)
    if not sim.result.success:
        raise RigidFitError(f"the forward relax did not converge: {sim.result.message}")
    m = unit_profile(sim, data.r, fw).detach().cpu().numpy()
    fit: LinearFit = fit_gamma_max_linear(m, data, bootstrap=bootstrap, seed=seed, level=level)
    return RigidFit(fit=fit, sim=sim, filter_width_um=fw, patch_radius_um=model_radius(sim.mono))
