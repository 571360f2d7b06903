"""Structure caches: what depends only on a mesh's topology or a matrix's sparsity pattern
is computed once and reused by later solves on the same structure.

Every structure cache of the package is a :class:`StructureCache` (the few small
``functools.lru_cache`` tables keyed by plain arguments are not structure caches): explicitly keyed (a cheap
fingerprint of the structure), confirmed on every hit against the structure it was built
from (a fingerprint collision costs time, never a wrong result), bounded (least recently
used entries go first), and guarded by a lock, so solves in several threads may share it.
Values are built outside the lock: two threads that miss together both build, and the
second's result is kept.

The caches the package keeps, each owned by the module that uses it:

- :func:`cryptinfer.energy.base.element_dofs`: flat DOF indices per element index tensor;
- :meth:`cryptinfer.energy.base.LowRank.coalesced`: the sort that merges repeated entries of a
  low-rank part, per COO pattern;
- :mod:`cryptinfer.solver.precond`: the block-to-CSR assembly map per tuple of DOF index
  tensors, and the fill-reducing ordering per sparsity pattern (``clear_caches()`` forgets
  both, and the low-rank merges);
- :mod:`cryptinfer.solver.slaved`: the slaved parametrisation's template per monolayer and
  constraint set (held weakly by the monolayer: it goes with it).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, Callable, Hashable

__all__ = ["StructureCache"]

_MISS = object()


class StructureCache:
    """A bounded, thread-safe map ``key -> (structure, value)`` whose hits are confirmed.

    ``size``: the number of entries kept (least recently used dropped first).
    """

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, confirm: Callable[[Any], bool], default=None):
        """The value stored under ``key`` if ``confirm(structure)`` holds for its structure,
        else ``default``."""
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
        if hit is not None and confirm(hit[0]):
            return hit[1]
        return default

    def put(self, key: Hashable, structure, value):
        """Store ``(structure, value)`` under ``key`` and return ``value``."""
        with self._lock:
            self._items[key] = (structure, value)
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return value

    def get_or_build(self, key: Hashable, confirm: Callable[[Any], bool], structure,
                     build: Callable[[], Any]):
        """The confirmed value under ``key``, else ``build()`` stored with ``structure``."""
        v = self.get(key, confirm, _MISS)
        return v if v is not _MISS else self.put(key, structure, build())

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
