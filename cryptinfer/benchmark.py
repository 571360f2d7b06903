"""Small helpers shared by the benchmark scripts in ``experiments/``: a markdown table, the
peak resident memory of the current process, a case run in a fresh process, and the JSON
record."""
from __future__ import annotations

import json
import resource
from pathlib import Path

__all__ = ["markdown_table", "machine", "peak_rss_mb", "write_json", "run_fresh"]


def markdown_table(rows, cols) -> str:
    """Markdown table of ``rows`` (dicts) with columns ``cols``; floats to 3 significant
    digits, missing keys as ``None``."""
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in (r.get(c) for c in cols)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine(dtype: str = "float64") -> dict:
    """The machine and versions a benchmark ran on: platform, processor, CPU count, torch
    threads, the dtype, the package versions of :func:`cryptinfer.io.versions` and the date
    (UTC, when the benchmark started: this machine's speed drifts from day to day)."""
    import os
    import platform
    from datetime import datetime, timezone

    import torch

    from .io import versions
    return {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
            "threads": torch.get_num_threads(), "dtype": dtype, **versions(),
            "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MB.

    On Linux ``VmHWM`` of ``/proc/self/status``: ``getrusage``'s ``ru_maxrss`` survives
    ``exec``, so a benchmark child started from a large parent would report the parent's
    peak, not its own. Elsewhere ``ru_maxrss`` (kB on Linux/BSD,
    bytes on macOS).
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import sys
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024.0


def write_json(result: dict, path, script: str | None = None, name: str | None = None,
               smoke: bool = False) -> Path:
    """Write ``result`` as indented JSON to ``path`` (parent folders created); returns the path.

    ``path`` None: ``results/<name>.json`` (``<name>_smoke.json`` for a smoke run) next to
    the benchmark ``script`` (its ``__file__``).
    """
    if path is None:
        path = Path(script).parent / "results" / f"{name}{'_smoke' if smoke else ''}.json"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    return path


def run_fresh(code: str, *args, timeout: float | None = None) -> dict:
    """Run ``code`` with ``python -c code args...`` in a fresh process (one thread:
    ``OMP_NUM_THREADS=1``) and return the JSON object its last line of stdout prints: a
    benchmark case measured with its own peak memory and no warm caches.

    Raises ``RuntimeError`` with the last line of its stderr if it fails or prints no JSON
    (``subprocess.TimeoutExpired`` after ``timeout`` seconds).
    """
    import os
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=dict(os.environ, OMP_NUM_THREADS="1"))
    lines = p.stdout.strip().splitlines()
    try:
        if p.returncode != 0:
            raise ValueError
        return json.loads(lines[-1])
    except (ValueError, IndexError):
        raise RuntimeError((p.stderr.strip().splitlines() or ["no output"])[-1]) from None

