"""Traction datasets: measured normal-traction profiles of several crypts, in um and kPa.

The files are read by the same readers as ``cryptinfer msm`` (:func:`cryptinfer.msm.io.read_profiles`):
a radial-profile CSV with a column ``r`` and one column ``T_<crypt>`` per crypt, optional
``sd_<crypt>`` standard deviations, and ``# length_unit:`` / ``# traction_unit:`` lines (or
the same arrays ``r``, ``T``, ``T_sd`` in HDF5, npz or .mat), or a 2D map of the normal
traction (``x y tz`` text or arrays, with pixel size and centre), averaged around the crypt
axis. Here the columns hold the
**normal** traction, positive when the tissue pushes into the substrate. Units are never
guessed (a missing unit is an error naming the file). The MSM reader adds an axis node
``r = 0`` with zero traction to a profile that starts at ``r > 0`` (the radial traction is odd
in ``r``); the normal traction is not, so that node is dropped again here.

Every problem raises :class:`~cryptinfer.msm.io.MSMInputError` (a ValueError) naming the file,
the column and, where known, the row; nothing is written by this module.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..msm.io import MSMInputError, read_profiles

__all__ = ["TractionDataset", "read_traction_dataset"]


@dataclass(frozen=True, eq=False)
class TractionDataset:
    """Normal-traction profiles of ``P`` crypts on one radial grid of ``M`` radii.

    r : (M,) float64 radii (um), strictly increasing, ``r[0] >= 0``.
    T : (P, M) float64 normal traction (kPa, positive = pushing into the substrate).
    sd : (P, M) float64 standard deviations (kPa), or None.
    names : P crypt labels (``file:column``); sources : P source files.
    meta : per-file reader metadata (units as declared, format).
    """

    r: np.ndarray
    T: np.ndarray
    sd: np.ndarray | None
    names: list
    sources: list
    meta: list = field(default_factory=list)

    @property
    def n_crypts(self) -> int:
        return self.T.shape[0]

    def subset(self, idx) -> "TractionDataset":
        """The crypts ``idx`` (indices, repeats allowed: a bootstrap resample)."""
        idx = np.asarray(idx, dtype=np.int64)
        return TractionDataset(self.r, self.T[idx], None if self.sd is None else self.sd[idx],
                               [self.names[i] for i in idx], [self.sources[i] for i in idx], self.meta)


def _one(path, length_unit, traction_unit, **field_kw):
    p = read_profiles(path, length_unit=length_unit, traction_unit=traction_unit, **field_kw)
    if p.meta.get("format", "").startswith("field") and p.meta.get("quantity") != "normal":
        raise MSMInputError(path, "a 2D map of the in-plane traction (x y tx ty): the fit needs the normal traction, "
                                  "as a radial profile (columns r, T_<crypt>) or a map (columns x y tz)", column="tz")
    r, T, sd = p.r, p.T, p.sd
    if p.meta.get("prepended_axis_node"):
        r, T, sd = r[1:], T[:, 1:], None if sd is None else sd[:, 1:]
    base = os.path.basename(str(path))
    for i, name in enumerate(p.names):
        col = "T" if (name == "T" or name.startswith(base)) else f"T_{name}"
        if not np.any(T[i] != 0):
            raise MSMInputError(path, "all traction values are zero: nothing to fit", column=col)
        if sd is not None and np.any(sd[i] <= 0):
            k = int(np.nonzero(sd[i] <= 0)[0][0])
            raise MSMInputError(path, "standard deviation must be > 0 (it weights the fit by 1/sd^2)",
                                column=f"sd_{name}", row=k + 1)
    return r, T, sd, [f"{base}:{n}" for n in p.names], p.meta


def read_traction_dataset(paths, *, length_unit=None, traction_unit=None, pixel_size=None, center=None,
                          bin_width=None, r_max=None) -> TractionDataset:
    """Read one or more normal-traction profile files into one :class:`TractionDataset`.

    Parameters
    ----------
    paths : a path or a sequence of paths (radial-profile CSV, or h5/npz/mat arrays r, T).
    length_unit, traction_unit : units for files that do not declare them (``um|mm|m|nm``;
        ``Pa|kPa|...``); a file that declares a different one is an error.
    pixel_size, center, bin_width, r_max : for 2D maps of the normal traction (``x y tz``),
        averaged around the crypt axis into rings of ``bin_width`` um
        (:func:`cryptinfer.msm.io.read_profiles`); maps without a pixel size are in
        ``length_unit``.

    Returns
    -------
    TractionDataset, lengths in um and tractions in kPa. All files must share one radial
    grid; all or none must have standard deviations.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [str(p) for p in paths]
    if not paths:
        raise ValueError("no traction files given")
    kw = dict(pixel_size=pixel_size, center=center, bin_width=bin_width, r_max=r_max)
    parts = [_one(p, length_unit, traction_unit, **kw) for p in paths]
    r0 = parts[0][0]
    for p, (r, _, sd, _, _) in zip(paths, parts):
        if r.shape != r0.shape or not np.allclose(r, r0, rtol=1e-9, atol=1e-12):
            raise MSMInputError(p, f"radial grid ({r.size} radii up to {r[-1]:.6g} um) differs from {paths[0]} "
                                   f"({r0.size} radii up to {r0[-1]:.6g} um); give every file the same radii",
                                column="r")
    has_sd = [part[2] is not None for part in parts]
    if any(has_sd) and not all(has_sd):
        bad = paths[has_sd.index(False)]
        raise MSMInputError(bad, "has no standard-deviation columns while other files do; give all or none",
                            column="sd_<crypt>")
    T = np.concatenate([part[1] for part in parts])
    sd = np.concatenate([part[2] for part in parts]) if all(has_sd) else None
    names = sum((part[3] for part in parts), [])
    sources = sum(([p] * part[1].shape[0] for p, part in zip(paths, parts)), [])
    return TractionDataset(r=r0.copy(), T=T, sd=sd, names=names, sources=sources, meta=[part[4] for part in parts])
