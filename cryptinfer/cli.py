"""Command line: ``cryptinfer run [SCENE.toml]`` (the main job: a crypt on a rigid substrate),
``cryptinfer shapes`` (relaxation cases with exact answers), ``cryptinfer msm`` and
``cryptinfer fit`` (gamma_max from normal-traction profiles)."""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

import torch

from . import __version__
from .clioptions import add_preset_option, apply_cli_overrides
from .textio import help_text

__all__ = ["main", "build_parser"]


def _run_scene(args) -> int:
    from .scene import SceneError, default_scene, load_scene, scene_profile
    from .scene.run import run_scene
    cmd = f"cryptinfer {args.command}"

    try:
        scene = default_scene() if args.scene is None else load_scene(args.scene)
        profile = scene_profile(scene)  # reads and validates a measured profile before anything runs
    except SceneError as e:
        print(f"{cmd}: {e}", file=sys.stderr)
        return 2
    scene = apply_cli_overrides(scene, args)
    from .io import check_output_dir
    try:
        check_output_dir(args.out)
    except ValueError as e:
        print(f"{cmd}: {e}", file=sys.stderr)
        return 2
    label = "the default crypt scene" if args.scene is None else args.scene
    print(f"cryptinfer {__version__}: {label}: {scene.tissue.rings} rings, refinement {scene.tissue.refinement}, "
          f"gamma_max = {scene.tension.gamma_max_mN_per_m:g} mN/m, cell {scene.tissue.cell_width_um:g} x "
          f"{scene.tissue.cell_height_um:g} um, substrate {scene.substrate.kind}")
    from .io import OutputBusyError, output_lock
    try:
        if args.command == "cut" and scene.cut is None:
            raise SceneError(f"{args.scene}: cryptinfer cut needs a [cut] section in the scene")
        with output_lock(args.out):
            s = run_scene(scene, args.out, profile=profile, allow_large=args.allow_large,
                          from_archive=args.from_archive)
    except (SceneError, OutputBusyError) as e:
        print(f"{cmd}: {e}", file=sys.stderr)
        return 2
    status = "converged" if s["success"] else "FAILED"
    print(f"  {status} in {s['wall_time_s']:.1f} s: {s['outer_steps']} outer / {s['newton_steps']} Newton steps, "
          f"{s['cells']} cells, {s['triangles']} triangles")
    if not s["success"]:
        print(f"  {s['message']}")
    where = "" if s["equilibrium_converged"] else " at the last iterate, NOT an equilibrium"
    print(f"  normal traction (filtered{where}): max {1e3 * s['peak_push_kPa']:.1f} Pa, "
          f"min {1e3 * s['peak_pull_kPa']:.1f} Pa (positive = pushing into the substrate, negative = pulling)")
    if s.get("substrate") == "neo-hookean":
        print(f"  gel ({s['gel_tetrahedra']} tetrahedra, E = {scene.substrate.E_kPa:g} kPa, nu = {scene.substrate.nu:g}): "
              f"indentation depth {s['indentation_depth_um']:.3f} um, max uplift {s['max_uplift_um']:.3f} um, "
              f"peak radial traction {1e3 * s['peak_radial_traction_kPa']:.1f} Pa, min J {s['gel_min_J']:.3f}")
    if "cut_triangles" in s:
        print(f"  cut: {s['cut_triangles']} triangles; first step {'ok' if s['cut_step_ok'] else 'FAILED'}, largest "
              f"in-plane recoil {s['cut_max_inplane_recoil_um']:.3g} um (the pattern's shape, not its magnitude)"
              + (f"; relaxed after the cut: {s['cut_relax_message']}" if "cut_relax_message" in s else ""))
    print(f"  max cell volume error {s['max_volume_error']:.1e}; force balance residual "
          f"{s['force_balance_relative_residual']:.1e} (relative); energy terms: {', '.join(s['energy_terms'])}")
    print("  files: " + ", ".join(s["files"]))
    return 0 if s["success"] else 1


