"""The forward model across patch sizes and in the study's tension regime (docs/robustness.md):
the stress-free default margin, patch-size convergence of the profile with the default (elastic)
rim, the 8-ring patch at refinement 2, and the pre-run warning for a pattern that reaches the rim."""
import logging
import re

import numpy as np
import pytest

from cryptinfer.inference import unit_profile
from cryptinfer.mesh import APICAL, BASAL, hex_monolayer
from cryptinfer.model import junction_ratios, mesh_quality
from cryptinfer.scene import default_scene
from cryptinfer.scene.profiles import margin_tension
from cryptinfer.scene.run import simulate

R = np.arange(2.0, 30.0 + 1e-9, 2.0)     # um, inside a 6-ring patch (36 um)


def test_default_is_the_study_regime_with_a_stress_free_margin():
    s = default_scene()
    assert s.tension.lateral <= 0.15 * s.tension.apical_peak and s.substrate.rim == "elastic"
    mt = margin_tension(s)
    assert abs(mt["tension"]) < 1e-12 and abs(mt["stress_free_height_um"] - s.tissue.cell_height_um) < 1e-9
    assert margin_tension(s.updated({"tension.lateral": 0.25}))["tension"] < -0.8   # the old default: compressed


@pytest.mark.slow
def test_profile_does_not_depend_on_the_patch_size():
    """Refinement 1, the default (elastic) rim: the profile inside r < 4 cell widths changes by
    less than 3% of its peak from 8 to 10 rings, and the transit-amplifying zone's pull has a
    stable sign and magnitude (within 10%)."""
    assert default_scene().substrate.rim == "elastic"
    prof = {}
    for rings in (8, 10):
        sim = simulate(default_scene().updated({"tissue.rings": rings, "tissue.refinement": 1}))
        assert sim.result.success, (rings, sim.result.message)
        prof[rings] = 1e3 * unit_profile(sim, R, 6.0).numpy() * 4.6
    inside = R < 24.0
    d810 = np.abs(prof[10] - prof[8])[inside].max()
    assert d810 < 0.03 * prof[10].max(), (d810, prof[10].max())
    pull = {k: p[(R > 20) & (R < 30)].min() for k, p in prof.items()}
    assert all(v < -5.0 for v in pull.values()), pull
    assert abs(pull[8] - pull[10]) < 0.1 * abs(pull[10]), pull


@pytest.mark.slow
def test_eight_rings_at_refinement_two():
    sim = simulate(default_scene().updated({"tissue.rings": 8}))
    assert sim.result.success, sim.result.message
    assert float(sim.result.volume_rel_error.max()) < 1e-3


def test_pattern_on_the_rim_is_warned_about_before_the_run(caplog):
    """On 3 rings the basal ring (radius 3 cell widths) lies on the outermost ring: the run
    warns before relaxing, naming the rim cells, and the collapse it predicts is among them."""
    with caplog.at_level(logging.WARNING, logger="cryptinfer.scene.run"):
        sim = simulate(default_scene().updated({"tissue.rings": 3, "output.vtu": False}))
    warn = [r.getMessage() for r in caplog.records if "cell rows of the rim" in r.getMessage()]
    assert warn and "basal ring" in warn[0]
    rim = set(range(19, 37))                         # ring 3 of a 37-cell patch
    named = re.search(r"outermost cells \[([\d, ]+)\]", warn[0])
    assert named and {int(c) for c in named.group(1).split(",")} == rim, warn[0]
    res = sim.result
    if not res.success:
        assert set(res.quality["collapsed_cells"]) <= rim, res.message


def test_a_junction_heading_for_a_t1_is_named():
    """Shrinking one apical junction (its two end vertices moved to 2% of their distance
    apart) is reported by the mesh-quality report as that cell pair, apical, at about 2% of
    its length; nothing else has shrunk."""
    import torch
    mono = hex_monolayer(2, width=6.0, height=18.0, n=1)
    X = torch.tensor(mono.X)
    inner = np.nonzero((mono.edge_kind == APICAL) & (mono.edge_cells.min(1) >= 0))[0]
    j = inner[0]
    a, b = mono.edges[j]
    x = X.clone()
    mid = 0.5 * (X[a] + X[b])
    x[a], x[b] = mid + 0.01 * (X[a] - X[b]), mid - 0.01 * (X[a] - X[b])
    pairs, kinds, ratio = junction_ratios(mono, x, X)
    k = int(np.nonzero((pairs == np.sort(mono.edge_cells[j])).all(1) & (kinds == APICAL))[0][0])
    assert ratio[k] == pytest.approx(0.02, rel=1e-9)
    q = mesh_quality(mono, x, X)
    assert q["shrunk_junctions"][0] == sorted(mono.edge_cells[j].tolist()) and q["shrunk_junction_kinds"][0] == "apical"
    assert q["shrunk_junction_ratios"][0] == pytest.approx(0.02, rel=1e-9)
    # the junctions that share a moved vertex change too, but none shrinks below 10%; at 2%
    # of its length no edge is below the collapse threshold (1%) yet
    assert len(q["shrunk_junctions"]) == 1 and not q["collapsed"]


