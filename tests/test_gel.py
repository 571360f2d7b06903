"""The neo-Hookean gel: mesh, energy contract, analytic stress, known-answer convergence, locking."""
import math

import numpy as np
import pytest
import torch

from cryptinfer.gel import (NeoHookean, boundary_loop, extrude_gel, lame, layer_depths, margin_triangulation,
                            neo_hookean_psi, rectangle_triangulation, tet_step_limit, tet_volumes)
from cryptinfer.gel.verify import solve_layer
from cryptinfer.mesh import BASAL, hex_monolayer, voronoi_monolayer

D = torch.float64


def _basal_gel(mono, thickness=10.0, layers=3, grading=1.5):
    tri = mono.tri[mono.face_kind[mono.tri_face] == BASAL]
    return extrude_gel(mono.X, tri, thickness, layers, grading)


def _faces(tets):
    f = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]], tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]])
    return np.unique(np.sort(f, axis=1), axis=0, return_counts=True)


@pytest.mark.parametrize("make", [lambda: hex_monolayer(2, width=6.0, height=18.0, n=2),
                                  lambda: voronoi_monolayer(2, width=6.0, height=18.0, n=1, jitter=0.2, seed=3)],
                         ids=["hex", "voronoi"])
def test_extruded_mesh_is_conforming_and_fills_the_block(make):
    mono = make()
    g = _basal_gel(mono)
    X = np.asarray(g.X)
    vol = tet_volumes(torch.as_tensor(X), torch.as_tensor(np.asarray(g.tets))).numpy()
    assert (vol > 0).all()
    # the top surface is the tissue's basal triangulation, node for node
    assert np.array_equal(np.sort(g.top_nodes), np.nonzero(mono.basal)[0])
    e = X[g.top_tri[:, 1]] - X[g.top_tri[:, 0]], X[g.top_tri[:, 2]] - X[g.top_tri[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(*e), axis=1).sum()
    assert vol.sum() == pytest.approx(area * 10.0, rel=1e-12)
    # conforming: every triangular face is shared by two tets or lies on the block's surface,
    # and the surface faces are exactly 2 x top triangles plus 2 per side edge and layer
    faces, cnt = _faces(np.asarray(g.tets))
    assert set(np.unique(cnt)) <= {1, 2}
    ed = np.sort(np.concatenate([g.top_tri[:, [0, 1]], g.top_tri[:, [1, 2]], g.top_tri[:, [0, 2]]]), axis=1)
    _, ec = np.unique(ed, axis=0, return_counts=True)
    assert (cnt == 1).sum() == 2 * len(g.top_tri) + 2 * g.layers * (ec == 1).sum()
    # graded: the top layer is the thinnest
    assert np.all(np.diff(np.diff(g.depths)) > 0)
    assert g.bottom.sum() == len(g.top_nodes) and np.allclose(X[g.bottom, 2], -10.0)


@pytest.mark.parametrize("make", [lambda: hex_monolayer(3, width=6.0, height=18.0, n=2),
                                  lambda: voronoi_monolayer(3, width=6.0, height=18.0, n=1, jitter=0.2, seed=3)],
                         ids=["hex", "voronoi"])
def test_margin_conforms_to_the_patch_and_fills_the_annulus_to_a_circle(make):
    """The gel margin: an annulus from the patch's basal boundary out to a circle, node for
    node on the boundary, every triangle counter-clockwise, its area the annulus' area, and
    the block extruded from patch plus margin conforming, with its sides on the circle."""
    mono = make()
    tri = mono.tri[mono.face_kind[mono.tri_face] == BASAL]
    X = np.asarray(mono.X)
    loop = boundary_loop(tri)
    assert set(loop.tolist()) == set(np.nonzero(mono.boundary & mono.basal)[0].tolist())
    width = 12.0
    Xm, tm = margin_triangulation(X, loop, width, offset=len(X))
    XX = np.concatenate([X, Xm])
    a, b, c = XX[tm[:, 0], :2], XX[tm[:, 1], :2], XX[tm[:, 2], :2]
    area = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    assert (area > 0).all()
    R = np.linalg.norm(X[loop, :2], axis=1).max() + width
    p = X[loop, :2]
    polygon = 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    outer = Xm[-len(loop):, :2]
    assert np.allclose(np.linalg.norm(outer, axis=1), R)
    ring = 0.5 * abs(np.sum(outer[:, 0] * np.roll(outer[:, 1], -1) - np.roll(outer[:, 0], -1) * outer[:, 1]))
    assert area.sum() == pytest.approx(ring - polygon, rel=1e-12)   # the inscribed M-gon of the circle
    # rows graded outward along every ray: each spacing larger than the one inside it
    rows = [X[loop, :2]] + [Xm[k * len(loop):(k + 1) * len(loop), :2] for k in range(len(Xm) // len(loop))]
    rows = np.stack([r[np.argsort(np.arctan2(r[:, 1], r[:, 0]))] for r in rows])   # ray by ray
    gaps = np.linalg.norm(np.diff(rows, axis=0), axis=2)
    assert len(gaps) >= 2 and (np.diff(gaps, axis=0) > 0).all()
    g = extrude_gel(XX, np.concatenate([tri, tm]), 10.0, 2)
    faces, cnt = _faces(np.asarray(g.tets))
    assert set(np.unique(cnt)) <= {1, 2}
    vol = tet_volumes(torch.tensor(np.array(g.X)), torch.tensor(np.array(g.tets))).numpy()
    assert (vol > 0).all() and vol.sum() == pytest.approx(ring * 10.0, rel=1e-12)
    side_r = np.linalg.norm(np.asarray(g.X)[g.side, :2], axis=1)
    assert np.allclose(side_r, R)   # the patch's rim is not a side: the gel goes on beyond it


def test_margin_and_loop_refuse_what_they_cannot_lay():
    X, tri = rectangle_triangulation(2, 2, 1.0, 1.0)
    with pytest.raises(ValueError, match="several loops|simple closed"):
        boundary_loop(np.concatenate([tri, tri + len(X)]))
    loop = boundary_loop(tri)
    with pytest.raises(ValueError, match="passes through the crypt axis"):   # the square's corner is the axis
        margin_triangulation(X, loop, 1.0)
    with pytest.raises(ValueError, match="margin width"):
        margin_triangulation(X - [0.5, 0.5, 0.0], loop, 0.0)
    # a boundary that turns back around the axis (a C shape) is not star-shaped
    t = np.linspace(0.2, 1.8 * np.pi, 12)
    c = np.column_stack([np.cos(t), np.sin(t)])
    pts = np.concatenate([2 * c, 1 * c[::-1]])
    with pytest.raises(ValueError, match="star-shaped"):
        margin_triangulation(pts, np.arange(len(pts)), 1.0)


def test_layer_depths_validate_their_input():
    assert layer_depths(6.0, 3, 1.0) == pytest.approx([0, 2, 4, 6])
    for bad in [dict(thickness=0.0, layers=2), dict(thickness=1.0, layers=0), dict(thickness=1.0, layers=2, grading=0.5)]:
        with pytest.raises(ValueError, match="gel"):
            layer_depths(**bad)
    with pytest.raises(ValueError, match="nu"):
        lame(1.0, 0.5)
    with pytest.raises(ValueError, match="min_top"):
        layer_depths(1.0, 2, 1.5, min_top=0.0)


def test_layer_depths_lower_the_grading_to_keep_the_top_layer_as_thick_as_min_top():
    graded = layer_depths(30.0, 4, 1.5)
    assert layer_depths(30.0, 4, 1.5, min_top=graded[1] * 0.99) == pytest.approx(graded, abs=1e-12)  # inactive
    d = layer_depths(30.0, 8, 1.5, min_top=3.0)  # 1.5 would give a 0.61 top layer
    t = np.diff(d)
    assert t[0] == pytest.approx(3.0, rel=1e-10) and d[-1] == pytest.approx(30.0, rel=1e-14)
    g = t[1:] / t[:-1]
    assert np.ptp(g) < 1e-10 and 1.0 < g[0] < 1.5  # still geometric, thinnest at the top
    assert layer_depths(30.0, 8, 1.5, min_top=4.0) == pytest.approx(np.linspace(0, 30, 9))  # uniform: 3.75 < 4


def _box(n=2, nu=0.3, volumetric="nodal"):
    Xt, tri = rectangle_triangulation(n, n, 1.0, 1.0)
    g = extrude_gel(Xt, tri, 1.0, n)
    lam, mu = lame(3.0, nu)
    term = NeoHookean(g.tets, g.X, volumetric=volumetric)
    return g, term, {"gel_lam": torch.tensor(lam, dtype=D), "gel_mu": torch.tensor(mu, dtype=D)}


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_energy_and_gradient_vanish_at_the_reference(volumetric):
    """Beyond the generic contract (tests/test_term_contract.py)."""
    g, term, p = _box(volumetric=volumetric)
    X = torch.as_tensor(np.asarray(g.X))
    f = lambda y: term.energy(y, p)
    xr = X.clone().requires_grad_(True)
    e0 = f(xr)
    (g0,) = torch.autograd.grad(e0, xr)
    assert abs(float(e0)) < 1e-14 and float(g0.abs().max()) < 1e-14


def test_step_limit_is_the_first_inversion_along_the_ray():
    g, term, p = _box()
    X = torch.as_tensor(np.asarray(g.X))
    dx = torch.randn(X.shape, generator=torch.Generator().manual_seed(4), dtype=D)
    t = tet_step_limit(X, dx, torch.as_tensor(np.asarray(g.tets)))
    v = lambda s: tet_volumes(X + s * dx, torch.as_tensor(np.asarray(g.tets)))
    assert 0 < t < math.inf
    assert float(v(0.999 * t).min()) > 0 and float(v(1.001 * t).min()) < 0


def test_step_limit_screen_gives_the_limit_of_solving_every_tet():
    """The screened limit equals the first inversion over the eigenvalues of every tet, on
    rays that invert many tets, one tet, or none (an expansion: inf)."""
    g, term, p = _box(n=4)
    X = torch.as_tensor(np.asarray(g.X))
    tets = torch.as_tensor(np.asarray(g.tets))

    def brute(dx):
        x0, x1, x2, x3 = (X[tets[:, k]] for k in range(4))
        d0, d1, d2, d3 = (dx[tets[:, k]] for k in range(4))
        D = torch.stack([x1 - x0, x2 - x0, x3 - x0], -1)
        dD = torch.stack([d1 - d0, d2 - d0, d3 - d0], -1)
        lam = torch.linalg.eigvals(torch.linalg.solve(D, dD))
        neg = (lam.imag.abs() <= 1e-9 * lam.abs()) & (lam.real < 0)
        return float((-1.0 / lam.real[neg]).min()) if bool(neg.any()) else math.inf

    gen = torch.Generator().manual_seed(11)
    rays = [torch.randn(X.shape, generator=gen, dtype=D) * s for s in (0.05, 1.0, 20.0)]
    one = torch.zeros_like(X)
    one[int(tets[7, 0])] = X[tets[7, 1:]].mean(0) - X[tets[7, 0]]   # moves one node towards its opposite face
    rays += [one, 0.3 * X]                                           # ... and a uniform expansion
    for dx in rays:
        assert tet_step_limit(X, dx, tets) == pytest.approx(brute(dx), rel=1e-12)
    assert tet_step_limit(X, 0.3 * X, tets) == math.inf


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_homogeneous_stretch_reproduces_the_analytic_stress(volumetric):
    """x = F X on a cube: energy = V psi(F); the force on the face x = 1 is P_xx times its area,
    with the first Piola-Kirchhoff stress P = mu (F - F^-T) + lam ln J F^-T."""
    g, term, p = _box(n=3, volumetric=volumetric)
    X = torch.as_tensor(np.asarray(g.X))
    X = X - torch.tensor([0.0, 0.0, -1.0], dtype=D)  # block spans z in [0, 1]
    term = NeoHookean(g.tets, X.numpy(), volumetric=volumetric)
    F = torch.diag(torch.tensor([1.3, 0.9, 1.1], dtype=D))
    x = (X @ F.T).requires_grad_(True)
    e = term.energy(x, p)
    (grad,) = torch.autograd.grad(e, x)
    lam, mu = p["gel_lam"], p["gel_mu"]
    assert float(e) == pytest.approx(float(neo_hookean_psi(F, lam, mu)), rel=1e-12)
    Finv_T = torch.linalg.inv(F).T
    P = mu * (F - Finv_T) + lam * torch.log(torch.det(F)) * Finv_T
    face = np.isclose(X[:, 0].numpy(), 1.0)
    assert float(grad[face, 0].sum()) == pytest.approx(float(P[0, 0]), rel=1e-10)
    assert float(grad[np.isclose(X[:, 2].numpy(), 1.0), 2].sum()) == pytest.approx(float(P[2, 2]), rel=1e-10)


@pytest.mark.parametrize("nu", [0.3, 0.499])
def test_layer_converges_to_the_linear_elastic_solution_at_second_order(nu):
    """Elastic layer on a rigid base under p0 cos(kx) (cryptinfer.gel.analytic): the top
    displacement error of the nodal-volumetric tetrahedra falls at order ~2 (P1 elements)."""
    errs = [solve_layer(n, nu)["err"] for n in (8, 16, 32)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert errs[-1] < 0.015, errs
    assert orders.min() > 1.6, (errs, orders)


def test_standard_tetrahedra_lock_and_the_nodal_formulation_does_not():
    """At nu = 0.499 the standard element is off by tens of percent (volumetric locking);
    the nodal-pressure formulation stays within a factor 2 of its nu = 0.3 error."""
    lock = solve_layer(16, 0.499, "element")
    free = solve_layer(16, 0.499, "nodal")
    base = solve_layer(16, 0.3, "nodal")
    assert lock["res"].success and free["res"].success
    assert lock["err"] > 0.3
    assert free["err"] < 2.0 * base["err"] < 0.05


def test_a_tolerance_below_round_off_ends_as_a_reported_stall():
    """Asking for a gradient below the round-off floor is not 'converged' and does not spin
    until max_iter (50 in ``solve_layer``): the solver stops well before it and says why.
    Below the floor the line search still finds steps that lower the gradient in its last
    digits now and then, so how many steps that takes depends on the round-off of the
    products (15-31 measured)."""
    r = solve_layer(4, 0.499, gtol_rel=1e-12)
    res = r["res"]
    assert not res.success and res.status == 4 and "stalled" in res.message
    assert res.nit < 40


def test_punch_benchmark_solvers_agree():
    """The frictionless punch (docs/benchmarks.md): Newton-CG with the LU and the Jacobi
    preconditioner and the L-BFGS-B peer end at the same equilibrium (the same punch force and
    energy), the gel pushes back, and stiffening the gel raises the force. On this small cube
    the benchmark's tolerance (1e-8 of the start's gradient) is near the round-off floor of
    the energy differences that L-BFGS-B's line search compares (it stalls at 1e-9), so the
    peer is asked for 1e-7 here; its restarts are tested on their own below."""
    from cryptinfer.gel.verify import solve_punch
    rs = [solve_punch(4, method="newton-cg", precond="lu"), solve_punch(4, method="newton-cg", precond="jacobi"),
          solve_punch(4, method="l-bfgs-b", gtol_rel=1e-7)]
    assert all(r["success"] for r in rs) and rs[0]["tets"] == 6 * 4**3
    f = [r["force"] for r in rs]
    assert f[0] > 0 and max(abs(v - f[0]) for v in f) < 1e-6 * f[0]
    assert abs(rs[1]["energy"] - rs[0]["energy"]) < 1e-9 * rs[0]["energy"]
    assert solve_punch(4, E=2.0)["force"] == pytest.approx(2.0 * f[0], rel=1e-6)   # W scales with E
    with pytest.raises(ValueError, match="depth"):
        solve_punch(4, depth=1.5)


class _Quadratic:
    """``f(z) = |z - 1|^2 / 2`` with the objective interface the L-BFGS-B peer calls."""
    nfev = ngev = 0

    def f(self, z):
        return float(0.5 * ((z - 1) ** 2).sum())

    def f_and_grad(self, z):
        return self.f(z), z - 1


@pytest.mark.parametrize("message, restarts, moves, expect", [
    ("CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH", 20, True, (3, 4, True)),   # restarts to gtol
    ("CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH", 1, True, (1, 2, False)),   # at most 1 restart
    ("ABNORMAL_TERMINATION_IN_LNSRCH", 20, True, (3, 4, True)),
    ("STOP: TOTAL NO. of ITERATIONS REACHED LIMIT", 20, True, (0, 1, False)),          # another stop: none
    ("CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH", 20, False, (0, 1, False)),  # no progress: none
])
def test_lbfgs_peer_restarts_only_where_its_line_search_stalled(monkeypatch, message, restarts, moves, expect):
    """The punch's L-BFGS-B peer restarts from where scipy stopped, with an empty memory, when
    scipy stopped on a line search without a decrease (or a failed one) above the tolerance
    and the run made progress; it sums the iterations. scipy is replaced by a run that halves
    the gradient of a quadratic (or stays put) and stops with ``message``."""
    import scipy.optimize as so
    from scipy.optimize import OptimizeResult

    from cryptinfer.gel.verify import _lbfgs
    calls = []

    def fake(fun, y, jac=True, method=None, options=None):
        f, g = fun(y)
        y = y - 0.5 * g if moves else y
        f, g = fun(y)
        calls.append(1)
        return OptimizeResult(x=y, fun=f, jac=g, nit=5, status=0 if "CONV" in message else 1, message=message)

    monkeypatch.setattr(so, "minimize", fake)
    z0 = torch.zeros(3, dtype=torch.float64)            # |grad| = 1, halved per run: 4 runs to 0.1
    r = _lbfgs(_Quadratic(), z0, gtol=0.1, u_scale=1.0, f_scale=1.0, restarts=restarts)
    taken, runs, ok = expect
    assert (r.restarts, len(calls), r.nit, r.success) == (taken, runs, 5 * runs, ok)
