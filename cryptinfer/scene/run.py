"""Run a scene and write its results: :func:`run_scene`, the main job.

The in-memory part is the typed pipeline of :mod:`.pipeline` (each step only if the scene
asks for it): build the monolayer (um), the tension pattern (``gamma_max`` in mN/m = nN/um)
and the model with only the terms its effects call for (a rigid substrate builds no
substrate mesh, only constraints; a ``neo-hookean`` substrate builds the gel block and its
energy term, :class:`cryptinfer.gel.TissueOnGel`); relax (:func:`cryptinfer.solver.relax`,
progress logged per outer step; on a gel, first on the rigid substrate, then tissue and gel
jointly); observe the normal tractions at the basal nodes (reaction / lumped area, kPa,
positive when the tissue pushes into the substrate), Gaussian filtered (rim nodes held by
the rim carry no weight), their radial profile and the force balance; on a gel the traction
vector on the gel surface split into normal and radial parts, the indentation and the gel's
force balance (:mod:`cryptinfer.gel.interface`). This module writes one HDF5 archive, and
viewer files (VTU, PNG) if asked.

All files are written into a temporary directory beside ``out_dir`` and moved into place
only when everything succeeded: a failed run leaves nothing half-written.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..archive import write_archive
from ..io import versions, write_gel_vtu, write_vtu
from .config import Scene
from .pipeline import MAX_MEMORY_GB, build_monolayer_from_scene, estimate_size, simulate

__all__ = ["build_monolayer_from_scene", "run_scene", "simulate", "estimate_size", "MAX_MEMORY_GB", "OUTPUT_FILES",
           "UNITS", "SIGNS"]   # the pipeline's names are re-exported: scripts import them from here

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


def _summary(sim, wall):
    res, tr, prof, bal = sim.result, sim.traction, sim.profile, sim.balance
    t = tr["traction_filtered"]
    out = {
        "success": bool(res.success), "message": res.message, "wall_time_s": wall,
        "equilibrium_converged": bool(res.success),
        "cells": sim.mono.n_cells, "triangles": sim.mono.n_tri, "nodes": sim.mono.n_nodes,
        "outer_steps": int(res.n_outer), "newton_steps": int(res.nit), "hvps": int(res.nhvp),
        "peak_push_kPa": float(t.max()), "peak_pull_kPa": float(t.min()),
        "max_volume_error": float(res.volume_rel_error.max()),
        "force_balance_relative_residual": float(bal["relative"]),
        "neumann_margin": float(sim.neumann["min_margin"]),
        "min_face_area_ratio": float(res.quality.get("min_face_area_ratio", 1.0)),
        "collapse_mechanism": str(res.quality.get("collapse_mechanism", "")),
        "margin_tension": float(sim.margin_tension["tension"]),
        "energy_terms": list(res.breakdown),
        "profile_max_sector_spread_kPa": float(np.nanmax(np.asarray(prof["sector_spread"]))),
    }
    if sim.interface is not None:
        itf, gel = sim.interface, sim.coupled.gel
        uz = itf["indentation"]
        out.update({"substrate": "neo-hookean", "gel_tetrahedra": gel.n_tets, "gel_nodes": int(len(gel.gel_nodes)),
                    "gel_top_layer_um": float(gel.depths[1]), "gel_grading": gel.grading,
                    "indentation_depth_um": float(-uz.min()), "max_uplift_um": float(uz.max()),
                    "peak_radial_traction_kPa": float(itf["radial_traction_filtered"].abs().max()),
                    "gel_min_J": float(res.quality["gel_min_J"]),
                    "coupling_residual": float(sim.balance["coupling_residual"]),
                    "rigid_start_outer_steps": int(sim.rigid_start.n_outer) if sim.rigid_start else 0})
    return out


def _cut_tree(cut) -> dict | None:
    """The ``/cut`` group: the apical nodes before the step and their recoil (um), the cut
    triangles, the region and the step's viscosity and residual."""
    if cut is None:
        return None
    reg = cut.region
    tree = {"points": cut.points, "recoil": cut.recoil, "apical_nodes": np.asarray(cut.apical),
            "cut_triangles": np.nonzero(cut.cut)[0], "viscosity_gamma_max": cut.viscosity,
            "residual": cut.residual, "note": cut.note, "step_message": cut.message,
            "region": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(reg).items()}}
    if cut.profile is not None:
        tree["perpendicular_profile"] = cut.profile
    if cut.relaxed is not None:
        rx = cut.relaxed
        tree["relaxed"] = {"success": rx.success, "message": rx.message, "n_outer": rx.n_outer,
                           "positions": rx.x, "displacement": rx.displacement,
                           "collapsed_cells": np.asarray(rx.collapsed_cells, np.int64)}
    return tree


