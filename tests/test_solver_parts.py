"""Solver internals that the relaxation's speed rests on, each against an independent reference:
element Hessian blocks against functorch, the sparse basis product against a dense matrix,
the "auto" HVP against double backward, and the warm preconditioner against a cold one."""
import numpy as np
import pytest
import torch

from cryptinfer.energy import Energy, LineTension, MembraneRegulariser, SurfaceTension, Topology, VolumePenalty
from cryptinfer.energy.base import EnergyTerm
from cryptinfer.gel import NeoHookean, extrude_gel, lame, rectangle_triangulation
from cryptinfer.mesh import hex_monolayer
from cryptinfer.model import VertexModel
from cryptinfer.patterns import radial_pattern
from cryptinfer.solver import RelaxOptions, relax
from cryptinfer.solver.newton_cg import NewtonOptions
from cryptinfer.solver.objective import DofMap, Objective
from cryptinfer.solver.precond import _merged, element_blocks

D = torch.float64


def _vertex_setup(seed=0):
    mono = hex_monolayer(1, n=2)
    g = torch.Generator().manual_seed(seed)
    topo = Topology.from_monolayer(mono)
    X = torch.as_tensor(np.array(mono.X), dtype=D)
    x = X + 0.05 * torch.randn(X.shape, generator=g, dtype=D)
    params = {"gamma": 0.5 + torch.rand(mono.n_faces, 2, generator=g, dtype=D), "kappa": torch.tensor(7.0, dtype=D),
              "V0": torch.full((mono.n_cells,), 0.8, dtype=D), "line_tension": torch.rand(len(mono.edges), generator=g, dtype=D),
              "X_ref": X + 0.02 * torch.randn(X.shape, generator=g, dtype=D),
              "reg_mu": torch.tensor(0.3, dtype=D), "reg_lam": torch.tensor(0.7, dtype=D)}
    terms = [SurfaceTension(topo), VolumePenalty(topo), LineTension(topo), MembraneRegulariser(topo)]
    return Energy(terms), x, params


def _gel_setup(volumetric):
    Xt, tri = rectangle_triangulation(2, 2, 1.0, 1.0)
    gel = extrude_gel(Xt, tri, 1.0, 2)
    X = torch.as_tensor(np.asarray(gel.X), dtype=D)
    term = NeoHookean(gel.tets, gel.X, volumetric=volumetric)
    x = X + 0.05 * torch.randn(X.shape, generator=torch.Generator().manual_seed(1), dtype=D)
    lam, mu = lame(3.0, 0.45)
    return Energy([term]), x, {"gel_lam": torch.tensor(lam, dtype=D), "gel_mu": torch.tensor(mu, dtype=D)}


def _functorch_blocks(energy, x, params):
    """The reference: forward-over-reverse Hessians of one element at a time under vmap."""
    out = []
    for idx, fn, args, *_ in _merged(energy.elements(x, params)):
        k = idx.shape[1]
        H = torch.func.vmap(torch.func.hessian(fn))(x.detach()[idx], *args)
        out.append(H.reshape(len(idx), 3 * k, 3 * k))
    return out


@pytest.mark.parametrize("case", ["vertex", "gel-nodal", "gel-element"])
def test_element_blocks_equal_functorch_hessians(case):
    energy, x, params = _vertex_setup() if case == "vertex" else _gel_setup(case.split("-")[1])
    ours = element_blocks(energy, x, params)
    ref = _functorch_blocks(energy, x, params)
    assert len(ours) == len(ref) and len(ours) >= 1
    for (dof, H), R in zip(ours, ref):
        assert H.shape == R.shape
        assert float((H - R).abs().max()) <= 1e-10 * float(R.abs().max())
        assert torch.allclose(H, H.transpose(1, 2), rtol=0, atol=1e-10 * float(R.abs().max()))


