"""MSM layer: manufactured solutions, convergence rates, modulus steps, gradients, batching.

Exact solutions are chosen for ``u(r)``; ``T_r`` follows from eq. (9) of the note
(docs/msm.md), computed by autograd of the analytic expressions.
"""
import math

import numpy as np
import pytest
import torch

from cryptinfer.msm import (MSMLayer, element_moduli, msm_solve, radial_grid, tridiag_factor,
                            tridiag_solve)

DT = torch.float64
R_OUT = 3.0


def u_exact(r):
    return r * torch.exp(-r ** 2 / 2) + 0.3 * r


def manufactured(r, c_fn, l_fn, u_fn=u_exact):
    """T_r, sigma_rr, sigma_tt of eqs. (6), (7), (9) for u = u_fn (r > 0)."""
    r = r.clone().requires_grad_()
    u = u_fn(r)
    up = torch.autograd.grad(u.sum(), r, create_graph=True)[0]
    c, lam = c_fn(r), l_fn(r)
    srr = c * up + lam * u / r
    stt = c * u / r + lam * up
    dsrr = torch.autograd.grad(srr.sum(), r, create_graph=True)[0]
    t = dsrr + (srr - stt) / r
    return t.detach(), srr.detach(), stt.detach()


def observed_order(hs, errs):
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0])


