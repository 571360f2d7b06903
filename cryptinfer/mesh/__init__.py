"""Monolayer meshes: planar tessellations and their triangulated prismatic cells."""
from .tessellation import Tessellation, hexagonal_disc, voronoi_disc, hex_centres
from .monolayer import (APICAL, BASAL, LATERAL, BOUNDARY, FACE_KIND_NAMES, Monolayer,
                        build_monolayer, single_cell, hex_monolayer, voronoi_monolayer,
                        prolongation, refine)

__all__ = ["Tessellation", "hexagonal_disc", "voronoi_disc", "hex_centres", "APICAL", "BASAL",
           "LATERAL", "BOUNDARY", "FACE_KIND_NAMES", "Monolayer", "build_monolayer", "single_cell",
           "hex_monolayer", "voronoi_monolayer", "prolongation", "refine"]
