"""The tissue around the modelled patch, acting on a radially sliding rim (docs/physics.md §4).

A patch of a large monolayer ends at its rim, the outer lateral faces of its outermost
cells; what lies beyond holds it. With the rim sliding radially (``rim = "elastic"``: held
azimuthally, free along ``e_r`` and ``z``, its vertical edges kept vertical by the slaved
parametrisation, as the margin's upright cells keep them), the surroundings act through two
parts.

**The margin's own forces, where they act.** The rim is a cell wall: beyond it lie margin
cells of apical, basal and (per owner) lateral tensions ``g_a, g_b, g_l`` (nN/um) in their
stress-free reference shape (width ``w``, height ``h``). Their apical and basal membranes
pull the apical and basal rim lines outward with ``g_a`` and ``g_b`` per unit length; their
cells' pressure ``P = 4 g_l / w`` (that of a regular hexagonal prism: ``dE/dh / A`` at fixed
basal area, which the volume constraint balances) pushes the rim faces inward; their walls, meeting the rim along the vertical
edges at the cell vertices, pull those outward with ``f_w = 2 g_l h / w`` per unit length of
rim (the walls' share of the margin's in-plane stress). The rim's nodes lie on ``n + 1``
rows at the reference heights ``z_k = k h / n`` (``n`` the refinement); with ``A_k`` the
area enclosed by row ``k`` and ``V_k`` that of the polygon of its vertical-edge nodes (both
projected on the substrate plane), and the trapezoid weights ``c_k = 1/n`` (``1/(2n)`` at
the basal and apical rows), the work is

``W_margin = -g_a A_n - g_b A_0 + sum_k c_k (P h A_k - f_w V_k)``.

The pressure enters as the margin cells' volume lost to the rim's in-plane motion, at the
rows' reference spacing (not as the enclosed volume, whose lid would couple ``P`` to the
apical line's height). Per unit length of rim the uniform pull is
``g_a + g_b + f_w - P h = g_a + g_b - 2 g_l h / w``: the margin's in-plane tension ``dE/dA``
(:func:`cryptinfer.scene.margin_tension`, zero when the margin is stress-free), and the
second variations cancel in the same sum, so a stress-free margin neither stiffens nor
softens a wavy rim. Locally each part balances the patch's own forces: the apical and basal
membranes' pull on the rim's junction nodes, the cells' pressure on the rim faces' interior
nodes, the walls' on the vertical edges. Without them the nodes between the cell vertices
(refinement >= 2) would be held by the springs alone, and they run away.

**The margin's elastic response.** An infinite 2D elastic sheet of shear modulus ``mu``
(nN/um) around a circular hole of radius ``R`` answers a radial displacement ``u`` of the
hole's edge with the traction ``-2 mu u / R`` per unit length (the Lame solution
``u ~ 1/r`` is a pure shear, so the bulk modulus does not enter). The rim's vertical edge
``i`` at distance ``r_i`` from the axis, with a share ``l_i`` of the rim's length (half of
its two basal vertex-polygon edges), gets the spring ``k_i = 2 mu l_i / r_i`` on the radial
displacement of its basal vertex, which its apical vertex shares (nodes inside the edge
follow the two through the slaved parametrisation, with offsets of their own):
``W_springs = sum_i k_i / 2 ((x_i - X_i) . e_r,i)^2``. The nodes between the vertical edges
carry no spring of their own: they follow the edges through the rim faces, loaded by the
margin's forces above (a spring on each node would pin the rim faces' interiors to their
reference radius while the edges move).

Then the patch behaves as if it were embedded in an unbounded margin of the same tissue,
which is what makes the crypt's tractions independent of where the patch ends.
Parameters read at call time (nN/um): ``rim_shear_modulus`` (``mu``) and the margin's
tensions ``rim_apical``, ``rim_basal``, ``rim_lateral`` (``g_a, g_b, g_l``).
"""
from __future__ import annotations

import numpy as np
import torch

from ..mesh import BOUNDARY, Monolayer
from .base import Elements, EnergyTerm

