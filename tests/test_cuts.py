"""Laser cuts: what the cut changes, the recoil's direction, its linear response to the
step's viscosity, and stability at near-zero tension (a small crypt, refinement 1)."""
import numpy as np
import pytest
import torch

from cryptinfer.cuts import CutRegion, cut_triangles, recoil, recoil_profile
from cryptinfer.energy.terms import triangle_tensions
from cryptinfer.geometry import triangle_areas
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

SEG = CutRegion(shape="segment", center_um=(12.0, 0.0), angle_deg=90.0, length_um=12.0, width_um=1.5)


@pytest.fixture(scope="module")
def eq():
    sim = simulate(default_scene().updated({"tissue.rings": 4, "tissue.refinement": 1, "tension.lateral": 0.15,
                                            "substrate.rim": "rollers", "tissue.cell_height_um": 12.0,
                                            "solver.continuation": 0}))
    assert sim.result.success
    model = sim.model
    return sim, model, sim.result.params, model.rigid_substrate_dofs(rim=sim.scene.substrate.rim)


def _cut(eq, **kw):
    sim, model, params, dofs = eq
    return recoil(model, params, dofs, sim.result.x, kw.pop("region", SEG), **kw)


def test_residual_one_moves_nothing(eq):
    """No cut (residual tension 1): the step moves only as far as the equilibrium's residual
    force (below the stopping tolerance) drives it, a vanishing fraction of a cut's recoil."""
    out = _cut(eq, residual=1.0)
    cut = _cut(eq, residual=1e-3)
    assert out.ok and float(out.recoil.abs().max()) < 1e-4 * float(cut.recoil.abs().max())


def test_the_cut_changes_only_the_tension_of_its_triangles(eq):
    sim, model, params, _ = eq
    x = sim.result.x
    mask = cut_triangles(sim.mono, x, SEG)
    cen = x[torch.as_tensor(np.array(sim.mono.tri))].mean(1).numpy()
    kind = np.asarray(sim.mono.face_kind)[np.asarray(sim.mono.tri_face)]
    assert mask.sum() > 0 and np.array_equal(mask, SEG.contains(cen[:, :2]) & (kind == 0))
    out = _cut(eq, residual=1e-3)
    G0 = triangle_tensions(params["gamma"], model.topo)
    G1 = triangle_tensions(params["gamma"], model.topo, out.params["tension_factor"])
    changed = (G0 != G1).numpy()
    assert np.array_equal(changed, mask & (G0.numpy() > 0))
    A = triangle_areas(x, model.topo.tri)
    dW = float(model.energy(x, out.params) - model.energy(x, params))
    assert abs(dW - float(((G1 - G0) * A).sum())) < 1e-9 * abs(dW)


def test_recoil_points_away_from_the_cut_and_is_largest_near_it(eq):
    out = _cut(eq)
    assert out.ok, out.message
    prof = recoil_profile(out, SEG, np.arange(-9.0, 9.01, 1.5))
    d, u = prof["distance_um"], prof["perpendicular_um"]
    ok = np.isfinite(u)
    inner = np.nonzero(ok & (d > 0))[0][0]             # the nearest nodes on either side of the cut
    outer = np.nonzero(ok & (d < 0))[0][-1]
    assert u[inner] > 0 > u[outer], (d, u)             # the normal points to the inner side
    far = ok & (np.abs(d) > 6.0)
    assert min(abs(u[inner]), abs(u[outer])) > np.abs(u[far]).max(), (d, u)
    mag = torch.linalg.vector_norm(out.recoil[:, :2], dim=1).numpy()
    P = out.points.numpy()[:, :2] - np.array(SEG.center_um)
    dist = np.abs(P @ SEG.normal)
    assert dist[np.argmax(mag)] < 6.0


def test_recoil_is_linear_in_one_over_viscosity_with_a_fixed_shape(eq):
    """The in-plane pattern: magnitude 1 / viscosity, shape within 5% when it is halved or doubled."""
    outs = {v: _cut(eq, viscosity=v) for v in (10.0, 20.0, 40.0)}
    assert all(o.ok for o in outs.values())
    ref = outs[20.0].recoil[:, :2]
    for v, o in outs.items():
        r = o.recoil[:, :2]
        scale = float(r.abs().max() / ref.abs().max())
        assert abs(scale * v / 20.0 - 1) < 0.05, (v, scale)
        shape = r / float(r.abs().max()) - ref / float(ref.abs().max())
        assert float(shape.abs().max()) < 0.05, (v, float(shape.abs().max()))