def _shrunk_apex(mono, scale):
    """``(face, x)``: the central cell's apical face and the undeformed positions (N, 3) with
    that face's nodes moved towards its centre by ``scale`` (its area by ``scale**2``)."""
    import torch
    X = torch.tensor(mono.X)
    f = int(np.nonzero((mono.face_kind == APICAL) & (mono.face_cells[:, 0] == 0))[0][0])
    nodes = np.unique(mono.tri[mono.tri_face == f])
    x = X.clone()
    c = X[nodes].mean(0)
    x[nodes] = c + scale * (X[nodes] - c)
    return f, x


def test_a_constricted_apex_is_named_against_the_reference(caplog):
    """The central cell's apical face shrunk about its centre to 5% of its size (0.25% of
    its area) is reported against the undeformed monolayer, whatever the start the collapse
    check compares with: that face, at 0.25%, and no other; the pipeline's warning names it."""
    import torch
    from cryptinfer.mesh import BASAL
    from cryptinfer.model import constricted_faces
    from cryptinfer.scene.pipeline import warn_constricted
    mono = hex_monolayer(2, width=6.0, height=18.0, n=2)
    X = torch.tensor(mono.X)
    f, x = _shrunk_apex(mono, 0.05)
    kinds, faces, ratios = constricted_faces(mono, x)
    assert faces.tolist() == [f] and kinds.tolist() == [APICAL]
    assert ratios[0] == pytest.approx(0.0025, rel=1e-9) and ratios[1] > 0.5
    q = mesh_quality(mono, x, x)   # against itself: nothing collapsed, yet constricted
    assert not q["collapsed"] and q["constricted_cells"] == [0] and q["constricted_face_kinds"] == ["apical"]
    assert q["min_face_area_ratio"] == pytest.approx(0.0025, rel=1e-9)
    with caplog.at_level(logging.WARNING):
        assert warn_constricted(q)
    assert "apical face of cell 0 at 0.25%" in caplog.text
    assert not warn_constricted(mesh_quality(mono, X, X))
    # a basal face counts as well
    g = int(np.nonzero((mono.face_kind == BASAL) & (mono.face_cells[:, 0] == 5))[0][0])
    nb = np.unique(mono.tri[mono.tri_face == g])
    y = X.clone()
    cb = X[nb].mean(0)
    y[nb] = cb + 0.05 * (X[nb] - cb)
    assert constricted_faces(mono, y)[1].tolist() == [g]


def test_a_constricted_rigid_start_is_warned_about_before_a_gel_solve_at_refinement_1(caplog):
    """A rigid start whose central apex keeps 2.56% of its area (below 3%) is named before
    the gel solve at refinement 1, and not at refinement 2 or when the apex is open."""
    import torch
    from types import SimpleNamespace
    from cryptinfer.scene.pipeline import build, warn_constricted_start
    scene = default_scene().updated({"tissue.rings": 2, "tissue.refinement": 1, "substrate.kind": "neo-hookean",
                                     "substrate.rim": "rollers", "substrate.layers": 2, "solver.max_outer": 1,
                                     "output.png": False, "output.vtu": False})
    b = build(scene)
    mono = b.mono
    X = torch.tensor(mono.X)
    _, x = _shrunk_apex(mono, 0.16)
    with caplog.at_level(logging.WARNING, logger="cryptinfer.scene.run"):
        assert warn_constricted_start(mono, x, 1)
        assert not warn_constricted_start(mono, x, 2) and not warn_constricted_start(mono, X, 1)
    assert "apical face of cell 0 at 2.6%" in caplog.text and caplog.text.count("already below 3%") == 1
    caplog.clear()
    start = SimpleNamespace(success=True, x=x, params=b.params, message="")
    with caplog.at_level(logging.INFO, logger="cryptinfer.scene.run"):
        simulate(scene, rigid_start=start)
    msgs = [r.getMessage() for r in caplog.records]
    warned = next(i for i, m in enumerate(msgs) if "already below 3%" in m)
    assert warned < next(i for i, m in enumerate(msgs) if m.startswith("relaxing the tissue on the gel"))