__all__ = ["ElasticRim", "RIM_PARAMS"]

#: the parameters the term reads (nN/um): the margin's shear modulus and its tensions
RIM_PARAMS = ("rim_shear_modulus", "rim_apical", "rim_basal", "rim_lateral")


def _spring_local(xe, X, e, k):
    u = ((xe[:, 0] - X) * e).sum(-1)
    return 0.5 * k * u * u


def _spring_hessian(xe, X, e, k):
    return k[:, None, None] * e[:, :, None] * e[:, None, :]


def _shoelace_local(xe, w):
    a, b = xe[:, 0], xe[:, 1]
    return w * 0.5 * (a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])


def _row_loops(X: np.ndarray, btri: np.ndarray, n: int, height: float, vertex_xy: np.ndarray):
    """Oriented edges of the rim's horizontal rows and of their vertical-edge polygons.

    ``btri`` (B, 3): the rim faces' triangles; their nodes lie on rows ``k = round(z n / h)``.
    Returns ``(edges (E, 2), row (E,), sign (E,), polygon (E,) bool)``: an edge of row ``k``
    (``polygon`` False) or of the polygon of row ``k``'s nodes on vertical rim edges
    (``polygon`` True), with ``sign`` (+1 or -1) making its loop's shoelace sum the enclosed
    area at the reference.
    """
    from scipy.spatial import cKDTree

    row = np.rint(X[:, 2] * n / height).astype(np.int64)
    out = {}
    for a_, b_, c_ in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        a, b, c = btri[:, a_], btri[:, b_], btri[:, c_]
        flat = row[a] == row[b]
        up = flat & (row[c] > row[a])
        down = flat & (row[c] < row[a])
        for u, v in zip(a[up], b[up]):
            out[(int(u), int(v))] = None
        for u, v in zip(b[down], a[down]):    # the same orientation as from the triangle above
            out[(int(u), int(v))] = None
    e = np.array(sorted(out), dtype=np.int64).reshape(-1, 2)
    tree = cKDTree(vertex_xy)
    d, _ = tree.query(X[:, :2])
    on_edge = d < 1e-6 * max(height, 1.0)
    succ = dict(zip(e[:, 0].tolist(), e[:, 1].tolist()))
    poly = []
    for u in np.unique(e[:, 0]):
        if not on_edge[u]:
            continue
        v = succ[int(u)]
        while not on_edge[v]:
            v = succ[v]
        poly.append((int(u), int(v)))
    pe = np.array(poly, dtype=np.int64).reshape(-1, 2)
    edges = np.concatenate([e, pe])
    is_poly = np.concatenate([np.zeros(len(e), bool), np.ones(len(pe), bool)])
    r = row[edges[:, 0]]
    if (row[edges[:, 1]] != r).any():
        raise RuntimeError("a rim row edge joins two rows")
    xy = X[edges][:, :, :2]
    cross = 0.5 * (xy[:, 0, 0] * xy[:, 1, 1] - xy[:, 1, 0] * xy[:, 0, 1])
    sign = np.ones(len(edges))
    for k in range(n + 1):
        for pk in (False, True):
            m = (r == k) & (is_poly == pk)
            if not m.any():
                raise RuntimeError(f"the rim has no {'polygon' if pk else 'row'} at height {k}/{n}")
            sign[m] = 1.0 if cross[m].sum() > 0 else -1.0
    return edges, r, sign, is_poly


