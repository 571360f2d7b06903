"""The scene's physical parameters ``theta`` as differentiable inputs of the energy.

``theta`` is a mapping from parameter names to 0-d tensors. :class:`SceneParameters` turns it
into the parameter mapping of the energy ``W`` (tensions per face and owner, the volume
stiffness, the line tension, the gel's Lamé moduli) with torch operations only, so that
``dW/dtheta`` and ``d(grad_x W)/dtheta`` come from autograd. At ``theta`` = the scene's own
values it reproduces :func:`cryptinfer.scene.run.simulate`'s parameters exactly.

Names and units (the ``[tension]`` and ``[substrate]`` fields of a scene, docs/physics.md):

========================  =========  ===================================================
``gamma_max``             mN/m       tension scale; every tension, the volume stiffness
                                     and the line tension are proportional to it
``apical_baseline``,      gamma_max  apical tension far from / at the peak
``apical_peak``
``apical_peak_radius``,   cell       position and Gaussian SD of the apical peak
``apical_width``          widths
``basal_*``               as above   the basal ring (transit-amplifying zone)
``lateral``               gamma_max  lateral tension per owner cell
``E_kPa``                 kPa        the gel's Young's modulus (gel scenes only)
========================  =========  ===================================================

Solver state (the regulariser's reference and modulus, augmented-Lagrangian multipliers) is
not a parameter: the equilibrium does not depend on it.
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import torch

from ..mesh import APICAL, BASAL, BOUNDARY, LATERAL
from ..patterns import _owner_radius
from ..scene import Scene

__all__ = ["PATTERN_PARAMETERS", "PARAMETERS", "UNITS", "SceneParameters"]

PATTERN_PARAMETERS = ("apical_baseline", "apical_peak", "apical_peak_radius", "apical_width", "basal_baseline",
                      "basal_peak", "basal_peak_radius", "basal_width", "lateral")
PARAMETERS = ("gamma_max",) + PATTERN_PARAMETERS + ("E_kPa",)
UNITS = {"gamma_max": "mN/m", "E_kPa": "kPa", **{k: ("cell widths" if k.endswith(("radius", "width")) else "gamma_max")
                                                for k in PATTERN_PARAMETERS}}


class SceneParameters:
    """``theta -> params`` of the scene's energy, differentiable in ``theta``.

    Parameters
    ----------
    scene : the scene (its ``[tension]`` section must be parametric for pattern parameters).
    mono : the scene's monolayer (lengths in um).
    model : the :class:`~cryptinfer.model.VertexModel` (dtype, device, reference volumes).
    coupled : the :class:`~cryptinfer.gel.TissueOnGel` of a gel scene, else None.
    """

    def __init__(self, scene: Scene, mono, model, coupled=None):
        self.scene, self.mono, self.model, self.coupled = scene, mono, model, coupled
        self.dtype, self.device = model.dtype, model.device
        w = scene.tissue.cell_width_um
        r = _owner_radius(mono) / w
        self._owner = torch.as_tensor(mono.face_cells >= 0, device=self.device)
        self._r = torch.as_tensor(np.nan_to_num(r), dtype=self.dtype, device=self.device)
        self._kind = {k: torch.as_tensor(np.isin(mono.face_kind, kinds), device=self.device)
                      for k, kinds in (("apical", (APICAL,)), ("basal", (BASAL,)), ("lateral", (LATERAL, BOUNDARY)))}
        self._V0 = model.volumes(model.x0()).detach()
        t = scene.tension
        self._noise = None
        if t.cell_noise_cv > 0:   # the member's fixed per-cell factors (cryptinfer.scene.profiles.owner_noise)
            from ..scene.profiles import owner_noise
            self._noise = torch.as_tensor(owner_noise(mono, t.cell_noise_cv, t.cell_noise_seed), dtype=self.dtype,
                                          device=self.device)
        self._rim_mu = None
        if "rim" in model.energy.names:
            from ..scene.profiles import rim_margin
            from ..scene.surroundings import margin_shear_modulus
            rm = rim_margin(scene, mono)
            self._rim = rm
            self._rim_mu = margin_shear_modulus(scene, tensions=(rm["apical"], rm["basal"], rm["lateral"]))

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters this scene has (``E_kPa`` only on a gel; the pattern fields only
        with a parametric ``[tension]`` profile)."""
        base = PARAMETERS[:-1] if self.scene.tension.source == "parametric" else ("gamma_max",)
        return base + (("E_kPa",) if self.coupled is not None else ())

    def values(self) -> dict[str, float]:
        """The scene's own value of every parameter in :attr:`names`."""
        t = self.scene.tension
        v = {"gamma_max": t.gamma_max_mN_per_m}
        if t.source == "parametric":
            v.update({k: float(getattr(t, k)) for k in PATTERN_PARAMETERS})
        if self.coupled is not None:
            v["E_kPa"] = self.scene.substrate.E_kPa
        return v

    def theta(self, values: Mapping[str, float] | None = None, requires_grad: bool = False) -> dict[str, torch.Tensor]:
        """``theta`` as 0-d tensors: the scene's values, overridden by ``values``."""
        v = self.values()
        for k, val in (values or {}).items():
            self._check_name(k)
            v[k] = float(val)
        return {k: torch.tensor(val, dtype=self.dtype, device=self.device, requires_grad=requires_grad)
                for k, val in v.items()}

    def _check_name(self, k: str) -> None:
        if k not in self.names:
            raise ValueError(f"unknown parameter {k!r}; this scene has {', '.join(self.names)}")
        if k in PATTERN_PARAMETERS and self.scene.tension.source != "parametric":
            raise ValueError(f"parameter {k!r} needs [tension] source = 'parametric' (this scene reads a measured "
                             f"profile, whose only scale parameter is gamma_max)")

    def _full(self, theta: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        base = self.theta()
        out = {}
        for k, v in base.items():
            if k in theta:
                self._check_name(k)
                out[k] = torch.as_tensor(theta[k], dtype=self.dtype, device=self.device)
            else:
                out[k] = v
        unknown = set(theta) - set(base)
        if unknown:
            raise ValueError(f"unknown parameters {sorted(unknown)}; this scene has {', '.join(self.names)}")
        return out

    def _bump(self, th, kind: str, r):
        """The parametric profile of ``kind`` (apical, basal) at ``r`` (cell widths), from ``th``."""
        s2 = th[f"{kind}_width"] ** 2 + self.scene.tension.broadening ** 2
        base, peak, r0 = th[f"{kind}_baseline"], th[f"{kind}_peak"], th[f"{kind}_peak_radius"]
        return base + (peak - base) * torch.exp(-((r - r0) ** 2) / (2.0 * s2))

    def pattern(self, theta: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(F, 2) tensions in units of gamma_max (the scene's profile, evaluated with ``theta``)."""
        th = self._full(theta)
        if self.scene.tension.source != "parametric":
            from ..scene.profiles import tension_pattern
            return tension_pattern(self.mono, self.scene, dtype=self.dtype, device=self.device)
        g = torch.where(self._kind["apical"][:, None], self._bump(th, "apical", self._r), torch.zeros_like(self._r))
        g = torch.where(self._kind["basal"][:, None], self._bump(th, "basal", self._r), g)
        g = torch.where(self._kind["lateral"][:, None], th["lateral"].expand_as(self._r), g)
        g = torch.where(self._owner, g, torch.zeros_like(g))
        return g if self._noise is None else g * self._noise

    def __call__(self, theta: Mapping[str, torch.Tensor]) -> dict:
        """The energy's parameter mapping at ``theta`` (missing names take the scene's values).

        Returns ``gamma`` (F, 2) nN/um, ``kappa`` (nN/um^5, ``kappa * gamma_max / w^4``),
        ``V0`` (C,) um^3 (the reference volumes), ``line_tension`` (E,) nN if the model has
        it, ``rim_shear_modulus``, ``rim_apical``, ``rim_basal`` and ``rim_lateral`` (nN/um) with an elastic rim, and on a
        gel ``gel_lam``, ``gel_mu`` (kPa); every entry differentiable in ``theta`` (the rim's
        shear modulus only through ``gamma_max``).
        """
        th = self._full(theta)
        sc, w = self.scene, self.scene.tissue.cell_width_um
        gmax = th["gamma_max"]
        p = {"gamma": self.pattern(th) * gmax, "kappa": sc.effects.kappa * gmax / w**4, "V0": self._V0}
        if self.model.volume_mode == "augmented":
            raise ValueError("implicit differentiation needs effects.volume = 'penalty' (an augmented-Lagrangian "
                             "equilibrium is a constrained one whose multipliers are solver state)")
        if "line_tension" in self.model.energy.names:
            p["line_tension"] = (sc.effects.line_tension_value * w * gmax).expand(len(self.mono.edges))
        if self._rim_mu is not None:
            # the surroundings: their shear modulus measured once at the scene's tensions (a
            # boundary condition, held fixed), their tensions the profile's at the rim
            # (cryptinfer.scene.profiles.rim_margin; docs/physics.md §4)
            p["rim_shear_modulus"] = self._rim_mu * gmax
            if sc.tension.source == "parametric":
                R = torch.as_tensor(self._rim["radius"], dtype=self.dtype, device=self.device)
                margin = (self._bump(th, "apical", R), self._bump(th, "basal", R), th["lateral"])
            else:
                margin = tuple(torch.as_tensor(self._rim[k], dtype=self.dtype, device=self.device)
                               for k in ("apical", "basal", "lateral"))
            for k, v in zip(("rim_apical", "rim_basal", "rim_lateral"), margin):
                p[k] = v * gmax
        if self.coupled is not None:
            E, nu = th["E_kPa"], sc.substrate.nu
            if not math.isfinite(float(E.detach())) or float(E.detach()) <= 0:
                raise ValueError(f"E_kPa must be positive, got {float(E.detach())!r}")
            p["gel_lam"] = E * nu / ((1 + nu) * (1 - 2 * nu))
            p["gel_mu"] = E / (2 * (1 + nu))
        return p