def _write(sim, out: Path, summary: dict) -> list[Path]:
    scene, mono, res, tr, prof, bal = sim.scene, sim.mono, sim.result, sim.traction, sim.profile, sim.balance
    topo = {"tri": mono.tri, "tri_face": mono.tri_face, "face_kind": mono.face_kind, "face_cells": mono.face_cells,
            "face_sign": mono.face_sign, "basal": mono.basal, "apical": mono.apical, "boundary": mono.boundary}
    solver = {k: v for k, v in res.items() if k in ("success", "message", "n_outer", "nit", "nhvp", "ncg", "nfev",
                                                    "ngev", "grad_max", "grad_max_full", "step_max", "traction_residual", "gtol_abs",
                                                    "xtol_abs", "wall_time", "options", "history", "quality",
                                                    "nprecond", "levels")}
    solver["force_balance"] = {k: np.asarray(v.detach().cpu() if hasattr(v, "detach") else v).tolist() for k, v in bal.items()}
    traction = {"nodes": tr["nodes"], "points": tr["points"], "force_z": tr["force_z"], "area": tr["area"],
                "weight": tr["weight"], "traction": tr["traction"], "traction_filtered": tr["traction_filtered"]}
    pkeys = ("r_centres", "r_edges", "mean", "std", "count", "sector_means")
    profile = {k: prof[k] for k in pkeys}
    x_t = res.x[: mono.n_nodes]
    gel_tree = None
    if sim.interface is not None:
        gel, itf = sim.coupled.gel, sim.interface
        gel_tree = {
            "mesh": {"reference_positions": np.asarray(gel.X), "final_positions": res.x, "tets": np.asarray(gel.tets),
                     "tet_layer": np.asarray(gel.tet_layer), "top_nodes": np.asarray(gel.top_nodes),
                     "depths": np.asarray(gel.depths)},
            "interface": {k: v for k, v in itf.items()},
            "profiles": {"normal_traction": profile,
                         "radial_traction": {k: sim.radial_profile[k] for k in pkeys},
                         "indentation": {k: sim.indentation_profile[k] for k in pkeys}},
            "balance": {k: v for k, v in bal.items()},
            "moduli": {"E_kPa": float(scene.substrate.E_kPa), "nu": float(scene.substrate.nu),
                       "lam_kPa": float(sim.gel_params["gel_lam"]), "mu_kPa": float(sim.gel_params["gel_mu"])},
        }
    units = dict(UNITS)
    units["/extra/gamma"] = "mN/m"   # (F, 2) tension of each face for each owner cell
    if sim.cut is not None:
        units.update({"/cut/points": "um", "/cut/recoil": "um", "/cut/apical_nodes": "1", "/cut/cut_triangles": "1",
                      "/cut/viscosity_gamma_max": "gamma_max", "/cut/residual": "1",
                      "/cut/perpendicular_profile/distance_um": "um", "/cut/perpendicular_profile/perpendicular_um": "um",
                      "/cut/perpendicular_profile/count": "1", "/cut/relaxed/positions": "um",
                      "/cut/relaxed/displacement": "um", "/cut/relaxed/collapsed_cells": "1"})
    if gel_tree is not None:
        units.update({"/gel/profiles/indentation/mean": "um", "/gel/profiles/indentation/std": "um",
                      "/gel/profiles/indentation/sector_means": "um"})
        units.update({f"/gel/balance/{k}": "nN" for k in ("interface", "supports", "residual", "scale")})
        units.update({"/gel/balance/relative": "1", "/gel/balance/coupling_residual": "1"})
    files = [write_archive(out / "crypt.h5", config=scene.to_dict(), versions=versions(), units=units, signs=SIGNS,
                           reference_positions=mono.X, final_positions=x_t, topology=topo,
                           cell_volumes=res.volumes, volume_rel_error=res.volume_rel_error,
                           energy_breakdown=res.breakdown, solver_report=solver, traction=traction, profile=profile,
                           extra={"gamma": sim.gamma, "summary": {k: v for k, v in summary.items() if k != "energy_terms"}},
                           gel=gel_tree, cut=_cut_tree(sim.cut),
                           outcome=(summary["success"], summary["message"]))]
    if scene.output.vtu:
        tn = np.zeros(mono.n_nodes)
        tn[np.asarray(tr["nodes"].cpu())] = np.asarray(tr["traction_filtered"].detach().cpu())
        pdata = {"normal_traction_kPa": tn}
        if sim.cut is not None:
            rc = np.zeros((mono.n_nodes, 3))
            rc[sim.cut.apical] = sim.cut.recoil.cpu().numpy()
            pdata["recoil_um"] = rc
        files.append(write_vtu(out / "crypt.vtu", mono, x_t, sim.gamma, point_data=pdata))
        if gel_tree is not None:
            files.append(write_gel_vtu(out / "gel.vtu", gel, res.x))
    if scene.output.png:
        from ..plots import have_matplotlib, plot_crypt
        if have_matplotlib():
            status = None if res.success else f"FAILED, not an equilibrium: {res.message}"
            files.append(plot_crypt(out / "crypt.png", mono, x_t, profile, status=status,
                                    title=f"normal traction (kPa), gamma_max = "
                                          f"{scene.tension.gamma_max_mN_per_m:g} mN/m"))
            if gel_tree is not None:
                from ..plots import plot_gel_profiles
                files.append(plot_gel_profiles(out / "gel_profiles.png", profile, gel_tree["profiles"]["radial_traction"],
                                               gel_tree["profiles"]["indentation"], status=status,
                                               title=f"crypt on a gel, E = {scene.substrate.E_kPa:g} kPa, "
                                                     f"nu = {scene.substrate.nu:g}"))
            if sim.cut is not None:
                from ..plots import plot_cut
                files.append(plot_cut(out / "cut.png", sim.cut, sim.cut.profile,
                                      status=None if summary["success"] else f"FAILED: {summary['message']}"))
        else:
            log.warning("matplotlib is not installed: no PNG (pip install cryptinfer[plot])")
    return files


