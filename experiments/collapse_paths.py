"""The path to each collapse of docs/robustness.md: physical instability or discretisation?

For each scene that collapses (the default pattern on 3 rings; a 0.6 basal ring on 6 rings;
the Voronoi crypt of seed 0 on 6 rings) and each refinement, the crypt is relaxed on the
rigid substrate with the default (elastic) rim, without coarse-to-fine continuation, so that
every refinement follows its own path from the same undeformed monolayer. The item followed
is the one the collapse report names first among the collapsed cells'
(:func:`cryptinfer.model.collapse_mechanism`): a junction for an intercalation (its summed
length, um; :func:`cryptinfer.model.junction_lengths`), an apical or basal face for an
extrusion (its area, um^2; :func:`cryptinfer.model.face_areas`). After every outer step the
script records the energy ``W`` (nN um), the residual traction (kPa) and the item's size.

What separates a physical instability of the fixed-topology model from an artefact:

* the same junction or face shrinks at every refinement, along about the same path (an
  artefact depends on the mesh);
* the energy released per unit of shrinkage between outer steps, ``f = dW/dl`` (nN, an
  effective tension of the junction: positive when shortening it lowers the energy) or
  ``dW/dA`` (nN/um = mN/m, of the face), stays positive and does not fall towards zero as
  the item does: the shrinkage is downhill all the way to zero size, so no equilibrium of
  the fixed topology exists on that path (an equilibrium would need ``f -> 0`` before
  ``l -> 0``); a step in which the item grows is counted (``grew``);
* the residual stays far above the tolerance at every outer step (no stationary point is
  passed).

``W`` itself falls at every outer step whatever the physics: each step minimises ``W`` plus a
regulariser that is zero at the step's start, so it is no evidence. ``f`` counts the
relaxation of everything else in the step too; it is the item's own tension only where the
item dominates what moves, as in the last steps before a collapse. Writes
``collapse_paths.json`` (every outer step of every run, with the resolved scene),
``collapse_paths.md`` and ``collapse_paths.png``; docs/robustness.md shows the table.

Reproduce::

    python experiments/collapse_paths.py --out experiments/results/collapse_paths     # about 40 s on 2 cores
    python experiments/collapse_paths.py --smoke                                     # 3 rings, refinements 1 and 2
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from cryptinfer.benchmark import machine, markdown_table
from cryptinfer.mesh.monolayer import APICAL, BASAL
from cryptinfer.model import face_areas, junction_lengths, junction_ratios
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import simulate

#: (name, scene overrides, refinements)
CASES = (
    ("default pattern, 3 rings", {"tissue.rings": 3}, (1, 2, 3)),
    ("basal ring 0.6, 6 rings", {"tissue.rings": 6, "tension.basal_peak": 0.6}, (1, 2)),
    ("Voronoi seed 0, 6 rings", {"tissue.rings": 6, "tissue.tessellation": "voronoi", "tissue.seed": 0}, (1, 2)),
)
SMOKE = (("default pattern, 3 rings", {"tissue.rings": 3}, (1, 2)),)


def run_case(name: str, overrides: dict, n: int) -> dict:
    """Relax the default scene with ``overrides`` at refinement ``n`` (no continuation) and
    follow its collapsing item. Returns the run's outcome, the item (``what``, ``cells``,
    ``unit`` um or um^2, ``reference`` size, ``cell_radius`` in cell widths), per outer step
    ``energy`` (nN um), ``traction_residual`` (kPa), ``size``, ``ratio`` (size / reference)
    and ``release`` (dW/d size: nN or mN/m, None where the item did not shrink), ``grew``,
    the final report's junctions and faces (``end``) and the resolved scene."""
    scene = default_scene().updated({**overrides, "tissue.refinement": n, "solver.continuation": 0,
                                     "output.vtu": False, "output.png": False})
    steps, xs = [], []

    def record(info):
        steps.append({k: info[k] for k in ("outer", "energy", "traction_residual", "step_max", "newton")})
        xs.append(info["x"].detach().clone())

    t0 = time.perf_counter()
    sim = simulate(scene, callback=record)
    wall = time.perf_counter() - t0
    res, mono = sim.result, sim.mono
    X0 = torch.tensor(np.array(mono.X), dtype=xs[0].dtype)
    q = res.quality
    out = {"case": name, "refinement": n, "success": bool(res.success), "message": res.message,
           "wall_s": wall, "mechanism": q.get("collapse_mechanism", ""), "scene": scene.to_dict(),
           "end": {k: q.get(k) for k in ("min_face_area_ratio", "constricted_cells", "constricted_face_kinds",
                                         "min_junction_ratio", "shrunk_junctions", "shrunk_junction_kinds")}}
    # the item that collapses: the report's first face (extrusion) or junction (intercalation)
    # among the collapsed cells', as collapse_mechanism names them
    cells = set(q.get("collapsed_cells", []))
    if q.get("collapse_mechanism") == "extrusion":
        face = next(f for f, c in zip(q["constricted_faces"], q["constricted_cells"]) if c in cells)
        size0 = float(mono.face_areas_reference[face])
        sizes = [float(face_areas(mono, x)[face]) for x in xs]
        kind = ("apical" if mono.face_kind[face] == APICAL else "basal")
        cell = int(mono.face_cells[face, 0])
        out["item"] = {"what": f"cell {cell}'s {kind} face", "face": int(face), "cells": [cell],
                       "unit": "um^2", "reference": size0}
    else:
        pairs0, kinds0, len0 = junction_lengths(mono, X0)
        named = [(tuple(sorted(p)), k) for p, k in zip(q.get("shrunk_junctions", []), q.get("shrunk_junction_kinds", []))
                 if set(p) & cells]
        if not named:   # converged or no shrunk junction: follow the shortest one at the end
            _, _, r = junction_ratios(mono, xs[-1], X0)
            j = int(np.argmin(r))
        else:
            (c1, c2), kind = named[0]
            kind_id = APICAL if kind == "apical" else BASAL
            j = int(np.nonzero((pairs0[:, 0] == c1) & (pairs0[:, 1] == c2) & (kinds0 == kind_id))[0][0])
        l0 = len0[j]
        sizes = [float(junction_lengths(mono, x)[2][j]) for x in xs]
        cells = [int(c) for c in pairs0[j]]
        out["item"] = {"what": f"{'apical' if kinds0[j] == APICAL else 'basal'} junction {tuple(cells)}",
                       "cells": cells, "unit": "um", "reference": float(l0)}
    # where the item sits: its cells' distance from the axis (cell widths)
    r = np.linalg.norm(np.asarray(mono.cell_centres), axis=1) / mono.width
    out["item"]["cell_radius"] = [float(r[c]) for c in out["item"]["cells"]]
    for s, size in zip(steps, sizes):
        s["size"] = size
        s["ratio"] = size / out["item"]["reference"]
    # energy released per unit of shrinkage between successive outer steps (dW/dl > 0: downhill
    # as the item shrinks); a step in which the item grew is counted apart
    for a, b in zip(steps[:-1], steps[1:]):
        ds = b["size"] - a["size"]
        b["release"] = (b["energy"] - a["energy"]) / ds if ds < 0 else None
    out["steps"] = steps
    out["grew"] = sum(b["size"] > a["size"] for a, b in zip(steps[:-1], steps[1:]))
    return out


