"""Ensembles: reproducible members, the same results serially and on a process pool, failures
reported without stopping the others, resume without recomputing."""
import json
import re

import numpy as np
import pytest

from cryptinfer.ensemble import EnsembleSpec, members, run_ensemble, sign_change_radius
from cryptinfer.scene import default_scene

SMALL = {"tissue.rings": 3, "tissue.refinement": 1, "tension.lateral": 0.15, "tissue.cell_height_um": 12.0,
         "substrate.rim": "rollers",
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


@pytest.mark.slow
def test_serial_and_pool_agree_failures_are_reported_and_runs_resume(tmp_path):
    sc = default_scene().updated(SMALL)
    serial = run_ensemble(sc, SPEC, tmp_path / "serial")
    pool = run_ensemble(sc, SPEC, tmp_path / "pool", workers=2)
    for a, b in zip(serial["members"], pool["members"]):
        assert a["ok"] and b["ok"] and a["overrides"] == b["overrides"]
        # the same members, solved in other processes: equal far below the stopping tolerance
        # (1e-4 kPa of a 0.1 kPa peak), not bit for bit (round-off steers where a solve stops)
        assert abs(a["peak_push_kPa"] - b["peak_push_kPa"]) <= 1e-6 * abs(a["peak_push_kPa"])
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


def test_cell_noise_sweep_and_common_random_numbers():
    from cryptinfer.scene.profiles import tension_pattern
    from cryptinfer.scene.run import build_monolayer_from_scene
    sc = default_scene().updated(SMALL)
    spec = EnsembleSpec(n=3, seed=2, sd={"apical_peak": 0.05}, cell_cv=0.1,
                        sweep=("tension.basal_baseline", (0.3, 0.35)))
    mem = members(sc, spec)
    assert len(mem) == spec.n_runs == 6 and [m["index"] for m in mem] == list(range(6))
    for i in range(3):   # the same draws at every sweep value, the sweep key set
        a, b = mem[i], mem[3 + i]
        assert {k: v for k, v in a["overrides"].items() if k != "tension.basal_baseline"} == \
               {k: v for k, v in b["overrides"].items() if k != "tension.basal_baseline"}
        assert a["scene"].tension.basal_baseline == 0.3 and b["scene"].tension.basal_baseline == 0.35
    seeds = {m["scene"].tension.cell_noise_seed for m in mem[:3]}
    assert len(seeds) == 3 and all(m["scene"].tension.cell_noise_cv == 0.1 for m in mem)
    # the member's pattern is the smooth one times one factor per cell, of CV about 0.1
    m = mem[0]["scene"]
    mono = build_monolayer_from_scene(m)
    g = tension_pattern(mono, m).numpy()
    g0 = tension_pattern(mono, m.updated({"tension.cell_noise_cv": 0.0})).numpy()
    fc = mono.face_cells
    ratio = np.where(fc >= 0, g / np.where(g0 > 0, g0, 1.0), np.nan)
    per_cell = [ratio[fc == c] for c in range(mono.n_cells)]
    assert all(np.ptp(r) < 1e-12 for r in per_cell)
    f = np.array([r[0] for r in per_cell])
    assert 0.05 < f.std() < 0.15 and abs(f.mean() - 1) < 0.05


def test_scene_ensemble_section_and_its_errors(tmp_path):
    from cryptinfer.scene import SceneError, scene_from_toml_string
    text = ("[ensemble]\nn = 3\nseed = 4\nsd = { basal_peak = 0.05 }\ncell_cv = 0.05\n"
            "sweep_key = 'tension.basal_baseline'\nsweep_values = [0.3, 0.33]\n")
    sc = scene_from_toml_string(text)
    spec = EnsembleSpec.from_scene(sc)
    assert spec == EnsembleSpec(n=3, seed=4, sd={"basal_peak": 0.05}, cell_cv=0.05,
                                sweep=("tension.basal_baseline", (0.3, 0.33)))
    assert EnsembleSpec.from_scene(sc, n=5).n == 5
    from cryptinfer.scene.config import parse_scene
    assert parse_scene(sc.to_dict()) == sc and sc.without_ensemble().ensemble is None
    assert all(m["scene"].ensemble is None for m in members(sc, spec))
    for bad, what in (("[ensemble]\nsd = { gamma_max_mN_per_m = 0.1 }\n", "cannot jitter"),
                      ("[ensemble]\nsd = { basal_peak = -1 }\n", "SD of basal_peak"),
                      ("[ensemble]\nsweep_key = 'tension.nope'\nsweep_values = [1]\n", "sweep_key"),
                      ("[ensemble]\nsweep_key = 'tension.lateral'\n", "go together"),
                      ("[ensemble]\nn = 0\n", "[ensemble] n")):
        with pytest.raises(SceneError, match=re.escape(what)):
            scene_from_toml_string(bad)
    # a sweep value the scene refuses is an error before anything runs
    with pytest.raises(SceneError, match="basal_width"):
        members(default_scene(), EnsembleSpec(n=1, sweep=("tension.basal_width", (-1.0,))))


def test_sign_change_radius():
    r = np.array([0.0, 2.0, 4.0, 6.0])
    assert sign_change_radius(r, np.array([3.0, 1.0, -1.0, -2.0])) == pytest.approx(3.0)
    assert np.isnan(sign_change_radius(r, np.array([1.0, 1.0, 0.5, 0.2])))


@pytest.mark.slow
def test_dask_local_cluster_agrees_with_serial_and_writes_the_summary(tmp_path):
    from distributed import LocalCluster
    sc = default_scene().updated(SMALL)
    spec = EnsembleSpec(n=4, seed=7, sd={"basal_peak": 0.05, "apical_peak": 0.05}, cell_cv=0.05)
    serial = run_ensemble(sc, spec, tmp_path / "serial")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = run_ensemble(sc, spec, tmp_path / "dask", scheduler=cluster.scheduler_address)
    for a, b in zip(serial["members"], dask["members"]):
        assert a["ok"] and b["ok"] and a["overrides"] == b["overrides"]
        # the same members, solved in other processes: equal far below the stopping tolerance
        # (1e-4 kPa of a 0.1 kPa peak), not bit for bit (round-off steers where a solve stops)
        assert abs(a["peak_push_kPa"] - b["peak_push_kPa"]) <= 1e-6 * abs(a["peak_push_kPa"])
    assert dask["scheduler"] == cluster.scheduler_address
    import h5py
    with h5py.File(tmp_path / "serial" / "ensemble.h5", "r") as f:
        assert f["members/peak_push_kPa"].shape == (4,) and f["members/peak_push_kPa"].attrs["units"] == "kPa"
        g = f["groups/000"]
        assert g.attrs["n_converged"] == 4 and g["profile/kPa"].shape[0] == 4
        push = f["members/peak_push_kPa"][()]
        assert g.attrs["peak_push_kPa_mean"] == pytest.approx(push.mean())
    assert (tmp_path / "serial" / "ensemble.png").exists()
    for m in serial["members"]:   # the recorded sign change is that of the member's own profile
        again = sign_change_radius(m["profile_r_um"], m["profile_kPa"])
        assert (np.isnan(again) and np.isnan(m["sign_change_um"])) or again == pytest.approx(m["sign_change_um"])


def test_cli_ensemble_sweep_and_bad_input(tmp_path, capsys):
    from cryptinfer.cli import main
    s = tmp_path / "s.toml"
    s.write_text("[tissue]\nrings = 3\nrefinement = 1\ncell_height_um = 12.0\n[substrate]\nrim = 'rollers'\n"
                 "[tension]\nlateral = 0.15\n[output]\nvtu = false\npng = false\n[ensemble]\nn = 1\nseed = 3\n")
    out = tmp_path / "e"
    assert main(["ensemble", str(s), "--sweep", "tension.basal_peak=0.4,0.5", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tension.basal_peak = 0.4: 1 of 1" in text and "tension.basal_peak = 0.5: 1 of 1" in text
    rec = json.loads((out / "ensemble.json").read_text())
    assert [m["sweep_value"] for m in rec["members"]] == [0.4, 0.5] and len(rec["groups"]) == 2
    assert (out / "ensemble.h5").exists() and (out / "member_001" / "crypt.h5").exists()
    for bad, what in ((["--sweep", "tension.nope=1"], "nope"), (["--sweep", "tension.basal_width=-1"], "basal_width"),
                      (["--cell-cv", "1.5"], "cell_cv"), (["--sweep", "tension.lateral"], "expected")):
        d = tmp_path / ("bad" + str(len(what)))
        assert main(["ensemble", str(s), "--out", str(d), *bad]) == 2
        assert what in capsys.readouterr().err and not d.exists()


def test_sweeps_that_would_be_overridden_and_jitter_without_a_pattern_are_refused(tmp_path):
    from cryptinfer.scene import SceneError
    with pytest.raises(ValueError, match="both jitter and sweep"):
        EnsembleSpec(n=2, sd={"basal_peak": 0.05}, sweep=("tension.basal_peak", (0.45, 0.5)))
    for key in ("tissue.seed", "tension.cell_noise_seed", "solver.threads", "cut.radius_um"):
        with pytest.raises(ValueError, match="cannot sweep"):
            EnsembleSpec(n=2, sweep=(key, (1,)))
    csv = tmp_path / "p.csv"
    csv.write_text("radius,apical,basal\n0,1,0.3\n6,0.3,0.3\n")
    sc = default_scene().updated({"tension.source": "profile", "tension.profile_file": str(csv)})
    with pytest.raises(SceneError, match="parametric"):
        members(sc, EnsembleSpec(n=2, sd={"apical_peak": 0.05}))


def test_a_member_lost_with_its_worker_runs_again(tmp_path):
    sc = default_scene().updated(SMALL)
    spec = EnsembleSpec(n=2, seed=5, sd={"apical_peak": 0.02})
    first = run_ensemble(sc, spec, tmp_path / "e")
    rec = tmp_path / "e" / "member_001" / "member.json"
    lost = dict(json.loads(rec.read_text()), ok=False, message="worker failed: BrokenProcessPool: gone")
    rec.write_text(json.dumps(lost))
    lines = []
    again = run_ensemble(sc, spec, tmp_path / "e", progress=lines.append)
    assert "resuming: 1 of 2" in lines[0] and any("index 1" in ln for ln in lines[1:])
    assert again["n_converged"] == 2
    assert again["members"][1]["peak_push_kPa"] == pytest.approx(first["members"][1]["peak_push_kPa"], rel=1e-9)
