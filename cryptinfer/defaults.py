"""The default relaxation cases of the main job (until crypt scenes land).

Each case is a shape with a known answer, so the summary says how far from it we are:

* ``sphere``: a free cell with uniform tension relaxes from a prism to a sphere
  (Laplace's law ``kappa (V0 - V) = 2 gamma / R``);
* ``cap``: a cell on a rigid plane with basal tension ``gamma_b = gamma / 2`` relaxes to a
  spherical cap with Young's contact angle ``arccos(-gamma_b / gamma) = 120 deg``;
* ``monolayer``: a hexagonal monolayer on a rigid plane (fixed rim, sliding basal nodes)
  with a smooth apical-tension peak (3x baseline), at refinement ``n // 2``; reports
  volume errors and mesh quality.

Dimensionless units: cell width 1, baseline tension 1.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import torch

from .mesh import BASAL, hex_monolayer, single_cell
from .model import VertexModel
from .patterns import radial_pattern
from .solver import RelaxOptions, relax

__all__ = ["run_default_cases"]

log = logging.getLogger(__name__)
KAPPA = 1e4


def _summary(r):
    return {"success": bool(r.success), "message": r.message, "outer_steps": int(r.n_outer), "newton_steps": int(r.nit),
            "hvps": int(r.nhvp), "wall_time_s": r.wall_time, "max_volume_error": float(r.volume_rel_error.max()),
            "energy": r.breakdown, "mesh_quality": r.quality, "options": r.options}


def run_default_cases(n: int = 4, rings: int = 2, dtype=torch.float64, device=None, out_dir=None) -> dict:
    """Relax the three default cases at refinement ``n``; returns a JSON-able summary.

    If ``out_dir`` is given, writes ``<case>.vtu`` there.
    """
    from .io import write_vtu

    results = {}
    # 1. sphere
    m = single_cell(n=n)
    vm = VertexModel(m, dtype=dtype, device=device)
    p = vm.params(vm.uniform_gamma(1.0), kappa=KAPPA)
    log.info("case sphere: %s", m.summary())
    r = relax(vm, p, vm.free_dofs())
    V = float(r.volumes[0])
    R = (3 * V / (4 * math.pi)) ** (1 / 3)
    s = _summary(r)
    s["laplace_rel_error"] = abs(KAPPA * (float(p["V0"][0]) - V) * R / 2.0 - 1.0)
    results["sphere"] = s
    if out_dir is not None:
        write_vtu(out_dir / "sphere.vtu", m, r.x, p["gamma"])
    # 2. spherical cap
    g = vm.uniform_gamma(1.0)
    g[torch.as_tensor(m.face_kind == BASAL), 0] = 0.5
    log.info("case cap (gamma_b / gamma = 0.5)")
    p = vm.params(g, kappa=KAPPA)
    r = relax(vm, p, vm.rigid_substrate_dofs(fix_boundary=False))
    x = r.x.detach().cpu().numpy()
    rim = m.basal & m.boundary
    a = np.linalg.norm(x[rim, :2] - x[rim, :2].mean(0), axis=1).mean()
    s = _summary(r)
    s["contact_angle_deg"] = 2 * math.degrees(math.atan(x[:, 2].max() / a))
    s["young_angle_deg"] = math.degrees(math.acos(-0.5))
    results["cap"] = s
    if out_dir is not None:
        write_vtu(out_dir / "cap.vtu", m, r.x, p["gamma"])
    # 3. monolayer
    m = hex_monolayer(rings, n=max(1, n // 2))
    vm = VertexModel(m, dtype=dtype, device=device)
    g = radial_pattern(m, apical=lambda rr: 1.0 + 2.0 * np.exp(-rr**2 / 8.0), basal=1.0, lateral=0.5, dtype=dtype, device=device)
    p = vm.params(g, kappa=KAPPA)
    log.info("case monolayer: %s", m.summary())
    r = relax(vm, p, vm.rigid_substrate_dofs(), options=RelaxOptions(max_outer=60))
    results["monolayer"] = _summary(r)
    if out_dir is not None:
        write_vtu(out_dir / "monolayer.vtu", m, r.x, p["gamma"])
    return results