class ElasticRim(EnergyTerm):
    """Surroundings of a radially sliding rim: the margin's membranes, walls and pressure at
    the rim, and the radial springs of its elastic response (module docstring). ``X`` (N, 3):
    the rim's reference positions (um)."""

    hessian_from_elements = True
    name = "rim"

    def __init__(self, mono: Monolayer, X=None, device=None, dtype=torch.float64):
        X = np.asarray(mono.X if X is None else X, dtype=np.float64)
        tri, kind = np.asarray(mono.tri), np.asarray(mono.face_kind)[np.asarray(mono.tri_face)]
        t = lambda a, dt=dtype: torch.as_tensor(np.array(a), dtype=dt, device=device)
        btri = tri[kind == BOUNDARY]
        self.width, self.height = float(mono.width), float(mono.height)
        n = int(mono.n)
        base_kind = np.asarray(mono.face_kind)[np.asarray(mono.tri_face)[
            np.searchsorted(np.asarray(mono.tri_parent), np.arange(len(mono.base_tri)))]]
        corners = np.unique(np.asarray(mono.base_tri)[base_kind == BOUNDARY])
        edges, row, sign, poly = _row_loops(X, btri, n, self.height, X[corners, :2])
        c = np.where((row == 0) | (row == n), 0.5 / n, 1.0 / n)
        self.edges = t(edges, torch.int64)
        # per-edge weights of the four loads: W = sum_e (P h w_P - g_a w_a - g_b w_b - f_w w_w) shoelace_e
        self.w_pressure = t(np.where(~poly, c * sign, 0.0) * self.height)
        self.w_apical = t(np.where(~poly & (row == n), sign, 0.0))
        self.w_basal = t(np.where(~poly & (row == 0), sign, 0.0))
        self.w_walls = t(np.where(poly, c * sign, 0.0))
        # springs on the basal vertices of the rim's vertical edges, which carry the radial
        # coordinate of the whole edge (cryptinfer.solver.slaved): l_i is half of the basal
        # vertex polygon's two edges at vertex i
        pe = edges[poly & (row == 0)]
        seg = np.linalg.norm(X[pe[:, 0], :2] - X[pe[:, 1], :2], axis=1)
        share = np.zeros(len(X))
        np.add.at(share, pe[:, 0], 0.5 * seg)
        np.add.at(share, pe[:, 1], 0.5 * seg)
        col = np.nonzero(share > 0)[0]
        r = np.linalg.norm(X[col, :2], axis=1)
        er = np.zeros((len(col), 3))
        er[:, :2] = X[col, :2] / r[:, None]
        self.nodes = t(col[:, None], torch.int64)
        self.X, self.e = t(X[col]), t(er)
        self.geom = t(2.0 * share[col] / r)              # k_i / mu (1)
        self.radius_um = float(r.mean())

    # -- the margin's forces -----------------------------------------------------------------
    def margin_loads(self, params) -> dict:
        """The margin's loads from its tensions (nN/um): ``apical``, ``basal`` (membrane pulls
        per unit length), ``pressure`` ``P = 4 g_l / w`` (nN/um^2), ``walls``
        ``f_w = 2 g_l h / w`` (per unit length) and ``tension``, their uniform sum
        ``g_a + g_b + f_w - P h`` (per unit length, outward)."""
        ga, gb, gl = (params[k] for k in ("rim_apical", "rim_basal", "rim_lateral"))
        P = 4.0 * gl / self.width
        fw = 2.0 * gl * self.height / self.width
        return {"apical": ga, "basal": gb, "pressure": P, "walls": fw, "tension": ga + gb + fw - P * self.height}

    def enclosed_area(self, x: torch.Tensor) -> torch.Tensor:
        """Area enclosed by the rim's vertex polygons, averaged over its rows, projected on z = 0 (um^2)."""
        return _shoelace_local(x[self.edges], self.w_walls).sum()

    def _k(self, params):
        return torch.as_tensor(params["rim_shear_modulus"], dtype=self.X.dtype, device=self.X.device) * self.geom

    def elements(self, x, params):
        m = self.margin_loads(params)
        T = lambda v: torch.as_tensor(v, dtype=x.dtype, device=x.device)
        w = (T(m["pressure"]) * self.w_pressure - T(m["apical"]) * self.w_apical - T(m["basal"]) * self.w_basal
             - T(m["walls"]) * self.w_walls)
        return [Elements(self.nodes, _spring_local, (self.X, self.e, self._k(params)), hessian=_spring_hessian),
                Elements(self.edges, _shoelace_local, (w,))]

    def energy(self, x, params):
        return sum(el.fn(x[el.idx], *el.args).sum() for el in self.elements(x, params))
