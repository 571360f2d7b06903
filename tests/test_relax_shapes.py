"""Relaxation against shapes with exact answers (sphere, spherical cap) and hard cases
that must stay numerically honest (never NaN, never a false "converged")."""
import math

import numpy as np
import pytest
import torch

from cryptinfer.mesh import BASAL, hex_monolayer, single_cell
from cryptinfer.model import VertexModel
from cryptinfer.patterns import radial_pattern, single_cell_contrast
from cryptinfer.solver import RelaxOptions, relax
from cryptinfer.solver.slaved import slaved_dofs

KAPPA = 1e4


def _free_cell(n):
    vm = VertexModel(single_cell(n=n))
    p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
    return vm, p, relax(vm, p, vm.free_dofs())


@pytest.fixture(scope="module")
def spheres():
    return {n: _free_cell(n) for n in (2, 4, 8)}


def test_free_cell_becomes_a_sphere_and_obeys_laplace(spheres):
    """Laplace: kappa (V0 - V) = 2 gamma / R with R from the volume; the error is the
    discretisation error of the polyhedron and must fall at second order."""
    errs, spreads = [], []
    for n, (vm, p, r) in spheres.items():
        assert r.success, r.message
        x = r.x
        rad = (x - x.mean(0)).norm(dim=1)
        spreads.append(float((rad.max() - rad.min()) / rad.mean()))
        V = float(r.volumes[0])
        R = (3 * V / (4 * math.pi)) ** (1 / 3)
        errs.append(abs(KAPPA * (float(p["V0"][0]) - V) / (2.0 / R) - 1.0))
        assert r.quality["n_flipped"] == 0
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert errs[-1] < 2e-3
    assert (orders > 1.7).all(), f"Laplace-law error {errs}, observed orders {orders}"
    assert spreads[-1] < 3e-3 and spreads[0] > spreads[1] > spreads[2]


def test_relax_reaches_an_equilibrium_of_W_alone(spheres):
    """The reduced gradient of W alone (no regulariser), recomputed independently, is below
    tolerance; and the slaved equilibrium agrees with the all-coordinates equilibrium, which is
    well posed for a uniform sphere."""
    vm, p, r = spheres[4]
    dk = slaved_dofs(vm.mono, r.x)
    xx = r.x.clone().requires_grad_(True)
    (G,) = torch.autograd.grad(vm.energy(xx, p), xx)
    assert float(dk.restrict(G.reshape(-1)).abs().max()) <= r.gtol_abs
    assert r.step_max <= r.xtol_abs
    assert set(r.breakdown) == {"surface_tension", "volume"}  # no regulariser in the result
    full = relax(vm, p, vm.free_dofs(), options=RelaxOptions(parametrisation="full"))
    assert full.success and full.grad_max_full <= full.gtol_abs
    e_s, e_f = sum(r.breakdown.values()), sum(full.breakdown.values())
    # the slaved minimum is over a constrained node distribution: never below the full one,
    # and above it only by a discretisation-size amount
    assert e_f <= e_s + 1e-12 and e_s - e_f <= 1e-3 * abs(e_f)


@pytest.mark.parametrize("ratio", [-0.5, 0.0, 0.5])
def test_cell_on_plane_is_a_spherical_cap_with_young_angle(ratio):
    mono = single_cell(n=4)
    vm = VertexModel(mono)
    g = vm.uniform_gamma(1.0)
    g[torch.as_tensor(mono.face_kind == BASAL), 0] = ratio
    r = relax(vm, vm.params(g, kappa=KAPPA), vm.rigid_substrate_dofs(fix_boundary=False))
    assert r.success, r.message
    x = r.x.numpy()
    assert np.abs(x[mono.basal, 2]).max() == 0.0  # basal nodes stayed on the plane
    rim = mono.basal & mono.boundary
    a = np.linalg.norm(x[rim, :2] - x[rim, :2].mean(0), axis=1).mean()
    theta = 2 * math.degrees(math.atan(x[:, 2].max() / a))
    assert theta == pytest.approx(math.degrees(math.acos(-ratio)), abs=1.0)
    assert float(r.volume_rel_error.max()) < 1e-3


