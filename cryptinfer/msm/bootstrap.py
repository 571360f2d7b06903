"""A bootstrap over profiles: percentile bands of the MSM tensions of the mean profile.

Given ``P`` profiles of the same crypt type, :func:`bootstrap_band` resamples profiles with
replacement (numpy ``SeedSequence``-seeded generator), solves MSM for the mean traction of
each resample (one batched solve) and reports percentile bands of the tensions.
"""
from __future__ import annotations

import numpy as np
import torch

from .layer import msm_solve

__all__ = ["bootstrap_band"]


def bootstrap_band(r, T_profiles, lam, mu, *, n_boot: int = 1000, seed: int = 0,
                   level: float = 0.95, U=0.0, sigma_0="min", n_gauss: int = 2,
                   jump_rtol: float = 0.25) -> dict:
    """Percentile bootstrap band of the tensions of the mean traction profile.

    Parameters
    ----------
    r : Tensor (M,) um.
    T_profiles : Tensor (P, M)
        ``P >= 2`` traction profiles (kPa, sign as in eq. (8)) of the same crypt type.
    lam, mu : float or Tensor (M-1,)
        Shared element moduli (mN/m).
    n_boot : int
        Number of resamples (each one is a profile of the batched solve).
    seed : int
        Seed of ``numpy.random.SeedSequence`` that drives the resampling.
    level : float
        Central coverage of the band (0.95 -> 2.5th and 97.5th percentiles).

    Returns
    -------
    dict
        ``sigma_rr``, ``sigma_tt`` (M,) tensions of the mean profile; ``sigma_rr_lo``,
        ``sigma_rr_hi``, ``sigma_tt_lo``, ``sigma_tt_hi`` (M,) band edges (mN/m);
        ``n_boot``, ``seed``, ``level``, ``n_profiles``.
    """
    T = torch.as_tensor(T_profiles)
    if T.ndim != 2 or T.shape[0] < 2:
        raise ValueError(f"T_profiles: expected shape (P, M) with P >= 2 profiles, got "
                         f"{tuple(T.shape)}")
    if not (0.0 < level < 1.0):
        raise ValueError(f"level: expected 0 < level < 1, got {level}")
    if int(n_boot) < 2:
        raise ValueError(f"n_boot: expected >= 2, got {n_boot}")
    if torch.as_tensor(lam).ndim > 1 or torch.as_tensor(mu).ndim > 1:
        raise ValueError("lam/mu: bootstrap_band needs moduli shared by all profiles (M-1,)")
    P = T.shape[0]
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed))))
    idx = torch.as_tensor(rng.integers(0, P, size=(int(n_boot), P)), device=T.device)
    Tb = T[idx].mean(1)  # (n_boot, M)
    kw = dict(U=U, sigma_0=sigma_0, n_gauss=n_gauss, jump_rtol=jump_rtol)
    with torch.no_grad():
        rb = msm_solve(r, Tb, lam, mu, **kw)
        r0 = msm_solve(r, T.mean(0), lam, mu, **kw)
    a = (1.0 - level) / 2.0
    q = torch.tensor([a, 1.0 - a], dtype=T.dtype, device=T.device)
    qrr = torch.quantile(rb.sigma_rr, q, dim=0)
    qtt = torch.quantile(rb.sigma_tt, q, dim=0)
    return {"sigma_rr": r0.sigma_rr, "sigma_tt": r0.sigma_tt,
            "sigma_rr_lo": qrr[0], "sigma_rr_hi": qrr[1],
            "sigma_tt_lo": qtt[0], "sigma_tt_hi": qtt[1],
            "n_boot": int(n_boot), "seed": int(seed), "level": float(level),
            "n_profiles": int(P), "method": "percentile bootstrap of the mean profile"}

