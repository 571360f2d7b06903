"""HDF5 archive round trip and atomicity (cryptinfer.archive); figures (cryptinfer.plots)."""
import json
import os
import sys

import h5py
import numpy as np
import pytest
import torch

from cryptinfer import plots
from cryptinfer.archive import read_archive, write_archive
from cryptinfer.mesh import hex_monolayer
from cryptinfer.traction import normal_traction, radial_profile


@pytest.fixture(scope="module")
def mono():
    return hex_monolayer(1, width=2.0, height=1.5, n=1)


@pytest.fixture
def result(mono):
    """Archive arguments from a synthetic traction field (tensors where the code makes them)."""
    X = torch.as_tensor(np.array(mono.X))
    x = X.clone()
    x[:, 2] *= 1.0 + 0.1 * torch.exp(-X[:, :2].square().sum(1))
    g = torch.zeros_like(X)
    g[:, 2] = torch.cos(X[:, 0])  # any gradient: dW/dz
    tr = normal_traction(g, x, mono, filter_width=mono.width)
    prof = radial_profile(tr["points"], tr["traction_filtered"], tr["area"], (0.0, 0.0), bins=4)
    return dict(
        config={"scene": "test", "gamma_max": 1.0, "n": 1, "nested": {"kappa": 10.0, "dims": [1, 2]}},
        versions={"cryptinfer": "0.1.0", "torch": torch.__version__, "numpy": np.__version__},
        units={"length": "um", "force": "nN", "traction": "kPa", "tension": "nN/um"},
        signs={"normal_traction": "positive when the tissue pushes into the substrate (-z)",
               "force_z": "force of the tissue on the substrate, negative downwards"},
        reference_positions=X, final_positions=x,
        topology={"tri": np.array(mono.tri), "tri_face": np.array(mono.tri_face),
                  "face_kind": np.array(mono.face_kind), "basal": np.array(mono.basal)},
        cell_volumes=np.linspace(1.0, 2.0, mono.n_cells), volume_rel_error=np.full(mono.n_cells, 1e-5),
        energy_breakdown={"surface_tension": 12.5, "volume": 1e-6},
        solver_report={"success": True, "nit": np.int64(12), "grad_max": np.float64(3e-9),
                       "history": [{"k": 1, "f": 1.5}], "x_final": torch.tensor([1.0, 2.0])},
        traction={k: v for k, v in tr.items()},
        profile=prof,
        extra={"seed": 3, "label": "crypt-0", "fields": {"indentation": np.zeros(4), "flag": True}},
    )


def _eq(a, b):
    a = a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)
    np.testing.assert_array_equal(np.asarray(b), a)


def test_round_trip(tmp_path, result):
    path = write_archive(tmp_path / "crypt.h5", **result)
    assert path.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["crypt.h5"]
    back = read_archive(path)
    assert back["format_version"] == 1 and back["created"].endswith("+00:00")
    for k in ("config", "versions", "units", "signs"):
        assert back[k] == result[k]
    assert back["solver_report"] == json.loads(json.dumps(
        {"success": True, "nit": 12, "grad_max": 3e-9, "history": [{"k": 1, "f": 1.5}], "x_final": [1.0, 2.0]}))
    for k in ("reference_positions", "final_positions", "cell_volumes", "volume_rel_error"):
        _eq(result[k], back[k])
    for group in ("topology", "traction", "profile"):
        assert set(back[group]) == set(result[group])
        for k in result[group]:
            _eq(result[group][k], back[group][k])
    assert back["topology"]["tri"].dtype == np.int64 and back["topology"]["basal"].dtype == bool
    assert back["energy_breakdown"] == result["energy_breakdown"]
    assert back["extra"]["seed"] == 3 and back["extra"]["label"] == "crypt-0"
    assert back["extra"]["fields"]["flag"] is True
    _eq(np.zeros(4), back["extra"]["fields"]["indentation"])


def test_layout_and_units(tmp_path, result):
    path = write_archive(tmp_path / "crypt.h5", **result)
    with h5py.File(path, "r") as f:
        for name in ("config", "meta", "mesh", "mesh/topology", "cells", "energy", "solver", "traction",
                     "traction/profile", "extra"):
            assert isinstance(f[name], h5py.Group), name
        assert json.loads(f["config"].attrs["json"])["gamma_max"] == 1.0
        assert set(f["meta"].attrs) == {"versions", "units", "signs", "created"}
        datasets = []
        f.visititems(lambda n, o: datasets.append(n) if isinstance(o, h5py.Dataset) else None)
        assert all("units" in f[n].attrs for n in datasets)
        u = lambda n: f[n].attrs["units"]
        assert u("mesh/final_positions") == "um" and u("cells/volume") == "um^3"
        assert u("traction/traction") == "kPa" and u("traction/force_z") == "nN"
        assert u("traction/area") == "um^2" and u("traction/nodes") == "1"
        assert u("traction/profile/mean") == "kPa" and u("traction/profile/r_centres") == "um"
        assert u("extra/fields/indentation") == "um" and u("mesh/topology/tri") == "1"
        assert f["energy"].attrs["surface_tension"] == 12.5
    assert read_archive(path)["dataset_units"]["/traction/traction_filtered"] == "kPa"


