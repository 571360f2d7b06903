"""The crypt on a gel with and without a gel margin, over patch size and gel stiffness.

For each patch size (rings) the default crypt is relaxed once on the rigid substrate (the
elastic rim), and from that start on gels of each stiffness: as a block that ends under the
patch (``margin_um = 0``, the default: the tissue's rim clamped in the joint solve) and with
a margin of gel beyond the rim (``margin_um = 30``, one gel thickness; the rim elastic in the
joint solve too). Each row records the filtered normal traction in 4 um annuli (Pa), the
indentation depth (um), the central cell's apical area against the undeformed monolayer,
the smallest apical or basal face ratio, and the solver's counts. Extra rows: a margin twice
as wide (its width convergence), the central apex on the rigid substrate at refinements 1, 2
and 4 and on the 1 kPa block at refinement 2, and the largest patch on 1 kPa at refinement 2
with and without the margin; and each patch at 2 kPa from a rigid start with a clamped rim.
docs/robustness.md ("On a gel") shows the result.

Reproduce::

    python experiments/gel_margin.py                  # 28 solves on 2 processes, about 9 min on 2 cores
    python experiments/gel_margin.py --smoke          # a 3-ring patch on a thin gel (tests)

Writes ``experiments/results/gel_margin/gel_margin.json`` (rows, per-scene resolved
configuration, machine) and ``gel_margin.md``.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ANNULI = tuple(range(0, 32, 4))   # inner radii (um) of the 4 um annuli
FULL = {"rings": (6, 8, 10), "E_kPa": (1.0, 2.0), "margin_um": 30.0, "wide_margin_um": 60.0, "refinement": 1,
        "base": {}, "refined_rings": 10, "clamped_E_kPa": 2.0}
SMOKE = {"rings": (3,), "E_kPa": (1.0,), "margin_um": 10.0, "wide_margin_um": 20.0, "refinement": 1,
         "base": {"substrate.thickness_um": 10.0, "substrate.layers": 2, "tension.lateral": 0.15,
                  "tissue.cell_height_um": 12.0}}


def _apex(sim, x) -> float:
    """Area of the central cell's apical face at ``x`` over its area in the undeformed monolayer."""
    from cryptinfer.mesh import APICAL
    from cryptinfer.model import constricted_faces
    mono = sim.mono
    kinds, faces, ratios = constricted_faces(mono, x[: mono.n_nodes], below=np.inf, count=mono.n_faces)
    return float(ratios[np.nonzero((mono.face_kind[faces] == APICAL) & (mono.face_cells[faces, 0] == 0))[0][0]])


def _row(sim, wall: float, **keys) -> dict:
    res = sim.result
    row = dict(keys, success=bool(res.success), outer=int(res.n_outer), newton=int(res.nit), wall_s=wall,
               apex=_apex(sim, res.x), min_face_area_ratio=float(res.quality.get("min_face_area_ratio", 1.0)),
               message="" if res.success else res.message[:160])
    row.setdefault("rim", sim.scene.substrate.rim)   # the rim of the scene (and of its rigid start)
    if sim.interface is not None:
        itf = sim.interface
        pts = itf["points"].detach().cpu().numpy()
        tf = itf["normal_traction_filtered"].detach().cpu().numpy()
        wt = itf["weight"].detach().cpu().numpy()
        r = np.hypot(pts[:, 0], pts[:, 1])
        for a in ANNULI:
            m = (r >= a) & (r < a + 4) & (wt > 0)
            row[f"t_{a}_{a + 4}_Pa"] = float((tf[m] * wt[m]).sum() / wt[m].sum() * 1e3) if m.any() else None
        row.update(tets=int(sim.coupled.gel.n_tets), depth_um=float(-itf["indentation"].min()),
                   gel_rim=sim.coupled.rim)
    row["config"] = sim.scene.to_dict()
    return row


def _group(rings: int, refinement: int, gels, base_overrides: dict, rim: str | None = None) -> list[dict]:
    """One rigid start (the default scene with ``rings``, ``refinement``, ``base_overrides``
    and, if given, ``rim``), then a gel of each ``(E_kPa, margin_um)`` of ``gels`` from it."""
    import torch
    torch.set_num_threads(1)
    from cryptinfer.scene import default_scene
    from cryptinfer.scene.run import simulate
    base = default_scene().updated({"tissue.rings": rings, "tissue.refinement": refinement, "output.vtu": False,
                                    "output.png": False, **base_overrides, **({"substrate.rim": rim} if rim else {})})
    keys = dict(rings=rings, refinement=refinement)
    t0 = time.perf_counter()
    rigid = simulate(base)
    rows = [_row(rigid, time.perf_counter() - t0, **keys, substrate="rigid")]
    for E, m in gels:
        t0 = time.perf_counter()
        sim = simulate(base.updated({"substrate.kind": "neo-hookean", "substrate.E_kPa": E, "substrate.margin_um": m}),
                       rigid_start=rigid.result)
        rows.append(_row(sim, time.perf_counter() - t0, **keys, substrate="gel", E_kPa=E, margin_um=m))
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "config"}), flush=True)
    return rows


