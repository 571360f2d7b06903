"""The vertex model's energies beyond the generic contract (tests/test_term_contract.py):
exact geometry of undeformed prisms, the regulariser's vanishing at its reference and its
reference memo, the shared triangle geometry, the breakdown, and bad parameters."""
import numpy as np
import pytest
import torch

from cryptinfer.energy import LineTension, MembraneRegulariser, SurfaceTension, Topology, VolumePenalty
from cryptinfer.geometry import cell_volumes, triangle_areas
from cryptinfer.mesh import hex_monolayer, single_cell, voronoi_monolayer
from cryptinfer.model import VertexModel

D = torch.float64


def _setup(mono, seed=0):
    g = torch.Generator().manual_seed(seed)
    topo = Topology.from_monolayer(mono)
    X = torch.as_tensor(mono.X, dtype=D)
    x = X + 0.05 * torch.randn(X.shape, generator=g, dtype=D)
    params = {
        "gamma": 0.5 + torch.rand(mono.n_faces, 2, generator=g, dtype=D),
        "kappa": torch.tensor(7.0, dtype=D),
        "V0": torch.full((mono.n_cells,), 0.8, dtype=D),
        "vol_multiplier": torch.randn(mono.n_cells, generator=g, dtype=D),
        "line_tension": torch.rand(len(mono.edges), generator=g, dtype=D),
        "X_ref": X + 0.02 * torch.randn(X.shape, generator=g, dtype=D),
        "reg_mu": torch.tensor(0.3, dtype=D),
        "reg_lam": torch.tensor(0.7, dtype=D),
    }
    return topo, x, params


TERMS = [SurfaceTension, VolumePenalty, LineTension, MembraneRegulariser]


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("make", [lambda n: hex_monolayer(1, width=2.0, height=3.0, n=n),
                                  lambda n: voronoi_monolayer(1, width=2.0, height=3.0, n=n, seed=2)],
                         ids=["hex", "voronoi"])
def test_exact_prism_volumes_and_areas(make, n):
    mono = make(n)
    X = torch.as_tensor(mono.X, dtype=D)
    topo = Topology.from_monolayer(mono)
    V = cell_volumes(X, topo.tri, topo.tri_cells, topo.tri_sign, mono.n_cells).numpy()
    tess = mono.tessellation
    for c, loop in enumerate(tess.cells):
        p = tess.vertices[loop]
        base = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        assert V[c] == pytest.approx(base * 3.0, rel=1e-12)
        faces = mono.cell_faces(c)
        A = triangle_areas(X, topo.tri).numpy()
        apical = A[(mono.tri_face == faces[mono.face_kind[faces] == 0][0])].sum()
        assert apical == pytest.approx(base, rel=1e-12)
        perim = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1).sum()
        lat = A[np.isin(mono.tri_face, faces[mono.face_kind[faces] >= 2])].sum()
        assert lat == pytest.approx(perim * 3.0, rel=1e-12)


def test_volume_is_translation_invariant_per_cell():
    mono = hex_monolayer(1, n=2)
    topo, x, _ = _setup(mono)
    V1 = cell_volumes(x, topo.tri, topo.tri_cells, topo.tri_sign, mono.n_cells)
    V2 = cell_volumes(x + torch.tensor([10.0, -4.0, 2.0], dtype=D), topo.tri, topo.tri_cells, topo.tri_sign, mono.n_cells)
    assert torch.allclose(V1, V2, rtol=1e-12, atol=1e-12)


def test_regulariser_vanishes_at_reference():
    mono = hex_monolayer(1, n=2)
    topo, x, params = _setup(mono)
    reg = MembraneRegulariser(topo)
    p = dict(params, X_ref=x.detach())
    xr = x.clone().requires_grad_(True)
    e = reg.energy(xr, p)
    (g,) = torch.autograd.grad(e, xr)
    assert abs(e.item()) < 1e-12 and float(g.abs().max()) < 1e-12
    # and it is positive away from it
    assert float(reg.energy(x + 0.01 * torch.randn_like(x), p)) > 0


