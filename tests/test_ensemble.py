"""Ensembles: reproducible members, the same results serially and on a process pool, failures
reported without stopping the others, resume without recomputing."""
import json

import numpy as np
import pytest

from cryptinfer.ensemble import EnsembleSpec, members, run_ensemble
from cryptinfer.scene import default_scene

SMALL = {"tissue.rings": 3, "tissue.refinement": 1, "tension.lateral": 0.15, "tissue.cell_height_um": 12.0, "substrate.rim": "rollers",
         "output.vtu": False, "output.png": False}
SPEC = EnsembleSpec(n=4, seed=7, sd={"basal_peak": 0.05, "apical_peak": 0.05})


def test_same_root_seed_same_members():
    sc = default_scene().updated(SMALL)
    a, b = members(sc, SPEC), members(sc, SPEC)
    assert [m["overrides"] for m in a] == [m["overrides"] for m in b]
    assert len({m["overrides"]["tension.basal_peak"] for m in a}) == 4
    c = members(sc, EnsembleSpec(n=4, seed=8, sd=SPEC.sd))
    assert [m["overrides"] for m in c] != [m["overrides"] for m in a]
    with pytest.raises(ValueError, match="cannot jitter"):
        EnsembleSpec(n=2, sd={"gamma_max": 0.1})


def test_serial_and_pool_agree_failures_are_reported_and_runs_resume(tmp_path):
    sc = default_scene().updated(SMALL)
    serial = run_ensemble(sc, SPEC, tmp_path / "serial")
    pool = run_ensemble(sc, SPEC, tmp_path / "pool", workers=2)
    for a, b in zip(serial["members"], pool["members"]):
        assert a["ok"] and b["ok"] and a["overrides"] == b["overrides"]
        assert abs(a["peak_push_kPa"] - b["peak_push_kPa"]) <= 1e-9 * abs(a["peak_push_kPa"])
    assert serial["observables"]["peak_push_kPa"]["n"] == 4
    lines = []
    again = run_ensemble(sc, SPEC, tmp_path / "serial", progress=lines.append)
    assert "resuming: 4 of 4" in lines[0] and len(lines) == 1 and again["n_converged"] == 4
    lines = []   # the same overrides on another scene: nothing is reused
    run_ensemble(sc.updated({"tension.gamma_max_mN_per_m": 2.0}), EnsembleSpec(n=1, seed=7, sd=SPEC.sd),
                 tmp_path / "serial", progress=lines.append)
    assert not any("resuming" in line for line in lines) and len(lines) == 1
    # members made to fail: a basal peak jittered far beyond the Neumann inequality collapses;
    # the failure is reported with its seed and message, and the others finish
    bad = EnsembleSpec(n=3, seed=1, sd={"basal_peak": 3.0})
    r = run_ensemble(sc, bad, tmp_path / "bad")
    assert r["n_members"] == 3 and len(r["members"]) == 3
    failed = [m for m in r["members"] if not m["ok"]]
    assert failed and all(m["message"] and "entropy" in m["seed"] for m in failed), r["members"]
    assert json.loads((tmp_path / "bad" / "ensemble.json").read_text())["n_members"] == 3


def test_cli_ensemble(tmp_path, capsys):
    from cryptinfer.cli import main
    s = tmp_path / "s.toml"
    s.write_text("[tissue]\nrings = 3\nrefinement = 1\ncell_height_um = 12.0\n[substrate]\nrim = 'rollers'\n[tension]\nlateral = 0.15\n"
                 "[output]\nvtu = false\npng = false\n")
    assert main(["ensemble", str(s), "--n", "2", "--out", str(tmp_path / "e"), "--sd", "basal_peak=0.02"]) == 0
    out = capsys.readouterr().out
    assert "2 of 2 members converged" in out and (tmp_path / "e" / "member_001" / "crypt.h5").exists()
    assert main(["ensemble", str(s), "--n", "2", "--out", str(tmp_path / "f"), "--sd", "gamma_max=1"]) == 2
