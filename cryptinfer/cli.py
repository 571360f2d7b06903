"""Command line: ``cryptinfer run`` (the main job) and ``cryptinfer msm``."""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import torch

from . import __version__

__all__ = ["main", "build_parser"]


def _run(args) -> int:
    from .defaults import run_default_cases
    from .io import write_json_atomic

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    t0 = time.perf_counter()
    res = run_default_cases(n=args.n, rings=args.rings, dtype=dtype, out_dir=out)
    meta = {"cryptinfer": __version__, "torch": torch.__version__, "dtype": args.dtype, "threads": torch.get_num_threads(),
            "units": "dimensionless: cell width 1, baseline tension 1", "options": vars(args) | {"func": None}}
    write_json_atomic(out / "summary.json", {"meta": meta, "cases": res})
    print(f"cryptinfer {__version__}: default relaxation cases (n={args.n}, {args.dtype}) in {time.perf_counter() - t0:.1f} s")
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
    ap = argparse.ArgumentParser(prog="cryptinfer", description=__doc__)
    ap.add_argument("--version", action="version", version=f"cryptinfer {__version__}")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="-v: progress per outer step; -vv: per Newton step")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: fastest on shared 2-core machines)")
    sub = ap.add_subparsers(dest="command")
    run = sub.add_parser("run", help="relax the default cases (sphere, spherical cap, monolayer) and summarise")
    run.add_argument("--out", default="cryptinfer-out", help="output directory (default: ./cryptinfer-out)")
    run.add_argument("--n", type=int, default=4, help="refinement: segments per junction edge (default 4)")
    run.add_argument("--rings", type=int, default=2, help="rings of the monolayer case (default 2: 19 cells)")
    run.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    run.set_defaults(func=_run)
    try:
        from .msm.cli import add_parser as add_msm
    except ImportError:  # pragma: no cover - msm ships with the package
        add_msm = None
    if add_msm is not None:
        add_msm(sub)
    return ap


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.command is None:
        args = ap.parse_args(["run"] + list(argv if argv is not None else sys.argv[1:]))
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose + 1, 2)],
                        format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    if args.verbose == 0:
        logging.getLogger("cryptinfer.solver").setLevel(logging.WARNING)
    torch.set_num_threads(max(1, args.threads))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
