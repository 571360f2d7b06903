"""The crypt on a deformable neo-Hookean gel: joint solve, hard cases, the rigid limit, force balance, outputs."""

import meshio
import numpy as np
import pytest
import torch

from cryptinfer.archive import read_archive
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import run_scene, simulate

SMALL = {"tissue.rings": 2, "tissue.refinement": 1, "substrate.rim": "rollers", "substrate.kind": "neo-hookean",
         "substrate.thickness_um": 20.0, "substrate.layers": 3, "output.png": False}


def _gel(rigid=None, **kw):
    o = dict(SMALL)
    o.update({k if "." in k else f"substrate.{k}": v for k, v in kw.items()})
    return simulate(default_scene().updated(o), rigid_start=None if rigid is None else rigid.result)


def _check_stable(sim):
    res = sim.result
    assert res.success, res.message
    x = res.x
    assert torch.isfinite(x).all()
    assert res.quality["gel_min_J"] > 0 and res.quality["n_flipped"] == 0
    # what the stopping rule may leave unbalanced, relative to the forces (sums of |force|):
    # the residual traction it allows over the mean normal traction (or the relative rule's gtol)
    o = res.options
    bound = (o["traction_tol"] / float(sim.interface["normal_traction"].abs().mean())
             if o["traction_tol"] is not None else o["gtol"])
    assert float(sim.balance["relative"]) < bound


@pytest.fixture(scope="module")
def soft_and_rigid():
    rigid = simulate(default_scene().updated({k: v for k, v in SMALL.items()
                                              if not k.startswith("substrate") or k == "substrate.rim"}))
    return _gel(rigid, E_kPa=1.0), rigid


def test_gel_run_converges_and_balances_forces(soft_and_rigid):
    """The tissue's load on the gel balances the reactions at the gel's fixed bottom and rollers."""
    gel, rigid = soft_and_rigid
    _check_stable(gel)
    bal = gel.balance
    assert float(torch.linalg.vector_norm(bal["interface"])) > 1.0  # a real load (nN), not a trivial zero
    # the crypt centre is pushed into the gel and the surface moves down there
    itf = gel.interface
    centre = int(torch.argmin(torch.linalg.vector_norm(itf["points"], dim=1)))
    assert float(itf["indentation"][centre]) < 0
    assert "gel" in gel.result.breakdown and "gel" not in rigid.result.breakdown


def test_stiffer_gel_indents_less_and_approaches_the_rigid_profile(soft_and_rigid):
    soft, rigid = soft_and_rigid
    sims = [soft, _gel(rigid, E_kPa=10.0), _gel(rigid, E_kPa=100.0)]
    depth = [float(-s.interface["indentation"].min()) for s in sims]
    assert depth[0] > depth[1] > depth[2] > 0
    ref = rigid.profile["mean"].detach().numpy()
    diffs = [float(np.nanmax(np.abs(s.profile["mean"].detach().numpy() - ref))) for s in sims]
    assert diffs[0] > diffs[1] > diffs[2], diffs
    assert diffs[2] < 0.1 * np.nanmax(np.abs(ref)), (diffs, np.nanmax(np.abs(ref)))


@pytest.mark.parametrize("nu", [0.49, 0.499])
def test_nearly_incompressible_gels_stay_stable(nu, soft_and_rigid):
    _check_stable(_gel(soft_and_rigid[1], E_kPa=1.0, nu=nu))


