"""Solvers: free-DOF objective, preconditioned Newton-CG, and the relaxation outer loop."""
from .newton_cg import NewtonOptions, newton_cg, pcg
from .objective import DofMap, Objective
from .precond import build_preconditioner, element_blocks, project_psd
from .relax import METHODS, RelaxOptions, dof_areas, relax
from .continuation import relax_coarse_to_fine

__all__ = ["NewtonOptions", "newton_cg", "pcg", "DofMap", "Objective", "build_preconditioner",
           "element_blocks", "project_psd", "METHODS", "RelaxOptions", "relax", "dof_areas", "relax_coarse_to_fine"]
