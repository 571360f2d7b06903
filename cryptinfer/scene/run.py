"""Run a scene: build what it calls for, relax it, measure tractions, write the results.

Pipeline (each step only if the scene asks for it):

1. mesh: hexagonal or Voronoi monolayer, lengths in micrometres;
2. tensions: the scene's profile times ``gamma_max`` (mN/m = nN/um);
3. model: surface tension + volume (penalty or augmented Lagrangian) + line tension if on;
   a rigid substrate builds no substrate mesh, only constraints (basal z = 0 sliding, outer
   lateral boundary fixed); a ``neo-hookean`` substrate builds the gel block under the
   basal faces and its energy term (:class:`cryptinfer.gel.TissueOnGel`);
4. relax (:func:`cryptinfer.solver.relax`), progress logged per outer step; on a gel, first
   on the rigid substrate (``start = "rigid"``), then tissue and gel jointly;
5. normal tractions at the basal nodes (reaction / lumped area, kPa, positive when the
   tissue pushes into the substrate), Gaussian filtered (clamped rim nodes carry no
   weight), radial profile around the axis, force balance between basal and boundary
   reactions; on a gel, the traction vector on the gel surface split into normal and
   radial parts, the indentation, and the gel's force balance
   (:mod:`cryptinfer.gel.interface`);
6. one HDF5 archive, and viewer files (VTU, PNG) if asked.

All files are written into a temporary directory beside ``out_dir`` and moved into place
only when everything succeeded: a failed run leaves nothing half-written.
"""
from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..archive import write_archive
from ..io import write_gel_vtu, write_vtu
from ..mesh import hex_monolayer, voronoi_monolayer
from ..model import VertexModel
from ..solver import RelaxOptions, relax, relax_coarse_to_fine
from ..gel import TissueOnGel
from ..gel.interface import gel_force_balance, interface_tractions
from ..traction import force_balance, normal_traction, radial_profile
from .config import Scene
from .profiles import margin_tension, neumann_margin, pattern_clearance, tension_pattern

__all__ = ["build_monolayer_from_scene", "run_scene", "UNITS", "SIGNS"]

log = logging.getLogger(__name__)

UNITS = {"length": "um", "force": "nN", "traction": "kPa", "tension": "mN/m", "energy": "nN um", "volume": "um^3"}
SIGNS = {
    "normal_traction": "positive when the tissue pushes into the substrate (-z); traction = -f_z / A, "
                       "f_z = -dW/dz_i the tissue's force on the substrate at basal node i, A its lumped area",
    "z": "the substrate is the plane z = 0, the tissue lies at z >= 0 (apical side up)",
    "tension": "positive tensions contract surfaces",
    "gel": "deformable substrate: /traction holds the normal traction on the gel surface (positive when the tissue "
           "pushes into the gel, t_n = -f.n/A, n the deformed surface normal out of the gel); /gel/interface "
           "radial_traction is the tangential traction's component along e_r (positive when the tissue pulls the gel "
           "surface away from the axis); indentation = u_z of the interface nodes (negative = pushed down)",
}


def build_monolayer_from_scene(scene: Scene):
    """The scene's monolayer, lengths in micrometres."""
    t = scene.tissue
    if t.tessellation == "voronoi":
        return voronoi_monolayer(t.rings, width=t.cell_width_um, height=t.cell_height_um, n=t.refinement,
                                 jitter=t.voronoi_jitter, seed=t.seed)
    return hex_monolayer(t.rings, width=t.cell_width_um, height=t.cell_height_um, n=t.refinement)


def _versions():
    import h5py
    import scipy
    return {"cryptinfer": __version__, "python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "h5py": h5py.__version__,
            "platform": platform.platform()}


