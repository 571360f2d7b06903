"""Render the benchmark tables of docs/benchmarks.md from the committed JSON.

Usage::

    python experiments/render_benchmarks.py            # rewrite docs/benchmarks.md in place
    python experiments/render_benchmarks.py --check    # exit 1 if it is not up to date

Every table and machine line of the page sits under a marker (an HTML comment, invisible
when the page is rendered) that names the JSON it comes from; the lines after a marker, up
to the next blank line, are replaced:

- ``<!-- machine: FILE -->``: one line with the platform, CPU count, versions, torch
  threads, dtype and date that ``FILE`` records;
- ``<!-- table: FILE KEY | COL, COL, ... -->``: a markdown table of the list of row dicts at
  ``KEY`` (a dotted path into the JSON; ``KEY[field=value]`` keeps the rows whose field has
  that value). A column is ``EXPR`` or ``EXPR as HEADER``, where ``EXPR`` is ``name``,
  ``name*S`` (scaled by the number ``S``), ``name+-sd`` or ``name+-sd*S`` (mean +- SD) or
  ``name/ref`` (the value and its ratio to ``ref``, ``"v (r x)"``); floats get 3 significant
  digits;
- ``<!-- text: FILE KEY -->``: the string at ``KEY`` as it is (a table the script wrote).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
MARKER = re.compile(r"^<!-- (machine|table|text): (.*?) -->$")


def _get(data, key: str):
    m = re.fullmatch(r"([\w.]+)(?:\[(\w+)=([^\]]+)\])?", key.strip())
    if m is None:
        raise ValueError(f"bad key {key!r}")
    out = data
    for part in m.group(1).split("."):
        out = out[part]
    if m.group(2):
        out = [r for r in out if str(r.get(m.group(2))) == m.group(3)]
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _cell(row: dict, expr: str) -> str:
    scale = 1.0
    if "*" in expr:
        expr, s = expr.rsplit("*", 1)
        scale = float(s)
    sc = lambda v: v * scale if isinstance(v, (int, float)) and not isinstance(v, bool) and scale != 1.0 else v
    if "+-" in expr:
        a, b = expr.split("+-")
        va, vb = row.get(a), row.get(b)
        return "" if va is None else f"{_fmt(float(sc(va)))} +- {_fmt(float(sc(vb)))}"
    if "/" in expr:
        a, b = expr.split("/")
        va, vb = row.get(a), row.get(b)
        if not isinstance(va, (int, float)) or not isinstance(vb, (int, float)) or vb == 0:
            return _fmt(va)
        return f"{_fmt(sc(va))} ({va / vb:.2g}x)"
    return _fmt(sc(row.get(expr)))


def _table(data, spec: str) -> list[str]:
    key, cols = spec.split("|", 1)
    cols = [c.strip() for c in cols.split(",")]
    exprs = [c.split(" as ", 1)[0].strip() for c in cols]
    heads = [c.split(" as ", 1)[1].strip() if " as " in c else c for c in cols]
    rows = _get(data, key)
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join(_cell(r, e) for e in exprs) + " |" for r in rows]
    return lines


def _machine(data) -> list[str]:
    m = data.get("machine", {})
    date = data.get("date") or m.get("date") or "date not recorded"
    cpus = m.get("cpus", m.get("cpu_count"))
    parts = [m.get("platform", "platform not recorded"), f"{cpus} CPUs",
             *(f"{k} {m[k]}" for k in ("python", "torch", "numpy", "scipy") if k in m),
             f"torch threads {m.get('threads')}", str(m.get("dtype", "")).replace("torch.", ""), date]
    return ["Recorded: " + ", ".join(p for p in parts if p) + "."]


def render(text: str, root: Path = ROOT) -> str:
    """``text`` with every marked block regenerated from its JSON (module docstring)."""
    lines, out, i, cache = text.split("\n"), [], 0, {}
    while i < len(lines):
        out.append(lines[i])
        m = MARKER.match(lines[i].strip())
        i += 1
        if m is None:
            continue
        kind, arg = m.groups()
        file, _, rest = arg.partition(" ")
        if file not in cache:
            cache[file] = json.loads((root / file).read_text())
        data = cache[file]
        if kind == "machine":
            new = _machine(data)
        elif kind == "table":
            new = _table(data, rest)
        else:
            new = str(_get(data, rest)).rstrip("\n").split("\n")
        while i < len(lines) and lines[i].strip():   # the old block, up to a blank line
            i += 1
        out.extend(new)
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="exit 1 if the page is not what the JSON gives")
    ap.add_argument("--doc", default=str(DOC))
    a = ap.parse_args(argv)
    doc = Path(a.doc)
    old = doc.read_text()
    new = render(old)
    if a.check:
        if new != old:
            print(f"{doc} is not up to date with its JSON: run python experiments/render_benchmarks.py", file=sys.stderr)
            return 1
        return 0
    doc.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
