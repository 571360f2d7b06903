"""Coarse-to-fine continuation: relax at refinement ``n / 2**levels``, prolong, continue.

The triangulation at ``2n`` is the exact 4-split of the one at ``n``
(:func:`~cryptinfer.mesh.prolongation`), so a coarse equilibrium prolonged to the fine mesh
is already the right shape up to the coarse discretisation error, and the fine relaxation
starts next to its fixed point: fewer outer steps and Newton steps at the expensive level.
Faces, cells and per-(face, owner) tensions are the same at every refinement, so the
parameters carry over unchanged (the junction-edge line tension does not, and is refused).

Coarse levels are solved to a loose tolerance (``coarse_tol``, relative like ``gtol``) and
the fine level starts with a softer regulariser (``fine_reg_eta``): the start is close, so
large proximal damping would only slow it down. The fine level's stopping rule is the usual
one, so the result is an equilibrium to the same tolerance as a direct :func:`relax`.

What is left to do on the fine level after prolongation is mostly local: the new midpoint
nodes lie on the coarse chords and move out by the sagitta, while the smooth shape is
already right. Unpreconditioned CG resolves such local errors in a few dozen products (element
products on the summed sparse matrix, a mat-vec each), so with a loose fine tolerance
``fine_precond="none"`` spares the fine level its preconditioner build, the first on that
sparsity pattern (ordering, PSD projection, factorisation) and most of what a fine Newton
step costs. With a tight tolerance the smooth error matters again and CG without a
preconditioner needs many times more products, so the default keeps
``options.newton.precond``; the intermediate levels keep it too (their LU removes the smooth
error the finer levels inherit). The sphere and cap tables of ``experiments/bench_relax.py``
measure both against time (docs/solver.md, "Design choices").
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import torch

from ..mesh import build_monolayer, prolongation
from .relax import RelaxOptions, relax
from .slaved import lateral_layout

__all__ = ["relax_coarse_to_fine"]

log = logging.getLogger(__name__)


def relax_coarse_to_fine(model, params: dict, constraint: str = "rigid", options: RelaxOptions = RelaxOptions(),
                         levels: int = 1, coarse_tol: float = 1e-4, fine_reg_eta: float = 0.01,
                         fine_precond: str | None = None, callback=None, rim: str = "clamped"):
    """Relax ``model`` (a :class:`~cryptinfer.model.VertexModel` at refinement ``n``) by
    continuation from ``n / 2**levels``.

    Parameters
    ----------
    model, params : the fine model and its parameters (``model.params(...)``).
    constraint : "rigid" (:meth:`VertexModel.rigid_substrate_dofs`) or "free".
    rim : the rim condition of a "rigid" constraint (:data:`cryptinfer.model.RIMS`); a model with
        the elastic-rim term carries it, with the same parameters, to every level.
    options : :class:`RelaxOptions` of the fine level (coarse levels use them with
        ``gtol = xtol = coarse_tol``; with the traction rule, ``traction_tol`` at least
        ``coarse_tol * gamma_ref / width``, the traction unit of the tensions).
    levels : coarse levels (``n`` must be divisible by ``2**levels``); 0 is a plain relax.
    coarse_tol, fine_reg_eta : see the module docstring.
    fine_precond : the fine level's preconditioner (one of
        :data:`~cryptinfer.solver.precond.PRECOND_KINDS`); None keeps
        ``options.newton.precond`` (see the module docstring). Only Newton-CG has a
        preconditioner: with ``options.method`` a scipy peer it changes nothing.

    Returns the fine level's ``OptimizeResult`` with ``levels`` (a list of per-level summaries:
    refinement, success, outer and Newton steps, HVPs, preconditioner builds, wall time), the
    counts ``nit``, ``nhvp``, ``ncg`` summed over all levels, and ``wall_time`` of the whole
    continuation.
    If a coarse level fails (e.g. a collapse), that level's result is returned with
    ``success=False`` and a message naming the level; its ``x`` is prolonged to the fine
    mesh (so it has the fine model's shape, like every other result), and the coarse
    positions are kept as ``x_coarse``. Collapse reports name cells and faces, which are the
    same at every refinement.
    """
    make = type(model)   # the fine model's class builds the coarse levels (a VertexModel)
    t0 = time.perf_counter()
    if constraint not in ("rigid", "free"):
        raise ValueError(f"constraint must be 'rigid' or 'free', got {constraint!r}")
    if levels < 0 or model.mono.n % (2**levels):
        raise ValueError(f"levels={levels}: refinement n={model.mono.n} must be divisible by 2**levels")
    fine_newton = options.newton if fine_precond is None else replace(options.newton, precond=fine_precond)
    if "line_tension" in params:
        raise ValueError("coarse-to-fine continuation does not carry junction-edge line tensions across refinements")
    mono = model.mono
    chain = [mono]
    for _ in range(levels):
        m = chain[-1]
        chain.append(build_monolayer(m.tessellation, m.height, m.n // 2, m.width))
    chain = chain[::-1]  # coarse to fine
    dofs_of = (lambda vm: vm.rigid_substrate_dofs(rim=rim)) if constraint == "rigid" else (lambda vm: vm.free_dofs())
    x, summary, counts = None, [], dict(nit=0, nhvp=0, ncg=0, nproj_cg=0, nfev=0, ngev=0, nprecond=0)
    mult = params.get("vol_multiplier")  # per cell: the same at every level
    elastic = "rim" in model.energy.names
    rim_kw = ({"rim_shear_modulus": float(params["rim_shear_modulus"]),
               "rim_tensions": tuple(float(params[k]) for k in ("rim_apical", "rim_basal", "rim_lateral"))}
              if elastic else {})
    for i, m in enumerate(chain):
        fine = i == len(chain) - 1
        vm = model if fine else make(m, volume=model.volume_mode, elastic_rim=elastic, device=model.device,
                                            dtype=model.dtype)
        pl = dict(params) if fine else vm.params(params["gamma"], kappa=float(params["kappa"]), V0=params["V0"], **rim_kw)
        if mult is not None:
            pl["vol_multiplier"] = mult.clone()
        if fine:
            opts = replace(options, newton=fine_newton, **({"reg_eta": fine_reg_eta} if i > 0 else {}))
        else:
            opts = replace(options, gtol=coarse_tol, xtol=coarse_tol)
            if options.traction_tol is not None:   # coarse_tol in the traction unit gamma_ref / width
                g_ref = options.gamma_ref or float(params["gamma"].abs().max())
                opts = replace(opts, traction_tol=max(options.traction_tol, coarse_tol * g_ref / (options.width or m.width)))
        log.info("continuation level %d/%d: refinement n = %d (%d triangles), tolerance %.1e%s",
                 i + 1, len(chain), m.n, m.n_tri, opts.gtol if opts.traction_tol is None else opts.traction_tol,
                 "" if opts.traction_tol is None else " kPa")
        res = relax(vm, pl, dofs_of(vm), x0=x, options=opts, callback=callback)
        summary.append({"n": m.n, "success": bool(res.success), "outer": int(res.n_outer), "newton": int(res.nit),
                        "hvp": int(res.nhvp), "nprecond": int(res.nprecond), "wall_time": float(res.wall_time),
                        "message": res.message})
        for c in counts:
            counts[c] += int(res.get(c, 0))
        mult = res.params.get("vol_multiplier", mult)
        if not res.success and not fine:
            break  # a collapsed or failed coarse level: report it, do not prolong garbage
        if not fine:
            P = prolongation(m, chain[i + 1])
            xc = res.x.detach().cpu().numpy().astype(np.float64)
            xf = P @ xc
            if options.parametrisation == "slaved":   # lateral-face interiors where the fine level keeps them
                nxt = model if i + 1 == len(chain) - 1 else make(chain[i + 1], volume=model.volume_mode,
                                                                 elastic_rim=elastic)
                xf = lateral_layout(chain[i + 1], xf, dofs_of(nxt))
            x = torch.as_tensor(xf, dtype=model.dtype, device=model.device)
    res.update(counts)
    res["levels"] = summary
    res["wall_time"] = time.perf_counter() - t0
    if len(summary) < len(chain):
        res["success"] = False
        res["message"] = f"coarse level n={summary[-1]['n']} failed: {summary[-1]['message']}"
        xc = res.x.detach()
        res["x_coarse"] = xc
        xf = xc.cpu().numpy().astype(np.float64)
        for a, b in zip(chain[len(summary) - 1:], chain[len(summary):]):
            xf = prolongation(a, b) @ xf
        res["x"] = torch.as_tensor(xf, dtype=model.dtype, device=model.device)
    return res
