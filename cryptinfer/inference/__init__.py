"""Inference of the tension scale ``gamma_max`` from traction datasets (docs/inference.md).

* :mod:`.datasets` -- measured normal-traction profiles (the MSM readers, um and kPa);
* :mod:`.observe` -- the observation operator: filtered model traction in the data's bins;
* :mod:`.linear` -- the closed-form rigid-substrate fit and its three uncertainty estimates;
* :mod:`.rigid` -- scene -> relax -> observation -> fit;
* :mod:`.parameters` -- the scene's parameters ``theta`` as differentiable inputs of the energy;
* :mod:`.implicit` -- gradients of the equilibrium in ``theta`` (adjoint, forward sensitivities);
* :mod:`.forward` -- ``theta`` -> warm-started relax -> observed profile and its Jacobian;
* :mod:`.nonlinear` -- least-squares fits of several parameters or on a gel, identifiability;
* :mod:`.output` and :mod:`.cli` -- ``cryptinfer fit``: ``fit.json``, ``fit.h5``, ``fit.png``.
"""
from .datasets import TractionDataset, read_traction_dataset
from .linear import LinearFit, bootstrap_pooled, fit_gamma_max_linear
from .observe import bin_edges, observe_normal_traction
from .rigid import RigidFit, RigidFitError, fit_rigid, unit_profile
from .parameters import PARAMETERS, SceneParameters
from .implicit import AdjointError, Equilibrium, equilibrium_positions
from .forward import ForwardError, ForwardModel
from .nonlinear import NonlinearFit, fit_nonlinear

__all__ = ["TractionDataset", "read_traction_dataset", "LinearFit", "bootstrap_pooled", "fit_gamma_max_linear",
           "bin_edges", "observe_normal_traction", "RigidFit", "RigidFitError", "fit_rigid", "unit_profile",
           "PARAMETERS", "SceneParameters", "AdjointError", "Equilibrium", "equilibrium_positions", "ForwardError",
           "ForwardModel", "NonlinearFit", "fit_nonlinear"]