def _never_false_converged(r, mono):
    assert torch.isfinite(r.x).all(), "NaN positions"
    if r.success:
        assert r.quality["n_flipped"] == 0 and not r.quality["collapsed"]
        assert float(r.volume_rel_error.max()) < 1e-3
    else:
        assert r.message  # says why


@pytest.mark.slow
def test_hard_young_angle_converges_under_refinement():
    """gamma_b / gamma = 0.9: contact angle 154.2 deg, a nearly spherical cell on a small
    contact disc. Converges, and the angle error falls with refinement."""
    errs = []
    for n in (4, 6):
        mono = single_cell(n=n)
        vm = VertexModel(mono)
        g = vm.uniform_gamma(1.0)
        g[torch.as_tensor(mono.face_kind == BASAL), 0] = 0.9
        r = relax(vm, vm.params(g, kappa=KAPPA), vm.rigid_substrate_dofs(fix_boundary=False))
        _never_false_converged(r, mono)
        assert r.success, r.message
        x = r.x.numpy()
        rim = mono.basal & mono.boundary
        a = np.linalg.norm(x[rim, :2] - x[rim, :2].mean(0), axis=1).mean()
        errs.append(abs(2 * math.degrees(math.atan(x[:, 2].max() / a)) - math.degrees(math.acos(-0.9))))
    assert errs[1] < 0.7 * errs[0] and errs[1] < 2.0, errs


@pytest.mark.parametrize("dtype,tol,volume,kappa", [(torch.float64, 1e-8, "penalty", KAPPA),
                                                    (torch.float64, 1e-8, "augmented", 100.0),
                                                    (torch.float32, 1e-4, "augmented", 100.0)],
                         ids=["f64-penalty", "f64-augmented", "f32-augmented"])
def test_monolayer_crypt_pattern_converges(dtype, tol, volume, kappa):
    """37 cells on a rigid plane, smooth crypt-like pattern: apical tension peaking at 10x the
    baseline over the central cells (Gaussian, sigma = 4 cell widths), lateral tension a tenth
    of the peak, which keeps every apical junction inside the Neumann triangle inequality.
    float32 uses the augmented Lagrangian: with a kappa = 1e4 penalty the volume term's
    round-off (kappa * eps * V) sits at the gradient tolerance."""
    mono = hex_monolayer(3, n=2)
    vm = VertexModel(mono, dtype=dtype, volume=volume)
    g = radial_pattern(mono, apical=lambda r: 1 + 9 * np.exp(-r**2 / 32.0), basal=1.0, lateral=1.0, dtype=dtype)
    r = relax(vm, vm.params(g, kappa=kappa), vm.rigid_substrate_dofs(), options=RelaxOptions(gtol=tol, xtol=tol))
    assert r.success, r.message
    _never_false_converged(r, mono)
    assert r.quality["n_flipped"] == 0
    assert r.x.dtype == dtype


def test_monolayer_pattern_without_equilibrium_is_reported():
    """Apical peak 10x baseline with lateral tension 0.1 baseline: the apical tension jump
    between neighbouring rings (1-3) exceeds the summed lateral tension (0.2), so no junction
    can balance (Neumann triangle inequality) and the central apical faces constrict to a
    point. The run must end with a collapse report naming central cells."""
    mono = hex_monolayer(3, n=2)
    vm = VertexModel(mono)
    g = radial_pattern(mono, apical=lambda r: 1 + 9 * np.exp(-r**2 / (2 * 1.5**2)), basal=1.0, lateral=0.1)
    r = relax(vm, vm.params(g, kappa=KAPPA), vm.rigid_substrate_dofs(), options=RelaxOptions(max_outer=40))
    _never_false_converged(r, mono)
    assert not r.success and "collapsed" in r.message
    assert set(r.quality["collapsed_cells"]) <= set(range(7)), r.quality["collapsed_cells"]