def test_higher_tension_recoils_more_all_else_equal(eq):
    """Tensions and volume stiffness 1.5x (the same shape), the same absolute viscosity."""
    sim, model, params, dofs = eq
    p15 = dict(params, gamma=1.5 * params["gamma"], kappa=1.5 * params["kappa"])
    g_ref = float(params["gamma"].abs().max())
    a = recoil(model, params, dofs, sim.result.x, SEG, gamma_ref=g_ref)
    b = recoil(model, p15, dofs, sim.result.x, SEG, gamma_ref=g_ref)
    ratio = float(torch.linalg.vector_norm(b.recoil[:, :2]) / torch.linalg.vector_norm(a.recoil[:, :2]))
    assert 1.3 < ratio < 1.7, ratio


def test_near_zero_tension_stays_finite_then_relaxes_or_reports(eq):
    sim, model, params, dofs = eq
    disc = CutRegion(shape="disc", center_um=(0.0, 0.0), radius_um=7.0, faces="apical+lateral", depth_um=3.0)
    out = _cut(eq, region=disc, residual=1e-6)
    assert out.ok and bool(torch.isfinite(out.recoil).all())
    from cryptinfer.cuts import relax_after_cut
    from cryptinfer.solver import RelaxOptions
    rx = relax_after_cut(model, out, dofs, RelaxOptions(gtol=1e-8, xtol=1e-8, gamma_ref=4.6, width=6.0))
    assert bool(torch.isfinite(rx.x).all()) and bool(torch.isfinite(rx.displacement).all())
    if rx.success:   # converged: a true equilibrium of the cut tissue, its gradient at the tolerance
        assert "converged" in rx.message and not rx.collapsed_cells
    else:               # or a collapse report that names the cells, never a false "converged"
        assert "collapsed" in rx.message and rx.collapsed_cells, rx.message


def test_bad_cut_regions_are_refused():
    with pytest.raises(ValueError, match="shape"):
        CutRegion(shape="ring")
    with pytest.raises(ValueError, match="width_um"):
        CutRegion(width_um=0.0)


def test_a_scene_with_a_cut_section_writes_the_recoil(tmp_path):
    from cryptinfer.cli import main
    import h5py
    s = tmp_path / "cut.toml"
    s.write_text("[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n[cut]\nshape = 'segment'\n"
                 "center_um = [12.0, 0.0]\nangle_deg = 90.0\nlength_um = 12.0\nwidth_um = 3.0\nrelax = true\n")
    out = tmp_path / "o"
    rc = main(["run", str(s), "--out", str(out)])
    with h5py.File(out / "crypt.h5") as h:
        assert h["cut/recoil"].shape == h["cut/points"].shape and h["cut/recoil"].attrs["units"] == "um"
        assert len(h["cut/cut_triangles"]) > 0 and "perpendicular_profile" in h["cut"]
        rx = h["cut/relaxed"]   # the opened cut: converged, or a collapse naming its cells
        assert rx["positions"].shape == h["mesh/final_positions"].shape and np.isfinite(rx["positions"][()]).all()
        msg = str(rx.attrs["message"])
        assert ("converged" in msg) == bool(rx.attrs["success"]) and ("converged" in msg or "collapsed" in msg)
        # a relaxation that collapses fails the run, where a reader looks first
        assert rc == (0 if rx.attrs["success"] else 1) and bool(h.attrs["success"]) == bool(rx.attrs["success"])
    assert (out / "cut.png").stat().st_size > 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[cut]\nresidual = 0\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "b")]) == 2 and not (tmp_path / "b").exists()


def test_cut_command_reads_an_archived_equilibrium(tmp_path, capsys):
    from cryptinfer.cli import main
    import h5py
    base = "[tissue]\nrings = 4\nrefinement = 1\n[substrate]\nrim = 'rollers'\n"
    cut = "[cut]\nshape = 'disc'\ncenter_um = [0.0, 0.0]\nradius_um = 6.0\n"
    s0, s1 = tmp_path / "s0.toml", tmp_path / "s1.toml"
    s0.write_text(base)
    s1.write_text(base + cut)
    assert main(["run", str(s0), "--out", str(tmp_path / "eq")]) == 0
    assert main(["cut", str(s1), "--from", str(tmp_path / "eq" / "crypt.h5"), "--out", str(tmp_path / "c")]) == 0
    with h5py.File(tmp_path / "c" / "crypt.h5") as h:
        assert h["cut/recoil"].shape[1] == 3 and h.attrs["success"]
    other = tmp_path / "s2.toml"
    other.write_text(base + "[tension]\nlateral = 0.2\n" + cut)
    capsys.readouterr()
    assert main(["cut", str(other), "--from", str(tmp_path / "eq" / "crypt.h5"), "--out", str(tmp_path / "d")]) == 2
    assert "another scene" in capsys.readouterr().err and not (tmp_path / "d").exists()
    assert main(["cut", str(s0), "--out", str(tmp_path / "e")]) == 2
    assert "[cut] section" in capsys.readouterr().err
