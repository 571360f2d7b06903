"""Writing HDF5 files (h5py): the one set of helpers behind every HDF5 file the package writes
(the scene archive, ``ensemble.h5``, the MSM archive and ``fit.h5``).

- :func:`as_array` converts a tensor (detached, moved to the CPU) or array-like to numpy and
  refuses object arrays (and text, unless asked for);
- :func:`write_dataset` writes one dataset with a ``units`` attribute (gzip from 4096
  values on, unless asked not to; text arrays as variable-length UTF-8 strings);
- :func:`write_tree` writes a nested mapping: mappings become groups, arrays datasets,
  ``str``/``bool``/``int``/``float`` attributes;
- :func:`write_flat` writes a flat name -> array mapping with root attributes to a temporary
  file, for a command that publishes it with its figure;
- :func:`staged_h5` opens a private temporary file beside the target and yields it with its
  path, for a caller that publishes several files together (:func:`cryptinfer.io.atomic_replace`);
  on an error or an interrupt the temporary file is removed;
- :func:`atomic_h5` is the same for one file, published onto its target when the block
  succeeds (a reader never sees a half-written file; an existing file is left untouched on
  failure).
"""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Mapping

import h5py
import numpy as np

from .io import atomic_path, tmp_beside

__all__ = ["as_array", "check_name", "write_dataset", "write_tree", "write_flat", "staged_h5", "atomic_h5",
           "COMPRESS_ABOVE"]

COMPRESS_ABOVE = 4096   # datasets with at least this many values are gzip-compressed (level 4)


def as_array(a, what: str, *, text: bool = False) -> np.ndarray:
    """``a`` as a numpy array (a tensor is detached and copied to the CPU).

    Raises ``TypeError`` naming ``what`` for object arrays, and for text arrays unless
    ``text`` is true."""
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    arr = np.asarray(a)
    if arr.dtype == object or arr.dtype.kind == "V" or (arr.dtype.kind in "US" and not text):
        raise TypeError(f"{what} must be a numeric or bool array, got dtype {arr.dtype}")
    return arr


def write_dataset(group: h5py.Group, name: str, data, units: str | None, what: str | None = None,
                  *, text: bool = False, compress: bool = True) -> h5py.Dataset:
    """Create ``group[name]`` from ``data`` (see :func:`as_array`) with attribute ``units``
    (none if ``units`` is None). ``name`` may contain '/' (intermediate groups are created).
    ``compress``: gzip (level 4) when the dataset has :data:`COMPRESS_ABOVE` values or more."""
    arr = as_array(data, what or name, text=text)
    if arr.dtype.kind in "US":
        arr = np.char.decode(arr, "utf-8") if arr.dtype.kind == "S" else arr
        arr = arr.astype(h5py.string_dtype())
    kw = {"compression": "gzip", "compression_opts": 4} if compress and arr.size >= COMPRESS_ABOVE else {}
    ds = group.create_dataset(name, data=arr, **kw)
    if units is not None:
        ds.attrs["units"] = units
    return ds


def check_name(name, what: str) -> str:
    """``name`` if it is a non-empty string without '/' that does not start with '.'."""
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        raise ValueError(f"{what}: names must be non-empty strings without '/', got {name!r}")
    return name


def write_tree(group: h5py.Group, tree: Mapping, unit_for: Callable[[str, str], str], what: str) -> None:
    """Write the nested mapping ``tree`` into ``group``: a mapping becomes a group, a
    ``str``/``bool``/``int``/``float``/numpy scalar an attribute, anything else a numeric
    dataset whose units are ``unit_for(dataset path, name)``. Names are checked with
    :func:`check_name`; errors name ``what`` and the path."""
    for k, v in tree.items():
        k = check_name(k, what)
        if isinstance(v, Mapping):
            write_tree(group.create_group(k), v, unit_for, f"{what}/{k}")
        elif isinstance(v, (str, bool, int, float, np.generic)):
            group.attrs[k] = v
        else:
            write_dataset(group, k, v, unit_for(f"{group.name}/{k}", k), f"{what}/{k}")


def write_flat(path, datasets: Mapping, attrs: Mapping, units: Mapping, compress: bool = False) -> str:
    """Write root attributes ``attrs`` (non-scalar values as JSON) and ``datasets`` (name ->
    array, or None to skip; '/'-separated names make groups; text allowed), each with
    ``units[name]`` where given, into a temporary file beside ``path``; returns its path, for
    :func:`cryptinfer.io.atomic_replace` to publish with the files written beside it.
    ``compress``: gzip datasets of :data:`COMPRESS_ABOVE` values or more (off: the MSM and
    fit archives are small and read by other tools)."""
    with staged_h5(path) as (f, tmp):
        for k, v in attrs.items():
            f.attrs[k] = v if isinstance(v, (str, int, float, np.ndarray)) else json.dumps(v)
        for name, arr in datasets.items():
            if arr is not None:
                write_dataset(f, name, arr, units.get(name), name, text=True, compress=compress)
    return tmp


@contextmanager
def staged_h5(path, suffix: str = ".h5.tmp"):
    """Yield ``(file, tmp)``: an open ``h5py.File`` on a private temporary file beside ``path``
    and its path. The file is closed when the block ends; the caller publishes ``tmp``. On an
    error or an interrupt the temporary file is removed."""
    tmp = tmp_beside(path, suffix)
    try:
        with h5py.File(tmp, "w") as f:
            yield f, tmp
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@contextmanager
def atomic_h5(path):
    """Yield an open ``h5py.File`` that replaces ``path`` when the block succeeds."""
    with atomic_path(Path(path), ".h5") as tmp, h5py.File(tmp, "w") as f:
        yield f
