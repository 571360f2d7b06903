"""Synthetic traction datasets with a known answer: model profiles scaled by per-crypt
``gamma_max`` plus measurement noise shaped like traction force microscopy.

TFM noise is spatially correlated (the displacement field is smoothed before tractions are
reconstructed), so the noise added here is white Gaussian noise smoothed along ``r`` by a
Gaussian of standard deviation ``corr_length_um`` and rescaled to the pointwise standard
deviation ``amplitude_kPa``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["tfm_noise", "synthetic_tractions", "draw_gammas"]


def tfm_noise(r, n: int, amplitude_kPa: float, corr_length_um: float, rng: np.random.Generator) -> np.ndarray:
    """(n, M) correlated noise on the radii ``r`` (M,) um: pointwise SD ``amplitude_kPa``,
    Gaussian correlation of SD ``corr_length_um`` (0: white)."""
    r = np.asarray(r, dtype=np.float64)
    white = rng.standard_normal((int(n), r.size))
    if corr_length_um <= 0:
        return amplitude_kPa * white
    K = np.exp(-0.5 * ((r[:, None] - r[None, :]) / corr_length_um) ** 2)
    K /= np.sqrt((K**2).sum(1, keepdims=True))   # each smoothed value keeps unit variance
    return amplitude_kPa * white @ K.T


def draw_gammas(n: int, mean: float, sd: float, rng: np.random.Generator, floor: float = 0.5) -> np.ndarray:
    """(n,) per-crypt ``gamma_max`` (mN/m) from a normal law, redrawn below ``floor``."""
    g = rng.normal(mean, sd, int(n))
    while (g < floor).any():
        bad = g < floor
        g[bad] = rng.normal(mean, sd, int(bad.sum()))
    return g


def synthetic_tractions(unit_profiles, gammas, r, amplitude_kPa: float, corr_length_um: float,
                        rng: np.random.Generator) -> np.ndarray:
    """(P, M) data ``gammas[:, None] * unit_profiles + noise`` (kPa).

    unit_profiles : (P, M) model normal traction per unit ``gamma_max`` (kPa per mN/m);
    gammas : (P,) mN/m; r : (M,) um.
    """
    U = np.asarray(unit_profiles, dtype=np.float64)
    g = np.asarray(gammas, dtype=np.float64)
    return g[:, None] * U + tfm_noise(r, U.shape[0], amplitude_kPa, corr_length_um, rng)
