"""The crypt on a rigid substrate: tractions, symmetry, balance, volumes, refinement,
effects that are built only when asked for, bad scenes, and the archive."""
import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from cryptinfer.archive import read_archive
from cryptinfer.cli import main as cli_main
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

# 4 rings are too small for the elastic rim with the default pattern (docs/robustness.md)
SMOKE = {"tissue.rings": 4, "tissue.refinement": 1, "substrate.rim": "rollers"}


@pytest.fixture(scope="module")
def crypt():
    return simulate(default_scene().updated(SMOKE))


def test_centre_pushes_axisymmetric_balanced(crypt):
    """(The ring's pull needs the full 6-ring patch: see the refinement test.)"""
    r = crypt.result
    assert r.success, r.message
    prof = crypt.profile
    mean = np.asarray(prof["mean"])
    rc = np.asarray(prof["r_centres"]) / 6.0  # cell widths
    ok = np.isfinite(mean)
    assert mean[ok][0] > 0 and mean[ok][0] == np.nanmax(mean), "the crypt centre must push into the substrate most"
    peak = np.nanmax(np.abs(mean))
    spread = np.asarray(prof["sector_spread"])
    assert np.nanmax(spread[ok & (rc < 3.0)]) < 0.1 * peak, "profile not axisymmetric"
    assert float(crypt.balance["relative"]) < 1e-3
    assert float(r.volume_rel_error.max()) < 1e-3
    assert r.quality["n_flipped"] == 0


@pytest.mark.slow
def test_traction_profile_converges_under_refinement():
    """The default 127-cell crypt at refinements 1, 2, 3 (the pattern needs the full patch:
    on smaller patches the transit-amplifying ring sits against the rim). The centre
    pushes and the transit-amplifying ring (3-5 cell widths; basal ring at 3) pulls at every
    refinement. The rim's reactions are not substrate tractions and carry no weight in the
    profile; with them, the filter smeared a spurious pull over the outer rings."""
    profiles = []
    for n in (1, 2, 3):
        sim = simulate(default_scene().updated({"tissue.refinement": n, "output.profile_bins": 8}))
        assert sim.result.success, sim.result.message
        mean = np.asarray(sim.profile["mean"])
        rc = np.asarray(sim.profile["r_centres"]) / 6.0
        assert mean[0] > 0 and mean[(rc > 3.0) & (rc < 5.0)].min() < 0, (n, mean)
        profiles.append(mean)
    d1 = np.nanmax(np.abs(profiles[1] - profiles[0]))
    d2 = np.nanmax(np.abs(profiles[2] - profiles[1]))
    assert d2 < 0.5 * d1, (d1, d2)


@pytest.mark.slow
def test_continuation_reaches_the_direct_equilibrium():
    """``[solver] continuation = 1`` (relax at n = 1, prolong, finish at n = 2) ends at the same
    equilibrium as a direct relax at n = 2, to well under the profile's refinement change."""
    base = default_scene().updated({"tissue.rings": 4, "tissue.refinement": 2, "output.profile_bins": 8,
                                    "substrate.rim": "rollers"})
    direct = simulate(base)
    c2f = simulate(base.updated({"solver.continuation": 1}))
    assert direct.result.success and c2f.result.success, c2f.result.message
    assert [lv["n"] for lv in c2f.result.levels] == [1, 2]
    a, b = np.asarray(direct.profile["mean"]), np.asarray(c2f.profile["mean"])
    peak = np.nanmax(np.abs(a))
    assert np.nanmax(np.abs(a - b)) < 2e-3 * peak, (a, b)
    ea, eb = sum(direct.result.breakdown.values()), sum(c2f.result.breakdown.values())
    # the slaved layout of junction nodes depends on the path (prolonged chord midpoints against
    # nodes carried from the reference): 1.4e-5 of the energy, a discretisation-level difference
    assert abs(ea - eb) < 5e-5 * abs(ea)


@pytest.mark.slow
def test_continuation_reports_a_collapse_at_a_coarse_level(tmp_path):
    """A pattern without equilibrium collapses already at the coarse level: the run ends with
    the collapse named (not a crash), the positions prolonged to the scene's mesh, and the
    main job writes its outputs and exits 1 (not converged), as without continuation."""
    bad = {"tissue.rings": 3, "tissue.refinement": 2, "tension.lateral": 0.02, "tension.apical_width": 1.0,
           "solver.max_outer": 40, "substrate.rim": "rollers"}
    for levels in (0, 1):
        sim = simulate(default_scene().updated(dict(bad, **{"solver.continuation": levels})))
        r = sim.result
        assert not r.success and "collapsed" in r.message and "cells [0" in r.message, r.message
        assert tuple(r.x.shape) == (sim.mono.n_nodes, 3)
    assert "coarse level n=1 failed" in r.message and tuple(r.x_coarse.shape)[0] < sim.mono.n_nodes
    scene = tmp_path / "bad.toml"
    scene.write_text("[tissue]\nrings = 3\nrefinement = 2\n[substrate]\nrim = 'rollers'\n"
                     "[tension]\nlateral = 0.02\napical_width = 1.0\n[solver]\nmax_outer = 40\ncontinuation = 1\n[output]\nvtu = false\npng = false\n")
    assert cli_main(["run", str(scene), "--out", str(tmp_path / "out")]) == 1
    assert (tmp_path / "out" / "crypt.h5").exists()


