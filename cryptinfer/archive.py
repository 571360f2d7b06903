"""The result archive of a crypt scene: one named HDF5 file (h5py).

Layout
------
::

    /                              attrs: format = "cryptinfer-archive", format_version = 1
    /config                        attr json: the resolved configuration (JSON)
    /meta                          attrs: versions, units, signs (JSON each), created (UTC ISO 8601)
    /mesh/reference_positions      (N, 3) float, units = length (um)
    /mesh/final_positions          (N, 3) float, units = length (um)
    /mesh/topology/<name>          int arrays (tri, tri_face, face_kind, ...), units = "1"
    /cells/volume                  (C,) units = length^3 (um^3)
    /cells/volume_rel_error        (C,) or scalar, (V - V0) / V0, units = "1"
    /energy                        attrs: one float per energy term (units = force*length,
                                   "nN um" = fJ), plus attr units
    /solver                        attr json: the solver report (JSON)
    /traction/<name>               arrays of the traction dict (nodes, points, force_z, area,
                                   traction, traction_filtered, ...)
    /traction/profile/<name>       arrays of the radial profile (r_edges, r_centres, mean, std,
                                   count, weight, sector_means, sector_spread, ...)
    /gel/...                       only with a deformable substrate: the gel mesh
                                   (reference/final positions, tets), interface fields
                                   (normal/radial tractions, indentation), their profiles
                                   and the gel's force balance (same tree rules as /extra)
    /cut/...                       only with a laser cut: points, recoil (um), the cut triangles,
                                   the region and the step (same tree rules as /extra)
    /extra/...                     optional: nested dicts become groups, arrays become
                                   datasets, str/int/float/bool become attributes

Every dataset carries a ``units`` attribute. The units follow ``units`` (stored in
``/meta``): ``units["length"]`` (default "um"), ``units["force"]`` (default "nN") and
``units["traction"]`` (default force/length^2, "kPa" for um and nN); known dataset names map
to them (``force_z`` -> force, ``area`` -> length^2, ``traction*``/``mean``/``std``/
``sector_*`` -> traction, ``r_*``/``points``/``indentation``/``displacement`` -> length,
``nodes``/``count`` -> "1"). An explicit entry ``units["/traction/<name>"] = "..."`` (a key
that is a dataset path) overrides; names neither known nor given get ``"unspecified"``.
In a dimensionless scene, pass e.g. ``units={"length": "cell width", "force":
"gamma_max * cell width"}``.

Writing is atomic: the file is written to a temporary file in the target directory and
moved into place with :func:`os.replace`; on any exception the temporary file is removed
and an existing file at ``path`` is left untouched. JSON serialisation is strict (numpy and
torch arrays and scalars are converted; any other object raises ``TypeError``).
"""
from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from .h5io import as_array as _array, atomic_h5, check_name as _check_name, write_dataset, write_tree

__all__ = ["write_archive", "read_archive", "FORMAT", "FORMAT_VERSION"]

FORMAT = "cryptinfer-archive"
FORMAT_VERSION = 1

_LENGTH_NAMES = {"points", "indentation", "displacement", "r", "r_centres", "r_edges", "positions",
                 "reference_positions", "final_positions", "indentation_filtered", "depths"}
_TRACTION_NAMES = {"traction", "traction_filtered", "mean", "std", "sector_means", "sector_spread",
                   "normal_traction", "tangential_traction", "measured_mean", "measured_std",
                   "normal_traction_filtered", "radial_traction", "radial_traction_filtered", "azimuthal_traction"}
_COUNT_NAMES = {"nodes", "count", "index", "cells", "tets", "tet_layer", "top_nodes", "normal"}


def _json_default(o):
    if hasattr(o, "detach"):  # torch tensor
        o = o.detach().cpu().numpy()
    if isinstance(o, np.ndarray):
        if o.dtype == object:
            raise TypeError("object arrays are not JSON serialisable")
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"object of type {type(o).__name__} is not JSON serialisable")


