"""Laser cuts: ablate the cortex in a region of an equilibrated crypt and predict the recoil.

A cut sets the tension of the triangles whose centroids lie in a region of the apical plane
to a residual fraction of their tension (nearly zero, not zero) and takes **one** relaxation
step from the equilibrium: ``x_1 = argmin W_cut(x) + R(x; x*)``, with ``R`` the fictitious
membrane of the relax (docs/physics.md §3) playing the viscosity. The apical-node
displacement of that step, ``x_1 - x*``, is the predicted recoil-velocity pattern: its
**shape**, not its physical magnitude (the magnitude is set by the chosen viscosity, in
proportion to ``1 / viscosity`` in the linear-response regime).

The pattern is the **in-plane** displacement of the apical nodes (what is seen from above).
Its magnitude is ``1 / viscosity`` to 1% over 2.5-80 (the membrane resists in-plane strain),
and its shape changes by less than 5% of its maximum when the viscosity is halved or doubled
around the default 20 (``tests/test_cuts.py``). The out-of-plane part is reported too, but
the membrane does not resist bending at first order, so it is set by ``W`` alone and does
not scale with the viscosity.

Units: lengths in um; ``viscosity`` is the membrane's shear modulus in units of
``gamma_ref`` (the scene's ``gamma_max``, mN/m). Angles in degrees, counter-clockwise from +x.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from .mesh import APICAL, LATERAL, Monolayer
from .scene.pipeline import relax_options
from .solver import RelaxOptions, relax

__all__ = ["CutRegion", "Recoil", "CutRelaxation", "cut_triangles", "recoil", "recoil_profile", "region_of", "cut_simulation", "SHAPES", "FACES"]

SHAPES = ("segment", "disc")
FACES = ("apical", "apical+lateral")


@dataclass(frozen=True)
class CutRegion:
    """A cut region in the apical plane (um).

    shape : ``"segment"`` (a line of ``length_um`` through ``center_um`` at ``angle_deg``,
        ``width_um`` wide) or ``"disc"`` (radius ``radius_um`` around ``center_um``).
    faces : ``"apical"`` (default: the apical cortex) or ``"apical+lateral"`` (also the
        lateral faces under the region, to ``depth_um`` below the apical surface).
    """

    shape: str = "segment"
    center_um: tuple = (0.0, 0.0)
    angle_deg: float = 0.0
    length_um: float = 12.0
    width_um: float = 1.5
    radius_um: float = 3.0
    faces: str = "apical"
    depth_um: float = 0.0

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"cut shape must be one of {SHAPES}, got {self.shape!r}")
        if self.faces not in FACES:
            raise ValueError(f"cut faces must be one of {FACES}, got {self.faces!r}")
        c = tuple(float(v) for v in self.center_um)
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ValueError(f"center_um must be two finite numbers (um), got {self.center_um!r}")
        object.__setattr__(self, "center_um", c)
        for k in ("length_um", "width_um", "radius_um"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be positive (um), got {v!r}")
        if not (math.isfinite(self.depth_um) and self.depth_um >= 0):
            raise ValueError(f"depth_um must be >= 0 (um), got {self.depth_um!r}")

    @property
    def direction(self) -> np.ndarray:
        """(2,) unit vector along a segment."""
        a = math.radians(self.angle_deg)
        return np.array([math.cos(a), math.sin(a)])

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit normal of a segment (its direction turned by +90 degrees)."""
        t = self.direction
        return np.array([-t[1], t[0]])

    def contains(self, p) -> np.ndarray:
        """(K,) bool: which in-plane points ``p`` (K, 2) um lie in the region."""
        d = np.asarray(p, dtype=np.float64) - np.asarray(self.center_um)
        if self.shape == "disc":
            return np.linalg.norm(d, axis=1) <= self.radius_um
        along, across = d @ self.direction, d @ self.normal
        return (np.abs(along) <= 0.5 * self.length_um) & (np.abs(across) <= 0.5 * self.width_um)


@dataclass(frozen=True)
class CutRelaxation:
    """The relaxation from a cut's first step to the opened cut's equilibrium
    (:func:`relax_after_cut`): ``success``, ``message`` (a collapse names its cells and
    faces), ``x`` (N, 3) um (finite: the last accepted positions), ``n_outer``,
    ``displacement`` (Na, 3) um of the apical nodes from the equilibrium before the cut,
    ``collapsed_cells``."""

    success: bool
    message: str
    x: torch.Tensor
    n_outer: int
    displacement: torch.Tensor
    collapsed_cells: list


