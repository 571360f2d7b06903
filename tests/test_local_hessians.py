"""Closed-form triangle Hessians (cryptinfer.energy.local_hessians) against autograd.

Each formula is checked against ``torch.func.hessian`` of the local energy it claims to
differentiate, on random (including nearly flat and strongly sheared) triangles; then the
element blocks of a whole vertex energy with the closed forms against the same blocks by
autograd (the closed forms stripped), which is the path every other term still takes.
"""
import dataclasses

import pytest
import torch

from cryptinfer.energy.local_hessians import area_hessian, cross_matrix, membrane_hessian, tetvol_hessian
from cryptinfer.energy.terms import _area_local, _membrane_local, _tetvol_local, membrane_reference
from cryptinfer.solver.precond import element_blocks

from test_solver_parts import _vertex_setup

D = torch.float64


def _triangles(E=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    xe = torch.randn(E, 3, 3, generator=g, dtype=D)
    xe[:5, 2] = 0.5 * (xe[:5, 0] + xe[:5, 1]) + 1e-3 * torch.randn(5, 3, generator=g, dtype=D)  # nearly flat
    xe[5:10, 1] = xe[5:10, 0] + 20.0 * (xe[5:10, 1] - xe[5:10, 0])                               # long edge
    return xe, g


def _autograd(fn, xe, *args):
    return torch.func.vmap(torch.func.hessian(fn))(xe, *args).reshape(len(xe), 9, 9)


def _close(H, R):
    scale = R.abs().amax(dim=(1, 2), keepdim=True)
    return float(((H - R).abs() / scale).max())


def test_cross_matrix_is_the_cross_product():
    g = torch.Generator().manual_seed(3)
    v, w = torch.randn(2, 7, 3, generator=g, dtype=D)
    assert torch.allclose(cross_matrix(v) @ w[..., None], torch.linalg.cross(v, w, dim=-1)[..., None], atol=1e-14)


def test_area_hessian():
    xe, g = _triangles()
    G = 0.5 + torch.rand(len(xe), generator=g, dtype=D)
    assert _close(area_hessian(xe, G), _autograd(_area_local, xe, G)) < 1e-11


def test_tetvol_hessian():
    xe, g = _triangles(seed=1)
    W = torch.randn(len(xe), generator=g, dtype=D)
    Wo = torch.randn(len(xe), 3, generator=g, dtype=D)
    assert _close(tetvol_hessian(xe, W, Wo), _autograd(_tetvol_local, xe, W, Wo)) < 1e-12


@pytest.mark.parametrize("strain", [0.0, 0.05, 0.5])
def test_membrane_hessian(strain):
    # at the reference (strain 0) and away from it; reference triangles near the current ones
    xe, g = _triangles(seed=2)
    X = xe + strain * torch.randn(xe.shape, generator=g, dtype=D)
    H, detG, A_ref, _ = membrane_reference(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    mu = 0.1 + torch.rand(len(xe), generator=g, dtype=D)
    lam = 0.1 + torch.rand(len(xe), generator=g, dtype=D)
    args = (H, detG, A_ref, mu, lam)
    assert _close(membrane_hessian(xe, *args), _autograd(_membrane_local, xe, *args)) < 1e-10


def test_closed_forms_equal_autograd_blocks_on_a_vertex_energy():
    energy, x, params = _vertex_setup(seed=4)

    class Stripped:  # the same elements without closed forms: element_blocks uses autograd
        def elements(self, x, params):
            return [dataclasses.replace(e, hessian=None) for e in energy.elements(x, params)]

    assert any(e.hessian is not None for e in energy.elements(x, params))
    fast, slow = element_blocks(energy, x, params), element_blocks(Stripped(), x, params)
    assert len(fast) == len(slow) == 2          # triangles (three terms summed) and junction edges
    for b1, b2 in zip(fast, slow):
        assert torch.equal(b1[0], b2[0]) and b1.translation_invariant == b2.translation_invariant
        assert float((b1[1] - b2[1]).abs().max()) <= 1e-11 * float(b2[1].abs().max())


def test_closed_form_float32_matches_float64():
    xe, g = _triangles(seed=5)
    G = 0.5 + torch.rand(len(xe), generator=g, dtype=D)
    H64 = area_hessian(xe, G)
    H32 = area_hessian(xe.float(), G.float())
    assert H32.dtype == torch.float32
    assert _close(H32.double(), H64) < 1e-3


def _gn_reference(xe, G, args):
    """Independent Gauss-Newton blocks from autograd pieces: ``G/(2s) J^T (I - n n^T) J`` for
    the area (``J = dc/dx`` of ``c = a x b``) and ``A_ref (mu/2 d2 trC + lam dL dL^T)`` for the
    membrane (trC quadratic, so its Hessian is exact)."""
    H, detG, A_ref, mu, lam = args

    def cvec(x):
        return torch.linalg.cross(x[1] - x[0], x[2] - x[0], dim=-1)

    def trC(x, h):
        a, b = x[1] - x[0], x[2] - x[0]
        return h[0] * (a @ a) + h[1] * (a @ b) + h[2] * (b @ b)

    def logratio(x, dg):
        return torch.log(torch.linalg.vector_norm(cvec(x))) - 0.5 * torch.log(dg)

    out_a, out_m = [], []
    for i in range(len(xe)):
        J = torch.autograd.functional.jacobian(cvec, xe[i]).reshape(3, 9)
        c = cvec(xe[i])
        s = torch.linalg.vector_norm(c)
        P = torch.eye(3, dtype=D) - torch.outer(c, c) / s**2
        out_a.append(G[i].clamp_min(0) / (2 * s) * J.T @ P @ J)
        d2t = torch.autograd.functional.hessian(lambda x: trC(x, H[i]), xe[i]).reshape(9, 9)
        dL = torch.autograd.functional.jacobian(lambda x: logratio(x, detG[i]), xe[i]).reshape(9)
        out_m.append(A_ref[i] * (mu[i] / 2 * d2t + lam[i] * torch.outer(dL, dL)))
    return torch.stack(out_a), torch.stack(out_m)


def test_gauss_newton_blocks_are_psd_and_match_an_independent_construction():
    from cryptinfer.energy.local_hessians import summed_hessian
    xe, g = _triangles(E=24, seed=6)
    G = torch.rand(len(xe), generator=g, dtype=D) - 0.2            # some negative: clamped
    X = xe + 0.1 * torch.randn(xe.shape, generator=g, dtype=D)
    Hm, detG, A_ref, _ = membrane_reference(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0])
    mu = 0.1 + torch.rand(len(xe), generator=g, dtype=D)
    lam = 0.1 + torch.rand(len(xe), generator=g, dtype=D)
    margs = (Hm, detG, A_ref, mu, lam)
    W = torch.randn(len(xe), generator=g, dtype=D)
    Wo = torch.randn(len(xe), 3, generator=g, dtype=D)
    ref_a, ref_m = _gn_reference(xe, G, margs)
    gn_a = summed_hessian([area_hessian], [1], gauss_newton=True)(xe, G)
    gn_m = summed_hessian([membrane_hessian], [5], gauss_newton=True)(xe, *margs)
    assert _close(gn_a[G > 0], ref_a[G > 0]) < 1e-11
    assert float(gn_a[G <= 0].abs().max()) == 0.0
    assert _close(gn_m, ref_m) < 1e-10
    total = summed_hessian([area_hessian, tetvol_hessian, membrane_hessian], [1, 2, 5], gauss_newton=True)
    H = total(xe, G, W, Wo, *margs)
    assert _close(H, gn_a + gn_m) < 1e-13                             # the volume term drops out
    w = torch.linalg.eigvalsh(H)
    assert float((w.min(-1).values / w.max(-1).values.clamp_min(1e-300)).min()) > -1e-12   # PSD
    # the exact blocks are indefinite on the same triangles: the projection has work to do
    E = summed_hessian([area_hessian, tetvol_hessian, membrane_hessian], [1, 2, 5])(xe, G, W, Wo, *margs)
    assert float(torch.linalg.eigvalsh(E).min()) < -1e-3


def test_gauss_newton_element_blocks_are_flagged_psd():
    energy, x, params = _vertex_setup(seed=7)
    exact = element_blocks(energy, x, params)
    gn = element_blocks(energy, x, params, gauss_newton=True)
    assert [b.psd for b in exact] == [False, False]
    assert [b.psd for b in gn] == [True, False]        # triangles: closed Gauss-Newton form; edges: autograd
    assert torch.equal(gn[1][1], exact[1][1]) and torch.equal(gn[0][0], exact[0][0])
    assert not torch.allclose(gn[0][1], exact[0][1])


def _tetrahedra(E=40, seed=0):
    """Reference tetrahedra around the unit corner tet (positive volume), five flattened to
    about 1e-2 of their height, and current corners displaced by 5% of a size (5e-5 on the
    flat ones), none inverted."""
    g = torch.Generator().manual_seed(seed)
    Xe = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=D).expand(E, 4, 3).clone()
    Xe += 0.1 * torch.randn(E, 4, 3, generator=g, dtype=D)
    Xe[:5, 3, 2] = Xe[:5, :3, 2].mean(1) + 1e-2          # nearly flat
    Dm = torch.stack([Xe[:, k] - Xe[:, 0] for k in (1, 2, 3)], dim=-1)
    neg = torch.linalg.det(Dm) < 0
    Xe[neg, 1], Xe[neg, 2] = Xe[neg, 2].clone(), Xe[neg, 1].clone()
    Dm = torch.stack([Xe[:, k] - Xe[:, 0] for k in (1, 2, 3)], dim=-1)
    size = torch.ones(E, 1, 1, dtype=D)
    size[:5] = 1e-3                                          # the flat ones move less
    xe = Xe + 0.05 * size * torch.randn(E, 4, 3, generator=g, dtype=D)
    cur = torch.stack([xe[:, k] - xe[:, 0] for k in (1, 2, 3)], dim=-1)
    assert bool((torch.linalg.det(cur) > 0).all())           # no inverted current tetrahedron
    return xe, Xe, torch.linalg.inv(Dm), torch.linalg.det(Dm) / 6.0, g