def _dumps(obj, what: str) -> str:
    try:
        return json.dumps(obj, default=_json_default, allow_nan=True, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{what} is not JSON serialisable: {e}") from e


def _unit_table(units: Mapping[str, Any]) -> dict:
    L = str(units.get("length", "um"))
    F = str(units.get("force", "nN"))
    default_t = "kPa" if (L, F) == ("um", "nN") else f"{F}/{L}^2"
    return {"length": L, "force": F, "area": f"{L}^2", "volume": f"{L}^3",
            "traction": str(units.get("traction", default_t)), "energy": str(units.get("energy", f"{F} {L}")),
            "1": "1"}


def _unit_for(path: str, name: str, units: Mapping[str, Any], table: dict) -> str:
    if path in units:
        return str(units[path])
    if name in _LENGTH_NAMES or name.startswith("r_"):
        return table["length"]
    if name in _TRACTION_NAMES or name.startswith("traction") or name.startswith("sector_"):
        return table["traction"]
    if name in ("force_z", "force", "forces", "reaction"):
        return table["force"]
    if name in ("area", "weight", "areas"):
        return table["area"]
    if name in ("volume", "volumes"):
        return table["volume"]
    if name in _COUNT_NAMES:
        return "1"
    return "unspecified"


def _write(f: h5py.File, a: dict) -> None:
    units, table = a["units"], _unit_table(a["units"])

    def unit_for(path: str, name: str) -> str:
        return _unit_for(path, name, units, table)
    f.attrs["format"] = FORMAT
    f.attrs["format_version"] = FORMAT_VERSION
    rep = a["solver_report"] if isinstance(a["solver_report"], dict) else {}
    ok, msg = a["outcome"] if a.get("outcome") is not None else (rep.get("success"), rep.get("message", ""))
    if ok is not None:   # a failed run says so where a reader looks first
        f.attrs["success"] = bool(ok)
        f.attrs["status"] = "converged" if ok else f"FAILED: {msg}"
    f.create_group("config").attrs["json"] = _dumps(a["config"], "config")
    meta = f.create_group("meta")
    meta.attrs["versions"] = _dumps(a["versions"], "versions")
    meta.attrs["units"] = _dumps(units, "units")
    meta.attrs["signs"] = _dumps(a["signs"], "signs")
    meta.attrs["created"] = datetime.now(timezone.utc).isoformat(timespec="seconds")

    mesh = f.create_group("mesh")
    X = _array(a["reference_positions"], "reference_positions")
    x = _array(a["final_positions"], "final_positions")
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"reference_positions must have shape (N, 3), got {X.shape}")
    if x.shape != X.shape:
        raise ValueError(f"final_positions must have shape {X.shape}, got {x.shape}")
    write_dataset(mesh, "reference_positions", X, units.get("/mesh/reference_positions", table["length"]), "reference_positions")
    write_dataset(mesh, "final_positions", x, units.get("/mesh/final_positions", table["length"]), "final_positions")
    topo = mesh.create_group("topology")
    for k, v in a["topology"].items():
        arr = _array(v, f"topology/{_check_name(k, 'topology')}")
        if arr.dtype.kind not in "iub":
            raise ValueError(f"topology/{k} must be an integer (or bool) array, got dtype {arr.dtype}")
        write_dataset(topo, k, arr, "1", f"topology/{k}")

    cells = f.create_group("cells")
    V = _array(a["cell_volumes"], "cell_volumes")
    if V.ndim != 1:
        raise ValueError(f"cell_volumes must have shape (C,), got {V.shape}")
    err = _array(a["volume_rel_error"], "volume_rel_error")
    if err.shape not in (V.shape, ()):
        raise ValueError(f"volume_rel_error must have shape {V.shape} or be a scalar, got {err.shape}")
    write_dataset(cells, "volume", V, table["volume"], "cell_volumes")
    write_dataset(cells, "volume_rel_error", err, "1", "volume_rel_error")

    energy = f.create_group("energy")
    energy.attrs["units"] = table["energy"]
    for k, v in a["energy_breakdown"].items():
        if _check_name(k, "energy_breakdown") == "units":
            raise ValueError("energy_breakdown: 'units' is reserved")
        energy.attrs[k] = float(v)

    f.create_group("solver").attrs["json"] = _dumps(a["solver_report"], "solver_report")

    tr = f.create_group("traction")
    for k, v in a["traction"].items():
        if _check_name(k, "traction") == "profile":
            raise ValueError("traction: the name 'profile' is reserved for /traction/profile")
        write_dataset(tr, k, v, _unit_for(f"/traction/{k}", k, units, table), f"traction/{k}")
    prof = tr.create_group("profile")
    for k, v in a["profile"].items():
        write_dataset(prof, _check_name(k, "profile"), v, _unit_for(f"/traction/profile/{k}", k, units, table),
                 f"profile/{k}")
    if a.get("gel") is not None:
        write_tree(f.create_group("gel"), a["gel"], unit_for, "gel")
    if a.get("cut") is not None:
        write_tree(f.create_group("cut"), a["cut"], unit_for, "cut")
    if a["extra"] is not None:
        if not isinstance(a["extra"], Mapping):
            raise TypeError(f"extra must be a dict or None, got {type(a['extra']).__name__}")
        write_tree(f.create_group("extra"), a["extra"], unit_for, "extra")