def test_an_isotropic_top_layer_needs_fewer_cg_iterations_for_the_same_equilibrium(soft_and_rigid):
    """Eight layers graded by 1.5 over 20 um make a 0.4 um top layer under 3.6 um interface
    triangles. The isotropic top (the default) would make the top layer as thick as the
    interface edge; 8 layers of 2.5 um are already thinner, so it takes uniform layers. Same
    indentation within 1%, at most 0.7x the CG iterations per Newton step (measured: 7.9
    against 14.6). On 30 um and 6 layers the grading is lowered to a ratio in (1, 1.5) whose
    top layer is exactly the interface edge."""
    rigid = soft_and_rigid[1]
    iso, flat = (_gel(rigid, E_kPa=1.0, layers=8, isotropic_top=v) for v in (True, False))
    g_iso, g_flat = iso.coupled.gel, flat.coupled.gel
    assert g_flat.grading == pytest.approx(1.5) and g_flat.depths[1] < 0.5
    assert iso.coupled.interface_edge > 2.5 and g_iso.grading == pytest.approx(1.0) and g_iso.depths[1] == pytest.approx(2.5)
    assert iso.result.success and flat.result.success
    d_iso, d_flat = (float(-s.interface["indentation"].min()) for s in (iso, flat))
    assert d_iso == pytest.approx(d_flat, rel=1e-2)
    cg = [s.result.ncg / s.result.nit for s in (iso, flat)]
    assert cg[0] < 0.7 * cg[1], cg
    from cryptinfer.gel import TissueOnGel
    c = TissueOnGel(iso.coupled.tissue, 30.0, 6, 1.5, x_start=rigid.result.x)
    assert c.gel.depths[1] == pytest.approx(c.interface_edge, rel=1e-9) and 1.0 < c.gel.grading < 1.5
    assert TissueOnGel(iso.coupled.tissue, 30.0, 6, 1.5, x_start=rigid.result.x, isotropic_top=False).gel.depths[1] < 1.5


def test_start_from_the_flat_monolayer_reaches_an_equilibrium():
    """start = "flat": the gel is stress-free under the flat monolayer and the joint solve
    starts there (no rigid pre-relaxation)."""
    sim = _gel(E_kPa=1.0, start="flat")
    _check_stable(sim)
    assert sim.rigid_start is None


def test_very_soft_gel_with_large_indentation_stays_stable():
    sim = _gel(E_kPa=0.02, thickness_um=8.0, layers=3)
    _check_stable(sim)
    assert float(-sim.interface["indentation"].min()) > 0.15 * 8.0    # 18% of the gel: saturated (E / 2: +2%)


def test_float32_gel_run():
    sim = _gel(E_kPa=1.0, **{"solver.dtype": "float32", "solver.gtol": 1e-4, "solver.xtol": 1e-4,
                            "effects.volume": "augmented", "effects.kappa": 100.0})
    res = sim.result
    assert res.success, res.message
    assert res.x.dtype == torch.float32 and res.quality["gel_min_J"] > 0


def test_gel_outputs_are_written_and_rigid_scenes_build_no_gel(tmp_path):
    out = tmp_path / "gel"
    summary = run_scene(default_scene().updated(dict(SMALL, **{"substrate.E_kPa": 5.0})), out)
    assert summary["success"] and summary["gel_tetrahedra"] > 0
    a = read_archive(out / "crypt.h5")
    g = a["gel"]
    d = np.diff(g["mesh"]["depths"])  # the layering used, as summary.json states it
    assert summary["gel_top_layer_um"] == pytest.approx(d[0]) and summary["gel_grading"] == pytest.approx(d[1] / d[0])
    assert set(g) >= {"mesh", "interface", "profiles", "moduli"}
    assert g["moduli"]["mu_kPa"] == pytest.approx(5.0 / (2 * 1.45))
    assert a["dataset_units"]["/gel/interface/radial_traction"] == "kPa"
    assert a["dataset_units"]["/gel/interface/indentation"] == "um"
    m = meshio.read(out / "gel.vtu")
    assert m.cells[0].type == "tetra" and m.point_data["displacement"].shape == (len(m.points), 3)
    assert np.abs(m.point_data["displacement"]).max() > 0
    # rigid scene: no gel mesh, no gel term, no gel file
    out2 = tmp_path / "rigid"
    run_scene(default_scene().updated({"tissue.rings": 1, "tissue.refinement": 1, "substrate.rim": "rollers",
                                       "output.png": False}), out2)
    assert not (out2 / "gel.vtu").exists() and read_archive(out2 / "crypt.h5")["gel"] is None


