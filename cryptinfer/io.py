"""Output files: viewer files, JSON summaries, and the helpers every command writes with.

The helpers (one of each in the package): :func:`tmp_beside` and :func:`atomic_path` (a
temporary file beside its target, published by ``os.replace``), :func:`atomic_replace`
(publish several together, with the umask's mode), :func:`umask_mode`,
:func:`check_output_dir` (before any work) and :func:`versions` (recorded with every
result).
"""
from __future__ import annotations

import json
import os
import platform
import socket
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import meshio
import numpy as np

from .mesh import Monolayer

__all__ = ["write_vtu", "write_gel_vtu", "write_json_atomic", "atomic_path", "tmp_beside", "atomic_replace",
           "umask_mode", "check_output_dir", "versions"]


def versions() -> dict:
    """Software versions recorded with every result."""
    import h5py
    import scipy
    import torch
    try:
        from importlib.metadata import version
        ci = version("cryptinfer")
    except Exception:
        from . import __version__
        ci = f"{__version__} (not installed)"
    return {"cryptinfer": ci, "python": sys.version.split()[0], "torch": torch.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "h5py": h5py.__version__,
            "platform": platform.platform()}


def tmp_beside(path, suffix: str = "") -> str:
    """A new private (0600) temporary file in the directory of ``path``, hidden (``.name.*``)."""
    d = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=d)
    os.close(fd)
    return tmp


def umask_mode() -> int:
    """The mode a new file gets under the process's umask (``0o666 & ~umask``)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _probe_writable(d: str, what: str, out: str) -> None:
    """Create and remove a file in directory ``d`` (``os.access`` misses read-only mounts,
    ACLs and pseudo file systems)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".cryptinfer-probe-", dir=d)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ValueError(f"{what} {out!r}: cannot write in {d!r} ({e.strerror or e})") from None


def check_output_dir(out, what: str = "--out") -> None:
    """Raise ValueError unless ``out`` can become (or is) a writable directory.

    Checked before any work: ``out`` must not be an existing file, its nearest existing
    ancestor must be a directory in which a file can be created (every missing level is
    created later)."""
    out = os.path.abspath(str(out))
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{what} {out!r} exists and is not a directory")
    probe = out if os.path.isdir(out) else os.path.dirname(out)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ValueError(f"{what} {out!r}: {probe!r} is a file, not a directory")
    _probe_writable(probe, what, out)
    if probe == out:   # the lock and the staging directory go beside it
        _probe_writable(os.path.dirname(out), what, out)


def check_output_file(out, what: str = "--out") -> None:
    """Raise ValueError unless ``out`` can be written as a file: not a directory, its directory
    existing and writable (an existing file is replaced when the run succeeds)."""
    out = os.path.abspath(str(out))
    if os.path.isdir(out):
        raise ValueError(f"{what} {out!r} is a directory; name the output file")
    d = os.path.dirname(out)
    if os.path.exists(d) and not os.path.isdir(d):
        raise ValueError(f"{what} {out!r}: {d!r} is a file, not a directory")
    if not os.path.isdir(d):
        raise ValueError(f"{what} {out!r}: the directory {d!r} does not exist")
    _probe_writable(d, what, out)


class OutputBusyError(ValueError):
    """An output directory or file that another live run holds (:func:`output_lock`)."""


@contextmanager
def output_lock(out, what: str = "--out"):
    """Hold ``out`` (an output directory or file) for one run: an exclusive ``flock`` on a
    lock file ``.<name>.lock`` beside it, which names the holder (pid and host) and is removed
    on exit (also on an error or an interrupt). Another run holding it raises
    :class:`OutputBusyError` naming it. The operating system releases the lock of a process
    that dies, so a lock file left by a killed run is simply taken over. (POSIX file locks: a
    network file system that does not support them gives no protection.)"""
    import fcntl
    out = os.path.realpath(str(out))
    os.makedirs(os.path.dirname(out), exist_ok=True)   # (check_output_dir has validated the path)
    lock = os.path.join(os.path.dirname(out), f".{os.path.basename(out)}.lock")
    while True:
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown"
            finally:
                os.close(fd)
            raise OutputBusyError(f"{what} {out!r} is in use by another run (process {holder}; lock file "
                                  f"{lock}): choose another output or wait for it") from None
        try:   # the file may have been removed by the holder that just released it: lock the current one
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        yield
    finally:
        try:
            os.unlink(lock)   # while holding it: a waiting run then locks a new file
        except FileNotFoundError:
            pass
        os.close(fd)


def atomic_replace(pairs) -> None:
    """``os.replace`` each (tmp, final) pair; on failure remove all temps.

    Temporary files are private while written (``mkstemp``: 0600); each gets the mode of a new
    file under the user's umask before it is published, so every result file of a run has
    the same mode and a lab group reads them all."""
    mode = umask_mode()
    try:
        for tmp, final in pairs:
            if tmp is not None:
                os.chmod(tmp, mode)
                os.replace(tmp, final)
    finally:
        for tmp, _ in pairs:
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)



@contextmanager
def staged_output(out_dir, owned=()):
    """Yield a private staging directory beside ``out_dir``; when the block succeeds, move
    every file written there into ``out_dir`` (created if needed; each file with the mode of
    a new file under the umask) and remove the files named in ``owned`` that this run did not
    write (left by an earlier run into the same directory); on an error or an interrupt remove
    the staging directory, so nothing half-written is left."""
    import shutil
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        yield stage
        out_dir.mkdir(exist_ok=True)
        mode = umask_mode()
        written = sorted(p for p in stage.iterdir() if p.is_file())
        for f in written:
            os.chmod(f, mode)
            os.replace(f, out_dir / f.name)
        for name in set(owned) - {f.name for f in written}:
            stale = out_dir / name
            if stale.is_file():
                stale.unlink()
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path beside ``path``; on success move it onto ``path`` (``os.replace``),
    on any exception remove it. A reader never sees a half-written file."""
    path = Path(path)
    tmp = tmp_beside(path, suffix)
    try:
        yield Path(tmp)
        os.chmod(tmp, umask_mode())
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