CASES = {
    "homogeneous": (lambda r: 12.0 + 0 * r, lambda r: 10.0 + 0 * r),
    "smooth": (lambda r: 30.0 * (1 + 0.5 * torch.sin(r) ** 2),
               lambda r: 10.0 * (1 + 0.3 * torch.cos(r))),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_manufactured_second_order(case):
    c_fn, l_fn = CASES[case]
    hs, e_far, e_rms, e_mid, e_axis = [], [], [], [], []
    for M in (31, 61, 121, 241):
        r = torch.linspace(0, R_OUT, M, dtype=DT)
        rr = r.clone()
        rr[0] = 1e-12
        T, srr, stt = manufactured(rr, c_fn, l_fn)
        T[0] = 0.0  # T_r is odd in r
        rm = 0.5 * (r[1:] + r[:-1])
        lam = l_fn(rm)
        mu = (c_fn(rm) - lam) / 2
        res = msm_solve(r, T, lam, mu, U=float(u_exact(torch.tensor(R_OUT, dtype=DT))),
                        sigma_0=0.0)
        _, srm, stm = manufactured(rm, c_fn, l_fn)
        far = r >= 0.1 * R_OUT
        d = torch.stack(((res.sigma_rr - srr).abs(), (res.sigma_tt - stt).abs()))
        hs.append(R_OUT / (M - 1))
        e_far.append(float(d[:, far].max()))
        e_rms.append(float(d.pow(2).mean().sqrt()))
        e_mid.append(float(torch.maximum((res.sigma_rr_mid - srm).abs(),
                                         (res.sigma_tt_mid - stm).abs())[rm > 0.3].max()))
        e_axis.append(float((res.sigma_rr[0] - srr[0]).abs()))
        assert torch.allclose(res.sigma_rr[0], res.sigma_tt[0])  # isotropy on the axis
    scale = float(srr.abs().max())
    assert e_far[-1] < 1e-3 * scale
    assert observed_order(hs, e_far) > 1.9
    assert observed_order(hs, e_rms) > 1.9
    assert observed_order(hs, e_mid) > 1.9
    # on the axis: converges, second order only up to a log factor (h^2 log(1/h); the
    # nodal truncation error of K near r = 0 is O(h^3 u''') and the 1/r-weighted Green's
    # function sums it to h^2 log(R/r); see docs/msm.md), so only monotone decay is asserted
    assert all(a > b for a, b in zip(e_axis, e_axis[1:]))
    assert e_axis[-1] < 1e-3 * scale


def step_solution(rc, c1, l1, c2, l2, a=0.4, b=-0.05, c=0.002):
    """Piecewise exact solution: u, sigma_rr continuous at rc; T_r smooth everywhere."""
    g, d = b * c1 / c2, c * c1 / c2
    u1 = a * rc + b * rc ** 3 + c * rc ** 5
    s1 = c1 * (a + 3 * b * rc ** 2 + 5 * c * rc ** 4) + l1 * (a + b * rc ** 2 + c * rc ** 4)
    A = np.array([[rc, 1 / rc], [c2 + l2, (l2 - c2) / rc ** 2]])
    rhs = np.array([u1 - g * rc ** 3 - d * rc ** 5,
                    s1 - c2 * (3 * g * rc ** 2 + 5 * d * rc ** 4)
                    - l2 * (g * rc ** 2 + d * rc ** 4)])
    al, be = np.linalg.solve(A, rhs)

    def fields(r):
        inside = r <= rc
        up_in = a + 3 * b * r ** 2 + 5 * c * r ** 4
        uor_in = a + b * r ** 2 + c * r ** 4
        up_out = al - be / r ** 2 + 3 * g * r ** 2 + 5 * d * r ** 4
        uor_out = al + be / r ** 2 + g * r ** 2 + d * r ** 4
        srr = torch.where(inside, c1 * up_in + l1 * uor_in, c2 * up_out + l2 * uor_out)
        stt = torch.where(inside, c1 * uor_in + l1 * up_in, c2 * uor_out + l2 * up_out)
        return srr, stt

    T = lambda r: c1 * (8 * b * r + 24 * c * r ** 3)  # noqa: E731
    U = al * R_OUT + be / R_OUT + g * R_OUT ** 3 + d * R_OUT ** 5
    return fields, T, U


def test_sharp_step_per_element_converges_nodal_does_not():
    rc, mu_out, ratio = 1.1, 1.0, 20.0
    l_out = 10 * mu_out
    c_out = 2 * mu_out + l_out
    fields, T_fn, U = step_solution(rc, ratio * c_out, ratio * l_out, c_out, l_out)
    hs, e_el, e_nodal = [], [], []
    for M in (41, 81, 161, 321):
        r = radial_grid(R_OUT, M, crypt_radius=rc)
        k = int(torch.nonzero(r == rc)[0])
        lam, mu = element_moduli(r, mu=mu_out, lam_mu_ratio=10, crypt_radius=rc,
                                 crypt_factor=ratio)
        res = msm_solve(r, T_fn(r), lam, mu, U=U, sigma_0=0.0)
        srr, stt = fields(r)
        rm = 0.5 * (r[1:] + r[:-1])
        srm, stm = fields(rm)
        # sigma_rr is continuous at rc, sigma_tt jumps: the nodal value is the mean of limits
        eps = 1e-9
        stt_k = 0.5 * (fields(torch.tensor([rc - eps], dtype=DT))[1]
                       + fields(torch.tensor([rc + eps], dtype=DT))[1])
        stt_ref = stt.clone()
        stt_ref[k] = stt_k[0]
        far = r >= 0.1 * R_OUT
        e = max(float((res.sigma_rr - srr).abs()[far].max()),
                float((res.sigma_tt - stt_ref).abs()[far].max()),
                float((res.sigma_tt_mid - stm).abs()[rm >= 0.1 * R_OUT].max()),
                float((res.sigma_rr_mid - srm).abs()[rm >= 0.1 * R_OUT].max()))
        hs.append(R_OUT / (M - 1))
        e_el.append(e)
        # nodal moduli (node k takes the crypt value), averaged onto elements: smeared step
        mu_n = torch.where(r <= rc, ratio * mu_out, mu_out)
        mu_e = 0.5 * (mu_n[1:] + mu_n[:-1])
        res_n = msm_solve(r, T_fn(r), 10 * mu_e, mu_e, U=U, sigma_0=0.0)
        e_nodal.append(float((res_n.sigma_tt_mid - stm).abs().max()))
    assert options_has_jump(res, k)
    assert e_el[-1] < 1e-3 * float(srr.abs().max())
    assert observed_order(hs, e_el) > 1.8
    # the nodal step does not converge: the max error does not shrink under refinement
    assert e_nodal[-1] > 0.5 * e_nodal[0]
    assert e_nodal[-1] > 100 * e_el[-1]


def options_has_jump(res, k):
    return res.options["material_jump_nodes"] == [k]


def _problem(B=3, M=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = torch.linspace(0, 2.0, M, dtype=DT)
    T = torch.randn(B, M, generator=g, dtype=DT)
    lam = 10 + torch.rand(B, M - 1, generator=g, dtype=DT)
    mu = 1 + torch.rand(B, M - 1, generator=g, dtype=DT)
    U = torch.randn(B, generator=g, dtype=DT)
    return r, T, lam, mu, U


@pytest.mark.parametrize("rule", ["min", "given"])
def test_gradcheck_all_inputs(rule):
    r, T, lam, mu, U = _problem()
    T, lam, mu, U = (x.clone().requires_grad_() for x in (T, lam, mu, U))
    s0 = "min" if rule == "min" else 0.7

    def f(T, lam, mu, U):
        res = msm_solve(r, T, lam, mu, U=U, sigma_0=s0)
        return res.sigma_rr, res.sigma_tt, res.u, res.sigma_tt_mid
    assert torch.autograd.gradcheck(f, (T, lam, mu, U))


def test_gradcheck_shared_moduli_and_cached_layer():
    r, T, lam, mu, U = _problem()
    lam1 = lam[0].clone().requires_grad_()
    mu1 = mu[0].clone().requires_grad_()
    T = T.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda T, l, m: msm_solve(r, T, l, m, U=0.2).sigma_rr, (T, lam1, mu1))
    layer = MSMLayer(r, lam[0], mu[0], learnable=True)
    out = layer(T).sigma_tt.sum()
    out.backward()
    ref_l, ref_m = torch.autograd.grad(
        msm_solve(r, T, lam1, mu1).sigma_tt.sum(), (lam1, mu1))
    assert torch.allclose(layer.lam.grad, ref_l) and torch.allclose(layer.mu.grad, ref_m)
    f1 = layer._factor
    layer(T)
    assert layer._factor is f1            # reused while the moduli are unchanged
    with torch.no_grad():
        layer.mu.mul_(2.0)
    layer(T)
    assert layer._factor is not f1        # refactorised after an in-place change


def test_batched_equals_per_profile():
    r, T, lam, mu, U = _problem(B=5, M=40, seed=3)
    res = msm_solve(r, T, lam, mu, U=U)
    for b in range(5):
        one = msm_solve(r, T[b], lam[b], mu[b], U=float(U[b]))
        for name in ("u", "sigma_rr", "sigma_tt", "sigma_rr_mid", "sigma_tt_mid", "sigma_0"):
            assert torch.allclose(getattr(res, name)[b], getattr(one, name), atol=1e-12), name
    shared = msm_solve(r, T, lam[0], mu[0])
    assert torch.allclose(shared.sigma_rr[2], msm_solve(r, T[2], lam[0], mu[0]).sigma_rr,
                          atol=1e-12)


def crypt_profile(r, rc=1.0):
    """Crypt-like T_r (kPa): inward pull in the crypt, outward ring outside (smooth, odd)."""
    return -0.8 * r * torch.exp(-(r / rc) ** 2) + 0.5 * (r / rc) ** 3 * torch.exp(-(r / rc) ** 2)


def test_float32_close_to_float64():
    r = radial_grid(R_OUT, 200, crypt_radius=1.0)
    lam, mu = element_moduli(r, crypt_radius=1.0, crypt_factor=10.0)
    T = torch.stack([crypt_profile(r), 1.3 * crypt_profile(r, 0.8)])
    r64 = msm_solve(r, T, lam, mu)
    r32 = msm_solve(r.float(), T.float(), lam.float(), mu.float())
    assert r32.sigma_rr.dtype == torch.float32
    scale = float(r64.sigma_rr.abs().max())
    for name in ("sigma_rr", "sigma_tt"):
        err = float((getattr(r32, name).double() - getattr(r64, name)).abs().max())
        assert err < 1e-4 * scale, (name, err / scale)  # stated float32 tolerance (docs)


def test_shifted_tensions_independent_of_U_homogeneous():
    r = torch.linspace(0, R_OUT, 101, dtype=DT)
    T = crypt_profile(r)
    base = msm_solve(r, T, 10.0, 1.0, U=0.0)
    for U in (-1.0, 0.37, 5.0):
        other = msm_solve(r, T, 10.0, 1.0, U=U)
        assert not torch.allclose(other.u, base.u)
        assert torch.allclose(other.sigma_rr, base.sigma_rr, atol=1e-10)
        assert torch.allclose(other.sigma_tt, base.sigma_tt, atol=1e-10)
        assert float(other.sigma_rr.min()) == pytest.approx(0.0, abs=1e-12)


def test_zero_traction_uniform_tension_from_U():
    # u = c r solves eq. (10) with T_r = 0: uniform isotropic tension 2 (mu + lam) c
    r = torch.linspace(0, 2.0, 17, dtype=DT)
    res = msm_solve(r, torch.zeros(17, dtype=DT), 4.0, 1.5, U=0.6, sigma_0=0.0)
    assert torch.allclose(res.u, 0.3 * r, atol=1e-13)
    assert torch.allclose(res.sigma_rr, torch.full_like(r, 2 * 5.5 * 0.3), atol=1e-12)
    assert torch.allclose(res.sigma_tt, res.sigma_rr, atol=1e-12)


def test_tridiag_solver_matches_dense():
    g = torch.Generator().manual_seed(1)
    for n in (1, 2, 3, 7, 64, 129):
        d = 3 + torch.rand(4, n, generator=g, dtype=DT)
        e = torch.rand(4, n - 1, generator=g, dtype=DT)
        b = torch.randn(4, n, generator=g, dtype=DT)
        K = torch.diag_embed(d) + torch.diag_embed(e, 1) + torch.diag_embed(e, -1)
        ref = torch.linalg.solve(K, b.unsqueeze(-1)).squeeze(-1)
        assert torch.allclose(tridiag_solve(d, e, b), ref, atol=1e-12)
        f = tridiag_factor(d[0], e[0])
        assert torch.allclose(tridiag_solve(d[0], e[0], b, factor=f),
                              torch.linalg.solve(K[0], b.T).T, atol=1e-12)


def test_bad_arguments_raise_clear_errors():
    r = torch.linspace(0, 1, 5, dtype=DT)
    T = torch.zeros(5, dtype=DT)
    with pytest.raises(ValueError, match="r: the grid must start at r = 0"):
        msm_solve(r + 0.1, T, 10.0, 1.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        msm_solve(torch.tensor([0, 0.5, 0.4, 1.0, 2.0], dtype=DT), T, 10.0, 1.0)
    with pytest.raises(ValueError, match=r"T_r: expected shape \(M,\) or \(B, M\)"):
        msm_solve(r, torch.zeros(4, dtype=DT), 10.0, 1.0)
    with pytest.raises(ValueError, match="lam: expected a float"):
        msm_solve(r, T, torch.ones(3, dtype=DT), 1.0)
    with pytest.raises(ValueError, match="mu: the shear modulus must be > 0"):
        msm_solve(r, T, 10.0, -1.0)
    with pytest.raises(ValueError, match="sigma_0"):
        msm_solve(r, T, 10.0, 1.0, sigma_0="max")
    with pytest.raises(ValueError, match="T_r: contains NaN"):
        msm_solve(r, torch.full((5,), math.nan, dtype=DT), 10.0, 1.0)
    with pytest.raises(ValueError, match="no node at r = 0.3"):
        element_moduli(r, crypt_radius=0.3, crypt_factor=10)
