"""Deformable substrate: a neo-Hookean gel of linear tetrahedra under the tissue."""
from .energy import NeoHookean, NodalForces, lame, neo_hookean_psi, tet_step_limit, tet_volumes
from .mesh import GelMesh, boundary_loop, extrude_gel, layer_depths, margin_triangulation, rectangle_triangulation
from .coupled import GEL_RIMS, SIDES, TissueOnGel

__all__ = ["TissueOnGel", "SIDES", "GEL_RIMS", "GelMesh", "boundary_loop", "extrude_gel", "margin_triangulation", "layer_depths", "rectangle_triangulation", "NeoHookean", "NodalForces", "lame", "neo_hookean_psi",
           "tet_step_limit", "tet_volumes"]
