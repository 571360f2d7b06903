"""``cryptinfer msm``: monolayer stress microscopy from traction files.

Examples
--------
    cryptinfer msm profile.csv --length-unit um --traction-unit Pa --out msm.h5
    cryptinfer msm field.txt --pixel-size 0.65 --length-unit um --traction-unit Pa \\
        --center 256 256 --crypt-radius 25 --crypt-factor 10 --out crypt.h5
    cryptinfer msm crypt_*.csv --length-unit um --traction-unit kPa --bootstrap 2000 \\
        --out crypts.h5

Reads every FILE (radial CSV profiles or 2D traction fields, see docs/msm.md), runs all
profiles as one batch through :func:`cryptinfer.msm.msm_solve` and writes OUT (HDF5) and
OUT's stem + ``.png``.  Exit code 0 on success, 2 on bad input (message on stderr, no
output written).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time

import numpy as np
import torch

from ..h5io import write_flat
from ..io import OutputBusyError, atomic_replace, check_output_file, output_lock, versions
from ..textio import help_text

from .io import LENGTH_UNITS, TRACTION_UNITS, MSMInputError, common_grid, read_profiles
from .layer import SIGN_CONVENTION, msm_solve
from .moduli import element_moduli, insert_node
from .output import write_png
from .bootstrap import bootstrap_band

log = logging.getLogger(__name__)

__all__ = ["add_parser", "run", "main_msm", "build_parser"]


def _configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="radial profile CSV, or 2D field (.txt/.csv/.h5/.hdf5/.npz/.mat)")
    p.add_argument("--out", required=True, metavar="OUT.h5", help="output HDF5 archive")
    g = p.add_argument_group("units (never guessed: from the file or these options)")
    g.add_argument("--length-unit", help=f"unit of r / x, y in the files: {'|'.join(LENGTH_UNITS)}")
    g.add_argument("--traction-unit",
                   help=f"unit of tractions in the files: {'|'.join(TRACTION_UNITS)}")
    g.add_argument("--pixel-size", type=float,
                   help="fields: x, y are pixels of this size (in --length-unit)")
    f = p.add_argument_group("2D fields: azimuthal averaging")
    f.add_argument("--center", nargs=2, type=float, metavar=("X", "Y"),
                   help="crypt axis in file coordinates (default: file 'center' attribute, "
                        "else the bounding-box centre; the choice is logged and stored)")
    f.add_argument("--bin-width", type=float, help="radial bin width in um (default: grid spacing)")
    f.add_argument("--r-max", type=float,
                   help="largest radius in um (default: largest full circle in the field)")
    p.add_argument("--resample", action="store_true",
                   help="interpolate profiles with different grids onto the first file's grid "
                        "(default: grids must be equal)")
    m = p.add_argument_group("material (2D Lamé moduli, mN/m; tensions depend on ratios only)")
    m.add_argument("--mu", type=float, default=1.0, help="shear modulus outside the crypt (1.0)")
    m.add_argument("--lam-mu-ratio", type=float, default=10.0, help="lam/mu (10, as in the study)")
    m.add_argument("--crypt-radius", type=float,
                   help="crypt radius in um: moduli inside are scaled by --crypt-factor; a node "
                        "is inserted there if needed (values interpolated)")
    m.add_argument("--crypt-factor", type=float, default=1.0, help="mu_in / mu_out (1.0)")
    m.add_argument("--lam-crypt-factor", type=float,
                   help="lam_in / lam_out (default: --crypt-factor)")
    s = p.add_argument_group("solution")
    s.add_argument("--U", type=float, default=0.0, help="u(R_out) in um (0.0)")
    s.add_argument("--sigma-0", default="min",
                   help="'min' (minimum radial tension is zero, default) or a value in mN/m")
    s.add_argument("--n-gauss", type=int, default=2, help="Gauss points per element (2)")
    s.add_argument("--dtype", default="float64", help="float64 (default) or float32")
    s.add_argument("--no-sd", action="store_true",
                   help="do not propagate standard-deviation columns")
    s.add_argument("--bootstrap", type=int, default=0, metavar="N",
                   help="with >= 2 profiles: N-resample percentile band of the mean profile")
    s.add_argument("--seed", type=int, default=0, help="bootstrap SeedSequence seed (0)")
    s.add_argument("--level", type=float, default=0.95, help="bootstrap band coverage (0.95)")
    s.add_argument("--no-png", action="store_true", help="do not write the PNG")
    p.set_defaults(func=run)
    return p


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register the ``msm`` subcommand on an argparse ``subparsers`` object."""
    p = subparsers.add_parser(
        "msm", help="monolayer stress microscopy from radial tractions",
        description=help_text(__doc__.split("Examples")[0].strip()),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    return _configure(p)


def build_parser() -> argparse.ArgumentParser:
    """Stand-alone parser (``python -m cryptinfer.msm.cli``)."""
    return _configure(argparse.ArgumentParser(prog="cryptinfer msm"))


def main_msm(argv=None) -> int:
    """Parse ``argv`` and :func:`run` (for tests and ``python -m``)."""
    return run(build_parser().parse_args(argv))


class _Bad(Exception):
    pass


#: ``--bootstrap`` resamples at most; and ``resamples x nodes`` at most (memory of one (B, M) array)
MAX_BOOTSTRAP, MAX_BOOTSTRAP_CELLS = 100_000, 50_000_000
#: float32 solves: the tensions' error grows like the square of the node count (about
#: 3e-10 M^2 of the largest tension up to a few thousand nodes, faster beyond; docs/accuracy.md):
#: a warning above ``FLOAT32_WARN_NODES`` (about 0.1 %), a refusal above ``FLOAT32_MAX_NODES``
#: (measured errors above 10 %)
FLOAT32_WARN_NODES, FLOAT32_MAX_NODES = 2_000, 10_000


def _options(args) -> dict:
    d = {k: v for k, v in vars(args).items() if k != "func"}
    return json.loads(json.dumps(d, default=str))


def _validate(args):
    for kind, table, v in (("length", LENGTH_UNITS, args.length_unit),
                           ("traction", TRACTION_UNITS, args.traction_unit)):
        if v is not None and v.lower() not in [k.lower() for k in table]:
            raise _Bad(f"--{kind}-unit: unknown unit '{v}'; expected one of {', '.join(table)}")
    if args.dtype not in ("float64", "float32"):
        raise _Bad(f"--dtype: expected float64 or float32, got '{args.dtype}'")
    if args.sigma_0 != "min":
        try:
            float(args.sigma_0)
        except ValueError:
            raise _Bad(f"--sigma-0: expected 'min' or a number in mN/m, got '{args.sigma_0}'") \
                from None
    def check(name, v, ok, expect):
        if v is not None and not (math.isfinite(v) and ok(v)):
            raise _Bad(f"--{name}: expected {expect}, got {v}")

    # ranges that keep every quantity representable in the chosen dtype: a modulus of 1e308
    # or 1e-320 passes a sign check and becomes inf or NaN inside the solve
    big = 1e6 if args.dtype == "float32" else 1e12
    pos = (lambda v: v > 0, "a positive finite number")
    mod = (lambda v: 1 / big <= v <= big, f"a number in [{1 / big:g}, {big:g}]")
    for name, v, (ok, expect) in (("pixel-size", args.pixel_size, pos), ("bin-width", args.bin_width, pos),
                                  ("r-max", args.r_max, pos), ("mu", args.mu, mod),
                                  ("lam-mu-ratio", args.lam_mu_ratio,
                                   (lambda v: -1.0 < v <= big, f"a number in (-1, {big:g}]")),
                                  ("crypt-radius", args.crypt_radius, pos), ("crypt-factor", args.crypt_factor, mod),
                                  ("lam-crypt-factor", args.lam_crypt_factor, mod),
                                  ("U", args.U, (lambda v: abs(v) <= big, f"a number in [-{big:g}, {big:g}] (um)"))):
        check(name, v, ok, expect)
    if args.center is not None:
        for c in args.center:
            check("center", c, lambda v: True, "two finite numbers")
    if args.sigma_0 != "min":
        check("sigma-0", float(args.sigma_0), lambda v: abs(v) <= big,
              f"'min' or a number in [-{big:g}, {big:g}] mN/m")
    if not 1 <= args.n_gauss <= 8:
        raise _Bad(f"--n-gauss: expected an integer in [1, 8], got {args.n_gauss}")
    if args.seed < 0:
        raise _Bad(f"--seed: expected an integer >= 0, got {args.seed}")
    if args.bootstrap < 0 or args.bootstrap == 1 or args.bootstrap > MAX_BOOTSTRAP:
        raise _Bad(f"--bootstrap: expected 0 (none) or an integer in [2, {MAX_BOOTSTRAP}], got {args.bootstrap}")
    if not (math.isfinite(args.level) and 0 < args.level < 1):
        raise _Bad(f"--level: expected a number in (0, 1), got {args.level}")
    if os.path.splitext(args.out)[1].lower() == ".png":
        raise _Bad(f"--out {args.out!r}: the archive is HDF5 (name it .h5); its figure is written beside it as .png")
    try:
        check_output_file(args.out)
    except ValueError as e:
        raise _Bad(str(e)) from None


def run(args) -> int:
    """Run the ``msm`` subcommand; returns 0 on success, 2 on bad input (nothing written)."""
    t0 = time.perf_counter()
    try:
        _validate(args)
        profs = [read_profiles(f, length_unit=args.length_unit,
                               traction_unit=args.traction_unit, pixel_size=args.pixel_size,
                               center=args.center, bin_width=args.bin_width, r_max=args.r_max)
                 for f in args.files]
        for p_ in profs:
            if p_.meta.get("quantity") == "normal":
                raise MSMInputError(p_.source, "a map of the normal traction (x y tz): MSM needs the radial "
                                               "(in-plane) traction, x y tx ty; normal tractions are what "
                                               "'cryptinfer fit' reads", column="tz")
        r, T, sd, names, sources = common_grid(profs, resample=args.resample)
        inserted = False
        if args.crypt_radius is not None:
            if not (1e-6 * r[-1] <= args.crypt_radius < r[-1]):
                raise _Bad(f"--crypt-radius: expected {1e-6 * r[-1]:.3g} <= R < r_max = {r[-1]:.6g} um, got "
                           f"{args.crypt_radius}")
            M0 = r.shape[0]
            rt, Tt = insert_node(torch.as_tensor(r), torch.as_tensor(T), args.crypt_radius)
            if sd is not None:
                sd = insert_node(torch.as_tensor(r), torch.as_tensor(sd),
                                 args.crypt_radius)[1].numpy()
            r, T = rt.numpy(), Tt.numpy()
            inserted = r.shape[0] > M0
            if inserted:
                log.info("inserted a node at the crypt radius r = %g um (T_r interpolated)",
                         args.crypt_radius)
        M = r.shape[0]
        if args.dtype == "float32" and M > FLOAT32_MAX_NODES:
            raise _Bad(f"--dtype float32 on {M} nodes: float32's error grows like the square of the node count and "
                       f"exceeds 10 % of the tensions above {FLOAT32_MAX_NODES} nodes (docs/accuracy.md); use float64")
        if args.dtype == "float32" and M > FLOAT32_WARN_NODES:
            log.warning("--dtype float32 on %d nodes: expect an error of about %.1g of the largest tension or more "
                        "(docs/accuracy.md); float64 costs little more", M, 3e-10 * M * M)
        if args.bootstrap and args.bootstrap * M > MAX_BOOTSTRAP_CELLS:
            raise _Bad(f"--bootstrap {args.bootstrap} on {M} nodes would hold {args.bootstrap * M:,} values per "
                       f"array (more than {MAX_BOOTSTRAP_CELLS:,}): use fewer resamples or nodes")
        rt = torch.as_tensor(r, dtype=torch.float64)
        lam, mu = element_moduli(rt, mu=args.mu, lam_mu_ratio=args.lam_mu_ratio,
                                 crypt_radius=args.crypt_radius, crypt_factor=args.crypt_factor,
                                 lam_crypt_factor=args.lam_crypt_factor)
    except (MSMInputError, _Bad, ValueError) as exc:
        log.debug("bad input: %s", exc)
        print(f"cryptinfer msm: error: {exc}", file=sys.stderr)
        return 2
    dt = getattr(torch, args.dtype)
    sigma_0 = "min" if args.sigma_0 == "min" else float(args.sigma_0)
    use_sd = sd is not None and not args.no_sd
    res = msm_solve(rt.to(dt), torch.as_tensor(T, dtype=dt), lam.to(dt), mu.to(dt), U=args.U,
                    sigma_0=sigma_0, T_sd=torch.as_tensor(sd, dtype=dt) if use_sd else None,
                    n_gauss=args.n_gauss)
    band = None
    if args.bootstrap:
        if T.shape[0] < 2:
            log.warning("--bootstrap needs >= 2 profiles; got %d: skipped", T.shape[0])
        else:
            band = bootstrap_band(rt.to(dt), torch.as_tensor(T, dtype=dt), lam.to(dt),
                                  mu.to(dt), n_boot=args.bootstrap, seed=args.seed,
                                  level=args.level, U=args.U, sigma_0=sigma_0,
                                  n_gauss=args.n_gauss)
    bad = [k for k in ("sigma_rr", "sigma_tt", "u") if not bool(torch.isfinite(getattr(res, k)).all())]
    if band is not None:
        bad += [f"bootstrap/{k}" for k in ("sigma_rr_lo", "sigma_rr_hi") if not bool(torch.isfinite(band[k]).all())]
    if bad:
        print(f"cryptinfer msm: error: the solve gave non-finite {', '.join(bad)} in {args.dtype} (moduli, tractions "
              f"or U out of what the dtype holds); nothing written", file=sys.stderr)
        return 1
    npf = lambda t: None if t is None else t.detach().cpu().double().numpy()  # noqa: E731
    ds = {"r": r, "r_mid": npf(res.r_mid), "u": npf(res.u), "sigma_rr": npf(res.sigma_rr),
          "sigma_tt": npf(res.sigma_tt), "sigma_rr_mid": npf(res.sigma_rr_mid),
          "sigma_tt_mid": npf(res.sigma_tt_mid), "sigma_0": npf(res.sigma_0),
          "sigma_0_node": res.sigma_0_node.cpu().numpy(), "lam": lam.numpy(), "mu": mu.numpy(),
          "input/T_r": T, "input/T_r_sd": sd, "input/profile_names": np.array(names),
          "input/source_files": np.array(sources),
          "sigma_rr_sd": npf(res.sigma_rr_sd), "sigma_tt_sd": npf(res.sigma_tt_sd)}
    if band is not None:
        for k in ("sigma_rr", "sigma_tt", "sigma_rr_lo", "sigma_rr_hi", "sigma_tt_lo",
                  "sigma_tt_hi"):
            ds[f"bootstrap/{k}"] = npf(band[k])
    units = {"r": "um", "r_mid": "um", "u": "um", "lam": "mN/m", "mu": "mN/m",
             "input/T_r": "kPa", "input/T_r_sd": "kPa", "sigma_0_node": "node index",
             "input/profile_names": "none (labels)", "input/source_files": "none (paths)"}
    units.update({k: "mN/m" for k in ds if "sigma" in k and k != "sigma_0_node"})
    per_file = [{"file": p.source, **{k: v for k, v in p.meta.items()
                                       if k not in ("bin_counts", "T_azimuthal_sd_kPa")}}
                for p in profs]
    attrs = {"software": "cryptinfer.msm", "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
             "options": json.dumps(_options(args)),
             "resolved": json.dumps({**res.options, "crypt_node_inserted": inserted,
                                     "propagated_sd": use_sd,
                                     "sd_note": "sigma_0 'min' rule: argmin node held fixed"
                                     if use_sd and sigma_0 == "min" else ""}),
             "inputs": json.dumps(per_file, default=str),
             "versions": json.dumps(versions()),
             "units": json.dumps({"length": "um", "traction": "kPa (= nN/um^2)",
                                  "tension": "mN/m (= nN/um)", "moduli": "mN/m (2D)"}),
             "sign_convention": SIGN_CONVENTION,
             "bootstrap": json.dumps({k: v for k, v in band.items() if not
                                      torch.is_tensor(v)}) if band is not None else "{}"}
    for p in profs:
        if "bin_counts" in p.meta:
            ds[f"input/fields/{os.path.basename(p.source)}/bin_counts"] = p.meta["bin_counts"]
            ds[f"input/fields/{os.path.basename(p.source)}/T_azimuthal_sd"] = \
                p.meta["T_azimuthal_sd_kPa"]
            units[f"input/fields/{os.path.basename(p.source)}/T_azimuthal_sd"] = "kPa"
            units[f"input/fields/{os.path.basename(p.source)}/bin_counts"] = "1 (pixels per bin)"
    png = os.path.splitext(args.out)[0] + ".png"
    tmp_h5 = tmp_png = None
    try:
        with output_lock(args.out):
            tmp_h5 = write_flat(args.out, ds, attrs, units)
            if not args.no_png:
                sdp = None if not use_sd else (ds["sigma_rr_sd"], ds["sigma_tt_sd"])
                bp = None if band is None else ((ds["bootstrap/sigma_rr_lo"], ds["bootstrap/sigma_rr_hi"]),
                                                (ds["bootstrap/sigma_tt_lo"], ds["bootstrap/sigma_tt_hi"]))
                srr, stt = np.atleast_2d(ds["sigma_rr"]), np.atleast_2d(ds["sigma_tt"])
                tmp_png = write_png(png, r, srr, stt, names, band=bp, sd=sdp)
            atomic_replace([(tmp_h5, args.out), (tmp_png, png)])
            if tmp_png is None and os.path.isfile(png):
                os.unlink(png)   # an earlier run's figure of the same archive name: not this result's
    except OutputBusyError as exc:
        print(f"cryptinfer msm: error: {exc}", file=sys.stderr)
        return 2
    finally:   # an error or an interrupt between writing and publishing leaves no temporary file
        for t in (tmp_h5, tmp_png):
            if t is not None and os.path.exists(t):
                os.unlink(t)
    s0 = np.atleast_1d(ds["sigma_0"])
    print(f"cryptinfer msm: {T.shape[0]} profile(s), {r.shape[0]} nodes, r_max {r[-1]:.4g} um, "
          f"sigma_0 {s0.min():.4g}..{s0.max():.4g} mN/m, max sigma_rr "
          f"{np.nanmax(ds['sigma_rr']):.4g} mN/m -> {args.out}"
          f"{'' if tmp_png is None else ' (+ ' + png + ')'} in {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(main_msm())
