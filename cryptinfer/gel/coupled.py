"""The tissue bonded to a neo-Hookean gel: one energy over the tissue and gel nodes together.

Joint positions ``x`` (N_t + G, 3): the tissue's ``N_t`` nodes first (its basal nodes are
the gel's top surface, node for node), then the gel's own nodes
(:mod:`cryptinfer.gel.mesh`). The energy is ``W_tissue(x) + W_gel(x)``, both evaluated on the
same vector, so the coupling is exact (no interpolation, no penalty).

Constraints (:meth:`TissueOnGel.dofs`): the tissue's rim (its outer lateral boundary
nodes) is clamped, or, where the gel extends beyond the patch (``margin > 0``), slides
radially (``rim = "elastic"`` or ``"sliding"``: held azimuthally, free along ``e_r`` and
``z``, its vertical edges upright; the rim's basal nodes move with the gel's surface, the
:class:`~cryptinfer.energy.rim.ElasticRim` term of an elastic-rim model holds it); the gel's
bottom is fixed; the gel's lateral sides are either ``"fixed"`` or on ``"rollers"``
(horizontal displacement held, free to slide vertically).

The gel margin: a block that ends under the patch's rim is a gel as wide as the patch, so
a larger patch is also a wider, less confined gel. With ``margin`` the gel's top extends
beyond the rim by that width as a traction-free surface (the surrounding tissue, in its
stress-free reference state, loads it with nothing), triangulated by
:func:`~cryptinfer.gel.mesh.margin_triangulation` and extruded with the rest; its nodes are
gel nodes of their own, numbered after the tissue's.

Unknowns of the relaxation (:meth:`TissueOnGel.reduced_dofs`): the tissue's slaved
parametrisation (:mod:`cryptinfer.solver.slaved`) except at the interface, where every
basal node keeps its three coordinates (the gel's elasticity decides where it sits
tangentially), and every free gel coordinate.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from ..energy import Energy
from ..traction import basal_triangles
from ..solver.dofs import DofMap
from ..solver.slaved import LinearDofs, slaved_dofs
from .energy import NeoHookean, lame
from .mesh import GelMesh, boundary_loop, extrude_gel, margin_triangulation, mean_edge

__all__ = ["TissueOnGel", "SIDES", "GEL_RIMS"]

SIDES = ("rollers", "fixed")
#: the tissue's rim conditions in the joint solve (rollers and a free rim exist on the rigid substrate only)
GEL_RIMS = ("clamped", "elastic", "sliding")


class TissueOnGel:
    """A :class:`~cryptinfer.model.VertexModel` on a gel block extruded from its basal faces.

    Parameters
    ----------
    model : the tissue model (its energy terms are reused unchanged).
    thickness, layers, grading : gel block (um; see :func:`~cryptinfer.gel.mesh.layer_depths`).
    isotropic_top : where ``grading`` would make the top layer thinner than the mean edge of
        the tissue's basal triangles (``interface_edge``, um), lower the grading so that the
        top layer is that thick, or uniform layers where even they are thinner (its elements
        then close to isotropic; flat ones need more CG iterations per Newton step,
        docs/benchmarks.md); ``False`` keeps ``grading``.
    sides : "rollers" (default) or "fixed".
    volumetric : "nodal" (default, locking-free) or "element" (:class:`NeoHookean`).
    x_start : (N_t, 3) tissue positions whose basal nodes (on ``z = 0``) define the gel's
        stress-free top surface; default: the flat reference monolayer. Passing the
        rigid-substrate equilibrium makes the gel stress-free in that state, so that as
        ``E -> inf`` the joint equilibrium tends to the rigid-substrate one (on which the
        basal nodes slide freely; a gel bonded to the flat reference would instead tend to a
        no-slip substrate).
    margin : width (um) of the gel beyond the patch's rim (module docstring); 0 ends the gel
        under the rim.
    rim : one of :data:`GEL_RIMS` (module docstring); ``"elastic"`` and ``"sliding"`` need
        ``margin > 0`` (the rim's basal nodes are then gel surface nodes, not gel sides).

    Exposes the interface :func:`~cryptinfer.solver.relax` uses: ``energy`` (tissue + gel),
    ``regulariser`` (tissue only), ``mono``, ``n_nodes``, ``x0()``, ``volumes(x)``,
    ``reduced_dofs(x, dofs)``, ``quality(...)``.
    """

    def __init__(self, model, thickness: float, layers: int, grading: float = 1.5, sides: str = "rollers",
                 volumetric: str = "nodal", x_start=None, margin: float = 0.0, rim: str = "clamped",
                 isotropic_top: bool = True):
        if sides not in SIDES:
            raise ValueError(f"sides must be one of {SIDES}, got {sides!r}")
        if rim not in GEL_RIMS:
            raise ValueError(f"rim must be one of {GEL_RIMS} on a gel, got {rim!r}")
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a width >= 0 (um), got {margin!r}")
        if rim != "clamped" and margin <= 0:
            raise ValueError(f"rim = {rim!r} on a gel needs a gel margin beyond the rim (margin > 0): a gel that ends "
                             "under the rim holds the rim's basal nodes on its sides")
        self.tissue, self.mono = model, model.mono
        self.device, self.dtype, self.sides = model.device, model.dtype, sides
        mono = model.mono
        tri_b = basal_triangles(mono)
        if x_start is None:
            X = np.array(mono.X, dtype=np.float64)
        else:
            X = (x_start.detach().cpu().numpy() if hasattr(x_start, "detach") else np.asarray(x_start)).astype(np.float64)
        if X.shape != (mono.n_nodes, 3):
            raise ValueError(f"x_start must have shape ({mono.n_nodes}, 3), got {X.shape}")
        self.margin, self.rim = float(margin), rim
        self.interface_edge = mean_edge(X, tri_b)
        if margin > 0:
            X_m, tri_m = margin_triangulation(X, boundary_loop(tri_b), margin)
            X, tri_b = np.concatenate([X, X_m]), np.concatenate([tri_b, tri_m])
        self.gel: GelMesh = extrude_gel(X, tri_b, thickness, layers, grading,
                                        min_top=self.interface_edge if isotropic_top else None)
        self.gel_term = NeoHookean(self.gel.tets, self.gel.X, volumetric=volumetric, device=model.device,
                                   dtype=model.dtype)
        self.energy = Energy(list(model.energy.terms) + [self.gel_term])
        self.regulariser = model.regulariser
        self.volume_mode = model.volume_mode

    # -- sizes, positions, parameters ------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return self.gel.n_nodes

    @property
    def n_tissue(self) -> int:
        return self.mono.n_nodes

    def x0(self) -> torch.Tensor:
        """(N_t + M + G, 3) start positions: the tissue at ``x_start`` on the undeformed gel
        (um; ``M`` the margin's top nodes, ``G`` the layers' nodes)."""
        return torch.tensor(np.array(self.gel.X), dtype=self.dtype, device=self.device)

    def params(self, tissue_params: dict, E_kPa: float, nu: float) -> dict:
        """The tissue's parameters plus the gel's Lamé moduli (kPa) from ``E`` (kPa) and ``nu``."""
        lam, mu = lame(float(E_kPa), float(nu))
        t = lambda v: torch.tensor(v, dtype=self.dtype, device=self.device)
        return dict(tissue_params, gel_lam=t(lam), gel_mu=t(mu))

    def volumes(self, x: torch.Tensor) -> torch.Tensor:
        return self.tissue.volumes(x)

    def node_areas(self, x: torch.Tensor) -> torch.Tensor:
        """(N_t + M + G,) the area (um^2) that turns a nodal force into a traction for the
        stopping rule: the tissue's lumped surface areas (:meth:`VertexModel.node_areas`; the
        interface under the patch is the tissue's basal nodes) and, for the gel's own nodes
        (a margin's surface nodes included), ``V_i^(2/3)`` of the lumped
        reference volume ``V_i`` (a quarter of each adjacent tetrahedron's), the area of a
        face of the node's share of the block."""
        Nt = self.n_tissue
        a = torch.zeros(self.n_nodes, dtype=x.dtype, device=x.device)
        a[:Nt] = self.tissue.node_areas(x[:Nt])
        own = self.gel_term.nodes >= Nt
        a[self.gel_term.nodes[own]] = self.gel_term.Va[own].to(x.dtype) ** (2.0 / 3.0)
        return a

    # -- constraints -------------------------------------------------------------------------------
    def dofs(self) -> DofMap:
        """The tissue's rim clamped or sliding radially (``rim``), gel bottom fixed, gel sides
        fixed or on rollers."""
        g, N = self.gel, self.n_nodes
        fixed = np.zeros(N, bool)
        radial = None
        if self.rim == "clamped":
            fixed[: self.n_tissue] = self.mono.boundary
        else:
            radial = np.zeros(N, bool)
            radial[: self.n_tissue] = self.mono.boundary
        fixed |= g.bottom
        held = np.zeros((N, 3), bool)
        if self.sides == "fixed":
            fixed |= g.side
        else:
            held[g.side, :2] = True
        return DofMap.from_masks(N, fixed=fixed, held=held, radial=radial, device=self.device)

    def reduced_dofs(self, x: torch.Tensor, dofs: DofMap) -> LinearDofs:
        """Slaved tissue coordinates with full interface nodes, plus every free gel DOF."""
        Nt, N = self.n_tissue, self.n_nodes
        fixed = np.zeros(Nt, bool) if dofs.fixed is None else dofs.fixed[:Nt]
        held_t = (dofs.dof_to_free[: 3 * Nt] < 0).reshape(Nt, 3).any(1)
        if (held_t & ~fixed).any():
            raise ValueError("reduced_dofs: tissue nodes with some (not all) coordinates held are not supported "
                             f"(nodes {np.nonzero(held_t & ~fixed)[0][:5].tolist()}...); fix them fully")
        radial = None if dofs.radial is None else dofs.radial[:Nt]
        lt = slaved_dofs(self.mono, x[:Nt], fixed=fixed, full=self.mono.basal, radial=radial)
        free_g = dofs.dof_to_free[3 * Nt:] >= 0
        idx = np.nonzero(free_g)[0]
        Bg = sp.csr_matrix((np.ones(len(idx)), (idx, np.arange(len(idx)))), shape=(3 * (N - Nt), len(idx)))
        out = LinearDofs(sp.block_diag([lt.B, Bg], format="csr"), N, x.dtype, x.device)
        out.derivative_parts = lt.derivative_parts   # the tissue block: first nodes, first columns
        return out

    def quality(self, x, x_init, area_tol: float = 1e-3, edge_tol: float = 1e-2) -> dict:
        """Tissue degeneracy report (:func:`~cryptinfer.model.mesh_quality`) plus the gel's
        smallest ``J`` over its tetrahedra (``gel_min_J``; ``<= 0`` would be inverted)."""
        from ..model import mesh_quality
        q = mesh_quality(self.mono, x[: self.n_tissue], x_init[: self.n_tissue], area_tol, edge_tol)
        with torch.no_grad():
            Jm1, _ = self.gel_term._jm1(x)
            q["gel_min_J"] = float(1.0 + Jm1.min())
        return q
