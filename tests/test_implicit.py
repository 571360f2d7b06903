"""Implicit gradients of the equilibrium (adjoint and forward sensitivities) against central
finite differences of full relaxes, on a rigid substrate and on a gel, with the slaved
parametrisation; the nonlinear fits built on them (exact inverse problems, identifiability)."""
import numpy as np
import pytest
import torch

from cryptinfer.inference import TractionDataset
from cryptinfer.inference.forward import ForwardModel
from cryptinfer.inference.implicit import Equilibrium, equilibrium_positions
from cryptinfer.inference.nonlinear import fit_nonlinear
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate
from cryptinfer.solver import RelaxOptions, relax

R = np.arange(1.0, 17.0, 2.0)                       # data radii (um) inside the 4-ring patch
TIGHT = {"solver.gtol": 1e-10, "solver.xtol": 1e-10, "solver.continuation": 0}
SMALL = {"tissue.rings": 4, "tissue.refinement": 1, "tension.lateral": 0.15, "substrate.rim": "rollers", **TIGHT}
GEL = {"substrate.kind": "neo-hookean", "substrate.E_kPa": 1.0, "substrate.layers": 3}


@pytest.fixture(scope="module")
def rigid():
    sim = simulate(default_scene().updated(SMALL))
    assert sim.result.success
    return sim


@pytest.fixture(scope="module")
def gel():
    sim = simulate(default_scene().updated({**SMALL, **GEL}))
    assert sim.result.success
    return sim


def _relax_at(sim, eq, values):
    """A full relax at the perturbed parameters, from the equilibrium (same model and gel)."""
    th = eq.parameters.theta(dict(eq.theta0, **values))
    model = sim.coupled or sim.model
    dofs = model.dofs() if sim.coupled is not None else model.rigid_substrate_dofs(rim=sim.scene.substrate.rim)
    opts = RelaxOptions(gtol=1e-10, xtol=1e-10, gamma_ref=sim.scene.tension.gamma_max_mN_per_m, width=6.0)
    res = relax(model, eq.parameters(th), dofs, x0=sim.result.x, options=opts)
    assert res.success, res.message
    return res.x, th


def _check_against_fd(sim, eq, obs, names, rel=1e-4):
    th = eq.theta(requires_grad=True)
    x = equilibrium_positions(eq, th)
    wts = torch.linspace(1.0, 2.0, obs(x, th).numel(), dtype=x.dtype)
    loss = (obs(x, th) * wts).sum()
    loss.backward()
    J = eq.jacobian(obs, names)
    for j, k in enumerate(names):
        h = 1e-4 * abs(eq.theta0[k])
        (xp, tp), (xm, tm) = _relax_at(sim, eq, {k: eq.theta0[k] + h}), _relax_at(sim, eq, {k: eq.theta0[k] - h})
        fd = ((obs(xp, tp) - obs(xm, tm)) / (2 * h)).detach()
        adj = float(th[k].grad)
        assert abs(adj - float((fd * wts).sum())) <= rel * abs(float((fd * wts).sum())), (k, adj, fd)
        assert float((J[:, j] - fd).abs().max()) <= rel * float(fd.abs().max()), (k, J[:, j], fd)


def test_parameter_map_reproduces_the_scene(rigid, gel):
    for sim in (rigid, gel):
        eq = Equilibrium.from_simulation(sim)
        p = eq.parameters(eq.theta())
        ref = sim.gel_params if sim.coupled is not None else sim.result.params
        for k in ("gamma", "kappa", "V0") + (("gel_lam", "gel_mu") if sim.coupled is not None else ()):
            assert torch.allclose(torch.as_tensor(p[k]), torch.as_tensor(ref[k]), rtol=1e-13, atol=0), k