def write_archive(path, *, config: dict, versions: dict, units: dict, signs: dict, reference_positions,
                  final_positions, topology: dict, cell_volumes, volume_rel_error, energy_breakdown: dict,
                  solver_report: dict, traction: dict, profile: dict, extra: dict | None = None,
                  gel: dict | None = None, cut: dict | None = None, outcome: tuple | None = None) -> Path:
    """Write a scene's results to one HDF5 archive, atomically (layout: module docstring).

    Parameters
    ----------
    path : target file (``.h5``); its directory must exist.
    config : resolved configuration (JSON-serialisable). versions : package versions.
    units : unit names (``length``, ``force``, optional ``traction``/``energy`` and
        per-dataset overrides keyed by dataset path). signs : sign conventions (strings).
    reference_positions, final_positions : (N, 3) positions (length unit).
    topology : name -> int array (e.g. ``tri`` (T, 3), ``tri_face`` (T,), ``face_kind`` (F,)).
    cell_volumes : (C,) volumes; volume_rel_error : (C,) or scalar ``(V - V0) / V0``.
    energy_breakdown : term name -> energy (force * length).
    solver_report : JSON-serialisable report of the solver.
    traction : name -> array (see :func:`cryptinfer.traction.normal_traction`).
    profile : name -> array (see :func:`cryptinfer.traction.radial_profile`).
    extra : optional nested dict of arrays and scalars.
    gel : optional nested dict (deformable substrate only), written under ``/gel``.
    cut : optional nested dict (a scene with ``[cut]``), written under ``/cut``.
    outcome : ``(success, message)`` of the whole run for the root attributes ``success`` and
        ``status`` (default: the solver report's; a run with a failed cut fails though its
        equilibrium converged).

    Returns the path. Raises ``ValueError`` for wrong shapes or names and ``TypeError`` for
    values that cannot be stored; in either case no file (and no temporary file) remains.
    Tensors are detached and moved to the CPU.
    """
    path = Path(path)
    args = dict(config=config, versions=versions, units=dict(units), signs=signs,
                reference_positions=reference_positions, final_positions=final_positions, topology=topology,
                cell_volumes=cell_volumes, volume_rel_error=volume_rel_error, energy_breakdown=energy_breakdown,
                solver_report=solver_report, traction=traction, profile=profile, extra=extra, gel=gel, cut=cut,
                outcome=outcome)
    with atomic_h5(path) as f:
        _write(f, args)
    return path


def _read_value(obj):
    if isinstance(obj, h5py.Dataset):
        v = obj[()]
        return v if isinstance(v, np.ndarray) else np.asarray(v)
    return None


def _attr(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_tree(group: h5py.Group) -> dict:
    out = {k: _attr(v) for k, v in group.attrs.items()}
    for k, v in group.items():
        out[k] = _read_tree(v) if isinstance(v, h5py.Group) else _read_value(v)
    return out


def read_archive(path) -> dict:
    """Read an archive written by :func:`write_archive`.

    Returns a dict with the keyword names of :func:`write_archive` (``config``,
    ``versions``, ``units``, ``signs``, ``solver_report`` parsed from JSON; arrays as numpy;
    ``energy_breakdown`` as floats; ``extra`` and ``gel`` as nested dicts or None), plus ``created``
    (UTC timestamp), ``format_version`` and ``dataset_units`` (dataset path -> units).
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        if _attr(f.attrs.get("format")) != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} file")
        units_of = {}
        f.visititems(lambda n, o: units_of.__setitem__("/" + n, _attr(o.attrs["units"]))
                     if isinstance(o, h5py.Dataset) and "units" in o.attrs else None)
        meta = f["meta"].attrs
        tr = f["traction"]
        out = {
            "format_version": int(f.attrs["format_version"]),
            "config": json.loads(f["config"].attrs["json"]),
            "versions": json.loads(meta["versions"]),
            "units": json.loads(meta["units"]),
            "signs": json.loads(meta["signs"]),
            "created": _attr(meta["created"]),
            "reference_positions": f["mesh/reference_positions"][()],
            "final_positions": f["mesh/final_positions"][()],
            "topology": {k: v[()] for k, v in f["mesh/topology"].items()},
            "cell_volumes": f["cells/volume"][()],
            "volume_rel_error": np.asarray(f["cells/volume_rel_error"][()]),
            "energy_breakdown": {k: float(v) for k, v in f["energy"].attrs.items() if k != "units"},
            "solver_report": json.loads(f["solver"].attrs["json"]),
            "traction": {k: v[()] for k, v in tr.items() if isinstance(v, h5py.Dataset)},
            "profile": {k: v[()] for k, v in tr["profile"].items()},
            "extra": _read_tree(f["extra"]) if "extra" in f else None,
            "gel": _read_tree(f["gel"]) if "gel" in f else None,
            "dataset_units": units_of,
        }
    return out
