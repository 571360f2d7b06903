"""gamma_max inference on a rigid substrate: the scaling that makes the fit linear, the exact
inverse problem, the statistics of the three uncertainty estimates on the synthetic dataset,
the observation operator, and the ``cryptinfer fit`` command's outputs and bad input."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cryptinfer.cli import main as cli_main
from cryptinfer.inference import (TractionDataset, bin_edges, fit_gamma_max_linear, observe_normal_traction,
                                  read_traction_dataset, unit_profile)
from cryptinfer.inference.synthetic import draw_gammas, synthetic_tractions
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

ROOT = Path(__file__).resolve().parents[1]
# 61 cells, patch radius 24 um; exact-recovery checks need equilibria far tighter than any preset
SMALL = {"tissue.rings": 4, "tissue.refinement": 1, "substrate.rim": "rollers", "solver.traction_tol_kPa": 1e-8,
         "solver.xtol": 1e-8}
R_SMALL = np.arange(1.0, 13.0 + 1e-9, 2.0)


@pytest.fixture(scope="module")
def pair():
    """The small crypt relaxed at gamma_max = 1 and 4.6 mN/m."""
    return [simulate(default_scene().updated({**SMALL, "tension.gamma_max_mN_per_m": g})) for g in (1.0, 4.6)]


def test_shape_independent_of_gamma_max_and_tractions_proportional(pair):
    """Every tension and the volume stiffness scale with gamma_max, so W(x; 4.6) = 4.6 W(x; 1)
    at any x, to round-off: the equilibria coincide and the reactions scale by 4.6. Two relaxes
    end at the same shape to the stopping tolerance (xtol 1e-8 of the cell width)."""
    a, b = pair
    assert a.result.success and b.result.success
    x = a.result.x + 0.1 * torch.rand(a.result.x.shape, dtype=a.result.x.dtype,
                                          generator=torch.Generator().manual_seed(0))
    xx = x.detach().clone().requires_grad_(True)
    ea, eb = (s.model.energy(xx, s.result.params) for s in (a, b))
    ea_, eb_ = float(ea.detach()), float(eb.detach())
    (ga,), (gb,) = torch.autograd.grad(ea, xx), torch.autograd.grad(eb, xx)
    assert abs(eb_ / (4.6 * ea_) - 1) < 1e-12
    assert float((gb - 4.6 * ga).abs().max()) <= 1e-12 * float(gb.abs().max())
    xa, xb = a.result.x, b.result.x
    assert float((xa - xb).abs().max()) <= 1e-6 * 6.0
    ta, tb = a.traction["traction"], b.traction["traction"]
    assert float((4.6 * ta - tb).abs().max()) <= 1e-5 * float(tb.abs().max())


def test_exact_inverse_problem(pair):
    """Data made by the model at gamma_max = 3.1 are fitted back with the model at 4.6 (50% off)."""
    a, b = pair
    m = unit_profile(b, R_SMALL, 6.0).numpy()
    T = 3.1 * unit_profile(a, R_SMALL, 6.0).numpy()
    data = TractionDataset(R_SMALL, np.stack([T, T]), None, ["a", "b"], ["<mem>", "<mem>"])
    fit = fit_gamma_max_linear(m, data)
    assert abs(fit.pooled / 3.1 - 1) < 1e-6 and np.allclose(fit.per_crypt, 3.1, rtol=1e-6)
    assert fit.sd < 1e-6 and fit.se_gauss_newton < 1e-6 * 3.1


def test_observation_is_a_bin_mean_of_the_filtered_field(pair):
    """A spatially constant traction observes as that constant in every bin; the observation
    is differentiable in the equilibrium positions."""
    sim = pair[0]
    mono, x = sim.mono, sim.result.x
    tr = sim.traction
    grad = torch.zeros(mono.n_nodes, 3, dtype=x.dtype)
    grad[tr["nodes"], 2] = 0.25 * tr["area"]   # dW/dz > 0: 0.25 kPa pushing into the substrate everywhere
    obs = observe_normal_traction(grad, x, mono, R_SMALL, 4.0, on_support=mono.boundary)
    assert torch.allclose(obs, torch.full_like(obs, 0.25), rtol=1e-12)
    xx = x.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(sim.model.energy(xx, sim.result.params), xx, create_graph=True)
    o = observe_normal_traction(g, xx, mono, R_SMALL, 6.0, on_support=mono.boundary)
    (d,) = torch.autograd.grad(o[0], xx)
    assert torch.isfinite(d).all() and float(d.abs().max()) > 0
    assert np.allclose(bin_edges([1.0, 3.0, 7.0]), [0.0, 2.0, 5.0, 9.0])
    with pytest.raises(ValueError, match="beyond the modelled patch"):
        observe_normal_traction(grad, x, mono, np.arange(2.0, 40.0, 4.0), 4.0)


def _synthetic():
    data = read_traction_dataset(ROOT / "data" / "tractions" / "synthetic_normal_tractions.csv")
    units = read_traction_dataset(ROOT / "data" / "tractions" / "unit_profiles.csv")
    truth = json.loads((ROOT / "data" / "tractions" / "truth.json").read_text())
    return data, units, truth


def test_synthetic_dataset_pooled_estimate_within_two_standard_errors():
    data, units, truth = _synthetic()
    assert data.n_crypts == 20 and np.allclose(data.r, truth["observation"]["r_um"])
    assert np.allclose(data.sd, truth["noise"]["amplitude_Pa"] * 1e-3)
    m = units.T.mean(0)                                  # the ensemble's mean model
    fit = fit_gamma_max_linear(m, data, bootstrap=2000, seed=1)
    g = np.array(list(truth["gamma_max_mN_per_m"].values()))
    assert abs(fit.pooled - g.mean()) < 2 * fit.se, (fit.pooled, g.mean(), fit.se)
    assert abs(fit.sd - g.std(ddof=1)) < 0.35 * g.std(ddof=1)
    b = fit.bootstrap
    assert b["low"] < fit.pooled < b["high"] and b["n"] == 2000
    # bins are treated as independent by the Laplace estimate: it misses the crypt-to-crypt spread
    assert fit.se_gauss_newton < fit.se


def test_bootstrap_interval_coverage_over_repeated_datasets():
    """40 datasets (new gamma_max draws and TFM noise on the 20 tissues): the 95% percentile
    interval covers the population mean in at least 85% of them."""
    _, units, truth = _synthetic()
    m = units.T.mean(0)
    rng = np.random.default_rng(np.random.SeedSequence(7))
    cover = 0
    for _ in range(40):
        g = draw_gammas(20, 4.6, 1.7, rng)
        T = synthetic_tractions(units.T, g, units.r, 0.02, 4.0, rng)
        fit = fit_gamma_max_linear(m, TractionDataset(units.r, T, None, list(range(20)), [""] * 20),
                                   bootstrap=500, seed=int(rng.integers(1 << 31)))
        cover += fit.bootstrap["low"] <= 4.6 <= fit.bootstrap["high"]
    assert cover >= 34, cover


def _write_csv(path, r, cols, units=("um", "Pa"), extra=""):
    lines = []
    if units[0]:
        lines.append(f"# length_unit: {units[0]}")
    if units[1]:
        lines.append(f"# traction_unit: {units[1]}")
    lines.append(",".join(["r"] + list(cols)))
    for k, rr in enumerate(r):
        lines.append(",".join([f"{rr:g}"] + [str(v[k]) for v in cols.values()]))
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    p = d / "small.toml"
    p.write_text("[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n[output]\nvtu = false\npng = false\n"
                 "[solver]\ntraction_tol_kPa = 1e-8\nxtol = 1e-8\n")   # exact recovery: far tighter than a preset
    return p


def test_cli_fit_writes_the_documented_outputs(tmp_path, small_scene, pair, capsys):
    T = 1e3 * 3.1 * unit_profile(pair[0], R_SMALL, 6.0).numpy()        # Pa
    f = _write_csv(tmp_path / "t.csv", R_SMALL, {"T_c1": T, "T_c2": 1.1 * T})
    out = tmp_path / "fit"
    assert cli_main(["fit", str(f), "--scene", str(small_scene), "--out", str(out), "--bootstrap", "200"]) == 0
    j = json.loads((out / "fit.json").read_text())
    for k in ("gamma_max_mN_per_m", "gamma_max_sd_mN_per_m", "gamma_max_se_mN_per_m", "bootstrap", "per_crypt",
              "parameters", "scene", "units", "versions"):
        assert k in j
    assert [c["name"] for c in j["per_crypt"]] == ["t.csv:c1", "t.csv:c2"]
    assert abs(j["per_crypt"][0]["gamma_max_mN_per_m"] / 3.1 - 1) < 1e-6
    assert abs(j["per_crypt"][1]["gamma_max_mN_per_m"] / 3.41 - 1) < 1e-6
    assert set(j["bootstrap"]) >= {"low", "high", "level", "n"}
    import h5py
    with h5py.File(out / "fit.h5") as h:
        assert h["data/T"].shape == (2, R_SMALL.size) and h["data/T"].attrs["units"] == "kPa"
        assert h["equilibrium/final_positions"].shape[1] == 3 and len(h["optimiser/energy"]) > 0
    assert (out / "fit.png").stat().st_size > 0
    modes = {(out / f).stat().st_mode & 0o777 for f in ("fit.json", "fit.h5", "fit.png")}
    assert len(modes) == 1 and modes.pop() & 0o044, "results must share one mode, readable by the group" 
    assert "relax outer" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["nan", "no_units", "beyond", "pixels", "zero", "out_is_file", "bad_fit"])
def test_cli_fit_bad_input_exit_2_nothing_written(tmp_path, small_scene, case, capsys):
    r = R_SMALL
    T = np.linspace(100.0, -10.0, r.size)
    cols, units, args = {"T_c1": T, "T_c2": T}, ("um", "Pa"), []
    if case == "nan":
        cols["T_c2"] = np.where(np.arange(r.size) == 2, np.nan, T)
    elif case == "no_units":
        units = ("um", None)
    elif case == "beyond":
        r = np.arange(2.0, 40.0, 4.0)
        cols = {"T_c1": np.ones(r.size)}
    elif case == "pixels":
        units = ("px", "Pa")
    elif case == "zero":
        cols["T_c2"] = np.zeros(r.size)
    elif case == "bad_fit":
        args = ["--fit", "gamma_max,E"]
    f = _write_csv(tmp_path / "t.csv", r, cols, units)
    out = tmp_path / "fit"
    if case == "out_is_file":
        out.write_text("x")
    assert cli_main(["fit", str(f), "--scene", str(small_scene), "--out", str(out)] + args) == 2
    err = capsys.readouterr().err
    assert "error" in err and (case in ("out_is_file", "bad_fit") or "t.csv" in err), err
    expect = {"nan": "T_c2", "no_units": "traction_unit", "beyond": "column 'r'", "pixels": "length_unit",
              "zero": "T_c2", "out_is_file": "not a directory", "bad_fit": "E"}[case]
    assert expect in err, err
    assert (out.is_file() and case == "out_is_file") or not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["t.csv"] + (["fit"] if case == "out_is_file" else []))


def test_normal_traction_map_is_averaged_around_the_axis(tmp_path):
    """A 2D map ``x y tz`` (pixels, Pa) of an axisymmetric field t(rho) = 100 exp(-rho^2 / 200) Pa,
    centred off the pixel grid's middle, reads back as its radial profile in um and kPa; the
    same reader's MSM command refuses it (MSM needs the in-plane traction)."""
    from cryptinfer.inference import read_traction_dataset
    ps, c = 0.5, (61.0, 57.0)                                   # um per pixel, centre in pixels
    ix, iy = np.meshgrid(np.arange(121), np.arange(121))
    rho = ps * np.hypot(ix - c[0], iy - c[1])
    tz = 100.0 * np.exp(-rho**2 / 200.0)
    f = tmp_path / "map.txt"
    f.write_text("# length_unit: um\n# traction_unit: Pa\nx y tz\n"
                 + "".join(f"{a} {b} {v:.17g}\n" for a, b, v in zip(ix.ravel(), iy.ravel(), tz.ravel())))
    d = read_traction_dataset([f], pixel_size=ps, center=c, bin_width=2.0, r_max=20.0)
    assert d.T.shape == (1, 11) and np.allclose(d.r, np.arange(0, 21, 2.0))
    a, b = d.r[1:] - 1.0, d.r[1:] + 1.0                          # each ring's exact area mean
    exact = 0.1 * 100.0 * (np.exp(-a**2 / 200.0) - np.exp(-b**2 / 200.0)) / ((b**2 - a**2) / 2)
    assert np.abs(d.T[0, 1:] - exact).max() < 5e-3 * 0.1                # pixel-lattice sampling of each ring
    assert abs(d.T[0, 0] - 0.1) < 2e-3 * 0.1                       # the axis disc (radius 1 um)
    assert cli_main(["msm", str(f), "--out", str(tmp_path / "m.h5"), "--pixel-size", "0.5"]) == 2
    assert not (tmp_path / "m.h5").exists()


