"""What accuracy costs in time: the crypt, the crypt on a gel, MSM and the gamma_max fit.

For each workflow a reference solution (the finest and tightest setting of the grid, named in
the output) and a grid of cheaper settings; every setting runs in a fresh Python process
(``--worker``), which reports its wall time (the solve, without start-up and imports), its
peak resident memory and what a user reads off the result. The parent computes the errors
against the reference, marks the Pareto front (no other setting is both faster and more
accurate) and writes

* ``accuracy_vs_time.json`` (machine, versions, threads, date, the command; every case with
  its settings, time, memory, observables and errors),
* ``accuracy_vs_time.md`` (a table per workflow, the dominated settings marked),
* ``accuracy_vs_time.png`` (error against time, one panel per workflow, the front joined).

Workflows and errors (docs/accuracy.md):

* ``crypt``: the default crypt on a rigid substrate; refinement, ``traction_tol_kPa``,
  float32/float64, continuation. Error: max and RMS difference of the filtered
  normal-traction profile in 4 um annuli (Pa, and relative to the reference's peak), and of
  the peak push and pull.
* ``fit``: the rigid ``gamma_max`` fit of the shipped synthetic dataset
  (``data/tractions``) with the model of each ``crypt`` setting (one relax per fit, so it
  costs what the crypt costs); error of the estimate against the reference model's, next to
  the estimate's own standard error.
* ``gel``: the default crypt on a 1 kPa gel; gel layers, grading, tissue (interface)
  refinement, nodal or element volumetric term. Error: indentation depth and the normal
  traction profile on the gel.
* ``msm``: the MSM layer on a manufactured exact solution (homogeneous moduli); nodes and
  dtype. Error: largest ``|sigma - exact|`` of both tensions over the largest exact tension.

Usage::

    python experiments/accuracy_vs_time.py             # the full study (about 25 min on 2 cores)
    python experiments/accuracy_vs_time.py --smoke     # a small grid (about a minute)
    python experiments/accuracy_vs_time.py --workflows crypt,msm --jobs 1
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT_DEFAULT = HERE / "results" / "accuracy_vs_time"
EDGES_UM = tuple(float(e) for e in np.arange(0.0, 32.1, 4.0))   # the 4 um annuli of the profile
WORKFLOWS = ("crypt", "gel", "msm")
#: the columns of each workflow's table (docs/accuracy.md describes them)
COLUMNS = {
    "crypt": ("refinement", "traction_tol_kPa", "dtype", "continuation", "time_s", "memory_MB", "outer", "newton",
              "profile_max_Pa", "profile_rms_Pa", "profile_max_rel", "push_err_Pa", "pull_err_Pa", "front"),
    "fit": ("refinement", "traction_tol_kPa", "dtype", "continuation", "time_s", "gamma_max", "gamma_err", "gamma_se",
            "err_over_se", "front"),
    "gel": ("refinement", "layers", "grading", "volumetric", "time_s", "memory_MB", "tetrahedra",
            "indentation_um", "indentation_err_rel", "profile_max_Pa", "profile_max_rel", "front"),
    "msm": ("nodes", "dtype", "time_s", "sigma_err_rel", "front"),
}


# -- the grids ---------------------------------------------------------------------------------

def crypt_cases(smoke: bool) -> list[dict]:
    """Settings of the crypt study; the first is the reference."""
    if smoke:   # 2 rings on rollers: seconds per run
        base = {"workflow": "crypt", "rings": 2, "rim": "rollers", "dtype": "float64", "continuation": 0}
        return [dict(base, refinement=2, tol=1e-6, reference=True),
                dict(base, refinement=1, tol=1e-2), dict(base, refinement=1, tol=1e-4),
                dict(base, refinement=1, tol=1e-1, dtype="float32"), dict(base, refinement=2, tol=1e-3),
                dict(base, refinement=2, tol=1e-3, continuation=1)]
    base = {"workflow": "crypt", "rings": 6, "rim": "elastic", "dtype": "float64", "continuation": 0}
    out = [dict(base, refinement=4, tol=1e-6, continuation=2, reference=True)]
    out += [dict(base, refinement=1, tol=t) for t in (1e-2, 1e-3, 1e-4, 1e-5)]
    out += [dict(base, refinement=1, tol=t, dtype="float32") for t in (5e-2, 1e-1)]
    out += [dict(base, refinement=2, tol=t) for t in (1e-2, 1e-3, 1e-4, 1e-5)]
    out += [dict(base, refinement=2, tol=t, continuation=1) for t in (1e-3, 1e-4)]
    out += [dict(base, refinement=2, tol=1e-1, dtype="float32")]
    out += [dict(base, refinement=3, tol=t) for t in (1e-3, 1e-4)]
    out += [dict(base, refinement=4, tol=1e-4, continuation=2)]
    return out


def gel_cases(smoke: bool) -> list[dict]:
    """Settings of the gel study; the first is the reference."""
    if smoke:
        base = {"workflow": "gel", "rings": 2, "rim": "rollers", "refinement": 1, "layers": 2, "grading": 1.5,
                "volumetric": "nodal", "tol": 1e-4}
        return [dict(base, layers=4, reference=True), dict(base), dict(base, volumetric="element")]
    base = {"workflow": "gel", "rings": 6, "rim": "elastic", "refinement": 1, "layers": 4, "grading": 1.5,
            "volumetric": "nodal", "tol": 1e-4}
    return [dict(base, refinement=2, layers=8, reference=True),
            dict(base, layers=2), dict(base), dict(base, layers=8), dict(base, grading=1.0),
            dict(base, volumetric="element"), dict(base, refinement=2), dict(base, refinement=2, layers=2)]


def msm_cases(smoke: bool) -> list[dict]:
    """Settings of the MSM study; the first is the reference."""
    nodes = (101, 1001, 10001) if smoke else (101, 316, 1001, 3162, 10001, 31623, 100001, 200001)
    ref = 20001 if smoke else 400001
    out = [{"workflow": "msm", "nodes": ref, "dtype": "float64", "reference": True}]
    out += [{"workflow": "msm", "nodes": n, "dtype": d} for n in nodes for d in ("float64", "float32")]
    return out


# -- the worker (one case, in its own process) -------------------------------------------------

def _profile(sim) -> list[float]:
    """Filtered normal traction (kPa) in the 4 um annuli of :data:`EDGES_UM`."""
    from cryptinfer.traction import radial_profile
    tr = sim.traction
    p = radial_profile(tr["points"], tr["traction_filtered"], tr["weight"], bins=list(EDGES_UM), sectors=1)
    return [float(v) for v in p["mean"]]


def _run_crypt(case: dict) -> dict:
    import torch
    from cryptinfer.inference import read_traction_dataset
    from cryptinfer.inference.rigid import unit_profile
    from cryptinfer.inference.linear import fit_gamma_max_linear
    from cryptinfer.scene import default_scene
    from cryptinfer.scene.run import simulate
    scene = default_scene().updated({
        "tissue.rings": case["rings"], "tissue.refinement": case["refinement"], "substrate.rim": case["rim"],
        "solver.traction_tol_kPa": case["tol"], "solver.xtol": 1e-4,
        "solver.dtype": case["dtype"], "solver.continuation": case["continuation"], "solver.threads": 1})
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sim = simulate(scene)
    wall = time.perf_counter() - t0
    res = sim.result
    out = {"success": bool(res.success), "message": res.message, "time_s": wall, "outer": int(res.n_outer),
           "newton": int(res.nit), "traction_residual_kPa": float(res.traction_residual),
           "profile_kPa": _profile(sim), "push_kPa": float(sim.traction["traction_filtered"].max()),
           "pull_kPa": float(sim.traction["traction_filtered"].min())}
    if res.success and case["rings"] >= 6:   # the fit: the dataset reaches 30 um
        data = read_traction_dataset([ROOT / "data" / "tractions" / "synthetic_normal_tractions.csv"])
        m = unit_profile(sim, data.r, scene.output.traction_filter_width_um).detach().cpu().numpy()
        fit = fit_gamma_max_linear(m, data)
        out.update(gamma_max=float(fit.pooled), gamma_se=float(fit.se))
    return out


def _run_gel(case: dict) -> dict:
    import torch
    from cryptinfer.scene import default_scene
    from cryptinfer.scene.run import simulate
    scene = default_scene().updated({
        "tissue.rings": case["rings"], "tissue.refinement": case["refinement"], "substrate.rim": case["rim"],
        "substrate.kind": "neo-hookean", "substrate.layers": case["layers"], "substrate.grading": case["grading"],
        "substrate.isotropic_top": False,  # the grading column is the grading used
        "substrate.volumetric": case["volumetric"], "solver.traction_tol_kPa": case["tol"],
        "solver.xtol": 1e-4, "solver.threads": 1})
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    sim = simulate(scene)
    wall = time.perf_counter() - t0
    res = sim.result
    return {"success": bool(res.success), "message": res.message, "time_s": wall, "outer": int(res.n_outer),
            "tetrahedra": int(sim.coupled.gel.n_tets), "profile_kPa": _profile(sim),
            "indentation_um": float(-sim.interface["indentation"].min())}


#: the manufactured MSM solution: u = a r exp(-r^2 / (2 s^2)) + b r on [0, R] (um), moduli in mN/m
MSM_R, MSM_S, MSM_A, MSM_B, MSM_LAM, MSM_MU = 100.0, 20.0, 0.05, 0.002, 10.0, 5.0


def msm_exact(r):
    """(T_r kPa, sigma_rr, sigma_tt mN/m) of the manufactured solution at ``r`` (float64 tensor)."""
    import torch
    r = r.clone().requires_grad_(True)
    u = MSM_A * r * torch.exp(-r ** 2 / (2 * MSM_S ** 2)) + MSM_B * r
    (up,) = torch.autograd.grad(u.sum(), r, create_graph=True)
    c = MSM_LAM + 2 * MSM_MU
    rr = torch.where(r > 0, r, torch.ones_like(r))
    ur = torch.where(r > 0, u / rr, up)
    srr, stt = c * up + MSM_LAM * ur, c * ur + MSM_LAM * up
    (ds,) = torch.autograd.grad(srr.sum(), r, create_graph=True)
    t = ds + torch.where(r > 0, (srr - stt) / rr, torch.zeros_like(r))
    return t.detach(), srr.detach(), stt.detach()   # (mN/m) / um = kPa


def _run_msm(case: dict) -> dict:
    import torch
    from cryptinfer.msm import msm_solve
    torch.set_num_threads(1)
    r64 = torch.linspace(0.0, MSM_R, case["nodes"], dtype=torch.float64)
    T, srr, stt = msm_exact(r64)
    dt = {"float64": torch.float64, "float32": torch.float32}[case["dtype"]]
    U = float(MSM_A * MSM_R * math.exp(-MSM_R ** 2 / (2 * MSM_S ** 2)) + MSM_B * MSM_R)
    args = (r64.to(dt), T.to(dt), MSM_LAM, MSM_MU)
    msm_solve(*args, U=U, sigma_0=0.0)   # warm-up
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        res = msm_solve(*args, U=U, sigma_0=0.0)
        times.append(time.perf_counter() - t0)
    d = torch.maximum((res.sigma_rr.double() - srr).abs(), (res.sigma_tt.double() - stt).abs())
    scale = float(torch.maximum(srr.abs(), stt.abs()).max())
    return {"success": bool(torch.isfinite(d).all()), "time_s": float(np.median(times)),
            "sigma_err_rel": float(d.max()) / scale, "sigma_scale_mN_per_m": scale}


def worker(case: dict) -> dict:
    """Run one case (in this process) and return its record with the peak memory."""
    run = {"crypt": _run_crypt, "gel": _run_gel, "msm": _run_msm}[case["workflow"]]
    out = run(case)
    out["memory_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def run_case(case: dict, timeout: float) -> dict:
    """``case`` in a fresh process; its record (``success = False`` and the reason if it failed)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(case)]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return dict(case, success=False, message=f"timed out after {timeout:.0f} s")
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        return dict(case, success=False, message=f"worker exit {p.returncode}: {p.stderr.strip()[-400:]}")
    return dict(case, **json.loads(lines[-1]))