def _row(r: dict) -> dict:
    st = r["steps"]
    rel = [s["release"] for s in st if s.get("release") is not None]
    item = r["item"]
    at = lambda k: f"{st[k - 1]['ratio']:.3g}" if k <= len(st) else "-"
    tol = r["scene"]["solver"]["traction_tol_kPa"]
    where = " / ".join(f"{v:.2g}" for v in item["cell_radius"])
    return {"case": r["case"], "n": r["refinement"], "outcome": r["mechanism"] or ("converged" if r["success"] else "failed"),
            "item (cells at r, cell widths)": f"{item['what']} ({where})", "outer steps": len(st),
            "left after outer step 3 / 6 / 9": f"{at(3)} / {at(6)} / {at(9)}", "left at the end": f"{st[-1]['ratio']:.3g}",
            "dW/d(length or area): first; last 3": (f"{rel[0]:.3g}; " + " / ".join(f"{v:.3g}" for v in rel[-3:])
                                                     + (" nN" if item["unit"] == "um" else " mN/m")) if rel else "",
            "grew": r["grew"],
            "residual / tolerance, smallest": f"{min(s['traction_residual'] for s in st) / tol:.3g}",
            "wall (s)": round(r["wall_s"], 1)}


def main(out=None, smoke: bool = False) -> dict:
    torch.set_num_threads(1)
    runs = []
    for name, ov, refs in (SMOKE if smoke else CASES):
        for n in refs:
            r = run_case(name, ov, n)
            runs.append(r)
            print(json.dumps(_row(r)), flush=True)
    rows = [_row(r) for r in runs]
    table = markdown_table(rows, list(rows[0]))
    result = {"machine": machine("float64"), "runs": runs, "table": rows}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "collapse_paths.json").write_text(json.dumps(result, indent=1, default=str))
        (out / "collapse_paths.md").write_text(table + "\n")
        _figure(out / "collapse_paths.png", runs)
    print(table)
    return result


def _figure(path, runs):
    """One panel per case: the collapsing item's fraction left (log) against the outer step,
    one line per refinement."""
    from cryptinfer.plots import _figure as figure
    cases = list(dict.fromkeys(r["case"] for r in runs))
    fig = figure(figsize=(3.2 * len(cases), 3.2))
    for k, case in enumerate(cases):
        ax = fig.add_subplot(1, len(cases), k + 1)
        for r in runs:
            if r["case"] == case:
                st = r["steps"]
                ax.semilogy([s["outer"] for s in st], [s["ratio"] for s in st], marker="o", ms=3,
                            label=f"n = {r['refinement']}: {r['item']['what']}")
        ax.set_title(case, fontsize=9)
        ax.set_xlabel("outer step")
        if k == 0:
            ax.set_ylabel("fraction left (length or area)")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder for collapse_paths.json and .md")
    ap.add_argument("--smoke", action="store_true", help="3 rings at refinements 1 and 2 only")
    a = ap.parse_args()
    main(a.out, a.smoke)
