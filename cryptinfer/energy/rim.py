"""The tissue around the modelled patch, acting on a radially sliding rim (docs/physics.md §4).

A patch of a large monolayer ends at its rim; what lies beyond holds it. With the rim
sliding radially (``rim = "elastic"``: held azimuthally, free along ``e_r`` and ``z``), the
surroundings act through two terms:

* **their in-plane tension** ``sigma`` (nN/um): the work ``-sigma A_mid`` with ``A_mid`` the
  mean of the apical and basal areas enclosed by the rim (projected on the substrate plane),
  a force ``sigma`` per unit length of rim pulling outward;
* **their elastic response**: an infinite 2D elastic sheet of shear modulus ``mu`` (nN/um)
  around a circular hole of radius ``R`` answers a radial displacement ``u`` of the hole's
  edge with the traction ``-2 mu u / R`` per unit length (the Lame solution ``u ~ 1/r`` is a
  pure shear, so the bulk modulus does not enter). Rim node ``i`` at distance ``r_i`` from
  the axis, with a share ``l_i`` of the rim's length (its lumped area on the rim faces over
  the cell height), gets the spring ``k_i = 2 mu l_i / r_i`` on its radial displacement:

  ``W_rim = sum_i k_i / 2 ((x_i - X_i) . e_r,i)^2 - sigma A_mid``.

Then the patch behaves as if it were embedded in an unbounded margin of the same tissue,
which is what makes the crypt's tractions independent of where the patch ends.
Parameters read at call time: ``rim_shear_modulus`` () and ``rim_tension`` () in nN/um.
"""
from __future__ import annotations

import numpy as np
import torch

from ..mesh import APICAL, BASAL, BOUNDARY, Monolayer
from ..traction import lumped_areas
from .base import Elements, EnergyTerm

__all__ = ["ElasticRim"]


def _boundary_edges(tri: np.ndarray) -> np.ndarray:
    """(B, 2) oriented edges of a triangulated surface that belong to one triangle only."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return e[cnt[inv.ravel()] == 1]


def _spring_local(xe, X, e, k):
    u = ((xe[:, 0] - X) * e).sum(-1)
    return 0.5 * k * u * u


def _spring_hessian(xe, X, e, k):
    return k[:, None, None] * e[:, :, None] * e[:, None, :]


def _shoelace_local(xe, w):
    a, b = xe[:, 0], xe[:, 1]
    return w * 0.5 * (a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])


class ElasticRim(EnergyTerm):
    """Surroundings of a radially sliding rim: radial springs of an elastic sheet and the
    work of its tension (module docstring). ``X`` (N, 3): the rim's reference positions (um)."""

    hessian_from_elements = True
    name = "rim"

    def __init__(self, mono: Monolayer, X=None, device=None, dtype=torch.float64):
        X = np.asarray(mono.X if X is None else X, dtype=np.float64)
        rim = np.nonzero(mono.boundary)[0]
        tri, kind = np.asarray(mono.tri), np.asarray(mono.face_kind)[np.asarray(mono.tri_face)]
        t = lambda a, dt=dtype: torch.as_tensor(np.array(a), dtype=dt, device=device)
        A = lumped_areas(t(X), t(tri[kind == BOUNDARY], torch.int64)).cpu().numpy()
        h = mono.height
        r = np.linalg.norm(X[rim, :2], axis=1)
        er = np.zeros((len(rim), 3))
        er[:, :2] = X[rim, :2] / r[:, None]
        self.nodes = t(rim[:, None], torch.int64)
        self.X, self.e = t(X[rim]), t(er)
        self.geom = t(2.0 * (A[rim] / h) / r)                       # k_i / mu (1)
        # the apical rim loop runs counter-clockwise seen from +z, the basal one clockwise
        ea, eb = _boundary_edges(tri[kind == APICAL]), _boundary_edges(tri[kind == BASAL])
        self.edges = t(np.concatenate([ea, eb]), torch.int64)
        self.edge_w = t(np.concatenate([np.full(len(ea), 0.5), np.full(len(eb), -0.5)]))
        self.radius_um = float(r.mean())

    def _k(self, params):
        return torch.as_tensor(params["rim_shear_modulus"], dtype=self.X.dtype, device=self.X.device) * self.geom

    def enclosed_area(self, x: torch.Tensor) -> torch.Tensor:
        """Mean of the apical and basal areas enclosed by the rim, projected on z = 0 (um^2)."""
        return _shoelace_local(x[self.edges], self.edge_w).sum()

    def energy(self, x, params):
        e = _spring_local(x[self.nodes], self.X, self.e, self._k(params)).sum()
        sigma = params.get("rim_tension")
        if sigma is not None:
            e = e - sigma * self.enclosed_area(x)
        return e

    def elements(self, x, params):
        out = [Elements(self.nodes, _spring_local, (self.X, self.e, self._k(params)), hessian=_spring_hessian)]
        sigma = params.get("rim_tension")
        if sigma is not None:
            w = -torch.as_tensor(sigma, dtype=x.dtype, device=x.device) * self.edge_w
            out.append(Elements(self.edges, _shoelace_local, (w,), translation_invariant=False))
        return out
