"""A vertex model: a monolayer, the energy terms its effects call for, and its constraints.

Only what is asked for is built: ``line_tension=False`` adds no line-tension term, and the
energy breakdown lists exactly the terms in :attr:`VertexModel.energy`.
"""
from __future__ import annotations

import numpy as np
import torch

from .energy import Energy, LineTension, MembraneRegulariser, SurfaceTension, Topology, VolumePenalty
from .geometry import cell_volumes, edge_lengths, triangle_areas, triangle_normals
from .mesh import APICAL, BASAL, FACE_KIND_NAMES, Monolayer
from .solver.dofs import DofMap
from .solver.slaved import slaved_dofs

__all__ = ["VertexModel", "mesh_quality", "collapse_mechanism", "RIMS"]

#: boundary conditions of the patch's outer rim on a rigid substrate
RIMS = ("clamped", "rollers", "elastic", "sliding", "free")


class VertexModel:
    """Energy ``W`` of a monolayer (docs/physics.md §2) and its constraints.

    Parameters
    ----------
    mono : the triangulated monolayer (reference geometry ``mono.X`` in um).
    line_tension : add the junction line-tension term.
    volume : "penalty" (``kappa/2 (V - V0)^2``) or "augmented" (augmented Lagrangian: the
        same term plus ``lambda (V - V0)``, with ``lambda`` updated by :func:`relax`).
    elastic_rim : add the :class:`~cryptinfer.energy.rim.ElasticRim` term (the surrounding
        tissue's springs and tension on a radially sliding rim; ``rim="elastic"``).
    device, dtype : where the tensors live (float64 default; float32 selectable).
    """

    def __init__(self, mono: Monolayer, *, line_tension: bool = False, volume: str = "penalty",
                 elastic_rim: bool = False, device=None, dtype=torch.float64):
        if volume not in ("penalty", "augmented"):
            raise ValueError(f"volume must be 'penalty' or 'augmented', got {volume!r}")
        self.mono, self.device, self.dtype, self.volume_mode = mono, device, dtype, volume
        self.topo = Topology.from_monolayer(mono, device)
        terms = [SurfaceTension(self.topo), VolumePenalty(self.topo)]
        if line_tension:
            terms.append(LineTension(self.topo))
        if elastic_rim:
            from .energy.rim import ElasticRim
            terms.append(ElasticRim(mono, device=device, dtype=dtype))
        self.energy = Energy(terms)
        self.regulariser = MembraneRegulariser(self.topo)

    # -- positions and parameters ----------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return self.mono.n_nodes

    def x0(self) -> torch.Tensor:
        """(N, 3) reference positions as a tensor of the model's dtype/device."""
        return torch.tensor(np.array(self.mono.X), dtype=self.dtype, device=self.device)

    def volumes(self, x: torch.Tensor) -> torch.Tensor:
        """(C,) cell volumes (um^3)."""
        t = self.topo
        return cell_volumes(x, t.tri, t.tri_cells, t.tri_sign, t.n_cells)

    def node_areas(self, x: torch.Tensor) -> torch.Tensor:
        """(N,) lumped nodal areas (um^2) over every triangle of every face at positions ``x``
        (N, 3): ``A_i = sum over triangles t containing i of |t| / 3``. A nodal force (nN)
        divided by ``A_i`` is a traction (nN/um^2 = kPa), the unit of the stopping rule
        ``traction_tol`` (:func:`~cryptinfer.solver.relax`)."""
        with torch.no_grad():
            a = triangle_areas(x, self.topo.tri) / 3.0
            return torch.zeros(x.shape[0], dtype=x.dtype, device=x.device).index_add_(
                0, self.topo.tri.reshape(-1), a.repeat_interleave(3))

    def uniform_gamma(self, value: float) -> torch.Tensor:
        """(F, 2) tensions with every (face, owner) equal to ``value``."""
        return torch.full((self.mono.n_faces, 2), float(value), dtype=self.dtype, device=self.device)

    def params(self, gamma, kappa: float, V0=None, line_tension=None, rim_shear_modulus=None,
               rim_tensions=None) -> dict:
        """Validated parameter mapping for :attr:`energy`.

        gamma : (F, 2) tensions per (face, owner) (nN/um); kappa : volume modulus (nN/um^5);
        V0 : (C,) target volumes (default: the reference volumes); line_tension : (E,) or
        scalar (nN), required iff the model has the line-tension term; rim_shear_modulus (nN/um),
        rim_tensions ``(apical, basal, lateral)`` (nN/um, lateral per owner): the surrounding
        margin's 2D shear modulus and tensions, required iff the model has the elastic-rim
        term (:class:`~cryptinfer.energy.rim.ElasticRim`).
        """
        F, C = self.mono.n_faces, self.mono.n_cells
        gamma = torch.as_tensor(gamma, dtype=self.dtype, device=self.device)
        if gamma.shape != (F, 2):
            raise ValueError(f"gamma must have shape (n_faces, 2) = ({F}, 2), got {tuple(gamma.shape)}")
        if not torch.isfinite(gamma).all():
            raise ValueError("gamma contains NaN or inf")
        if not np.isfinite(kappa) or kappa <= 0:
            raise ValueError(f"kappa must be positive and finite, got {kappa!r}")
        if V0 is None:
            V0 = self.volumes(self.x0()).detach()
        V0 = torch.as_tensor(V0, dtype=self.dtype, device=self.device)
        if V0.shape != (C,) or not torch.isfinite(V0).all() or (V0 <= 0).any():
            raise ValueError(f"V0 must be ({C},) positive finite volumes, got shape {tuple(V0.shape)}")
        p = {"gamma": gamma, "kappa": torch.tensor(float(kappa), dtype=self.dtype, device=self.device), "V0": V0}
        if self.volume_mode == "augmented":
            p["vol_multiplier"] = torch.zeros(C, dtype=self.dtype, device=self.device)
        if "line_tension" in self.energy.names:
            if line_tension is None:
                raise ValueError("the model has line tension on: give line_tension (scalar or (E,))")
            lt = torch.as_tensor(line_tension, dtype=self.dtype, device=self.device)
            p["line_tension"] = lt.expand(len(self.mono.edges)).clone() if lt.ndim == 0 else lt
            if p["line_tension"].shape != (len(self.mono.edges),):
                raise ValueError(f"line_tension must be scalar or ({len(self.mono.edges)},)")
        elif line_tension is not None:
            raise ValueError("line_tension given but the model was built without the line-tension term")
        if "rim" in self.energy.names:
            if rim_shear_modulus is None or rim_tensions is None:
                raise ValueError("the model has an elastic rim: give rim_shear_modulus and rim_tensions "
                                 "(apical, basal, lateral) in nN/um")
            tens = tuple(rim_tensions)
            if len(tens) != 3:
                raise ValueError(f"rim_tensions must be (apical, basal, lateral), got {rim_tensions!r}")
            vals = [rim_shear_modulus, *tens]
            for k, v in zip(("rim_shear_modulus", "rim_apical", "rim_basal", "rim_lateral"), vals):
                f = float(v)
                if not np.isfinite(f) or f < 0:
                    raise ValueError(f"{k} must be finite and >= 0, got {v!r}")
                p[k] = v if isinstance(v, torch.Tensor) else torch.tensor(f, dtype=self.dtype, device=self.device)
        elif rim_shear_modulus is not None or rim_tensions is not None:
            raise ValueError("rim parameters given but the model was built without the elastic-rim term")
        return p

    # -- constraints -----------------------------------------------------------------------
    def free_dofs(self) -> DofMap:
        """Every DOF free (a cell in suspension)."""
        return DofMap.from_masks(self.mono.n_nodes, device=self.device)

    def rigid_substrate_dofs(self, fix_boundary: bool = True, rim: str = "clamped") -> DofMap:
        """Basal nodes held at z = 0 (sliding in x, y) and the outer rim (the nodes of the
        patch's outer lateral faces) held by ``rim``:

        * ``"clamped"``: every rim node fixed;
        * ``"rollers"``: rim nodes held in x and y and free in z (the surrounding tissue
          keeps the rim in place in the plane but lets it rise or sink; basal rim nodes are
          then fixed, since they are also on the substrate);
        * ``"elastic"`` and ``"sliding"``: rim nodes held azimuthally (around the crypt axis,
          the z axis) and free radially and in z (basal rim nodes radially only; needs the
          slaved parametrisation, in which each vertical rim edge stays upright: its apical
          vertex shares the basal vertex's radial coordinate). With ``"elastic"`` the model's
          :class:`~cryptinfer.energy.rim.ElasticRim` term holds the rim as the surrounding
          tissue would; ``"sliding"`` alone leaves it free to slide;
        * ``fix_boundary=False`` (or ``rim="free"``): the rim is free.
        """
        if rim not in RIMS:
            raise ValueError(f"rim must be one of {RIMS}, got {rim!r}")
        b, n = self.mono.boundary, self.mono.n_nodes
        if not fix_boundary or rim == "free":
            return DofMap.from_masks(n, pinned_z=self.mono.basal, device=self.device)
        if rim in ("sliding", "elastic"):
            return DofMap.from_masks(n, pinned_z=self.mono.basal, radial=b, device=self.device)
        if rim == "rollers":
            return DofMap.from_masks(n, fixed=b & self.mono.basal, pinned_z=self.mono.basal, held_xy=b,
                                     device=self.device)
        return DofMap.from_masks(n, fixed=b, pinned_z=self.mono.basal, device=self.device)


    def reduced_dofs(self, x: torch.Tensor, dofs: DofMap):
        """The slaved parametrisation around ``x`` under the constraints of ``dofs``."""
        return slaved_dofs(self.mono, x, dofs.fixed, dofs.pinned_z, held_xy=dofs.held_xy, radial=dofs.radial)

    def quality(self, x, x_init, area_tol: float = 1e-3, edge_tol: float = 1e-2) -> dict:
        """Degeneracy report of the tissue mesh (:func:`mesh_quality`)."""
        return mesh_quality(self.mono, x, x_init, area_tol, edge_tol)