def test_dimensionless_units_and_override(tmp_path, result):
    result["units"] = {"length": "cell width", "force": "gamma_max cell width",
                       "/traction/profile/count": "nodes"}
    back = read_archive(write_archive(tmp_path / "a.h5", **result))
    du = back["dataset_units"]
    assert du["/traction/traction"] == "gamma_max cell width/cell width^2"
    assert du["/mesh/reference_positions"] == "cell width" and du["/traction/profile/count"] == "nodes"


@pytest.mark.parametrize("bad", [
    {"solver_report": {"ok": True, "callback": object()}},
    {"extra": {"fields": {"good": np.ones(3), "bad": object()}}},
    {"profile": {"mean": np.ones(3), "label": ["a", "b"]}},
])
def test_atomic_on_failure(tmp_path, result, bad):
    result.update(bad)
    with pytest.raises(TypeError):
        write_archive(tmp_path / "crypt.h5", **result)
    assert list(tmp_path.iterdir()) == []  # no file, no temporary file


def test_failure_keeps_existing_file(tmp_path, result):
    path = write_archive(tmp_path / "crypt.h5", **result)
    before = path.read_bytes()
    bad = dict(result, final_positions=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="final_positions"):
        write_archive(path, **bad)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["crypt.h5"]


def test_shape_and_name_errors(tmp_path, result):
    for change, match in [({"reference_positions": np.zeros((4, 2)), "final_positions": np.zeros((4, 2))}, r"\(N, 3\)"),
                          ({"cell_volumes": np.zeros((2, 2))}, r"\(C,\)"),
                          ({"volume_rel_error": np.zeros(2)}, "volume_rel_error"),
                          ({"topology": {"tri": np.zeros((2, 3))}}, "integer"),
                          ({"traction": {"profile": np.zeros(2)}}, "reserved"),
                          ({"traction": {"a/b": np.zeros(2)}}, "names")]:
        with pytest.raises(ValueError, match=match):
            write_archive(tmp_path / "x.h5", **dict(result, **change))
    assert list(tmp_path.iterdir()) == []


needs_mpl = pytest.mark.skipif(not plots.have_matplotlib(), reason="matplotlib not installed")


@needs_mpl
def test_plots_write_png(tmp_path, mono, result):
    png = b"\x89PNG\r\n\x1a\n"
    p1 = plots.plot_traction_profile(tmp_path / "profile.png", result["profile"], title="test")
    p2 = plots.plot_cross_section(tmp_path / "section.png", mono, result["final_positions"], y_band=0.5)
    p3 = plots.plot_crypt(tmp_path / "crypt.png", mono, result["final_positions"], result["profile"])
    for p in (p1, p2, p3):
        assert p.read_bytes()[:8] == png and p.stat().st_size > 1000
    with pytest.raises(ValueError, match="x must have shape"):
        plots.plot_cross_section(tmp_path / "bad.png", mono, np.zeros((3, 3)), y_band=0.5)


def test_plots_without_matplotlib(tmp_path, monkeypatch, result):
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert not plots.have_matplotlib()
    with pytest.raises(RuntimeError, match=r"pip install cryptinfer\[plot\]"):
        plots.plot_traction_profile(tmp_path / "p.png", result["profile"])
    assert list(tmp_path.iterdir()) == []


def test_h5io_helpers(tmp_path):
    """The one HDF5 helper set: text only where allowed, compression above the threshold,
    units attributes, a flat file staged for publication and removed on failure."""
    from cryptinfer import h5io
    with pytest.raises(TypeError, match="labels"):
        h5io.as_array(np.array(["a", "b"]), "labels")
    assert h5io.as_array(torch.ones(2, dtype=torch.float64), "x").dtype == np.float64
    tmp = h5io.write_flat(tmp_path / "m.h5", {"a/b": np.arange(h5io.COMPRESS_ABOVE, dtype=float),
                                              "names": np.array(["x", "yz"]), "skip": None},
                          {"n": 3, "meta": {"k": 1}}, {"a/b": "kPa"}, compress=True)
    assert not (tmp_path / "m.h5").exists() and tmp.startswith(str(tmp_path / ".m.h5."))
    with h5py.File(tmp) as f:
        assert f["a/b"].compression == "gzip" and f["a/b"].attrs["units"] == "kPa"
        assert [s.decode() for s in f["names"][()]] == ["x", "yz"] and "units" not in f["names"].attrs
        assert "skip" not in f and f.attrs["n"] == 3 and json.loads(f.attrs["meta"]) == {"k": 1}
    plain = h5io.write_flat(tmp_path / "p.h5", {"a": np.zeros(h5io.COMPRESS_ABOVE)}, {}, {})
    with h5py.File(plain) as f:
        assert f["a"].compression is None   # flat archives are not compressed unless asked
    os.unlink(plain)
    with pytest.raises(TypeError):
        h5io.write_flat(tmp_path / "bad.h5", {"o": np.array([object()])}, {}, {})
    with pytest.raises(RuntimeError), h5io.atomic_h5(tmp_path / "c.h5") as f:
        f["x"] = np.ones(2)
        raise RuntimeError("interrupted")
    assert sorted(p.name for p in tmp_path.iterdir()) == [tmp.rsplit("/", 1)[1]]
