"""How the basal tension shapes the crypt's push and its indentation of a soft gel.

The study's claim: with higher basal tension the positive normal-traction peak is smaller,
and on soft gels the indentation is smaller. Which change of the basal distribution is
meant matters, so three are run against the default (basal baseline 0.3, ring 0.45 at 3
cell widths), each an ensemble of the same members (the same root seed: common random
numbers, so a difference between conditions is the condition's):

* ``baseline``: the basal baseline raised to 0.33 (the ring's excess shrinks);
* ``ring``: the ring raised to 0.48;
* ``uniform``: every basal tension raised by 0.03 (baseline 0.33, ring 0.48).

The steps are small because the default ring is near a threshold: raised to 0.49 or more (on
6 rings, lateral 0.1) it collapses the central cell's apical face, an extrusion the fixed
topology cannot follow. Members jitter the apical peak (SD 0.05) only; no per-cell noise: at
the default lateral tension the Neumann margin is 0.063 gamma_max, and a CV of 0.05 already
breaks it between neighbouring cells under the apical peak. Each condition runs on the rigid
substrate (observable: the peak push of the filtered normal traction) and on a 1 kPa gel
(the peak push and the indentation depth), at the refinements asked for. Reported per
condition: mean +- SD over the converged members, their number, the paired change against
the default (mean +- SD of the per-member differences) and its direction (``falls``,
``rises``, ``unchanged`` within round-off); the claim holds for a change if the peak falls on
both substrates and the indentation falls. Writes ``basal_tension_sensitivity.json`` and a
markdown table; the members' runs go to ``--work`` (default a new temporary directory; the
same ``--work`` again resumes).

Reproduce::

    python experiments/basal_tension_sensitivity.py --out experiments/results/basal_tension_sensitivity
    python experiments/basal_tension_sensitivity.py --smoke --out DIR    # 4 rings, lateral 0.15, 2 members (tests)
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from cryptinfer.benchmark import machine, markdown_table, write_json
from cryptinfer.ensemble import EnsembleSpec, run_ensemble
from cryptinfer.scene import default_scene

CONDITIONS = {
    "default": {},
    "baseline": {"tension.basal_baseline": 0.33},
    "ring": {"tension.basal_peak": 0.48},
    "uniform": {"tension.basal_baseline": 0.33, "tension.basal_peak": 0.48},
}
SPEC = dict(sd={"apical_peak": 0.05})
GEL = {"substrate.kind": "neo-hookean", "substrate.E_kPa": 1.0}
# smoke: a 4-ring patch on rollers, with lateral 0.15 at its stress-free height (12 um), robust to the jitter
SMOKE = {"tissue.rings": 4, "substrate.rim": "rollers", "tension.lateral": 0.15, "tissue.cell_height_um": 12.0,
         "substrate.layers": 3, "substrate.thickness_um": 20.0}


def _per_member(r: dict, key: str) -> dict:
    return {m["member"]: m[key] for m in r["members"] if m["ok"] and m.get(key) is not None}


def _direction(row: dict, key: str) -> str:
    """``falls``, ``rises`` or ``unchanged`` (a paired change below 1e-6 of the value: round-off)."""
    c, v = row[key + "_change"], row[key]
    if not np.isfinite(c):
        return "unknown"
    return "unchanged" if abs(c) <= 1e-6 * abs(v) else "falls" if c < 0 else "rises"


def main(out=None, smoke: bool = False, refinements=(1, 2), n=(6, 2), workers: int = 2, seed: int = 0,
         work=None) -> dict:
    base = default_scene().updated({"output.vtu": False, "output.png": False, **(SMOKE if smoke else {})})
    if smoke:
        refinements, n = (1,), (2,)
    work = Path(tempfile.mkdtemp(prefix="basal-") if work is None else work)   # the members' runs (resumable)
    rows, t0 = [], time.perf_counter()
    for ref, nm in zip(refinements, n):
        spec = EnsembleSpec(n=nm, seed=seed, **SPEC)
        for sub, sub_ov in (("rigid", {}), ("gel", GEL)):
            ref_runs = {}
            for cond, ov in CONDITIONS.items():
                scene = base.updated({"tissue.refinement": ref, **sub_ov, **ov})
                r = run_ensemble(scene, spec, work / f"n{ref}_{sub}_{cond}", workers=workers)
                ref_runs[cond] = r
                row = {"refinement": ref, "substrate": sub, "condition": cond, "members": nm,
                       "converged": r["n_converged"]}
                for key in ("peak_push_kPa",) + (("indentation_depth_um",) if sub == "gel" else ()):
                    s = r["observables"].get(key, {"mean": float("nan"), "sd": float("nan"), "n": 0})
                    row[key] = s["mean"]
                    row[key + "_sd"] = s["sd"]
                    a, b = _per_member(ref_runs["default"], key), _per_member(r, key)
                    d = np.array([b[i] - a[i] for i in sorted(set(a) & set(b))])
                    row[key + "_change"] = float(d.mean()) if d.size else float("nan")
                    row[key + "_change_sd"] = float(d.std(ddof=1)) if d.size > 1 else float("nan")
                rows.append(row)
                print(f"n={ref} {sub:5s} {cond:8s}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items()
                                                                   if isinstance(v, float)), flush=True)
    verdict = []
    for ref in refinements:
        for cond in CONDITIONS:
            if cond == "default":
                continue
            pick = {r["substrate"]: r for r in rows if r["refinement"] == ref and r["condition"] == cond}
            v = {"refinement": ref, "condition": cond,
                 "rigid_peak": _direction(pick["rigid"], "peak_push_kPa"),
                 "gel_peak": _direction(pick["gel"], "peak_push_kPa"),
                 "gel_indentation": _direction(pick["gel"], "indentation_depth_um")}
            v["claim_holds"] = all(v[k] == "falls" for k in ("rigid_peak", "gel_peak", "gel_indentation"))
            verdict.append(v)
    cols = ["refinement", "substrate", "condition", "members", "converged", "peak_push_kPa", "peak_push_kPa_sd",
            "peak_push_kPa_change", "peak_push_kPa_change_sd", "indentation_depth_um", "indentation_depth_um_sd",
            "indentation_depth_um_change", "indentation_depth_um_change_sd"]
    table = markdown_table(rows, cols)
    vtable = markdown_table(verdict, ["refinement", "condition", "rigid_peak", "gel_peak", "gel_indentation",
                                      "claim_holds"])
    print(table + "\n\n" + vtable)
    result = {"rows": rows, "verdict": verdict, "conditions": CONDITIONS, "spec": SPEC, "seed": seed,
              "smoke": smoke, "machine": machine(), "wall_time_s": time.perf_counter() - t0,
              "date": time.strftime("%Y-%m-%d"), "command": "python experiments/basal_tension_sensitivity.py"
              + (" --smoke" if smoke else "")}
    if out is not None:
        write_json(result, Path(out) / "basal_tension_sensitivity.json")
        (Path(out) / "basal_tension_sensitivity.md").write_text(table + "\n\n" + vtable + "\n")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/basal_tension_sensitivity")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--refinements", default="1,2", help="comma-separated refinements (default 1,2)")
    ap.add_argument("--n", default="6,2", help="members per ensemble at each refinement (default 6,2)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--work", default=None, help="directory of the members' runs (default: a new temporary one)")
    a = ap.parse_args()
    main(a.out, a.smoke, tuple(int(v) for v in a.refinements.split(",")), tuple(int(v) for v in a.n.split(",")),
         a.workers, work=a.work)
