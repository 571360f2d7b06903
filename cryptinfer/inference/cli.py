"""``cryptinfer fit DATA... --out DIR``: gamma_max from normal-traction profiles.

Exit status: 0 converged fit, 1 the forward model did not converge (saying why), 2 bad input
(scene, data, options, output directory), with nothing written.
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import time

log = logging.getLogger(__name__)

__all__ = ["add_parser", "run"]

FITTABLE = ("gamma_max",)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("fit", help="fit gamma_max to measured normal-traction profiles (rigid substrate)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", nargs="+", help="traction files: radial-profile CSV (r, T_<crypt>[, sd_<crypt>]) "
                                           "or h5/npz/mat with arrays r, T[, T_sd]; normal traction, + = pushing")
    p.add_argument("--scene", default=None, help="scene TOML (default: the built-in default crypt)")
    p.add_argument("--out", required=True, help="output directory (fit.json, fit.h5, fit.png)")
    p.add_argument("--fit", default="gamma_max", help="parameters to fit, comma separated (available: gamma_max)")
    p.add_argument("--filter-width", type=float, default=None, metavar="UM",
                   help="Gaussian resolution of the measurement (um; default: the scene's traction filter width)")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N", help="bootstrap resamples over crypts (0: none)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--level", type=float, default=0.95, help="bootstrap interval level")
    p.add_argument("--length-unit", default=None, help="unit of r when the file does not say (um, mm, m, nm)")
    p.add_argument("--traction-unit", default=None, help="unit of T when the file does not say (Pa, kPa, ...)")
    p.add_argument("--no-png", action="store_true", help="do not write fit.png")
    p.set_defaults(func=run)
    return p


class _Bad(ValueError):
    pass


def _check_out(out: str) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise _Bad(f"--out {out!r} exists and is not a directory")
    parent = os.path.dirname(os.path.abspath(out))
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise _Bad(f"--out {out!r}: {parent!r} is not a directory")
    if not os.access(parent if not os.path.isdir(out) else out, os.W_OK):
        raise _Bad(f"--out {out!r}: not writable")


def _validate(args) -> list[str]:
    names = [s.strip() for s in args.fit.split(",") if s.strip()]
    bad = [n for n in names if n not in FITTABLE]
    if not names or bad:
        raise _Bad(f"--fit: {', '.join(bad) or '(empty)'} cannot be fitted; available: {', '.join(FITTABLE)} "
                   f"(on a rigid substrate gamma_max alone has a closed form)")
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
    """Run ``cryptinfer fit``; returns the exit status."""
    from ..msm.io import MSMInputError
    from ..scene import SceneError, default_scene, load_scene
    from .datasets import read_traction_dataset
    from .output import fit_summary, write_fit
    from .rigid import RigidFitError, check_data_against_model, fit_rigid

    t0 = time.perf_counter()
    try:
        names = _validate(args)
        scene = default_scene() if args.scene is None else load_scene(args.scene)
        if scene.substrate.kind != "rigid":
            raise _Bad(f"{scene.source}: [substrate] kind = {scene.substrate.kind!r}: the fit needs a rigid substrate "
                       f"(on a gel the tractions are not proportional to gamma_max)")
        if args.threads_given:
            scene = scene.updated({"solver.threads": args.threads})
        data = read_traction_dataset(args.data, length_unit=args.length_unit, traction_unit=args.traction_unit)
        check_data_against_model(data, scene)
    except (MSMInputError, SceneError, _Bad, ValueError) as exc:
        print(f"cryptinfer fit: error: {exc}", file=sys.stderr)
        return 2
    print(f"cryptinfer fit: {data.n_crypts} crypt(s) from {len(args.data)} file(s), {data.r.size} radii up to "
          f"{data.r[-1]:.4g} um; model: {scene.tissue.rings} rings, refinement {scene.tissue.refinement}, rigid substrate",
          flush=True)

    def progress(info):
        print(f"  relax outer {info['outer']:3d}: max|grad W| = {info['grad_max']:.3e} nN, "
              f"step = {info['step_max']:.3e} um", flush=True)

    try:
        out = fit_rigid(scene, data, filter_width=args.filter_width, bootstrap=args.bootstrap, seed=args.seed,
                        level=args.level, callback=progress)
    except RigidFitError as exc:
        print(f"cryptinfer fit: {exc}", file=sys.stderr)
        return 1
    options = {"fit": names, "filter_width_um": out["filter_width_um"], "bootstrap": args.bootstrap,
               "seed": args.seed, "level": args.level, "data": [str(d) for d in args.data],
               "length_unit": args.length_unit, "traction_unit": args.traction_unit}
    summary = fit_summary(out, data, scene, options)
    files = write_fit(args.out, out, data, summary, png=not args.no_png)
    f = out["fit"]
    b = f.bootstrap
    print(f"  gamma_max = {f.pooled:.4g} mN/m (pooled); across crypts: SD {f.sd:.3g}, SE {f.se:.3g} mN/m; "
          f"Gauss-Newton SE {f.se_gauss_newton:.3g} mN/m"
          + (f"; bootstrap {100 * b['level']:.0f}% [{b['low']:.4g}, {b['high']:.4g}] mN/m (n = {b['n']})" if b else ""))
    print(f"  files: {', '.join(files)} ({time.perf_counter() - t0:.1f} s)")
    return 0