def simulate(scene: Scene, device=None, callback=None, profile=None, rigid_start=None) -> dict:
    """Build and relax the scene; returns the in-memory result (no files written).

    ``profile``: the scene's tension profile if already read (:func:`scene_profile`);
    default: read it from the scene. ``rigid_start``: for a gel scene with
    ``start = "rigid"``, an already converged rigid-substrate result of the same tissue and
    tensions (the ``result`` of :func:`simulate` on the scene with a rigid substrate),
    used instead of relaxing it again.
    """
    dtype = {"float64": torch.float64, "float32": torch.float32}[scene.solver.dtype]
    if dtype == torch.float32 and scene.solver.gtol < 1e-5:
        log.warning("float32 with gtol = %g: the gradient's round-off floor is about 1e-5 of the force scale, "
                    "expect a stall; use gtol = xtol = 1e-4 and effects.volume = 'augmented'", scene.solver.gtol)
    w, gmax = scene.tissue.cell_width_um, scene.tension.gamma_max_mN_per_m
    mono = build_monolayer_from_scene(scene)
    log.info("%s", mono.summary())
    gamma = tension_pattern(mono, scene, profile=profile, dtype=dtype, device=device) * gmax
    margin = neumann_margin(mono, gamma / gmax)
    if margin["min_margin"] < 0:
        log.warning("the tension pattern violates the Neumann triangle inequality at %s junction of cells %s "
                    "(margin %.3g gamma_max): no regular equilibrium exists there, expect a collapse report",
                    margin["kind"], margin["cells"], margin["min_margin"])
    mt = margin_tension(scene, profile)
    log.info("margin (far-field) in-plane tension dE/dA = %.3g gamma_max (0 = stress-free at cell height %.3g um; "
             "this scene: %.3g um)", mt["tension"], mt["stress_free_height_um"], scene.tissue.cell_height_um)
    if abs(mt["tension"]) > 0.1 * (mt["apical"] + mt["basal"]) and scene.substrate.rim != "elastic":
        log.warning("the margin is %s in its reference shape (dE/dA = %.3g gamma_max): the held rim %s it, and the "
                    "crypt's tractions then depend on the patch size (docs/robustness.md); a stress-free margin needs "
                    "cell_height_um = %.3g or lateral = %.3g, or use rim = 'elastic'", "compressed" if mt["tension"] < 0 else "stretched",
                    mt["tension"], "holds" if mt["tension"] < 0 else "pulls", mt["stress_free_height_um"],
                    (mt["apical"] + mt["basal"]) * scene.tissue.cell_width_um / (2 * scene.tissue.cell_height_um))
    clear = pattern_clearance(scene, mono)
    if not clear["ok"]:
        log.warning("the %s (radius %.3g cell widths) lies within one cell row of the rim (outermost cell centres at "
                    "%.3g cell widths): the outermost cells %s may lose a junction against the rim, a T1 the fixed "
                    "topology cannot make (docs/robustness.md); use more rings", clear["feature"], clear["reach"],
                    clear["patch"], clear["rim_cells"])
    eff, sub = scene.effects, scene.substrate
    elastic = sub.rim == "elastic"
    model = VertexModel(mono, line_tension=eff.line_tension, volume=eff.volume, elastic_rim=elastic, device=device,
                        dtype=dtype)
    kappa = eff.kappa * gmax / w**4
    rim_kw = {}
    if elastic:
        from .surroundings import margin_shear_modulus
        mu = margin_shear_modulus(scene, profile)
        if not mu > 0:
            from .config import SceneError
            raise SceneError(f"{scene.source}: [substrate] rim = 'elastic': the margin's shear modulus is {mu:.3g} "
                             f"gamma_max (the uniform margin is unstable under shear, dE/dA = {mt['tension']:.3g}): "
                             f"no elastic surroundings hold it; use rim = 'rollers' or a stress-free margin")
        rim_kw = {"rim_shear_modulus": mu * gmax, "rim_tension": mt["tension"] * gmax}
        log.info("elastic rim: the surrounding margin's shear modulus %.4g gamma_max, tension %.3g gamma_max",
                 mu, mt["tension"])
    params = model.params(gamma, kappa=kappa, line_tension=eff.line_tension_value * gmax * w if eff.line_tension else None,
                          **rim_kw)
    opts = RelaxOptions(gtol=scene.solver.gtol, xtol=scene.solver.xtol, max_outer=scene.solver.max_outer,
                        gamma_ref=gmax, width=w)
    base = {"scene": scene, "mono": mono, "model": model, "gamma": gamma, "neumann": margin, "kappa_phys": kappa,
            "margin_tension": mt}
    if sub.kind == "neo-hookean":
        return _simulate_gel(base, params, opts, callback, rigid_start)
    res = _relax_rigid(model, params, opts, scene.solver.continuation, callback, rim=sub.rim)
    xx = res.x.detach().clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(model.energy(xx, res.params), xx)
    fw = scene.output.traction_filter_width_um or w
    tr = normal_traction(grad, res.x, mono, filter_width=fw, on_support=mono.boundary)
    r_max = float(np.linalg.norm(mono.cell_centres, axis=1).max())
    prof = radial_profile(tr["points"], tr["traction_filtered"], tr["weight"], centre=(0.0, 0.0),
                          bins=scene.output.profile_bins, r_max=r_max, sectors=scene.output.sectors)
    bal = force_balance(grad, mono, mono.boundary)
    return dict(base, result=res, grad=grad, traction=tr, profile=prof, balance=bal)


