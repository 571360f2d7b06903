"""Relaxation against shapes with exact answers (sphere, spherical cap) and hard cases
that must stay numerically honest (never NaN, never a false "converged")."""
import math

import numpy as np
import pytest
import torch

from cryptinfer.mesh import BASAL, hex_monolayer, single_cell
from cryptinfer.model import VertexModel
from cryptinfer.patterns import radial_pattern, single_cell_contrast
from cryptinfer.solver import Objective, RelaxOptions, relax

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
    vm, p, r = spheres[4]
    obj = Objective(vm.energy, p, vm.free_dofs(), r.x)
    _, g = obj.f_and_grad(vm.free_dofs().gather(r.x))
    assert float(g.abs().max()) <= r.gtol_abs
    assert r.step_max <= r.xtol_abs
    assert set(r.breakdown) == {"surface_tension", "volume"}  # no regulariser in the result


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


def test_hard_young_angle_is_reported_honestly():
    """gamma_b / gamma = 0.9 (contact angle 154 deg): converges, or reports the collapse."""
    mono = single_cell(n=4)
    vm = VertexModel(mono)
    g = vm.uniform_gamma(1.0)
    g[torch.as_tensor(mono.face_kind == BASAL), 0] = 0.9
    r = relax(vm, vm.params(g, kappa=KAPPA), vm.rigid_substrate_dofs(fix_boundary=False),
              options=RelaxOptions(max_outer=80))
    _never_false_converged(r, mono)
    if not r.success:
        assert "collapsed" in r.message and r.quality["collapsed_cells"] == [0]


def _crypt_gamma(mono, dtype):
    return radial_pattern(mono, apical=lambda r: 1 + 9 * np.exp(-r**2 / (2 * 1.5**2)), basal=1.0, lateral=0.1, dtype=dtype)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-8), (torch.float32, 1e-4)], ids=["f64", "f32"])
def test_monolayer_crypt_pattern_is_stable(dtype, tol):
    """37 cells, apical peak 10x baseline, lateral 0.1 baseline. The apical tension jump
    between neighbouring rings exceeds the summed lateral tension (Neumann triangle
    inequality), so the central apical faces constrict to a point: the run must end with a
    collapse report naming central cells -- never NaN, never a false "converged"."""
    mono = hex_monolayer(3, n=2)
    vm = VertexModel(mono, dtype=dtype)
    r = relax(vm, vm.params(_crypt_gamma(mono, dtype), kappa=KAPPA), vm.rigid_substrate_dofs(),
              options=RelaxOptions(gtol=tol, xtol=tol, max_outer=40))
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
