"""Experiment and benchmark scripts run at smoke size, so they never rot: each asserts the
numbers its smoke run gives (stored here with tolerances that cover the solvers' stopping
tolerances, not a change of the physics), besides what must hold at any size."""
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_relax_smoke(tmp_path):
    res = _load("bench_relax").main(smoke=True, out=tmp_path / "b.json")
    assert (tmp_path / "b.json").exists()
    assert {r["mode"] for r in res["hvp"]} == {"element", "reverse", "forward"}
    assert all(r["t_hvp_ms"] > 0 for r in res["hvp"])
    assert {r["method"] for r in res["solvers"]} == {"newton-cg", "trust-krylov", "l-bfgs-b"}
    assert res["machine"]["dtype"] == "torch.float64"
    assert {r["method"].split()[0] for r in res["sphere"]} == {"direct", "c2f"}
    assert all(r["success"] and 0 < r["area_rel_error"] < 0.1 for r in res["sphere"])
    # the sphere's area error against Laplace's law, direct at n = 2 and continued to n = 4
    assert [r["area_rel_error"] for r in res["sphere"]] == pytest.approx([0.01402, 0.003500, 0.003512], rel=0.03)
    # the cap at 120 degrees: the discretisation's energy error falls about 4x from 96 to 384
    # facets, the contact angle within 1 degree of Young's
    d, c = res["caps"]
    assert d["success"] and c["success"] and d["facets"] == 96 and c["facets"] == 384
    assert d["energy_rel_error"] == pytest.approx(0.0121, rel=0.05) and c["energy_rel_error"] == pytest.approx(0.00306, rel=0.05)
    assert abs(c["contact_angle_deg"] - 120) < 1.0


def test_bench_gel_smoke(tmp_path):
    res = _load("bench_gel").main(smoke=True, out=tmp_path / "g.json")
    assert (tmp_path / "g.json").exists()
    assert {r["volumetric"] for r in res["locking"]} == {"element", "nodal"}
    assert all(r["converged"] for r in res["locking"])
    assert [r["precond"] for r in res["scene"]] == ["amg", "lu"]
    assert all(r["success"] and r["gel_tets"] > 0 for r in res["scene"])
    amg, lu = res["scene"]
    # the same indentation to the solver's tolerance (as in tests/test_amg.py): the balanced
    # preset's residual traction 1e-4 kPa over one cell width (6 um) moves a 1 kPa gel by 6e-4 um
    assert abs(amg["indentation_um"] - lu["indentation_um"]) < 1e-4 * 6.0 / 1.0 and lu["time_over_lu"] == 1.0
    assert res["accuracy"][0]["lbfgs_wall_s"] > 0
    # the layer problem's error (standard tets lock at nu = 0.499, the nodal formulation less)
    err = {(r["volumetric"], r["nu"]): r["err"] for r in res["locking"]}
    assert [err["element", 0.3], err["element", 0.499], err["nodal", 0.3], err["nodal", 0.499]] == \
        pytest.approx([0.2241, 0.9548, 0.1826, 0.5856], abs=0.005)
    assert res["accuracy"][0]["err"] == pytest.approx(0.1981, abs=0.005)
    assert res["scene"][0]["indentation_um"] == pytest.approx(0.3929, rel=0.02)


def test_bench_gel_scene_table_alone(tmp_path):
    """Two runs of the row, each in its own process: the same iterates (the counts agree), the
    fastest counting."""
    res = _load("bench_gel").main(smoke=True, out=tmp_path / "s.json", scene_only=True, preconds=("amg",), reps=2)
    assert (tmp_path / "s.json").exists() and "date" in res["machine"]
    assert set(res) == {"machine", "reps", "scene", "per_newton_over_linear"} and res["reps"] == 2
    (row,) = res["scene"]
    assert row["precond"] == "amg" and row["success"] and row["time_over_lu"] is None
    assert len(row["wall_s_runs"]) == 2 and row["wall_s"] == min(row["wall_s_runs"]) and row["same_counts"]
    assert res["per_newton_over_linear"] is None   # one size only