def test_slaved_basis_product_matches_dense_and_is_twice_differentiable():
    mono = hex_monolayer(1, n=2)
    vm = VertexModel(mono, dtype=D)
    x = vm.x0()
    dk = vm.reduced_dofs(x, vm.rigid_substrate_dofs())
    Bd = torch.as_tensor(dk.B.toarray(), dtype=D)
    g = torch.Generator().manual_seed(0)
    q = torch.randn(dk.n_free, generator=g, dtype=D)
    v = torch.randn(Bd.shape[0], generator=g, dtype=D)
    assert torch.allclose(dk.lift(q), Bd @ q, rtol=0, atol=1e-13)
    assert torch.allclose(dk.restrict(v), Bd.T @ v, rtol=0, atol=1e-13)
    qs = q[:40].clone().requires_grad_(True)

    def f(a):
        full = torch.cat([a, q[40:]])
        return torch.sin(dk.lift(full)).sum() + (dk.restrict(torch.cos(dk.lift(full))) ** 2).sum()
    assert torch.autograd.gradcheck(f, (qs,))
    assert torch.autograd.gradgradcheck(f, (qs,))


def test_slaved_basis_cache_keeps_constraints_and_positions_apart():
    """The per-monolayer template of the slaved basis is keyed by the constraint set and
    holds nothing that depends on positions or on the caller's arrays: interleaved
    constraint sets (more than the cache keeps), the gel's ``full`` basal nodes, moved
    positions and a mask changed in place after a call all give the same ``B`` as a build
    from an empty cache."""
    from cryptinfer.solver import slaved
    mono = hex_monolayer(1, n=2)
    N = mono.n_nodes
    g = torch.Generator().manual_seed(1)
    x0 = torch.tensor(mono.X, dtype=D)
    xs = [x0 + 0.02 * torch.randn(N, 3, generator=g, dtype=D) for _ in range(2)]
    ring = np.zeros(N, bool)
    ring[mono.boundary] = True
    some = np.zeros(N, bool)
    some[::7] = True
    sets = [dict(), dict(fixed=ring, pinned_z=mono.basal), dict(pinned_z=mono.basal), dict(fixed=some),
            dict(fixed=ring | some), dict(fixed=ring, full=mono.basal)]
    def build(x, kw):
        return slaved.slaved_dofs(mono, x, **kw).B
    slaved._TEMPLATES.clear()
    cached = [build(x, kw) for _ in range(2) for x in xs for kw in sets]   # 6 sets: evictions
    fresh = []
    for _ in range(2):
        for x in xs:
            for kw in sets:
                slaved._TEMPLATES.clear()
                fresh.append(build(x, kw))
    for a, b in zip(cached, fresh):
        assert a.shape == b.shape and abs(a - b).max() == 0.0
    assert len({B.shape[1] for B in cached[:len(sets)]}) == len(sets)       # the constraint sets differ
    assert abs(cached[0] - cached[len(sets)]).max() > 1e-3                  # and so do the positions
    slaved._TEMPLATES.clear()
    mask = ring.copy()
    before = build(xs[0], dict(fixed=mask))
    mask[:] = False                                                          # the caller reuses its array
    after = build(xs[0], dict(fixed=ring.copy()))
    assert after.shape == before.shape and abs(after - before).max() == 0.0


def test_auto_hvp_equals_double_backward_with_and_without_blocks():
    energy, x, params = _vertex_setup(seed=3)
    dofs = DofMap.from_masks(len(x))
    z = dofs.gather(x)
    v = torch.randn(dofs.n_free, generator=torch.Generator().manual_seed(4), dtype=D)
    ref = Objective(energy, params, dofs, x, hvp_mode="reverse")
    ref.set_point(z)
    hv = ref.hvp(v)
    auto = Objective(energy, params, dofs, x, hvp_mode="auto")
    auto.set_point(z, blocks=True)
    assert auto.blocks is not None  # element products at a rebuild ...
    assert torch.allclose(auto.hvp(v), hv, rtol=1e-11, atol=1e-12)
    auto.release()
    auto.set_point(z)
    assert auto.blocks is None  # ... and double backward otherwise
    assert torch.allclose(auto.hvp(v), hv, rtol=1e-11, atol=1e-12)


class _Quartic(EnergyTerm):
    """A term that gives no elements: its Hessian cannot come from blocks."""

    name = "quartic"

    def energy(self, x, params):
        return (x ** 4).sum()


