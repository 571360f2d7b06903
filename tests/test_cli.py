"""The shapes command end to end at smoke size (the crypt main job: tests/test_crypt_rigid.py)."""
import json

from cryptinfer.cli import main


def test_shapes_command_runs_and_writes_summary(tmp_path):
    rc = main(["shapes", "--out", str(tmp_path), "--n", "2", "--rings", "1"])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert set(s["cases"]) == {"sphere", "cap", "monolayer"}
    assert s["cases"]["sphere"]["success"] and s["cases"]["sphere"]["laplace_rel_error"] < 0.05
    assert abs(s["cases"]["cap"]["contact_angle_deg"] - 120.0) < 2.0
    assert (tmp_path / "sphere.vtu").exists() and (tmp_path / "monolayer.vtu").exists()
    assert rc == (0 if all(c["success"] for c in s["cases"].values()) else 1)
    assert s["meta"]["options"]["n"] == 2