def test_rigid_gradients_match_finite_differences(rigid):
    """A weighted sum of the filtered normal-traction profile: gamma_max, a pattern parameter
    and the lateral tension, adjoint and forward sensitivities, both within 1e-4 of FD."""
    eq = Equilibrium.from_simulation(rigid)
    mono, tissue = rigid.mono, rigid.model.energy
    from cryptinfer.inference.observe import observe_normal_traction

    def obs(x, th):
        return observe_normal_traction(eq.force(x, th, energy=tissue), x, mono, R, 6.0, on_support=mono.boundary)

    _check_against_fd(rigid, eq, obs, ["gamma_max", "apical_peak", "lateral"])
    assert eq.stats["solves"] == 4   # one adjoint for all parameters, one forward solve per parameter


def test_shape_does_not_depend_on_gamma_max(rigid):
    """Everything scales with gamma_max on a rigid substrate: dx*/dgamma_max = 0."""
    eq = Equilibrium.from_simulation(rigid)
    assert float(eq.sensitivity("gamma_max").abs().max()) <= 1e-8
    assert float(eq.sensitivity("lateral").abs().max()) > 1.0


@pytest.fixture(scope="module")
def gel_margin():
    """A gel with a margin beyond the patch and the elastic rim sliding on it (radial rim DOFs
    on the gel's surface); 4 rings at lateral 0.15 and its stress-free height, 12 um."""
    sim = simulate(default_scene().updated({**SMALL, **GEL, "substrate.rim": "elastic", "substrate.margin_um": 10.0,
                                            "tissue.cell_height_um": 12.0}))
    assert sim.result.success and sim.coupled.rim == "elastic"
    return sim


@pytest.mark.parametrize("case", ["gel", "gel_margin"])
def test_gel_gradients_match_finite_differences(case, request):
    """Indentation and the load under the centre on a 1 kPa gel: gamma_max, E and the lateral
    tension; also on a gel margin with the elastic rim."""
    gel = request.getfixturevalue(case)
    eq = Equilibrium.from_simulation(gel)
    co = gel.coupled
    top = torch.as_tensor(np.array(co.gel.top_nodes))
    X = torch.as_tensor(np.asarray(co.gel.X))
    w = torch.exp(-(torch.linalg.vector_norm(X[top, :2], dim=1) / 8.0) ** 2)

    def obs(x, th):
        uz = x[top, 2] - X[top, 2]
        f = eq.force(x, th, energy=co.gel_term)[top, 2]
        return torch.stack([(uz * w).sum() / w.sum(), (f * w).sum()])

    _check_against_fd(gel, eq, obs, ["gamma_max", "E_kPa", "lateral"])


def test_gel_adjoint_takes_the_relax_preconditioner_and_agrees_with_the_lu(gel, rigid):
    """The adjoint solve uses the relax's own preconditioner (the multigrid on a gel, the LU on
    the rigid substrate); the multigrid and the LU give the same gradient (GMRES to 1e-10)."""
    er = Equilibrium.from_simulation(rigid)
    assert er.precond == "lu" and er._operator()[1].kind == "lu"
    eq = Equilibrium.from_simulation(gel)
    assert eq.precond == "amg" and gel.result.options["newton"]["precond"] == "amg"
    assert eq._operator()[1].kind == "amg"          # the multigrid is what the solves use
    with pytest.raises(ValueError, match="precond"):
        Equilibrium.from_simulation(gel, precond="jacobi")
    from dataclasses import replace

    from scipy.optimize import OptimizeResult
    bare = replace(gel, result=OptimizeResult({**gel.result, "options": {}}))   # as read back from an archive
    assert Equilibrium.from_simulation(bare).precond == "amg"                   # the scene's own
    top = torch.as_tensor(np.array(gel.coupled.gel.top_nodes))
    v = torch.zeros_like(gel.result.x)
    v[top, 2] = 1.0 / len(top)                    # d(mean vertical displacement of the gel's top)
    ga = eq.vjp(v, ["gamma_max", "E_kPa"])
    gl = Equilibrium.from_simulation(gel, precond="lu").vjp(v, ["gamma_max", "E_kPa"])
    for k in ga:
        assert float(ga[k]) != 0.0 and abs(float(ga[k] - gl[k])) <= 1e-7 * abs(float(gl[k])), (k, ga[k], gl[k])