def test_auto_hvp_never_drops_a_term_without_elements():
    energy, x, params = _vertex_setup(seed=5)
    full = Energy(list(energy.terms) + [_Quartic()])
    dofs = DofMap.from_masks(len(x))
    z = dofs.gather(x)
    v = torch.randn(dofs.n_free, generator=torch.Generator().manual_seed(6), dtype=D)
    ref = Objective(full, params, dofs, x, hvp_mode="reverse")
    ref.set_point(z)
    auto = Objective(full, params, dofs, x, hvp_mode="auto")
    auto.set_point(z, blocks=True)
    assert auto.blocks is None
    assert torch.allclose(auto.hvp(v), ref.hvp(v), rtol=1e-11, atol=1e-12)
    with pytest.raises(ValueError, match="hessian_from_elements"):
        Objective(full, params, dofs, x, hvp_mode="element")


def _crypt_like(n=2):
    m = hex_monolayer(2, n=n)
    vm = VertexModel(m, dtype=D)
    g = radial_pattern(m, apical=lambda r: 1 + 9 * np.exp(-r**2 / 32), basal=1.0, lateral=1.0, dtype=D)
    return vm, vm.params(g, kappa=1e4)


def test_warm_preconditioner_reaches_the_same_equilibrium_with_fewer_builds():
    vm, p = _crypt_like()
    res = {}
    for reuse in (0.0, 1e-2):
        for mode in ("reverse", "auto"):
            o = RelaxOptions(precond_reuse_step=reuse, newton=NewtonOptions(hvp_mode=mode))
            r = relax(vm, p, vm.rigid_substrate_dofs(), options=o)
            assert r.success, r.message
            res[reuse, mode] = r
    base = res[0.0, "reverse"]
    for key, r in res.items():
        assert torch.allclose(r.x, base.x, rtol=0, atol=1e-6), key
        assert abs(sum(r.breakdown.values()) - sum(base.breakdown.values())) <= 1e-10 * abs(sum(base.breakdown.values()))
    assert res[1e-2, "auto"].nprecond < res[0.0, "auto"].nprecond


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_auto_hvp_on_the_tissue_on_gel_in_slaved_coordinates(dtype):
    """The joint tissue + gel energy (surface tension, volume, regulariser, nodal neo-Hookean)
    on the reduced coordinates the relaxation uses: element products equal double backward;
    a second set_point without release drops the blocks."""
    from cryptinfer.gel import TissueOnGel
    m = hex_monolayer(1, n=2)
    vm = VertexModel(m, dtype=dtype)
    tg = TissueOnGel(vm, thickness=10.0, layers=2)
    g = torch.Generator().manual_seed(7)
    p = tg.params(vm.params(0.5 + torch.rand(m.n_faces, 2, generator=g, dtype=dtype), kappa=10.0), 1.0, 0.45)
    x0 = tg.x0()
    x = x0 + 0.02 * torch.randn(x0.shape, generator=g, dtype=dtype)
    p = dict(p, X_ref=x0, reg_mu=torch.tensor(0.05, dtype=dtype), reg_lam=torch.tensor(0.05, dtype=dtype))
    energy = Energy(list(tg.energy.terms) + [tg.regulariser])
    dk = tg.reduced_dofs(x, tg.dofs())
    z = torch.zeros(dk.n_free, dtype=dtype)
    v = torch.randn(dk.n_free, generator=g, dtype=dtype)
    ref = Objective(energy, p, dk, x, hvp_mode="reverse")
    ref.set_point(z)
    hv = ref.hvp(v)
    auto = Objective(energy, p, dk, x, hvp_mode="auto")
    auto.set_point(z, blocks=True)
    assert auto.blocks is not None
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    assert float((auto.hvp(v) - hv).abs().max()) <= tol * float(hv.abs().max())
    auto.set_point(z)  # no release in between
    assert auto.blocks is None
    assert float((auto.hvp(v) - hv).abs().max()) <= tol * float(hv.abs().max())


