"""Ensembles: many members of one scene with perturbed tension patterns, run in parallel.

Each member is the scene with its ``[tension]`` pattern fields jittered by Gaussian noise of
the standard deviations given (units of the fields: gamma_max, cell widths) and, for a
Voronoi tissue, its own tessellation seed. Member ``i``'s random numbers come from
``numpy.random.SeedSequence(seed).spawn(n)[i]``: the same root seed gives the same members,
whatever the order they run in.

Members run on a :class:`concurrent.futures.Executor`: in this process (``workers = 1``, with
the scene's torch threads), a process pool (``workers > 1``; each member one torch thread), or
a dask.distributed
cluster (``scheduler = "tcp://..."``: ``Client(scheduler).get_executor()``, the optional
``distributed`` package). Each member writes its own directory (``member_000/``, ``member_001/``, ...: the files
of :func:`cryptinfer.scene.run.run_scene` and ``member.json``) as it finishes; a member
whose ``member.json`` exists for the same resolved scene is not run again (resume). A member
that fails or does not converge, or whose worker is lost, is reported with its seed and
message and does not stop the others.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .scene import Scene
from .scene.config import parse_scene

__all__ = ["EnsembleSpec", "members", "run_ensemble", "JITTERABLE"]

log = logging.getLogger(__name__)

#: the pattern fields a member may jitter
JITTERABLE = ("apical_baseline", "apical_peak", "apical_width", "basal_baseline", "basal_peak", "basal_peak_radius",
              "basal_width", "lateral")


@dataclass(frozen=True)
class EnsembleSpec:
    """``n`` members, root ``seed``, and the SD of each jittered ``[tension]`` field (``sd``:
    field -> SD in the field's unit). Jittered values are clipped at a small positive floor
    (1e-3) so that a tension or a width never turns negative."""

    n: int
    seed: int = 0
    sd: dict = field(default_factory=dict)

    def __post_init__(self):
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be an integer >= 1, got {self.n!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        for k, v in self.sd.items():
            if k not in JITTERABLE:
                raise ValueError(f"cannot jitter {k!r}; jitterable fields: {', '.join(JITTERABLE)}")
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"the SD of {k} must be >= 0, got {v!r}")


def members(scene: Scene, spec: EnsembleSpec) -> list[dict]:
    """The members: ``index``, ``seed`` (the member's entropy, for the record), ``overrides``
    (``{"section.key": value}``) and ``scene`` (the member's resolved scene)."""
    out = []
    for i, ss in enumerate(np.random.SeedSequence(spec.seed).spawn(spec.n)):
        rng = np.random.default_rng(ss)
        ov = {}
        for k in JITTERABLE:
            sd = spec.sd.get(k, 0.0)
            if sd > 0:
                ov[f"tension.{k}"] = max(1e-3, float(getattr(scene.tension, k)) + float(rng.normal(0.0, sd)))
        if scene.tissue.tessellation == "voronoi":
            ov["tissue.seed"] = int(rng.integers(0, 2**31 - 1))
        out.append({"index": i, "seed": {"entropy": int(ss.entropy), "spawn_key": [int(k) for k in ss.spawn_key]},
                    "overrides": ov, "scene": scene.updated(ov)})
    return out


def _scene_key(scene: Scene) -> str:
    """A digest of the member's resolved scene: a record is reused only for the same scene."""
    return hashlib.sha256(json.dumps(scene.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _run_member(scene_dict: dict, source: str, out_dir: str, threads: int) -> dict:
    """Run one member in whatever process the executor chose (picklable arguments only)."""
    from .scene.run import run_scene
    t0 = time.perf_counter()
    try:
        scene = parse_scene(scene_dict, source=source).updated({"solver.threads": int(threads)})
        s = run_scene(scene, out_dir)
        return {"ok": bool(s["success"]), "message": s["message"], "wall_time_s": time.perf_counter() - t0,
                "peak_push_kPa": s["peak_push_kPa"], "peak_pull_kPa": s["peak_pull_kPa"],
                **({"indentation_depth_um": s["indentation_depth_um"]} if "indentation_depth_um" in s else {})}
    except Exception as exc:   # a failed member is reported, the others go on
        return {"ok": False, "message": f"{type(exc).__name__}: {exc}", "wall_time_s": time.perf_counter() - t0}


def _executor(workers: int, scheduler: str | None):
    """``(executor, closer)``: None for this process; ``closer()`` releases what it holds."""
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:
            raise ValueError("--scheduler needs the dask.distributed package (pip install distributed)") from None
        try:
            client = Client(scheduler)
        except Exception as exc:
            raise ValueError(f"--scheduler {scheduler!r}: cannot connect ({type(exc).__name__}: {exc})") from None
        ex = client.get_executor()
        return ex, lambda: (ex.shutdown(wait=True), client.close())
    if workers > 1:
        import multiprocessing as mp
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        return ex, lambda: ex.shutdown(wait=True)
    return None, lambda: None


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(u) for k, u in v.items()}
    if isinstance(v, list):
        return [_json_safe(u) for u in v]
    return v


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_json_safe(obj), indent=2))
    os.replace(tmp, path)


def run_ensemble(scene: Scene, spec: EnsembleSpec, out_dir, workers: int = 1, scheduler: str | None = None,
                 progress=None) -> dict:
    """Run the members of ``spec`` on ``scene`` into ``out_dir`` (module docstring).

    ``progress``: called with one line per finished member. Returns the ensemble record,
    also written as ``out_dir/ensemble.json``: the spec, per member its index, seed,
    overrides, status and observables (peak push and pull in kPa, indentation on a gel),
    and the mean and SD of the observables over the members that converged.
    """
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mem = members(scene, spec)
    done, todo = {}, []
    for m in mem:
        m["key"] = _scene_key(m["scene"])
        f = out / f"member_{m['index']:03d}" / "member.json"
        if f.is_file():
            try:
                rec = json.loads(f.read_text())
            except (OSError, ValueError):
                rec = {}
            if rec.get("scene_key") == m["key"]:
                done[m["index"]] = rec
                continue
        todo.append(m)
    if done and progress:
        progress(f"resuming: {len(done)} of {len(mem)} members already done")
    ex, close = _executor(workers, scheduler)
    t0 = time.perf_counter()

    def finish(m, r):
        rec = {"index": m["index"], "seed": m["seed"], "overrides": m["overrides"], "scene_key": m["key"], **r}
        d = out / f"member_{m['index']:03d}"
        d.mkdir(exist_ok=True)
        _write_json(d / "member.json", rec)
        done[m["index"]] = rec
        if progress:
            progress(f"member {len(done)}/{len(mem)} (index {m['index']}): "
                     + ("converged" if r["ok"] else f"FAILED: {r['message']}") + f" in {r['wall_time_s']:.1f} s")

    args = [(m, (m["scene"].to_dict(), f"{scene.source} member {m['index']}", str(out / f"member_{m['index']:03d}"),
                 1 if ex is not None else scene.solver.threads)) for m in todo]
    if ex is None:
        for m, a in args:
            finish(m, _run_member(*a))
    else:
        try:
            futs = {ex.submit(_run_member, *a): m for m, a in args}
            for fut in as_completed(futs):
                try:
                    r = fut.result()
                except Exception as exc:   # a worker lost or killed: that member failed, the others go on
                    r = {"ok": False, "message": f"worker failed: {type(exc).__name__}: {exc}", "wall_time_s": 0.0}
                finish(futs[fut], r)
        finally:
            close()
    recs = [done[i] for i in sorted(done)]
    ok = [r for r in recs if r["ok"]]
    stats = {}
    for k in ("peak_push_kPa", "peak_pull_kPa", "indentation_depth_um"):
        v = np.array([r[k] for r in ok if k in r])
        if v.size:
            stats[k] = {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
                        "n": int(v.size)}
    result = {"spec": asdict(spec), "n_members": len(mem), "n_converged": len(ok), "members": recs,
              "observables": stats, "scene": scene.to_dict(), "workers": int(workers), "scheduler": scheduler,
              "wall_time_s": time.perf_counter() - t0}
    _write_json(out / "ensemble.json", result)
    return result
