"""Axisymmetric monolayer stress microscopy (MSM) as a batched, differentiable torch layer.

From radially averaged radial tractions ``T_r(r)`` (kPa, exerted by the cells on the
substrate, positive outward +e_r, eq. (8) of Supplementary note 2) this package infers the
radial and hoop tensions ``sigma_rr``, ``sigma_tt`` (mN/m) of the monolayer by solving
``d(sigma_rr)/dr + (sigma_rr - sigma_tt)/r = T_r`` with linear elasticity and 1D linear finite
elements (docs/msm.md: ``K u = -F``, ``K`` SPD tridiagonal).  See docs/msm.md.

Public API
----------
msm_solve, MSMLayer, MSMResult      the layer (layer.py)
radial_grid, element_moduli, insert_node   grids and per-element moduli (moduli.py)
propagate_sd, linear_operator   propagated uncertainty (uncertainty.py)
bootstrap_band                      bootstrap over profiles (bootstrap.py)
tridiag_solve, tridiag_factor       batched SPD tridiagonal solver (tridiag.py)
"""
from .layer import MSMLayer, MSMResult, SIGN_CONVENTION, msm_solve
from .moduli import element_moduli, insert_node, radial_grid
from .tridiag import TridiagFactor, tridiag_factor, tridiag_solve
from .bootstrap import bootstrap_band
from .uncertainty import linear_operator, propagate_sd

__all__ = ["msm_solve", "MSMLayer", "MSMResult", "SIGN_CONVENTION", "radial_grid",
           "element_moduli", "insert_node", "propagate_sd", "bootstrap_band",
           "linear_operator", "tridiag_solve", "tridiag_factor", "TridiagFactor"]