@pytest.mark.slow
def test_crypt_soft_vs_stiff_smoke(tmp_path):
    res = _load("crypt_soft_vs_stiff").main(tmp_path / "svs", smoke=True)
    rows = {r["substrate"]: r for r in res["rows"]}
    assert rows["soft"]["success"] and rows["stiff"]["success"]
    assert rows["soft"]["indentation_um"] > rows["stiff"]["indentation_um"] > 0
    assert [rows["soft"]["indentation_um"], rows["stiff"]["indentation_um"]] == pytest.approx([0.6619, 0.1156], rel=0.03)
    assert [rows[k]["peak_push_kPa"] for k in ("rigid", "soft", "stiff")] == pytest.approx([0.0814, 0.0441, 0.0751], rel=0.03)
    assert (tmp_path / "svs" / "table.md").exists() and (tmp_path / "svs" / "soft" / "gel.vtu").exists()


def test_benchmark_helpers():
    import subprocess
    import sys
    from cryptinfer.benchmark import markdown_table
    t = markdown_table([{"a": 1.23456, "b": "x"}, {"a": 2}], ["a", "b"])
    assert t.splitlines() == ["| a | b |", "|---|---|", "| 1.23 | x |", "| 2 | None |"]
    # a fresh process: its peak grows by what it touches, and it does not inherit ours
    code = ("import numpy as np; from cryptinfer.benchmark import peak_rss_mb; a = peak_rss_mb(); "
            "b = np.ones(200 * 2**20 // 8); print(a, peak_rss_mb())")
    a, b = map(float, subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True).stdout.split())
    assert 0 < a < 400 and 190 < b - a < 260


@pytest.mark.slow
def test_fit_gamma_max_smoke(tmp_path):
    res = _load("fit_gamma_max").main(tmp_path, smoke=True)
    assert (tmp_path / "fit_gamma_max.json").exists()
    est = res["methods"][0]["estimate"]
    assert res["truth"]["sample_mean"] == pytest.approx(4.522, abs=5e-4)    # the seeded draw
    assert est == pytest.approx(4.674, rel=0.01)
    assert 0.5 * res["truth"]["sample_mean"] < est < 2.0 * res["truth"]["sample_mean"]
    b = res["methods"][1]
    assert b["low"] < est < b["high"]
    assert 0.0 <= res["coverage"]["bootstrap"] <= 1.0 and res["repeats"] == 10
    rigid, gel = res["substrates"]
    assert gel["converged"] and gel["estimate"] > rigid["estimate"]   # a soft gel lowers the tractions
    assert gel["estimate"] == pytest.approx(5.274, rel=0.02)


@pytest.mark.slow
def test_bench_fit_smoke(tmp_path):
    res = _load("bench_fit").main(smoke=True, reps=1, out=tmp_path / "f.json")
    assert (tmp_path / "f.json").exists() and res["relax_success"]
    assert res["rows"][0]["wall_s"] > 0 and all(r["ratio"] > 0 for r in res["rows"])
    assert res["gradient"]["max_rel_difference"] < 1e-2 and abs(res["gel_fit"]["estimate"] / 3.4 - 1) < 0.2
    adj = res["gradient"]["adjoint"]   # d(observed traction)/d(parameter) at the smoke scene
    assert [adj["gamma_max"], adj["apical_peak"], adj["lateral"]] == pytest.approx([0.013463, 0.010211, 0.32004], rel=0.01)
    assert res["gel_fit"]["estimate"] == pytest.approx(3.331, rel=0.02)
    assert res["machine"]["dtype"] == "float64"


