"""Index tensors of a :class:`~cryptinfer.mesh.Monolayer` on a device, shared by the energy terms."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..mesh import Monolayer

__all__ = ["Topology"]


@dataclass(frozen=True)
class Topology:
    """Integer topology (int64 tensors) of a monolayer on ``device``; see :class:`Monolayer`."""

    tri: torch.Tensor
    tri_face: torch.Tensor
    tri_cells: torch.Tensor
    tri_sign: torch.Tensor
    face_cells: torch.Tensor
    edges: torch.Tensor
    edge_cells: torch.Tensor
    n_nodes: int
    n_cells: int
    n_faces: int

    @classmethod
    def from_monolayer(cls, mono: Monolayer, device=None) -> "Topology":
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.int64, device=device)  # copy: topology is read-only
        return cls(t(mono.tri), t(mono.tri_face), t(mono.tri_cells), t(mono.tri_sign),
                   t(mono.face_cells), t(mono.edges), t(mono.edge_cells),
                   mono.n_nodes, mono.n_cells, mono.n_faces)