def test_equilibrium_positions_refuses_other_parameters(rigid):
    eq = Equilibrium.from_simulation(rigid)
    th = eq.theta()
    th["lateral"] = th["lateral"] * 1.1
    with pytest.raises(ValueError, match="relax again"):
        equilibrium_positions(eq, th)
    with pytest.raises(ValueError, match="unknown parameter"):
        eq.parameters({"E_kPa": torch.tensor(1.0)})


def _data(fm, values):
    T = fm.profile(values)
    return TractionDataset(R, np.stack([T, T]), None, ["a", "b"], ["<mem>", "<mem>"])


def test_exact_inverse_two_parameters_rigid(rigid):
    fm = ForwardModel(rigid.scene, R, 6.0, sim=rigid)
    truth = {"gamma_max": 3.1, "lateral": 0.18}
    fit = fit_nonlinear(fm, _data(fm, truth), list(truth), start={k: 1.5 * v for k, v in truth.items()},
                        per_crypt=False)
    assert fit.success
    assert np.allclose(fit.pooled, list(truth.values()), rtol=1e-3)
    assert fit.identifiable and fit.condition < 1e3


@pytest.mark.slow
def test_exact_inverse_gamma_max_on_a_gel(gel):
    fm = ForwardModel(gel.scene, R, 6.0, sim=gel)
    fit = fit_nonlinear(fm, _data(fm, {"gamma_max": 3.1}), ["gamma_max"], start={"gamma_max": 4.65}, per_crypt=False)
    assert fit.success and abs(fit.pooled[0] / 3.1 - 1) < 1e-6
    assert len(fm._cache) > 1 and {eq.precond for eq in fm._cache} == {"amg"}   # every equilibrium's solves


@pytest.mark.slow
def test_gamma_max_and_E_on_a_stiff_gel_are_not_identifiable():
    """On a 100 kPa gel the normal traction hardly depends on E: reported, not returned as confident."""
    sc = default_scene().updated({**SMALL, **GEL, "substrate.E_kPa": 100.0})
    fm = ForwardModel(sc, R, 6.0)
    truth = {"gamma_max": 3.1, "E_kPa": 100.0}
    fit = fit_nonlinear(fm, _data(fm, truth), list(truth), start={"gamma_max": 4.0, "E_kPa": 50.0}, per_crypt=False,
                        max_nfev=8)
    assert not fit.identifiable and "not identifiable" in fit.identifiability
    assert fit.condition > 1e3


@pytest.mark.slow
def test_cli_fit_two_parameters_writes_the_documented_outputs(tmp_path, rigid, capsys):
    """``cryptinfer fit --fit gamma_max,lateral`` on two crypts made by the model (lateral 0.15):
    pooled and per-crypt estimates, Gauss-Newton errors, correlation, identifiability."""
    import json

    from cryptinfer.cli import main as cli_main
    fm = ForwardModel(rigid.scene, R, 6.0, sim=rigid)
    T1 = 1e3 * fm.profile({"gamma_max": 3.1})
    T2 = 1e3 * fm.profile({"gamma_max": 3.4})
    f = tmp_path / "t.csv"
    f.write_text("# length_unit: um\n# traction_unit: Pa\nr,T_c1,T_c2\n"
                 + "".join(f"{r:g},{a:.17g},{b:.17g}\n" for r, a, b in zip(R, T1, T2)))
    scene = tmp_path / "s.toml"
    scene.write_text("[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n[tension]\nlateral = 0.15\n[solver]\ncontinuation = 0\n"
                     "[output]\nvtu = false\npng = false\n")
    out = tmp_path / "fit"
    assert cli_main(["fit", str(f), "--scene", str(scene), "--out", str(out), "--fit", "gamma_max,lateral",
                     "--bootstrap", "50"]) == 0
    j = json.loads((out / "fit.json").read_text())
    assert abs(j["per_crypt"][0]["gamma_max_mN_per_m"] / 3.1 - 1) < 1e-3
    assert abs(j["per_crypt"][1]["gamma_max_mN_per_m"] / 3.4 - 1) < 1e-3
    assert abs(j["per_crypt"][1]["lateral"] / 0.15 - 1) < 1e-3
    assert set(j["parameters"]) == {"gamma_max", "lateral"} and j["parameters"]["lateral"]["unit"] == "gamma_max"
    assert j["gamma_max_sd_mN_per_m"] > 0.1 and len(j["correlation"]) == 2 and "identifiable" in j
    assert set(j["bootstrap"]) >= {"low", "high", "level", "n"}
    assert (out / "fit.h5").exists() and (out / "fit.png").exists()
    assert "pooled eval" in capsys.readouterr().out


