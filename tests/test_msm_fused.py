"""Fused shared-moduli path (cryptinfer.msm.fused): equals the general path, gradcheck.

Moduli of shape (M-1,) run through one custom autograd Function (load, solve, recovery,
sigma_0); per-profile moduli (B, M-1) run the general node-first path of fem.solve_rows.
Both solvers of the fused path are exercised: Thomas sweeps (forced with a small batch
threshold) and cyclic reduction.
"""
import pytest
import torch

from cryptinfer.msm import MSMLayer, element_moduli, fused, msm_solve, radial_grid

DT = torch.float64
FIELDS = ("u", "sigma_rr", "sigma_tt", "sigma_rr_mid", "sigma_tt_mid", "sigma_0")


@pytest.fixture(params=["thomas", "cr"])
def solver(request, monkeypatch):
    monkeypatch.setattr(fused, "THOMAS_MIN_BATCH", 1 if request.param == "thomas" else 10**9)
    return request.param


def _problem(B=4, M=12, jump=True, seed=0, dtype=DT):
    g = torch.Generator().manual_seed(seed)
    r = torch.linspace(0, 2.0, M, dtype=dtype)
    T = torch.randn(B, M, generator=g, dtype=dtype)
    lam = 10 + torch.rand(M - 1, generator=g, dtype=dtype)
    mu = 1 + torch.rand(M - 1, generator=g, dtype=dtype)
    if jump:
        lam[M // 2:] *= 8.0
        mu[M // 2:] *= 8.0
    U = torch.randn(B, generator=g, dtype=dtype)
    return r, T, lam, mu, U


@pytest.mark.parametrize("sigma_0", ["min", 0.7])
@pytest.mark.parametrize("use_U", [False, True])
def test_fused_equals_general_path(solver, sigma_0, use_U):
    r, T, lam, mu, U = _problem(B=6, M=40)
    U = U if use_U else 0.0
    B = T.shape[0]
    new = msm_solve(r, T, lam, mu, U=U, sigma_0=sigma_0)
    old = msm_solve(r, T, lam.expand(B, -1), mu.expand(B, -1), U=U, sigma_0=sigma_0)
    scale = float(old.sigma_rr.abs().max())
    for name in FIELDS:
        err = float((getattr(new, name) - getattr(old, name)).abs().max())
        assert err < 1e-12 * max(scale, 1.0), (name, err)
    assert torch.equal(new.sigma_0_node, old.sigma_0_node)
    assert new.options["material_jump_nodes"] == old.options["material_jump_nodes"] == [20]
    one = msm_solve(r, T[2], lam, mu, U=U if not use_U else float(U[2]), sigma_0=sigma_0)
    assert one.sigma_rr.shape == (40,) and one.sigma_0.shape == ()
    assert torch.allclose(one.sigma_tt, new.sigma_tt[2], atol=1e-12)


def test_fused_float32(solver):
    r = radial_grid(3.0, 200, crypt_radius=1.0)
    lam, mu = element_moduli(r, crypt_radius=1.0, crypt_factor=10.0)
    T = 0.1 * torch.randn(5, 200, generator=torch.Generator().manual_seed(2), dtype=DT)
    r64 = msm_solve(r, T, lam, mu)
    r32 = msm_solve(r.float(), T.float(), lam.float(), mu.float())
    assert r32.sigma_tt.dtype == torch.float32
    scale = float(r64.sigma_rr.abs().max())
    for name in ("sigma_rr", "sigma_tt", "sigma_rr_mid"):
        err = float((getattr(r32, name).double() - getattr(r64, name)).abs().max())
        assert err < 1e-4 * scale, (name, err / scale)


@pytest.mark.parametrize("rule", ["min", "given"])
@pytest.mark.parametrize("jump", [False, True])
def test_fused_gradcheck(solver, rule, jump):
    r, T, lam, mu, U = _problem(B=3, M=9, jump=jump)
    S0 = torch.randn(3, dtype=DT)
    args = tuple(x.clone().requires_grad_() for x in (T, lam, mu, U, S0))

    def f(T, lam, mu, U, S0):
        res = msm_solve(r, T, lam, mu, U=U, sigma_0="min" if rule == "min" else S0)
        return (res.sigma_rr, res.sigma_tt, res.u, res.sigma_rr_mid, res.sigma_tt_mid,
                res.sigma_0)
    assert torch.autograd.gradcheck(f, args)

    def g(T, lam, mu):  # one profile, scalar U and sigma_0, no midpoint outputs
        res = msm_solve(r, T[0], lam, mu, U=0.3, sigma_0="min" if rule == "min" else 0.2,
                        midpoints=False)
        assert res.sigma_rr_mid is None and res.sigma_tt_mid is None
        return res.sigma_rr, res.sigma_tt
    assert torch.autograd.gradcheck(g, args[:3])


def test_fused_gradients_equal_general_path(solver):
    r, T, lam, mu, U = _problem(B=5, M=30, seed=4)
    B = T.shape[0]
    w = torch.randn(5, B, 30, generator=torch.Generator().manual_seed(9), dtype=DT)

    def loss(res):
        return sum((wk[:, :m.shape[1]] * m).sum() for wk, m in zip(w, (
            res.sigma_rr, res.sigma_tt, res.u, res.sigma_rr_mid, res.sigma_tt_mid))) \
            + res.sigma_0.square().sum()

    T1, lam1, mu1, U1 = (x.clone().requires_grad_() for x in (T, lam, mu, U))
    g_new = torch.autograd.grad(loss(msm_solve(r, T1, lam1, mu1, U=U1)), (T1, lam1, mu1, U1))
    T2, lam2, mu2, U2 = (x.clone().requires_grad_() for x in (T, lam, mu, U))
    g_old = torch.autograd.grad(loss(msm_solve(r, T2, lam2.expand(B, -1), mu2.expand(B, -1),
                                               U=U2)), (T2, lam2, mu2, U2))
    for a, b in zip(g_new, g_old):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()))


