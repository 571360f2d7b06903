"""The traction stopping rule, float32's floor, the solver presets and the accuracy-vs-time
study (docs/accuracy.md)."""
import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from cryptinfer.scene import PRESETS, SceneError, default_scene, scene_from_toml_string
from cryptinfer.scene.pipeline import FLOAT32_TRACTION_FLOOR, build, relax_options
from cryptinfer.scene.run import simulate
from cryptinfer.solver import relax
from cryptinfer.traction import radial_profile

ROOT = Path(__file__).resolve().parent.parent
# 2 rings on rollers: the default pattern's centre, seconds per relax
SMALL = {"tissue.rings": 2, "substrate.rim": "rollers"}
EDGES = list(np.arange(0.0, 12.1, 2.0))


def _profile(sim) -> np.ndarray:
    tr = sim.traction
    return np.asarray(radial_profile(tr["points"], tr["traction_filtered"], tr["weight"], bins=EDGES, sectors=1)["mean"])


def _residual_traction(sim) -> float:
    """max_j |(B^T grad W)_j| / a_j at the result, recomputed from the positions."""
    model, x, params = sim.model, sim.result.x, sim.result.params
    dofs = model.rigid_substrate_dofs(rim=sim.scene.substrate.rim)
    xx = x.detach().clone().requires_grad_(True)
    (G,) = torch.autograd.grad(model.energy(xx, params), xx)
    dk = model.reduced_dofs(x, dofs)
    g = dk.restrict(G.reshape(-1)).detach().numpy()
    a = abs(dk.B).T @ model.node_areas(x).repeat_interleave(3).numpy()
    return float(np.max(np.abs(g) / a))


def test_node_areas_sum_to_the_surface_area():
    """Lumped areas: the prism patch's surface (apical + basal hexagons, lateral rectangles
    counted once per face) exactly."""
    sim_scene = default_scene().updated(dict(SMALL, **{"tissue.refinement": 2}))
    b = build(sim_scene)
    mono, model = b.mono, b.model
    A = model.node_areas(model.x0())
    w, h = sim_scene.tissue.cell_width_um, sim_scene.tissue.cell_height_um
    hexagon = math.sqrt(3) / 2 * w**2        # cell area of a hexagonal lattice of spacing w
    side = w / math.sqrt(3)                  # hexagon edge
    cells = mono.n_cells
    edges_lateral = len({f for f, k in enumerate(np.asarray(mono.face_kind)) if k not in (0, 1)})
    expected = 2 * cells * hexagon + edges_lateral * side * h
    assert float(A.sum()) == pytest.approx(expected, rel=1e-9)
    assert bool((A > 0).all())


@pytest.mark.slow
def test_traction_rule_is_refinement_independent():
    """The same traction_tol_kPa at refinements 1, 2, 3: the residual traction (recomputed
    from the positions) is below it in each, and the profile's change between refinements shrinks."""
    tol = 1e-4
    profiles = []
    for n in (1, 2, 3):
        sim = simulate(default_scene().updated(dict(SMALL, **{"tissue.refinement": n, "solver.traction_tol_kPa": tol})))
        r = sim.result
        assert r.success, r.message
        assert r.traction_residual <= tol
        assert _residual_traction(sim) <= tol * (1 + 1e-6)
        profiles.append(_profile(sim))
    d12 = np.nanmax(np.abs(profiles[1] - profiles[0]))
    d23 = np.nanmax(np.abs(profiles[2] - profiles[1]))
    assert d23 < 0.7 * d12, (d12, d23)


def test_relative_rule_is_looser_on_finer_meshes():
    """What the traction rule fixes: one relative gtol leaves a residual traction that grows
    with the refinement (nodal forces scale with the nodes' areas)."""
    out = []
    for n in (1, 2):
        scene = default_scene().updated(dict(SMALL, **{"tissue.refinement": n, "solver.gtol": 1e-6,
                                                       "solver.traction_tol_kPa": None}))
        assert relax_options(scene).traction_tol is None
        sim = simulate(scene)
        assert sim.result.success
        out.append(sim.result.gtol_abs / float(sim.model.node_areas(sim.result.x).min()))
    assert out[1] > 3 * out[0]


@pytest.mark.slow
def test_float32_below_its_floor_is_refused_and_a_stall_stops_early():
    n = 1
    floor = FLOAT32_TRACTION_FLOOR * n * 4.6 / 6.0
    scene = default_scene().updated(dict(SMALL, **{"tissue.refinement": n, "solver.dtype": "float32",
                                                   "solver.traction_tol_kPa": 0.5 * floor}))
    with pytest.raises(SceneError, match="float32 resolves"):
        build(scene)
    # past the refusal (the API): the solve reports a stall within a bounded number of steps
    ok = scene.updated({"solver.traction_tol_kPa": 2 * floor})
    b = build(ok)
    opts = relax_options(ok).__class__(**{**relax_options(ok).__dict__, "traction_tol": 1e-7})
    res = relax(b.model, b.params, b.model.rigid_substrate_dofs(rim="rollers"), options=opts)
    assert not res.success
    assert "stalled" in res.message and "below what this dtype resolves" in res.message
    assert res.n_outer < 10   # reported at the outer step where it happens, not run to max_outer