def test_thousandfold_contrast_on_one_cell_names_that_cell():
    mono = hex_monolayer(3, n=2)
    vm = VertexModel(mono)
    base = radial_pattern(mono, apical=1.0, basal=1.0, lateral=0.1)
    g = single_cell_contrast(mono, base, cell=10, factor=1000.0)
    r = relax(vm, vm.params(g, kappa=KAPPA), vm.rigid_substrate_dofs(), options=RelaxOptions(max_outer=40))
    _never_false_converged(r, mono)
    assert not r.success  # a 1000x apical tension constricts that cell's apical face to a point
    if not r.success:
        assert 10 in r.quality["collapsed_cells"], r.message
        assert "cells" in r.message and "10" in r.message


def test_bad_start_positions_raise():
    vm = VertexModel(single_cell(n=1))
    p = vm.params(vm.uniform_gamma(1.0), kappa=10.0)
    x = vm.x0().clone()
    x[0, 0] = float("nan")
    with pytest.raises(ValueError, match="x0"):
        relax(vm, p, vm.free_dofs(), x0=x)
    with pytest.raises(ValueError, match="x0"):
        relax(vm, p, vm.free_dofs(), x0=x[:3])
    with pytest.raises(ValueError, match="method"):
        RelaxOptions(method="bfgs")


def test_non_convergence_is_reported():
    vm = VertexModel(single_cell(n=2))
    p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
    r = relax(vm, p, vm.free_dofs(), options=RelaxOptions(max_outer=2))
    assert not r.success and "max_outer" in r.message


def test_coarse_to_fine_continuation_reaches_the_same_equilibrium():
    """Relaxing at n = 1, prolonging and continuing at n = 2 ends at the direct n = 2
    equilibrium (same energy and volumes to the tolerance) with fewer fine Newton steps."""
    from cryptinfer.solver import relax_coarse_to_fine
    m = hex_monolayer(2, n=2)
    vm = VertexModel(m)
    g = radial_pattern(m, apical=lambda r: 1 + 4 * np.exp(-r**2 / 8), basal=1.0, lateral=1.0)
    p = vm.params(g, kappa=1e4)
    direct = relax(vm, p, vm.rigid_substrate_dofs())
    cont = relax_coarse_to_fine(vm, p, "rigid", levels=1)
    assert direct.success and cont.success, (direct.message, cont.message)
    assert [lv["n"] for lv in cont.levels] == [1, 2]
    assert cont.levels[1]["newton"] < direct.nit
    e_d, e_c = direct.breakdown["surface_tension"], cont.breakdown["surface_tension"]
    assert abs(e_c - e_d) <= 1e-5 * abs(e_d)
    assert torch.allclose(cont.volumes, direct.volumes, rtol=1e-6)
    with pytest.raises(ValueError, match="divisible"):
        relax_coarse_to_fine(VertexModel(hex_monolayer(1, n=3)), p, levels=1)


def test_continuation_fine_level_without_preconditioner():
    """``fine_precond="none"``: the fine level builds no preconditioner (the coarse ones
    still do), records it in its resolved options, and ends at the equilibrium the default
    reaches (same area, same volume); an unknown kind is refused."""
    from cryptinfer.solver import relax_coarse_to_fine
    runs = {}
    for kind in (None, "none"):
        vm = VertexModel(single_cell(n=8))
        p = vm.params(vm.uniform_gamma(1.0), kappa=1e3)
        runs[kind] = relax_coarse_to_fine(vm, p, "free", RelaxOptions(gtol=1e-6, xtol=1e-6), levels=2, fine_precond=kind)
    lu, none = runs[None], runs["none"]
    assert lu.success and none.success, (lu.message, none.message)
    assert [lv["nprecond"] > 0 for lv in none.levels] == [True, True, False]
    assert lu.levels[-1]["nprecond"] > 0
    assert none.options["newton"]["precond"] == "none" and lu.options["newton"]["precond"] == "lu"
    a_lu, a_none = lu.breakdown["surface_tension"], none.breakdown["surface_tension"]
    # the tangential layout of junction nodes (and of the lateral-face nodes that follow them)
    # depends on the path at the 1e-7 level; the discretisation error of the area is 1e-4
    assert abs(a_none - a_lu) <= 1e-6 * a_lu
    assert torch.allclose(none.volumes, lu.volumes, rtol=1e-7)
    with pytest.raises(ValueError, match="precond"):
        relax_coarse_to_fine(vm, p, "free", levels=1, fine_precond="ilu")


