"""Ensembles: many members of one scene with perturbed tension patterns, run in parallel.

An :class:`EnsembleSpec` (from the command line, or a scene's ``[ensemble]`` section)
declares the perturbations of each member:

* jittered ``[tension]`` pattern fields: Gaussian noise of the standard deviations given
  (units of the fields: gamma_max, cell widths), clipped at a floor of 1e-3;
* per-cell multiplicative tension noise: every tension of cell ``c`` scaled by
  ``max(0.05, 1 + cv xi_c)``, ``xi_c`` standard normal (``[tension] cell_noise_cv`` and
  ``cell_noise_seed`` of the member's scene);
* for a Voronoi tissue, its own tessellation seed;
* a sweep over one scene key: each value runs the same ``n`` members, with the same random
  numbers (common random numbers), so that the differences between values are the
  parameter's and not the draw's.

Member ``i``'s random numbers come from ``numpy.random.SeedSequence(seed).spawn(n)[i]``: the
same root seed gives the same members, whatever the order they run in.

Members run on a :class:`concurrent.futures.Executor`: in this process (``workers = 1``, with
the scene's torch threads), a process pool (``workers > 1``; each member one torch thread, so
workers x threads <= cores), or a dask.distributed cluster (``scheduler = "tcp://..."``:
``Client(scheduler).get_executor()``, the optional ``distributed`` package), which is how a
lab goes past one machine. Each member writes its own directory (``member_000/``,
``member_001/``, ...: the files of :func:`cryptinfer.scene.run.run_scene` and
``member.json``) as it finishes; a member whose ``member.json`` exists for the same resolved
scene is not run again (resume). A member that fails or does not converge, or whose worker
is lost, is reported with its seed and message and does not stop the others. The ensemble
writes ``ensemble.json``, ``ensemble.h5`` (per-member observables and profiles, with the mean
and SD of each group) and ``ensemble.png`` (the profiles with their mean +- SD band).
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .scene import Scene
from .scene.config import JITTERABLE, parse_scene

__all__ = ["EnsembleSpec", "members", "run_ensemble", "JITTERABLE", "OBSERVABLES", "sign_change_radius"]

log = logging.getLogger(__name__)

#: keys a sweep may not set: each member sets them itself
_NOT_SWEPT = ("solver.threads", "tissue.seed", "tension.cell_noise_seed", "tension.cell_noise_cv")

#: per-member observables (units in the names): peak push and pull of the filtered normal
#: traction, the indentation depth on a gel, the radius where the profile turns from push to pull
OBSERVABLES = ("peak_push_kPa", "peak_pull_kPa", "indentation_depth_um", "sign_change_um")


@dataclass(frozen=True)
class EnsembleSpec:
    """``n`` members, root ``seed``; ``sd``: ``[tension]`` field -> SD (the field's unit);
    ``cell_cv``: coefficient of variation of the per-cell tension factor (0: off);
    ``sweep``: ``(key, values)`` with ``key`` a ``"section.key"`` of the scene (each value
    runs the ``n`` members) or None."""

    n: int
    seed: int = 0
    sd: dict = field(default_factory=dict)
    cell_cv: float = 0.0
    sweep: tuple | None = None

    def __post_init__(self):
        if isinstance(self.n, bool) or int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be an integer >= 1, got {self.n!r}")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        for k, v in self.sd.items():
            if k not in JITTERABLE:
                raise ValueError(f"cannot jitter {k!r}; jitterable fields: {', '.join(JITTERABLE)}")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"the SD of {k} must be a number >= 0, got {v!r}")
        if not (isinstance(self.cell_cv, (int, float)) and math.isfinite(self.cell_cv) and 0 <= self.cell_cv < 1):
            raise ValueError(f"cell_cv must be a number in [0, 1), got {self.cell_cv!r}")
        if self.sweep is not None:
            key, values = self.sweep
            if not isinstance(key, str) or "." not in key:
                raise ValueError(f"the sweep key must be 'section.key', got {key!r}")
            if not len(values):
                raise ValueError(f"the sweep over {key} has no values")
            sec, _, field_ = key.partition(".")
            if sec in ("cut", "ensemble") or key in _NOT_SWEPT:
                raise ValueError(f"cannot sweep {key}: each member sets it itself (seeds, threads) or it is not a "
                                 f"physics key")
            if sec == "tension" and field_ in self.sd:
                raise ValueError(f"cannot both jitter and sweep {field_}: the sweep would replace the jitter")
            object.__setattr__(self, "sweep", (key, tuple(values)))

    @property
    def n_runs(self) -> int:
        return self.n * (len(self.sweep[1]) if self.sweep else 1)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sweep"] = None if self.sweep is None else {"key": self.sweep[0], "values": list(self.sweep[1])}
        return d

    @classmethod
    def from_scene(cls, scene: Scene, **override) -> "EnsembleSpec":
        """The spec of a scene's ``[ensemble]`` section, with ``override`` (None: keep)."""
        e = scene.ensemble
        kw = {} if e is None else {"n": e.n, "seed": e.seed, "sd": dict(e.sd), "cell_cv": e.cell_cv,
                                   "sweep": None if e.sweep_key is None else (e.sweep_key, tuple(e.sweep_values))}
        kw.update({k: v for k, v in override.items() if v is not None})
        if "n" not in kw:
            raise ValueError("give the number of members (--n, or [ensemble] n in the scene)")
        return cls(**kw)


def members(scene: Scene, spec: EnsembleSpec) -> list[dict]:
    """The members: ``index``, ``seed`` (the member's entropy and spawn key, for the record),
    ``sweep_value`` (or None), ``overrides`` (``{"section.key": value}``) and ``scene`` (the
    member's resolved scene, without an ``[ensemble]`` section).

    Raises :class:`~cryptinfer.scene.SceneError` if a sweep value or a jittered value is not
    valid for the scene."""
    base = scene.without_ensemble()
    if spec.sd and scene.tension.source != "parametric":
        from .scene import SceneError
        raise SceneError(f"{scene.source}: jittered fields ({', '.join(spec.sd)}) need [tension] source = "
                         f"'parametric'; a measured profile has no pattern fields")
    draws = []
    for ss in np.random.SeedSequence(spec.seed).spawn(spec.n):
        rng = np.random.default_rng(ss)
        ov = {}
        for k in JITTERABLE:
            sd = spec.sd.get(k, 0.0)
            if sd > 0:
                ov[f"tension.{k}"] = max(1e-3, float(getattr(scene.tension, k)) + float(rng.normal(0.0, sd)))
        if spec.cell_cv > 0:
            ov["tension.cell_noise_cv"] = float(spec.cell_cv)
            ov["tension.cell_noise_seed"] = int(rng.integers(0, 2**31 - 1))
        if scene.tissue.tessellation == "voronoi":
            ov["tissue.seed"] = int(rng.integers(0, 2**31 - 1))
        draws.append(({"entropy": int(ss.entropy), "spawn_key": [int(k) for k in ss.spawn_key]}, ov))
    values = spec.sweep[1] if spec.sweep else (None,)
    out = []
    for j, v in enumerate(values):
        for i, (seed, ov) in enumerate(draws):
            o = dict(ov)
            if v is not None:
                o[spec.sweep[0]] = v
            out.append({"index": j * spec.n + i, "member": i, "seed": seed, "sweep_value": v, "overrides": o,
                        "scene": base.updated(o)})
    return out


def sign_change_radius(r, t) -> float:
    """The first radius (um) where the profile ``t`` (kPa) at ``r`` (um) turns from pushing
    (> 0) to pulling (< 0), linearly interpolated; NaN if it does not."""
    r, t = np.asarray(r, float), np.asarray(t, float)
    ok = np.isfinite(t)
    r, t = r[ok], t[ok]
    k = np.nonzero((t[:-1] > 0) & (t[1:] <= 0))[0]
    if not len(k):
        return float("nan")
    i = int(k[0])
    return float(r[i] + t[i] / (t[i] - t[i + 1]) * (r[i + 1] - r[i]))


def _scene_key(scene: Scene) -> str:
    """A digest of the member's resolved scene: a record is reused only for the same scene."""
    return hashlib.sha256(json.dumps(scene.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _run_member(scene_dict: dict, source: str, out_dir: str, threads: int) -> dict:
    """Run one member in whatever process the executor chose (picklable arguments only)."""
    import torch

    from .scene.run import run_scene
    t0 = time.perf_counter()
    try:
        scene = parse_scene(scene_dict, source=source).updated({"solver.threads": int(threads)})
        torch.set_num_threads(int(threads))   # this member's process: the worker owns its threads
        s = run_scene(scene, out_dir)
        rec = {"ok": bool(s["success"]), "message": s["message"], "wall_time_s": time.perf_counter() - t0,
               "peak_push_kPa": s["peak_push_kPa"], "peak_pull_kPa": s["peak_pull_kPa"]}
        if "indentation_depth_um" in s:
            rec["indentation_depth_um"] = s["indentation_depth_um"]
        import h5py
        with h5py.File(Path(out_dir) / "crypt.h5", "r") as f:
            r, t = f["traction/profile/r_centres"][()], f["traction/profile/mean"][()]
        rec.update({"profile_r_um": [float(v) for v in r], "profile_kPa": [float(v) for v in t],
                    "sign_change_um": sign_change_radius(r, t)})
        return rec
    except Exception as exc:   # a failed member is reported, the others go on
        return {"ok": False, "message": f"{type(exc).__name__}: {exc}", "wall_time_s": time.perf_counter() - t0}


def _executor(workers: int, scheduler: str | None):
    """``(executor, closer, slots)``: None for this process; ``closer()`` releases what it
    holds; ``slots()`` the members it runs at once (a cluster's worker threads, now)."""
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:
            raise ValueError("--scheduler needs the dask.distributed package (pip install distributed)") from None
        try:
            client = Client(scheduler, timeout="20s")
        except Exception as exc:
            raise ValueError(f"--scheduler {scheduler!r}: cannot connect ({type(exc).__name__}: {exc})") from None
        ex = client.get_executor(pure=False)
        slots = lambda: max(1, sum(client.nthreads().values()))   # workers may join while it runs
        return ex, lambda: (ex.shutdown(wait=True), client.close()), slots
    if workers > 1:
        import multiprocessing as mp
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        return ex, lambda: ex.shutdown(wait=True), lambda: workers
    return None, lambda: None, lambda: 1


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(u) for k, u in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(u) for u in v]
    return v


def _write_json(path: Path, obj) -> None:
    """Atomic, strict JSON (NaN and inf as null)."""
    from .io import write_json_atomic
    write_json_atomic(path, _json_safe(obj))


def _stats(values) -> dict:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if not v.size:
        return {"mean": float("nan"), "sd": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"), "n": int(v.size)}


def _groups(recs: list[dict], spec: EnsembleSpec) -> list[dict]:
    """Per sweep value (one group without a sweep): the observables' mean, SD and count over
    the converged members, and their profiles on the first converged member's radii."""
    values = spec.sweep[1] if spec.sweep else (None,)
    out = []
    for v in values:
        g = [r for r in recs if r.get("sweep_value") == v]
        ok = [r for r in g if r["ok"]]
        grp = {"sweep_value": v, "n_members": len(g), "n_converged": len(ok),
               "observables": {k: _stats([r.get(k) for r in ok]) for k in OBSERVABLES if any(k in r for r in ok)}}
        prof = [r for r in ok if "profile_r_um" in r]
        if prof:
            arr = lambda v: np.array([np.nan if u is None else u for u in v], float)   # JSON null = NaN
            rr = arr(prof[0]["profile_r_um"])
            P = np.stack([np.interp(rr, arr(r["profile_r_um"]), arr(r["profile_kPa"]), left=np.nan, right=np.nan)
                          for r in prof])
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)   # radii no member reaches stay NaN
                mean = np.nanmean(P, 0)
                sd = np.nanstd(P, 0, ddof=1) if len(P) > 1 else np.full(len(rr), np.nan)
            grp["profile"] = {"r_um": rr.tolist(), "members": [r["index"] for r in prof], "kPa": P.tolist(),
                              "mean_kPa": mean.tolist(), "sd_kPa": sd.tolist()}
        out.append(grp)
    return out


def _write_h5(path: Path, result: dict) -> None:
    from .h5io import atomic_h5, write_dataset
    recs = result["members"]
    with atomic_h5(path) as f:
        f.attrs["format"] = "cryptinfer-ensemble"
        f.attrs["n_members"] = result["n_members"]
        f.attrs["n_converged"] = result["n_converged"]
        f.attrs["spec"] = json.dumps(_json_safe(result["spec"]))
        f.attrs["scene"] = json.dumps(result["scene"])
        write_dataset(f, "members/index", np.array([r["index"] for r in recs], np.int64), "1")
        write_dataset(f, "members/converged", np.array([bool(r["ok"]) for r in recs]), "1")
        sv = [r.get("sweep_value") for r in recs]
        if result["spec"]["sweep"] is not None:
            d = write_dataset(f, "members/sweep_value", np.array([np.nan if v is None else float(v) for v in sv]),
                              None)   # the swept key's own unit (attribute key)
            d.attrs["key"] = result["spec"]["sweep"]["key"]
        for k in OBSERVABLES:
            if any(k in r for r in recs):
                write_dataset(f, f"members/{k}", np.array([r.get(k, np.nan) if r.get(k) is not None else np.nan
                                                           for r in recs], float), k.rsplit("_", 1)[-1])
        write_dataset(f, "members/message", np.array([r["message"] for r in recs], dtype=str), None, text=True)
        for j, g in enumerate(result["groups"]):
            gg = f.create_group(f"groups/{j:03d}")
            if g["sweep_value"] is not None:
                gg.attrs["sweep_value"] = float(g["sweep_value"])
            gg.attrs["n_members"], gg.attrs["n_converged"] = g["n_members"], g["n_converged"]
            for k, s in g["observables"].items():
                gg.attrs[f"{k}_mean"], gg.attrs[f"{k}_sd"], gg.attrs[f"{k}_n"] = s["mean"], s["sd"], s["n"]
            if "profile" in g:
                p = g["profile"]
                for name, unit in (("r_um", "um"), ("kPa", "kPa"), ("mean_kPa", "kPa"), ("sd_kPa", "kPa")):
                    write_dataset(gg, f"profile/{name}", np.asarray(p[name], float), unit)
                write_dataset(gg, "profile/members", np.asarray(p["members"], np.int64), "1")


def _figure(path: Path, result: dict) -> None:
    from .io import atomic_path
    from .plots import _figure as figure, have_matplotlib
    if not have_matplotlib():
        return
    groups = [g for g in result["groups"] if "profile" in g]
    if not groups:
        return
    fig = figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    key = result["spec"]["sweep"]["key"] if result["spec"]["sweep"] else None
    for j, g in enumerate(groups):
        p = g["profile"]
        r, P = np.asarray(p["r_um"]), 1e3 * np.asarray(p["kPa"])
        mu, sd = 1e3 * np.asarray(p["mean_kPa"]), 1e3 * np.asarray(p["sd_kPa"])
        c = f"C{j % 10}"
        for row in P:
            ax.plot(r, row, color=c, lw=0.5, alpha=0.35)
        label = (f"{key} = {g['sweep_value']:g}: " if key else "") + f"mean +- SD, n = {g['n_converged']}"
        ax.plot(r, mu, color=c, lw=2, label=label)
        ax.fill_between(r, mu - sd, mu + sd, color=c, alpha=0.2)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("r (um)")
    ax.set_ylabel("normal traction (Pa), + = pushing")
    ax.set_title(f"ensemble: {result['n_converged']} of {result['n_members']} members converged", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")


def _progress_bar(total: int, initial: int):
    """A tqdm bar across members on a terminal (None elsewhere, or without tqdm)."""
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, unit="member", desc="ensemble", disable=None, leave=False)


def run_ensemble(scene: Scene, spec: EnsembleSpec, out_dir, workers: int = 1, scheduler: str | None = None,
                 progress=None, bar: bool = False) -> dict:
    """Run the members of ``spec`` on ``scene`` into ``out_dir`` (module docstring).

    ``progress``: called with one line per finished member; ``bar``: a tqdm progress bar on
    a terminal. Returns the ensemble record, also written as ``out_dir/ensemble.json``: the
    spec, per member its index, seed, sweep value, overrides, status, observables
    (:data:`OBSERVABLES`) and profile, and per group (sweep value) the mean, SD and number
    of converged members of each observable and of the profile.
    """
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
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
            lost = not rec.get("ok") and str(rec.get("message", "")).startswith(("worker failed", "not run"))
            if rec.get("scene_key") == m["key"] and not lost:   # a member lost with its worker runs again
                done[m["index"]] = rec
                continue
        todo.append(m)
    if done and progress:
        progress(f"resuming: {len(done)} of {len(mem)} members already done")
    pbar = _progress_bar(len(mem), len(done)) if bar else None
    ex, close, slots = _executor(workers, scheduler)
    t0 = time.perf_counter()

    def finish(m, r):
        rec = {"index": m["index"], "member": m["member"], "seed": m["seed"], "sweep_value": m["sweep_value"],
               "overrides": m["overrides"], "scene_key": m["key"], **r}
        d = out / f"member_{m['index']:03d}"
        d.mkdir(exist_ok=True)
        _write_json(d / "member.json", rec)
        done[m["index"]] = rec
        line = (f"member {len(done)}/{len(mem)} (index {m['index']}): "
                + ("converged" if r["ok"] else f"FAILED: {r['message']}") + f" in {r['wall_time_s']:.1f} s")
        if pbar is not None:
            pbar.update(1)
        if progress and (pbar is None or pbar.disable):
            progress(line)
        elif progress:
            pbar.write("  " + line)   # above the bar

    args = [(m, (m["scene"].to_dict(), f"{scene.source} member {m['index']}", str(out / f"member_{m['index']:03d}"),
                 1 if ex is not None else scene.solver.threads)) for m in todo]
    try:
        if ex is None:
            for m, a in args:
                finish(m, _run_member(*a))
        else:
            # a window of one member per worker slot in flight: a scheduler that places every
            # task up front (dask) would otherwise balance unknown durations badly
            queue, futs = list(args), {}
            while queue or futs:
                try:
                    while queue and len(futs) < slots():
                        m, a = queue[0]
                        futs[ex.submit(_run_member, *a)] = m
                        queue.pop(0)
                except Exception as exc:   # the executor itself broke (a pool whose worker died)
                    for m, _ in queue:
                        finish(m, {"ok": False, "message": f"not run: the executor failed ({type(exc).__name__}: "
                                                          f"{exc}); rerun to resume", "wall_time_s": 0.0})
                    queue = []
                if not futs:
                    break
                finished, _ = wait(list(futs), return_when=FIRST_COMPLETED)
                for fut in finished:
                    m = futs.pop(fut)
                    try:
                        r = fut.result()
                    except Exception as exc:   # a worker lost or killed: that member failed, the others go on
                        r = {"ok": False, "message": f"worker failed: {type(exc).__name__}: {exc}", "wall_time_s": 0.0}
                    finish(m, r)
    finally:
        close()
        if pbar is not None:
            pbar.close()
    recs = [done[i] for i in sorted(done)]
    ok = [r for r in recs if r["ok"]]
    groups = _groups(recs, spec)
    result = {"spec": spec.to_dict(), "n_members": len(mem), "n_converged": len(ok), "members": recs,
              "observables": groups[0]["observables"] if len(groups) == 1 else
              {k: _stats([r.get(k) for r in ok]) for k in OBSERVABLES if any(k in r for r in ok)},
              "groups": groups, "scene": scene.to_dict(), "workers": int(workers), "scheduler": scheduler,
              "wall_time_s": time.perf_counter() - t0}
    _write_json(out / "ensemble.json", result)
    _write_h5(out / "ensemble.h5", result)
    try:
        _figure(out / "ensemble.png", result)
    except Exception as exc:   # a figure is a convenience; the records are written
        log.warning("ensemble.png not written: %s", exc)
    return result
