"""Write ``data/crypt_profile_default.csv``: a SYNTHETIC radial F-actin-like crypt profile.

This is not a measurement. Its shape follows the published description of crypt F-actin
(DESIGN.md §1.6): apical F-actin peaks at the crypt centre (stem-cell compartment, apical
constriction), basal F-actin peaks in a ring at about 3 cell widths (transit-amplifying
zone), lateral F-actin is low and flat. Intensities are in arbitrary fluorescence units
(a.u.); ``cryptinfer.scene.read_profile_csv`` normalises them so that the apical/basal
maximum is 1 (= gamma_max).

Profile (r in cell widths, sampled at r = 0, 0.25, ..., 8):

    apical(r)  = I0 * (0.30 + 0.70 * exp(-r^2 / (2 * 3.0^2)))
    basal(r)   = I0 * (0.30 + 0.15 * exp(-(r - 3)^2 / (2 * 1.5^2)))
    lateral(r) = I0 * 0.25

(the same shape as the default parametric scene; a stronger, narrower basal ring with a
weaker lateral signal makes lateral faces in the ring collapse, a T1 transition the fixed
topology cannot make)

with I0 = 1800 a.u., each sample multiplied by (1 + 0.01 * N(0, 1)) from
``numpy.random.default_rng(20240612)`` (1 % multiplicative noise), rounded to 0.1 a.u.

Reproduce (deterministic; overwrites the file)::

    python data/make_crypt_profile.py
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

SEED = 20240612
I0 = 1800.0


def profile(seed: int = SEED):
    """(r, apical, basal, lateral) arrays; r in cell widths, intensities in a.u."""
    r = np.arange(0.0, 8.0 + 1e-9, 0.25)
    apical = I0 * (0.30 + 0.70 * np.exp(-r**2 / (2 * 3.0**2)))
    basal = I0 * (0.30 + 0.15 * np.exp(-((r - 3.0) ** 2) / (2 * 1.5**2)))
    lateral = np.full_like(r, I0 * 0.25)
    rng = np.random.default_rng(seed)
    noisy = [np.round(v * (1.0 + 0.01 * rng.standard_normal(v.shape)), 1) for v in (apical, basal, lateral)]
    return (r, *noisy)


def main(out: str | Path | None = None) -> Path:
    """Write the CSV (default: next to this script) and return its path."""
    out = Path(out) if out is not None else Path(__file__).resolve().parent / "crypt_profile_default.csv"
    r, a, b, l = profile()
    lines = [
        "# SYNTHETIC radial F-actin-like crypt profile (not a measurement); made by data/make_crypt_profile.py",
        f"# seed {SEED}; radius in cell widths; apical, basal, lateral: intensities in arbitrary units (a.u.)",
        "radius,apical,basal,lateral",
    ]
    lines += [f"{ri:.2f},{ai:.1f},{bi:.1f},{li:.1f}" for ri, ai, bi, li in zip(r, a, b, l)]
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out


if __name__ == "__main__":
    print(main())
