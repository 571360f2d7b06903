"""Topology of the triangulated monolayer: conformity, closed cells, masks, prolongation."""
import numpy as np
import pytest

from cryptinfer.mesh import (APICAL, BASAL, BOUNDARY, LATERAL, build_monolayer, hex_monolayer, hexagonal_disc,
                             prolongation, refine, single_cell, voronoi_disc, voronoi_monolayer)


@pytest.mark.parametrize("rings", [0, 1, 2, 3])
def test_hexagonal_disc_cell_counts(rings):
    t = hexagonal_disc(rings, 2.0)
    assert t.n_cells == 1 + 3 * rings * (rings + 1)
    # neighbouring centres are one width apart
    d = np.linalg.norm(t.centres[:, None] - t.centres[None], axis=-1)
    if rings:
        assert np.isclose(d[d > 1e-9].min(), 2.0)


@pytest.mark.parametrize("mono", [single_cell(n=3), hex_monolayer(2, n=2), voronoi_monolayer(2, n=2, seed=3)],
                         ids=["cell", "hex", "voronoi"])
def test_every_cell_boundary_is_closed_and_outward(mono):
    """Each edge of a cell's boundary appears twice with opposite directions (closed, consistently oriented)."""
    for c in range(mono.n_cells):
        sel = (mono.tri_cells == c).any(1)
        tri = mono.tri[sel].copy()
        sign = np.where(mono.tri_cells[sel, 0] == c, mono.tri_sign[sel, 0], mono.tri_sign[sel, 1])
        tri[sign < 0] = tri[sign < 0][:, ::-1]
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        fwd = {tuple(r) for r in e}
        assert len(fwd) == len(e), "an oriented edge appears twice: inconsistent orientation"
        assert all((b, a) in fwd for a, b in fwd), "open cell boundary"


def test_faces_and_masks():
    m = hex_monolayer(1, n=2)
    kinds = np.bincount(m.face_kind, minlength=4)
    assert kinds[APICAL] == kinds[BASAL] == 7
    assert kinds[LATERAL] == 12 and kinds[BOUNDARY] == 18
    assert np.allclose(m.X[m.basal, 2], 0.0) and np.allclose(m.X[m.apical, 2], 1.0)
    r = np.linalg.norm(m.X[m.boundary, :2], axis=1)
    assert r.min() > 1.1  # outer rim only (central-cell vertices sit at 0.577)
    assert (m.face_cells[m.face_kind == LATERAL] >= 0).all()
    assert (m.face_cells[m.face_kind == BOUNDARY, 1] == -1).all()
    assert m.rim_cells.tolist() == list(range(1, 7))   # ring 1 of a 7-cell patch


def test_neighbouring_faces_share_edge_nodes():
    """Conforming: every triangle edge is shared by exactly two triangles of the surface,
    or three where a lateral face meets two faces along a junction."""
    m = hex_monolayer(1, n=3)
    e = np.sort(np.concatenate([m.tri[:, [0, 1]], m.tri[:, [1, 2]], m.tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert set(np.unique(counts)) <= {2, 3}


@pytest.mark.parametrize("make", [lambda n: hex_monolayer(1, n=n), lambda n: voronoi_monolayer(1, n=n, seed=1)])
def test_prolongation_is_exact_midpoint_interpolation(make):
    c = make(2)
    f = refine(c)
    assert f.n == 4 and f.n_tri == 4 * c.n_tri
    P = prolongation(c, f)
    assert np.abs(P @ c.X - f.X).max() < 1e-12
    assert np.allclose(P.sum(1), 1.0)
    rng = np.random.default_rng(0)
    xc = c.X + 0.1 * rng.standard_normal(c.X.shape)
    xf = P @ xc  # fine nodes on coarse edges are midpoints of deformed coarse edges
    assert np.isfinite(xf).all()


def test_voronoi_is_seeded_and_ccw():
    a, b = voronoi_disc(2, seed=5), voronoi_disc(2, seed=5)
    assert np.array_equal(a.vertices, b.vertices)
    assert not np.allclose(voronoi_disc(2, seed=6).vertices[:5], a.vertices[:5])
    for loop in a.cells:
        p = a.vertices[loop]
        assert np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) > 0


@pytest.mark.parametrize("kw,name", [(dict(height=0.0), "height"), (dict(height=-1.0), "height"), (dict(n=0), "refinement")])
def test_bad_parameters_raise(kw, name):
    with pytest.raises(ValueError, match=name):
        build_monolayer(hexagonal_disc(1), **kw)


def test_bad_tessellation_parameters_raise():
    with pytest.raises(ValueError, match="rings"):
        hexagonal_disc(-1)
    with pytest.raises(ValueError, match="width"):
        hexagonal_disc(1, width=0.0)
    with pytest.raises(ValueError, match="jitter"):
        voronoi_disc(1, jitter=0.7)


def test_base_triangles_are_lattice_corners():
    m = hex_monolayer(1, n=3)
    bt = m.base_tri
    assert np.array_equal(bt[:, 0], m.lattice[:, 0, 0]) and np.array_equal(bt[:, 1], m.lattice[:, 3, 0])
    # every sub-triangle's nodes are affine combinations of its base triangle's corners
    t = m.tri_parent
    X = m.X
    for k in range(3):
        p = X[m.tri[:, k]]
        a, b, c = X[bt[t, 0]], X[bt[t, 1]], X[bt[t, 2]]
        n = np.cross(b - a, c - a)
        assert np.abs(((p - a) * n).sum(1)).max() < 1e-12  # coplanar with the base triangle
