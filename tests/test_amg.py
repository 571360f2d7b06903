"""The multigrid preconditioner for the gel (cryptinfer.solver.amg): its parts (rigid-body
modes, which DOFs it takes, a symmetric positive-definite sweep), the same equilibrium as the
sparse-LU preconditioner at nu = 0.45, 0.49 and 0.499, and CG iterations per Newton step that
stay flat when the gel is refined."""
import numpy as np
import pytest
import torch

from cryptinfer.gel import TissueOnGel
from cryptinfer.gel.verify import solve_punch
from cryptinfer.scene import default_scene
from cryptinfer.scene.pipeline import build
from cryptinfer.scene.run import simulate
from cryptinfer.solver.amg import BlockGaussSeidel, rigid_body_modes, solid_dofs
from cryptinfer.solver.precond import _assemble, build_preconditioner, element_blocks, project_psd

SMALL = {"tissue.rings": 1, "tissue.refinement": 1, "substrate.rim": "rollers", "output.vtu": False}


def _joint(layers=3):
    """A 7-cell tissue on a 1 kPa gel, its energy's parameters and reduced DOFs at the start."""
    b = build(default_scene().updated(SMALL))
    coupled = TissueOnGel(b.model, thickness=10.0, layers=layers, grading=1.0)
    params = coupled.params(b.params, 1.0, 0.49)
    x = coupled.x0()
    dk = coupled.reduced_dofs(x, coupled.dofs())
    return coupled, params, x, dk


def test_rigid_body_modes_are_the_null_space_of_a_free_solid():
    """The 6 modes are independent, and the PSD-projected stiffness of an unconstrained gel
    block annihilates them (to round-off of its largest entry)."""
    coupled, params, x, _ = _joint()
    gel = coupled.gel_term
    nodes = np.unique(gel.tets.cpu().numpy())
    R = rigid_body_modes(x.numpy())
    assert np.linalg.matrix_rank(R[3 * nodes[:, None] + np.arange(3)].reshape(-1, 6)) == 6
    from cryptinfer.energy import Energy
    from cryptinfer.solver.dofs import DofMap
    energy = Energy([gel])
    free = DofMap.from_masks(coupled.n_nodes)
    blocks = [(b[0], project_psd(b[1], translation_invariant=True)) for b in element_blocks(energy, x, params)]
    blocks += [b for lr in energy.low_rank(x, params) for b in lr.substitute]
    A, _ = _assemble(blocks, free)
    assert np.abs(A @ R).max() < 1e-9 * np.abs(A).max()


def test_amg_takes_the_gel_interior_and_not_the_tissue():
    """On the tissue bonded to a gel AMG takes exactly the free coordinates of the gel's own
    nodes; the tissue's slaved coordinates and the shared basal nodes stay with the LU."""
    coupled, params, x, dk = _joint()
    blocks = element_blocks(coupled.energy, x, params)
    solid, rows = solid_dofs(blocks, dk.B, coupled.n_nodes)
    nodes = rows[solid] // 3
    assert solid.sum() == int((coupled.dofs().dof_to_free[3 * coupled.n_tissue:] >= 0).sum())
    assert nodes.min() >= coupled.n_tissue


def test_block_sweep_is_symmetric_positive_definite():
    coupled, params, x, dk = _joint()
    M = build_preconditioner("amg", coupled.energy, x, params, dk, block_kind="gauss-newton")
    assert isinstance(M, BlockGaussSeidel) and len(M.S) and len(M.G)
    g = torch.Generator().manual_seed(0)
    v, w = (torch.randn(dk.n_free, generator=g, dtype=torch.float64) for _ in range(2))
    a, b = float(v @ M(w)), float(w @ M(v))
    assert abs(a - b) < 1e-10 * (abs(a) + abs(b))
    assert min(float(u @ M(u)) for u in (v, w, v - w)) > 0


def test_amg_hierarchy_does_not_depend_on_numpy_random_state():
    """Two builds on the same matrix, with numpy's global random state set differently
    before each, apply the same operator bit for bit (a spectral-radius estimate from a
    random start would make each process's iterates differ)."""
    coupled, params, x, dk = _joint(layers=8)   # enough gel for a coarse level
    g = torch.Generator().manual_seed(1)
    v = torch.randn(dk.n_free, generator=g, dtype=torch.float64)
    out = []
    for seed in (1, 2):
        np.random.seed(seed)
        M = build_preconditioner("amg", coupled.energy, x, params, dk, block_kind="gauss-newton")
        assert len(M.amg.ml.levels) >= 2
        out.append(M(v))
    assert torch.equal(out[0], out[1])


def test_without_a_solid_amg_is_the_sparse_lu():
    """On the rigid substrate there is no gel: "amg" builds the same factorisation as "lu"."""
    b = build(default_scene().updated(SMALL))
    dofs = b.model.rigid_substrate_dofs(rim="rollers")
    x = b.model.x0()
    dk = b.model.reduced_dofs(x, dofs)
    p = dict(b.params)
    Ma = build_preconditioner("amg", b.model.energy, x, p, dk)
    Ml = build_preconditioner("lu", b.model.energy, x, p, dk)
    assert Ma.kind == Ml.kind == "lu"
    r = torch.randn(dk.n_free, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(Ma(r), Ml(r), rtol=1e-10, atol=0)


@pytest.mark.parametrize("nu", [0.45, 0.49, 0.499])
def test_amg_reaches_the_lu_equilibrium_on_a_gel(nu):
    """The crypt (7 cells) on a 1 kPa gel: the multigrid and the sparse-LU preconditioners end
    at the same indentation to the solver's tolerance: a residual traction ``t`` (the
    stopping tolerance, kPa) over a patch of one cell width ``w`` moves a gel of modulus ``E``
    by about ``t w / E``."""
    scene = default_scene().updated({**SMALL, "substrate.kind": "neo-hookean", "substrate.E_kPa": 1.0,
                                     "substrate.nu": nu, "substrate.layers": 3})
    depth = {}
    for precond in ("amg", "lu"):
        sim = simulate(scene.updated({"solver.precond": precond}))
        assert sim.result.success, (precond, sim.result.message)
        depth[precond] = float(-sim.interface["indentation"].min())
    assert depth["amg"] > 0.05
    bound = scene.solver.traction_tol_kPa / scene.substrate.E_kPa * scene.tissue.cell_width_um   # um
    assert abs(depth["amg"] - depth["lu"]) < bound, (depth, bound)


@pytest.mark.slow
def test_amg_cg_per_newton_stays_flat_when_the_gel_is_refined():
    """The punch (nu = 0.49) at 8^3 and 16^3 hexahedra (3 072 and 24 576 tetrahedra): the
    multigrid's CG iterations per Newton step grow by less than 30% over the 8-fold
    refinement, and it gives the sparse LU's punch force."""
    cg = {}
    for n in (8, 16):
        r = solve_punch(n, precond="amg")
        assert r["success"], r["res"].message
        cg[n] = r["ncg"] / r["newton"]
        if n == 8:
            lu = solve_punch(n, precond="lu")
            assert r["force"] == pytest.approx(lu["force"], rel=1e-7)
    assert cg[16] < 1.3 * cg[8], cg
