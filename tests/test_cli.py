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


def test_run_refuses_bad_output_and_huge_scenes_before_any_work(tmp_path, capsys):
    """--out that is a file, or a scene of 200 rings, exits 2 at once with a message; nothing written."""
    import time
    f = tmp_path / "afile"
    f.write_text("x")
    t0 = time.perf_counter()
    assert main(["run", "--out", str(f / "sub")]) == 2
    assert "is a file" in capsys.readouterr().err
    big = tmp_path / "big.toml"
    big.write_text("[tissue]\nrings = 200\n")
    assert main(["run", str(big), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--allow-large" in err and "triangles" in err and not (tmp_path / "o").exists()
    assert time.perf_counter() - t0 < 30.0


def test_rerun_removes_outputs_a_run_does_not_write_and_modes_follow_the_umask(tmp_path):
    import os
    out = tmp_path / "o"
    out.mkdir()
    (out / "gel.vtu").write_text("from an earlier gel run")
    (out / "gel_profiles.png").write_text("old")
    (out / "notes.txt").write_text("the user's own file")
    scene = tmp_path / "s.toml"
    scene.write_text("[tissue]\nrings = 2\nrefinement = 1\n[substrate]\nrim = 'rollers'\n")
    assert main(["run", str(scene), "--out", str(out)]) in (0, 1)
    names = sorted(p.name for p in out.iterdir())
    assert "gel.vtu" not in names and "gel_profiles.png" not in names and "notes.txt" in names
    mask = os.umask(0)
    os.umask(mask)
    modes = {(out / n).stat().st_mode & 0o777 for n in names if n.startswith("crypt.")}
    assert modes == {0o666 & ~mask}
    import h5py
    with h5py.File(out / "crypt.h5") as h:
        assert "success" in h.attrs and str(h.attrs["status"]).startswith(("converged", "FAILED"))
