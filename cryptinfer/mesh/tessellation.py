"""Planar cell tessellations: the 2D footprint of a monolayer.

A tessellation is a polygon complex in the plane: shared vertices and, per cell, a
counter-clockwise loop of vertex indices. Lengths are in the caller's unit (micrometres
in scenes); nothing here is scaled.

Two generators:

* :func:`hexagonal_disc` -- regular hexagons on a triangular lattice, all cells within
  ``rings`` lattice steps of a central cell (1, 7, 19, 37, 61, 91, 127, ... cells).
* :func:`voronoi_disc` -- the same seeds jittered with a seeded RNG and tessellated by
  :class:`scipy.spatial.Voronoi`; an extra ring of ghost seeds bounds every kept cell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Voronoi

__all__ = ["Tessellation", "hexagonal_disc", "voronoi_disc", "hex_centres"]


@dataclass(frozen=True)
class Tessellation:
    """A planar polygon complex.

    Attributes
    ----------
    vertices : (V, 2) float64 array, positions of the junction vertices.
    cells : tuple of int arrays, one counter-clockwise vertex loop per cell.
    centres : (C, 2) float64 array, the cell seeds (lattice centres, or jittered seeds).
    """

    vertices: np.ndarray
    cells: tuple
    centres: np.ndarray

    @property
    def n_cells(self) -> int:
        return len(self.cells)


def hex_centres(rings: int, width: float) -> np.ndarray:
    """Centres of the hexagonal cells within ``rings`` steps of the origin.

    ``width`` is the centre-to-centre distance of neighbouring cells (= flat-to-flat width
    of a hexagon). Returns a (C, 2) array ordered by ring, the central cell first.
    """
    a1 = np.array([width, 0.0])
    a2 = np.array([width / 2.0, width * np.sqrt(3.0) / 2.0])
    pts, dist = [], []
    for i in range(-rings, rings + 1):
        for j in range(-rings, rings + 1):
            k = -i - j
            d = max(abs(i), abs(j), abs(k))
            if d <= rings:
                pts.append(i * a1 + j * a2)
                dist.append(d)
    pts = np.array(pts)
    order = np.lexsort((np.arctan2(pts[:, 1], pts[:, 0]), np.array(dist)))
    return pts[order]


def _check(rings: int, width: float) -> None:
    if int(rings) != rings or rings < 0:
        raise ValueError(f"rings must be a non-negative integer, got {rings!r}")
    if not np.isfinite(width) or width <= 0:
        raise ValueError(f"cell width must be positive and finite, got {width!r}")


def _dedupe(points: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    key = np.round(points / (scale * 1e-6)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return points[first], inverse.reshape(-1)


def hexagonal_disc(rings: int, width: float = 1.0) -> Tessellation:
    """Regular hexagons filling a disc of ``rings`` rings around a central cell.

    The hexagons have flat-to-flat width ``width`` (circumradius ``width / sqrt(3)``), with
    vertices at angles 30 + 60 k degrees. ``rings = 0`` gives a single cell.
    """
    _check(rings, width)
    centres = hex_centres(int(rings), float(width))
    R = width / np.sqrt(3.0)
    ang = np.deg2rad(30.0 + 60.0 * np.arange(6))
    corner = R * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    raw = (centres[:, None, :] + corner[None, :, :]).reshape(-1, 2)
    verts, inv = _dedupe(raw, width)
    cells = tuple(inv.reshape(-1, 6)[c].copy() for c in range(len(centres)))
    return Tessellation(verts, cells, centres)


def _ccw(loop: np.ndarray, verts: np.ndarray) -> np.ndarray:
    p = verts[loop]
    area2 = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    return loop if area2 > 0 else loop[::-1].copy()


def voronoi_disc(rings: int, width: float = 1.0, jitter: float = 0.15, seed: int = 0) -> Tessellation:
    """Jittered Voronoi tessellation of the hexagonal-disc seeds.

    Seeds are the centres of :func:`hexagonal_disc` displaced by a uniform random vector of
    length up to ``jitter * width`` (``numpy.random.default_rng(seed)``). Two extra rings of
    ghost seeds (not jittered) bound the kept cells, so the outer boundary stays roughly
    circular. Cells are returned in the seed order of :func:`hex_centres`.
    """
    _check(rings, width)
    if not (0.0 <= jitter < 0.5):
        raise ValueError(f"jitter must be in [0, 0.5) cell widths, got {jitter!r}")
    rng = np.random.default_rng(seed)
    centres = hex_centres(int(rings), float(width))
    C = len(centres)
    r = jitter * width * np.sqrt(rng.uniform(size=C))
    th = rng.uniform(0, 2 * np.pi, size=C)
    seeds = centres + np.stack([r * np.cos(th), r * np.sin(th)], axis=1)
    ghosts = hex_centres(int(rings) + 2, float(width))[C:]
    vor = Voronoi(np.vstack([seeds, ghosts]))
    loops = []
    for c in range(C):
        region = vor.regions[vor.point_region[c]]
        if -1 in region or len(region) < 3:
            raise RuntimeError(f"Voronoi cell {c} is unbounded; this should not happen with ghost seeds")
        loops.append(np.asarray(region, dtype=np.int64))
    used = np.unique(np.concatenate(loops))
    remap = -np.ones(len(vor.vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts = vor.vertices[used].astype(np.float64)
    cells = tuple(_ccw(remap[l], verts) for l in loops)
    return Tessellation(verts, cells, seeds)
