"""Atomic HDF5 archive and PNG figure of MSM results (layout documented in docs/msm.md)."""
from __future__ import annotations

import json
import logging
import os
import platform
import sys
import tempfile

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["write_h5", "write_png", "versions", "atomic_replace", "umask_mode", "check_output_dir"]


def versions() -> dict:
    """Software versions recorded with every result."""
    import h5py
    import scipy
    import torch
    try:
        from importlib.metadata import version
        ci = version("cryptinfer")
    except Exception:
        ci = "0.1.0 (not installed)"
    return {"cryptinfer": ci, "python": sys.version.split()[0], "torch": torch.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "h5py": h5py.__version__,
            "platform": platform.platform()}


def _tmp_beside(path, suffix):
    d = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=d)
    os.close(fd)
    return tmp


def write_h5(path, datasets: dict, attrs: dict, units: dict) -> str:
    """Write ``datasets`` (name -> array; '/'-separated groups) to a temp file beside
    ``path``; returns the temp path (call :func:`atomic_replace` to publish it)."""
    import h5py
    tmp = _tmp_beside(path, ".h5.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            for k, v in attrs.items():
                f.attrs[k] = v if isinstance(v, (str, int, float, np.ndarray)) else json.dumps(v)
            for name, arr in datasets.items():
                if arr is None:
                    continue
                a = np.asarray(arr)
                if a.dtype.kind == "U":
                    a = a.astype(h5py.string_dtype())
                ds = f.create_dataset(name, data=a)
                if name in units:
                    ds.attrs["units"] = units[name]
    except Exception:
        os.unlink(tmp)
        raise
    return tmp


def write_png(path, r, sigma_rr, sigma_tt, names, band=None, sd=None) -> str | None:
    """Plot tension profiles into a temp PNG beside ``path``; None if matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:  # optional dependency
        log.warning("matplotlib not importable (%s): skipping the PNG", exc)
        return None
    tmp = _tmp_beside(path, ".png")
    try:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharex=True)
        for ax, s, lab, key in ((axes[0], sigma_rr, r"$\sigma_{rr}$", 0),
                                (axes[1], sigma_tt, r"$\sigma_{\theta\theta}$", 1)):
            for b in range(s.shape[0]):
                line, = ax.plot(r, s[b], lw=1.2, label=names[b] if s.shape[0] <= 8 else None)
                if sd is not None:
                    ax.fill_between(r, s[b] - sd[key][b], s[b] + sd[key][b], alpha=0.2,
                                    color=line.get_color())
            if band is not None:
                lo, hi = band[key]
                ax.fill_between(r, lo, hi, color="k", alpha=0.15, label="bootstrap band")
            ax.set_xlabel("r (um)")
            ax.set_ylabel(lab + " (mN/m)")
            ax.axhline(0, color="0.6", lw=0.6)
        if sigma_rr.shape[0] <= 8 or band is not None:
            axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
    except Exception as exc:
        os.unlink(tmp)
        log.warning("plotting failed (%s): skipping the PNG", exc)
        return None
    return tmp


def umask_mode() -> int:
    """The mode a new file gets under the process's umask (``0o666 & ~umask``)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def check_output_dir(out, what: str = "--out") -> None:
    """Raise ValueError unless ``out`` can become (or is) a writable directory.

    Checked before any work: ``out`` must not be an existing file, its nearest existing
    ancestor must be a writable directory (every missing level is created later)."""
    out = os.path.abspath(str(out))
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{what} {out!r} exists and is not a directory")
    probe = out if os.path.isdir(out) else os.path.dirname(out)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise ValueError(f"{what} {out!r}: {probe!r} is a file, not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {out!r}: {probe!r} is not writable")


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
