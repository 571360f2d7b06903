"""Text in and out: the one reader of the package's text tables (measured tension profiles of
scenes, traction files of ``cryptinfer msm`` and ``cryptinfer fit``) and docstrings as help.

The rule, the same for every table:

* UTF-8, with or without a byte-order mark (Excel's "CSV UTF-8"); LF, CRLF or CR line ends;
* blank lines are skipped; lines starting with ``#`` are comments, and ``# key: value`` (or
  ``# key = value``) comments are metadata (keys lower-cased, spaces as ``_``);
* the delimiter is decided by the first non-comment line: a comma if it has one, else a
  semicolon if it has one, else a tab, else runs of spaces; the decimal separator is always
  ``.`` (a semicolon file from a locale with decimal commas must be converted);
* in comma, semicolon and tab tables quoted fields (``"radius"``) are unquoted; every field
  is stripped of spaces;
* the first non-comment line is a header when one of its fields is not a number and
  contains a letter.

Errors are :class:`TableError` with the 1-based line number where one applies; each reader
turns them into its own error type with the file's name.
"""
from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field

__all__ = ["TableError", "TextTable", "read_text_table", "is_number", "help_text"]

_META = re.compile(r"^\s*#\s*([A-Za-z_][A-Za-z0-9_ ]*?)\s*[:=]\s*(.+?)\s*$")


def help_text(doc: str) -> str:
    """A docstring as command-line help: reST literals (````x````) and roles
    (``:func:`x```) as plain text."""
    doc = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", doc or "")
    return doc.replace("``", "")


class TableError(ValueError):
    """A text table that cannot be read; ``line`` is the 1-based line (None: the whole file)."""

    def __init__(self, message: str, line: int | None = None):
        super().__init__(message)
        self.line = line


@dataclass(frozen=True)
class TextTable:
    """``meta`` {key: value} from ``# key: value`` lines; ``header`` (line, fields) or None;
    ``rows`` [(line, fields)] of the data lines; ``delimiter`` "," ";" "\\t" or None (spaces)."""

    meta: dict = field(default_factory=dict)
    header: tuple | None = None
    rows: list = field(default_factory=list)
    delimiter: str | None = None


def is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _split(line: str, delim: str | None) -> list[str]:
    if delim is None:
        return line.split()
    return [f.strip() for f in next(csv.reader([line], delimiter=delim, skipinitialspace=True))]


def read_text_table(path) -> TextTable:
    """Read ``path`` by the module's rule. Raises :class:`TableError` if it cannot be read or
    holds neither a header nor a data row."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            text = fh.read()
    except UnicodeDecodeError as e:
        raise TableError(f"not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8 CSV") from None
    except OSError as e:
        raise TableError(f"cannot read the file: {e.strerror or e}") from None
    meta, header, rows, delim = {}, None, [], None
    text = text.replace("\r\n", "\n").replace("\r", "\n")   # LF, CRLF or CR line ends
    for ln, line in enumerate(text.split("\n"), 1):   # (str.splitlines also splits on \x1c, \x85, ...)
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = _META.match(s)
            if m:
                meta[m.group(1).strip().lower().replace(" ", "_")] = m.group(2)
            continue
        if delim is None and not rows and header is None:
            delim = "," if "," in s else ";" if ";" in s else "\t" if "\t" in s else None
        try:
            fields = _split(s, delim)
        except csv.Error as e:   # a NUL byte, an unterminated quote
            raise TableError(f"cannot split into fields: {e}", line=ln) from None
        if header is None and not rows and any(re.search(r"[A-Za-df-z_]", f) and not is_number(f) for f in fields):
            header = (ln, fields)
            continue
        rows.append((ln, fields))
    if header is None and not rows:
        raise TableError("the file is empty: no header and no data rows")
    return TextTable(meta=meta, header=header, rows=rows, delimiter=delim)