def test_refined_interface_balances_and_reports_the_coupling_residual():
    """At refinement 2 the basal cell vertices host slaved lateral nodes: the node-wise
    tissue force differs from the gel's load there by the slaved share (reported), while the
    gel's load (the traction) balances the supports."""
    sim = _gel(E_kPa=0.5, **{"tissue.rings": 1, "tissue.refinement": 2})
    _check_stable(sim)
    bal = sim.balance
    assert float(bal["relative"]) < 1e-6
    assert 0 <= float(bal["coupling_residual"]) < 1e-2


@pytest.mark.parametrize("refinement", [1, 2])
def test_elastic_rim_on_a_gel_margin_slides_radially_with_upright_edges(refinement):
    """With a gel margin the tissue's rim keeps its elastic condition in the joint solve: rim
    nodes move only radially and in z (no azimuthal displacement), the rim's vertical edges
    stay upright (apical and basal vertex share their radial displacement), the rim's basal
    nodes move with the gel's surface, and the gel's own load balances its supports. At
    refinement 2 the rim's basal junction nodes are gel surface nodes with two unknowns
    (``e_r`` and z) of their own."""
    # 3 rings at lateral 0.15 (its stress-free height 12 um), where the elastic rim converges
    # on the rigid substrate (docs/robustness.md)
    sim = _gel(E_kPa=1.0, **{"tissue.rings": 3, "tissue.refinement": refinement, "substrate.rim": "elastic",
                             "substrate.margin_um": 12.0, "tension.lateral": 0.15, "tissue.cell_height_um": 12.0})
    assert sim.rigid_start.success
    _check_stable(sim)
    mono, coupled = sim.mono, sim.coupled
    assert coupled.rim == "elastic" and coupled.gel.n_tets > 3 * 6 * 37 * refinement**2 * 3   # the margin's too
    x = sim.result.x.detach().numpy()[: mono.n_nodes]
    X0 = np.asarray(coupled.gel.X)[: mono.n_nodes]   # the gel's stress-free top: the rigid start
    X = np.asarray(mono.X)
    # the rim's basal nodes (cell vertices and, at refinement 2, junction midpoints) slide
    # radially from the joint solve's start (the rigid-substrate equilibrium)
    basal_rim = np.nonzero(mono.boundary & mono.basal)[0]
    er = X[basal_rim, :2] / np.linalg.norm(X[basal_rim, :2], axis=1, keepdims=True)
    et = np.column_stack([-er[:, 1], er[:, 0]])
    u = x[basal_rim, :2] - X0[basal_rim, :2]
    assert np.abs((u * et).sum(1)).max() < 1e-9 * 6.0
    assert np.abs((u * er).sum(1)).max() > 1e-3    # it did slide
    assert np.abs(x[basal_rim, 2] - X0[basal_rim, 2]).max() > 1e-3    # on the gel's surface, not a plane
    # upright vertical edges: every apical rim vertex above a basal one moved radially as it did
    from scipy.spatial import cKDTree
    corner = np.zeros(mono.n_nodes, bool)
    corner[np.asarray(mono.base_tri)] = True   # cell vertices (and face centres, none on the rim)
    rim = np.nonzero(mono.boundary & corner)[0]
    top, bot = rim[~mono.basal[rim]], rim[mono.basal[rim]]
    d, j = cKDTree(X[bot, :2]).query(X[top, :2])
    pair = d < 1e-9
    ur = lambda i: ((x[i, :2] - X[i, :2]) * (X[i, :2] / np.linalg.norm(X[i, :2], axis=1, keepdims=True))).sum(1)
    assert pair.sum() >= 12 and np.abs(ur(top[pair]) - ur(bot[j[pair]])).max() < 1e-9 * 6.0


