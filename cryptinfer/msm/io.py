"""Readers for traction files: radial profiles and 2D traction fields (azimuthally averaged).

Supported inputs (see docs/msm.md for the full specification):

* Radial profile, CSV text with a header: ``r``, traction columns ``T`` or ``T_<name>``,
  optional standard deviations ``sd``/``sd_<name>`` or ``T_sd``/``T_<name>_sd``.
* 2D field as text (CSV or whitespace, with header ``x y tx ty [magnitude]`` or headerless
  with 4 or 5 columns in that order), or HDF5 / ``.npz`` / MATLAB ``.mat`` with arrays
  ``x, y, tx, ty`` (same shape; optional ``magnitude``).  HDF5/npz/mat may instead hold a
  radial profile: ``r`` (M,), ``T`` (M,) or (P, M), optional ``T_sd``.
* 2D map of the **normal** traction: text with header ``x y tz`` (or ``t_z``), or arrays
  ``x, y, tz``; azimuthally averaged as a scalar (``Profiles.meta["quantity"] ==
  "normal"``). ``cryptinfer fit`` reads it; ``cryptinfer msm`` (which needs ``T_r``) refuses it.
* Metadata in text files as comment lines ``# key: value`` (or ``key = value``); in HDF5 as
  attributes of the root group; in npz/mat as extra variables.  Keys: ``length_unit``,
  ``traction_unit``, ``center`` ("X Y"), ``pixel_size``.

Units are never guessed: a length unit and a traction unit must come from the file or the
caller (CLI options), and must agree when both are given.  Internally lengths are um and
tractions kPa (= nN/um^2).  ``T_r`` is the traction exerted by the cells on the substrate,
positive along +e_r; for a field, ``T_r = t . e_r`` with ``e_r = (x - cx, y - cy)/rho``.

Every problem raises :class:`MSMInputError` naming the file, the column and the row.
"""
from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from ..textio import TableError, read_text_table

log = logging.getLogger(__name__)

__all__ = ["MSMInputError", "Profiles", "read_profiles", "LENGTH_UNITS", "TRACTION_UNITS",
           "length_factor", "traction_factor", "azimuthal_average", "azimuthal_average_scalar",
           "common_grid"]

#: factor to micrometres
LENGTH_UNITS = {"um": 1.0, "micron": 1.0, "m": 1e6, "mm": 1e3, "nm": 1e-3}
#: factor to kPa (= nN/um^2)
TRACTION_UNITS = {"kPa": 1.0, "Pa": 1e-3, "MPa": 1e3, "nN/um2": 1.0, "nN/um^2": 1.0,
                  "pN/um2": 1e-3, "pN/um^2": 1e-3}


class MSMInputError(ValueError):
    """Bad MSM input; the message names the file and, where known, column and row."""

    def __init__(self, path, message, column=None, row=None):
        parts = [str(path)]
        if column is not None:
            parts.append(f"column '{column}'")
        if row is not None:
            parts.append(f"row {row}")
        super().__init__(": ".join([", ".join(parts), message]))
        self.path, self.column, self.row = str(path), column, row


@dataclass
class Profiles:
    """Radial traction profiles read from one file (internal units).

    r : (M,) um from 0; T : (P, M) kPa; sd : (P, M) kPa or None; names : P labels;
    source : file path; meta : provenance (units, centre and how it was chosen, bins).
    """

    r: np.ndarray
    T: np.ndarray
    sd: np.ndarray | None
    names: list
    source: str
    meta: dict = field(default_factory=dict)


def _unit(path, table, value, kind):
    key = value.strip()
    for k in table:
        if k.lower() == key.lower():
            return k
    raise MSMInputError(path, f"unknown {kind} unit '{value}'; expected one of "
                              f"{', '.join(table)}", column=f"{kind}_unit")


def length_factor(unit: str) -> float:
    """Factor from ``unit`` to um (ValueError if unknown)."""
    return LENGTH_UNITS[_unit("<option>", LENGTH_UNITS, unit, "length")]


def traction_factor(unit: str) -> float:
    """Factor from ``unit`` to kPa (ValueError if unknown)."""
    return TRACTION_UNITS[_unit("<option>", TRACTION_UNITS, unit, "traction")]