def mesh_quality(mono: Monolayer, x: torch.Tensor, x_init: torch.Tensor, area_tol: float = 1e-3,
                 edge_tol: float = 1e-2) -> dict:
    """Degeneracy report of the triangulation at ``x`` relative to ``x_init``.

    Returns min triangle area ratio and min edge length ratio (current / initial), the
    number of triangles whose normal reversed against ``x_init``, and the cells and faces
    that own a triangle with area ratio below ``area_tol`` or an edge with length ratio below
    ``edge_tol`` (collapsed); the shortest cell junctions (:func:`junction_ratios`); and,
    against the undeformed monolayer, the smallest apical or basal face area ratio
    (``min_face_area_ratio``) and the faces below :data:`CONSTRICTED_FACE`
    (``constricted_faces``, ``constricted_cells``, ``constricted_face_kinds``,
    ``constricted_face_ratios``; :func:`constricted_faces`); and, where something collapsed,
    what the cells were doing (``collapse_mechanism``, ``collapse_at_rim``, ``collapse_reason``;
    :func:`collapse_mechanism`; ``""`` and False otherwise).
    """
    tri = torch.tensor(np.array(mono.tri), device=x.device)
    with torch.no_grad():
        a = triangle_areas(x, tri)
        ar = (a / triangle_areas(x_init, tri)).cpu().numpy()
        e = torch.cat([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        er = (edge_lengths(x, e) / edge_lengths(x_init, e)).cpu().numpy().reshape(3, -1).min(0)
        flip = ((triangle_normals(x, tri) * triangle_normals(x_init, tri)).sum(-1) <= 0).cpu().numpy()
    ar = np.where(np.isfinite(ar), ar, 0.0)
    er = np.where(np.isfinite(er), er, 0.0)
    bad = (ar < area_tol) | (er < edge_tol)
    faces = np.unique(mono.tri_face[bad])
    cells = np.unique(mono.face_cells[faces].ravel())
    cells = cells[cells >= 0]
    pairs, kinds, jr = junction_ratios(mono, x, x_init)
    short = np.argsort(jr)[:6]
    short = short[jr[short] < SHRUNK_JUNCTION]
    fk, ff, fr = constricted_faces(mono, x, tri_areas=a)
    q = {
        "min_area_ratio": float(ar.min()), "min_edge_ratio": float(er.min()), "n_flipped": int(flip.sum()),
        "collapsed": bool(bad.any()), "collapsed_faces": faces.tolist(), "collapsed_cells": cells.tolist(),
        "collapsed_face_kinds": sorted({FACE_KIND_NAMES[k] for k in mono.face_kind[faces]}),
        "min_junction_ratio": float(jr.min()) if len(jr) else 1.0,
        "shrunk_junctions": pairs[short].tolist(),
        "shrunk_junction_kinds": [FACE_KIND_NAMES[k] for k in kinds[short]],
        "shrunk_junction_ratios": jr[short].tolist(),
        "min_face_area_ratio": float(fr.min()) if len(fr) else 1.0,
        "constricted_faces": ff.tolist(), "constricted_cells": mono.face_cells[ff, 0].tolist(),
        "constricted_face_kinds": [FACE_KIND_NAMES[k] for k in fk], "constricted_face_ratios": fr[:len(ff)].tolist(),
    }
    kind, at_rim, reason = collapse_mechanism(mono, q) if q["collapsed"] else ("", False, "")
    q.update(collapse_mechanism=kind, collapse_at_rim=at_rim, collapse_reason=reason)
    return q


#: the collapse mechanisms :func:`collapse_mechanism` tells apart
COLLAPSE_MECHANISMS = ("extrusion", "intercalation", "mesh")


def collapse_mechanism(mono: Monolayer, quality: dict) -> tuple[str, bool, str]:
    """What the cells of a collapsed mesh were doing, from a :func:`mesh_quality` report.

    Returns ``(kind, at_rim, reason)``; ``kind`` is one of :data:`COLLAPSE_MECHANISMS`, in
    this order of precedence (docs/robustness.md, "The failures and their mechanisms"):

    * ``"extrusion"``: an apical or basal face of a collapsed cell is below
      :data:`CONSTRICTED_FACE` of its area in the undeformed monolayer, its junctions
      shrinking together: the cell is being squeezed out of that surface, which the fixed
      topology cannot follow;
    * ``"intercalation"``: a junction of a collapsed cell is below :data:`SHRUNK_JUNCTION` of
      its length while the faces keep their area: the cells are heading for a T1, which the
      fixed topology cannot make;
    * ``"mesh"``: neither: the cells keep their shape and only triangles inside faces
      degenerated, an artefact of the discretisation, not of the tissue.

    ``at_rim``: every collapsed cell is on the patch's outermost ring (a boundary face), where
    the pattern or the load reaches the rim. ``reason`` says all that in a sentence naming the
    cells, the surface and the fraction left.
    """
    cells = set(quality["collapsed_cells"])
    faces = [(c, k, r) for c, k, r in zip(quality["constricted_cells"], quality["constricted_face_kinds"],
                                           quality["constricted_face_ratios"]) if c in cells]
    junctions = [(p, k, r) for p, k, r in zip(quality["shrunk_junctions"], quality["shrunk_junction_kinds"],
                                              quality["shrunk_junction_ratios"]) if set(p) & cells]
    if faces:
        kind = "extrusion"
        items = ", ".join(f"cell {c}'s {k} face at {100 * r:.2g}% of its area" for c, k, r in faces)
        reason = f"extrusion ({items}): the cell leaves that surface, which the fixed topology cannot follow"
    elif junctions:
        kind = "intercalation"
        items = ", ".join(f"{k} {tuple(p)} at {100 * r:.2g}%" for p, k, r in junctions)
        reason = ("intercalation: cell junctions head for a T1, which the fixed topology cannot make "
                  f"(cells, length left: {items})")
    else:
        kind = "mesh"
        reason = (f"a mesh artefact: no cell junction below {100 * SHRUNK_JUNCTION:g}% of its length and no "
                  f"apical or basal face below {100 * CONSTRICTED_FACE:g}% of its area, only triangles "
                  "inside faces degenerated (a finer refinement or the slaved parametrisation)")
    at_rim = bool(cells) and cells <= set(mono.rim_cells.tolist())
    if at_rim:
        reason += "; every collapsed cell is on the rim: the pattern or the load reaches it (a larger patch)"
    return kind, at_rim, reason


#: a cell junction shorter than this fraction of its initial length is reported as shrunk
SHRUNK_JUNCTION = 0.1
#: an apical or basal face below this fraction of its area in the undeformed monolayer is
#: reported as constricted (a cell close to leaving that surface: an extrusion)
CONSTRICTED_FACE = 0.01


def face_areas(mono: Monolayer, x: torch.Tensor, tri_areas=None) -> np.ndarray:
    """(F,) float64 area of every face at ``x`` (N, 3), in the unit of ``x`` squared: the sum
    of its triangles' areas (``tri_areas`` (T,) if already computed)."""
    if tri_areas is None:
        with torch.no_grad():
            tri_areas = triangle_areas(x, torch.tensor(np.array(mono.tri), device=x.device))
    a = tri_areas.detach().double().cpu().numpy()
    return np.bincount(mono.tri_face, weights=a, minlength=mono.n_faces)


def constricted_faces(mono: Monolayer, x: torch.Tensor, below: float = CONSTRICTED_FACE, count: int = 6,
                      tri_areas=None):
    """The apical and basal faces whose area at ``x`` (N, 3) is smallest against the
    undeformed monolayer's (:attr:`Monolayer.face_areas_reference`), the reference of the
    whole run (a gel run's own start is the rigid-substrate equilibrium, so its collapse
    check does not see what that relax already shrank). ``tri_areas`` (T,): the triangle
    areas at ``x`` if already computed.

    Returns ``(kinds (k,), faces (k,), ratios (F_ab,))``: the face kinds and indices of the
    at most ``count`` faces below ``below``, smallest first, and every apical and basal
    face's ratio sorted ascending (its first ``k`` entries are those faces').
    """
    fa = face_areas(mono, x, tri_areas)
    ab = np.nonzero((mono.face_kind == APICAL) | (mono.face_kind == BASAL))[0]
    r = fa[ab] / np.maximum(mono.face_areas_reference[ab], 1e-300)
    r = np.where(np.isfinite(r), r, 0.0)
    order = np.argsort(r)
    low = order[:count][r[order[:count]] < below]
    return mono.face_kind[ab[low]], ab[low], r[order]


def _junctions(mono: Monolayer):
    """The junction of every edge: ``(keys (J, 3)`` (kind, cell, cell), ``of_edge (E,))``."""
    cells = np.sort(np.asarray(mono.edge_cells), axis=1)
    keys, of_edge = np.unique(np.column_stack([np.asarray(mono.edge_kind), cells]), axis=0, return_inverse=True)
    return keys, of_edge.reshape(-1)


def _summed_lengths(mono: Monolayer, of_edge: np.ndarray, n: int, *xs: torch.Tensor) -> list[np.ndarray]:
    """(n,) summed edge lengths per junction at each of ``xs`` (one edge index tensor for all)."""
    e = torch.tensor(np.array(mono.edges), device=xs[0].device)
    with torch.no_grad():
        return [np.bincount(of_edge, weights=edge_lengths(x, e).double().cpu().numpy(), minlength=n) for x in xs]


def junction_lengths(mono: Monolayer, x: torch.Tensor):
    """Cell-level junctions and their length at ``x`` (N, 3).

    A junction is the apical or basal polygon edge between two cells: the chain of its ``n``
    sub-edges, whose summed length is measured (a rim cell's edges to the outside, cell
    ``-1``, are grouped into one junction per cell and kind), so that a junction heading for
    a T1 (cell intercalation, which the fixed topology cannot make) shows as a whole,
    whatever its nodes inside do. Returns ``(pairs (J, 2) int64`` (the two cells,
    ascending), ``kinds (J,)`` (APICAL or BASAL), ``lengths (J,))`` float64 (the unit of
    ``x``), in an order fixed by the topology."""
    keys, of_edge = _junctions(mono)
    (lengths,) = _summed_lengths(mono, of_edge, len(keys), x)
    return keys[:, 1:].astype(np.int64), keys[:, 0].astype(np.int64), lengths


def junction_ratios(mono: Monolayer, x: torch.Tensor, x_init: torch.Tensor):
    """Cell-level junctions (:func:`junction_lengths`, in its order) and their length
    relative to ``x_init``. Returns ``(pairs (J, 2) int64, kinds (J,), ratio (J,))`` float64
    (current / initial summed length; 1 where the initial length is 0, 0 where not finite)."""
    keys, of_edge = _junctions(mono)
    s1, s0 = _summed_lengths(mono, of_edge, len(keys), x, x_init)
    ratio = np.where(s0 > 0, s1 / np.where(s0 > 0, s0, 1.0), 1.0)
    ratio = np.where(np.isfinite(ratio), ratio, 0.0)
    return keys[:, 1:].astype(np.int64), keys[:, 0].astype(np.int64), ratio