def _relax_rigid(model, params, opts: RelaxOptions, levels: int, callback, rim: str = "clamped"):
    """The tissue on the rigid substrate (basal z = 0, sliding; outer rim held by ``rim``):
    a direct relax, or continuation over ``levels`` coarser refinements."""
    if levels:
        return relax_coarse_to_fine(model, params, "rigid", opts, levels=levels, callback=callback, rim=rim)
    return relax(model, params, model.rigid_substrate_dofs(rim=rim), options=opts, callback=callback)


def _simulate_gel(base: dict, params: dict, opts: RelaxOptions, callback, rigid=None) -> dict:
    """The tissue on the neo-Hookean gel (docs/physics.md §5): optional rigid start, joint relax,
    interface tractions, indentation, the gel's force balance."""
    scene, mono, model = base["scene"], base["mono"], base["model"]
    sub, w = scene.substrate, scene.tissue.cell_width_um
    x_start = None
    if sub.start != "rigid":
        rigid = None
    elif rigid is not None:
        if tuple(rigid.x.shape) != (mono.n_nodes, 3):
            raise ValueError(f"rigid_start has {tuple(rigid.x.shape)} positions, the scene's tissue has "
                             f"({mono.n_nodes}, 3): it is not a result of this scene's tissue")
        log.info("start: the given rigid-substrate equilibrium")
    else:
        log.info("start: relaxing on the rigid substrate")
        rigid = _relax_rigid(model, params, opts, scene.solver.continuation, callback, rim=sub.rim)
    if rigid is not None:
        if rigid.success:
            x_start, params = rigid.x, rigid.params  # (with converged volume multipliers, if any)
        else:
            log.warning("the rigid-substrate start did not converge (%s): the gel starts under the flat monolayer",
                        rigid.message)
    coupled = TissueOnGel(model, thickness=sub.thickness_um, layers=sub.layers, grading=sub.grading,
                          sides=sub.sides, volumetric=sub.volumetric, x_start=x_start)
    log.info("%s", coupled.gel.summary())
    gparams = coupled.params(params, sub.E_kPa, sub.nu)
    x0 = coupled.x0()
    log.info("relaxing the tissue on the gel (E = %g kPa, nu = %g)", sub.E_kPa, sub.nu)
    jdofs = coupled.dofs()
    res = relax(coupled, gparams, jdofs, x0=x0, options=opts, callback=callback)
    xx = res.x.detach().clone().requires_grad_(True)
    (grad_t,) = torch.autograd.grad(model.energy(xx, res.params), xx)
    (grad_g,) = torch.autograd.grad(coupled.gel_term.energy(xx, gparams), xx)
    fw = scene.output.traction_filter_width_um or w
    on_support = np.zeros(coupled.n_nodes, bool)
    on_support[: mono.n_nodes] = mono.boundary
    itf = interface_tractions(grad_g, res.x, coupled.gel, filter_width=fw, on_support=on_support)
    r_max = float(np.linalg.norm(mono.cell_centres, axis=1).max())
    bins, sectors = scene.output.profile_bins, scene.output.sectors

    def prof_of(key):
        return radial_profile(itf["points"], itf[key], itf["weight"], centre=(0.0, 0.0), bins=bins, r_max=r_max,
                              sectors=sectors)

    tr = {"nodes": itf["nodes"], "points": itf["points"], "force_z": itf["force"][:, 2], "area": itf["area"],
          "weight": itf["weight"], "traction": itf["normal_traction"], "traction_filtered": itf["normal_traction_filtered"]}
    bal = gel_force_balance(grad_g, coupled.gel, jdofs, grad_t=grad_t)
    return dict(base, result=res, grad=grad_t, traction=tr, profile=prof_of("normal_traction_filtered"),
                balance=bal, coupled=coupled, gel_params=gparams, interface=itf, rigid_start=rigid,
                radial_profile=prof_of("radial_traction_filtered"), indentation_profile=prof_of("indentation"))