@dataclass(frozen=True)
class Recoil:
    """The first relaxation step after a cut (:func:`recoil`).

    ``cut`` (T,) bool: the ablated triangles; ``apical`` (Na,) node indices; ``points``
    (Na, 3) um: the apical nodes before the step; ``recoil`` (Na, 3) um: their displacement in
    the step (the pattern is its in-plane part ``recoil[:, :2]``; its shape is the
    recoil-velocity pattern's, its magnitude scales as 1 / ``viscosity``, see ``note``);
    ``x_step`` (N, 3) um; ``params`` (with the ``tension_factor`` (T,) of the cut);
    ``ok`` and ``message`` of the step; ``viscosity`` (units of ``gamma_ref``, mN/m),
    ``gamma_ref``, ``residual``.
    Filled by :func:`cut_simulation` and the scene's run: ``region``, ``relaxed``
    (:class:`CutRelaxation`, with ``[cut] relax = true``) and ``profile`` (a segment's
    :func:`recoil_profile`).
    """

    cut: np.ndarray
    apical: np.ndarray
    points: torch.Tensor
    recoil: torch.Tensor
    x_step: torch.Tensor
    params: dict
    ok: bool
    message: str
    viscosity: float
    gamma_ref: float
    residual: float
    note: str = ("first-step displacement: the shape of the recoil-velocity pattern, not its physical "
                 "magnitude (which scales as 1 / viscosity)")
    region: CutRegion | None = None
    relaxed: CutRelaxation | None = None
    profile: dict | None = None


def cut_triangles(mono: Monolayer, x: torch.Tensor, region: CutRegion) -> np.ndarray:
    """(T,) bool: the triangles the cut ablates, by their centroids at positions ``x`` (N, 3):
    apical triangles inside the region; with ``faces = "apical+lateral"`` also the internal
    lateral triangles under it whose centroids lie within ``depth_um`` of their face's top."""
    X = x.detach().cpu().numpy().astype(np.float64)
    tri = np.asarray(mono.tri)
    cen = X[tri].mean(1)
    kind = np.asarray(mono.face_kind)[np.asarray(mono.tri_face)]
    inside = region.contains(cen[:, :2])
    mask = inside & (kind == APICAL)
    if region.faces == "apical+lateral":
        top = np.full(mono.n_faces, -np.inf)
        np.maximum.at(top, np.asarray(mono.tri_face), X[tri][:, :, 2].max(1))
        near_top = cen[:, 2] >= top[np.asarray(mono.tri_face)] - region.depth_um
        mask |= inside & (kind == LATERAL) & near_top
    return mask


def recoil(model, params: dict, dofs, x: torch.Tensor, region: CutRegion, residual: float = 1e-3,
           viscosity: float = 20.0, gamma_ref: float | None = None, options: RelaxOptions | None = None) -> Recoil:
    """The first relaxation step after a cut, from the equilibrium ``x`` (N, 3) um.

    Parameters
    ----------
    model, params, dofs : the equilibrium's model, its parameters and constraints.
    region : the cut. residual : tension factor of the cut triangles (``1e-3``: nearly zero;
        1 cuts nothing), in (0, 1].
    viscosity : the step's membrane modulus in units of ``gamma_ref`` (default: the largest
        tension of ``params``).
    options : relax options of the step (its tolerances; ``reg_eta``, ``max_outer`` and
        the retries are set here).

    Returns a :class:`Recoil`.
    """
    if not (0 < residual <= 1):
        raise ValueError(f"residual must lie in (0, 1], got {residual!r}")
    if not (math.isfinite(viscosity) and viscosity > 0):
        raise ValueError(f"viscosity must be positive, got {viscosity!r}")
    mono = model.mono
    mask = cut_triangles(mono, x, region)
    factor = torch.ones(mono.n_tri, dtype=x.dtype, device=x.device)
    factor[torch.as_tensor(mask, device=x.device)] = float(residual)
    p = dict(params, tension_factor=factor)
    base = options or RelaxOptions()
    g_ref = float(gamma_ref if gamma_ref is not None else params["gamma"].abs().max())
    opts = replace(base, reg_eta=float(viscosity), max_outer=1, max_retries=0, inner_rtol=1e-6,
                   gamma_ref=g_ref, width=base.width or mono.width)
    res = relax(model, p, dofs, x0=x, options=opts)
    ok = res.n_outer == 1 and not res.message.startswith(("inner solve failed", "stalled")) \
        and bool(torch.isfinite(res.x).all())
    apical = np.nonzero(np.asarray(mono.apical))[0]
    a = torch.as_tensor(apical, device=x.device)
    return Recoil(cut=mask, apical=apical, points=x[a].detach().clone(), recoil=(res.x[a] - x[a]).detach(),
                  x_step=res.x.detach(), params=p, ok=ok, message=res.message, viscosity=float(viscosity),
                  gamma_ref=g_ref, residual=float(residual))


