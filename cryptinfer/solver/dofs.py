"""Free degrees of freedom.

The solvers work on a flat vector ``z`` of the *free* DOFs only. :class:`DofMap` maps it to
node positions ``x`` (N, 3): fixed nodes keep all three coordinates of ``x_fixed``, nodes
on a rigid plane keep their z (they slide in x, y), every other DOF is free.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["DofMap"]


@dataclass(frozen=True)
class DofMap:
    """Free-DOF bookkeeping.

    Attributes
    ----------
    free : (n_free,) int64 tensor, flat DOF indices ``3 * node + d`` that are free.
    dof_to_free : (3N,) int64 numpy array, position of a DOF in ``z`` or -1 if constrained.
    n_nodes : int.
    """

    free: torch.Tensor
    dof_to_free: np.ndarray
    n_nodes: int
    fixed: np.ndarray | None = None
    pinned_z: np.ndarray | None = None
    held_xy: np.ndarray | None = None
    radial: np.ndarray | None = None

    @classmethod
    def from_masks(cls, n_nodes: int, fixed=None, pinned_z=None, device=None, held=None,
                   held_xy=None, radial=None) -> "DofMap":
        """``fixed`` (N,) bool: all three coordinates held; ``pinned_z`` (N,) bool: z held;
        ``held_xy`` (N,) bool: x and y held, z free (a rim on rollers); ``held`` (N, 3) bool:
        any other coordinates held (not carried into the slaved parametrisation);
        ``radial`` (N,) bool: held along the azimuthal direction around the z axis, free along
        ``e_r`` and z (a rim sliding radially). A rotated constraint has no place in a mask of
        coordinates: ``free`` keeps x and y of these nodes, and only the slaved
        parametrisation (:mod:`.slaved`) applies it."""
        keep = np.ones((n_nodes, 3), dtype=bool)
        if fixed is not None:
            keep[np.asarray(fixed, dtype=bool)] = False
        if pinned_z is not None:
            keep[np.asarray(pinned_z, dtype=bool), 2] = False
        if held_xy is not None:
            keep[np.asarray(held_xy, dtype=bool), :2] = False
        if held is not None:
            held = np.asarray(held, dtype=bool)
            if held.shape != (n_nodes, 3):
                raise ValueError(f"held must have shape ({n_nodes}, 3), got {held.shape}")
            keep &= ~held
        flat = np.nonzero(keep.reshape(-1))[0]
        d2f = -np.ones(3 * n_nodes, dtype=np.int64)
        d2f[flat] = np.arange(len(flat))
        fx = None if fixed is None else np.asarray(fixed, dtype=bool).copy()
        pz = None if pinned_z is None else np.asarray(pinned_z, dtype=bool).copy()
        hxy = None if held_xy is None else np.asarray(held_xy, dtype=bool).copy()
        rad = None if radial is None or not np.any(radial) else np.asarray(radial, dtype=bool).copy()
        return cls(torch.as_tensor(flat, dtype=torch.int64, device=device), d2f, n_nodes, fx, pz, hxy, rad)

    @property
    def n_free(self) -> int:
        return int(self.free.numel())

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """Free DOFs ``z`` (n_free,) of positions ``x`` (N, 3)."""
        return x.reshape(-1)[self.free]

    def lift(self, z: torch.Tensor) -> torch.Tensor:
        """(3N,) full vector with ``z`` on the free DOFs and zeros elsewhere."""
        return torch.zeros(3 * self.n_nodes, dtype=z.dtype, device=z.device).index_put((self.free,), z)

    def restrict(self, g: torch.Tensor) -> torch.Tensor:
        """(n_free,) free entries of a full vector ``g`` (3N,)."""
        return g[self.free]

    @property
    def B(self):
        """(3N, n_free) scipy selection matrix (``lift`` as a matrix)."""
        import scipy.sparse as sp
        f = self.free.cpu().numpy()
        return sp.csr_matrix((np.ones(len(f)), (f, np.arange(len(f)))), shape=(3 * self.n_nodes, len(f)))

    def scatter(self, z: torch.Tensor, x_base: torch.Tensor) -> torch.Tensor:
        """Positions (N, 3): ``x_base`` with the free DOFs replaced by ``z`` (differentiable in z)."""
        return x_base.reshape(-1).index_put((self.free,), z).reshape(-1, 3)
