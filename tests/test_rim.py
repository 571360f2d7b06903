"""The elastic rim (cryptinfer.energy.rim) beyond the generic contract
(tests/test_term_contract.py): the margin's pull against its analytic value, local balance
of a uniform margin at every refinement, and the rim's vertical edges sharing one radial
coordinate in the slaved parametrisation."""
import numpy as np
import pytest
import torch

from cryptinfer.energy.rim import ElasticRim
from cryptinfer.mesh import hex_monolayer
from cryptinfer.model import VertexModel
from cryptinfer.patterns import radial_pattern

D = torch.float64
W, H = 6.0, 18.0


def _params(ga=0.3, gb=0.3, gl=0.1, mu=0.32):
    return {"rim_shear_modulus": torch.tensor(mu, dtype=D), "rim_apical": torch.tensor(ga, dtype=D),
            "rim_basal": torch.tensor(gb, dtype=D), "rim_lateral": torch.tensor(gl, dtype=D)}


@pytest.mark.parametrize("n", [1, 2, 3])
def test_uniform_pull_is_the_margin_tension(n):
    """A uniform dilation of the rim by dR costs -sigma 2 pi R dR, sigma = g_a + g_b - 2 g_l h / w."""
    mono = hex_monolayer(4, width=W, height=H, n=n)
    term = ElasticRim(mono)
    X = torch.as_tensor(np.array(mono.X), dtype=D)
    for ga, gb, gl in ((0.3, 0.3, 0.1), (0.5, 0.2, 0.1), (0.3, 0.3, 0.25)):
        p = _params(ga, gb, gl, mu=0.0)
        d = 1e-6
        Xd = X.clone()
        Xd[:, :2] *= 1 + d
        dE = float(term.energy(Xd, p) - term.energy(X, p))
        sigma = ga + gb - 2 * gl * H / W
        area = float(term.enclosed_area(X))
        assert dE == pytest.approx(-sigma * 2 * area * d, rel=1e-4, abs=1e-9 * area), (ga, gb, gl)
        assert float(term.margin_loads(p)["tension"]) == pytest.approx(sigma, abs=1e-14)


@pytest.mark.parametrize("n", [1, 2])
def test_uniform_tissue_in_a_stress_free_margin_stays_in_place(n):
    """The patch continues its margin: at the stress-free height the rim, held by the margin's
    forces and springs, moves by a small fraction of a cell width (refinement 2 has nodes
    between the cell vertices, which the margin's local forces hold)."""
    mono = hex_monolayer(3, width=W, height=H, n=n)
    model = VertexModel(mono, elastic_rim=True)
    gamma = radial_pattern(mono, 0.3, 0.3, 0.1)
    params = model.params(gamma, kappa=1e4 / W**4, rim_shear_modulus=0.32, rim_tensions=(0.3, 0.3, 0.1))
    from cryptinfer.solver import RelaxOptions, relax
    res = relax(model, params, model.rigid_substrate_dofs(rim="elastic"),
                options=RelaxOptions(gtol=1e-8, xtol=1e-8, gamma_ref=0.3, width=W))
    assert res.success, res.message
    X = np.asarray(mono.X)
    b = mono.boundary
    dr = np.linalg.norm(res.x.numpy()[b, :2], axis=1) - np.linalg.norm(X[b, :2], axis=1)
    assert np.abs(dr).max() < 0.1 * W, (dr.min(), dr.max())


def test_vertical_rim_edges_share_their_radial_coordinate():
    mono = hex_monolayer(2, width=W, height=H, n=2)
    model = VertexModel(mono, elastic_rim=True)
    x0 = model.x0()
    dofs = model.rigid_substrate_dofs(rim="elastic")
    ld = model.reduced_dofs(x0, dofs)
    q = torch.randn(ld.n_free, dtype=D, generator=torch.Generator().manual_seed(1))
    dx = ld.lift(q).reshape(-1, 3).numpy()
    X = np.asarray(mono.X)
    er = X[:, :2] / np.maximum(np.linalg.norm(X[:, :2], axis=1, keepdims=True), 1e-300)
    corners = np.unique(np.asarray(mono.base_tri))
    rimc = corners[mono.boundary[corners]]
    top, bot = rimc[mono.apical[rimc]], rimc[mono.basal[rimc]]
    from scipy.spatial import cKDTree
    d, j = cKDTree(X[bot, :2]).query(X[top, :2])
    assert (d < 1e-9).all()
    ur = (dx[:, :2] * er).sum(1)
    assert np.allclose(ur[top], ur[bot[j]], atol=1e-12) and np.abs(ur[top]).max() > 1e-3
    ut = dx[:, 0] * -er[:, 1] + dx[:, 1] * er[:, 0]                # held azimuthally
    assert np.abs(ut[rimc]).max() < 1e-12
    assert np.abs(dx[top, 2]).max() > 1e-3 and np.abs(dx[bot, 2]).max() < 1e-12   # apical free in z, basal on the plane
