"""``cryptinfer fit DATA... --out DIR``: gamma_max (and optionally more) from normal-traction profiles.

On a rigid substrate ``--fit gamma_max`` is a closed-form linear fit (one relax); on a gel, or
with more parameters (``--fit gamma_max,lateral``), a nonlinear least-squares fit with
gradients of the equilibrium. Exit status: 0 converged fit (a fit whose parameters the data
cannot determine says so in its output and on stderr), 1 the forward model or the optimiser
did not converge (saying why), 2 bad input (scene, data, options, output directory), with
nothing written.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time

from ..clioptions import add_preset_option, apply_cli_overrides
from ..textio import help_text

log = logging.getLogger(__name__)

__all__ = ["add_parser", "run"]



def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("fit", help="fit gamma_max (and other scene parameters) to measured normal-traction profiles",
                              description=help_text(__doc__), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", nargs="+", help="normal-traction files (+ = pushing): radial-profile CSV (r, T_<crypt>"
                                           "[, sd_<crypt>]), h5/npz/mat with arrays r, T[, T_sd], or 2D maps "
                                           "(x y tz text, or arrays x, y, tz)")
    p.add_argument("--scene", default=None, help="scene TOML (default: the built-in default crypt)")
    add_preset_option(p)
    p.add_argument("--out", required=True, help="output directory (fit.json, fit.h5, fit.png)")
    p.add_argument("--fit", default="gamma_max", help="parameters to fit, comma separated: gamma_max, the [tension] "
                                                      "pattern fields (apical_peak, basal_width, lateral, ...), E_kPa "
                                                      "on a gel")
    p.add_argument("--no-per-crypt", action="store_true",
                   help="nonlinear fits: skip the single-crypt fits (no across-crypt spread; one fit instead of P + 1)")
    p.add_argument("--max-evaluations", type=int, default=30, metavar="N",
                   help="nonlinear fits: model evaluations per fit (default 30)")
    p.add_argument("--filter-width", type=float, default=None, metavar="UM",
                   help="Gaussian resolution of the measurement (um; default: the scene's traction filter width)")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N", help="bootstrap resamples over crypts (0: none)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--level", type=float, default=0.95, help="bootstrap interval level")
    p.add_argument("--length-unit", default=None, help="unit of r when the file does not say (um, mm, m, nm)")
    p.add_argument("--traction-unit", default=None, help="unit of T when the file does not say (Pa, kPa, ...)")
    m = p.add_argument_group("2D maps of the normal traction (x y tz): azimuthal averaging")
    m.add_argument("--pixel-size", type=float, default=None, help="x, y are pixels of this size (in --length-unit)")
    m.add_argument("--center", type=float, nargs=2, default=None, metavar=("X", "Y"),
                   help="crypt axis in file coordinates (default: the file's center, else the map's centre)")
    m.add_argument("--bin-width", type=float, default=None, metavar="UM", help="ring width in um (default: grid spacing)")
    m.add_argument("--r-max", type=float, default=None, metavar="UM", help="largest radius in um")
    p.add_argument("--ensemble", type=int, default=None, metavar="N",
                   help="fit with N model crypts whose patterns are drawn as the scene's [ensemble] section says "
                        "(rigid gamma_max fits): the pattern's spread enters the uncertainty")
    p.add_argument("--no-png", action="store_true", help="do not write fit.png")
    p.set_defaults(func=run)
    return p


class _Bad(ValueError):
    pass


def _check_out(out: str) -> None:
    from ..io import check_output_dir
    try:
        check_output_dir(out)
    except ValueError as exc:
        raise _Bad(str(exc)) from None


def _validate(args) -> list[str]:
    from .parameters import PARAMETERS
    names = [s.strip() for s in args.fit.split(",") if s.strip()]
    bad = [n for n in names if n not in PARAMETERS]
    if not names or bad or len(set(names)) != len(names):
        raise _Bad(f"--fit: {', '.join(bad) or '(empty or repeated)'} cannot be fitted; available: "
                   f"{', '.join(PARAMETERS)}")
    if args.max_evaluations < 1:
        raise _Bad(f"--max-evaluations must be >= 1, got {args.max_evaluations}")
    if args.filter_width is not None and not (math.isfinite(args.filter_width) and args.filter_width > 0):
        raise _Bad(f"--filter-width must be a positive number of um, got {args.filter_width}")
    if args.bootstrap < 0:
        raise _Bad(f"--bootstrap must be >= 0, got {args.bootstrap}")
    if not 0 < args.level < 1:
        raise _Bad(f"--level must be in (0, 1), got {args.level}")
    if args.seed < 0:
        raise _Bad(f"--seed must be >= 0, got {args.seed}")
    _check_out(args.out)
    return names


def run(args) -> int:
    """``cryptinfer fit``: 0 on a converged fit, 1 if a relax or the optimiser failed, 2 on bad
    input or an output held by another run (nothing written)."""
    from ..io import OutputBusyError, output_lock
    try:
        _check_out(args.out)
    except _Bad as exc:
        print(f"cryptinfer fit: error: {exc}", file=sys.stderr)
        return 2
    try:
        with output_lock(args.out):
            return _run(args)
    except OutputBusyError as exc:
        print(f"cryptinfer fit: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    """Run ``cryptinfer fit``; returns the exit status."""
    from ..msm.io import MSMInputError
    from ..scene import SceneError, default_scene, load_scene
    from .datasets import read_traction_dataset
    from .output import fit_summary, rigid_arrays, write_fit
    from .rigid import RigidFitError, check_data_against_model, fit_rigid

    t0 = time.perf_counter()
    try:
        names = _validate(args)
        scene = default_scene() if args.scene is None else load_scene(args.scene)
        gel = scene.substrate.kind != "rigid"
        if "E_kPa" in names and not gel:
            raise _Bad(f"{scene.source}: --fit E_kPa needs a gel scene ([substrate] kind = 'neo-hookean')")
        linear = names == ["gamma_max"] and not gel
        if not linear:
            from .forward import require_float64
            require_float64(scene)
            if scene.effects.volume != "penalty":
                raise _Bad(f"{scene.source}: [effects] volume = {scene.effects.volume!r}: a nonlinear fit needs "
                           f"'penalty' (the gradients of the equilibrium are those of an unconstrained minimum)")
            pattern = [n for n in names if n not in ("gamma_max", "E_kPa")]
            if pattern and scene.tension.source != "parametric":
                raise _Bad(f"{scene.source}: --fit {', '.join(pattern)} needs [tension] source = 'parametric'")
        scene = apply_cli_overrides(scene, args)
        for k in ("pixel_size", "bin_width", "r_max"):
            v = getattr(args, k)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise _Bad(f"--{k.replace('_', '-')} must be a positive number, got {v}")
        data = read_traction_dataset(args.data, length_unit=args.length_unit, traction_unit=args.traction_unit,
                                     pixel_size=args.pixel_size, center=args.center, bin_width=args.bin_width,
                                     r_max=args.r_max)
        check_data_against_model(data, scene)
        spec = None
        if args.ensemble is not None:
            from ..ensemble import EnsembleSpec, members
            if not linear:
                raise _Bad("--ensemble: only the rigid gamma_max fit takes an ensemble")
            spec = EnsembleSpec.from_scene(scene, n=args.ensemble)
            if spec.sweep is not None:
                raise _Bad(f"--ensemble: the scene's [ensemble] section sweeps {spec.sweep[0]}; a fit draws "
                           f"patterns of one scene (remove sweep_key)")
            if not spec.sd and spec.cell_cv == 0 and scene.tissue.tessellation != "voronoi":
                raise _Bad(f"--ensemble: the scene {scene.source} declares no perturbation; give it an [ensemble] "
                           f"section (sd, cell_cv) or a Voronoi tessellation")
            if spec.n < 2:
                raise _Bad(f"--ensemble needs at least 2 members, got {spec.n}")
            members(scene, spec)
    except (MSMInputError, SceneError, _Bad, ValueError) as exc:
        print(f"cryptinfer fit: error: {exc}", file=sys.stderr)
        return 2
    print(f"cryptinfer fit: {data.n_crypts} crypt(s) from {len(args.data)} file(s), {data.r.size} radii up to "
          f"{data.r[-1]:.4g} um; model: {scene.tissue.rings} rings, refinement {scene.tissue.refinement}, "
          f"{'gel (E = %g kPa)' % scene.substrate.E_kPa if gel else 'rigid substrate'}; fitting {', '.join(names)}",
          flush=True)

    def progress(info):
        print(f"  relax outer {info['outer']:3d}: residual traction {info['traction_residual']:.3e} kPa, "
              f"step = {info['step_max']:.3e} um", flush=True)

    options = {"fit": names, "bootstrap": args.bootstrap, "seed": args.seed, "level": args.level,
               "data": [str(d) for d in args.data], "length_unit": args.length_unit,
               "traction_unit": args.traction_unit}
    if linear:
        try:
            out = fit_rigid(scene, data, filter_width=args.filter_width, bootstrap=args.bootstrap, seed=args.seed,
                            level=args.level, callback=progress)
        except RigidFitError as exc:
            print(f"cryptinfer fit: {exc}", file=sys.stderr)
            return 1
        options["filter_width_um"] = out.filter_width_um
        summary = fit_summary(out, data, scene, options)
        if spec is not None:
            from .ensemble_fit import fit_rigid_ensemble
            try:
                ens = fit_rigid_ensemble(scene, data, spec, filter_width=args.filter_width, level=args.level,
                                         progress=lambda line: print("  ensemble " + line, flush=True))
            except ValueError as exc:
                print(f"cryptinfer fit: {exc}", file=sys.stderr)
                return 1
            summary["ensemble"] = ens
            print(f"  ensemble of {ens['n_converged']} crypts: gamma_max = {ens['gamma_max_mN_per_m']:.4g} mN/m, "
                  f"SE {ens['se_total_mN_per_m']:.3g} (data {ens['se_data_mN_per_m']:.3g}, pattern "
                  f"{ens['sd_pattern_mN_per_m']:.3g}) mN/m")
        files = write_fit(args.out, data, summary, rigid_arrays(out, data), png=not args.no_png)
        f = out.fit
        b = f.bootstrap
        print(f"  gamma_max = {f.pooled:.4g} mN/m (pooled); across crypts: SD {f.sd:.3g}, SE {f.se:.3g} mN/m; "
              f"Gauss-Newton SE {f.se_gauss_newton:.3g} mN/m"
              + (f"; bootstrap {100 * b['level']:.0f}% [{b['low']:.4g}, {b['high']:.4g}] mN/m (n = {b['n']})" if b else ""))
        print(f"  files: {', '.join(files)} ({time.perf_counter() - t0:.1f} s)")
        return 0
    return _run_nonlinear(args, scene, data, names, options, progress, t0)


def _run_nonlinear(args, scene, data, names, options, progress, t0) -> int:
    from .forward import ForwardError, ForwardModel
    from .nonlinear import fit_nonlinear
    from .observe import model_radius
    from .output import nonlinear_arrays, nonlinear_summary, write_fit

    fw = float(args.filter_width if args.filter_width is not None else scene.output.traction_filter_width_um)
    options["filter_width_um"] = fw
    try:
        fm = ForwardModel(scene, data.r, fw, callback=progress)
        fit = fit_nonlinear(fm, data, names, per_crypt=not args.no_per_crypt, bootstrap=args.bootstrap,
                            seed=args.seed, level=args.level, max_nfev=args.max_evaluations,
                            progress=lambda line: print("  " + line, flush=True))
    except ForwardError as exc:
        print(f"cryptinfer fit: {exc}", file=sys.stderr)
        return 1
    if not fit.success:
        print(f"cryptinfer fit: the optimiser did not converge: {fit.message} (after {fit.nfev} evaluations; "
              f"raise --max-evaluations or start closer)", file=sys.stderr)
        return 1
    summary = nonlinear_summary(fm, fit, data, scene, options, fw, model_radius(fm.sim.mono))
    files = write_fit(args.out, data, summary, nonlinear_arrays(fm, fit), png=not args.no_png)
    for k, p in summary["parameters"].items():
        sd = p["sd_across_crypts"]
        print(f"  {k} = {p['value']:.5g} {p['unit']} (pooled); Gauss-Newton SE {p['se']:.3g}"
              + (f"; across crypts SD {sd:.3g}, SE {p['se_of_mean_across_crypts']:.3g}" if sd is not None else "")
              + (f"; bootstrap {100 * fit.bootstrap[k]['level']:.0f}% [{fit.bootstrap[k]['low']:.4g}, "
                 f"{fit.bootstrap[k]['high']:.4g}]" if fit.bootstrap else ""))
    if not fit.identifiable:
        print(f"cryptinfer fit: warning: {fit.identifiability}", file=sys.stderr)
    print(f"  {fit.nfev} evaluations, {fm.n_relax} relaxes; files: {', '.join(files)} ({time.perf_counter() - t0:.1f} s)")
    return 0