def test_only_the_effects_asked_for_are_built(crypt):
    assert list(crypt.result.breakdown) == ["surface_tension", "volume"]
    with pytest.raises(dataclasses.FrozenInstanceError):   # a typed, frozen result
        crypt.result = None
    assert crypt.coupled is None and crypt.model.energy.names == ("surface_tension", "volume")
    on = simulate(default_scene().updated(dict(SMOKE, **{"effects.line_tension": True, "solver.max_outer": 3})))
    assert "line_tension" in on.result.breakdown and on.result.breakdown["line_tension"] > 0


@pytest.mark.parametrize("text,key", [
    ("[tissue]\nwidth = 3\n", "width"),
    ("[tissue]\ncell_width_um = -2\n", "cell_width_um"),
    ("[tissue]\nrings = 'six'\n", "rings"),
    ("[bogus]\nx = 1\n", "bogus"),
])
def test_malformed_scene_fails_with_named_field_and_writes_nothing(tmp_path, text, key):
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    out = tmp_path / "out"
    rc = cli_main(["run", str(scene), "--out", str(out)])
    assert rc == 2 and not out.exists()
    proc = subprocess.run([sys.executable, "-m", "cryptinfer", "run", str(scene), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "bad.toml" in proc.stderr and key in proc.stderr
    assert not out.exists() and not list(tmp_path.glob(".out-*"))


def test_profile_file_with_nan_fails_cleanly(tmp_path):
    csv = tmp_path / "p.csv"
    csv.write_text("radius,apical,basal\n0,1,0.3\n1,nan,0.4\n2,0.5,0.5\n")
    scene = tmp_path / "s.toml"
    scene.write_text('[tension]\nsource = "profile"\nprofile_file = "p.csv"\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "cryptinfer", "run", str(scene), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "p.csv" in proc.stderr and "apical" in proc.stderr
    assert not out.exists()


def test_main_job_end_to_end_and_archive_reads_back(tmp_path):
    scene = tmp_path / "smoke.toml"
    scene.write_text("[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n")
    out = tmp_path / "run"
    rc = cli_main(["run", str(scene), "--out", str(out)])
    assert rc == 0
    a = read_archive(out / "crypt.h5")
    assert a["config"]["tissue"]["rings"] == 4 and a["config"]["tension"]["gamma_max_mN_per_m"] == 4.6
    for key in ("reference_positions", "final_positions", "topology", "cell_volumes", "volume_rel_error",
                "energy_breakdown", "solver_report", "traction", "profile", "versions", "units", "signs"):
        assert key in a, key
    assert a["units"]["traction"] == "kPa" and "positive" in a["signs"]["normal_traction"]
    assert a["final_positions"].shape == a["reference_positions"].shape
    assert a["solver_report"]["success"] is True
    assert (out / "crypt.vtu").exists()
    assert np.isfinite(a["traction"]["traction_filtered"]).all()


def test_experiment_smoke(tmp_path):
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location("crypt_rigid", Path(__file__).parents[1] / "experiments" / "crypt_rigid.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    s = mod.main(tmp_path / "e", smoke=True, overrides={"tissue.rings": 4, "substrate.rim": "rollers"})
    assert s["success"] and s["peak_push_kPa"] > 0 and s["peak_push_kPa"] > s["peak_pull_kPa"]
    assert s["cells"] == 61 and [s["peak_push_kPa"], s["peak_pull_kPa"]] == pytest.approx([0.1119, -0.01997], rel=0.02)
    assert (tmp_path / "e" / "summary.json").exists()


def test_shipped_measured_profile_runs(tmp_path):
    """The synthetic F-actin profile in data/ drives the default crypt to equilibrium."""
    from pathlib import Path
    csv = Path(__file__).parents[1] / "data" / "crypt_profile_default.csv"
    scene = tmp_path / "p.toml"
    scene.write_text(f'[tissue]\nrefinement = 1\n[tension]\nsource = "profile"\nprofile_file = "{csv}"\n')
    out = tmp_path / "out"
    assert cli_main(["run", str(scene), "--out", str(out)]) == 0
    a = read_archive(out / "crypt.h5")
    assert a["config"]["tension"]["source"] == "profile"
    prof = a["profile"]
    assert np.nanmax(prof["mean"]) > 0 > np.nanmin(prof["mean"])
