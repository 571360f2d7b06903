"""`cryptinfer msm` CLI: every input format, the HDF5 layout, and bad-input rejection."""
import json

import h5py
import numpy as np
import pytest
import torch

from cryptinfer.msm import element_moduli, msm_solve
from cryptinfer.msm.cli import add_parser, main_msm, run


def profile(r):
    """Crypt-like radial traction (kPa)."""
    return -0.8 * r * np.exp(-r ** 2) + 0.5 * r ** 3 * np.exp(-r ** 2)


def write_radial_csv(path, r, cols, header_units=True):
    with open(path, "w") as f:
        if header_units:
            f.write("# length_unit: um\n# traction_unit: kPa\n")
        f.write(",".join(["r"] + list(cols)) + "\n")
        for i in range(len(r)):
            f.write(",".join([repr(float(r[i]))] + [repr(float(v[i])) for v in cols.values()])
                    + "\n")


def field_arrays(n=41, spacing=0.1):
    """Axisymmetric field t = f(rho) e_r on an n x n grid centred at (2, 2) (um, kPa)."""
    ax = np.arange(n) * spacing
    X, Y = np.meshgrid(ax, ax)
    c = ax[n // 2]
    dx, dy = X - c, Y - c
    rho = np.hypot(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(rho > 0, profile(rho) / np.where(rho > 0, rho, 1), 0.0)
    return X, Y, f * dx, f * dy, c


def outputs(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(("out", ".out")))


def test_radial_csv_with_sd_roundtrip(tmp_path, capsys):
    r = np.linspace(0, 3, 61)
    T1, T2 = profile(r), 1.2 * profile(r)
    p = tmp_path / "prof.csv"
    write_radial_csv(p, r, {"T_a": T1, "sd_a": 0.05 + 0 * r, "T_b": T2, "T_b_sd": 0.1 + 0 * r})
    out = tmp_path / "out.h5"
    assert main_msm([str(p), "--out", str(out), "--crypt-radius", "1.0",
                     "--crypt-factor", "10", "--bootstrap", "50"]) == 0
    with h5py.File(out) as f:
        assert f["sigma_rr"].shape == (2, 61) and f["sigma_rr"].attrs["units"] == "mN/m"
        assert f["input/T_r"].attrs["units"] == "kPa"
        assert f["sigma_rr_sd"].shape == (2, 61)
        assert "bootstrap/sigma_rr_lo" in f
        assert "outward" in f.attrs["sign_convention"]
        opts = json.loads(f.attrs["options"])
        assert opts["crypt_factor"] == 10.0 and opts["sigma_0"] == "min"
        assert "torch" in json.loads(f.attrs["versions"])
        # the CLI result equals the library result
        rt = torch.as_tensor(r)
        lam, mu = element_moduli(rt, crypt_radius=1.0, crypt_factor=10.0)
        ref = msm_solve(rt, torch.as_tensor(np.stack([T1, T2])), lam, mu)
        assert np.allclose(f["sigma_tt"][()], ref.sigma_tt.numpy(), atol=1e-12)
        assert np.allclose(f["mu"][()], mu.numpy())
        assert np.allclose(f["sigma_rr"][()].min(1), 0.0, atol=1e-12)
    assert (tmp_path / "out.png").exists()
    assert "2 profile(s)" in capsys.readouterr().out


def test_units_from_options_and_conversion(tmp_path):
    r = np.linspace(0, 3, 31)
    p = tmp_path / "prof_m_pa.csv"
    write_radial_csv(p, r * 1e-6, {"T": profile(r) * 1e3}, header_units=False)
    q = tmp_path / "prof_um_kpa.csv"
    write_radial_csv(q, r, {"T": profile(r)})
    assert main_msm([str(p), "--length-unit", "m", "--traction-unit", "Pa", "--no-png",
                     "--out", str(tmp_path / "out1.h5")]) == 0
    assert main_msm([str(q), "--no-png", "--out", str(tmp_path / "out2.h5")]) == 0
    with h5py.File(tmp_path / "out1.h5") as a, h5py.File(tmp_path / "out2.h5") as b:
        assert np.allclose(a["r"][()], b["r"][()])
        assert np.allclose(a["sigma_rr"][()], b["sigma_rr"][()], atol=1e-12)


@pytest.mark.parametrize("fmt", ["txt", "csv", "h5", "npz", "mat"])
def test_field_formats_azimuthal_average(tmp_path, fmt):
    X, Y, tx, ty, c = field_arrays()
    px = 0.1  # um per pixel for the text formats (coordinates written in pixels)
    p = tmp_path / f"field.{fmt}"
    args = ["--traction-unit", "Pa"]
    if fmt == "txt":  # headerless whitespace, x y tx ty magnitude, pixel units
        data = np.column_stack([X.ravel() / px, Y.ravel() / px, tx.ravel() * 1e3,
                                ty.ravel() * 1e3, np.hypot(tx, ty).ravel() * 1e3])
        np.savetxt(p, data)
        args += ["--pixel-size", str(px), "--length-unit", "um", "--center", str(c / px),
                 str(c / px)]
        src = "option --center"
    elif fmt == "csv":
        np.savetxt(p, np.column_stack([X.ravel(), Y.ravel(), tx.ravel() * 1e3,
                                       ty.ravel() * 1e3]), delimiter=",", header="x,y,tx,ty",
                   comments="")
        args += ["--length-unit", "um"]
        src = "estimate"
    elif fmt == "h5":
        with h5py.File(p, "w") as f:
            for k, v in (("x", X), ("y", Y), ("tx", tx * 1e3), ("ty", ty * 1e3)):
                f[k] = v
            f.attrs["length_unit"] = "um"
            f.attrs["center"] = [c, c]
        src = "file attribute"
    elif fmt == "npz":
        np.savez(p, x=X[0], y=Y[:, 0], tx=tx * 1e3, ty=ty * 1e3, length_unit="um",
                 center=np.array([c, c]))
        src = "file attribute"
    else:
        from scipy.io import savemat
        savemat(p, {"x": X, "y": Y, "tx": tx * 1e3, "ty": ty * 1e3, "length_unit": "um"})
        src = "estimate"
    out = tmp_path / "out.h5"
    assert main_msm([str(p), "--out", str(out), "--no-png"] + args) == 0
    with h5py.File(out) as f:
        r = f["r"][()]
        T = f["input/T_r"][()][0]
        inputs = json.loads(f.attrs["inputs"])[0]
        assert src in inputs["center_source"]
        assert np.allclose(inputs["center_um"], [c, c])
        assert f["sigma_rr"].shape == (1, r.shape[0])
    assert r[0] == 0 and np.isclose(r[1], 0.1) and r[-1] == pytest.approx(2.0)
    # bin averages of an exactly radial field reproduce the profile (bin-width smoothing)
    # (the first bins hold few pixels, so the bin average deviates most there)
    far = r >= 0.3
    assert np.abs(T[far] - profile(r[far])).max() < 0.03 * np.abs(profile(r)).max()
    assert np.abs(T - profile(r)).max() < 0.1 * np.abs(profile(r)).max()


def test_many_files_one_batch_and_resample(tmp_path):
    r = np.linspace(0, 3, 31)
    for i in range(3):
        write_radial_csv(tmp_path / f"c{i}.csv", r, {"T": (1 + 0.1 * i) * profile(r)})
    write_radial_csv(tmp_path / "fine.csv", np.linspace(0, 3.5, 71), {"T": profile(
        np.linspace(0, 3.5, 71))})
    files = [str(tmp_path / f"c{i}.csv") for i in range(3)]
    assert main_msm(files + ["--no-png", "--out", str(tmp_path / "out.h5")]) == 0
    with h5py.File(tmp_path / "out.h5") as f:
        assert f["sigma_rr"].shape == (3, 31)
        assert [s.decode() for s in f["input/source_files"][()]] == files
    bad = files + [str(tmp_path / "fine.csv")]
    assert main_msm(bad + ["--no-png", "--out", str(tmp_path / "out2.h5")]) == 2
    assert not (tmp_path / "out2.h5").exists()
    assert main_msm(bad + ["--resample", "--no-png", "--out", str(tmp_path / "out2.h5")]) == 0


def test_add_parser_registers_subcommand(tmp_path):
    import argparse
    top = argparse.ArgumentParser(prog="cryptinfer")
    sub = top.add_subparsers(dest="command")
    add_parser(sub)
    r = np.linspace(0, 3, 11)
    write_radial_csv(tmp_path / "p.csv", r, {"T": profile(r)})
    args = top.parse_args(["msm", str(tmp_path / "p.csv"), "--out", str(tmp_path / "out.h5"),
                           "--no-png"])
    assert args.func is run and args.func(args) == 0


BAD = {
    # name: (file text, (column, row) that the message must name)
    "nan": ("# length_unit: um\n# traction_unit: kPa\nr,T_a\n0,0\n1,nan\n2,0.1\n",
            ("T_a", "row 2")),
    "ragged": ("# length_unit: um\n# traction_unit: kPa\nr,T_a,sd_a\n0,0,0.1\n1,0.2\n",
               ("sd_a", "row 2")),
    "non_monotonic": ("# length_unit: um\n# traction_unit: kPa\nr,T\n0,0\n1,0.1\n0.5,0.2\n",
                      ("'r'", "row 3")),
    "missing_r": ("# length_unit: um\n# traction_unit: kPa\nradius,T\n0,0\n1,0.1\n2,0\n",
                  ("'r'", "row header")),
    "sd_without_T": ("# length_unit: um\n# traction_unit: kPa\nr,T_a,sd_b\n0,0,1\n1,1,1\n"
                     "2,0,1\n", ("sd_b", "T_b")),
    "unknown_unit": ("# length_unit: furlong\n# traction_unit: kPa\nr,T\n0,0\n1,0.1\n2,0\n",
                     ("length_unit", "furlong")),
    "no_units": ("r,T\n0,0\n1,0.1\n2,0\n", ("length_unit", "--length-unit")),
    "not_a_number": ("# length_unit: um\n# traction_unit: kPa\nr,T\n0,0\n1,abc\n2,0\n",
                     ("'T'", "row 2")),
    "field_nan": ("# length_unit: um\n# traction_unit: Pa\nx y tx ty\n0 0 1 1\n1 0 nan 1\n"
                  "0 1 1 1\n1 1 1 1\n", ("tx", "row 2")),
}


@pytest.mark.parametrize("kind", sorted(BAD))
def test_bad_input_rejected_with_location_and_no_output(tmp_path, capsys, kind):
    text, must = BAD[kind]
    p = tmp_path / f"bad_{kind}.csv"
    p.write_text(text)
    out = tmp_path / "out.h5"
    assert main_msm([str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err
    for m in must:
        assert m in err, (m, err)
    assert outputs(tmp_path) == []  # no output and no temp file left behind


def test_bad_unit_option_and_array_nan(tmp_path, capsys):
    r = np.linspace(0, 3, 11)
    write_radial_csv(tmp_path / "p.csv", r, {"T": profile(r)}, header_units=False)
    assert main_msm([str(tmp_path / "p.csv"), "--length-unit", "um", "--traction-unit",
                     "psi", "--out", str(tmp_path / "out.h5")]) == 2
    assert "psi" in capsys.readouterr().err
    X, Y, tx, ty, c = field_arrays(11)
    tx[3, 4] = np.nan
    np.savez(tmp_path / "f.npz", x=X, y=Y, tx=tx, ty=ty)
    assert main_msm([str(tmp_path / "f.npz"), "--length-unit", "um", "--traction-unit", "kPa",
                     "--out", str(tmp_path / "out.h5")]) == 2
    err = capsys.readouterr().err
    assert "f.npz" in err and "column 'tx'" in err and "(3, 4)" in err
    assert outputs(tmp_path) == []


@pytest.mark.parametrize("opt", [["--mu", "nan"], ["--mu", "-1"], ["--pixel-size", "-0.5"], ["--U", "inf"],
                                 ["--sigma-0", "nan"], ["--crypt-factor", "0"], ["--lam-mu-ratio", "-2"],
                                 ["--bin-width", "0"], ["--n-gauss", "0"]])
def test_out_of_range_or_non_finite_options_exit_2_and_write_nothing(tmp_path, capsys, opt):
    r = np.linspace(0, 3, 31)
    f = tmp_path / "p.csv"
    write_radial_csv(f, r, {"T": profile(r)})
    assert main_msm([str(f), "--out", str(tmp_path / "out.h5"), *opt]) == 2
    err = capsys.readouterr().err
    assert opt[0] in err and "Traceback" not in err
    assert outputs(tmp_path) == []


def test_out_naming_a_directory_exits_2(tmp_path, capsys):
    r = np.linspace(0, 3, 31)
    f = tmp_path / "p.csv"
    write_radial_csv(f, r, {"T": profile(r)})
    (tmp_path / "outdir").mkdir()
    assert main_msm([str(f), "--out", str(tmp_path / "outdir")]) == 2
    assert "is a directory" in capsys.readouterr().err and list((tmp_path / "outdir").iterdir()) == []