def _resolve_units(path, meta, length_unit, traction_unit):
    out = {}
    for kind, table, opt in (("length", LENGTH_UNITS, length_unit),
                             ("traction", TRACTION_UNITS, traction_unit)):
        fv = meta.get(f"{kind}_unit")
        fv = _unit(path, table, fv, kind) if fv is not None else None
        ov = _unit(path, table, opt, kind) if opt is not None else None
        if fv is not None and ov is not None and fv != ov:
            raise MSMInputError(path, f"the file declares {kind}_unit '{fv}' but the option "
                                      f"says '{ov}'", column=f"{kind}_unit")
        unit = ov or fv
        if unit is None:
            raise MSMInputError(
                path, f"no {kind} unit: pass --{kind}-unit ({'|'.join(table)}) or add a "
                      f"'# {kind}_unit: ...' line / '{kind}_unit' attribute", column=f"{kind}_unit")
        out[kind] = unit
    return out["length"], out["traction"]


# ----------------------------------------------------------------------------- text files

def _read_text(path):
    """Return (meta, header or None, rows: list of (line_no, fields)) by the package's one
    table rule (:mod:`cryptinfer.textio`)."""
    try:
        t = read_text_table(path)
    except TableError as e:
        raise MSMInputError(path, str(e) if e.line is None else f"(line {e.line}) {e}") from None
    return t.meta, t.header, t.rows


def _parse_table(path, names, rows):
    """Parse rows into a float array (N, len(names)); rows are 1-based data rows."""
    n = len(names)
    out = np.empty((len(rows), n))
    for i, (ln, fields) in enumerate(rows, 1):
        if len(fields) != n:
            col = names[len(fields)] if len(fields) < n else f"<extra field {n + 1}>"
            raise MSMInputError(path, f"(line {ln}) has {len(fields)} fields, expected {n} "
                                      f"({', '.join(names)}): ragged or mismatched columns",
                                column=col, row=i)
        for j, f in enumerate(fields):
            try:
                v = float(f)
            except ValueError:
                raise MSMInputError(path, f"(line {ln}) value '{f}' is not a number",
                                    column=names[j], row=i) from None
            if not math.isfinite(v):
                raise MSMInputError(path, f"(line {ln}) value '{f}' is NaN or infinite",
                                    column=names[j], row=i)
            out[i - 1, j] = v
    if len(rows) == 0:
        raise MSMInputError(path, "no data rows")
    return out


def _radial_columns(path, names):
    """Map header names to (r index, [(name, T idx, sd idx or None)])."""
    low = [c.lower() for c in names]
    if len(set(names)) != len(names):
        dup = next(c for c in names if names.count(c) > 1)
        raise MSMInputError(path, "duplicated column name", column=dup, row="header")
    if "r" not in low:
        raise MSMInputError(path, "missing radius column (expected 'r')", column="r",
                            row="header")
    ir = low.index("r")
    tcols, sdcols = {}, {}
    for j, c in enumerate(names):
        if j == ir:
            continue
        if re.fullmatch(r"T(_.+)?_sd", c) or re.fullmatch(r"sd(_.+)?", c):
            key = c[:-3] if c.endswith("_sd") else "T" + c[2:]
            sdcols[key] = (c, j)
        elif re.fullmatch(r"T(_.+)?", c):
            tcols[c] = j
        else:
            raise MSMInputError(path, "unexpected column; expected r, T or T_<name>, and "
                                      "optional sd_<name> / T_<name>_sd", column=c, row="header")
    if not tcols:
        raise MSMInputError(path, "no traction column (expected 'T' or 'T_<name>')",
                            column="T_<name>", row="header")
    for key, (c, _) in sdcols.items():
        if key not in tcols:
            raise MSMInputError(path, f"standard-deviation column without its traction "
                                      f"column (missing column '{key}')", column=c, row="header")
    cols = [(k, j, sdcols.get(k, (None, None))[1]) for k, j in tcols.items()]
    return ir, cols


