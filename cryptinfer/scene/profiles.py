"""Radial tension profiles of a scene and the per-face tension pattern they prescribe.

A profile maps the distance ``r`` of a cell centre from the crypt axis (in **cell widths**)
to the apical, basal and lateral surface tension of that cell (in units of
**gamma_max**). Two kinds (docs/physics.md §6):

* :class:`ParametricProfile` -- Gaussian peaks over baselines, from ``[tension]`` fields;
* :class:`MeasuredProfile` -- piecewise-linear interpolation of a radial F-actin intensity
  profile read from CSV (:func:`read_profile_csv`), normalised so that the maximum over the
  apical and basal columns is 1 (= gamma_max).

:func:`tension_pattern` evaluates the scene's profile on a monolayer (per face and owner
cell, shape (F, 2)); :func:`neumann_margin` checks the Neumann triangle inequality at the
cell junctions, without which there is no equilibrium.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..mesh import APICAL, BASAL, LATERAL, Monolayer
from ..patterns import radial_pattern
from ..textio import TableError, read_text_table
from .config import Scene, SceneError, TensionConfig

__all__ = ["ParametricProfile", "MeasuredProfile", "read_profile_csv", "scene_profile", "tension_pattern",
           "neumann_margin", "margin_tension", "rim_margin", "pattern_clearance", "cell_noise", "owner_noise"]


def _gauss_bump(r, baseline, peak, r0, sigma):
    r = np.asarray(r, dtype=np.float64)
    return baseline + (peak - baseline) * np.exp(-((r - r0) ** 2) / (2.0 * sigma**2))


@dataclass(frozen=True)
class ParametricProfile:
    """Gaussian-bump radial profiles (see :class:`~cryptinfer.scene.config.TensionConfig`).

    All radii/widths in cell widths, tensions in units of gamma_max. The widths are Gaussian
    standard deviations; ``broadening`` adds in quadrature to both.
    """

    apical_baseline: float = 0.3
    apical_peak: float = 1.0
    apical_peak_radius: float = 0.0
    apical_width: float = 3.0
    basal_baseline: float = 0.3
    basal_peak: float = 0.45
    basal_peak_radius: float = 3.0
    basal_width: float = 1.5
    lateral_tension: float = 0.1
    broadening: float = 0.0

    @classmethod
    def from_config(cls, t: TensionConfig) -> "ParametricProfile":
        """The parametric profile of a ``[tension]`` section."""
        return cls(t.apical_baseline, t.apical_peak, t.apical_peak_radius, t.apical_width, t.basal_baseline,
                   t.basal_peak, t.basal_peak_radius, t.basal_width, t.lateral, t.broadening)

    def _sigma(self, w: float) -> float:
        return math.sqrt(w**2 + self.broadening**2)

    def apical(self, r) -> np.ndarray:
        """Apical tension (gamma_max) at radii ``r`` (cell widths), same shape as ``r``."""
        return _gauss_bump(r, self.apical_baseline, self.apical_peak, self.apical_peak_radius,
                           self._sigma(self.apical_width))

    def basal(self, r) -> np.ndarray:
        """Basal tension (gamma_max) at radii ``r`` (cell widths)."""
        return _gauss_bump(r, self.basal_baseline, self.basal_peak, self.basal_peak_radius,
                           self._sigma(self.basal_width))

    def lateral(self, r) -> np.ndarray:
        """Lateral tension per owner cell (gamma_max), constant."""
        return np.full(np.shape(r), float(self.lateral_tension))


@dataclass(frozen=True, eq=False)
class MeasuredProfile:
    """Piecewise-linear radial profile from samples (constant beyond the ends).

    Attributes
    ----------
    radius : (K,) float64, strictly increasing sample radii (cell widths), K >= 2.
    apical_values, basal_values : (K,) float64, tensions (gamma_max) at ``radius``.
    lateral_values : (K,) float64 or None; None means ``lateral_constant`` everywhere.
    lateral_constant : float, lateral tension (gamma_max) used when there is no column.
    scale : float, the raw intensity that was mapped to 1 (gamma_max), for the record.
    source : str, the file the samples came from.
    """

    radius: np.ndarray
    apical_values: np.ndarray
    basal_values: np.ndarray
    lateral_values: np.ndarray | None = None
    lateral_constant: float = 0.15
    scale: float = 1.0
    source: str = "<array>"

    def _interp(self, r, v) -> np.ndarray:
        return np.interp(np.asarray(r, dtype=np.float64), self.radius, v)

    def apical(self, r) -> np.ndarray:
        """Apical tension (gamma_max) at radii ``r`` (cell widths)."""
        return self._interp(r, self.apical_values)

    def basal(self, r) -> np.ndarray:
        """Basal tension (gamma_max) at radii ``r`` (cell widths)."""
        return self._interp(r, self.basal_values)

    def lateral(self, r) -> np.ndarray:
        """Lateral tension per owner cell (gamma_max) at radii ``r`` (cell widths)."""
        if self.lateral_values is None:
            return np.full(np.shape(r), float(self.lateral_constant))
        return self._interp(r, self.lateral_values)


def read_profile_csv(path: str | os.PathLike, cell_width_um: float | None = None,
                     lateral: float = 0.15) -> MeasuredProfile:
    """Read a radial F-actin (tension proxy) profile from CSV.

    Format (the package's one table rule, :mod:`cryptinfer.textio`: UTF-8 with or without a
    byte-order mark, comma, semicolon, tab or space delimited): optional ``#`` comment lines,
    then a header row naming the columns, then one row per radius. Columns (order free, extra
    columns ignored):

    * ``radius`` -- distance from the crypt axis in cell widths, **or** ``radius_um`` in
      micrometres (then ``cell_width_um`` is needed to convert); strictly increasing, >= 0;
    * ``apical``, ``basal`` -- intensities, any positive scale, >= 0;
    * ``lateral`` (optional) -- intensity on the same scale; without it the lateral tension is
      the constant ``lateral`` (already in gamma_max).

    All intensities are divided by the maximum over the apical and basal columns, so the
    profile's maximum is 1 (= gamma_max).

    Parameters
    ----------
    path : the CSV file.
    cell_width_um : cell width (um), required for a ``radius_um`` column.
    lateral : lateral tension (gamma_max) when the file has no ``lateral`` column.

    Returns
    -------
    MeasuredProfile

    Raises
    ------
    SceneError
        Naming the file, the column and the 1-based data row: missing column, ragged row,
        non-numeric, NaN or infinite cell, negative intensity or radius, non-increasing
        radius, fewer than 2 data rows, all-zero intensities; unreadable file.
    """
    p = Path(path)
    name = str(p)
    try:
        table = read_text_table(p)
    except TableError as e:
        raise SceneError(f"{name}: {'' if e.line is None else f'line {e.line}: '}{e}") from None
    if table.header is None:
        raise SceneError(f"{name}: no header row (expected columns radius or radius_um, apical, basal[, lateral])")
    header = table.header[1]
    col = {h: i for i, h in enumerate(header)}
    if "radius" in col and "radius_um" in col:
        raise SceneError(f"{name}: give one of the columns 'radius' (cell widths) or 'radius_um', not both")
    rcol = "radius" if "radius" in col else "radius_um" if "radius_um" in col else None
    for need in (rcol or "radius", "apical", "basal"):
        if need not in col:
            raise SceneError(f"{name}: missing column {need!r} (header has: {', '.join(header)}; "
                             f"expected radius or radius_um, apical, basal[, lateral])")
    if rcol == "radius_um" and (cell_width_um is None or not (cell_width_um > 0)):
        raise SceneError(f"{name}: column 'radius_um' needs a positive cell_width_um to convert to cell widths, "
                         f"got {cell_width_um!r}")
    wanted = [rcol, "apical", "basal"] + (["lateral"] if "lateral" in col else [])
    data = {c: [] for c in wanted}
    for k, (lineno, row) in enumerate(table.rows, start=1):
        where = f"data row {k} (line {lineno})"
        if len(row) != len(header):
            missing = header[len(row):] if len(row) < len(header) else []
            extra = f"; column {missing[0]!r} is missing" if missing else ""
            raise SceneError(f"{name}: {where} has {len(row)} fields but the header has {len(header)}{extra}")
        for c in wanted:
            cell = row[col[c]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise SceneError(f"{name}: column {c!r}, {where}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise SceneError(f"{name}: column {c!r}, {where}: value {cell!r} is not finite")
            if v < 0:
                what = "radius" if c == rcol else "intensity"
                raise SceneError(f"{name}: column {c!r}, {where}: negative {what} {v:g}")
            if c == rcol and data[c] and v <= data[c][-1]:
                raise SceneError(f"{name}: column {c!r}, {where}: radius {v:g} is not larger than the previous "
                                 f"{data[c][-1]:g} (radii must be strictly increasing)")
            data[c].append(v)
    n = len(data[rcol])
    if n < 2:
        raise SceneError(f"{name}: at least 2 data rows are needed, got {n}")
    r = np.asarray(data[rcol])
    if rcol == "radius_um":
        r = r / float(cell_width_um)
    a, b = np.asarray(data["apical"]), np.asarray(data["basal"])
    scale = float(max(a.max(), b.max()))
    if scale <= 0:
        raise SceneError(f"{name}: columns 'apical' and 'basal' are all zero; cannot normalise to gamma_max")
    lat = np.asarray(data["lateral"]) / scale if "lateral" in data else None
    ro = lambda x: (x.setflags(write=False), x)[1]
    return MeasuredProfile(radius=ro(r), apical_values=ro(a / scale), basal_values=ro(b / scale),
                           lateral_values=None if lat is None else ro(lat), lateral_constant=float(lateral),
                           scale=scale, source=name)


def scene_profile(scene: Scene) -> ParametricProfile | MeasuredProfile:
    """The radial profile a scene prescribes (reads ``profile_file`` for ``source = "profile"``)."""
    t = scene.tension
    if t.source == "profile":
        return read_profile_csv(t.profile_file, cell_width_um=scene.tissue.cell_width_um, lateral=t.lateral)
    return ParametricProfile.from_config(t)


def tension_pattern(mono: Monolayer, scene: Scene, profile=None, cell_width: float | None = None,
                    dtype=torch.float64, device=None) -> torch.Tensor:
    """Per-(face, owner) tensions of the scene on ``mono``, in units of gamma_max.

    Parameters
    ----------
    mono : the monolayer; its lengths must be in the unit of ``cell_width`` (micrometres
        when it is built from the scene).
    scene : the scene (its ``[tension]`` section selects the profile).
    profile : optional profile object overriding the scene's (anything with vectorised
        ``apical``, ``basal``, ``lateral`` methods of r in cell widths).
    cell_width : the cell width in mesh length units; default ``scene.tissue.cell_width_um``.
        Must agree with ``mono.width`` (relative 1e-6), which catches unit mix-ups.
    dtype, device : of the returned tensor.

    Returns
    -------
    torch.Tensor, shape (F, 2): tension of face ``f`` for its owner ``face_cells[f, k]``
    (0 where there is no owner), evaluated at the owner cell's distance from the axis
    divided by the cell width. Multiply by ``scene.tension.gamma_max_mN_per_m`` for mN/m.
    """
    w = float(scene.tissue.cell_width_um if cell_width is None else cell_width)
    if not abs(mono.width - w) <= 1e-6 * w:
        raise ValueError(f"mesh cell width {mono.width:g} does not match the scene's cell width {w:g}; build the "
                         f"mesh in micrometres from the scene, or pass cell_width in the mesh's length unit")
    prof = scene_profile(scene) if profile is None else profile
    g = radial_pattern(mono, apical=lambda r: prof.apical(r / w), basal=lambda r: prof.basal(r / w),
                       lateral=lambda r: prof.lateral(r / w), dtype=dtype, device=device)
    t = scene.tension
    if t.cell_noise_cv > 0:
        g = g * torch.as_tensor(owner_noise(mono, t.cell_noise_cv, t.cell_noise_seed), dtype=dtype, device=device)
    return g


def cell_noise(n_cells: int, cv: float, seed: int) -> np.ndarray:
    """(C,) per-cell tension factors ``max(0.05, 1 + cv xi_c)``, ``xi_c`` standard normal
    from ``numpy.random.default_rng(seed)`` in cell order."""
    xi = np.random.default_rng(int(seed)).standard_normal(int(n_cells))
    return np.maximum(0.05, 1.0 + float(cv) * xi)


def owner_noise(mono: Monolayer, cv: float, seed: int) -> np.ndarray:
    """(F, 2) the per-cell factor of :func:`cell_noise` at each (face, owner); 1 where there is no owner."""
    f = cell_noise(mono.n_cells, cv, seed)
    fc = np.asarray(mono.face_cells)
    return np.where(fc >= 0, f[np.maximum(fc, 0)], 1.0)


def neumann_margin(mono: Monolayer, gamma) -> dict:
    """Smallest Neumann-triangle margin over the apical and basal cell junctions.

    At a junction between cells ``c1`` and ``c2`` three surfaces meet: the two cells' apical
    (or basal) faces with tensions ``g1``, ``g2`` and their shared lateral face with tension
    ``L = gamma[f, 0] + gamma[f, 1]`` (summed over both owners). A force balance exists only
    if these form a triangle; the binding side here is ``|g1 - g2| <= L``, so the margin is

    ``margin = min(L - |g1 - g2|, g1 + g2 - L)``

    (the second term, the third side of the triangle, matters only for lateral tensions
    larger than the apical/basal ones, e.g. next to a laser cut). Junctions on the outer
    boundary of the patch (one owner) are skipped.

    Parameters
    ----------
    mono : the monolayer.
    gamma : (F, 2) tensions (tensor or array), any unit; the margin is in the same unit.

    Returns
    -------
    dict with ``min_margin`` (float; ``inf`` if there are no internal junctions),
    ``face`` (int, the lateral face of the worst junction, or -1), ``cells`` ((c1, c2)),
    ``kind`` (``"apical"`` or ``"basal"``) and ``margins`` ((J, 2) array: apical and basal
    margin of each internal junction, in the order of ``faces``) and ``faces`` ((J,) ints).
    """
    g = gamma.detach().cpu().numpy() if isinstance(gamma, torch.Tensor) else np.asarray(gamma, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    if g.shape != (mono.n_faces, 2):
        raise ValueError(f"gamma must have shape ({mono.n_faces}, 2), got {tuple(g.shape)}")
    kind, fc = mono.face_kind, mono.face_cells
    lat = np.nonzero((kind == LATERAL) & (fc[:, 1] >= 0))[0]
    out = {"min_margin": math.inf, "face": -1, "cells": (-1, -1), "kind": None,
           "margins": np.zeros((len(lat), 2)), "faces": lat}
    if len(lat) == 0:
        return out
    L = g[lat, 0] + g[lat, 1]
    c1, c2 = fc[lat, 0], fc[lat, 1]
    margins = []
    for k in (APICAL, BASAL):
        per_cell = np.full(mono.n_cells, np.nan)
        sel = np.nonzero(kind == k)[0]
        per_cell[fc[sel, 0]] = g[sel, 0]
        g1, g2 = per_cell[c1], per_cell[c2]
        margins.append(np.minimum(L - np.abs(g1 - g2), g1 + g2 - L))
    M = np.stack(margins, axis=1)
    j, s = np.unravel_index(np.argmin(M), M.shape)
    out.update(min_margin=float(M[j, s]), face=int(lat[j]), cells=(int(c1[j]), int(c2[j])),
               kind=("apical", "basal")[s], margins=M)
    return out


def margin_tension(scene: Scene, profile=None) -> dict:
    """In-plane tension of the margin (far from the crypt) in its reference shape.

    A regular hexagonal prism of centre-to-centre width ``w`` and height ``h`` with apical,
    basal and (per owner) lateral tensions ``g_a, g_b, g_l`` has, at fixed volume,

    ``dE/dA = g_a + g_b - 2 g_l h / w``

    per unit basal area: the 2D tension of the tissue (units of gamma_max). Zero means the
    margin is in equilibrium in its reference shape (stress-free, at ``h* = (g_a + g_b) w /
    (2 g_l)``); negative means the cells would spread, so a clamped rim holds the margin in
    compression and loads the crypt with it. The margin's tensions are the profile's
    far-field values (parametric: the baselines; measured: the last sample).

    Returns
    -------
    dict with ``tension`` (dE/dA, gamma_max), ``stress_free_height_um`` (``h*``, inf for
    ``g_l = 0``), ``apical``, ``basal``, ``lateral`` (the far-field tensions, gamma_max).
    """
    prof = scene_profile(scene) if profile is None else profile
    far = 1e6
    ga, gb, gl = (float(np.asarray(f(np.array([far])))[0]) for f in (prof.apical, prof.basal, prof.lateral))
    w, h = scene.tissue.cell_width_um, scene.tissue.cell_height_um
    return {"tension": ga + gb - 2.0 * gl * h / w, "apical": ga, "basal": gb, "lateral": gl,
            "stress_free_height_um": (ga + gb) * w / (2.0 * gl) if gl > 0 else math.inf}


def rim_radius(mono: Monolayer) -> float:
    """Mean distance of the rim's nodes from the crypt axis, in the mesh's length unit."""
    X = np.asarray(mono.X)
    return float(np.linalg.norm(X[np.asarray(mono.boundary)][:, :2], axis=1).mean())


def rim_margin(scene: Scene, mono: Monolayer, profile=None) -> dict:
    """The tensions of the margin just beyond the rim: the profile at the rim's radius.

    The tissue around the patch continues the pattern's tail, so the margin that holds an
    elastic rim (:class:`cryptinfer.energy.rim.ElasticRim`) has the pattern's tensions at
    the rim, not its far-field ones; on a patch where the pattern has decayed at the rim the
    two agree. Returns ``radius`` (cell widths), ``apical``, ``basal``, ``lateral`` (gamma_max)
    and ``tension``, their ``dE/dA`` at the scene's cell size (:func:`margin_tension`).
    """
    prof = scene_profile(scene) if profile is None else profile
    w, h = scene.tissue.cell_width_um, scene.tissue.cell_height_um
    R = rim_radius(mono) / w
    ga, gb, gl = (float(np.asarray(f(np.array([R])))[0]) for f in (prof.apical, prof.basal, prof.lateral))
    return {"radius": R, "apical": ga, "basal": gb, "lateral": gl, "tension": ga + gb - 2.0 * gl * h / w}


def pattern_clearance(scene: Scene, mono: Monolayer, rows: float | None = None) -> dict:
    """Whether the tension pattern's features lie inside the patch, clear of the rim.

    The radius of the basal ring and of the apical peak (``*_peak_radius``, cell widths)
    must lie at least ``rows`` cell rows inside the outermost cell centres. On a patch where
    the basal ring sits on the outermost ring, the ring's basal faces shrink against the rim
    until a basal junction between two outermost cells vanishes (a T1 the fixed topology
    cannot make): measured at refinements 1-4, with every coordinate free and with a clamped
    or rolling rim (docs/robustness.md). ``rows`` defaults to 1 with a held rim and 1.5 with
    the elastic one, whose rim the ring pulls in (the default pattern collapses on 4 rings
    there and converges on 5). Parametric profiles only (a measured profile returns
    ``ok = True``).

    Returns
    -------
    dict with ``ok`` (bool), ``reach`` (cell widths: the outermost feature's radius), ``patch``
    (cell widths: the outermost cell centre), ``feature`` (``"basal ring"`` or ``"apical
    peak"``) and ``rim_cells`` (the cells on the rim, among which the collapse happens).
    """
    t = scene.tension
    if rows is None:
        rows = 1.5 if scene.substrate.rim == "elastic" else 1.0
    r = np.linalg.norm(mono.cell_centres, axis=1) / mono.width
    patch = float(r.max())
    if t.source != "parametric":
        return {"ok": True, "reach": 0.0, "patch": patch, "feature": None, "rim_cells": []}
    feats = {"basal ring": t.basal_peak_radius, "apical peak": t.apical_peak_radius}
    if t.basal_peak <= t.basal_baseline:
        feats.pop("basal ring")
    if t.apical_peak <= t.apical_baseline:
        feats.pop("apical peak")
    feature = max(feats, key=feats.get) if feats else None
    reach = feats.get(feature, 0.0)
    rim = mono.rim_cells
    return {"ok": reach <= patch - rows or feature is None, "reach": float(reach), "patch": patch,
            "feature": feature, "rim_cells": rim.tolist(), "rows": float(rows)}