def jobs_of(grid: dict, smoke: bool) -> list[tuple]:
    """The ``_group`` arguments of every rigid start, the longest first (for the pool)."""
    n, base, E0, m = grid["refinement"], grid["base"], grid["E_kPa"][0], grid["margin_um"]
    jobs = [] if smoke else [(grid["refined_rings"], 2, [(E0, 0.0), (E0, m)], base)]   # does refinement 1 hold?
    for r in sorted(grid["rings"], reverse=True):
        gels = [(E, mm) for E in grid["E_kPa"] for mm in (0.0, m)]
        if r == min(grid["rings"]):
            gels.append((E0, grid["wide_margin_um"]))   # the margin's width
        jobs.append((r, n, gels, base))
        if grid.get("clamped_E_kPa"):                   # the same from a clamped rigid start
            jobs.append((r, n, [(grid["clamped_E_kPa"], 0.0)], base, "clamped"))
    if not smoke:   # the central apex under refinement
        r0 = min(grid["rings"])
        jobs += [(r0, 2, [(E0, 0.0)], base), (r0, 4, [], base)]
    return jobs


def profile_change(a: dict, b: dict) -> dict:
    """Largest change from row ``a`` to row ``b`` over the annuli below 24 um that both have
    (a small patch's outer annuli hold no weighted node), relative to ``b``'s centre."""
    keys = [k for k in (f"t_{q}_{q + 4}_Pa" for q in ANNULI if q + 4 <= 24)
            if a.get(k) is not None and b.get(k) is not None]
    d = max(abs(b[k] - a[k]) for k in keys)
    return {"max_change_Pa": d, "relative_to_peak": d / abs(b[keys[0]]), "annuli": keys}


def summarise(rows: list[dict], grid: dict) -> dict:
    """Largest change of the profile for r < 24 um between the two largest patches, per gel."""
    out = {}
    big = sorted(grid["rings"])[-2:]
    if len(big) < 2:
        return out
    for E in grid["E_kPa"]:
        for m in (0.0, grid["margin_um"]):
            pick = [r for r in rows if r["substrate"] == "gel" and r["E_kPa"] == E and r["margin_um"] == m
                    and r["refinement"] == grid["refinement"] and r["rings"] in big and r.get("rim") != "clamped"]
            pick.sort(key=lambda r: r["rings"])
            if len(pick) == 2 and all(r["success"] for r in pick):
                out[f"E={E:g} margin={m:g}"] = dict(rings=big, **profile_change(*pick))
    return out


def main(out=None, smoke: bool = False, workers: int = 2) -> dict:
    from cryptinfer.benchmark import machine, markdown_table
    grid = SMOKE if smoke else FULL
    t0 = time.perf_counter()
    jobs = jobs_of(grid, smoke)
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            rows = [row for f in [ex.submit(_group, *a) for a in jobs] for row in f.result()]
    else:   # in this process
        rows = [row for a in jobs for row in _group(*a)]
    result = {"rows": rows, "grid": {k: v for k, v in grid.items()}, "patch_change": summarise(rows, grid),
              "machine": machine("float64"), "wall_s": time.perf_counter() - t0, "smoke": smoke}
    cols = ["substrate", "rim", "rings", "refinement", "E_kPa", "margin_um", "success", "tets", "depth_um", "t_0_4_Pa",
            "t_12_16_Pa", "t_24_28_Pa", "apex", "outer", "newton", "wall_s"]
    table = markdown_table([{c: r.get(c) for c in cols} for r in rows], cols)
    print(table)
    print(json.dumps(result["patch_change"], indent=1))
    if out is not None:
        write_results(out, "gel_margin", result, table)
    return result


def write_results(out, stem: str, result: dict, table: str) -> None:
    """``out/stem.json`` (the result) and ``out/stem.md`` (its table), ``out`` created."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1, default=str))
    (out / f"{stem}.md").write_text(table + "\n")


def command_line(main, doc: str, stem: str) -> None:
    """The command line of a gel study: ``--out`` (default ``experiments/results/<stem>``;
    with ``--smoke`` nothing is written unless given), ``--smoke``, ``--workers``."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help=f"directory (default experiments/results/{stem}; "
                                                "with --smoke nothing is written unless given)")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    main(a.out if a.out or a.smoke else f"experiments/results/{stem}", smoke=a.smoke, workers=a.workers)


if __name__ == "__main__":
    command_line(main, __doc__, "gel_margin")