def test_layer_midpoints_option_and_cache():
    r, T, lam, mu, U = _problem(B=3, M=20)
    layer = MSMLayer(r, lam, mu)
    full = layer(T, U=U)
    part = layer(T, U=U, midpoints=False)
    assert part.sigma_rr_mid is None and part.sigma_tt_mid is None
    for name in ("u", "sigma_rr", "sigma_tt", "sigma_0"):
        assert torch.equal(getattr(part, name), getattr(full, name))
    c1 = layer._shared
    with torch.no_grad():
        layer(T)
    assert layer._shared is c1                     # cached coefficients and factorisation
    with torch.no_grad():
        layer.lam.mul_(1.5)
    moved = layer(T)
    assert layer._shared is not c1
    ref = msm_solve(r, T, layer.lam, layer.mu)
    assert torch.allclose(moved.sigma_tt, ref.sigma_tt, atol=1e-12)
    # per-profile moduli go through the general path and still agree
    per = msm_solve(r, T, layer.lam.expand(3, -1), layer.mu.expand(3, -1), midpoints=False)
    assert per.sigma_rr_mid is None
    assert torch.allclose(per.sigma_rr, ref.sigma_rr, atol=1e-12)


def test_fused_rejects_nonfinite_traction(solver):
    r, T, lam, mu, _ = _problem(B=3, M=10)
    T[1, 4] = float("nan")
    with pytest.raises(ValueError, match="T_r: contains NaN"):
        msm_solve(r, T, lam, mu)
    T[1, 4] = float("inf")
    with pytest.raises(ValueError, match="T_r: contains NaN"):
        msm_solve(r, T, lam, mu, sigma_0=0.0)


def test_shared_solve_equals_matrix_inverse(solver):
    # the out-of-place solve (bench_msm's "layer solve") on both factorisations
    g = torch.Generator().manual_seed(3)
    n, B = 30, 7
    d = 4.0 + torch.rand(n, generator=g, dtype=DT)
    e = -torch.rand(n - 1, generator=g, dtype=DT)
    b = torch.randn(n, B, generator=g, dtype=DT)
    b0 = b.clone()
    s = fused.shared_solver(d, e)
    x = fused.shared_solve(s, b)
    K = torch.diag(d) + torch.diag(e, 1) + torch.diag(e, -1)
    assert s.use_thomas(B) == (solver == "thomas")
    assert torch.allclose(x, torch.linalg.solve(K, b), atol=1e-13, rtol=0)
    assert torch.equal(b, b0)  # out of place: the right-hand side is left alone