@pytest.mark.slow
def test_gel_margin_smoke(tmp_path):
    res = _load("gel_margin").main(tmp_path, smoke=True, workers=1)
    data = json.loads((tmp_path / "gel_margin.json").read_text())
    gels = [r for r in data["rows"] if r["substrate"] == "gel"]
    assert len(gels) == 3 and {r["gel_rim"] for r in gels if r["margin_um"] > 0} == {"elastic"}
    block = next(r for r in gels if r["margin_um"] == 0)
    assert block["gel_rim"] == "clamped" and all(r["tets"] > block["tets"] for r in gels if r is not block)
    assert all(r["success"] and 0 < r["apex"] <= 1 and r["config"]["substrate"]["kind"] == "neo-hookean" for r in gels)
    assert res["rows"][0]["substrate"] == "rigid"


def test_collapse_paths_smoke_three_rings_downhill_to_the_t1(tmp_path):
    """The 3-ring collapse is the tissue's, not the mesh's (docs/robustness.md): at refinements
    1 and 2, without continuation, the same six basal junctions between rim cells (one per
    side of the hexagon, by symmetry) shrink below 1% of their length, never growing on the
    way; each unit of shortening still releases more than 10 nN in the last steps (the
    junction stays under contraction as its length goes to zero: no fixed-topology
    equilibrium on the way); and the residual stays 20x above the tolerance at every outer
    step (no stationary point passed)."""
    res = _load("collapse_paths").main(tmp_path, smoke=True)
    assert all((tmp_path / f"collapse_paths.{e}").exists() for e in ("json", "md", "png"))
    rim = set(range(19, 37))                         # ring 3 of a 37-cell patch
    shrunk = []
    for r in res["runs"]:
        n = r["refinement"]
        assert r["scene"]["tissue"]["rings"] == 3 and r["scene"]["solver"]["continuation"] == 0
        assert r["mechanism"] == "intercalation" and set(r["item"]["cells"]) <= rim, (n, r["message"])
        assert r["end"]["shrunk_junction_kinds"] == ["basal"] * 6
        shrunk.append({tuple(p) for p in r["end"]["shrunk_junctions"]})
        assert r["grew"] == 0 and r["steps"][-1]["ratio"] < 0.01, n
        release = [s["release"] for s in r["steps"] if s.get("release") is not None]
        assert min(release[-3:]) > 10.0, (n, release)                  # nN
        tol = r["scene"]["solver"]["traction_tol_kPa"]
        assert all(s["traction_residual"] > 20 * tol for s in r["steps"]), n
    assert [r["refinement"] for r in res["runs"]] == [1, 2]
    assert shrunk[0] == shrunk[1] and len(shrunk[0]) == 6


def test_robustness_map_smoke(tmp_path):
    res = _load("robustness_map").main(tmp_path, smoke=True)
    assert (tmp_path / "robustness_map.json").exists() and (tmp_path / "robustness_map.png").exists()
    rows = {r["rings"]: r for r in res["rows"]}
    assert res["rim"] == "elastic"
    assert rows[5]["outcome"] == "converged" and not rows[5]["warned"]
    assert rows[4]["warned"] and rows[4]["outcome"] == "collapse" and "rim cells" in rows[4]["mechanism"]
    assert rows[4]["mechanism"].startswith("intercalation: ")   # basal junctions against the rim


@pytest.mark.slow
def test_laser_cuts_smoke(tmp_path):
    res = _load("laser_cuts").main(tmp_path, smoke=True)
    rows = res["rows"]
    assert len(rows) == 4 and all(r["step_ok"] and r["triangles"] > 0 for r in rows)
    assert max(r["peak_relative"] for r in rows) == 1.0
    assert all(0 < r["decay_length_um"] < 30 for r in rows)
    assert [r["triangles"] for r in rows] == [36, 32, 9, 9]
    assert [r["peak_relative"] for r in rows] == pytest.approx([1.0, 0.936, 0.616, 0.622], abs=0.02)
    assert [r["decay_length_um"] for r in rows] == pytest.approx([22.5, 22.5, 21.7, 10.2], abs=1.0)
    assert (tmp_path / "laser_cuts.json").exists()