def _squeezed_junction(mono, j, factor):
    """The undeformed positions (N, 3) with junction edge ``j``'s two end nodes moved
    towards their midpoint, to ``factor`` of their distance apart."""
    import torch
    X = torch.tensor(mono.X)
    a, b = mono.edges[j]
    x = X.clone()
    mid = 0.5 * (X[a] + X[b])
    x[a], x[b] = mid + 0.5 * factor * (X[a] - X[b]), mid - 0.5 * factor * (X[a] - X[b])
    return X, x


def test_a_collapse_is_told_apart_as_extrusion_intercalation_or_mesh_artefact():
    """The collapse report says what the cells were doing (docs/robustness.md): the central
    apex shrunk to 2% of its size (0.04% of its area) is an extrusion of cell 0; an apical
    junction squeezed to 0.4% of its length an intercalation of its two cells, at the rim
    only when both are rim cells; a node inside a lateral face moved onto its neighbour, the
    cells keeping their shape, a mesh artefact; and the solver's collapse message carries it."""
    import torch
    from cryptinfer.mesh import LATERAL
    from cryptinfer.solver.relax import _collapse_account
    mono = hex_monolayer(2, width=6.0, height=18.0, n=2)
    X = torch.tensor(mono.X)
    _, x = _shrunk_apex(mono, 0.02)
    q = mesh_quality(mono, x, X)
    assert q["collapsed"] and q["collapse_mechanism"] == "extrusion" and not q["collapse_at_rim"]
    assert "cell 0's apical face at 0.04% of its area" in q["collapse_reason"]
    assert "extrusion" in _collapse_account(q) and "junctions shrunk with it" in _collapse_account(q)

    coarse = hex_monolayer(2, width=6.0, height=18.0, n=1)   # an edge is a whole junction
    rim = set(coarse.rim_cells.tolist())
    both = coarse.edge_cells.min(1) >= 0
    apical = np.nonzero((coarse.edge_kind == APICAL) & both)[0]
    inner = next(j for j in apical if not set(coarse.edge_cells[j].tolist()) & rim)
    outer = next(j for j in apical if set(coarse.edge_cells[j].tolist()) <= rim)
    for j, at_rim in ((inner, False), (outer, True)):
        X, x = _squeezed_junction(coarse, j, 0.004)
        q = mesh_quality(coarse, x, X)
        cells = tuple(sorted(coarse.edge_cells[j].tolist()))
        assert q["collapsed"] and q["collapse_mechanism"] == "intercalation", q["collapse_reason"]
        assert q["collapse_at_rim"] is at_rim
        assert f"apical {cells} at 0.4%" in q["collapse_reason"]
        assert ("on the rim" in q["collapse_reason"]) is at_rim
        assert "towards a T1 (cells" not in _collapse_account(q)   # named once, in the reason

    X = torch.tensor(mono.X)
    # a node inside one lateral face (on no junction) moved to 0.5% of its distance to a neighbour
    lat = np.nonzero(mono.face_kind[mono.tri_face] == LATERAL)[0]
    owner = {}
    for t in range(mono.n_tri):
        for v in mono.tri[t]:
            owner.setdefault(int(v), set()).add(int(mono.tri_face[t]))
    on_junction = set(np.asarray(mono.edges)[(mono.edge_kind == APICAL) | (mono.edge_kind == BASAL)].ravel().tolist())
    v = next(int(v) for v in np.unique(mono.tri[lat]) if len(owner[int(v)]) == 1 and int(v) not in on_junction
             and mono.face_kind[next(iter(owner[int(v)]))] == LATERAL)
    t = next(t for t in lat if v in mono.tri[t])
    w = int(next(u for u in mono.tri[t] if u != v))
    X = torch.tensor(mono.X)
    x = X.clone()
    x[v] = X[w] + 0.005 * (X[v] - X[w])
    q = mesh_quality(mono, x, X)
    assert q["collapsed"] and q["collapse_mechanism"] == "mesh" and "mesh artefact" in q["collapse_reason"]
    assert q["min_junction_ratio"] > 0.1
    # a constricted apex elsewhere (already there at the start) does not make this an extrusion
    _, y = _shrunk_apex(mono, 0.05)
    y[v] = y[w] + 0.005 * (X[v] - X[w])
    q = mesh_quality(mono, y, _shrunk_apex(mono, 0.05)[1])
    assert q["constricted_cells"] == [0] and 0 not in q["collapsed_cells"]
    assert q["collapsed"] and q["collapse_mechanism"] == "mesh", q["collapse_reason"]
    # nothing collapsed: no mechanism
    q = mesh_quality(mono, X, X)
    assert not q["collapsed"] and q["collapse_mechanism"] == "" and q["collapse_reason"] == ""