def _ensemble(args) -> int:
    from .ensemble import EnsembleSpec, members, run_ensemble
    from .io import check_output_dir
    from .scene import SceneError, load_scene
    try:
        scene = apply_cli_overrides(load_scene(args.scene), args)
        sd = None
        if args.sd:
            sd = dict(scene.ensemble.sd) if scene.ensemble is not None else {}
            for item in args.sd:
                k, sep, v = item.partition("=")
                if not sep:
                    raise ValueError(f"--sd {item!r}: expected FIELD=SD")
                sd[k.strip()] = float(v)
        sweep = None
        if args.sweep is not None:
            k, sep, v = args.sweep.partition("=")
            if not sep or not v.strip():
                raise ValueError(f"--sweep {args.sweep!r}: expected SECTION.KEY=V1,V2,...")
            num = lambda u: int(u) if u.strip().lstrip("+-").isdigit() else float(u)   # rings stay integers
            sweep = (k.strip(), tuple(num(u) for u in v.split(",")))
        spec = EnsembleSpec.from_scene(scene, n=args.n, seed=args.seed, sd=sd, cell_cv=args.cell_cv, sweep=sweep)
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        members(scene, spec)   # every member's scene is valid before anything runs
        check_output_dir(args.out)
    except (SceneError, ValueError) as e:
        print(f"cryptinfer ensemble: error: {e}", file=sys.stderr)
        return 2
    from .io import output_lock
    try:
        with output_lock(args.out):
            r = run_ensemble(scene, spec, args.out, workers=args.workers, scheduler=args.scheduler,
                             progress=lambda line: print("  " + line, flush=True), bar=True)
    except ValueError as e:
        print(f"cryptinfer ensemble: error: {e}", file=sys.stderr)
        return 2
    for g in r["groups"]:
        head = f"  {spec.sweep[0]} = {g['sweep_value']:g}: " if spec.sweep else "  "
        print(head + f"{g['n_converged']} of {g['n_members']} members converged"
              + "".join(f"; {k} {v['mean']:.4g} +- {v['sd']:.2g} (n = {v['n']})" for k, v in g["observables"].items()))
    print(f"  {args.out}/ensemble.json, ensemble.h5, ensemble.png")
    return 0 if r["n_converged"] == r["n_members"] else 1


