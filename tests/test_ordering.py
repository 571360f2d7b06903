"""Nested-dissection ordering (cryptinfer.solver.ordering) and its use in the preconditioner.

The ordering is checked for what an ordering must be (a permutation, on connected,
disconnected and dense-row graphs), for its building block (the multi-source BFS levels
against scipy's shortest paths), and for what it is for: the fill of the sparse factor on
grid Laplacians, whose orderings are well understood (the natural band ordering fills
O(k^3) on a k x k grid, nested dissection O(k^2 log k)), against SuperLU's natural and
minimum-degree orderings.
"""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse import csgraph

from cryptinfer.solver.ordering import _bfs, dense_rows, metis_nested_dissection, nested_dissection

OPTS = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _laplacian(k, dim):
    T = sp.diags([-np.ones(k - 1), 2 * np.ones(k), -np.ones(k - 1)], [-1, 0, 1])
    eye = sp.identity(k)
    terms = []
    for d in range(dim):
        f = [eye] * dim
        f[d] = T
        m = f[0]
        for g in f[1:]:
            m = sp.kron(m, g)
        terms.append(m)
    return (sum(terms) + 1e-3 * sp.identity(k**dim)).tocsc()


def _fill(A, perm=None, spec="NATURAL"):
    if perm is not None:
        A = A[perm][:, perm].tocsc()
    return spla.splu(A, permc_spec=spec, **OPTS).L.nnz


def _is_perm(p, n):
    return p.dtype == np.int64 and np.array_equal(np.sort(p), np.arange(n))


def test_bfs_levels_and_owners_match_shortest_paths():
    rng = np.random.default_rng(0)
    n = 400
    pts = rng.random((n, 2))
    d2 = ((pts[:, None] - pts[None]) ** 2).sum(-1)
    G = sp.csr_matrix((d2 < 0.006) & (d2 > 0)).astype(float)   # a random geometric graph
    sources = np.array([3, 50, 200])
    level, owner = _bfs(G, sources)
    D = csgraph.shortest_path(G, unweighted=True, indices=sources)      # (3, n)
    near = D.min(0)
    reached = np.isfinite(near)
    assert np.array_equal(level[reached], near[reached].astype(np.int64))
    assert np.all(level[~reached] == -1) and np.all(owner[~reached] == -1)
    # the owner's source is one of the nearest
    assert np.all(D[owner[reached], np.nonzero(reached)[0]] == near[reached])


@pytest.mark.parametrize("dim,k,vs_mmd", [(2, 40, 1.25), (3, 12, 1.1)])
def test_grid_fill_is_close_to_minimum_degree_and_far_below_natural(dim, k, vs_mmd):
    A = _laplacian(k, dim)
    p = nested_dissection(A)
    assert _is_perm(p, A.shape[0])
    nd, nat, mmd = _fill(A, p), _fill(A), _fill(A, spec="MMD_AT_PLUS_A")
    assert nd < nat / 2.5
    assert nd < vs_mmd * mmd


def test_disconnected_graph_and_tiny_inputs():
    A = sp.block_diag([_laplacian(20, 2), _laplacian(7, 2), sp.identity(5)]).tocsc()
    p = nested_dissection(A)
    assert _is_perm(p, A.shape[0])
    assert _fill(A, p) < _fill(A) / 1.5
    assert nested_dissection(sp.csc_matrix((0, 0))).shape == (0,)
    assert nested_dissection(sp.identity(1, format="csc")).tolist() == [0]
    with pytest.raises(ValueError, match="square"):
        nested_dissection(sp.csc_matrix((3, 4)))


def test_dense_rows_follow_their_neighbours():
    """A row coupled to every node is ordered last; a hub coupled to one corner patch comes
    after all of its neighbours but not at the end."""
    k = 40
    L = _laplacian(k, 2).tolil()
    n = k * k
    A = sp.lil_matrix((n + 2, n + 2))
    A[:n, :n] = L
    patch = np.array([i * k + j for i in range(12) for j in range(12)])   # a 12 x 12 corner
    A[n, :n] = 1e-2                              # global hub: every node
    A[:n, n] = 1e-2
    A[n + 1, patch] = 1e-2
    A[patch, n + 1] = 1e-2                       # local hub: the corner patch
    A[n, n] = A[n + 1, n + 1] = float(n)
    A = A.tocsc()
    assert dense_rows(A)[n] and not dense_rows(A)[n + 1]     # 144 entries: under 10 sqrt(n)
    hubs = dense_rows(A, dense=3.0)
    assert hubs[n] and hubs[n + 1] and not hubs[:n].any()
    p = nested_dissection(A, dense=3.0)
    assert _is_perm(p, n + 2)
    pos = np.empty(n + 2, np.int64)
    pos[p] = np.arange(n + 2)
    assert pos[n] > pos[n + 1] and pos[n] >= n   # the global hub after everything else but the local one
    assert pos[n + 1] > pos[patch].max()
    assert pos[n + 1] < n                        # ... and before the rest of the grid's last separator
    assert _fill(A, p) < 1.5 * _fill(A, spec="MMD_AT_PLUS_A")


def test_preconditioner_uses_dissection_for_large_dense_row_patterns(monkeypatch):
    """Above its size threshold and with dense rows, the preconditioner's factorisation runs
    on METIS's nested-dissection ordering, solves exactly, and reuses the kept ordering."""
    from cryptinfer.solver import precond as P
    P.clear_caches()
    A = _laplacian(30, 2).tolil()
    n = A.shape[0]
    B = sp.lil_matrix((n + 1, n + 1))
    B[:n, :n] = A
    B[n, :n] = 1e-3
    B[:n, n] = 1e-3
    B[n, n] = 10.0
    B = B.tocsc()
    monkeypatch.setattr(P, "_ND_MIN", 100)
    calls = []
    real = P.metis_nested_dissection
    monkeypatch.setattr(P, "metis_nested_dissection", lambda M: calls.append(M.shape) or real(M))
    r = np.random.default_rng(1).standard_normal(n + 1)
    for trial in range(2):
        M = (B + trial * sp.identity(n + 1)).tocsc()
        lu, perm = P._factorise(M)
        assert perm is not None                   # factorised on the permuted matrix
        y = P._SparseLU(lu, None, None, None, "cpu", None, perm)._solve(r)
        assert np.allclose(M @ y, r, rtol=0, atol=1e-10 * np.abs(r).max())
    assert calls == [(n + 1, n + 1)]              # ordered once, kept for the second matrix
    P.clear_caches()


def test_metis_ordering_is_a_permutation_with_less_fill_than_natural():
    """METIS's ordering (the preconditioner's for large dense-row patterns) is a permutation,
    cuts a 3D grid's fill far below the natural order and near minimum degree, and handles
    the trivial and malformed inputs."""
    A = _laplacian(12, 3)
    p = metis_nested_dissection(A)
    assert _is_perm(p, A.shape[0])
    assert _fill(A, p) < _fill(A) / 2.5 and _fill(A, p) < 1.3 * _fill(A, spec="MMD_AT_PLUS_A")
    assert metis_nested_dissection(sp.identity(1, format="csc")).tolist() == [0]
    with pytest.raises(ValueError, match="square"):
        metis_nested_dissection(sp.csc_matrix((3, 4)))