def _cap(n, ratio):
    mono = single_cell(n=n)
    vm = VertexModel(mono)
    g = vm.uniform_gamma(1.0)
    g[torch.as_tensor(mono.face_kind == BASAL), 0] = ratio
    return mono, vm, vm.params(g, kappa=KAPPA)


def _contact_angle(mono, x):
    x = x.numpy()
    rim = mono.basal & mono.boundary
    a = np.linalg.norm(x[rim, :2] - x[rim, :2].mean(0), axis=1).mean()
    return 2 * math.degrees(math.atan(x[:, 2].max() / a))


@pytest.mark.parametrize("deg", [60, 90, 120])
def test_cap_reaches_the_same_equilibrium_with_the_solver_choices_of_a_single_cell(deg):
    """A cell on a plane relaxing to its Young's-law cap at 60, 90 and 120 degrees, three
    ways: the solver before its single-cell choices (Gauss-Newton preconditioner blocks, no
    second-order volume correction), its defaults (projected blocks for one cell, corrected
    trial points), and coarse-to-fine continuation with the rim free at every level. The
    same equilibrium: the energies differ by less than a tenth of their distance from the
    exact cap of the same volume (the slaved layout of face nodes depends on the path, at
    the discretisation's scale), and Young's angle within the discretisation's 1 degree.
    The defaults take fewer than half the Newton steps."""
    from cryptinfer.solver import relax_coarse_to_fine
    from cryptinfer.solver.newton_cg import NewtonOptions
    ratio = -math.cos(math.radians(deg))
    mono, vm, p = _cap(4, ratio)
    dofs = vm.rigid_substrate_dofs(fix_boundary=False)
    old = relax(vm, p, dofs, options=RelaxOptions(newton=NewtonOptions(precond_blocks="gauss-newton", correction=False)))
    new = relax(vm, p, dofs)
    c2f = relax_coarse_to_fine(vm, p, "rigid", levels=1, rim="free")
    assert old.success and new.success and c2f.success, (old.message, new.message, c2f.message)
    assert new.options["newton"]["precond_blocks"] == "projected"
    e = [float(r.breakdown["surface_tension"]) for r in (old, new, c2f)]
    c = -ratio
    V = float(new.volumes[0])
    R = (3 * V / (math.pi * (2 - 3 * c + c**3))) ** (1 / 3)
    exact = 2 * math.pi * R**2 * (1 - c) + ratio * math.pi * R**2 * (1 - c * c)
    assert max(e) - min(e) <= 0.1 * (min(e) - exact), (e, exact)
    for r in (old, new, c2f):
        assert _contact_angle(mono, r.x) == pytest.approx(deg, abs=1.0)
    assert new.nit < 0.5 * old.nit, (new.nit, old.nit)


