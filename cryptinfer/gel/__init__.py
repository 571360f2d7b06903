"""Deformable substrate: a neo-Hookean gel of linear tetrahedra under the tissue."""
from .energy import NeoHookean, NodalForces, lame, neo_hookean_psi, tet_step_limit, tet_volumes
from .mesh import GelMesh, extrude_gel, layer_depths, rectangle_triangulation
from .coupled import SIDES, TissueOnGel

__all__ = ["TissueOnGel", "SIDES", "GelMesh", "extrude_gel", "layer_depths", "rectangle_triangulation", "NeoHookean", "NodalForces", "lame", "neo_hookean_psi",
           "tet_step_limit", "tet_volumes"]
