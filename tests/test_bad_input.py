"""Bad input and failed runs through the command line, as a new user meets them: every error
clean and early (exit 2, a message naming what is wrong, no traceback, nothing written), a
failed run marked as failed, nothing stale or half-written, readers that agree, logging that
follows -v; and a property-based fuzz of the scene and table readers."""
import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
MSM_FILE = ROOT / "data" / "msm" / "synthetic_crypt_profile.csv"
SMALL = '[tissue]\nrings = 1\nrefinement = 1\n[substrate]\nrim = "rollers"\n[output]\nvtu = false\npng = false\n'


def cli(*args, cwd=None, env=None):
    """``python -m cryptinfer ARGS``: (exit status, stdout, stderr)."""
    e = dict(os.environ, **(env or {}))
    p = subprocess.run([sys.executable, "-m", "cryptinfer", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, env=e, timeout=300)
    return p.returncode, p.stdout, p.stderr


def clean_error(rc, out, err, *needles):
    assert rc == 2, (rc, out, err)
    assert "Traceback" not in err and "Traceback" not in out, err
    for n in needles:
        assert n in err, (n, err)


def scene(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# -- accepted, then a traceback ----------------------------------------------------------------

@pytest.mark.parametrize("body, needle", [
    ("[tissue]\nrings = 0\n", "[tissue] rings"),
    ("[tissue]\ncell_height_um = 1e-9\n", "[tissue] cell_height_um"),
    ("[tissue]\ncell_height_um = 400.0\n", "cell_height_um / cell_width_um"),
    ("[tension]\ngamma_max_mN_per_m = 1e300\n", "[tension] gamma_max_mN_per_m"),
    ("[tension]\napical_width = 1e-300\n", "[tension] apical_width"),
])
def test_degenerate_scenes_are_refused_before_any_work(tmp_path, body, needle):
    rc, out, err = cli("run", scene(tmp_path, body), "--out", tmp_path / "o")
    clean_error(rc, out, err, needle)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("opts, needle", [(["--rings", "-1"], "--rings"), (["--n", "0"], "--n")])
def test_shapes_options_checked_first(tmp_path, opts, needle):
    rc, out, err = cli("shapes", *opts, "--out", tmp_path / "sh")
    clean_error(rc, out, err, needle)
    assert not (tmp_path / "sh").exists()


def test_shapes_out_is_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    clean_error(*cli("shapes", "--out", f), "is not a directory")


@pytest.mark.parametrize("opts, needle", [
    (["--mu", "1e308"], "--mu"), (["--crypt-factor", "1e308"], "--crypt-factor"), (["--n-gauss", "1000"], "--n-gauss"),
    (["--seed", "-1", "--bootstrap", "10"], "--seed"), (["--bootstrap", "1"], "--bootstrap"),
    (["--mu", "1e-320"], "--mu"), (["--dtype", "float32", "--U", "1e39"], "--U"),
    (["--dtype", "float32", "--sigma-0", "1e39"], "--sigma-0"), (["--bin-width", "-1"], "positive"),
])
def test_msm_options_out_of_range(tmp_path, opts, needle):
    rc, out, err = cli("msm", MSM_FILE, "--out", tmp_path / "m.h5", "--no-png", *opts)
    clean_error(rc, out, err, needle)
    assert list(tmp_path.iterdir()) == []


def test_msm_out_is_a_directory_a_png_and_a_traction_that_overflows(tmp_path):
    clean_error(*cli("msm", MSM_FILE, "--out", tmp_path), "is a directory")
    clean_error(*cli("msm", MSM_FILE, "--out", tmp_path / "m.png"), "name it .h5")
    f = tmp_path / "ovf.csv"
    f.write_text("# length_unit: um\n# traction_unit: MPa\nr,T\n0,0\n1,1e306\n2,1\n")
    clean_error(*cli("msm", f, "--out", tmp_path / "m.h5"), "overflows")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ovf.csv"]


# -- accepted and wrong ----------------------------------------------------------------------

def test_msm_negative_pixel_size_in_the_file(tmp_path):
    f = tmp_path / "field.txt"
    x, y = np.meshgrid(np.arange(11.0), np.arange(11.0))
    rows = "\n".join(f"{a} {b} {0.01 * (a - 5)} {0.01 * (b - 5)}" for a, b in zip(x.ravel(), y.ravel()))
    f.write_text("# length_unit: um\n# traction_unit: kPa\n# pixel_size: -0.5\n" + rows + "\n")
    clean_error(*cli("msm", f, "--out", tmp_path / "m.h5"), "pixel_size")


def test_msm_float32_on_a_long_grid(tmp_path):
    def profile(n):
        r = np.linspace(0.0, 100.0, n)
        f = tmp_path / f"p{n}.csv"
        np.savetxt(f, np.c_[r, 0.01 * np.sin(r / 10)], delimiter=",", header="length_unit: um\ntraction_unit: kPa\nr,T",
                   comments="# ")
        f.write_text(f.read_text().replace("# r,T", "r,T"))
        return f
    rc, out, err = cli("msm", profile(20001), "--out", tmp_path / "m.h5", "--dtype", "float32")
    clean_error(rc, out, err, "float32", "float64")
    rc, out, err = cli("msm", profile(3001), "--out", tmp_path / "m.h5", "--dtype", "float32", "--no-png")
    assert rc == 0 and "float32 on 3001 nodes" in err, err


# -- checked too late ---------------------------------------------------------------------------

def test_bad_out_found_before_the_solve(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    rc, out, err = cli("run", scene(tmp_path, SMALL), "--out", f / "sub")
    clean_error(rc, out, err, "is a file")
    assert "converged" not in out


def test_size_estimate_refuses_a_huge_scene(tmp_path):
    rc, out, err = cli("run", scene(tmp_path, "[tissue]\nrings = 200\n"), "--out", tmp_path / "o")
    clean_error(rc, out, err, "--allow-large", "GB")
    assert not (tmp_path / "o").exists()


# -- looks good when it is not ---------------------------------------------------------------------

def test_a_failed_run_is_marked_failed(tmp_path):
    s = scene(tmp_path, SMALL + "[solver]\nmax_outer = 1\n")
    rc, out, err = cli("run", s, "--out", tmp_path / "o")
    assert rc == 1 and "FAILED" in out and "NOT an equilibrium" in out and "Traceback" not in err
    with h5py.File(tmp_path / "o" / "crypt.h5") as f:
        assert not f.attrs["success"] and str(f.attrs["status"]).startswith("FAILED")
        assert f["extra/gamma"].attrs["units"] == "mN/m"


# -- stale or shared outputs ---------------------------------------------------------------------

def test_an_output_held_by_a_live_run_is_refused(tmp_path):
    import fcntl
    out = tmp_path / "o"
    lock = tmp_path / ".o.lock"
    with open(lock, "w") as fh:   # this process holds the output, as a running run would
        fh.write(f"{os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        fcntl.flock(fh, fcntl.LOCK_EX)
        rc, o, err = cli("run", scene(tmp_path, SMALL), "--out", out)
        clean_error(rc, o, err, "in use by another run", str(os.getpid()))
        assert not out.exists() and lock.exists()
    # the holder is gone (its lock released), its lock file left behind: taken over
    rc, o, err = cli("run", scene(tmp_path, SMALL), "--out", out)
    assert rc == 0, err
    assert not lock.exists() and (out / "crypt.h5").exists()


def test_stale_files_removed_and_modes_follow_the_umask(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "gel.vtu").write_text("old")
    (out / "notes.txt").write_text("mine")
    code = ("import os, sys; os.umask(0o027); from cryptinfer.cli import main; "
            f"sys.exit(main(['run', {str(scene(tmp_path, SMALL))!r}, '--out', {str(out)!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert not (out / "gel.vtu").exists() and (out / "notes.txt").exists()
    assert (os.stat(out / "crypt.h5").st_mode & 0o777) == 0o640
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]   # no staging directory or lock left


def test_msm_interrupted_while_writing_leaves_nothing(tmp_path, monkeypatch):
    import cryptinfer.msm.cli as mc

    def boom(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(mc, "write_png", boom)
    with pytest.raises(KeyboardInterrupt):
        mc.main_msm([str(MSM_FILE), "--out", str(tmp_path / "m.h5")])
    assert list(tmp_path.iterdir()) == []


def test_msm_rerun_without_png_removes_the_old_figure(tmp_path):
    assert cli("msm", MSM_FILE, "--out", tmp_path / "m.h5")[0] == 0
    assert (tmp_path / "m.png").exists()
    assert cli("msm", MSM_FILE, "--out", tmp_path / "m.h5", "--no-png")[0] == 0
    assert not (tmp_path / "m.png").exists()


# -- inconsistent readers ------------------------------------------------------------------------

def test_profile_csv_with_bom_semicolons_crlf(tmp_path):
    from cryptinfer.scene import read_profile_csv
    p = tmp_path / "excel.csv"
    p.write_bytes("\ufeffradius;apical;basal\r\n0;1;0.3\r\n8;0.5;0.4\r\n".encode("utf-8"))
    prof = read_profile_csv(p)
    assert prof.radius.tolist() == [0.0, 8.0] and prof.apical(0.0) == 1.0


def test_empty_and_wrong_key_msm_files(tmp_path):
    e = tmp_path / "empty.csv"
    e.write_text("")
    clean_error(*cli("msm", e, "--out", tmp_path / "m.h5"), "empty")
    z = tmp_path / "field.npz"
    np.savez(z, x=np.zeros(4), y=np.zeros(4), tyy=np.zeros(4), length_unit="um", traction_unit="kPa")
    clean_error(*cli("msm", z, "--out", tmp_path / "m.h5"), "the file has: tyy, x, y")


def test_profile_ending_inside_the_tissue_is_reported(tmp_path):
    (tmp_path / "short.csv").write_text("radius,apical,basal\n0,1,0.3\n0.5,0.8,0.3\n")
    s = scene(tmp_path, SMALL.replace("[substrate]", '[tension]\nsource = "profile"\nprofile_file = "short.csv"\n'
                                                       "[substrate]") + "[solver]\nmax_outer = 1\n")
    rc, out, err = cli("run", s, "--out", tmp_path / "o")
    assert "ends at r = 0.5 cell widths, inside the patch" in err


# -- logging ---------------------------------------------------------------------------------------

@pytest.mark.slow
def test_logging_follows_verbosity(tmp_path):
    s = scene(tmp_path, SMALL.replace("png = false", "png = true"))
    rc, out, err = cli("run", s, "--out", tmp_path / "o")
    assert rc == 0 and "outer " not in err and "resolved scene" not in err
    rc, out, err = cli("-v", "run", s, "--out", tmp_path / "o")
    assert rc == 0 and "outer   1" in err and "newton" not in err and "matplotlib" not in err
    rc, out, err = cli("-vv", "run", s, "--out", tmp_path / "o")
    assert rc == 0 and "newton 1" in err and "matplotlib" not in err and "findfont" not in err


@pytest.mark.slow
def test_threads_and_help(tmp_path):
    clean_error(*cli("--threads", "0", "run", scene(tmp_path, SMALL), "--out", tmp_path / "o"), "--threads")
    for args in (["--help"], ["msm", "--help"], ["fit", "--help"]):
        rc, out, _ = cli(*args)
        assert rc == 0 and "``" not in out and ":func:" not in out


# -- fuzz -------------------------------------------------------------------------------------------

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12), st.lists(st.floats(-10, 10), max_size=3))
_KEYS = {"tissue": ["rings", "refinement", "cell_width_um", "cell_height_um", "tessellation", "seed"],
         "tension": ["gamma_max_mN_per_m", "apical_width", "basal_peak", "lateral", "source", "profile_file"],
         "substrate": ["kind", "rim", "E_kPa", "nu", "layers", "grading", "isotropic_top"],
         "solver": ["preset", "traction_tol_kPa", "gtol", "xtol", "dtype", "continuation", "threads"],
         "output": ["png", "profile_bins"], "effects": ["volume", "kappa", "line_tension"],
         "cut": ["shape", "length_um", "residual"], "ensemble": ["n", "sd", "sweep_key", "sweep_values"]}


@st.composite
def scene_dicts(draw):
    d = {}
    for sec in draw(st.lists(st.sampled_from(sorted(_KEYS) + ["bogus"]), max_size=4, unique=True)):
        keys = _KEYS.get(sec, ["x"])
        d[sec] = {k: draw(_VALUES) for k in draw(st.lists(st.sampled_from(keys + ["unknown"]), max_size=4, unique=True))}
    return d


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene_dicts())
def test_fuzz_scene_values(d):
    """Random scene tables: a valid Scene or a SceneError, never anything else."""
    from cryptinfer.scene import SceneError, parse_scene
    try:
        s = parse_scene(d)
    except SceneError:
        return
    assert parse_scene(s.to_dict()) == s


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                    HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300) | st.text(alphabet=st.sampled_from("0123456789.,;-e \t\r\n#:rTabsdilpcu_"),
                                         max_size=300).map(lambda t: t.encode()))
def test_fuzz_table_readers(tmp_path, data):
    """Random bytes as a tension profile and as a traction file: a result or the readers' own
    error, never anything else."""
    from cryptinfer.msm.io import MSMInputError, read_profiles
    from cryptinfer.scene import SceneError, read_profile_csv
    p = tmp_path / "f.csv"
    p.write_bytes(data)
    try:
        prof = read_profile_csv(p)
        assert np.all(np.diff(prof.radius) > 0)
    except SceneError:
        pass
    try:
        read_profiles(p, length_unit="um", traction_unit="kPa")
    except MSMInputError:
        pass
