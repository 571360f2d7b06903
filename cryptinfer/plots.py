"""Figures of a crypt scene (matplotlib, optional: ``pip install cryptinfer[plot]``).

matplotlib is imported lazily inside the functions, with the non-interactive "Agg" backend
(selected only if ``matplotlib.pyplot`` has not been imported yet, so a notebook or an
interactive shell keeps its backend); figures are drawn on :class:`matplotlib.figure.Figure` objects
and written as PNG, no global pyplot state is touched. Without matplotlib the functions
raise ``RuntimeError``; :func:`have_matplotlib` tells in advance.

Sign convention of the plotted normal traction: positive when the tissue pushes into the
substrate (-z), docs/physics.md §1.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

__all__ = ["have_matplotlib", "plot_traction_profile", "plot_cross_section", "plot_crypt", "plot_gel_profiles"]

_MISSING = "matplotlib is not installed: pip install cryptinfer[plot]"


def have_matplotlib() -> bool:
    """True if matplotlib can be imported."""
    import importlib
    try:
        importlib.import_module("matplotlib")
    except ImportError:
        return False
    return True


def _figure(**kw):
    try:
        import matplotlib
        if "matplotlib.pyplot" not in sys.modules:
            matplotlib.use("Agg")
        from matplotlib.figure import Figure
    except ImportError as e:
        raise RuntimeError(_MISSING) from e
    return Figure(**kw)


def _np(a) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return np.asarray(a, dtype=np.float64)


def _draw_profile(ax, profile: dict, title, r_unit: str, traction_unit: str, ylabel: str | None = None) -> None:
    for k in ("r_centres", "mean", "std"):
        if k not in profile:
            raise ValueError(f"profile needs key {k!r} (see cryptinfer.traction.radial_profile)")
    r, m, s = _np(profile["r_centres"]), _np(profile["mean"]), _np(profile["std"])
    if not (r.ndim == 1 and m.shape == r.shape and s.shape == r.shape):
        raise ValueError(f"profile r_centres, mean, std must be 1D of equal length, got {r.shape}, {m.shape}, {s.shape}")
    ax.fill_between(r, m - s, m + s, alpha=0.3, color="C0", linewidth=0, label="mean ± std")
    ax.plot(r, m, "-o", color="C0", markersize=3, label="mean")
    ax.axhline(0.0, color="k", linewidth=0.8)
    ax.set_xlabel(f"r ({r_unit})")
    ax.set_ylabel(ylabel or f"normal traction ({traction_unit}), + into substrate")
    ax.set_xlim(left=0.0)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)


def _draw_cross_section(ax, mono, x, y_band: float, length_unit: str) -> None:
    x = _np(x)
    if x.shape != (mono.n_nodes, 3):
        raise ValueError(f"x must have shape ({mono.n_nodes}, 3), got {x.shape}")
    if not (np.isfinite(y_band) and y_band > 0):
        raise ValueError(f"y_band must be positive, got {y_band!r}")
    band = np.abs(x[:, 1]) < y_band
    apical, basal = np.asarray(mono.apical) & band, np.asarray(mono.basal) & band
    other = band & ~apical & ~basal
    if other.any():
        ax.scatter(x[other, 0], x[other, 2], s=4, color="0.6", label="lateral")
    ax.scatter(x[apical, 0], x[apical, 2], s=6, color="C3", label="apical")
    ax.scatter(x[basal, 0], x[basal, 2], s=6, color="C0", label="basal")
    ax.axhline(0.0, color="k", linewidth=0.6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"x ({length_unit})")
    ax.set_ylabel(f"z ({length_unit})")
    ax.set_title(f"cross-section |y| < {y_band:g} {length_unit}")
    ax.legend(loc="best", fontsize="small")


def plot_traction_profile(path, profile: dict, title: str | None = None, *, r_unit: str = "um",
                          traction_unit: str = "kPa") -> Path:
    """PNG of a radial normal-traction profile: mean ± std band vs r, with the zero line.

    ``profile`` is the dict of :func:`cryptinfer.traction.radial_profile` (``r_centres``,
    ``mean``, ``std``; NaN bins leave gaps). Returns the path.
    """
    fig = _figure(figsize=(5, 3.5), layout="constrained")
    _draw_profile(fig.add_subplot(), profile, title, r_unit, traction_unit)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def plot_cross_section(path, mono, x, y_band: float, *, length_unit: str = "um") -> Path:
    """PNG of the nodes with ``|y| < y_band`` of positions ``x`` (N, 3) on the x-z plane.

    Apical nodes red, basal nodes blue, others grey; equal aspect. Returns the path.
    """
    fig = _figure(figsize=(6, 3), layout="constrained")
    _draw_cross_section(fig.add_subplot(), mono, x, y_band, length_unit)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def _status(fig, status: str | None) -> None:
    """A failed run's banner across the top of the figure (red), wrapped to its width."""
    if status:
        import textwrap
        lines = [w for part in status.split("\n") for w in textwrap.wrap(part, 110)]
        fig.suptitle("\n".join(lines), color="C3", fontweight="bold", fontsize=10)