@pytest.mark.slow
def test_basal_tension_sensitivity_smoke(tmp_path):
    """The directions the full run measured (docs/benchmarks.md), at smoke size (4 rings on
    rollers, lateral 0.15): raising the baseline lowers the peak on both substrates and the
    indentation; raising the ring raises all three; a uniform shift lowers the gel's peak and
    indentation, and with the rim held leaves the rigid profile exactly unchanged (the basal
    area inside a held rim is fixed; the full run's elastic rim moves it by +0.1%)."""
    res = _load("basal_tension_sensitivity").main(tmp_path, smoke=True)
    v = {r["condition"]: r for r in res["verdict"]}
    assert (v["baseline"]["rigid_peak"], v["baseline"]["gel_peak"], v["baseline"]["gel_indentation"]) == \
           ("falls", "falls", "falls") and v["baseline"]["claim_holds"]
    assert (v["ring"]["rigid_peak"], v["ring"]["gel_peak"], v["ring"]["gel_indentation"]) == ("rises",) * 3
    assert (v["uniform"]["rigid_peak"], v["uniform"]["gel_peak"], v["uniform"]["gel_indentation"]) == \
           ("unchanged", "falls", "falls")
    assert all(r["converged"] == r["members"] for r in res["rows"])
    assert (tmp_path / "basal_tension_sensitivity.json").exists()


@pytest.mark.slow
def test_bench_ensemble_smoke(tmp_path):
    res = _load("bench_ensemble").main(smoke=True, out=tmp_path / "e.json")
    assert res["summary"]["same_results"] and {r["path"] for r in res["rows"]} == {"serial", "pool", "dask"}
    assert all(r["converged"] == r["members"] for r in res["rows"]) and res["machine"]["dtype"] == "float64"


def test_benchmark_tables_are_generated_from_the_committed_json():
    """docs/benchmarks.md is what experiments/render_benchmarks.py makes of the committed JSON,
    and every table on the page sits under a marker naming its JSON (none pasted by hand)."""
    render = _load("render_benchmarks")
    doc = ROOT / "docs" / "benchmarks.md"
    text = doc.read_text()
    assert render.render(text) == text, "run python experiments/render_benchmarks.py"
    lines = text.split("\n")
    starts = [i for i, l in enumerate(lines) if l.startswith("|") and not lines[i - 1].startswith("|")]
    assert starts and all(render.MARKER.match(lines[i - 1].strip()) for i in starts)
    # the renderer's column forms
    rows = {"r": [{"a": 2.0, "b": 4.0, "s": 0.5}]}
    assert render._table(rows, "r | a, a/b as ratio, a+-s*1000 as mean (x1000)") == \
        ["| a | ratio | mean (x1000) |", "|---|---|---|", "| 2 | 2 (0.5x) | 2e+03 +- 500 |"]


@pytest.mark.slow
def test_bench_punch_smoke(tmp_path):
    res = _load("bench_punch").main(smoke=True, out=tmp_path / "p.json")
    assert (tmp_path / "p.json").exists() and res["machine"]["dtype"] == "float64"
    for n in (3, 4):
        rows = [r for r in res["rows"] if r["n"] == n]
        assert len(rows) == 4 and all(r["success"] for r in rows[:3])   # the peer may stop short
        assert [r["precond"] for r in rows] == ["amg", "lu", "jacobi", "-"]
        f = [r["force"] for r in rows]
        assert max(f) - min(f) < 1e-6 * max(f) and rows[-1]["time_over_lbfgs"] == pytest.approx(1.0)


