"""Experiment and benchmark scripts run at smoke size, so they never rot."""
import importlib.util
from pathlib import Path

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