def plot_crypt(path, mono, x, profile: dict, y_band: float | None = None, title: str | None = None, *,
               length_unit: str = "um", traction_unit: str = "kPa", status: str | None = None) -> Path:
    """One PNG with two panels: the cross-section (left) and the traction profile (right).

    ``y_band`` defaults to a quarter of the cell width ``mono.width``. ``status``: a failure
    to state across the top (None: the run converged). Returns the path.
    """
    if y_band is None:
        y_band = 0.25 * float(mono.width)
    fig = _figure(figsize=(11, 3.8), layout="constrained")
    a1, a2 = fig.subplots(1, 2, width_ratios=[1.4, 1.0])
    _draw_cross_section(a1, mono, x, y_band, length_unit)
    _draw_profile(a2, profile, title, length_unit, traction_unit)
    _status(fig, status)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def plot_gel_profiles(path, normal: dict, radial: dict, indentation: dict, title: str | None = None, *,
                      length_unit: str = "um", traction_unit: str = "kPa", status: str | None = None) -> Path:
    """PNG with the three radial profiles of a crypt on a gel (each a
    :func:`cryptinfer.traction.radial_profile` dict): normal traction (+ into the gel),
    radial traction (+ pulling the gel surface outward) and indentation ``u_z`` (- down)."""
    fig = _figure(figsize=(13, 3.6), layout="constrained")
    axes = fig.subplots(1, 3)
    _draw_profile(axes[0], normal, None, length_unit, traction_unit,
                  f"normal traction ({traction_unit}), + into gel")
    _draw_profile(axes[1], radial, None, length_unit, traction_unit,
                  f"radial traction ({traction_unit}), + outward")
    _draw_profile(axes[2], indentation, None, length_unit, traction_unit, f"u_z of the gel surface ({length_unit})")
    if title or status:
        fig.suptitle(title or "")
    _status(fig, status if not title else (status and f"{status}\n{title}"))
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def plot_cut(path, cut, profile: dict | None = None, title: str | None = None, status: str | None = None) -> Path:
    """The in-plane recoil of the apical nodes as arrows over the tissue, the cut region drawn
    (left), and for a segment the perpendicular recoil against the distance from it (right).

    ``cut``: a :class:`cryptinfer.cuts.Recoil` with its ``region``; ``profile``:
    :func:`cryptinfer.cuts.recoil_profile`'s. Lengths in um. Returns the path.
    """
    fig = _figure(figsize=(11, 4.6) if profile is not None else (6, 5.5))
    ax = fig.add_subplot(1, 2 if profile is not None else 1, 1)
    P, u = _np(cut.points)[:, :2], _np(cut.recoil)[:, :2]
    mag = np.hypot(u[:, 0], u[:, 1])
    extent = float(np.ptp(P[:, 0])) if len(P) else 1.0
    scale = max(float(mag.max()), 1e-300) / (0.08 * extent)   # the longest arrow: 8% of the tissue's width
    ax.quiver(P[:, 0], P[:, 1], u[:, 0], u[:, 1], mag, cmap="viridis", angles="xy", scale_units="xy", scale=scale)
    reg = cut.region
    c = np.asarray(reg.center_um)
    if reg.shape == "disc":
        t = np.linspace(0, 2 * np.pi, 100)
        ax.plot(c[0] + reg.radius_um * np.cos(t), c[1] + reg.radius_um * np.sin(t), "r-", lw=1.5)
    else:
        d, n = reg.direction, reg.normal
        corners = [c + sa * 0.5 * reg.length_um * d + sb * 0.5 * reg.width_um * n
                   for sa, sb in ((1, 1), (-1, 1), (-1, -1), (1, -1), (1, 1))]
        ax.plot([q[0] for q in corners], [q[1] for q in corners], "r-", lw=1.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.set_title(title or "apical recoil after the cut (shape, not magnitude)", fontsize=9)
    if profile is not None:
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.plot(profile["distance_um"], profile["perpendicular_um"], "o-")
        ax2.axhline(0, color="k", lw=0.5)
        ax2.axvline(0, color="r", lw=0.8)
        ax2.set_xlabel("distance from the cut (um, along its normal)")
        ax2.set_ylabel("perpendicular recoil (um)")
    _status(fig, status)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
