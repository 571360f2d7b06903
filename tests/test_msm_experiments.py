"""Experiment and benchmark scripts run at smoke size (stored-number style checks)."""
import importlib.util
import json
import os


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "experiments",
                                                                     name + ".py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_msm_sensitivity_smoke(tmp_path):
    mod = load("msm_sensitivity")
    assert "python experiments/msm_sensitivity.py" in mod.__doc__
    res = mod.main(out_dir=str(tmp_path), smoke=True, plot=False)
    # the note's claims, measured (full-size values in docs/msm.md): lam/mu >= 3 changes the
    # tensions by < 12 % of their maximum (lam/mu = 1 changes them more), a 10-20x stiffer
    # crypt by < 5 %
    assert res["spread_ge3"] < 0.12
    assert res["spread_lt3"] > res["spread_ge3"]
    assert res["hetero_max"] < 0.05
    assert (tmp_path / "table.md").exists()
    assert json.loads((tmp_path / "results.json").read_text())["n_nodes"] == 101


def test_bench_smoke(tmp_path):
    mod = load("bench_msm")
    out = tmp_path / "bench.json"
    res = mod.main(out=str(out), smoke=True, threads=(1,), reps=1)
    data = json.loads(out.read_text())
    assert data["machine"]["threads"] == [1] and "torch" in data["machine"]
    assert len(data["rows"]) == 3
    for row in data["rows"]:
        assert row["max_abs_diff_vs_scipy"] < 1e-10
        assert row["layer_solve_max_abs_diff_vs_scipy"] < 1e-10
        assert row["layer_solver"] in ("thomas", "cr") and row["layer_fwd_nomid"] > 0
        assert row["layer_fwd"] > 0 and row["scipy_loop_solve"] > 0
        # the forward peers compute the layer's discrete map
        assert row["scipy_loop_fwd_max_rel_diff"] < 1e-10
        assert row["numpy_batched_fwd_max_rel_diff"] < 1e-10
        assert row["scipy_loop_fwd"] > 0 and row["numpy_batched_fwd"] > 0
    assert "| threads |" in res["table"]
