"""The contract every energy term of the package passes, run over a registry of cases.

Each :class:`~cryptinfer.energy.base.EnergyTerm` subclass the package defines (vertex model,
elastic rim, gel, loads) must have a case in ``CASES``: a test fails naming any that has none,
so a new term gets the whole contract by being registered. Per case:

- ``gradcheck`` and ``gradgradcheck`` in float64 at a perturbed configuration, and gradients
  with respect to the parameters the case names (inference differentiates through them);
- invariance of the energy under the motions the case names (rigid motions for intrinsic
  energies; the parameters that move with the body are moved with it);
- on an inverted configuration: ``+inf`` with a finite (never NaN) gradient for a term with a
  barrier, a finite energy for one without;
- the description the preconditioner and the element HVP use: where a term says its element
  blocks and low-rank parts are its whole Hessian, the element HVP equals double backward, the
  element energies sum to the term's energy, and every closed-form element Hessian equals
  autograd's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pytest
import torch

import cryptinfer.energy as _energy
import cryptinfer.energy.rim as _rim
import cryptinfer.gel.energy as _gel
from cryptinfer.energy import Energy, LineTension, MembraneRegulariser, SurfaceTension, Topology, VolumePenalty
from cryptinfer.energy.base import EnergyTerm
from cryptinfer.energy.rim import ElasticRim
from cryptinfer.gel import NeoHookean, extrude_gel, lame, rectangle_triangulation
from cryptinfer.gel.energy import NodalForces
from cryptinfer.mesh import hex_monolayer, single_cell
from cryptinfer.solver.objective import DofMap, Objective

D = torch.float64
_ = (_energy, _rim, _gel)   # every module that defines terms is imported


def _rotation(seed=1):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=D))
    return q * torch.sign(torch.det(q))


RIGID = [(_rotation(), torch.tensor([3.0, -2.0, 5.0], dtype=D))]


@dataclass
class Case:
    term: EnergyTerm
    x: torch.Tensor                      # (N, 3) a perturbed configuration
    params: dict
    param_keys: tuple                    # parameters to gradcheck
    motions: list                        # (R, t): W(x R^T + t) = W(x) (with ``move`` applied to params)
    invert: Callable                     # x -> an inverted configuration
    barrier: bool                        # +inf there (else finite)
    move: Callable = field(default=lambda p, R, t: p)


def _vertex(Term, seed=0):
    mono = single_cell(n=1)
    g = torch.Generator().manual_seed(seed)
    topo = Topology.from_monolayer(mono)
    X = torch.as_tensor(np.array(mono.X), dtype=D)
    x = X + 0.05 * torch.randn(X.shape, generator=g, dtype=D)
    params = {"gamma": 0.5 + torch.rand(mono.n_faces, 2, generator=g, dtype=D), "kappa": torch.tensor(7.0, dtype=D),
              "V0": torch.full((mono.n_cells,), 0.8, dtype=D),
              "vol_multiplier": torch.randn(mono.n_cells, generator=g, dtype=D),
              "line_tension": torch.rand(len(mono.edges), generator=g, dtype=D),
              "X_ref": X + 0.02 * torch.randn(X.shape, generator=g, dtype=D),
              "reg_mu": torch.tensor(0.3, dtype=D), "reg_lam": torch.tensor(0.7, dtype=D)}
    apex = np.asarray(mono.tri)[np.asarray(mono.tri_face) == 0][0]

    def invert(y):   # drag a cell's apical centre across its polygon: its fan triangles flip
        y = y.clone()
        y[apex[0], 0] += 2.0 * mono.width
        return y

    keys = {SurfaceTension: ("gamma",), VolumePenalty: ("kappa", "V0", "vol_multiplier"),
            LineTension: ("line_tension",), MembraneRegulariser: ("reg_mu", "reg_lam", "X_ref")}[Term]
    move = (lambda p, R, t: dict(p, X_ref=p["X_ref"] @ R.T + t)) if Term is MembraneRegulariser else (lambda p, R, t: p)
    return Case(Term(topo), x, params, keys, RIGID, invert, barrier=Term is MembraneRegulariser, move=move)


def _rim_case():
    mono = hex_monolayer(1, width=6.0, height=18.0, n=1)
    g = torch.Generator().manual_seed(0)
    x = torch.as_tensor(np.array(mono.X), dtype=D) + 0.3 * torch.randn(mono.n_nodes, 3, generator=g, dtype=D)
    p = {"rim_shear_modulus": torch.tensor(0.32, dtype=D), "rim_apical": torch.tensor(0.3, dtype=D),
         "rim_basal": torch.tensor(0.3, dtype=D), "rim_lateral": torch.tensor(0.1, dtype=D)}

    def invert(y):   # the rim turned inside out: every rim node through the axis
        y = y.clone()
        y[:, :2] = -y[:, :2] * 0.5
        return y

    # the surroundings are a radial field about the crypt's axis: a lift along it moves nothing
    return Case(ElasticRim(mono), x, p, tuple(p), [(torch.eye(3, dtype=D), torch.tensor([0.0, 0.0, 4.0], dtype=D))],
                invert, barrier=False)


def _gel_case(volumetric):
    Xt, tri = rectangle_triangulation(2, 2, 1.0, 1.0)
    gm = extrude_gel(Xt, tri, 1.0, 2)
    lam, mu = lame(3.0, 0.3)
    X = torch.as_tensor(np.asarray(gm.X))
    x = X + 0.05 * torch.randn(X.shape, generator=torch.Generator().manual_seed(0), dtype=D)
    tet = np.asarray(gm.tets)[0]

    def invert(y):   # reflect a tetrahedron's corner through its opposite face
        y = X.clone()
        y[tet[0]] = X[tet[1:]].mean(0) * 2 - X[tet[0]]
        return y

    return Case(NeoHookean(gm.tets, gm.X, volumetric=volumetric), x,
                {"gel_lam": torch.tensor(lam, dtype=D), "gel_mu": torch.tensor(mu, dtype=D)},
                ("gel_lam", "gel_mu"), RIGID, invert, barrier=True)


def _load_case():
    g = torch.Generator().manual_seed(3)
    X = torch.randn(6, 3, generator=g, dtype=D)
    x = X + 0.1 * torch.randn(6, 3, generator=g, dtype=D)
    # a dead load is not intrinsic: no motion leaves it unchanged, and nothing inverts
    return Case(NodalForces(X), x, {"nodal_forces": torch.randn(6, 3, generator=g, dtype=D)}, ("nodal_forces",),
                [], lambda y: -y, barrier=False)


CASES = {
    "SurfaceTension": lambda: _vertex(SurfaceTension),
    "VolumePenalty": lambda: _vertex(VolumePenalty),
    "LineTension": lambda: _vertex(LineTension),
    "MembraneRegulariser": lambda: _vertex(MembraneRegulariser),
    "ElasticRim": _rim_case,
    "NeoHookean[nodal]": lambda: _gel_case("nodal"),
    "NeoHookean[element]": lambda: _gel_case("element"),
    "NodalForces": _load_case,
}


def _package_terms():
    out, todo = set(), [EnergyTerm]
    while todo:
        for sub in todo.pop().__subclasses__():
            todo.append(sub)
            if sub.__module__.startswith("cryptinfer."):
                out.add(sub.__name__)
    return out


def test_every_term_of_the_package_has_a_case():
    registered = {k.split("[")[0] for k in CASES}
    missing = _package_terms() - registered
    assert not missing, f"energy terms without a contract case (add them to CASES): {sorted(missing)}"


@pytest.fixture(params=sorted(CASES), scope="module")
def case(request):
    return CASES[request.param]()


def test_gradcheck_and_gradgradcheck(case):
    f = lambda y: case.term.energy(y, case.params)
    xr = case.x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (xr,), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradgradcheck(f, (xr,), eps=1e-6, atol=1e-5)


def test_gradients_with_respect_to_parameters(case):
    keys = case.param_keys
    vals = tuple(case.params[k].clone().requires_grad_(True) for k in keys)
    f = lambda *v: case.term.energy(case.x, dict(case.params, **dict(zip(keys, v))))
    assert torch.autograd.gradcheck(f, vals, eps=1e-6, atol=1e-6)


def test_invariance_under_its_motions(case):
    e = float(case.term.energy(case.x, case.params))
    assert math.isfinite(e)
    for R, t in case.motions:
        e2 = float(case.term.energy(case.x @ R.T + t, case.move(case.params, R, t)))
        assert abs(e2 - e) <= 1e-10 * max(1.0, abs(e))


def test_inversion_is_infinite_behind_a_barrier_and_never_nan(case):
    y = case.invert(case.x).requires_grad_(True)
    e = case.term.energy(y, case.params)
    (g,) = torch.autograd.grad(e, y)
    e = float(e.detach())
    if case.barrier:
        assert math.isinf(e) and e > 0
    else:
        assert math.isfinite(e)
    assert not torch.isnan(g).any()


def test_element_description_is_the_exact_hessian(case):
    term, x, p = case.term, case.x, case.params
    if not term.hessian_from_elements:
        pytest.skip(f"{type(term).__name__} does not describe its Hessian by elements")
    els = term.elements(x, p)
    if els and not term.low_rank(x, p):   # the element energies are the whole energy
        total = sum(float(e.fn(x[e.idx], *e.args).sum()) for e in els)
        assert total == pytest.approx(float(term.energy(x, p)), rel=1e-12, abs=1e-12)
    for e in els:   # closed-form element Hessians against autograd
        if e.hessian is None:
            continue
        xe = x[e.idx]
        Hc = e.hessian(xe, *e.args)
        one = lambda y, *a: e.fn(y[None], *(v[None] if torch.is_tensor(v) and v.dim() else v for v in a))[0]
        in_dims = (0,) + tuple(0 if torch.is_tensor(v) and v.dim() else None for v in e.args)
        Ha = torch.func.vmap(torch.func.hessian(one), in_dims=in_dims)(xe, *e.args)
        assert torch.allclose(Hc, Ha.reshape(Hc.shape), atol=1e-10, rtol=1e-10)
    dofs = DofMap.from_masks(len(x))
    v = torch.randn(3 * len(x), generator=torch.Generator().manual_seed(2), dtype=D)
    ob_e = Objective(Energy([term]), p, dofs, x, hvp_mode="element")
    ob_r = Objective(Energy([term]), p, dofs, x, hvp_mode="reverse")
    z = dofs.gather(x)
    ob_e.set_point(z)
    ob_r.set_point(z)
    assert torch.allclose(ob_e.hvp(v), ob_r.hvp(v), rtol=1e-10, atol=1e-12)
