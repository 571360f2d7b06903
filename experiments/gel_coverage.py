"""Where the default crypt converges on a gel: patch size against interface refinement.

For each patch size (rings) and refinement the default crypt is relaxed once on the rigid
substrate (the elastic rim) and from that start on the default 1 kPa gel block (4 layers,
30 um, no margin); at refinement 2 the 6-10 ring patches also on 2 kPa. Where the rigid start
collapses (the basal ring on the outermost cells of a 3- or 4-ring patch, docs/robustness.md
mechanism 3) the gel starts under the flat monolayer, as a scene does (warned). Each row
records the filtered normal traction in 4 um annuli (Pa), the indentation depth (um), the
central cell's apical area against the undeformed monolayer and the solver's counts, with
the scene's resolved configuration (rows as in ``gel_margin.py``). docs/robustness.md ("On
a gel") shows the result.

Reproduce::

    python experiments/gel_coverage.py              # 33 solves on 2 processes, about 13 min on 2 cores
    python experiments/gel_coverage.py --smoke      # a 2-ring patch on a thin gel (tests)

Writes ``experiments/results/gel_coverage/gel_coverage.json`` (rows, grid, the profile's
change between the two largest patches and between refinements 2 and 3, machine) and
``gel_coverage.md``.
"""
from __future__ import annotations

import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from gel_margin import _group, command_line, profile_change, write_results  # noqa: E402  (one row format for both)

FULL = {"rings": (3, 4, 6, 8, 10), "refinements": (1, 2, 3), "E_kPa": 1.0, "stiff_E_kPa": 2.0,
        "stiff_refinement": 2, "stiff_min_rings": 6, "base": {}}
SMOKE = {"rings": (2,), "refinements": (1,), "E_kPa": 1.0, "stiff_E_kPa": 2.0, "stiff_refinement": 1,
         "stiff_min_rings": 2, "base": {"substrate.thickness_um": 10.0, "substrate.layers": 2, "substrate.rim": "rollers"}}


def jobs_of(grid: dict) -> list[tuple]:
    """The ``_group`` arguments of every rigid start, the most expensive first (for the pool)."""
    jobs = []
    for n in grid["refinements"]:
        for r in grid["rings"]:
            gels = [(grid["E_kPa"], 0.0)]
            if n == grid["stiff_refinement"] and r >= grid["stiff_min_rings"]:
                gels.append((grid["stiff_E_kPa"], 0.0))
            jobs.append((r, n, gels, grid["base"]))
    return sorted(jobs, key=lambda j: -(j[0] * (j[0] + 1) * j[1] ** 2 * len(j[2])))


def summarise(rows: list[dict], grid: dict) -> dict:
    """The largest change of the profile for r < 24 um between the two largest patches (per
    refinement and gel) and between the two finest refinements (per patch and gel)."""
    gel = {(r["rings"], r["refinement"], r["E_kPa"]): r for r in rows if r["substrate"] == "gel" and r["success"]
           and r.get("start", "rigid") == "rigid"}   # compare like starts only
    out = {"patch": {}, "refinement": {}}
    big = sorted(grid["rings"])[-2:]
    fine = sorted(grid["refinements"])[-2:]
    for (rings, n, E), row in gel.items():
        if len(big) == 2 and rings == big[1] and (big[0], n, E) in gel:
            out["patch"][f"refinement={n} E={E:g}"] = dict(rings=big, **profile_change(gel[big[0], n, E], row))
        if len(fine) == 2 and n == fine[1] and (rings, fine[0], E) in gel:
            out["refinement"][f"rings={rings} E={E:g}"] = dict(refinements=fine,
                                                                **profile_change(gel[rings, fine[0], E], row))
    return out


def main(out=None, smoke: bool = False, workers: int = 2) -> dict:
    from cryptinfer.benchmark import machine, markdown_table
    grid = SMOKE if smoke else FULL
    t0 = time.perf_counter()
    jobs = jobs_of(grid)
    partial = None
    if out is not None:   # rows as they arrive, so that a failed job or worker loses only its own
        Path(out).mkdir(parents=True, exist_ok=True)
        partial = Path(out) / "gel_coverage.partial.jsonl"
        partial.write_text("")
    rows = []

    def keep(job, fn):
        try:
            got = fn()
        except Exception as exc:   # a crashed job is a row, not a lost study
            got = [{"substrate": "error", "rings": job[0], "refinement": job[1], "success": False,
                    "message": f"{type(exc).__name__}: {exc}"[:300]}]
        rows.extend(got)
        if partial is not None:
            with partial.open("a") as f:
                f.writelines(json.dumps(r, default=str) + "\n" for r in got)

    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            futures = {ex.submit(_group, *a): a for a in jobs}
            for f in as_completed(futures):
                keep(futures[f], f.result)
    else:   # in this process
        for a in jobs:
            keep(a, lambda a=a: _group(*a))
    for r in rows:   # a gel row from a collapsed rigid start started under the flat monolayer
        if r["substrate"] == "gel":
            r["start"] = "rigid" if any(q["substrate"] == "rigid" and q["success"] and q["rings"] == r["rings"]
                                        and q["refinement"] == r["refinement"] for q in rows) else "flat"
    rows.sort(key=lambda r: (r["substrate"], r.get("E_kPa") or 0.0, r["refinement"], r["rings"]))
    result = {"rows": rows, "grid": grid, "change": summarise(rows, grid), "machine": machine("float64"),
              "wall_s": time.perf_counter() - t0, "smoke": smoke}
    cols = ["substrate", "rings", "refinement", "E_kPa", "start", "success", "tets", "depth_um", "t_0_4_Pa", "t_12_16_Pa",
            "t_20_24_Pa", "apex", "outer", "newton", "wall_s"]
    table = markdown_table([{c: r.get(c) for c in cols} for r in rows], cols)
    print(table)
    print(json.dumps(result["change"], indent=1))
    if out is not None:
        write_results(out, "gel_coverage", result, table)
        partial.unlink()
    return result


if __name__ == "__main__":
    command_line(main, __doc__, "gel_coverage")