def _finish_radial(path, r, T, sd, names, lf, tf, meta):
    """Validate and convert a radial profile (r (M,), T (P, M), sd (P, M)|None)."""
    if r.ndim != 1 or r.shape[0] < 2:
        raise MSMInputError(path, f"expected at least 2 radii, got shape {r.shape}", column="r")
    if r[0] < 0:
        raise MSMInputError(path, f"radii must be >= 0, got {r[0]}", column="r", row=1)
    bad = np.nonzero(np.diff(r) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 2
        raise MSMInputError(path, f"r is not strictly increasing ({r[i - 1]} after "
                                  f"{r[i - 2]})", column="r", row=i)
    if sd is not None and (sd < 0).any():
        p, i = np.argwhere(sd < 0)[0]
        raise MSMInputError(path, "negative standard deviation", column=f"sd of {names[p]}",
                            row=int(i) + 1)
    r = r * lf
    T = T * tf
    sd = None if sd is None else sd * tf
    _check_converted(path, names[0] if len(names) == 1 else "T", T, unit=None)
    if sd is not None:
        _check_converted(path, "sd", sd, unit=None)
    meta = dict(meta)
    if r[0] > 0:
        log.info("%s: r starts at %g um > 0: prepending the axis node r = 0 with T_r = 0 "
                 "(T_r is odd in r)", path, r[0])
        r = np.concatenate(([0.0], r))
        T = np.concatenate((np.zeros((T.shape[0], 1)), T), 1)
        sd = None if sd is None else np.concatenate((np.zeros((sd.shape[0], 1)), sd), 1)
        meta["prepended_axis_node"] = True
    if r.shape[0] < 3:
        raise MSMInputError(path, "need at least 3 nodes (including r = 0)", column="r")
    return Profiles(r=r, T=T, sd=sd, names=names, source=str(path), meta=meta)


def _read_radial_text(path, meta, header, rows, lu, tu):
    ir, cols = _radial_columns(path, header[1])
    data = _parse_table(path, header[1], rows)
    r = data[:, ir]
    T = np.stack([data[:, j] for _, j, _ in cols])
    has_sd = [s is not None for _, _, s in cols]
    sd = None
    if any(has_sd):
        if not all(has_sd):
            missing = next(k for k, _, s in cols if s is None)
            raise MSMInputError(path, "some traction columns have standard deviations and "
                                      "this one does not (missing column "
                                      f"'sd_{missing[2:] if len(missing) > 1 else ''}')",
                                column=missing, row="header")
        sd = np.stack([data[:, s] for _, _, s in cols])
    names = [k[2:] if k.startswith("T_") else k for k, _, _ in cols]
    m = {"format": "radial-csv", "length_unit": lu, "traction_unit": tu}
    return _finish_radial(path, r, T, sd, names, LENGTH_UNITS[lu], TRACTION_UNITS[tu], m)


_FIELD = ("x", "y", "tx", "ty")


_FIELD_Z = ("x", "y", "tz")


def _read_field_text(path, meta, header, rows, lu, tu, **kw):
    if header is not None and any(c.lower() in ("tz", "t_z") for c in header[1]):
        names = ["tz" if c.lower() == "t_z" else c.lower() for c in header[1]]
        for c in _FIELD_Z:
            if c not in names:
                raise MSMInputError(path, "missing column for a 2D normal-traction map (x y tz)", column=c,
                                    row="header")
        extra = [c for c in names if c not in _FIELD_Z]
        if extra:
            raise MSMInputError(path, "unexpected column in a normal-traction map (x y tz)", column=extra[0],
                                row="header")
        data = _parse_table(path, names, rows)
        cols = {c: data[:, names.index(c)] for c in _FIELD_Z}
        return _field_to_profile(path, cols, None, meta, lu, tu, fmt="field-text", **kw)
    if header is None:
        n = len(rows[0][1]) if rows else 0
        if n not in (4, 5):
            raise MSMInputError(path, f"headerless field file: expected 4 or 5 columns "
                                      f"(x y tx ty [magnitude]), got {n}", row=1)
        names = list(_FIELD) + (["magnitude"] if n == 5 else [])
    else:
        names = [c.lower() for c in header[1]]
        for c in _FIELD:
            if c not in names:
                raise MSMInputError(path, "missing column for a 2D traction field "
                                          "(x y tx ty [magnitude])", column=c, row="header")
        extra = [c for c in names if c not in _FIELD + ("magnitude", "mag", "t")]
        if extra:
            raise MSMInputError(path, "unexpected column", column=extra[0], row="header")
    data = _parse_table(path, names, rows)
    cols = {c: data[:, names.index(c)] for c in _FIELD}
    mag = next((data[:, names.index(c)] for c in ("magnitude", "mag", "t") if c in names), None)
    return _field_to_profile(path, cols, mag, meta, lu, tu, fmt="field-text", **kw)


# ----------------------------------------------------------------------------- arrays

def _read_arrays(path):
    ext = os.path.splitext(str(path))[1].lower()
    arrays, meta = {}, {}
    try:
        if ext in (".h5", ".hdf5"):
            import h5py
            with h5py.File(path, "r") as f:
                for k, v in f.attrs.items():
                    meta[k.lower()] = v.decode() if isinstance(v, bytes) else v
                for k in f.keys():
                    if isinstance(f[k], h5py.Dataset):
                        arrays[k] = f[k][()]
        elif ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                for k in z.files:
                    arrays[k] = z[k]
        elif ext == ".mat":
            from scipy.io import loadmat
            for k, v in loadmat(path).items():
                if not k.startswith("__"):
                    arrays[k] = v
        else:
            raise MSMInputError(path, f"unsupported file extension '{ext}'")
    except MSMInputError:
        raise
    except Exception as exc:  # unreadable/corrupt file
        raise MSMInputError(path, f"cannot read file: {exc}") from None
    for k in list(arrays):
        if k.lower() in ("length_unit", "traction_unit", "center", "centre", "pixel_size"):
            v = arrays.pop(k)
            if isinstance(v, np.ndarray) and v.dtype.kind in "US":
                v = str(np.asarray(v).ravel()[0]).strip()
            elif isinstance(v, np.ndarray) and v.dtype.kind in "fiu":
                v = np.asarray(v, float).ravel()
                v = v.tolist() if v.size > 1 else float(v[0])
            meta[k.lower().replace("centre", "center")] = v
    return arrays, meta


def _check_converted(path, name, a, unit) -> None:
    """A finite value that overflows when converted to um or kPa (1e306 MPa) is an input error."""
    if not np.isfinite(a).all():
        i = np.argwhere(~np.isfinite(a))[0]
        raise MSMInputError(path, "a value overflows when converted to kPa"
                            + (f" from {unit}" if unit else "") + " (out of float64's range)",
                            column=name, row=int(i[-1]) + 1)


def _check_finite(path, name, a):
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise MSMInputError(path, f"expected numbers, got dtype {a.dtype}", column=name)
    a = a.astype(float)
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise MSMInputError(path, f"NaN or infinite value at index {idx}", column=name,
                            row=idx[0] + 1 if len(idx) == 1 else idx)
    return a


def _read_array_file(path, lu_opt, tu_opt, **kw):
    arrays, meta = _read_arrays(path)
    keys = {k.lower(): k for k in arrays}
    lu, tu = _resolve_units(path, meta, lu_opt, tu_opt)
    if "r" in keys:
        r = _check_finite(path, keys["r"], arrays[keys["r"]]).ravel()
        if "t" not in keys:
            raise MSMInputError(path, "radial profile needs an array 'T' next to 'r'; the file has: "
                                + ", ".join(sorted(arrays)), column="T")
        T = _check_finite(path, keys["t"], arrays[keys["t"]])
        T = T.reshape(1, -1) if T.ndim == 1 or 1 in T.shape and T.ndim == 2 and \
            T.shape[0] == 1 else T
        if T.ndim != 2 or T.shape[1] != r.shape[0]:
            if T.ndim == 2 and T.shape[0] == r.shape[0]:
                T = T.T  # MATLAB column layout
            else:
                raise MSMInputError(path, f"shape {T.shape} does not match r ({r.shape[0]},)",
                                    column=keys["t"])
        sd = None
        if "t_sd" in keys:
            sd = _check_finite(path, keys["t_sd"], arrays[keys["t_sd"]])
            sd = sd.reshape(T.shape) if sd.size == T.size else None
            if sd is None:
                raise MSMInputError(path, "shape does not match T", column=keys["t_sd"])
        names = [f"{os.path.basename(str(path))}[{i}]" for i in range(T.shape[0])]
        m = {"format": "radial-array", "length_unit": lu, "traction_unit": tu}
        return _finish_radial(path, r, T, sd, names, LENGTH_UNITS[lu], TRACTION_UNITS[tu], m)
    if "t_z" in keys and "tz" not in keys:
        keys["tz"] = keys["t_z"]
    names = _FIELD_Z if ("tz" in keys and "tx" not in keys) else _FIELD
    cols = {}
    for c in names:
        if c not in keys:
            raise MSMInputError(path, "missing array for a 2D traction field (x, y, tx, ty), a normal-traction "
                                      "map (x, y, tz) or a radial profile (r, T); the file has: "
                                      + (", ".join(sorted(arrays)) or "no arrays"), column=c)
        cols[c] = _check_finite(path, keys[c], arrays[keys[c]])
    val = names[2]
    if "x" in keys and cols["x"].ndim == 1 and cols[val].ndim == 2 and \
            cols[val].shape == (cols["y"].size, cols["x"].size):
        cols["x"], cols["y"] = np.meshgrid(cols["x"], cols["y"])  # axes + (ny, nx) grids
    shp = cols[val].shape
    for c in names:
        if cols[c].shape != shp:
            raise MSMInputError(path, f"shape {cols[c].shape} differs from {val} {shp}", column=c)
        cols[c] = cols[c].ravel()
    mag = None
    for c in ("magnitude", "mag"):
        if c in keys:
            mag = _check_finite(path, keys[c], arrays[keys[c]]).ravel()
    return _field_to_profile(path, cols, mag, meta, lu, tu,
                             fmt=f"field-{os.path.splitext(str(path))[1][1:].lower()}", **kw)


# ----------------------------------------------------------------------------- fields

def azimuthal_average(x, y, tx, ty, center, bin_width, r_max):
    """Radial profile of ``T_r = t . e_r`` on nodes ``r_k = k * bin_width``, ``k = 0..K``.

    Parameters
    ----------
    x, y : (N,) positions (um); tx, ty : (N,) traction components (kPa).
    center : (2,) um.  bin_width : um.  r_max : um (``K = floor(r_max / bin_width)``).

    Returns
    -------
    r (K+1,), T (K+1,), sd (K+1,) azimuthal standard deviation, n (K+1,) counts.
    Node ``k > 0`` averages the points with ``|rho - r_k| < bin_width / 2``; node 0 is set
    to 0 (``T_r`` is odd in r; ``e_r`` is undefined on the axis).
    """
    dx, dy = x - center[0], y - center[1]
    rho = np.hypot(dx, dy)
    ok = rho > 0
    tr = (tx[ok] * dx[ok] + ty[ok] * dy[ok]) / rho[ok]
    r, mean, sd, n = azimuthal_average_scalar(x[ok], y[ok], tr, center, bin_width, r_max)
    mean[0], sd[0], n[0] = 0.0, 0.0, 0.0
    return r, mean, sd, n


def azimuthal_average_scalar(x, y, v, center, bin_width, r_max):
    """Radial profile of a scalar field ``v`` (e.g. the normal traction, kPa) on nodes
    ``r_k = k * bin_width``, ``k = 0..K``: the mean, azimuthal standard deviation and count
    of the points with ``|rho - r_k| < bin_width / 2`` (node 0: ``rho < bin_width / 2``;
    a scalar field is even in r, so the axis holds a value). Shapes as
    :func:`azimuthal_average`. The binning is :func:`cryptinfer.traction.radial_profile`'s,
    with unit weights (every pixel the same area).
    """
    import torch

    from ..traction import radial_profile
    K = int(math.floor(r_max / bin_width + 1e-9))
    edges = np.concatenate([[0.0], (np.arange(K + 1) + 0.5) * bin_width])
    T = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))
    p = radial_profile(T(np.stack([x, y], 1)), T(v), T(np.ones(len(v))), centre=T(center), bins=T(edges), sectors=1)
    n = p["count"].numpy().astype(float)
    mean = p["mean"].numpy()
    with np.errstate(invalid="ignore", divide="ignore"):   # the sample SD (n - 1) from the population one
        sd = np.where(n > 1, p["std"].numpy() * np.sqrt(n / np.maximum(n - 1, 1)), 0.0)
    return np.arange(K + 1) * bin_width, mean, sd, n