def test_cli_fit_with_an_ensemble_combines_the_data_and_the_pattern_spread(tmp_path, pair, capsys):
    """``--ensemble N``: each member (the scene's [ensemble] perturbations) is fitted; the
    estimate is their mean and SE_total^2 = mean SE_j^2 + var_j g_j (docs/inference.md)."""
    scene = tmp_path / "ens.toml"
    scene.write_text("[tissue]\nrings = 4\nrefinement = 1\ncell_height_um = 12.0\n[tension]\nlateral = 0.15\n"
                     "[substrate]\nrim = 'rollers'\n[output]\nvtu = false\npng = false\n"
                     "[ensemble]\nseed = 1\nsd = { apical_peak = 0.1 }\n")
    T = 1e3 * 3.1 * unit_profile(pair[0], R_SMALL, 6.0).numpy()        # Pa, made by the unperturbed model
    f = _write_csv(tmp_path / "t.csv", R_SMALL, {"T_c1": T, "T_c2": 1.1 * T, "T_c3": 0.95 * T})
    out = tmp_path / "fit"
    assert cli_main(["fit", str(f), "--scene", str(scene), "--out", str(out), "--bootstrap", "0",
                     "--ensemble", "3", "--no-png"]) == 0
    e = json.loads((out / "fit.json").read_text())["ensemble"]
    g = np.array([m["gamma_max_mN_per_m"] for m in e["members"]])
    s = np.array([m["se_mN_per_m"] for m in e["members"]])
    assert e["n_converged"] == 3 and np.ptp(g) > 0
    assert e["gamma_max_mN_per_m"] == pytest.approx(g.mean(), rel=1e-12)
    assert e["se_total_mN_per_m"] ** 2 == pytest.approx(np.mean(s**2) + g.var(ddof=1), rel=1e-9)
    assert e["interval"]["low"] < e["gamma_max_mN_per_m"] < e["interval"]["high"]
    assert "ensemble of 3 crypts" in capsys.readouterr().out
    plain = tmp_path / "plain.toml"
    plain.write_text("[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n")
    assert cli_main(["fit", str(f), "--scene", str(plain), "--out", str(tmp_path / "x"), "--ensemble", "3"]) == 2
    assert "declares no perturbation" in capsys.readouterr().err


def test_a_nonlinear_fit_refuses_float32_before_any_relax():
    from cryptinfer.inference.forward import ForwardModel, require_float64
    sc = default_scene().updated({"solver.dtype": "float32", "solver.traction_tol_kPa": 0.5})
    with pytest.raises(ValueError, match=r"\[solver\] dtype = 'float32'.*'float64'"):
        require_float64(sc)
    with pytest.raises(ValueError, match="float64"):
        ForwardModel(sc, [2.0, 6.0], 6.0)
    require_float64(default_scene())   # float64: no complaint