# -- errors, fronts, outputs -------------------------------------------------------------------

def _pareto(times, errors) -> list[bool]:
    """``front[i]``: no other case is at least as fast and as accurate, and better in one."""
    out = []
    for i, (t, e) in enumerate(zip(times, errors)):
        if not (math.isfinite(t) and math.isfinite(e)):
            out.append(False)
            continue
        dom = any(j != i and tj <= t and ej <= e and (tj < t or ej < e)
                  for j, (tj, ej) in enumerate(zip(times, errors)) if math.isfinite(tj) and math.isfinite(ej))
        out.append(not dom)
    return out


def _profile_errors(p, ref) -> tuple[float, float]:
    d = np.asarray(p, float) - np.asarray(ref, float)
    ok = np.isfinite(d)
    return (float(np.abs(d[ok]).max()), float(np.sqrt(np.mean(d[ok] ** 2)))) if ok.any() else (math.nan, math.nan)


def analyse(records: list[dict]) -> dict:
    """Errors against each workflow's reference and the Pareto fronts: ``{workflow: [rows]}``."""
    tables = {}
    for wf in WORKFLOWS:
        rows = [r for r in records if r["workflow"] == wf]
        if not rows:
            continue
        ref = next(r for r in rows if r.get("reference"))
        if not ref.get("success"):
            raise RuntimeError(f"the {wf} reference failed: {ref.get('message')}")
        cheap = [r for r in rows if not r.get("reference")]
        out = []
        for r in cheap:
            row = dict(r)
            if wf in ("crypt", "gel"):
                if r.get("success"):
                    pmax, prms = _profile_errors(r["profile_kPa"], ref["profile_kPa"])
                    peak = max(abs(v) for v in ref["profile_kPa"] if math.isfinite(v))
                    row.update(profile_max_Pa=1e3 * pmax, profile_rms_Pa=1e3 * prms, profile_max_rel=pmax / peak)
                    if wf == "crypt":
                        row.update(push_err_Pa=1e3 * abs(r["push_kPa"] - ref["push_kPa"]),
                                   pull_err_Pa=1e3 * abs(r["pull_kPa"] - ref["pull_kPa"]))
                    else:
                        row.update(indentation_err_rel=abs(r["indentation_um"] - ref["indentation_um"])
                                   / ref["indentation_um"])
                else:
                    row.update(profile_max_Pa=math.nan, profile_rms_Pa=math.nan, profile_max_rel=math.nan)
                row["error"] = row["profile_max_rel"]
            else:
                row["error"] = r.get("sigma_err_rel", math.nan) if r.get("success") else math.nan
            out.append(row)
        front = _pareto([r.get("time_s", math.nan) for r in out], [r["error"] for r in out])
        for r, f in zip(out, front):
            r["front"] = f
        tables[wf] = {"reference": ref, "rows": out}
        if wf == "crypt" and "gamma_max" in ref:
            fit_rows = []
            for r in out:
                if "gamma_max" not in r:
                    continue
                e = abs(r["gamma_max"] - ref["gamma_max"])
                fit_rows.append(dict(r, gamma_err=e, err_over_se=e / ref["gamma_se"], error=e / ref["gamma_max"]))
            front = _pareto([r["time_s"] for r in fit_rows], [r["error"] for r in fit_rows])
            for r, f in zip(fit_rows, front):
                r["front"] = f
            tables["fit"] = {"reference": ref, "rows": fit_rows}
    return tables