def test_a_gel_margin_refuses_a_rim_it_cannot_hold():
    from cryptinfer.scene import SceneError
    for rim in ("rollers", "free"):
        with pytest.raises(SceneError, match=r"\[substrate\] rim = '%s' with a gel margin" % rim):
            default_scene().updated(dict(SMALL, **{"substrate.rim": rim, "substrate.margin_um": 10.0}))
    from cryptinfer.gel import TissueOnGel
    from cryptinfer.model import VertexModel
    from cryptinfer.mesh import hex_monolayer
    with pytest.raises(ValueError, match="needs a gel margin"):
        TissueOnGel(VertexModel(hex_monolayer(1, width=6.0, height=18.0, n=1)), 10.0, 2, rim="elastic")


def test_gel_margin_converges_with_its_width_and_unconfines_the_gel():
    """The gel beyond the patch: at a margin of one gel thickness the profile and the
    indentation have converged in the margin's width (twice as wide changes the centre and the
    depth by less than 0.5%, the profile out to the rim by less than 1.5% of its peak), while the block that ends under a clamped rim, a gel as wide as the
    patch, indents more than 10% less (docs/robustness.md, the gel table)."""
    base = {"tissue.rings": 3, "tissue.refinement": 1, "substrate.kind": "neo-hookean", "substrate.thickness_um": 10.0,
            "substrate.layers": 2, "tension.lateral": 0.15, "tissue.cell_height_um": 12.0, "output.png": False}
    run = lambda **kw: simulate(default_scene().updated({**base, **{f"substrate.{k}": v for k, v in kw.items()}}))
    one = run(margin_um=10.0, rim="elastic")
    two = simulate(default_scene().updated({**base, "substrate.margin_um": 20.0, "substrate.rim": "elastic"}),
                   rigid_start=one.rigid_start)
    # the block under the patch from the same rigid start: only the gel differs
    block = simulate(default_scene().updated({**base, "substrate.margin_um": 0.0, "substrate.rim": "elastic"}),
                     rigid_start=one.rigid_start)
    assert block.coupled.rim == "clamped"
    for s in (one, two, block):
        _check_stable(s)
    assert two.coupled.gel.n_tets > one.coupled.gel.n_tets > block.coupled.gel.n_tets
    p1, p2 = (s.profile["mean"].detach().numpy() for s in (one, two))
    peak = np.nanmax(np.abs(p1))
    assert abs(p1[0] - p2[0]) < 5e-3 * peak              # the crypt's centre
    assert np.nanmax(np.abs(p1 - p2)) < 1.5e-2 * peak     # out to the rim, where the margin begins
    depth = [float(-s.interface["indentation"].min()) for s in (one, two, block)]
    assert abs(depth[0] - depth[1]) < 5e-3 * depth[1]
    assert depth[2] < 0.9 * depth[1]


def test_margin_scene_writes_its_outputs(tmp_path):
    """A gel margin's own surface nodes are in the gel's interface records, not in the
    tissue's: the tissue VTU and ``/traction`` keep the tissue's basal nodes, as on the
    rigid substrate, while ``/gel/interface`` covers the whole gel surface."""
    out = tmp_path / "margin"
    sc = default_scene().updated({"tissue.rings": 3, "tissue.refinement": 1, "substrate.kind": "neo-hookean",
                                  "substrate.thickness_um": 10.0, "substrate.layers": 2, "tension.lateral": 0.15,
                                  "tissue.cell_height_um": 12.0, "substrate.margin_um": 10.0, "output.png": False})
    summary = run_scene(sc, out)
    assert summary["success"] and 0 < summary["min_face_area_ratio"] <= 1
    a = read_archive(out / "crypt.h5")
    n_t = len(a["final_positions"])
    nodes = np.asarray(a["traction"]["nodes"])
    assert nodes.max() < n_t and len(nodes) == int((np.asarray(a["reference_positions"])[:, 2] == 0).sum())
    assert len(a["gel"]["interface"]["nodes"]) > len(nodes)
    assert meshio.read(out / "crypt.vtu").point_data["normal_traction_kPa"].shape == (n_t,)
    assert meshio.read(out / "gel.vtu").cells[0].type == "tetra"
