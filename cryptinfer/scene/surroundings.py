"""The tissue around the modelled patch: its in-plane tension and shear modulus (docs/physics.md §4).

An ``rim = "elastic"`` scene embeds its patch in an unbounded margin of the same tissue
(:class:`cryptinfer.energy.rim.ElasticRim`). The margin's in-plane tension is
:func:`cryptinfer.scene.profiles.margin_tension`; its 2D shear modulus is measured here, once
per margin: a uniform hexagonal patch (4 rings, refinement 1) with the margin's tensions, cell
size and volume stiffness is relaxed with its rim clamped, then under a pure shear of its rim
(``x -> (1 + e) x``, ``y -> (1 - e) y``, ``e = 0.01``); the energy rises by ``2 mu e^2``
per unit basal area. The modulus does not depend on the patch size or the refinement to
about 2% (4 and 6 rings, refinements 1 and 2).
"""
from __future__ import annotations

import functools
import logging

import torch

from .config import Scene
from .profiles import margin_tension

__all__ = ["margin_shear_modulus"]

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=32)
def _shear_modulus(w: float, h: float, ga: float, gb: float, gl: float, kappa: float, strain: float) -> float:
    from ..mesh import hex_monolayer
    from ..model import VertexModel
    from ..patterns import radial_pattern
    from ..solver import RelaxOptions, relax
    from ..traction import basal_triangles, lumped_areas

    mono = hex_monolayer(4, width=w, height=h, n=1)
    model = VertexModel(mono)
    params = model.params(radial_pattern(mono, ga, gb, gl), kappa=kappa / w**4)
    dofs = model.rigid_substrate_dofs(rim="clamped")
    opts = RelaxOptions(gtol=1e-9, xtol=1e-9, gamma_ref=max(ga, gb, gl), width=w)
    r0 = relax(model, params, dofs, x0=model.x0(), options=opts)
    x1 = r0.x.clone()
    x1[:, 0] *= 1.0 + strain
    x1[:, 1] *= 1.0 - strain
    r1 = relax(model, params, dofs, x0=x1, options=opts)
    if not (r0.success and r1.success):
        raise RuntimeError(f"the margin's shear modulus could not be measured: {r0.message}; {r1.message}")
    with torch.no_grad():
        dE = float(model.energy(r1.x, params)) - float(model.energy(r0.x, params))
    area = float(lumped_areas(model.x0(), basal_triangles(mono)).sum())
    return dE / (2.0 * strain**2 * area)


def margin_shear_modulus(scene: Scene, profile=None, strain: float = 0.01, tensions=None) -> float:
    """2D shear modulus of the scene's margin, in units of gamma_max (multiply for nN/um).

    ``tensions``: the margin's ``(apical, basal, lateral)`` in gamma_max; default its
    far-field ones (:func:`~cryptinfer.scene.margin_tension`)."""
    if tensions is None:
        mt = margin_tension(scene, profile)
        tensions = (mt["apical"], mt["basal"], mt["lateral"])
    t = scene.tissue
    ga, gb, gl = (round(float(v), 12) for v in tensions)
    mu = _shear_modulus(float(t.cell_width_um), float(t.cell_height_um), ga, gb, gl,
                        float(scene.effects.kappa), float(strain))
    log.info("margin shear modulus %.4g gamma_max (hexagonal patch of 4 rings, pure shear %g)", mu, strain)
    return mu