def test_gauss_newton_blocks_reuse_the_exact_blocks_they_are_given():
    """The Gauss-Newton path takes the gel's (exact) tetrahedron blocks from the exact blocks
    passed to it, the very objects, and computes the triangle groups' Gauss-Newton blocks:
    the same blocks as computed from scratch."""
    from cryptinfer.gel import TissueOnGel
    m = hex_monolayer(1, n=2)
    vm = VertexModel(m, dtype=D)
    tg = TissueOnGel(vm, thickness=10.0, layers=2)
    g = torch.Generator().manual_seed(3)
    p = tg.params(vm.params(0.5 + torch.rand(m.n_faces, 2, generator=g, dtype=D), kappa=10.0), 1.0, 0.45)
    x = tg.x0() + 0.02 * torch.randn(tg.x0().shape, generator=g, dtype=D)
    exact = element_blocks(tg.energy, x, p)
    fresh = element_blocks(tg.energy, x, p, gauss_newton=True)
    reused = element_blocks(tg.energy, x, p, gauss_newton=True, exact=exact)
    assert len(fresh) == len(reused) and any(b.psd for b in reused) and not all(b.psd for b in reused)
    for f, r in zip(fresh, reused):
        assert f[0] is r[0] and f.psd == r.psd and torch.allclose(f[1], r[1], rtol=1e-12, atol=1e-12)
        if not r.psd:
            assert any(r is e for e in exact)


def test_element_blocks_of_an_energy_independent_of_x_are_zero():
    from cryptinfer.energy.base import Elements

    class _Const(EnergyTerm):
        name = "const"
        hessian_from_elements = True

        def energy(self, x, params):
            return params["c"].sum()

        def elements(self, x, params):
            return [Elements(torch.tensor([[0, 1]]), lambda xe, c: c + 0.0 * xe.sum((-1, -2)).detach(), (params["c"],))]

    x = torch.randn(3, 3, dtype=D)
    (dof, H), = element_blocks(Energy([_Const()]), x, {"c": torch.ones(1, dtype=D)})
    assert H.shape == (1, 6, 6) and float(H.abs().max()) == 0.0 and dof.tolist() == [[0, 1, 2, 3, 4, 5]]