@pytest.mark.slow
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_preset_error_against_a_tighter_run(preset):
    """Each preset on the small patch, against the same mesh with 100x tighter tolerances:
    the tolerance's own error in the filtered normal traction (node by node: the meshes are
    the same) is below what docs/accuracy.md states (PRESET_TOLERANCE_ERROR, relative to
    the largest traction)."""
    from cryptinfer.scene.config import PRESET_TOLERANCE_ERROR
    scene = default_scene().updated(dict(SMALL, **{"solver.preset": preset}))
    assert scene.tissue.refinement == PRESETS[preset]["tissue.refinement"]
    assert scene.solver.traction_tol_kPa == PRESETS[preset]["solver.traction_tol_kPa"]
    a = simulate(scene)
    tight = scene.updated({"solver.traction_tol_kPa": scene.solver.traction_tol_kPa / 100,
                           "solver.xtol": scene.solver.xtol / 100})
    b = simulate(tight)
    assert a.result.success and b.result.success
    ta, tb = (s.traction["traction_filtered"].numpy() for s in (a, b))
    err = np.abs(ta - tb).max() / np.abs(tb).max()
    assert err < PRESET_TOLERANCE_ERROR[preset], err


def test_presets_resolve_and_explicit_keys_override():
    s = scene_from_toml_string('[solver]\npreset = "fast"\n[tissue]\nrefinement = 3\n')
    assert s.tissue.refinement == 3 and s.solver.traction_tol_kPa == PRESETS["fast"]["solver.traction_tol_kPa"]
    acc = default_scene().updated({"solver.preset": "accurate"})
    for dotted, v in PRESETS["accurate"].items():
        sec, key = dotted.split(".")
        assert getattr(getattr(acc, sec), key) == v
    # a preset's continuation is capped to what the refinement allows
    odd = scene_from_toml_string('[solver]\npreset = "accurate"\n[tissue]\nrefinement = 3\n')
    assert odd.solver.continuation == 0
    # the default scene is the balanced preset, and the dataclass defaults are too
    d = default_scene()
    for dotted, v in PRESETS["balanced"].items():
        sec, key = dotted.split(".")
        assert getattr(getattr(d, sec), key) == v
    with pytest.raises(SceneError, match="exclude each other"):
        scene_from_toml_string("[solver]\ngtol = 1e-8\ntraction_tol_kPa = 1e-4\n")
    with pytest.raises(SceneError, match="preset"):
        scene_from_toml_string('[solver]\npreset = "quick"\n')


def test_cli_preset_flag(tmp_path):
    from cryptinfer.cli import build_parser
    args = build_parser().parse_args(["run", "--preset", "fast", "--out", str(tmp_path)])
    assert args.preset == "fast"


def _load_study():
    spec = importlib.util.spec_from_file_location("accuracy_vs_time", ROOT / "experiments" / "accuracy_vs_time.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_pareto_front():
    study = _load_study()
    front = study._pareto([1.0, 2.0, 3.0, 2.0, float("nan")], [0.5, 0.1, 0.2, 0.1, 0.0])
    assert front == [True, True, False, True, False]


@pytest.mark.slow
def test_study_smoke(tmp_path):
    """The study at smoke size: its tables have the columns docs/accuracy.md describes."""
    study = _load_study()
    assert study.main(["--smoke", "--workflows", "crypt,msm", "--out", str(tmp_path), "--jobs", "2"]) == 0
    data = json.loads((tmp_path / "accuracy_vs_time.json").read_text())
    assert {"machine", "date", "command", "threads_per_case"} <= set(data["meta"])
    for wf in ("crypt", "msm"):
        rows = data["tables"][wf]
        assert rows
        for c in study.COLUMNS[wf]:
            assert all(c in r or (c == "traction_tol_kPa" and "tol" in r) or not r.get("success") for r in rows), c
        assert any(r["front"] for r in rows)
    md = (tmp_path / "accuracy_vs_time.md").read_text()
    for c in study.COLUMNS["crypt"]:
        assert c in md
    crypt = {(r["refinement"], r["dtype"], r["continuation"], r["tol"]): r for r in data["tables"]["crypt"]}
    # the float32 case converges to its own floor and reports its accuracy
    f32 = crypt[(1, "float32", 0, 1e-1)]
    assert f32["success"] and f32["profile_max_rel"] > 0
    # refinement, not the tolerance, decides the error at these tolerances
    assert crypt[(2, "float64", 0, 1e-3)]["profile_max_rel"] < crypt[(1, "float64", 0, 1e-4)]["profile_max_rel"]
    # MSM converges with the nodes in float64
    msm = sorted((r for r in data["tables"]["msm"] if r["dtype"] == "float64"), key=lambda r: r["nodes"])
    errs = [r["sigma_err_rel"] for r in msm]
    assert all(a > b for a, b in zip(errs, errs[1:]))