def _autograd12(fn, xe, *args):
    return torch.func.vmap(torch.func.hessian(fn))(xe, *args).reshape(len(xe), 12, 12)


def test_tetrahedron_hessians_equal_autograd():
    """The gel's closed forms (shear part, whole neo-Hookean, weighted current volume, and the
    nodal formulation's shear-plus-volume element) against autograd, including nearly flat
    tetrahedra."""
    from cryptinfer.gel.energy import _nh_dev_local, _nh_dev_wvol_local, _nh_full_local, _wvol_local
    from cryptinfer.gel.tet_hessians import (nh_full_hessian, nh_shear_hessian, nh_shear_wvol_hessian,
                                             weighted_volume_hessian)
    xe, Xe, Dinv, V, g = _tetrahedra()
    mu = 1.0 + torch.rand(len(xe), generator=g, dtype=D)
    lam = 10.0 * mu
    w = torch.randn(len(xe), generator=g, dtype=D)
    assert _close(nh_shear_hessian(xe, Xe, Dinv, V, mu), _autograd12(_nh_dev_local, xe, Xe, Dinv, V, mu)) < 1e-11
    assert _close(nh_full_hessian(xe, Xe, Dinv, V, lam, mu), _autograd12(_nh_full_local, xe, Xe, Dinv, V, lam, mu)) < 1e-11
    assert _close(weighted_volume_hessian(xe, w), _autograd12(_wvol_local, xe, w)) < 1e-11
    both = nh_shear_wvol_hessian(xe, Xe, Dinv, V, mu, w)
    assert _close(both, _autograd12(_nh_dev_wvol_local, xe, Xe, Dinv, V, mu, w)) < 1e-11
    assert _close(both, nh_shear_hessian(xe, Xe, Dinv, V, mu) + weighted_volume_hessian(xe, w)) < 1e-11


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_gel_element_blocks_use_the_closed_forms(volumetric):
    """NeoHookean's elements carry the closed forms, and the preconditioner's blocks from them
    equal the autograd blocks of the same elements."""
    from cryptinfer.energy import Energy
    from cryptinfer.gel.energy import NeoHookean
    from cryptinfer.solver.precond import element_blocks
    xe, Xe, Dinv, V, g = _tetrahedra(E=12, seed=1)
    tets = torch.arange(48).reshape(12, 4)
    term = NeoHookean(tets.numpy(), Xe.reshape(48, 3).numpy(), volumetric=volumetric, dtype=D)
    params = {"gel_lam": torch.tensor(8.0, dtype=D), "gel_mu": torch.tensor(1.5, dtype=D)}
    x = xe.reshape(48, 3)
    els = term.elements(x, params)
    assert all(e.hessian is not None for e in els)
    closed = element_blocks(Energy([term]), x, params)

    class Autograd(NeoHookean):
        def elements(self, x, params):
            return [dataclasses.replace(el, hessian=None) for el in super().elements(x, params)]
    ref = Autograd(tets.numpy(), Xe.reshape(48, 3).numpy(), volumetric=volumetric, dtype=D)
    auto = element_blocks(Energy([ref]), x, params)
    assert len(closed) == len(auto) == 1
    assert _close(closed[0][1], auto[0][1]) < 1e-11
