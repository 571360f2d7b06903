"""Where the crypt converges: a map over patch size, refinement, lateral tension, basal-ring
height and tessellation, on the rigid substrate with the default (elastic) rim, or another
(``--rim rollers``).

Each case is the default scene with overrides, relaxed in this process; it is classified as
``converged``, ``collapse`` (with the mechanism, :func:`cryptinfer.model.collapse_mechanism`:
extrusion, intercalation or a mesh artefact; the kinds of the faces that collapsed and
whether the collapsed cells are rim cells), ``failed`` (another solver failure) or
``refused`` (the scene was refused before the run, with the reason), and
records whether a pre-run check warned (the Neumann margin is negative, or the pattern
reaches the rim: the pipeline's warning, :func:`cryptinfer.scene.profiles.pattern_clearance`
with 1.5 rows for the elastic rim and 1 for a held one). Writes ``robustness_map.json``, a markdown
table and ``robustness_map.png`` (one panel per tessellation: lateral tension against rings,
marker per refinement). docs/robustness.md shows the result.

Reproduce::

    python experiments/robustness_map.py --out experiments/results/robustness_map     # 60 cases, about 5 min
    python experiments/robustness_map.py --tessellation hexagonal                   # 48 cases
    python experiments/robustness_map.py --rim rollers --out DIR                     # the held rim
    python experiments/robustness_map.py --smoke                                       # tests

The hexagonal grid is the full product below; each Voronoi seed runs the default tensions
on 6 and 8 rings at refinements 1 and 2.
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import torch

from cryptinfer.benchmark import markdown_table
from cryptinfer.scene import SceneError, default_scene
from cryptinfer.scene.profiles import neumann_margin, pattern_clearance, tension_pattern
from cryptinfer.scene.run import build_monolayer_from_scene, simulate

FULL = {"rings": (3, 4, 6, 8), "refinement": (1, 2), "lateral": (0.05, 0.1, 0.15),
        "basal_peak": (0.45, 0.6), "tessellation": ("hexagonal",)}
VORONOI = {"rings": (6, 8), "refinement": (1, 2), "lateral": (0.1,), "basal_peak": (0.45,),
           "tessellation": ("voronoi-0", "voronoi-1", "voronoi-2")}
SMOKE = {"rings": (4, 5), "refinement": (1,), "lateral": (0.1,), "basal_peak": (0.45,), "tessellation": ("hexagonal",)}


def case_overrides(rings, refinement, lateral, basal_peak, tessellation, rim=None) -> dict:
    """Scene overrides of one case; the cell height is the stress-free one for ``lateral``."""
    ov = {"tissue.rings": rings, "tissue.refinement": refinement, "tension.lateral": lateral,
          "tension.basal_peak": basal_peak, "tissue.cell_height_um": round(0.6 * 6.0 / (2 * lateral), 6),
          "output.vtu": False, "output.png": False, **({"substrate.rim": rim} if rim else {})}
    if tessellation.startswith("voronoi"):
        ov.update({"tissue.tessellation": "voronoi", "tissue.seed": int(tessellation.split("-")[1])})
    return ov


def classify(sim) -> tuple[str, str]:
    res, mono = sim.result, sim.mono
    if res.success:
        return "converged", ""
    q = res.quality
    if q.get("collapsed"):
        rim = set(mono.rim_cells.tolist())
        cells = set(q["collapsed_cells"])
        where = "rim cells" if cells <= rim else ("rim and inner cells" if cells & rim else "inner cells")
        # the mechanism (cryptinfer.model.collapse_mechanism): extrusion, intercalation or mesh
        return "collapse", f"{q['collapse_mechanism']}: {'/'.join(q['collapsed_face_kinds'])} faces, {where}"
    return "failed", res.message[:80]


def _cases(g: dict):
    return itertools.product(g["rings"], g["refinement"], g["lateral"], g["basal_peak"], g["tessellation"])


def main(out=None, smoke: bool = False, grid: dict | None = None, rim: str | None = None) -> dict:
    torch.set_num_threads(1)
    grids = [grid] if grid else [SMOKE] if smoke else [FULL, VORONOI]
    g = {k: sorted({v for gr in grids for v in gr[k]}, key=str) for k in FULL}
    rim = rim or default_scene().substrate.rim
    rows = []
    for rings, n, lat, bp, tess in (c for gr in grids for c in _cases(gr)):
        scene = default_scene().updated(case_overrides(rings, n, lat, bp, tess, rim))
        mono = build_monolayer_from_scene(scene)
        neumann = float(neumann_margin(mono, tension_pattern(mono, scene))["min_margin"])
        warned = (not pattern_clearance(scene, mono)["ok"]) or neumann < 0
        t0 = time.perf_counter()
        try:
            sim = simulate(scene)
            outcome, mech = classify(sim)
        except SceneError as exc:   # refused before the run (e.g. no elastic margin holds the rim)
            sim, outcome, mech = None, "refused", str(exc).split(": ", 1)[-1][:100]
        rows.append({"rings": rings, "refinement": n, "lateral": lat, "basal_peak": bp, "tessellation": tess,
                     "outcome": outcome, "mechanism": mech, "warned": warned, "neumann_margin": neumann,
                     "outer": int(sim.result.n_outer) if sim else 0,
                     "wall_s": time.perf_counter() - t0})
        print(f"{rings:2d} rings n={n} lateral={lat:g} basal={bp:g} {tess:11s}: {outcome} {mech}"
              f"{' (warned)' if warned else ''} in {rows[-1]['wall_s']:.1f} s", flush=True)
    table = markdown_table(rows, ["rings", "refinement", "lateral", "basal_peak", "tessellation", "outcome",
                                  "mechanism", "warned", "outer", "wall_s"])
    result = {"rows": rows, "grids": [{k: list(v) for k, v in gr.items()} for gr in grids], "rim": rim,
              "torch": torch.__version__, "date": time.strftime("%Y-%m-%d")}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "robustness_map.json").write_text(json.dumps(result, indent=2))
        (out / "robustness_map.md").write_text(table + "\n")
        _figure(out / "robustness_map.png", rows, g)
    return result


def _figure(path, rows, g):
    from cryptinfer.plots import _figure as figure
    fig = figure(figsize=(max(5.0, 3.2 * len(g["tessellation"])), 3.6))
    marker = {1: "o", 2: "s", 3: "^"}
    color = {"converged": "C2", "collapse": "C3", "failed": "k", "refused": "C1"}
    for k, tess in enumerate(g["tessellation"]):
        ax = fig.add_subplot(1, len(g["tessellation"]), k + 1)
        for r in rows:
            if r["tessellation"] != tess:
                continue
            dx = 0.25 * (r["refinement"] - 2) + (0.08 if r["basal_peak"] > 0.5 else 0.0)
            ax.scatter(r["rings"] + dx, r["lateral"], marker=marker.get(r["refinement"], "x"),
                       c=color[r["outcome"]], s=28, edgecolors="k" if r["warned"] else "none")
        ax.set_title(tess, fontsize=9)
        ax.set_xlabel("rings")
        if k == 0:
            ax.set_ylabel("lateral tension (gamma_max)")
    fig.suptitle("green: converged, red: collapse, orange: refused before the run\n"
                 "o / s / ^: refinement 1 / 2 / 3; black edge: warned before the run",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/robustness_map")
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--tessellation", nargs="*", default=None, help="subset of the tessellations")
    ap.add_argument("--rim", default=None, help="the rim (default: the scene's default)")
    a = ap.parse_args()
    grid = None
    if a.tessellation is not None:
        grid = dict(FULL if a.tessellation == ["hexagonal"] else VORONOI, tessellation=tuple(a.tessellation))
    main(a.out, a.smoke, grid, a.rim)