#: every file :func:`run_scene` may write; those a run does not write are removed from its
#: directory, so that no result of an earlier run sits beside this one's
OUTPUT_FILES = ("crypt.h5", "crypt.vtu", "crypt.png", "gel.vtu", "gel_profiles.png", "cut.png")


def run_scene(scene: Scene, out_dir, device=None, profile=None, rigid_start=None, allow_large: bool = False,
              from_archive=None) -> dict:
    """Simulate ``scene`` and write ``crypt.h5`` (+ ``crypt.vtu``, ``crypt.png``) into ``out_dir``.

    ``profile``: an already-read tension profile (the CLI validates it first; default: read it).
    ``rigid_start``: see :func:`simulate`. ``from_archive``: a ``crypt.h5`` of this scene whose
    equilibrium is read back instead of relaxed (rigid substrate; e.g. to cut it).
    ``out_dir`` is checked before the run (it must be, or be creatable as, a writable
    directory); files of :data:`OUTPUT_FILES` that this run does not write are removed from
    it. A run that did not converge still writes its files, marked as failed (the archive's
    root attributes ``success`` and ``status``, the figure's title, the summary).
    Returns the summary dict (also stored in the archive under ``/extra/summary``).
    """
    from ..io import check_output_dir
    from .config import SceneError
    out_dir = Path(out_dir)
    try:
        check_output_dir(out_dir)
    except ValueError as exc:
        raise SceneError(str(exc)) from None
    log.info("resolved scene:\n%s", json.dumps(scene.to_dict(), indent=2))
    t0 = time.perf_counter()

    def progress(info):
        log.info("outer %3d: W = %.8g nN um, residual traction %.3e kPa (max|grad W| = %.3e nN), step = %.3e um",
                 info["outer"], info["energy"], info["traction_residual"], info["grad_max"], info["step_max"])

    if from_archive is None:
        sim = simulate(scene, device=device, callback=progress, profile=profile, rigid_start=rigid_start,
                       allow_large=allow_large)
    else:
        from ..archive import read_archive
        from .pipeline import build, from_positions, observe
        try:
            arch = read_archive(from_archive)
        except (OSError, ValueError, KeyError) as exc:
            raise SceneError(f"{from_archive}: cannot read the archive: {exc}") from None
        built = build(scene, device=device, profile=profile, allow_large=allow_large)
        try:
            sim = observe(from_positions(built, arch["final_positions"], source=str(from_archive),
                                         config=arch["config"]))
        except ValueError as exc:
            raise SceneError(str(exc)) from None
    if scene.cut is not None:
        from ..cuts import cut_simulation, recoil_profile
        if sim.result.success:
            cut = cut_simulation(sim)
            if cut.region.shape == "segment":
                half = 0.5 * max(6.0 * scene.tissue.cell_width_um, cut.region.width_um)
                cut = replace(cut, profile=recoil_profile(cut, cut.region, np.linspace(-half, half, 17)))
            sim = sim.with_cut(cut)
            log.info("cut: %d triangles at residual %g, viscosity %g gamma_max; largest in-plane recoil %.3g um "
                     "(the pattern's shape, not its magnitude)", int(cut.cut.sum()), cut.residual,
                     cut.viscosity, float(cut.recoil[:, :2].abs().max()))
        else:
            log.warning("the equilibrium did not converge: no cut")
    summary = _summary(sim, time.perf_counter() - t0)
    if sim.cut is not None:
        summary["cut_triangles"] = int(sim.cut.cut.sum())
        summary["cut_max_inplane_recoil_um"] = float(sim.cut.recoil[:, :2].abs().max())
        summary["cut_step_ok"] = bool(sim.cut.ok)
        if sim.cut.relaxed is not None:
            summary["cut_relax_success"] = sim.cut.relaxed.success
            summary["cut_relax_message"] = sim.cut.relaxed.message
        # a cut scene succeeds when its cut does: the first step, and the relaxation if asked for
        if not summary["cut_step_ok"]:
            summary.update(success=False, message=f"the cut's first step failed (after: {summary['message']})")
        elif not summary.get("cut_relax_success", True):
            summary.update(success=False, message=f"the relaxation after the cut failed: {summary['cut_relax_message']}")
    elif scene.cut is not None and summary["success"] is False:
        summary["message"] = f"{summary['message']} (no cut)"
    from ..io import staged_output
    with staged_output(out_dir, owned=OUTPUT_FILES) as stage:
        files = _write(sim, stage, summary)
    summary["files"] = [str(out_dir / f.name) for f in files]
    return summary