def _finite(v):
    """``v`` with NaN and inf floats as None (strict JSON)."""
    if isinstance(v, dict):
        return {k: _finite(u) for k, u in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(u) for u in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "front" if v else "dominated"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        return f"{v:.3g}"
    return str(v)


def tables_markdown(tables: dict) -> str:
    """The study's tables as Markdown (one per workflow, the reference first)."""
    lines = []
    for wf, t in tables.items():
        cols = COLUMNS[wf]
        ref = t["reference"]
        name = {k: ref.get(k if k != "traction_tol_kPa" else "tol") for k in cols}
        lines += [f"### {wf}", "", "reference: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in name.items()
                                                            if v is not None and k not in ("front",))
                  + f" ({_fmt(ref['time_s'])} s)", ""]
        lines += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in t["rows"]:
            vals = [r.get("tol") if c == "traction_tol_kPa" else r.get(c) for c in cols]
            if not r.get("success", True):
                vals[-1] = "failed: " + str(r.get("message", ""))[:60]
            lines.append("| " + " | ".join(_fmt(v) if v is not None else "" for v in vals) + " |")
        lines.append("")
    return "\n".join(lines)


def figure(tables: dict, path: Path) -> Path | None:
    """Error against time, one panel per workflow, the Pareto front joined."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    wfs = list(tables)
    fig, axes = plt.subplots(1, len(wfs), figsize=(4.2 * len(wfs), 3.6), squeeze=False)
    label = {"crypt": "profile max error / peak", "fit": "|gamma_max - ref| / ref", "gel": "profile max error / peak",
             "msm": "max |sigma - exact| / max sigma"}
    for ax, wf in zip(axes[0], wfs):
        rows = [r for r in tables[wf]["rows"] if math.isfinite(r["error"]) and r["error"] > 0]
        for r in rows:
            ax.loglog(r["time_s"], r["error"], "o", color="C0" if r["front"] else "0.6", ms=5)
        fr = sorted((r for r in rows if r["front"]), key=lambda r: r["time_s"])
        ax.loglog([r["time_s"] for r in fr], [r["error"] for r in fr], "-", color="C0", lw=1)
        if wf == "fit" and rows:
            ref = tables[wf]["reference"]
            ax.axhline(ref["gamma_se"] / ref["gamma_max"], color="C3", ls="--", lw=1, label="statistical SE / estimate")
            ax.legend(fontsize=7)
        from matplotlib.ticker import NullFormatter
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label[wf])
        ax.set_title(wf)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def preset_rows(tables: dict) -> list[dict]:
    """Each solver preset (:data:`cryptinfer.scene.PRESETS`) with the crypt case of the same
    settings: its time, memory and errors (None where the grid lacks it)."""
    from cryptinfer.scene import PRESETS, default_scene
    crypt = tables.get("crypt")
    out = []
    for name in PRESETS:   # each preset as it resolves on the default crypt
        s = default_scene().updated({"solver.preset": name})
        n, tol, levels = s.tissue.refinement, s.solver.traction_tol_kPa, s.solver.continuation
        rows = [] if crypt is None else [crypt["reference"]] + crypt["rows"]
        hit = next((r for r in rows if r["refinement"] == n and r["tol"] == tol and r["dtype"] == "float64"
                    and r["continuation"] == levels), None)
        fit = next((r for r in tables.get("fit", {}).get("rows", []) if hit is not None and r is not hit
                    and all(r.get(k) == hit.get(k) for k in ("refinement", "tol", "dtype", "continuation"))), None)
        out.append({"preset": name, "refinement": n, "traction_tol_kPa": tol, "continuation": levels,
                    "time_s": None if hit is None else hit["time_s"],
                    "profile_max_rel": None if hit is None else hit.get("profile_max_rel", 0.0),
                    "profile_max_Pa": None if hit is None else hit.get("profile_max_Pa", 0.0),
                    "gamma_err_over_se": None if fit is None else fit["err_over_se"],
                    "is_reference": bool(hit is not None and hit.get("reference"))})
    return out


def presets_markdown(rows: list[dict]) -> str:
    lines = ["| preset | refinement | traction_tol_kPa | continuation | time_s | profile error (Pa) | "
             "profile error / peak | fit error / SE |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ref = " (the reference)" if r["is_reference"] else ""
        lines.append(f"| {r['preset']} | {r['refinement']} | {r['traction_tol_kPa']:g} | {r['continuation']} | "
                     + " | ".join(_fmt(r[k]) if r[k] is not None else "not in the grid"
                                  for k in ("time_s", "profile_max_Pa", "profile_max_rel", "gamma_err_over_se"))
                     + ref + " |")
    return "\n".join(lines)


BEGIN, END = "<!-- accuracy_vs_time: generated, do not edit -->", "<!-- end of generated tables -->"


def render(json_path: Path, out: Path, docs: Path | None) -> str:
    """Tables, figure (and the generated block of ``docs``) from a study's JSON."""
    data = json.loads(json_path.read_text(encoding="utf-8"))
    nan = lambda v: math.nan if v is None else v
    records = [{k: ([nan(u) for u in v] if k == "profile_kPa" else nan(v) if k in ("time_s",) else v)
                for k, v in r.items()} for r in data["cases"]]
    tables = analyse(records)
    meta = data["meta"]
    m = meta["machine"]
    head = (f"Measured {meta['date']} on {m.get('processor') or m.get('platform', '?')} ({m.get('cpus', '?')} CPUs), "
            f"Python {m.get('python', '?')}, torch {m.get('torch', '?')}, {meta['jobs']} cases side by side, "
            f"one thread each; `{meta['command']}` ({meta['total_wall_s'] / 60:.0f} min).")
    md = head + "\n\n#### presets (the default crypt)\n\n" + presets_markdown(preset_rows(tables)) + "\n\n" \
        + tables_markdown(tables)
    (out / "accuracy_vs_time.md").write_text(md + "\n", encoding="utf-8")
    figure(tables, out / "accuracy_vs_time.png")
    if docs is not None:
        text = docs.read_text(encoding="utf-8")
        if BEGIN not in text or END not in text:
            raise SystemExit(f"{docs}: no generated block ({BEGIN} ... {END})")
        a, rest = text.split(BEGIN, 1)
        _, b = rest.split(END, 1)
        docs.write_text(a + BEGIN + "\n" + md.replace("### ", "#### ") + "\n" + END + b, encoding="utf-8")
    return md


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smoke", action="store_true", help="a small grid at small sizes")
    ap.add_argument("--workflows", default=",".join(WORKFLOWS), help="comma-separated subset of " + ",".join(WORKFLOWS))
    ap.add_argument("--jobs", type=int, default=2, help="cases run side by side, one thread each (default 2)")
    ap.add_argument("--timeout", type=float, default=1500.0, help="seconds per case")
    ap.add_argument("--out", default=str(OUT_DEFAULT), help="output directory")
    ap.add_argument("--render", action="store_true",
                    help="only rebuild the tables and figure from OUT/accuracy_vs_time.json (and, with --docs, the "
                         "generated block of that page)")
    ap.add_argument("--docs", default=None, help="with --render: a Markdown page with the generated block")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))), flush=True)
        return 0
    if args.render:
        out = Path(args.out)
        print(render(out / "accuracy_vs_time.json", out, None if args.docs is None else Path(args.docs)))
        return 0
    wfs = [w.strip() for w in args.workflows.split(",") if w.strip()]
    bad = [w for w in wfs if w not in WORKFLOWS]
    if bad or not wfs or args.jobs < 1:
        ap.error(f"--workflows must name some of {', '.join(WORKFLOWS)} and --jobs must be >= 1")
    make = {"crypt": crypt_cases, "gel": gel_cases, "msm": msm_cases}
    cases = [c for w in wfs for c in make[w](args.smoke)]
    # the slowest first, so two jobs finish together
    order = sorted(range(len(cases)), key=lambda i: -(cases[i].get("refinement", 0) * 10 + cases[i].get("layers", 0)
                                                        + (5 if cases[i].get("reference") else 0)))
    records: list = [None] * len(cases)
    t0 = time.perf_counter()
    try:
        from tqdm import tqdm
        bar = tqdm(total=len(cases), desc="accuracy vs time", unit="case", file=sys.stderr)
    except ImportError:   # pragma: no cover - tqdm is a dependency
        bar = None
    with ThreadPoolExecutor(max_workers=args.jobs) as ex:
        futs = {ex.submit(run_case, cases[i], args.timeout): i for i in order}
        for f, i in futs.items():
            records[i] = f.result()
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    tables = analyse(records)
    from cryptinfer.benchmark import machine, write_json
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"machine": machine(), "threads_per_case": 1, "jobs": args.jobs, "smoke": args.smoke,
            "command": "python experiments/accuracy_vs_time.py" + (" --smoke" if args.smoke else "")
                       + ("" if args.workflows == ",".join(WORKFLOWS) else f" --workflows {args.workflows}"),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "total_wall_s": time.perf_counter() - t0,
            "dtype": "per case (column dtype)", "profile_edges_um": list(EDGES_UM)}
    write_json(_finite({"meta": meta, "cases": records, "tables": {k: v["rows"] for k, v in tables.items()}}),
               out / "accuracy_vs_time.json")
    md = render(out / "accuracy_vs_time.json", out, None)
    print(md)
    print(f"wrote {out / 'accuracy_vs_time.json'}, {out / 'accuracy_vs_time.md'}, {out / 'accuracy_vs_time.png'} "
          f"in {meta['total_wall_s']:.0f} s; python experiments/accuracy_vs_time.py --render --docs docs/accuracy.md "
          f"updates the page")
    return 0


if __name__ == "__main__":
    sys.exit(main())
