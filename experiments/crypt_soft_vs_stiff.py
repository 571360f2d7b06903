"""The default crypt on a soft and on a stiff neo-Hookean gel, next to the rigid substrate
(docs/physics.md §5, §8).

The crypt of ``cryptinfer/scenes/default.toml`` (gamma_max = 4.6 mN/m, cells 6 x 18 um) is
relaxed on the rigid substrate, then bonded to a gel block (30 um thick, nu = 0.45,
``[substrate]`` defaults) stress-free in that state and relaxed jointly, for a soft and a
stiff gel. The tissue's physical scale enters through ``gamma_max / (E * cell width)``
(0.77 for E = 1 kPa, 0.077 for 10 kPa). Outputs: indentation depth, normal and radial
traction profiles side by side (figure and table), and per gel the full scene output.

Reproduce::

    python experiments/crypt_soft_vs_stiff.py --out experiments/results/soft_vs_stiff
    python experiments/crypt_soft_vs_stiff.py --refinement 1    # about 4x faster
    python experiments/crypt_soft_vs_stiff.py --smoke            # 19 cells (tests)
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from cryptinfer.archive import read_archive
from cryptinfer.scene import default_scene
from cryptinfer.scene.run import run_scene, simulate


def _profile(sim, key="profile"):
    p = getattr(sim, key)
    return {k: np.asarray(p[k].detach().cpu() if hasattr(p[k], "detach") else p[k]).tolist()
            for k in ("r_centres", "mean", "std")}


def main(out: str | Path = "experiments/results/soft_vs_stiff", soft_kPa: float = 1.0, stiff_kPa: float = 10.0,
         refinement: int | None = None, smoke: bool = False) -> dict:
    """Run rigid, soft and stiff; write ``soft/``, ``stiff/`` scene outputs, ``table.md``,
    ``soft_vs_stiff.json`` and (with matplotlib) ``soft_vs_stiff.png`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ov = ({"tissue.rings": 2, "tissue.refinement": 1, "substrate.thickness_um": 20.0, "substrate.layers": 3, "substrate.rim": "rollers"}
          if smoke else {})
    if refinement is not None:
        ov["tissue.refinement"] = refinement
    base = default_scene().updated(ov) if ov else default_scene()
    rigid = simulate(base.updated({"output.png": False}))
    rows, sims = [], {"rigid": rigid}
    rows.append({"substrate": "rigid", "E_kPa": float("inf"), "indentation_um": 0.0,
                 "peak_push_kPa": float(rigid.profile["mean"].nan_to_num(-1e9).max()),
                 "outer": int(rigid.result.n_outer), "newton": int(rigid.result.nit),
                 "wall_s": float(rigid.result.wall_time)})
    for name, E in (("soft", soft_kPa), ("stiff", stiff_kPa)):
        scene = base.updated({"substrate.kind": "neo-hookean", "substrate.E_kPa": E})
        summary = run_scene(scene, out / name, rigid_start=rigid.result)  # the rigid run is the start
        a = read_archive(out / name / "crypt.h5")
        g = a["gel"]
        sims[name] = {"normal": g["profiles"]["normal_traction"], "radial": g["profiles"]["radial_traction"],
                      "indentation": g["profiles"]["indentation"]}
        rows.append({"substrate": name, "E_kPa": E, "indentation_um": summary["indentation_depth_um"],
                     "max_uplift_um": summary["max_uplift_um"],
                     "peak_push_kPa": float(np.nanmax(g["profiles"]["normal_traction"]["mean"])),
                     "peak_radial_kPa": summary["peak_radial_traction_kPa"], "gel_tets": summary["gel_tetrahedra"],
                     "outer": summary["outer_steps"], "newton": summary["newton_steps"], "wall_s": summary["wall_time_s"],
                     "success": summary["success"]})
    hdr = "| substrate | E (kPa) | indentation (um) | peak push (kPa) | outer | Newton | wall (s) |"
    lines = [hdr, "|" + "---|" * 7]
    for r in rows:
        lines.append(f"| {r['substrate']} | {r['E_kPa']:g} | {r['indentation_um']:.3f} | {r['peak_push_kPa']:.4f} | "
                     f"{r['outer']} | {r['newton']} | {r['wall_s']:.1f} |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    result = {"rows": rows, "rigid_profile": _profile(rigid),
              "profiles": {k: {q: {kk: np.asarray(v[kk]).tolist() for kk in ("r_centres", "mean", "std")}
                               for q, v in sims[k].items()} for k in ("soft", "stiff")},
              "config": base.to_dict(), "units": {"traction": "kPa", "length": "um"}}
    (out / "soft_vs_stiff.json").write_text(json.dumps(result, indent=2))
    from cryptinfer.plots import have_matplotlib
    if have_matplotlib():
        _figure(out / "soft_vs_stiff.png", result)
    return result


def _figure(path, result):
    from cryptinfer.plots import _figure as figure
    fig = figure(figsize=(12, 3.8), layout="constrained")
    a1, a2, a3 = fig.subplots(1, 3)
    rp = result["rigid_profile"]
    a1.plot(rp["r_centres"], rp["mean"], "k--o", ms=3, label="rigid")
    for k, c in (("soft", "C3"), ("stiff", "C0")):
        p = result["profiles"][k]
        E = next(r["E_kPa"] for r in result["rows"] if r["substrate"] == k)
        a1.plot(p["normal"]["r_centres"], p["normal"]["mean"], "-o", color=c, ms=3, label=f"{k} (E = {E:g} kPa)")
        a2.plot(p["radial"]["r_centres"], p["radial"]["mean"], "-o", color=c, ms=3, label=k)
        a3.plot(p["indentation"]["r_centres"], p["indentation"]["mean"], "-o", color=c, ms=3, label=k)
    for a, yl in ((a1, "normal traction (kPa), + into gel"), (a2, "radial traction (kPa), + outward"),
                  (a3, "u_z of the gel surface (um)")):
        a.axhline(0.0, color="k", lw=0.6)
        a.set_xlabel("r (um)")
        a.set_ylabel(yl)
        a.legend(fontsize="small")
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="experiments/results/soft_vs_stiff")
    ap.add_argument("--soft", type=float, default=1.0, help="soft gel E (kPa)")
    ap.add_argument("--stiff", type=float, default=10.0, help="stiff gel E (kPa)")
    ap.add_argument("--refinement", type=int, default=None)
    ap.add_argument("--smoke", action="store_true")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    res = main(a.out, a.soft, a.stiff, a.refinement, a.smoke)
    print((Path(a.out) / "table.md").read_text())