def recoil_profile(out: Recoil, region: CutRegion, bins) -> dict:
    """The in-plane recoil component perpendicular to a segment cut against the signed distance from it
    (what a kymograph across the cut measures), over the apical nodes within the segment's
    length: ``distance_um`` (K,) bin centres, ``perpendicular_um`` (K,) mean perpendicular
    recoil (um, positive along the segment's normal), ``count`` (K,). ``bins``: bin edges (um)."""
    if region.shape != "segment":
        raise ValueError("recoil_profile needs a segment cut")
    P = out.points.cpu().numpy()[:, :2] - np.asarray(region.center_um)
    u = out.recoil.cpu().numpy()[:, :2]
    along, across = P @ region.direction, P @ region.normal
    up = u @ region.normal
    edges = np.asarray(bins, dtype=np.float64)
    sel = np.abs(along) <= 0.5 * region.length_um
    k = np.digitize(across[sel], edges) - 1
    ok = (k >= 0) & (k < len(edges) - 1)
    n = np.bincount(k[ok], minlength=len(edges) - 1).astype(float)
    s = np.bincount(k[ok], weights=up[sel][ok], minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return {"distance_um": 0.5 * (edges[1:] + edges[:-1]), "perpendicular_um": mean, "count": n}


def region_of(cfg) -> CutRegion:
    """The :class:`CutRegion` of a scene's ``[cut]`` section (:class:`~cryptinfer.scene.config.CutConfig`)."""
    return CutRegion(shape=cfg.shape, center_um=tuple(cfg.center_um), angle_deg=cfg.angle_deg, length_um=cfg.length_um,
                     width_um=cfg.width_um, radius_um=cfg.radius_um, faces=cfg.faces, depth_um=cfg.depth_um)


def cut_simulation(sim) -> Recoil:
    """The recoil of the scene's ``[cut]`` from a :class:`~cryptinfer.scene.pipeline.Simulation`
    (rigid substrate or gel: on a gel the step moves tissue and gel together), with its
    ``region`` and, with ``[cut] relax = true``, ``relaxed``."""
    cfg = sim.scene.cut
    if cfg is None:
        raise ValueError("the scene has no [cut] section")
    res = sim.result
    if not res.success:
        raise ValueError(f"the equilibrium did not converge ({res.message}): no cut from it")
    region = region_of(cfg)
    if sim.coupled is not None:   # the joint relax's parameters (with its final volume multipliers, if any)
        model, params, dofs = sim.coupled, res.params, sim.coupled.dofs()
    else:
        model, params = sim.model, res.params
        dofs = model.rigid_substrate_dofs(rim=sim.scene.substrate.rim)
    opts = relax_options(sim.scene)
    out = recoil(model, params, dofs, res.x, region, residual=cfg.residual, viscosity=cfg.viscosity,
                 gamma_ref=sim.scene.tension.gamma_max_mN_per_m, options=opts)
    out = replace(out, region=region)
    if cfg.relax:
        out = replace(out, relaxed=relax_after_cut(model, out, dofs, opts))
    return out


def relax_after_cut(model, cut: Recoil, dofs, options: RelaxOptions) -> CutRelaxation:
    """Relax from the first step after a cut (``cut`` from :func:`recoil`) to the new
    equilibrium with the cut's tensions (the opened cut); a :class:`CutRelaxation`.

    A near-zero residual tension either converges or collapses; the solver's non-finite guard
    keeps NaN out of ``x``, and ``success`` is False for anything but convergence.
    """
    res = relax(model, cut.params, dofs, x0=cut.x_step, options=options)
    x = res.x.detach()
    finite = bool(torch.isfinite(x).all())
    q = res.quality or {}
    a = torch.as_tensor(cut.apical, device=x.device)
    return CutRelaxation(success=bool(res.success) and finite,
                         message=res.message if finite else f"non-finite positions after the cut ({res.message})",
                         x=x, n_outer=int(res.n_outer), displacement=(x[a] - cut.points).detach(),
                         collapsed_cells=list(q.get("collapsed_cells", [])))