def _field_to_profile(path, cols, mag, meta, lu, tu, fmt, pixel_size=None, center=None,
                      bin_width=None, r_max=None):
    lf, tf = LENGTH_UNITS[lu], TRACTION_UNITS[tu]
    ps = pixel_size if pixel_size is not None else meta.get("pixel_size")
    ps_src = "option" if pixel_size is not None else ("file" if ps is not None else None)
    if ps is not None:
        try:
            ps = float(ps)
        except (TypeError, ValueError):
            ps = math.nan
        if not (math.isfinite(ps) and ps > 0):
            raise MSMInputError(path, f"pixel_size must be a positive number, got {meta.get('pixel_size')!r}",
                                column="pixel_size")
    scale = lf * (ps if ps is not None else 1.0)  # file coordinate -> um
    x, y = cols["x"] * scale, cols["y"] * scale
    normal = "tz" in cols
    if not normal:
        tx, ty = cols["tx"] * tf, cols["ty"] * tf
        _check_converted(path, "tx", tx, tu)
        _check_converted(path, "ty", ty, tu)
    else:
        _check_converted(path, "tz", cols["tz"] * tf, tu)
    if mag is not None:
        rel = np.abs(np.hypot(cols["tx"], cols["ty"]) - mag) > 1e-3 * max(np.abs(mag).max(),
                                                                         1e-300)
        if rel.any():
            i = int(np.nonzero(rel)[0][0])
            raise MSMInputError(path, f"magnitude {mag[i]} differs from sqrt(tx^2 + ty^2) = "
                                      f"{math.hypot(cols['tx'][i], cols['ty'][i])}",
                                column="magnitude", row=i + 1)
    if center is not None:
        c, src = np.asarray(center, float) * scale, "option --center"
    elif meta.get("center") is not None:
        cv = meta["center"]
        cv = [float(v) for v in (cv.replace(",", " ").split() if isinstance(cv, str) else cv)]
        if len(cv) != 2:
            raise MSMInputError(path, f"center attribute must have 2 values, got {cv}",
                                column="center")
        c, src = np.asarray(cv) * scale, "file attribute 'center'"
    else:
        c = np.array([(x.min() + x.max()) / 2, (y.min() + y.max()) / 2])
        src = "estimate: centre of the field's bounding box"
    log.info("%s: centre (%.4g, %.4g) um from %s", path, c[0], c[1], src)
    if not (x.min() < c[0] < x.max() and y.min() < c[1] < y.max()):
        raise MSMInputError(path, f"centre ({c[0]:.4g}, {c[1]:.4g}) um lies outside the field",
                            column="center")
    if bin_width is None:
        ux = np.unique(np.round(x, 9))
        d = np.diff(ux)
        bin_width = float(np.median(d[d > 0])) if d.size else 0.0
        bw_src = "grid spacing"
    else:
        bw_src = "option"
    if not bin_width > 0:
        raise MSMInputError(path, "cannot estimate the grid spacing; pass --bin-width")
    rm = min(c[0] - x.min(), x.max() - c[0], c[1] - y.min(), y.max() - c[1]) \
        if r_max is None else float(r_max)
    if normal:
        r, T, sd_az, n = azimuthal_average_scalar(x, y, cols["tz"] * tf, c, bin_width, rm)
    else:
        r, T, sd_az, n = azimuthal_average(x, y, tx, ty, c, bin_width, rm)
    if r.shape[0] < 3:
        raise MSMInputError(path, f"fewer than 3 radial nodes (bin width {bin_width:.4g} um, "
                                  f"r_max {rm:.4g} um)", column="r")
    empty = np.nonzero(n[(0 if normal else 1):] == 0)[0]
    if empty.size:
        k = int(empty[0]) + (0 if normal else 1)
        raise MSMInputError(path, f"radial bin {k} (r = {r[k]:.4g} um) holds no points; use a "
                                  f"larger --bin-width", column="r", row=k + 1)
    m = {"format": fmt, "length_unit": lu, "traction_unit": tu, "center_um": c.tolist(),
         "center_source": src, "pixel_size": None if ps is None else float(ps),
         "pixel_size_source": ps_src, "bin_width_um": float(bin_width),
         "bin_width_source": bw_src, "r_max_um": float(rm), "n_points": int(x.size),
         "bin_counts": n.tolist(), "T_azimuthal_sd_kPa": sd_az.tolist(),
         "quantity": "normal" if normal else "radial"}
    name = os.path.splitext(os.path.basename(str(path)))[0]
    return Profiles(r=r, T=T[None], sd=None, names=[name], source=str(path), meta=m)


