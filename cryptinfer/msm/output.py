"""The PNG figure of MSM results (the archive is written by :func:`cryptinfer.h5io.write_flat`;
layout in docs/msm.md)."""
from __future__ import annotations

import logging
import os

from ..io import tmp_beside

log = logging.getLogger(__name__)

__all__ = ["write_png"]


def write_png(path, r, sigma_rr, sigma_tt, names, band=None, sd=None) -> str | None:
    """Plot tension profiles into a temp PNG beside ``path``; None if matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception as exc:  # optional dependency
        log.warning("matplotlib not importable (%s): skipping the PNG", exc)
        return None
    tmp = tmp_beside(path, ".png")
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
    except BaseException as exc:   # also an interrupt: no hidden temporary file is left
        os.unlink(tmp)
        if not isinstance(exc, Exception):
            raise
        log.warning("plotting failed (%s): skipping the PNG", exc)
        return None
    return tmp
