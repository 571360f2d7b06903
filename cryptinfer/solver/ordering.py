"""Fill-reducing orderings for the sparse factorisation of the preconditioner.

SuperLU's own orderings (scipy) are minimum degree (MMD) and COLAMD. For large patterns with
dense rows (the vertex coordinates of the slaved free cell, each coupled to a third of the
nodes) MMD's ordering costs more than the factorisation it orders, and grows faster: the
preconditioner orders those by METIS's nested dissection (:func:`metis_nested_dissection`,
``pymetis``), with the fill of MMD and a fraction of its ordering time
(docs/benchmarks.md, "Orderings").

:func:`nested_dissection` is George's automatic nested dissection by breadth-first level
sets, level-synchronous, kept as the peer of that benchmark and for patterns without a
graph partitioner:

1. Dense rows (AMD's rule: more than ``max(16, 10 sqrt(n))`` entries) are left out of the
   dissection, as AMD leaves them out of its elimination; with them every node is two
   steps from every other and no level set separates anything. Each is then placed right
   after the last of its neighbours (:func:`_with_hubs`): a row coupled to everything goes
   last, one coupled to a patch goes with the smallest separator enclosing the patch.
2. Every connected piece of the remaining graph larger than ``leaf`` is cut by one level
   set of a breadth-first search from a pseudo-peripheral node (the farthest node from an
   arbitrary start): the smallest level that leaves at least ``balance`` of the piece on
   either side. Each level set of a BFS separates the levels before it from those after it;
   its nodes with no neighbour in the next level separate nothing and join the near side.
3. The separator is ordered after the two sides, and the sides are cut again; all pieces
   of one round are handled together (one multi-source BFS per sweep over the whole
   graph), so the cost is a few graph sweeps per round and about ``log2(n / leaf)`` rounds.

Its level sets are thick on the surface meshes of the model (a slaved face couples each
node to its whole face): on the free sphere at 24 576 facets its factors hold 4x the fill of
MMD's or METIS's. Pieces of at most ``leaf`` nodes keep their natural order.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

__all__ = ["nested_dissection", "metis_nested_dissection", "dense_rows"]


def _bfs(G: sp.csr_matrix, sources: np.ndarray):
    """Multi-source BFS on the CSR pattern ``G`` (n, n): ``(level, owner)`` (n,) int64, with
    ``level`` the distance to the nearest source (-1: unreached) and ``owner`` the index in
    ``sources`` of the source whose search reached the node first (-1: unreached).

    One scipy BFS from a virtual node whose out-edges go to the sources. Its FIFO queue
    visits nodes level by level and enqueues children in their parents' order, so the
    queue positions of the parents are non-decreasing along the order: each level is the
    run of nodes whose parents lie in the previous level (a ``searchsorted`` per level).
    """
    n, k = G.shape[0], len(sources)
    indptr = np.concatenate([G.indptr, [G.indptr[-1] + k]])
    indices = np.concatenate([G.indices, sources.astype(G.indices.dtype)])
    Ga = sp.csr_matrix((np.ones(len(indices)), indices, indptr), shape=(n + 1, n + 1))
    order, pred = csgraph.breadth_first_order(Ga, n, directed=True, return_predecessors=True)
    pos = np.empty(n + 1, np.int64)
    pos[order] = np.arange(len(order))
    parent_pos = pos[np.maximum(pred[order], 0)]
    parent_pos[0] = -1
    starts = [0, 1]
    while starts[-1] < len(order):
        starts.append(int(np.searchsorted(parent_pos, starts[-1], "left")))
    level_of_pos = np.searchsorted(np.asarray(starts), np.arange(len(order)), "right") - 1
    level = np.full(n + 1, -1, np.int64)
    level[order] = level_of_pos - 1
    owner = np.full(n + 1, -1, np.int64)
    owner[sources] = np.arange(k)
    for a, b in zip(starts[2:-1], starts[3:]):  # level by level: a child takes its parent's owner
        owner[order[a:b]] = owner[pred[order[a:b]]]
    return level[:n], owner[:n]


def _pieces(G: sp.csr_matrix, seeds: np.ndarray):
    """Connected pieces of ``G``: ``(level, piece)`` (n,) int64, BFS levels from one seed per
    piece. ``seeds`` are tried first (usually one per piece already); if they miss nodes, the
    connected components give one seed each and the search runs once more."""
    level, piece = _bfs(G, np.asarray(seeds, np.int64))
    if (level < 0).any():
        _, lab = csgraph.connected_components(G, directed=True, connection="strong")
        _, seeds = np.unique(lab, return_index=True)
        level, piece = _bfs(G, seeds)
    return level, piece


def _first_per_group(keys: np.ndarray, values: np.ndarray, ngroups: int, largest: bool):
    """Index of the smallest (or largest) value in each group ``keys`` (0..ngroups-1)."""
    o = np.lexsort((-values if largest else values, keys))
    first = np.searchsorted(keys[o], np.arange(ngroups))
    return o[first]


def dense_rows(A: sp.spmatrix, dense: float = 10.0) -> np.ndarray:
    """(n,) bool: rows of the symmetric pattern of ``A`` (n, n) with more than
    ``max(16, dense * sqrt(n))`` off-diagonal entries (AMD's rule for dense rows)."""
    return _dense(_pattern(A), dense)


def _dense(G: sp.csr_matrix, dense: float) -> np.ndarray:
    """The rule of :func:`dense_rows` on an off-diagonal pattern ``G`` (:func:`_pattern`)."""
    return np.diff(G.indptr) > max(16.0, dense * np.sqrt(G.shape[0]))


def _pattern(A: sp.spmatrix) -> sp.csr_matrix:
    """The off-diagonal pattern of ``A + A^T`` as a CSR matrix of ones."""
    G = sp.csr_matrix(A, copy=True)
    G.data = np.ones_like(G.data, dtype=np.float64)
    G = (G + G.T).tocsr()
    G.setdiag(0)
    G.eliminate_zeros()
    G.data[:] = 1.0
    return G


def nested_dissection(A: sp.spmatrix, leaf: int = 16, dense: float = 10.0, balance: float = 0.25) -> np.ndarray:
    """Nested-dissection ordering of the symmetric sparsity pattern of ``A`` (n, n).

    Returns ``perm`` (n,) int64, new -> old: factorise ``A[perm][:, perm]``. Only the pattern
    of ``A + A^T`` is used. ``leaf``: pieces of at most this many nodes are not cut further;
    ``dense``: rows with more than ``max(16, dense * sqrt(n))`` entries (:func:`dense_rows`) are
    left out of the dissection and placed after the last of their neighbours; ``balance``:
    each cut leaves at least this fraction of its piece on either side where a level set can.
    """
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"nested_dissection needs a square matrix, got shape {A.shape}")
    G = _pattern(A)
    hub = _dense(G, dense)
    nodes = np.nonzero(~hub)[0]          # active nodes (global ids); S is G on them
    perm = np.empty(len(nodes), np.int64)  # ordering of the non-hub nodes, filled below
    S = G[nodes][:, nodes].tocsr()
    lo = np.zeros(len(nodes), np.int64)  # start of the range of the piece each node was in
    seeds = np.zeros(min(1, len(nodes)), np.int64)
    while len(nodes):
        level, piece = _pieces(S, seeds)
        npc = int(piece.max()) + 1
        size = np.bincount(piece, minlength=npc)
        # lay the pieces of one parent range out one after another from its start
        plo = np.full(npc, np.iinfo(np.int64).max)
        np.minimum.at(plo, piece, lo)
        o = np.lexsort((np.arange(npc), plo))
        before = np.cumsum(size[o]) - size[o]
        first_of_parent = np.r_[True, plo[o][1:] != plo[o][:-1]]
        start = np.empty(npc, np.int64)
        start[o] = plo[o] + before - before[first_of_parent][np.cumsum(first_of_parent) - 1]
        # small pieces: natural order, done
        small = size <= leaf
        done = small[piece]
        if done.any():
            pd, nd_ = piece[done], nodes[done]
            oo = np.lexsort((nd_, pd))
            pd, nd_ = pd[oo], nd_[oo]
            perm[start[pd] + np.arange(len(pd)) - np.searchsorted(pd, pd)] = nd_
        keep = ~done
        if not keep.any():
            break
        # pseudo-peripheral node of every large piece: the farthest from its seed
        big = np.nonzero(~small)[0]
        remap = -np.ones(npc, np.int64)
        remap[big] = np.arange(len(big))
        kn = np.nonzero(keep)[0]
        far = kn[_first_per_group(remap[piece[kn]], level[kn], len(big), largest=True)]
        S2 = S[kn][:, kn].tocsr()
        pos_in = -np.ones(len(nodes), np.int64)
        pos_in[kn] = np.arange(len(kn))
        lev, own = _bfs(S2, pos_in[far])
        # cut each piece at its smallest level set that leaves at least ``balance`` of the
        # piece on either side (the median level if none does)
        pc = own
        nb, L = len(big), int(lev.max()) + 1
        cnt = np.bincount(pc * L + lev, minlength=nb * L).reshape(nb, L)
        sz = cnt.sum(1, keepdims=True)
        after = np.cumsum(cnt, 1)
        before = after - cnt
        ok = (before >= balance * sz) & (sz - after >= balance * sz)
        median = np.argmax(after >= (sz + 1) // 2, axis=1)
        cut = np.where(ok.any(1), np.argmin(np.where(ok, cnt, np.iinfo(np.int64).max), axis=1), median)
        sep = lev == cut[pc]
        # thin the separator: a node of the cut level with no neighbour beyond it separates
        # nothing and joins the near side
        rows = np.repeat(np.arange(len(lev)), np.diff(S2.indptr))
        beyond = np.bincount(rows, weights=(lev[S2.indices] == cut[pc[rows]] + 1), minlength=len(lev)) > 0
        thin = sep & beyond
        lost = np.bincount(pc[thin], minlength=nb) == 0   # nothing beyond the cut: keep the level
        sep = np.where(lost[pc], sep, thin)
        gl = nodes[kn]
        si = np.nonzero(sep)[0]
        oo = np.lexsort((gl[si], pc[si]))
        si = si[oo]
        nsep = np.bincount(pc[si], minlength=len(big))
        bstart, bsize = start[big], size[big]
        perm[bstart[pc[si]] + bsize[pc[si]] - nsep[pc[si]] + np.arange(len(si)) - np.searchsorted(pc[si], pc[si])] = gl[si]
        rest = ~sep
        # a piece whose cut took every node (a clique-like piece) is finished by that
        nodes, lo = gl[rest], bstart[pc[rest]]
        S = S2[rest][:, rest].tocsr()
        seeds = np.zeros(0, np.int64)
        if len(nodes):
            # one seed per remaining part of each piece: its first node on either side of the cut
            side = (lev[rest] > cut[pc[rest]]).astype(np.int64)
            key = 2 * pc[rest] + side
            _, seeds = np.unique(key, return_index=True)
    return _with_hubs(G, perm, np.nonzero(hub)[0])


def _with_hubs(G: sp.csr_matrix, order: np.ndarray, hubs: np.ndarray) -> np.ndarray:
    """Insert ``hubs`` into the ordering ``order`` (new -> old) of the other nodes: each right
    after the last of its non-hub neighbours (at the smallest separator enclosing its
    neighbourhood; a hub adjacent to everything goes last)."""
    n = G.shape[0]
    if len(hubs) == 0:
        return order
    key = np.full(n, -1.0)
    key[order] = np.arange(len(order))
    Gh = G[hubs]
    rows = np.repeat(np.arange(len(hubs)), np.diff(Gh.indptr))
    last = np.full(len(hubs), -1.0)
    np.maximum.at(last, rows, key[Gh.indices])           # hubs' own entries are -1 here
    key[hubs] = np.where(last >= 0, last, len(order)) + 0.5
    return np.argsort(key, kind="stable")


def metis_nested_dissection(A: sp.spmatrix) -> np.ndarray:
    """METIS's nested-dissection ordering (``pymetis``) of the symmetric sparsity pattern of
    ``A`` (n, n): ``perm`` (n,) int64, new -> old, as :func:`nested_dissection`. METIS
    separates by multilevel graph partitioning rather than by level sets, and handles dense
    rows itself; on the slaved free cell's pattern its factors are several times sparser
    than the breadth-first ones (docs/benchmarks.md, "Orderings")."""
    import pymetis
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"metis_nested_dissection needs a square matrix, got shape {A.shape}")
    if n <= 1:
        return np.arange(n, dtype=np.int64)
    G = _pattern(A)
    if hasattr(pymetis, "CSRAdjacency"):    # pymetis >= 2025.2; the keyword form is deprecated there
        perm, _ = pymetis.nested_dissection(adjacency=pymetis.CSRAdjacency(G.indptr, G.indices))
    else:
        perm, _ = pymetis.nested_dissection(xadj=G.indptr, adjncy=G.indices)
    return np.asarray(perm, dtype=np.int64)