def test_second_order_correction_puts_the_volume_back_on_its_linear_prediction():
    """A step ``t p`` changes the cell volume by ``t V'(z) p`` plus a second-order error; the
    corrected trial point leaves a third-order one (it falls 8x per halving of the step
    where the uncorrected error falls 4x). No stiff penalty, no correction."""
    from cryptinfer.energy import Energy
    from cryptinfer.solver import Objective
    mono, vm, p = _cap(2, 0.5)
    dofs = vm.rigid_substrate_dofs(fix_boundary=False)
    x = vm.x0()
    dk = vm.reduced_dofs(x, dofs)
    obj = Objective(vm.energy, p, dk, x)
    z = dk.gather(x)
    direction = torch.randn(dk.n_free, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    corr = obj.stiff_correction(z)
    V = lambda zz: float(vm.volumes(obj.x(zz))[0])
    xx = x.clone().requires_grad_(True)
    (gV,) = torch.autograd.grad(vm.volumes(xx)[0], xx)
    before, after = [], []
    for t in (0.02, 0.01):
        step = t * direction
        lin = V(z) + float(torch.dot(dk.restrict(gV.reshape(-1)), step))
        before.append(abs(V(z + step) - lin))
        after.append(abs(V(corr(z + step, step)) - lin))
    assert 3.5 < before[0] / before[1] < 4.5          # second order
    assert after[0] / after[1] > 6.5                  # third order
    assert after[1] < 0.02 * before[1], (before, after)
    surface_only = Objective(Energy([t for t in vm.energy.terms if t.name != "volume"]), p, dk, x)
    assert surface_only.stiff_correction(z) is None


def test_second_order_correction_solves_its_coupled_system_on_a_monolayer():
    """On 19 cells with a clamped rim (cells coupled through shared faces, rim cells with few
    free coordinates) the correction ``d`` meets ``G_q^T d = r`` to the CG tolerance, in the
    slaved and in the full parametrisation, and a correction larger than the step is refused."""
    from cryptinfer.solver import Objective
    mono = hex_monolayer(2, n=2)
    vm = VertexModel(mono)
    p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
    x = vm.x0()
    for dk in (vm.reduced_dofs(x, vm.rigid_substrate_dofs()), vm.rigid_substrate_dofs()):
        obj = Objective(vm.energy, p, dk, x)
        z = dk.gather(x)
        step = 0.02 * torch.randn(dk.n_free, generator=torch.Generator().manual_seed(5), dtype=x.dtype)
        corr = obj.stiff_correction(z)
        zt = z + step
        d = corr(zt, step) - zt
        (part,) = corr.parts
        V = lambda zz: vm.volumes(obj.x(zz))
        r = V(z) + part.Gt(dk.lift(step)) - V(zt)
        Gq_d = part.Gt(dk.lift(d))
        assert float(d.abs().max()) > 0
        assert float((Gq_d - r).norm()) <= 0.02 * float(r.norm())
        assert torch.equal(corr(zt, 1e-9 * step), zt)   # larger than the step: not used


def test_lateral_layout_keeps_a_curved_face_on_its_prolonged_shape():
    """After prolongation, lateral-face nodes move along their face to the Coons layout and keep
    their distance from it along the normal: on a sphere (the relaxed free cell prolonged
    from n = 2 to 4) they stay on the prolonged surface, where the bare Coons surface of the
    faces' boundary curves cuts inside it; on a flat reference monolayer the layout is the
    Coons one exactly."""
    from cryptinfer.mesh import prolongation
    from cryptinfer.solver.slaved import _template, lateral_layout
    coarse = single_cell(n=2)
    vm = VertexModel(coarse)
    r = relax(vm, vm.params(vm.uniform_gamma(1.0), kappa=KAPPA), vm.free_dofs())
    fine = single_cell(n=4)
    xf = prolongation(coarse, fine) @ r.x.numpy()
    c = xf.mean(0)
    laid = lateral_layout(fine, xf)
    N = fine.n_nodes
    coons = (_template(fine, np.zeros(N, bool), np.zeros(N, bool), None, None).G @ xf.reshape(-1)).reshape(N, 3)
    moved = np.abs(coons - xf).max(1) > 1e-12
    assert moved.sum() > 0
    rad = lambda y: np.linalg.norm(y[moved] - c, axis=1)
    assert np.abs(rad(laid) - rad(xf)).max() < 0.2 * np.abs(rad(coons) - rad(xf)).max()
    flat = hex_monolayer(1, n=4)
    x0 = np.asarray(VertexModel(flat).x0().numpy()).copy()
    G = _template(flat, np.zeros(flat.n_nodes, bool), np.zeros(flat.n_nodes, bool), None, None).G
    Gc = G.tocsr()
    inside = ((np.diff(Gc.indptr) != 1) | (Gc.diagonal() != 1.0)).reshape(-1, 3).any(1)   # what it lays out
    assert inside.sum() > 0
    # slide those nodes (inside lateral faces) within their vertical, planar faces: z only
    x0[inside, 2] += 0.05 * np.sin(7.0 * x0[inside, 0] + 3.0 * x0[inside, 1] + 5.0 * x0[inside, 2])
    coons = (G @ x0.reshape(-1)).reshape(-1, 3)
    assert np.abs(coons - x0).max() > 1e-3          # the layout moves them back ...
    assert np.abs(lateral_layout(flat, x0) - coons).max() < 1e-12   # ... with nothing normal to keep