def test_shared_geometry_sum_equals_the_terms_alone():
    """``Energy`` shares one TriangleGeometry between its terms: the same total, gradient
    and Hessian-vector product as the terms evaluated on their own."""
    from cryptinfer.energy import Energy
    mono = hex_monolayer(1, n=2)
    topo, x, params = _setup(mono)
    terms = [T(topo) for T in TERMS]
    E = Energy(terms)
    v = torch.randn_like(x)

    def derivs(f):
        xr = x.clone().requires_grad_(True)
        e = f(xr)
        (g,) = torch.autograd.grad(e, xr, create_graph=True)
        (hv,) = torch.autograd.grad((g * v).sum(), xr)
        return e.detach(), g.detach(), hv

    e1, g1, h1 = derivs(lambda y: E(y, params))
    e2, g2, h2 = derivs(lambda y: sum(t.energy(y, params) for t in terms))
    assert torch.allclose(e1, e2, rtol=1e-13, atol=0)
    assert torch.allclose(g1, g2, rtol=1e-12, atol=1e-12)
    assert torch.allclose(h1, h2, rtol=1e-12, atol=1e-11)
    assert sum(E.breakdown(x, params).values()) == pytest.approx(float(e1), rel=1e-13)


def test_regulariser_reference_memo_follows_x_ref():
    """The reference metric kept between calls is recomputed for a new or modified X_ref,
    and never kept for an X_ref that requires grad."""
    mono = single_cell(n=1)
    topo, x, params = _setup(mono)
    reg = MembraneRegulariser(topo)
    X = params["X_ref"].clone()
    e0 = float(reg.energy(x, dict(params, X_ref=X)))
    X.add_(0.01)                                     # in place: version changes
    X[0, 0] += 0.05
    fresh = float(MembraneRegulariser(topo).energy(x, dict(params, X_ref=X)))
    assert float(reg.energy(x, dict(params, X_ref=X))) == pytest.approx(fresh, rel=1e-14)
    assert fresh != pytest.approx(e0, rel=1e-6)
    Xg = X.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: reg.energy(x, dict(params, X_ref=q)), (Xg,), eps=1e-6, atol=1e-6)
    assert reg._ref is None or reg._ref[0] is not Xg
    # a kept reference is not reused once the same tensor starts requiring grad
    reg.energy(x, dict(params, X_ref=X))
    X.requires_grad_(True)
    (gX,) = torch.autograd.grad(reg.energy(x, dict(params, X_ref=X)), X)
    assert float(gX.abs().max()) > 0
    # inference-mode tensors have no version counter: evaluated, never kept
    with torch.inference_mode():
        Xi = X.detach().clone()
        e_inf = float(reg.energy(x, dict(params, X_ref=Xi)))
    assert e_inf == pytest.approx(float(MembraneRegulariser(topo).energy(x, dict(params, X_ref=X.detach()))), rel=1e-14)


def test_breakdown_lists_exactly_the_terms_built():
    mono = single_cell(n=1)
    off = VertexModel(mono)
    on = VertexModel(mono, line_tension=True)
    assert off.energy.names == ("surface_tension", "volume")
    assert on.energy.names == ("surface_tension", "volume", "line_tension")
    p = on.params(on.uniform_gamma(1.0), kappa=10.0, line_tension=0.2)
    b = on.energy.breakdown(on.x0(), p)
    assert set(b) == set(on.energy.names)
    assert b["surface_tension"] == pytest.approx(float(triangle_areas(on.x0(), on.topo.tri).sum()) * 1.0)


@pytest.mark.parametrize("kw,name", [
    (dict(gamma=torch.ones(3, 2)), "gamma"),
    (dict(gamma=None, kappa=-1.0), "kappa"),
    (dict(gamma=None, V0=torch.ones(5)), "V0"),
])
def test_bad_params_raise(kw, name):
    vm = VertexModel(single_cell(n=1))
    gamma = kw.pop("gamma") if "gamma" in kw else None
    gamma = vm.uniform_gamma(1.0) if gamma is None else gamma
    args = dict(kappa=10.0)
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        vm.params(gamma, **args)


def test_nan_tension_raises():
    vm = VertexModel(single_cell(n=1))
    g = vm.uniform_gamma(1.0)
    g[0, 0] = float("nan")
    with pytest.raises(ValueError, match="gamma"):
        vm.params(g, kappa=1.0)