def _shapes(args) -> int:
    from .defaults import run_default_cases
    from .io import OutputBusyError, check_output_dir, output_lock, staged_output, write_json_atomic

    bad = []
    if not 1 <= args.n <= 16:
        bad.append(f"--n must be an integer in [1, 16] (segments per junction edge), got {args.n}")
    if not 1 <= args.rings <= 6:
        bad.append(f"--rings must be an integer in [1, 6] (rings of the monolayer case), got {args.rings}")
    try:
        check_output_dir(args.out)
    except ValueError as e:
        bad.append(str(e))
    if bad:
        print("cryptinfer shapes: " + "; ".join(bad), file=sys.stderr)
        return 2
    out = Path(args.out)
    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    t0 = time.perf_counter()
    try:
        with output_lock(out), staged_output(out) as stage:
            res = run_default_cases(n=args.n, rings=args.rings, dtype=dtype, out_dir=stage)
            meta = {"cryptinfer": __version__, "torch": torch.__version__, "dtype": args.dtype,
                    "threads": torch.get_num_threads(), "units": "dimensionless: cell width 1, baseline tension 1",
                    "options": {k: v for k, v in vars(args).items() if k != "func"}}
            write_json_atomic(stage / "summary.json", {"meta": meta, "cases": res})
    except OutputBusyError as e:
        print(f"cryptinfer shapes: {e}", file=sys.stderr)
        return 2
    print(f"cryptinfer {__version__}: relaxation cases with exact answers (n={args.n}, {args.dtype}) in {time.perf_counter() - t0:.1f} s")
    for name, r in res.items():
        extra = ""
        if "laplace_rel_error" in r:
            extra = f", Laplace-law error {r['laplace_rel_error']:.2e}"
        if "contact_angle_deg" in r:
            extra = f", contact angle {r['contact_angle_deg']:.2f} deg (Young {r['young_angle_deg']:.2f})"
        print(f"  {name:10s} {'converged' if r['success'] else 'FAILED'}: {r['outer_steps']} outer / {r['newton_steps']} Newton "
              f"steps, {r['wall_time_s']:.1f} s, max volume error {r['max_volume_error']:.1e}{extra}")
        if not r["success"]:
            print(f"             {r['message']}")
    print(f"  files: {out / 'summary.json'}, {out}/*.vtu (ParaView)")
    return 0 if all(r["success"] for r in res.values()) else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cryptinfer", description=help_text(__doc__))
    ap.add_argument("--version", action="version", version=f"cryptinfer {__version__}")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="-v: progress per outer step and the pre-run checks; -vv: also every Newton step "
                         "(default: warnings only)")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch intra-op threads (default: the scene's, else 1; 1 is fastest on shared 2-core machines)")
    sub = ap.add_subparsers(dest="command")
    run = sub.add_parser("run", help="run a scene (default: the built-in crypt on a rigid substrate)")
    run.add_argument("scene", nargs="?", default=None, help="scene TOML file (default: cryptinfer/scenes/default.toml)")
    run.add_argument("--out", default="cryptinfer-out", help="output directory (default: ./cryptinfer-out)")
    run.add_argument("--allow-large", action="store_true",
                     help="build scenes estimated to need more than 8 GB of memory")
    add_preset_option(run)
    run.set_defaults(func=_run_scene, from_archive=None)
    cu = sub.add_parser("cut", help="a laser cut ([cut] section of the scene) of the scene's equilibrium")
    cu.add_argument("scene", help="scene TOML file with a [cut] section")
    cu.add_argument("--from", dest="from_archive", default=None, metavar="CRYPT.h5",
                    help="cut the equilibrium of this archive of the same scene instead of relaxing it (rigid substrate)")
    cu.add_argument("--out", default="cryptinfer-cut", help="output directory (default: ./cryptinfer-cut)")
    cu.add_argument("--allow-large", action="store_true", help="as for run")
    add_preset_option(cu)
    cu.set_defaults(func=_run_scene)
    en = sub.add_parser("ensemble", help="N members of a scene with perturbed tension patterns, in parallel")
    en.add_argument("scene", help="scene TOML file (its [ensemble] section, if any, gives the defaults below)")
    en.add_argument("--n", type=int, default=None, help="members (per sweep value); required without [ensemble] n")
    en.add_argument("--out", required=True,
                    help="output directory (member_000/, member_001/, ..., ensemble.json, ensemble.h5, ensemble.png)")
    en.add_argument("--seed", type=int, default=None, help="root seed (numpy SeedSequence; default 0)")
    en.add_argument("--sd", action="append", default=[], metavar="FIELD=SD",
                    help="jitter a [tension] field by a Gaussian of this SD (repeatable), e.g. --sd basal_peak=0.05")
    en.add_argument("--cell-cv", type=float, default=None, metavar="CV",
                    help="per-cell multiplicative tension noise of this coefficient of variation")
    en.add_argument("--sweep", default=None, metavar="SECTION.KEY=V1,V2,...",
                    help="run the members at each value of one scene key, e.g. --sweep tension.basal_baseline=0.3,0.4")
    en.add_argument("--workers", type=int, default=1, help="parallel processes (1: in this process)")
    en.add_argument("--scheduler", default=None, metavar="ADDRESS", help="a dask.distributed scheduler to run on")
    add_preset_option(en)
    en.set_defaults(func=_ensemble)
    sh = sub.add_parser("shapes", help="relax the cases with exact answers (sphere, spherical cap, monolayer)")
    sh.add_argument("--out", default="cryptinfer-shapes", help="output directory (default: ./cryptinfer-shapes)")
    sh.add_argument("--n", type=int, default=4, help="refinement: segments per junction edge (default 4)")
    sh.add_argument("--rings", type=int, default=2, help="rings of the monolayer case (default 2: 19 cells)")
    sh.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    sh.set_defaults(func=_shapes)
    try:
        from .msm.cli import add_parser as add_msm
    except ImportError:  # pragma: no cover - msm ships with the package
        add_msm = None
    if add_msm is not None:
        add_msm(sub)
    from .inference.cli import add_parser as add_fit
    add_fit(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.command is None:
        args = ap.parse_args(["run"] + list(argv if argv is not None else sys.argv[1:]))
    # the package's loggers follow -v; every other library's stay at WARNING
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("cryptinfer").setLevel([logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)])
    args.threads_given = args.threads is not None
    if args.threads_given and args.threads < 1:
        print(f"cryptinfer: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    args.threads = args.threads or 1
    torch.set_num_threads(args.threads)
    import signal
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a job's time limit, ``timeout``) unwinds like Ctrl-C: temporary files and
        # locks are removed by the ``finally`` blocks that SIGKILL would skip
        signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