# ----------------------------------------------------------------------------- entry

def read_profiles(path, *, length_unit=None, traction_unit=None, pixel_size=None,
                  center=None, bin_width=None, r_max=None) -> Profiles:
    """Read radial traction profiles from ``path`` (any supported format).

    Parameters
    ----------
    path : str or PathLike
    length_unit, traction_unit : str, optional
        Units of the file's lengths and tractions (``um|m|mm|nm``; ``kPa|Pa|MPa|nN/um2|
        pN/um2``); required unless the file declares them; must agree if both do.
    pixel_size : float, optional
        Field files only: the x, y columns are pixel indices and one pixel is
        ``pixel_size`` length units.
    center : (float, float), optional
        Field files: crypt axis in file coordinates (pixels when ``pixel_size`` is given).
        Default: the file's ``center`` attribute, else the centre of the bounding box.
    bin_width, r_max : float, optional
        Field files: radial bin width and largest radius, in um (defaults: the grid
        spacing; the largest circle around the centre that fits in the field).

    Returns
    -------
    Profiles
        In um and kPa, ``r[0] = 0``.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise MSMInputError(path, "file not found")
    ext = os.path.splitext(path)[1].lower()
    field_kw = dict(pixel_size=pixel_size, center=center, bin_width=bin_width, r_max=r_max)
    if ext in (".h5", ".hdf5", ".npz", ".mat"):
        return _read_array_file(path, length_unit, traction_unit, **field_kw)
    meta, header, rows = _read_text(path)
    lu, tu = _resolve_units(path, meta, length_unit, traction_unit)
    if header is not None:
        low = [c.lower() for c in header[1]]
        radial = "r" in low or any(re.fullmatch(r"(t|sd)(_.*)?", c) and c not in ("t", "tx",
                                   "ty", "t_z") or c == "t" and "x" not in low for c in low)
        if radial or "x" not in low:
            if not radial:
                raise MSMInputError(path, "missing column: expected 'r' and 'T_<name>' (radial "
                                          "profile) or 'x y tx ty' (2D field)", column="r",
                                    row="header")
            return _read_radial_text(path, meta, header, rows, lu, tu)
    return _read_field_text(path, meta, header, rows, lu, tu, **field_kw)


def common_grid(profiles: list, resample: bool = False):
    """Stack profiles from several files into one batch on a common grid.

    Equal grids (``np.allclose``, rtol 1e-9) are required unless ``resample``: then every
    profile is linearly interpolated (values and standard deviations) onto the first file's
    grid truncated to the smallest ``r_max``.

    Returns
    -------
    r (M,), T (B, M), sd (B, M) or None, names (B,), sources (B,)
    """
    ref = profiles[0]
    r = ref.r
    if resample:
        rmax = min(p.r[-1] for p in profiles)
        r = ref.r[ref.r <= rmax * (1 + 1e-12)]
        if r.shape[0] < 3:
            raise MSMInputError(ref.source, "common grid has fewer than 3 nodes", column="r")
    Ts, sds, names, srcs = [], [], [], []
    any_sd = any(p.sd is not None for p in profiles)
    for p in profiles:
        if not resample:
            if p.r.shape != r.shape or not np.allclose(p.r, r, rtol=1e-9, atol=1e-12):
                raise MSMInputError(p.source, f"radial grid ({p.r.shape[0]} nodes, r_max "
                                              f"{p.r[-1]:.6g} um) differs from {ref.source} "
                                              f"({r.shape[0]} nodes, r_max {r[-1]:.6g} um); "
                                              f"pass --resample", column="r")
            T, sd = p.T, p.sd
        else:
            T = np.stack([np.interp(r, p.r, t) for t in p.T])
            sd = None if p.sd is None else np.stack([np.interp(r, p.r, s) for s in p.sd])
        if any_sd and sd is None:
            raise MSMInputError(p.source, "has no standard-deviation columns while other inputs "
                                          "do; give all or none", column="sd_<name>")
        Ts.append(T)
        sds.append(sd)
        names += [f"{os.path.basename(p.source)}:{n}" for n in p.names]
        srcs += [p.source] * T.shape[0]
    T = np.concatenate(Ts)
    sd = np.concatenate(sds) if any_sd else None
    return r, T, sd, names, srcs
