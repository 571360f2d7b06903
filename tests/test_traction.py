"""Normal traction, force balance, Gaussian filter and radial profile (cryptinfer.traction)."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay

from cryptinfer.mesh import hex_monolayer
from cryptinfer.model import VertexModel
from cryptinfer.traction import (basal_reactions, basal_triangles, force_balance, gaussian_filter_nodes,
                                 lumped_areas, normal_traction, radial_profile)


@pytest.fixture(scope="module")
def mono():
    return hex_monolayer(1, width=2.0, height=1.5, n=2)


def _grid(n=41, half=10.0):
    """Square grid in the plane with exact lumped areas (Delaunay triangulation)."""
    s = np.linspace(-half, half, n)
    P = np.stack(np.meshgrid(s, s, indexing="ij"), -1).reshape(-1, 2)
    tri = Delaunay(P).simplices
    x = torch.as_tensor(np.c_[P, np.zeros(len(P))])
    return x[:, :2].clone(), lumped_areas(x, tri), float(s[1] - s[0])


def test_lumped_areas_sum_to_basal_area(mono):
    x = torch.as_tensor(np.array(mono.X))
    A = lumped_areas(x, basal_triangles(mono))
    basal = torch.as_tensor(np.array(mono.basal))
    # 7 regular hexagons of flat-to-flat width w: 7 * sqrt(3)/2 w^2
    assert float(A.sum()) == pytest.approx(7 * math.sqrt(3) / 2 * mono.width ** 2, rel=1e-13)
    assert (A[basal] > 0).all() and (A[~basal] == 0).all()
    # also on a deformed (still flat) basal surface: sum = total triangle area
    xd = x.clone()
    xd[:, :2] *= torch.tensor([1.3, 0.8], dtype=x.dtype)
    assert float(lumped_areas(xd, basal_triangles(mono)).sum()) == pytest.approx(1.04 * float(A.sum()), rel=1e-13)


def test_lumped_areas_shape_errors():
    with pytest.raises(ValueError, match="shape"):
        lumped_areas(torch.zeros(4, 2), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="outside"):
        lumped_areas(torch.zeros(3, 3), np.array([[0, 1, 3]]))


def test_uniform_pressure_gives_positive_traction(mono):
    """W = p sum_i A_i z_i: a pressure p pushing the basal face down; t_n = +p at every node."""
    p = 0.37
    X = torch.as_tensor(np.array(mono.X))
    A0 = lumped_areas(X, basal_triangles(mono)).detach()
    x = X.clone().requires_grad_(True)
    W = p * (A0 * x[:, 2]).sum()
    (g,) = torch.autograd.grad(W, x)
    fz = basal_reactions(g, mono.basal)
    assert (fz < 0).all()  # the tissue pushes down (-z)
    out = normal_traction(g, X, mono)
    nb = int(np.sum(mono.basal))
    assert out["nodes"].shape == (nb,) and out["traction"].shape == (nb,) and out["points"].shape == (nb, 2)
    torch.testing.assert_close(out["traction"], torch.full((nb,), p, dtype=X.dtype), rtol=1e-13, atol=0)
    torch.testing.assert_close(out["force_z"], -p * out["area"], rtol=1e-13, atol=0)
    # the filtered traction of a uniform field is the same uniform field
    f = normal_traction(g, X, mono, filter_width=mono.width)["traction_filtered"]
    torch.testing.assert_close(f, torch.full((nb,), p, dtype=X.dtype), rtol=1e-12, atol=0)


def test_normal_traction_shape_errors(mono):
    X = torch.as_tensor(np.array(mono.X))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        normal_traction(torch.zeros(mono.n_nodes, 2, dtype=X.dtype), X, mono)
    with pytest.raises(ValueError, match="nodes"):
        normal_traction(torch.zeros(5, 3, dtype=X.dtype), X, mono)
    with pytest.raises(ValueError, match="bool mask"):
        basal_reactions(torch.zeros(mono.n_nodes, 3), np.zeros(3, dtype=bool))


def _translation_invariant_energy():
    """The vertex-model energy plus edge springs (unique equilibrium); both translation invariant."""
    model = VertexModel(hex_monolayer(1, n=1))
    m = model.mono
    params = model.params(model.uniform_gamma(1.0), kappa=10.0)
    tri = torch.as_tensor(np.array(m.tri))
    E = torch.unique(torch.sort(torch.cat([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), 1).values, dim=0)
    X = model.x0()
    L = torch.linalg.vector_norm(X[E[:, 0]] - X[E[:, 1]], dim=1)

    def W(x):
        l = torch.linalg.vector_norm(x[E[:, 0]] - x[E[:, 1]], dim=1)
        return model.energy(x, params) + 0.5 * (l - L).square().sum()

    return model, W


def _grad(W, x):
    x = x.detach().clone().requires_grad_(True)
    return torch.autograd.grad(W(x), x)[0]


def test_force_balance_translation_invariance():
    model, W = _translation_invariant_energy()
    m = model.mono
    gen = torch.Generator().manual_seed(0)
    x = model.x0() + 0.05 * torch.randn(m.n_nodes, 3, generator=gen, dtype=torch.float64)
    g = _grad(W, x)
    fb = force_balance(g, m, m.boundary)
    assert float(fb["scale"]) > 1.0
    # sum of all internal forces vanishes at any x; the bookkeeping is exact
    assert float(torch.linalg.vector_norm(fb["total"])) < 1e-12 * float(fb["scale"])
    torch.testing.assert_close(fb["residual"] + fb["free_total"], fb["total"], rtol=0, atol=1e-12)
    assert fb["basal_total"][:2].abs().max() == 0
    with pytest.raises(ValueError, match="fixed_mask"):
        force_balance(g, m, np.zeros(3, dtype=bool))


def test_force_balance_at_equilibrium():
    """Rigid substrate (basal z held, boundary fixed): at equilibrium the reactions balance."""
    model, W = _translation_invariant_energy()
    m = model.mono
    dofs = model.rigid_substrate_dofs()
    X = model.x0()
    free = dofs.free

    def Wz(z):
        return W(X.reshape(-1).index_put((free,), z).reshape(-1, 3))

    z = X.reshape(-1)[free].clone()
    for _ in range(12):  # Newton (the spring term keeps the Hessian positive definite here)
        g = torch.func.grad(Wz)(z)
        if float(g.abs().max()) < 1e-11:
            break
        z = z - torch.linalg.solve(torch.func.hessian(Wz)(z), g)
    x = X.reshape(-1).index_put((free,), z).reshape(-1, 3)
    G = _grad(W, x)
    assert float(dofs.gather(G).abs().max()) < 1e-10
    fb = force_balance(G, m, m.boundary)
    assert float(fb["basal_total"][2]) > 0.1  # a real load on the substrate
    assert float(fb["relative"]) < 1e-12
    assert float(torch.linalg.vector_norm(fb["free_total"])) < 1e-10


def test_gaussian_filter_constant_integral_and_noise():
    P, w, h = _grid(41, 10.0)
    const = torch.full((len(P),), 2.5, dtype=torch.float64)
    torch.testing.assert_close(gaussian_filter_nodes(P, const, w, 1.5), const, rtol=1e-13, atol=0)
    # a bump well inside the patch: area-weighted integral preserved
    bump = torch.exp(-P.square().sum(1) / (2 * 1.0 ** 2))
    s = gaussian_filter_nodes(P, bump, w, 1.5, chunk=97)  # odd chunk exercises the blocking
    assert float((w * s).sum()) == pytest.approx(float((w * bump).sum()), rel=5e-3)
    # noise: variance drops by a large factor
    gen = torch.Generator().manual_seed(1)
    noise = torch.randn(len(P), generator=gen, dtype=torch.float64)
    sn = gaussian_filter_nodes(P, noise, w, 2 * h)
    assert float(sn.var()) < 0.1 * float(noise.var())
    with pytest.raises(ValueError, match="width"):
        gaussian_filter_nodes(P, const, w, 0.0)
    with pytest.raises(ValueError, match="weights"):
        gaussian_filter_nodes(P, const, w[:-1], 1.0)


def test_radial_profile_r2_and_axisymmetry():
    edges = torch.linspace(0.0, 9.0, 10, dtype=torch.float64)
    r1, r2e = edges[:-1], edges[1:]
    exact = 0.5 * (r1 ** 2 + r2e ** 2)  # area-weighted mean of r^2 over an annulus
    errs = []
    for n in (81, 161):  # grid spacing 0.25, 0.125
        P, w, h = _grid(n, 10.0)
        prof = radial_profile(P, P.square().sum(1), w, (0.0, 0.0), edges, sectors=6)
        errs.append(float(((prof["mean"] - exact).abs() / exact)[1:].max()))
    # nodes are binned by position but carry their lumped area: the error is discretisation
    # error and falls at least linearly with the grid spacing
    assert errs[1] < 0.025 and errs[1] < 0.5 * errs[0]
    assert (prof["count"] > 0).all() and prof["sector_means"].shape == (6, 9)
    spread_sym = float(prof["sector_spread"][2:].max() / prof["mean"][2:].min())
    assert spread_sym < 0.05
    assert (prof["std"][1:] > 0).all()
    theta = torch.atan2(P[:, 1], P[:, 0])
    pc = radial_profile(P, torch.cos(theta), w, torch.zeros(2, dtype=torch.float64), edges, sectors=6)
    assert float(pc["mean"][2:].abs().max()) < 0.05  # azimuthal mean of cos is 0
    assert float(pc["sector_spread"][2:].min()) > 1.0  # cos(theta) is far from axisymmetric


def test_radial_profile_empty_bins_and_errors():
    P = torch.tensor([[1.0, 0.0], [0.0, 1.2], [3.0, 0.0]], dtype=torch.float64)
    v = torch.tensor([1.0, 3.0, 5.0], dtype=torch.float64)
    w = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
    prof = radial_profile(P, v, w, (0.0, 0.0), bins=3, r_max=3.0)
    assert prof["count"].tolist() == [0, 2, 1]  # r = 3 is on the last (inclusive) edge
    assert math.isnan(float(prof["mean"][0])) and math.isnan(float(prof["std"][0]))
    assert float(prof["mean"][1]) == pytest.approx(2.0) and float(prof["std"][1]) == pytest.approx(1.0)
    assert float(prof["mean"][2]) == 5.0
    with pytest.raises(ValueError, match="increasing"):
        radial_profile(P, v, w, (0.0, 0.0), bins=[0.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="points"):
        radial_profile(P[:, :1], v, w)
    with pytest.raises(ValueError, match="centre"):
        radial_profile(P, v, w, (0.0, 0.0, 0.0))
