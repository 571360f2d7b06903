"""Energy-term protocol and the summed energy with a per-term breakdown.

A term is a small object holding topology (index tensors) and names of the parameters it
reads. ``term.energy(x, params)`` is a pure function of positions ``x`` (N, 3) and a
parameter mapping (tensors, which may carry gradients) returning a 0-d tensor
(nN um = 1e-15 J in physical scenes). Forces come from autograd.

For the solver's preconditioner a term may also describe itself as *elements*: a local
energy ``fn(xe, *args)`` of ``k`` nodes applied to every row of ``idx`` (E, k) with
per-element arguments. ``fn`` broadcasts over leading dimensions: ``xe`` (..., k, 3) and
arguments (..., ...) give energies (...,), so it runs on all elements at once (E, k, 3) -> (E,)
and equally under ``torch.func.vmap`` on one element. Its Hessian blocks are taken by
autograd (:func:`cryptinfer.solver.precond.element_blocks`), never written by hand.
A term whose Hessian has a rank-one part per cell (the volume penalty) reports it via
``low_rank`` as a sparse gradient and a weight, never assembled dense.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import torch

from ..caching import StructureCache
from ..geometry import TriangleGeometry

__all__ = ["Elements", "LowRank", "EnergyTerm", "Energy", "element_dofs"]


@dataclass(frozen=True)
class Elements:
    """Local energies ``fn(x[idx], *args)`` (E,) summed over the elements: ``idx`` (E, k) node
    indices, ``args`` per-element tensors with leading dimension E.

    ``translation_invariant``: ``fn`` depends on its ``k`` nodes only through the differences
    ``x_i - x_0`` (areas, lengths, strain energies). Its ``3k x 3k`` Hessian is then fixed by
    the ``3(k-1)`` rows of nodes ``1..k-1`` (fewer backward passes), and a preconditioner
    projects the smaller reduced block onto the PSD cone. A wrong ``True`` corrupts the exact
    element HVP, so every flagged term is checked in ``tests/test_solver_parts.py`` (its
    element gradients sum to zero over the nodes).

    ``hessian``: optional closed form ``hessian(x[idx], *args)`` -> (E, 3k, 3k) of the same
    local energy's Hessian (node-major xyz). When every energy on the same elements has one,
    the element blocks are their sum, without autograd (each is checked against autograd in
    ``tests/test_local_hessians.py``).
    """

    idx: torch.Tensor
    fn: Callable
    args: tuple
    translation_invariant: bool = False
    hessian: Callable | None = None


_ELEMENT_DOFS = StructureCache(32)   # id(idx) -> ((idx, its version), dof tensor)


def element_dofs(idx: torch.Tensor) -> torch.Tensor:
    """(E, 3k) int64 flat DOF indices ``3 node + d`` of element node indices ``idx`` (E, k).

    The same tensor object is returned for the same ``idx`` object (and version), so that
    preconditioners can keep assembly patterns keyed by it (two threads that miss together
    may each get their own: an assembly map is then built once more, never wrong).
    """
    version = idx._version
    hit = _ELEMENT_DOFS.get(id(idx), lambda ref: ref[0] is idx and ref[1] == version)
    if hit is not None:
        return hit
    E, k = idx.shape
    dof = (3 * idx[:, :, None] + torch.arange(3, device=idx.device)).reshape(E, 3 * k)
    return _ELEMENT_DOFS.put(id(idx), (idx, version), dof)   # the entry keeps idx alive: its id stays unique


@dataclass(frozen=True)
class LowRank:
    """Hessian part ``sum_c w_c g_c g_c^T`` with ``g_c`` given in COO as (row c, dof, value)."""

    rows: torch.Tensor
    dofs: torch.Tensor
    vals: torch.Tensor
    weights: torch.Tensor  # (C,)
    n_rows: int
    #: element-local PSD blocks ``(dof_idx (E, m), H (E, m, m))`` a preconditioner may use
    #: instead of a Woodbury update (for low-rank parts with very many rows); None: Woodbury.
    substitute: tuple | None = None
    #: (C,) values of the functions whose gradients the rows ``g_c`` are, where the term
    #: offers them (a stiff penalty ``w/2 phi^2``: the cell volumes); Newton-CG's line search
    #: corrects its trial points with them (:mod:`cryptinfer.solver.correction`). None: not offered.
    values: torch.Tensor | None = None

    def coalesced(self, n_full: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(rows, dofs, vals)`` with repeated ``(row, dof)`` entries summed: each pair once,
        sorted by ``row * n_full + dof`` (``n_full``: the number of coordinates, ``3 N``).

        Which entries repeat depends only on the pattern ``(rows, dofs)``, which a term
        gives again at every point: the sort that finds them is kept per pattern
        (:data:`_COALESCE`) and only the values are summed anew."""
        key = self.rows * n_full + self.dofs
        n = key.numel()
        probe = key[:: max(1, n // 64)]
        tag = (n_full, n, str(key.device), int(probe.sum()), int((probe * probe).sum()))
        uk, inv = _COALESCE.get_or_build(tag, lambda ref: torch.equal(ref, key), key,
                                         lambda: torch.unique(key, return_inverse=True))
        vals = torch.zeros(len(uk), dtype=self.vals.dtype, device=self.vals.device).index_add_(0, inv, self.vals)
        return uk // n_full, uk % n_full, vals


_COALESCE = StructureCache(4)   # low-rank COO pattern ``row * n_full + dof`` -> (unique keys, inverse)


class EnergyTerm(ABC):
    """Base class: subclasses set ``name`` and implement :meth:`energy`."""

    name: str = "term"
    #: True when :meth:`elements` and :meth:`low_rank` together give this term's whole
    #: Hessian (so an element-by-element HVP is exact); subclasses that describe
    #: themselves completely set it (a term with a zero Hessian, too). A subclass that
    #: overrides ``energy`` inherits the flag: it must reset it unless it also overrides
    #: ``elements``/``low_rank`` consistently.
    hessian_from_elements: bool = False
    #: True when :meth:`energy` takes a keyword ``geo``: a
    #: :class:`~cryptinfer.geometry.TriangleGeometry` of ``x`` that :class:`Energy` shares
    #: between the terms of one evaluation (``None``: the term makes its own).
    shares_geometry: bool = False

    @abstractmethod
    def energy(self, x: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """0-d energy of positions ``x`` (N, 3) with parameters ``params``."""

    def elements(self, x, params) -> list[Elements]:
        return []

    def low_rank(self, x, params) -> list[LowRank]:
        return []

    def low_rank_values(self, x, params) -> list[torch.Tensor]:
        """The ``values`` of this term's :meth:`low_rank` parts that offer them (no element
        substitute), in the same order, without their gradients: what Newton-CG's line search
        re-evaluates at each trial point. A term with such parts overrides it when the
        values are cheaper than the whole low-rank description."""
        return [lr.values for lr in self.low_rank(x, params) if lr.values is not None and lr.substitute is None]

    def step_limit(self, x, dx, params) -> float:
        """Largest ``t`` such that ``x + s dx`` keeps the energy finite for ``s < t``, where
        the term can tell cheaply (inf: no limit known). Line searches start below it."""
        return float("inf")


class Energy:
    """Sum of energy terms. ``Energy(terms)(x, params)`` is the total; :meth:`breakdown` each term.

    Term names must be unique: the breakdown is keyed by them and shows exactly the terms
    that were built (an effect that is off adds no term).
    """

    def __init__(self, terms: Sequence[EnergyTerm]):
        if not terms:
            raise ValueError("Energy needs at least one term")
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"energy term names must be unique, got {names}")
        self.terms = tuple(terms)

    def __call__(self, x: torch.Tensor, params: Mapping[str, torch.Tensor]) -> torch.Tensor:
        geo = TriangleGeometry(x)
        total = None
        for t in self.terms:
            e = t.energy(x, params, geo=geo) if t.shares_geometry else t.energy(x, params)
            total = e if total is None else total + e
        return total

    def without(self, *names: str) -> "Energy":
        """The same sum without the named terms (e.g. the physical energy without the regulariser)."""
        return Energy([t for t in self.terms if t.name not in names])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.terms)

    def breakdown(self, x, params) -> dict[str, float]:
        """Energy of every term as Python floats, in term order."""
        with torch.no_grad():
            geo = TriangleGeometry(x)
            return {t.name: float(t.energy(x, params, geo=geo) if t.shares_geometry else t.energy(x, params))
                    for t in self.terms}

    @property
    def hessian_from_elements(self) -> bool:
        """Every term's Hessian is given by its elements and low-rank parts."""
        return all(t.hessian_from_elements for t in self.terms)

    def elements(self, x, params) -> list[Elements]:
        return [e for t in self.terms for e in t.elements(x, params)]

    def low_rank(self, x, params) -> list[LowRank]:
        return [lr for t in self.terms for lr in t.low_rank(x, params)]

    def low_rank_values(self, x, params) -> list[torch.Tensor]:
        """:meth:`EnergyTerm.low_rank_values` of every term, in term order."""
        return [v for t in self.terms for v in t.low_rank_values(x, params)]

    def corrected_low_rank(self, x, params) -> list[LowRank]:
        """The low-rank parts whose values :meth:`low_rank_values` gives, in the same order
        (with ``values`` and without an element substitute): what Newton-CG's line search
        corrects. Only the terms that offer values describe their parts (a gel's nodal part
        is costly and has a substitute)."""
        return [lr for t in self.terms if t.low_rank_values(x, params) for lr in t.low_rank(x, params)
                if lr.values is not None and lr.substitute is None]

    def step_limit(self, x, dx, params) -> float:
        """Smallest :meth:`EnergyTerm.step_limit` of the terms."""
        return min([t.step_limit(x, dx, params) for t in self.terms] + [float("inf")])