def test_kept_assembly_pattern_and_ordering_give_the_exact_operator():
    """The preconditioner's kept block-to-CSR map and fill-reducing ordering (computed on the
    first build, reused on later builds with the same pattern but new values) give exactly
    the dense ``B^T (sum_e P_e^T H_e P_e) B`` and its inverse."""
    import scipy.sparse as sp
    from cryptinfer.solver import precond as P
    P.clear_caches()
    mono = hex_monolayer(1, n=2)
    vm = VertexModel(mono, dtype=D)
    energy, x, params = _vertex_setup()
    dk = vm.reduced_dofs(x, vm.rigid_substrate_dofs())
    Bd = dk.B.toarray()
    blocks = element_blocks(energy, x, params)
    rng = np.random.default_rng(0)
    perms = []
    for trial in range(3):   # trial 0 fills the caches, 1 and 2 hit them with other values
        pb = [(dof, P.project_psd(H + (0.3 * trial) * torch.eye(H.shape[-1], dtype=D))) for dof, H in blocks]
        A, _ = P._assemble(pb, dk)
        full = np.zeros((3 * dk.n_nodes, 3 * dk.n_nodes))
        for dof, H in pb:
            for d, h in zip(dof.numpy(), H.numpy()):
                full[np.ix_(d, d)] += h
        ref = Bd.T @ full @ Bd
        assert np.allclose(A.toarray(), ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        Aj = (A + 1e-3 * abs(A.diagonal()).mean() * sp.identity(A.shape[0])).tocsc()
        lu, perm = P._factorise(Aj)
        assert np.array_equal(np.sort(perm), np.arange(A.shape[0]))
        perms.append(perm)
        assert perm is perms[0]   # the kept ordering, not a new one
        r = rng.standard_normal(A.shape[0])
        y = P._SparseLU(lu, None, None, None, x.device, D, perm)._solve(r)
        assert np.allclose(Aj @ y, r, rtol=0, atol=1e-9 * np.abs(r).max())


def test_translation_invariant_blocks_and_their_projection():
    """Blocks of translation-invariant terms (areas, membrane) from the rows of nodes 1..k-1
    equal functorch's, and their PSD projection in the complement of the translations equals
    the projection of the full 9 x 9 blocks (negative eigenvalues clamped in both)."""
    from cryptinfer.solver.precond import project_psd
    energy, x, params = _vertex_setup()
    ti = Energy([t for t in energy.terms if t.name in ("surface_tension", "regulariser")])
    (b,) = element_blocks(ti, x, params)
    assert b.translation_invariant
    (ref,) = _functorch_blocks(ti, x, params)
    assert torch.allclose(b[1], ref, rtol=1e-10, atol=1e-10 * float(ref.abs().max()))
    full = project_psd(b[1])
    red = project_psd(b[1], translation_invariant=True)
    assert torch.allclose(red, full, rtol=0, atol=1e-10 * float(full.abs().max()))
    assert float(torch.linalg.eigvalsh(b[1]).min()) < -1e-3 * float(b[1].abs().max())  # they were indefinite
    # an energy with the volume on the same triangles is not translation invariant: one block
    (bv,) = element_blocks(Energy([t for t in energy.terms if t.name != "line_tension"]), x, params)
    assert not bv.translation_invariant


@pytest.mark.parametrize("case", ["vertex", "gel-nodal", "gel-element"])
def test_every_element_flagged_translation_invariant_is(case):
    """The contract of ``Elements.translation_invariant``: the local energy does not change
    under a translation of its nodes, so its element gradient sums to zero over the nodes
    (a wrong flag would corrupt the exact element HVP)."""
    energy, x, params = _vertex_setup() if case == "vertex" else _gel_setup(case.split("-")[1])
    flagged = [el for el in energy.elements(x, params) if el.translation_invariant]
    assert flagged
    for el in flagged:
        xe = x.detach()[el.idx].requires_grad_(True)
        (g,) = torch.autograd.grad(el.fn(xe, *el.args).sum(), xe)
        shift = torch.tensor([0.3, -0.2, 0.7], dtype=D)
        assert torch.allclose(el.fn(xe.detach() + shift, *el.args), el.fn(xe.detach(), *el.args), rtol=1e-10, atol=1e-12)
        assert float(g.sum(1).abs().max()) < 1e-10 * max(float(g.abs().max()), 1e-300)


def test_block_pickles_and_kept_patterns_follow_the_gel_substitute():
    """Blocks copy/pickle with their flag; a nodal gel's substitute blocks reuse one DOF
    tensor, so its assembly map is computed once over repeated builds."""
    import copy
    import pickle

    from cryptinfer.solver import precond as P
    energy, x, params = _gel_setup("nodal")
    (b, *_) = element_blocks(energy, x, params)
    for c in (copy.copy(b), copy.deepcopy(b), pickle.loads(pickle.dumps(b))):
        assert c.translation_invariant == b.translation_invariant and torch.equal(c[1], b[1])
    P.clear_caches()
    calls = []
    orig = P._assembly_map
    P._assembly_map = lambda *a: calls.append(1) or orig(*a)
    try:
        n = x.shape[0]
        dofs = DofMap.from_masks(n, fixed=np.arange(n) < 4)
        for _ in range(3):
            P.build_preconditioner("lu", energy, x, params, dofs)
    finally:
        P._assembly_map = orig
    assert len(calls) == 1


@pytest.mark.parametrize("mix", ["all-indefinite", "mixed", "all-psd"])
def test_project_psd_is_the_eigenvalue_clamp(mix):
    from cryptinfer.solver.precond import project_psd
    g = torch.Generator().manual_seed(5)
    A = torch.randn(12, 6, 6, generator=g, dtype=D)
    H = A + A.transpose(1, 2)
    psd = A @ A.transpose(1, 2)
    if mix == "mixed":
        H[::2] = psd[::2]
    elif mix == "all-psd":
        H = psd
    w, Q = torch.linalg.eigh(H)
    ref = (Q * w.clamp_min(0.0)[..., None, :]) @ Q.transpose(1, 2)
    out = project_psd(H)
    assert torch.allclose(out, ref, atol=1e-12, rtol=0)
    assert float(torch.linalg.eigvalsh(out).min()) >= -1e-12


def test_assembly_map_equals_dense_sum_for_mixed_element_sizes():
    """Triangles, tetrahedra and edges sharing nodes, a node in no element, repeated element
    node sets: the CSR built from node pairs is the dense sum of the scattered blocks."""
    from cryptinfer.solver import precond as P
    from cryptinfer.energy.base import element_dofs
    rng = np.random.default_rng(7)
    N = 23                                       # node 22 is in no element
    blocks = []
    for E, k in ((30, 3), (12, 4), (9, 2)):
        idx = torch.as_tensor(np.stack([rng.choice(22, k, replace=False) for _ in range(E)]))
        idx[-1] = idx[0]                         # the same element twice
        H = torch.as_tensor(rng.standard_normal((E, 3 * k, 3 * k)))
        blocks.append((element_dofs(idx), H))
    pos, indptr, indices = P._assembly_map(blocks, 3 * N)
    vals = np.concatenate([H.numpy().reshape(-1) for _, H in blocks])
    A = np.zeros((3 * N, 3 * N))
    rows = np.repeat(np.arange(3 * N), np.diff(indptr))
    np.add.at(A, (rows, indices), np.bincount(pos, weights=vals, minlength=len(indices)))
    ref = np.zeros((3 * N, 3 * N))
    for dof, H in blocks:
        for d, h in zip(dof.numpy(), H.numpy()):
            ref[np.ix_(d, d)] += h
    assert np.allclose(A, ref, rtol=0, atol=1e-12)
    assert all(np.all(np.diff(indices[a:b]) > 0) for a, b in zip(indptr[:-1], indptr[1:]))  # sorted, unique
    assert indptr[3 * 22 + 3] == indptr[3 * 22]  # the isolated node has no entries


@pytest.mark.parametrize("case", ["vertex", "gel-nodal"])
def test_assembled_element_products_are_the_block_products(case):
    """The element HVP with the blocks summed into one sparse matrix (the default) against
    the batched block products and double backward, on the vertex model's mixed element
    sizes (triangles, edges, the regulariser) and the gel's tets; in float32 the CSR keeps
    the blocks' dtype. Element DOFs that are not whole nodes fall back to block products."""
    from cryptinfer.solver.precond import ElementHessian, _assemble, _assembled_csr
    energy, x, params = _vertex_setup(seed=5) if case == "vertex" else _gel_setup("nodal")
    held = np.zeros((len(x), 3), bool)
    held[::3, 2] = held[1::5] = True                 # some coordinates and whole nodes fixed
    for dofs in (DofMap.from_masks(len(x)), DofMap.from_masks(len(x), held=held)):
        z = dofs.gather(x)
        v = torch.randn(dofs.n_free, generator=torch.Generator().manual_seed(6), dtype=D)
        ops = {}
        for mode, asm in (("element", True), ("element", False), ("reverse", True)):
            ob = Objective(energy, params, dofs, x, hvp_mode=mode, assembled=asm)
            ob.set_point(z)
            ops[(mode, asm)] = ob
        assert ops[("element", True)]._op.A is not None and ops[("element", False)]._op.A is None
        hv = ops[("element", False)].hvp(v)
        assert torch.allclose(ops[("element", True)].hvp(v), hv, rtol=1e-13, atol=1e-13)
        assert torch.allclose(ops[("reverse", True)].hvp(v), hv, rtol=1e-10, atol=1e-12)
    dofs = DofMap.from_masks(len(x))
    v = torch.randn(dofs.n_free, generator=torch.Generator().manual_seed(6), dtype=D)
    ops[("element", True)] = ob = Objective(energy, params, dofs, x, hvp_mode="element")
    ob.set_point(dofs.gather(x))
    hv = ops[("element", True)].hvp(v)
    blocks = element_blocks(energy, x, params)
    A32 = _assembled_csr([(d, H.float()) for d, H in blocks], 3 * len(x))
    A64 = ops[("element", True)]._op.A      # every DOF free: v is the full vector
    assert A32.dtype == torch.float32 and A64.dtype == D
    assert torch.allclose(torch.mv(A32, v.float()).double(), torch.mv(A64, v), rtol=1e-5, atol=1e-5)
    # a block over single coordinates (not node-major xyz triples): block products
    odd = [(torch.tensor([[0, 4, 8]]), torch.eye(3, dtype=D)[None])]
    assert _assembled_csr(odd, 3 * len(x)) is None
    op = ElementHessian(odd, [], dofs, assembled=True)
    assert op.A is None
    w = torch.zeros(dofs.n_free, dtype=D)
    w[[0, 4, 8]] = torch.tensor([1.0, 2.0, 3.0], dtype=D)
    assert torch.equal(op(w), w)
    with pytest.raises(ValueError, match="node-major"):     # the preconditioner's assembly needs nodes
        _assemble(odd, dofs)


def test_preconditioner_blocks_auto_resolution_and_the_same_equilibrium():
    """``precond_blocks="auto"`` resolves to Gauss-Newton blocks for a tissue on a substrate
    and to projected exact blocks for a free cell (recorded in the result's options); the
    preconditioner changes the path, not the equilibrium (the same energy and cell vertices;
    face-interior nodes, which the slaved parametrisation lays out from the path's last
    reference, may differ tangentially by more, and so the energy by that layout's share)."""
    from cryptinfer.mesh import single_cell
    mono = hex_monolayer(1, n=2)
    vm = VertexModel(mono, dtype=D)
    g = radial_pattern(mono, apical=lambda r: 1 + 4 * np.exp(-r**2 / 4), basal=1.0, lateral=0.5, dtype=D)
    p = vm.params(g, kappa=1e4)
    auto = relax(vm, p, vm.rigid_substrate_dofs())
    proj = relax(vm, p, vm.rigid_substrate_dofs(), options=RelaxOptions(newton=NewtonOptions(precond_blocks="projected")))
    assert auto.success and proj.success
    assert auto.options["newton"]["precond_blocks"] == "gauss-newton"
    assert proj.options["newton"]["precond_blocks"] == "projected"
    energy = lambda r: sum(float(v) for v in r.breakdown.values())
    assert abs(energy(auto) - energy(proj)) <= 1e-7 * abs(energy(proj))
    base = torch.zeros(mono.n_nodes, dtype=torch.bool)
    base[torch.as_tensor(mono.base_tri).reshape(-1)] = True
    assert float((auto.x - proj.x)[base].abs().max()) < 1e-5 * mono.width
    cell = VertexModel(single_cell(n=1), dtype=D)
    free = relax(cell, cell.params(cell.uniform_gamma(1.0), kappa=1e4), cell.free_dofs(), options=RelaxOptions(max_outer=1))
    assert free.options["newton"]["precond_blocks"] == "projected"
    with pytest.raises(ValueError, match="precond_blocks"):
        NewtonOptions(precond_blocks="exact")


def test_gauss_newton_blocks_take_exact_element_products(monkeypatch):
    """With Gauss-Newton preconditioner blocks, ``hvp_mode="auto"`` asks for element products
    (exact blocks at every Newton step) where every term gives its Hessian as elements, and
    reaches the equilibrium that double-backward products reach."""
    import importlib
    R = importlib.import_module("cryptinfer.solver.relax")   # the module, not the function of that name
    seen = []

    def spy(*a, hvp_mode="auto", **k):
        seen.append(hvp_mode)
        return Objective(*a, hvp_mode=hvp_mode, **k)

    monkeypatch.setattr(R, "Objective", spy)
    mono = hex_monolayer(1, n=2)
    vm = VertexModel(mono, dtype=D)
    g = radial_pattern(mono, apical=lambda r: 1 + 4 * np.exp(-r**2 / 4), basal=1.0, lateral=0.5, dtype=D)
    p = vm.params(g, kappa=1e4)
    auto = relax(vm, p, vm.rigid_substrate_dofs())
    assert auto.options["newton"]["precond_blocks"] == "gauss-newton" and seen and set(seen) == {"element"}
    seen.clear()
    rev = relax(vm, p, vm.rigid_substrate_dofs(), options=RelaxOptions(newton=NewtonOptions(hvp_mode="reverse")))
    assert set(seen) == {"reverse"} and auto.success and rev.success
    assert float((auto.x - rev.x).abs().max()) < 1e-6 * mono.width


def test_structure_cache_confirms_hits_drops_the_least_recent_and_is_thread_safe():
    import threading
    from cryptinfer.caching import StructureCache
    c = StructureCache(2)
    c.put("a", 1, "A")
    c.put("b", 2, "B")
    assert c.get("a", lambda s: s == 1) == "A"      # a is now the most recent
    c.put("c", 3, "C")
    assert c.get("b", lambda s: True) is None and len(c) == 2
    assert c.get("a", lambda s: s == 99) is None    # a fingerprint hit the structure does not confirm
    builds, errors = [], []

    def worker(seed):
        rng = np.random.default_rng(seed)
        try:
            for _ in range(300):
                k = int(rng.integers(5))
                v = c.get_or_build(k, lambda s, k=k: s == k, k, lambda k=k: builds.append(k) or 10 * k)
                assert v == 10 * k
        except Exception as e:   # pragma: no cover - the failure is the assertion below
            errors.append(e)

    ts = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors and len(c) == 2 and builds


def test_relaxes_in_threads_match_the_serial_ones():
    """Two crypt-like relaxations in two threads (sharing the element-DOF, assembly, ordering
    and slaved-template caches) end where the same relaxations end one after the other."""
    from concurrent.futures import ThreadPoolExecutor
    cases = []
    for peak in (2.0, 4.0):
        m = hex_monolayer(1, n=2)
        vm = VertexModel(m, dtype=D)
        g = radial_pattern(m, apical=lambda r, p=peak: 1 + p * np.exp(-r**2 / 4), basal=1.0, lateral=0.5, dtype=D)
        cases.append((vm, vm.params(g, kappa=1e4)))
    run = lambda c: relax(c[0], c[1], c[0].rigid_substrate_dofs())
    serial = [run(c) for c in cases]
    with ThreadPoolExecutor(2) as ex:
        threaded = list(ex.map(run, cases))
    assert all(r.success for r in serial + threaded)
    for a, b in zip(serial, threaded):   # to the solver's tolerance (a cache hit changes the path)
        assert float((a.x - b.x).abs().max()) < 1e-6
    assert float((serial[0].x - serial[1].x).abs().max()) > 1e-3


def test_low_rank_coalesced_sums_repeats_and_keeps_its_pattern_apart():
    """``LowRank.coalesced`` sums repeated (row, dof) entries like a dense scatter, at the
    first call on a pattern and on a kept one with new values; a pattern that differs from
    a kept one only where the cache's fingerprint does not look gets its own merge."""
    from cryptinfer.energy.base import _COALESCE, LowRank
    g = torch.Generator().manual_seed(3)
    n_full, C = 30, 4
    rows = torch.randint(0, C, (400,), generator=g)
    dofs = torch.randint(0, n_full, (400,), generator=g)

    def dense(r, d, v):
        return torch.zeros(C, n_full, dtype=torch.float64).index_put_((r, d), v, accumulate=True)

    _COALESCE.clear()
    kept = []
    for seed in (0, 1):   # the first call builds the pattern, the second reuses it
        vals = torch.randn(400, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        lr = LowRank(rows, dofs, vals, torch.ones(C, dtype=torch.float64), C)
        r, d, v = lr.coalesced(n_full)
        key = r * n_full + d
        assert bool((key[1:] > key[:-1]).all())          # each pair once, sorted
        assert torch.allclose(dense(r, d, v), dense(rows, dofs, vals), rtol=0, atol=1e-13)
        assert len(_COALESCE) == 1
        kept.append(next(iter(_COALESCE._items.values()))[1])
    assert kept[0] is kept[1]                             # the same merge, not built again
    dofs2 = dofs.clone()
    dofs2[1] = (dofs2[1] + 1) % n_full                   # not among the fingerprint's samples
    lr2 = LowRank(rows, dofs2, vals, torch.ones(C, dtype=torch.float64), C)
    r, d, v = lr2.coalesced(n_full)
    assert torch.allclose(dense(r, d, v), dense(rows, dofs2, vals), rtol=0, atol=1e-13)