def _summary(sim, wall):
    res, tr, prof, bal = sim["result"], sim["traction"], sim["profile"], sim["balance"]
    t = tr["traction_filtered"]
    out = {
        "success": bool(res.success), "message": res.message, "wall_time_s": wall,
        "cells": sim["mono"].n_cells, "triangles": sim["mono"].n_tri, "nodes": sim["mono"].n_nodes,
        "outer_steps": int(res.n_outer), "newton_steps": int(res.nit), "hvps": int(res.nhvp),
        "peak_push_kPa": float(t.max()), "peak_pull_kPa": float(t.min()),
        "max_volume_error": float(res.volume_rel_error.max()),
        "force_balance_relative_residual": float(bal["relative"]),
        "neumann_margin": float(sim["neumann"]["min_margin"]),
        "margin_tension": float(sim["margin_tension"]["tension"]),
        "energy_terms": list(res.breakdown),
        "profile_max_sector_spread_kPa": float(np.nanmax(np.asarray(prof["sector_spread"]))),
    }
    if "interface" in sim:
        itf, gel = sim["interface"], sim["coupled"].gel
        uz = itf["indentation"]
        out.update({"substrate": "neo-hookean", "gel_tetrahedra": gel.n_tets, "gel_nodes": int(len(gel.gel_nodes)),
                    "indentation_depth_um": float(-uz.min()), "max_uplift_um": float(uz.max()),
                    "peak_radial_traction_kPa": float(itf["radial_traction_filtered"].abs().max()),
                    "gel_min_J": float(res.quality["gel_min_J"]),
                    "coupling_residual": float(sim["balance"]["coupling_residual"]),
                    "rigid_start_outer_steps": int(sim["rigid_start"].n_outer) if sim["rigid_start"] else 0})
    return out


