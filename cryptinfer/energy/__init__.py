"""Energy terms of the vertex model and their sum."""
from .base import Elements, Energy, EnergyTerm, LowRank
from .terms import LineTension, MembraneRegulariser, SurfaceTension, VolumePenalty, membrane_psi, triangle_tensions
from .topology import Topology

__all__ = ["Elements", "Energy", "EnergyTerm", "LowRank", "LineTension", "MembraneRegulariser",
           "SurfaceTension", "VolumePenalty", "Topology", "membrane_psi", "triangle_tensions"]