def test_bench_ordering_smoke(tmp_path):
    res = _load("bench_ordering").main(smoke=True, out=tmp_path / "o.json")
    assert (tmp_path / "o.json").exists()
    by = {(r["pattern"], r["ordering"]): r for r in res["rows"]}
    for pattern in ("free sphere n=8", "crypt n=1"):
        assert {o for p, o in by if p == pattern} == {"mmd", "bfs-nd", "metis-nd"}
        assert by[pattern, "mmd"]["fill_over_mmd"] == 1.0
        # every ordering factorises the same matrix; none is pathological on a small pattern
        assert all(by[pattern, o]["fill_over_mmd"] < 3.0 for o in ("bfs-nd", "metis-nd"))
    assert by["free sphere n=8", "mmd"]["dense_rows"] > 0 and by["crypt n=1", "mmd"]["dense_rows"] == 0


@pytest.mark.slow
def test_gel_coverage_smoke(tmp_path):
    res = _load("gel_coverage").main(tmp_path, smoke=True, workers=1)
    data = json.loads((tmp_path / "gel_coverage.json").read_text())
    gels = sorted((r for r in data["rows"] if r["substrate"] == "gel"), key=lambda r: r["E_kPa"])
    assert [r["E_kPa"] for r in gels] == [1.0, 2.0] and all(r["success"] for r in gels)
    assert gels[1]["depth_um"] < gels[0]["depth_um"]        # the stiffer gel indents less
    assert all(r["config"]["substrate"]["E_kPa"] == r["E_kPa"] for r in gels)
    assert res["change"] == {"patch": {}, "refinement": {}}  # one patch, one refinement: nothing to compare


def test_gel_coverage_compares_the_annuli_both_rows_have():
    """A small patch's outer annuli hold no weighted node (None); the comparison skips them,
    and rows from a flat start (a collapsed rigid one) are not compared."""
    cov = _load("gel_coverage")
    prof = dict(t_0_4_Pa=10.0, t_4_8_Pa=8.0, t_8_12_Pa=5.0, t_12_16_Pa=3.0, t_16_20_Pa=1.0, t_20_24_Pa=None)
    row = dict(substrate="gel", rings=3, E_kPa=1.0, success=True, start="rigid")
    rows = [dict(row, refinement=2, **prof), dict(row, refinement=3, **dict(prof, t_0_4_Pa=11.0, t_20_24_Pa=2.0)),
            dict(row, rings=4, refinement=2, start="flat", **prof), dict(row, rings=4, refinement=3, **prof)]
    ch = cov.summarise(rows, cov.FULL)["refinement"]
    assert list(ch) == ["rings=3 E=1"]
    assert ch["rings=3 E=1"]["max_change_Pa"] == pytest.approx(1.0) and "t_20_24_Pa" not in ch["rings=3 E=1"]["annuli"]


def test_bench_punch_selects_its_solvers(tmp_path):
    bp = _load("bench_punch")
    with pytest.raises(ValueError, match="unknown solvers"):
        bp.main(smoke=True, out=tmp_path / "p.json", solvers=("amg", "cholmod"))
    res = bp.main(smoke=True, sizes=(3,), out=tmp_path / "p.json", solvers="amg, jacobi")
    assert [r["precond"] for r in res["rows"]] == ["amg", "jacobi", "-"] and res["rows"][-1]["time_over_lbfgs"] == 1.0


def test_bench_gel_per_newton_over_linear():
    mod = _load("bench_gel")
    rows = [{"precond": "amg", "top": "isotropic", "success": True, "n": n, "layers": k, "gel_tets": t, "s_per_newton": s}
            for n, k, t, s in [(1, 4, 100, 0.5), (2, 8, 800, 6.0), (1, 8, 200, 0.9)]]
    rows.append({"precond": "amg", "top": "graded", "success": True, "n": 2, "layers": 8, "gel_tets": 800, "s_per_newton": 9.0})
    out = mod.per_newton_over_linear(rows)
    assert out["ratio"] == pytest.approx((6.0 / 0.5) / 8.0) and out["to"]["layers"] == 8 and out["from"]["gel_tets"] == 100