def test_cli_fit_E_on_a_rigid_scene_is_bad_input(tmp_path, capsys):
    from cryptinfer.cli import main as cli_main
    f = tmp_path / "t.csv"
    f.write_text("# length_unit: um\n# traction_unit: Pa\nr,T_c1\n1,100\n3,50\n5,0\n")
    out = tmp_path / "fit"
    assert cli_main(["fit", str(f), "--out", str(out), "--fit", "gamma_max,E_kPa"]) == 2
    assert "gel scene" in capsys.readouterr().err and not out.exists()


def test_gradients_of_a_subset_are_those_of_the_whole_away_from_the_scene_values(rigid):
    """An equilibrium at other parameters than the scene's (as a fit makes them): the adjoint
    for a subset of names equals the same entries of the full adjoint, and the autograd path
    with a partial theta agrees."""
    fm = ForwardModel(rigid.scene, R, 6.0, sim=rigid)
    eq = fm.equilibrium({"apical_peak": 1.1, "lateral": 0.17})
    v = torch.randn(eq.x.shape, dtype=eq.x.dtype, generator=torch.Generator().manual_seed(3))
    full = eq.vjp(v)
    part = eq.vjp(v, names=["gamma_max", "apical_width"])
    for k in part:
        assert abs(float(part[k]) - float(full[k])) <= 1e-9 * max(1.0, abs(float(full[k]))), k
    assert abs(float(full["gamma_max"])) < 1e-6 * max(abs(float(full["apical_width"])), 1.0)
    th = {"apical_width": torch.tensor(eq.theta0["apical_width"], dtype=torch.float64, requires_grad=True)}
    x = equilibrium_positions(eq, th)
    (x * v).sum().backward()
    assert abs(float(th["apical_width"].grad) - float(full["apical_width"])) <= 1e-9 * abs(float(full["apical_width"]))


def test_parameter_map_with_cell_noise_and_the_elastic_rim():
    """The differentiable map reproduces a member's noisy pattern and the elastic rim's
    margin (the pattern's tensions at the rim), and the rim's tensions follow theta."""
    from cryptinfer.inference.parameters import SceneParameters
    from cryptinfer.scene.pipeline import build
    sc = default_scene().updated({"tissue.rings": 5, "tissue.refinement": 1, "tension.cell_noise_cv": 0.1,
                                  "tension.cell_noise_seed": 3})
    b = build(sc)
    sp = SceneParameters(sc, b.mono, b.model)
    p = sp(sp.theta())
    for k in ("gamma", "rim_shear_modulus", "rim_apical", "rim_basal", "rim_lateral"):
        assert torch.allclose(torch.as_tensor(p[k]), torch.as_tensor(b.params[k]), rtol=1e-12, atol=0), k
    th = sp.theta(requires_grad=True)
    (g,) = torch.autograd.grad(sp(th)["rim_apical"], th["apical_peak"])
    from cryptinfer.scene.profiles import rim_margin
    R = rim_margin(sc, b.mono)["radius"]            # cell widths; the peak's Gaussian tail at the rim
    t = sc.tension
    assert float(g) == pytest.approx(t.gamma_max_mN_per_m * np.exp(-R**2 / (2 * t.apical_width**2)), rel=1e-12)