def _write(sim, out: Path, summary: dict) -> list[Path]:
    scene, mono, res, tr, prof, bal = sim["scene"], sim["mono"], sim["result"], sim["traction"], sim["profile"], sim["balance"]
    topo = {"tri": mono.tri, "tri_face": mono.tri_face, "face_kind": mono.face_kind, "face_cells": mono.face_cells,
            "face_sign": mono.face_sign, "basal": mono.basal, "apical": mono.apical, "boundary": mono.boundary}
    solver = {k: v for k, v in res.items() if k in ("success", "message", "n_outer", "nit", "nhvp", "ncg", "nfev",
                                                    "ngev", "grad_max", "grad_max_full", "step_max", "gtol_abs",
                                                    "xtol_abs", "wall_time", "options", "history", "quality",
                                                    "nprecond", "levels")}
    solver["force_balance"] = {k: np.asarray(v.detach().cpu() if hasattr(v, "detach") else v).tolist() for k, v in bal.items()}
    traction = {"nodes": tr["nodes"], "points": tr["points"], "force_z": tr["force_z"], "area": tr["area"],
                "weight": tr["weight"], "traction": tr["traction"], "traction_filtered": tr["traction_filtered"]}
    pkeys = ("r_centres", "r_edges", "mean", "std", "count", "sector_means")
    profile = {k: prof[k] for k in pkeys}
    x_t = res.x[: mono.n_nodes]
    gel_tree = None
    if "interface" in sim:
        gel, itf = sim["coupled"].gel, sim["interface"]
        gel_tree = {
            "mesh": {"reference_positions": np.asarray(gel.X), "final_positions": res.x, "tets": np.asarray(gel.tets),
                     "tet_layer": np.asarray(gel.tet_layer), "top_nodes": np.asarray(gel.top_nodes),
                     "depths": np.asarray(gel.depths)},
            "interface": {k: v for k, v in itf.items()},
            "profiles": {"normal_traction": profile,
                         "radial_traction": {k: sim["radial_profile"][k] for k in pkeys},
                         "indentation": {k: sim["indentation_profile"][k] for k in pkeys}},
            "balance": {k: v for k, v in bal.items()},
            "moduli": {"E_kPa": float(scene.substrate.E_kPa), "nu": float(scene.substrate.nu),
                       "lam_kPa": float(sim["gel_params"]["gel_lam"]), "mu_kPa": float(sim["gel_params"]["gel_mu"])},
        }
    units = dict(UNITS)
    if gel_tree is not None:
        units.update({"/gel/profiles/indentation/mean": "um", "/gel/profiles/indentation/std": "um",
                      "/gel/profiles/indentation/sector_means": "um"})
        units.update({f"/gel/balance/{k}": "nN" for k in ("interface", "supports", "residual", "scale")})
        units.update({"/gel/balance/relative": "1", "/gel/balance/coupling_residual": "1"})
    files = [write_archive(out / "crypt.h5", config=scene.to_dict(), versions=_versions(), units=units, signs=SIGNS,
                           reference_positions=mono.X, final_positions=x_t, topology=topo,
                           cell_volumes=res.volumes, volume_rel_error=res.volume_rel_error,
                           energy_breakdown=res.breakdown, solver_report=solver, traction=traction, profile=profile,
                           extra={"gamma": sim["gamma"], "summary": {k: v for k, v in summary.items() if k != "energy_terms"}},
                           gel=gel_tree)]
    if scene.output.vtu:
        tn = np.zeros(mono.n_nodes)
        tn[np.asarray(tr["nodes"].cpu())] = np.asarray(tr["traction_filtered"].detach().cpu())
        files.append(write_vtu(out / "crypt.vtu", mono, x_t, sim["gamma"], point_data={"normal_traction_kPa": tn}))
        if gel_tree is not None:
            files.append(write_gel_vtu(out / "gel.vtu", gel, res.x))
    if scene.output.png:
        from ..plots import have_matplotlib, plot_crypt
        if have_matplotlib():
            files.append(plot_crypt(out / "crypt.png", mono, x_t, profile,
                                    title=f"normal traction (kPa), gamma_max = {scene.tension.gamma_max_mN_per_m:g} mN/m"))
            if gel_tree is not None:
                from ..plots import plot_gel_profiles
                files.append(plot_gel_profiles(out / "gel_profiles.png", profile, gel_tree["profiles"]["radial_traction"],
                                               gel_tree["profiles"]["indentation"],
                                               title=f"crypt on a gel, E = {scene.substrate.E_kPa:g} kPa, "
                                                     f"nu = {scene.substrate.nu:g}"))
        else:
            log.warning("matplotlib is not installed: no PNG (pip install cryptinfer[plot])")
    return files


def run_scene(scene: Scene, out_dir, device=None, profile=None, rigid_start=None) -> dict:
    """Simulate ``scene`` and write ``crypt.h5`` (+ ``crypt.vtu``, ``crypt.png``) into ``out_dir``.

    ``profile``: an already-read tension profile (the CLI validates it first; default: read it).
    ``rigid_start``: see :func:`simulate`.
    Returns the summary dict (also stored in the archive under ``/extra/summary``).
    """
    out_dir = Path(out_dir)
    torch.set_num_threads(scene.solver.threads)
    log.info("resolved scene:\n%s", json.dumps(scene.to_dict(), indent=2))
    t0 = time.perf_counter()

    def progress(info):
        log.info("outer %3d: W = %.8g nN um, max|grad W| = %.3e nN, step = %.3e um", info["outer"], info["energy"],
                 info["grad_max"], info["step_max"])

    sim = simulate(scene, device=device, callback=progress, profile=profile, rigid_start=rigid_start)
    summary = _summary(sim, time.perf_counter() - t0)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}-", dir=out_dir.parent))
    try:
        files = _write(sim, tmp, summary)
        out_dir.mkdir(exist_ok=True)
        for f in files:
            os.replace(f, out_dir / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary["files"] = [str(out_dir / f.name) for f in files]
    return summary
