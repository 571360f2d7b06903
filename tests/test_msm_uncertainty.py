"""Exact SD propagation vs Monte Carlo; bootstrap band properties."""
import pytest
import torch

from cryptinfer.msm import (bootstrap_band, element_moduli, linear_operator, msm_solve,
                            propagate_sd, radial_grid)

DT = torch.float64


def crypt_T(r):
    return -0.8 * r * torch.exp(-r ** 2) + 0.5 * r ** 3 * torch.exp(-r ** 2)


def setup(M=41):
    r = radial_grid(3.0, M, crypt_radius=1.0)
    lam, mu = element_moduli(r, crypt_radius=1.0, crypt_factor=10.0)
    sd = 0.01 + 0.02 * r / 3.0
    return r, lam, mu, crypt_T(r), sd


@pytest.mark.parametrize("rule", ["given", "min"])
def test_propagated_sd_matches_monte_carlo(rule):
    r, lam, mu, T, sd = setup()
    N = 4000
    g = torch.Generator().manual_seed(7)
    draws = T + sd * torch.randn(N, r.shape[0], generator=g, dtype=DT)
    s0 = 0.0 if rule == "given" else "min"
    mc = msm_solve(r, draws, lam, mu, sigma_0=0.0)
    res = msm_solve(r, T, lam, mu, sigma_0=s0, T_sd=sd)
    k = int(res.sigma_0_node)
    keep = torch.ones(r.shape[0], dtype=torch.bool)
    shift = 0.0
    if k >= 0:
        # documented semantics of the "min" rule: the nominal argmin node k is held fixed,
        # sigma_0 = -sigma_rr[k] per draw (a smooth minimum moves between neighbouring nodes
        # under noise, which changes the shift by O(h^2 sigma''), not the band)
        shift = -mc.sigma_rr[:, k:k + 1]
        keep[k] = False
        assert float(res.sigma_rr_sd[k]) < 1e-6 * float(res.sigma_rr_sd.max())  # zero at k
    for name in ("sigma_rr", "sigma_tt"):
        est = (getattr(mc, name) + shift).std(0)
        exact = getattr(res, name + "_sd")
        rel = (est[keep] / exact[keep] - 1).abs().max()
        # sampling error of an SD estimate: 1/sqrt(2N) = 1.1 %; allow ~4.5 sigma
        assert float(rel) < 0.05, (name, float(rel))


def test_propagation_equals_dense_covariance():
    r, lam, mu, T, sd = setup(17)
    Grr, Gtt = linear_operator(r, lam, mu)
    S = torch.diag(sd ** 2)
    sd_rr, sd_tt = propagate_sd(r, sd, lam, mu, max_block=40)  # several column blocks
    assert torch.allclose(sd_rr, torch.diag(Grr @ S @ Grr.T).sqrt(), rtol=1e-10)
    assert torch.allclose(sd_tt, torch.diag(Gtt @ S @ Gtt.T).sqrt(), rtol=1e-10)
    # affine map: the layer equals G T for sigma_0 = 0, U = 0
    assert torch.allclose(msm_solve(r, T, lam, mu, sigma_0=0.0).sigma_rr, Grr @ T, atol=1e-12)
    # per-profile moduli path gives the same as the shared path
    sd_b = propagate_sd(r, torch.stack([sd, sd]), torch.stack([lam, lam]),
                        torch.stack([mu, mu]))[0]
    assert torch.allclose(sd_b[1], sd_rr, rtol=1e-10)


def test_bootstrap_band():
    r, lam, mu, T, _ = setup()
    g = torch.Generator().manual_seed(3)
    P = 12
    profiles = T * (1 + 0.2 * torch.randn(P, 1, generator=g, dtype=DT)) \
        + 0.01 * torch.randn(P, r.shape[0], generator=g, dtype=DT)
    b1 = bootstrap_band(r, profiles, lam, mu, n_boot=400, seed=5)
    b2 = bootstrap_band(r, profiles, lam, mu, n_boot=400, seed=5)
    b3 = bootstrap_band(r, profiles, lam, mu, n_boot=400, seed=6)
    assert torch.equal(b1["sigma_rr_lo"], b2["sigma_rr_lo"])        # seeded: reproducible
    assert not torch.equal(b1["sigma_rr_lo"], b3["sigma_rr_lo"])
    assert bool((b1["sigma_rr_lo"] <= b1["sigma_rr_hi"] + 1e-12).all())
    i = int(b1["sigma_rr"].argmax())
    assert b1["sigma_rr_lo"][i] < b1["sigma_rr"][i] < b1["sigma_rr_hi"][i]
    # the band width shrinks roughly like 1/sqrt(P) when the profiles are duplicated
    b4 = bootstrap_band(r, profiles.repeat(4, 1), lam, mu, n_boot=400, seed=5)
    w1 = float((b1["sigma_rr_hi"] - b1["sigma_rr_lo"])[i])
    w4 = float((b4["sigma_rr_hi"] - b4["sigma_rr_lo"])[i])
    assert 0.35 < w4 / w1 < 0.7
    with pytest.raises(ValueError, match="P >= 2"):
        bootstrap_band(r, T[None], lam, mu)
