"""Viewer files and JSON summaries (archives for the crypt scenes come with them)."""
from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import meshio
import numpy as np

from .mesh import Monolayer

__all__ = ["write_vtu", "write_gel_vtu", "write_json_atomic", "atomic_path"]


@contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path beside ``path``; on success move it onto ``path`` (``os.replace``),
    on any exception remove it. A reader never sees a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".tmp-{path.name}-", suffix=suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_vtu(path, mono: Monolayer, x, gamma=None, point_data=None) -> Path:
    """Write the tissue at positions ``x`` (N, 3) as a VTU of triangles (ParaView opens it).

    Cell data: ``face_kind`` (0 apical, 1 basal, 2 lateral, 3 boundary), ``face``,
    ``owner0``/``owner1`` (cells, -1 none) and, if given, ``tension`` (sum of the owners'
    tensions of each triangle's face, the unit of ``gamma``). ``point_data``: optional dict of
    (N,) nodal arrays (e.g. normal traction).
    """
    x = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=np.float64)
    data = {"face_kind": [mono.face_kind[mono.tri_face]], "face": [mono.tri_face],
            "owner0": [mono.tri_cells[:, 0]], "owner1": [mono.tri_cells[:, 1]]}
    if gamma is not None:
        g = np.asarray(gamma.detach().cpu() if hasattr(gamma, "detach") else gamma)[mono.tri_face]
        data["tension"] = [np.where(mono.tri_cells >= 0, g, 0.0).sum(1)]
    path = Path(path)
    pdata = {k: np.asarray(v, dtype=np.float64) for k, v in (point_data or {}).items()}
    meshio.write(path, meshio.Mesh(x, [("triangle", np.asarray(mono.tri))], cell_data=data, point_data=pdata))
    return path


def write_gel_vtu(path, gel, x, point_data=None) -> Path:
    """Write the gel block as a VTU of tetrahedra at its *reference* positions with the nodal
    ``displacement`` (um) as point data: ParaView's "Warp By Vector" shows the deformed gel.

    ``gel`` a :class:`~cryptinfer.gel.GelMesh`, ``x`` (N, 3) joint positions (um).
    Cell data: ``layer`` (0 = top). ``point_data``: optional dict of (G,) or (G, 3) arrays
    over the gel's nodes (``gel.gel_nodes`` order).
    """
    x = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=np.float64)
    nodes = np.asarray(gel.gel_nodes)
    local = -np.ones(gel.n_nodes, np.int64)
    local[nodes] = np.arange(len(nodes))
    X = np.asarray(gel.X)[nodes]
    pdata = {"displacement": x[nodes] - X}
    pdata.update({k: np.asarray(v, dtype=np.float64) for k, v in (point_data or {}).items()})
    path = Path(path)
    meshio.write(path, meshio.Mesh(X, [("tetra", local[np.asarray(gel.tets)])],
                                   cell_data={"layer": [np.asarray(gel.tet_layer)]}, point_data=pdata))
    return path


def write_json_atomic(path, obj) -> Path:
    """Write JSON to ``path`` through a temporary file and an atomic rename (never half-written)."""
    path = Path(path)
    with atomic_path(path, ".json") as tmp, open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=_default)
    return path


def _default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)
