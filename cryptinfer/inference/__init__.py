"""Inference of the tension scale ``gamma_max`` from traction datasets (docs/inference.md).

* :mod:`.datasets` -- measured normal-traction profiles (the MSM readers, um and kPa);
* :mod:`.observe` -- the observation operator: filtered model traction in the data's bins;
* :mod:`.linear` -- the closed-form rigid-substrate fit and its three uncertainty estimates;
* :mod:`.rigid` -- scene -> relax -> observation -> fit;
* :mod:`.output` and :mod:`.cli` -- ``cryptinfer fit``: ``fit.json``, ``fit.h5``, ``fit.png``.
"""
from .datasets import TractionDataset, read_traction_dataset
from .linear import LinearFit, bootstrap_pooled, fit_gamma_max_linear
from .observe import bin_edges, observe_normal_traction
from .rigid import RigidFitError, fit_rigid, unit_profile

__all__ = ["TractionDataset", "read_traction_dataset", "LinearFit", "bootstrap_pooled", "fit_gamma_max_linear",
           "bin_edges", "observe_normal_traction", "RigidFitError", "fit_rigid", "unit_profile"]
