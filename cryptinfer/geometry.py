"""Pure geometric functions of node positions (torch, differentiable, any device/dtype).

All functions take positions ``x`` of shape (N, 3) (micrometres in scenes) and integer
index tensors; nothing is cached between calls. Within one energy evaluation the terms that
read the same triangles share their corner gathers, edge vectors and cross products through
a :class:`TriangleGeometry` (one gather per corner instead of one per term and corner: in the
gradient and in every double-backward HVP, each gather costs a scatter).
"""
from __future__ import annotations

import torch

__all__ = ["triangle_vectors", "triangle_cross", "triangle_areas", "triangle_normals",
           "signed_tet_volumes", "cell_volumes", "edge_lengths", "volume_gradient_coo",
           "TriangleGeometry"]


def triangle_vectors(x: torch.Tensor, tri: torch.Tensor):
    """Corner positions ``(x0, x1, x2)``, each (T, 3), of the triangles ``tri`` (T, 3)."""
    return x.index_select(0, tri[:, 0]), x.index_select(0, tri[:, 1]), x.index_select(0, tri[:, 2])


class TriangleGeometry:
    """Per-evaluation memo of triangle quantities of one ``x`` (N, 3), shared by energy terms.

    :class:`~cryptinfer.energy.Energy` makes one for every evaluation and hands it to the
    terms that declare ``shares_geometry``; a term called on its own makes its own. Every
    quantity is computed once per index tensor ``tri`` (T, 3) (identified by object, so
    terms must pass the topology's tensor itself) and stays differentiable:

    * :meth:`corners` ``(x0, x1, x2)``, each (T, 3);
    * :meth:`edges` ``(d1, d2) = (x1 - x0, x2 - x0)``;
    * :meth:`cross` ``d1 x d2`` (T, 3): twice the area times the unit normal;
    * :meth:`areas` (T,) ``|d1 x d2| / 2``.
    """

    def __init__(self, x: torch.Tensor):
        self.x = x
        self._memo = {}

    def _get(self, what, tri, make):
        key = (what, id(tri))
        hit = self._memo.get(key)
        if hit is not None and hit[0] is tri:
            return hit[1]
        val = make()
        self._memo[key] = (tri, val)
        return val

    def corners(self, tri: torch.Tensor):
        return self._get("corners", tri, lambda: triangle_vectors(self.x, tri))

    def edges(self, tri: torch.Tensor):
        def make():
            x0, x1, x2 = self.corners(tri)
            return x1 - x0, x2 - x0
        return self._get("edges", tri, make)

    def cross(self, tri: torch.Tensor) -> torch.Tensor:
        return self._get("cross", tri, lambda: torch.linalg.cross(*self.edges(tri), dim=-1))

    def areas(self, tri: torch.Tensor) -> torch.Tensor:
        return self._get("areas", tri, lambda: 0.5 * torch.linalg.vector_norm(self.cross(tri), dim=-1))


def triangle_cross(x: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """(T, 3) ``(x1 - x0) x (x2 - x0)``: twice the area times the unit normal (right-hand winding)."""
    return TriangleGeometry(x).cross(tri)


def triangle_areas(x: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """(T,) triangle areas (length^2)."""
    return TriangleGeometry(x).areas(tri)


def triangle_normals(x: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """(T, 3) unit normals by the right-hand rule of the winding."""
    c = triangle_cross(x, tri)
    return c / torch.linalg.vector_norm(c, dim=-1, keepdim=True)


def signed_tet_volumes(x: torch.Tensor, tri: torch.Tensor,
                       geo: TriangleGeometry | None = None) -> torch.Tensor:
    """(T,) signed volume ``x0 . (x1 x x2) / 6`` of the tetrahedron (origin, triangle).

    Computed as ``x0 . ((x1 - x0) x (x2 - x0)) / 6`` (the same number: the extra terms are
    triple products with a repeated vector), which shares the cross product with the areas.
    """
    geo = TriangleGeometry(x) if geo is None else geo
    return (geo.corners(tri)[0] * geo.cross(tri)).sum(-1) / 6.0


def cell_volumes(x: torch.Tensor, tri: torch.Tensor, tri_cells: torch.Tensor,
                 tri_sign: torch.Tensor, n_cells: int,
                 geo: TriangleGeometry | None = None) -> torch.Tensor:
    """(C,) cell volumes by the divergence theorem over each cell's closed boundary.

    ``tri_cells`` (T, 2) are the owning cells (``-1``: none) and ``tri_sign`` (T, 2) the
    orientation of the triangle relative to each owner's outward normal. The result is
    independent of the origin for closed cell boundaries (translation invariant). ``geo``:
    a shared :class:`TriangleGeometry` of ``x`` (optional).
    """
    v = signed_tet_volumes(x, tri, geo)
    V = torch.zeros(n_cells + 1, dtype=x.dtype, device=x.device)
    cells = torch.where(tri_cells < 0, n_cells, tri_cells)
    V = V.index_add(0, cells[:, 0], v * tri_sign[:, 0].to(x.dtype))
    V = V.index_add(0, cells[:, 1], v * tri_sign[:, 1].to(x.dtype))
    return V[:n_cells]


def edge_lengths(x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(E,) lengths of the edges ``edges`` (E, 2)."""
    return torch.linalg.vector_norm(x[edges[:, 1]] - x[edges[:, 0]], dim=-1)


def volume_gradient_coo(x: torch.Tensor, tri: torch.Tensor, tri_cells: torch.Tensor,
                        tri_sign: torch.Tensor):
    """Sparse gradient of the cell volumes, ``dV_c / dx_{i,d}``, in COO form.

    Returns ``(cell, dof, value)`` 1D tensors; entries for the same (cell, dof) must be
    summed. ``dof = 3 * node + d``. Uses ``d(x0 . x1 x x2)/dx0 = x1 x x2`` and cyclic.
    """
    x0, x1, x2 = triangle_vectors(x, tri)
    g = torch.stack([torch.linalg.cross(x1, x2, dim=-1), torch.linalg.cross(x2, x0, dim=-1),
                     torch.linalg.cross(x0, x1, dim=-1)], dim=1) / 6.0  # (T, 3, 3)
    dof = (3 * tri[:, :, None] + torch.arange(3, device=x.device)).reshape(len(tri), 9)
    cells, vals, dofs = [], [], []
    for k in range(2):
        ok = tri_cells[:, k] >= 0
        s = tri_sign[ok, k].to(x.dtype)[:, None]
        cells.append(tri_cells[ok, k][:, None].expand(-1, 9).reshape(-1))
        dofs.append(dof[ok].reshape(-1))
        vals.append((g[ok].reshape(-1, 9) * s).reshape(-1))
    return torch.cat(cells), torch.cat(dofs), torch.cat(vals)
