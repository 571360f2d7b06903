"""Simple tension patterns on a monolayer (per (face, owner) tensions, shape (F, 2)).

The crypt scenes (radial F-actin-like profiles) build on :func:`radial_pattern`.
Tensions are in the unit of ``baseline`` (mN/m = nN/um in scenes).
"""
from __future__ import annotations

import numpy as np
import torch

from .mesh import APICAL, BASAL, BOUNDARY, LATERAL, Monolayer

__all__ = ["radial_pattern", "single_cell_contrast"]


def _owner_radius(mono: Monolayer) -> np.ndarray:
    r = np.linalg.norm(mono.cell_centres, axis=1)
    fc = mono.face_cells
    return np.where(fc >= 0, r[np.maximum(fc, 0)], np.nan)


def radial_pattern(mono: Monolayer, apical, basal, lateral, dtype=torch.float64, device=None) -> torch.Tensor:
    """(F, 2) tensions from radial functions of each owner cell's distance to the axis.

    ``apical``, ``basal``, ``lateral`` are callables ``f(r) -> tension`` (vectorised over a
    numpy array of radii, in the mesh's length unit) or constants; boundary lateral faces use
    ``lateral`` too. Entries of absent owners are 0.
    """
    r = _owner_radius(mono)
    g = np.zeros((mono.n_faces, 2))
    for kinds, f in (((APICAL,), apical), ((BASAL,), basal), ((LATERAL, BOUNDARY), lateral)):
        sel = np.isin(mono.face_kind, kinds)
        vals = f(r[sel]) if callable(f) else np.full_like(r[sel], float(f))
        g[sel] = vals
    g = np.where(mono.face_cells >= 0, g, 0.0)
    return torch.as_tensor(g, dtype=dtype, device=device)


def single_cell_contrast(mono: Monolayer, gamma: torch.Tensor, cell: int, factor: float, kind: int = APICAL) -> torch.Tensor:
    """Copy of ``gamma`` with the ``kind`` face tension of one cell multiplied by ``factor``."""
    g = gamma.clone()
    f = np.nonzero((mono.face_kind == kind) & (mono.face_cells[:, 0] == cell))[0]
    g[torch.as_tensor(f), 0] *= factor
    return g
