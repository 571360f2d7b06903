"""Scene files (TOML) and tension profiles: validation, defaults, CSV profiles, Neumann margin."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cryptinfer.mesh import APICAL, hex_monolayer
from cryptinfer.scene import (DEFAULT_SCENE_PATH, MeasuredProfile, ParametricProfile, Scene, SceneError,
                              default_scene, load_scene, neumann_margin, parse_scene, read_profile_csv,
                              scene_from_toml_string, scene_profile, tension_pattern)

REPO = Path(__file__).resolve().parent.parent
DATA_CSV = REPO / "data" / "crypt_profile_default.csv"


@pytest.fixture(scope="module")
def mono6():
    return hex_monolayer(6, width=6.0, height=18.0, n=1)


def _write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# -- defaults and round trips --------------------------------------------------------------

def test_default_scene_loads_and_round_trips():
    s = default_scene()
    assert isinstance(s, Scene)
    assert s.tissue.rings == 6 and s.tissue.cell_width_um == 6.0 and s.tissue.cell_height_um == 18.0
    assert s.tension.gamma_max_mN_per_m == 4.6 and s.substrate.kind == "rigid"
    assert s.output.traction_filter_width_um == s.tissue.cell_width_um  # None -> cell width
    d = s.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert parse_scene(d) == s
    assert parse_scene(json.loads(json.dumps(d))) == s
    assert scene_from_toml_string("") == s
    with pytest.raises(Exception):
        s.tissue.rings = 3  # frozen


def test_default_toml_equals_default_scene():
    s = load_scene(DEFAULT_SCENE_PATH)
    assert s == default_scene()
    assert s.source == str(DEFAULT_SCENE_PATH)


def test_toml_int_where_float_expected_is_fine(tmp_path):
    s = load_scene(_write(tmp_path, "[tissue]\ncell_width_um = 5\n[output]\ntraction_filter_width_um = 4\n"))
    assert s.tissue.cell_width_um == 5.0 and isinstance(s.tissue.cell_width_um, float)
    assert s.output.traction_filter_width_um == 4.0


def test_updated_overrides_validate():
    s = default_scene().updated({"tension.basal_peak": 0.8, "tissue.cell_width_um": 7})
    assert s.tension.basal_peak == 0.8 and s.output.traction_filter_width_um == 7.0
    with pytest.raises(SceneError, match=r"\[tension\] basal_peak"):
        default_scene().updated({"tension.basal_peak": "high"})


# -- validation errors name the file and the key -------------------------------------------

@pytest.mark.parametrize("text, key", [
    ("[tissue]\nringz = 3\n", "ringz"),                                  # unknown key
    ("[tisue]\nrings = 3\n", "tisue"),                                   # unknown section
    ("[tissue]\ncell_width_um = \"six\"\n", "cell_width_um"),            # string for a float
    ("[tissue]\nrings = 3.0\n", "rings"),                                # float for an int
    ("[output]\nvtu = 1\n", "vtu"),                                      # int for a bool
    ("[tissue]\ncell_width_um = true\n", "cell_width_um"),               # bool for a float
    ("[tissue]\ncell_width_um = -2\n", "cell_width_um"),                 # negative width
    ("[tissue]\nrefinement = 0\n", "refinement"),                        # zero refinement
    ("[tissue]\ntessellation = \"square\"\n", "tessellation"),           # bad choice
    ("[tension]\napical_width = nan\n", "apical_width"),                 # non-finite
    ("[substrate]\nkind = \"gel\"\n", "kind"),                           # unknown substrate
    ("[substrate]\nkind = \"neo-hookean\"\nnu = 0.5\n", "nu"),            # incompressible: no lam
    ("[substrate]\nkind = \"neo-hookean\"\ngrading = 0.5\n", "grading"),  # thick layers on top
    ("[substrate]\nkind = \"neo-hookean\"\nE_kPa = 0\n", "E_kPa"),        # no stiffness
    ("[tension]\nsource = \"profile\"\n", "profile_file"),              # required iff profile
    ("[tension]\nprofile_file = \"x.csv\"\n", "profile_file"),          # ... and only then
    ("tissue = 3\n", "tissue"),                                          # section not a table
    ("[tissue\n", "invalid TOML"),                                       # syntax error
    ("[tissue]\nrefinement = 3\n[solver]\ncontinuation = 1\n", "continuation"),  # 3 not divisible by 2
    ("[effects]\nline_tension = true\n[solver]\ncontinuation = 1\n", "line_tension"),
    ("[solver]\ncontinuation = -1\n", "continuation"),
])
def test_scene_errors_name_file_and_key(tmp_path, text, key):
    p = _write(tmp_path, text, name="my_scene.toml")
    with pytest.raises(SceneError) as e:
        load_scene(p)
    msg = str(e.value)
    assert "my_scene.toml" in msg and key in msg, msg
    assert isinstance(e.value, ValueError)


def test_error_message_format(tmp_path):
    with pytest.raises(SceneError) as e:
        load_scene(_write(tmp_path, "[tissue]\ncell_width_um = -2\n"))
    assert "scene.toml: [tissue] cell_width_um must be a number in [0.5, 100] um, got -2 (integer)" in str(e.value)
    sc = load_scene(_write(tmp_path, "[substrate]\nkind = \"neo-hookean\"\nE_kPa = 2.5\n"))
    assert sc.substrate.kind == "neo-hookean" and sc.substrate.E_kPa == 2.5 and sc.substrate.sides == "rollers"


def test_missing_scene_file_is_scene_error(tmp_path):
    with pytest.raises(SceneError, match="nope.toml"):
        load_scene(tmp_path / "nope.toml")


# -- profile CSV ---------------------------------------------------------------------------

def _csv(tmp_path, text, name="prof.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("text, column, row", [
    ("radius,apical,basal\n0,1,1\n1,nan,1\n2,1,1\n", "apical", "data row 2"),
    ("radius,apical,basal\n0,1,1\n2,1,1\n1,1,1\n", "radius", "data row 3"),
    ("radius,apical,basal\n0,1,1\n1,1,1\n1,1,1\n", "radius", "data row 3"),
    ("radius,apical,basal\n0,1,1\n1,abc,1\n", "apical", "data row 2"),
    ("radius,apical,basal\n0,1,1\n1,1,-1\n", "basal", "data row 2"),
    ("radius,apical,basal,lateral\n0,1,1,0.1\n1,1,1\n", "lateral", "data row 2"),  # ragged
])
def test_profile_csv_errors_name_file_column_row(tmp_path, text, column, row):
    p = _csv(tmp_path, text)
    with pytest.raises(SceneError) as e:
        read_profile_csv(p)
    msg = str(e.value)
    assert "prof.csv" in msg and repr(column) in msg and row in msg, msg


@pytest.mark.parametrize("text, needle", [
    ("radius,apical\n0,1\n1,1\n", "'basal'"),           # missing column
    ("r,apical,basal\n0,1,1\n1,1,1\n", "'radius'"),     # missing radius column
    ("radius,apical,basal\n0,1,1\n", "at least 2"),     # one row
    ("radius,apical,basal\n0,0,0\n1,0,0\n", "zero"),    # nothing to normalise
])
def test_profile_csv_structure_errors(tmp_path, text, needle):
    with pytest.raises(SceneError) as e:
        read_profile_csv(_csv(tmp_path, text))
    assert "prof.csv" in str(e.value) and needle in str(e.value)


def test_profile_csv_normalised_and_linear(tmp_path):
    p = _csv(tmp_path, "# a comment\nradius,apical,basal\n0,200,50\n2,100,100\n4,0,150\n")
    prof = read_profile_csv(p, lateral=0.2)
    assert isinstance(prof, MeasuredProfile)
    assert max(prof.apical_values.max(), prof.basal_values.max()) == 1.0 and prof.scale == 200.0
    np.testing.assert_allclose(prof.apical([0, 1, 3, 4]), [1.0, 0.75, 0.25, 0.0])
    np.testing.assert_allclose(prof.basal([1, 3]), [0.375, 0.625])
    np.testing.assert_allclose(prof.apical([-1, 10]), [1.0, 0.0])      # constant beyond the ends
    np.testing.assert_allclose(prof.lateral([0, 5]), [0.2, 0.2])        # no lateral column


def test_profile_csv_radius_um_and_lateral_column(tmp_path):
    p = _csv(tmp_path, "radius_um,apical,basal,lateral\n0,4,2,1\n12,2,2,1\n")
    with pytest.raises(SceneError, match="cell_width_um"):
        read_profile_csv(p)
    prof = read_profile_csv(p, cell_width_um=6.0)
    np.testing.assert_allclose(prof.radius, [0.0, 2.0])
    np.testing.assert_allclose(prof.apical(1.0), 0.75)
    np.testing.assert_allclose(prof.lateral([0.0, 1.0]), [0.25, 0.25])  # same scale as apical/basal


def test_relative_profile_file_resolves_against_scene_dir(tmp_path, monkeypatch):
    sub = tmp_path / "scenes"
    sub.mkdir()
    (sub / "prof.csv").write_text("radius,apical,basal\n0,2,1\n3,1,2\n", encoding="utf-8")
    scene_path = _write(sub, "[tension]\nsource = \"profile\"\nprofile_file = \"prof.csv\"\n")
    monkeypatch.chdir(tmp_path)  # the working directory must not matter
    s = load_scene(scene_path)
    assert Path(s.tension.profile_file) == (sub / "prof.csv").resolve()
    assert parse_scene(s.to_dict()) == s  # absolute path round-trips
    prof = scene_profile(s)
    assert isinstance(prof, MeasuredProfile) and prof.apical(0.0) == 1.0


# -- tension pattern and Neumann margin ----------------------------------------------------

def test_default_pattern_has_positive_neumann_margin(mono6):
    s = default_scene()
    g = tension_pattern(mono6, s)
    assert g.shape == (mono6.n_faces, 2) and g.dtype == torch.float64
    assert abs(float(g.max()) - 1.0) < 1e-12  # the pattern maximum is gamma_max
    res = neumann_margin(mono6, g)
    assert res["min_margin"] > 0.05, res     # 0.063 with lateral 0.1 (the study's regime)
    assert res["kind"] in ("apical", "basal") and res["face"] >= 0 and min(res["cells"]) >= 0
    # the centre cell carries the apical peak
    centre_apical = np.nonzero((mono6.face_kind == APICAL) & (mono6.face_cells[:, 0] == 0))[0]
    assert float(g[centre_apical[0], 0]) == pytest.approx(1.0)


def test_neumann_margin_detects_violation(mono6):
    s = default_scene().updated({"tension.lateral": 0.01, "tension.apical_width": 0.7})
    res = neumann_margin(mono6, tension_pattern(mono6, s))
    assert res["min_margin"] < 0 and res["kind"] == "apical"


def test_shipped_csv_profile_pattern(mono6, tmp_path):
    s = default_scene().updated({"tension.source": "profile", "tension.profile_file": str(DATA_CSV)})
    g = tension_pattern(mono6, s)
    assert float(g.max()) <= 1.0 + 1e-12
    assert neumann_margin(mono6, g)["min_margin"] > 0


def test_parametric_profile_shape():
    p = ParametricProfile.from_config(default_scene().tension)
    assert p.apical(0.0) == pytest.approx(1.0) and p.basal(3.0) == pytest.approx(0.45)
    assert p.apical(50.0) == pytest.approx(0.3) and p.basal(50.0) == pytest.approx(0.3)
    wide = ParametricProfile(broadening=2.0)
    assert wide.apical(0.0) == pytest.approx(1.0) and wide.apical(3.0) > p.apical(3.0)


def test_pattern_rejects_unit_mismatch():
    with pytest.raises(ValueError, match="cell width"):
        tension_pattern(hex_monolayer(1, width=1.0, n=1), default_scene())


def test_the_scene_offers_the_rims_the_model_and_the_gel_take():
    """``[substrate] rim`` lists the rim conditions of the rigid-substrate model
    (:data:`cryptinfer.model.RIMS`; the scene module stays free of torch, so it keeps its own
    copy), and the gel's are among them."""
    from dataclasses import fields

    from cryptinfer.gel import GEL_RIMS
    from cryptinfer.model import RIMS
    from cryptinfer.scene import SubstrateConfig
    rim = next(f for f in fields(SubstrateConfig) if f.name == "rim")
    assert rim.metadata["choices"] == RIMS and set(GEL_RIMS) <= set(RIMS)
