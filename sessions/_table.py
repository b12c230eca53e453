"""CSV tables of a session: append-and-flush writing, tolerant typed reading.

Every row is one line ending in ``\\n`` (values never hold a newline), written
with one ``write`` and flushed at once, so a killed process loses at most the
row it was writing, and leaves it as a last line without its ``\\n``: the
reader reports that line as truncated and ignores it.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd

from rigcore.errors import SessionError
from sessions._files import atomic_write_bytes
from sessions.problems import Problem
from sessions.schema import FLAG_RE, Column, split_flags

_BOOL_TEXT = {"true": True, "false": False, "True": True, "False": False, "1": True, "0": False}
_FORBIDDEN = ("\n", "\r", "\x00")
_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


# =========================================================================== writing


def format_cell(col: Column, value: Any) -> str:
    """CSV text of ``value`` in column ``col`` (see :mod:`sessions.schema` for the kinds).

    Raises ValueError naming the column when the value does not fit its kind.
    """
    kind = col.kind
    if value is None:
        value = col.default
    if kind == "auto":
        if isinstance(value, (bool, np.bool_)):
            kind = "bool"
        elif isinstance(value, (int, np.integer)):
            kind = "int"
        elif isinstance(value, (float, np.floating)):
            kind = "float"
        else:
            kind = "str"
    try:
        if kind == "float":
            if isinstance(value, str):
                raise TypeError
            f = float(value)
            return "" if math.isnan(f) else repr(f)
        if kind == "int":
            if isinstance(value, (bool, np.bool_)):
                raise TypeError
            if isinstance(value, (float, np.floating)) and float(value).is_integer():
                value = int(value)
            if not isinstance(value, (int, np.integer)):
                raise TypeError
            if not _INT64_MIN <= int(value) <= _INT64_MAX:
                raise ValueError(f"column {col.name!r}: {value} does not fit a 64-bit integer")
            return str(int(value))
        if kind == "bool":
            if isinstance(value, (bool, np.bool_)) or (
                isinstance(value, (int, np.integer)) and value in (0, 1)
            ):
                return "true" if value else "false"
            raise TypeError
        if kind == "flags":
            parts = split_flags(value) if isinstance(value, str) else [str(p) for p in value]
            for p in parts:
                if not FLAG_RE.match(p):
                    raise ValueError(
                        f"column {col.name!r}: flag {p!r} must be letters, digits, '_', '-' or '.'"
                    )
            return ";".join(parts)
        if not isinstance(value, str):
            raise TypeError
    except (TypeError, OverflowError):
        raise ValueError(
            f"column {col.name!r} holds {col.kind} values, got {type(value).__name__} {value!r}"
        ) from None
    if any(c in value for c in _FORBIDDEN):
        raise ValueError(f"column {col.name!r}: text may not contain newlines or NUL, got {value!r}")
    if "," in value or '"' in value:
        return '"' + value.replace('"', '""') + '"'
    return value


def format_row(columns: Sequence[Column], row: Mapping[str, Any], what: str) -> str:
    """One CSV line (with its ``\\n``) of ``row``; unknown or missing required keys raise ValueError."""
    names = {c.name for c in columns}
    unknown = [k for k in row if k not in names]
    if unknown:
        raise ValueError(
            f"{what}: unknown column(s) {unknown}; the declared columns are "
            f"{', '.join(c.name for c in columns)}"
        )
    missing = [c.name for c in columns if c.required and row.get(c.name) is None]
    if missing:
        raise ValueError(f"{what}: required column(s) {missing} missing from the row")
    line = ",".join(format_cell(c, row.get(c.name)) for c in columns)
    # a one-column row holding "" must not look like a blank line
    return (line or '""') + "\n"


def header_line(columns: Sequence[Column]) -> str:
    return ",".join(c.name for c in columns) + "\n"


def create_table(path: Path, columns: Sequence[Column], durable: bool = False) -> None:
    """Create ``path`` holding only the header line, atomically."""
    atomic_write_bytes(path, header_line(columns).encode(), durable)


def read_header(path: Path) -> list[str] | None:
    """The column names on the first line of ``path`` (None if that line is incomplete or bad)."""
    with open(path, "rb") as f:
        first = f.readline()
    if not first.endswith(b"\n"):
        return None
    try:
        return _split_line(first.decode("utf-8").rstrip("\r\n"))
    except (UnicodeDecodeError, csv.Error):
        return None


def repair_tail(path: Path) -> int:
    """Cut a half-written last line off ``path`` (before appending to it again); bytes removed."""
    with open(path, "rb+") as f:
        data = f.read()
        if not data or data.endswith(b"\n"):
            return 0
        keep = data.rfind(b"\n") + 1
        f.truncate(keep)
        return len(data) - keep


def cut_rows_after(path: Path, last_index: int, durable: bool = False) -> int:
    """Drop the rows of the CSV table ``path`` whose ``index`` column exceeds
    ``last_index`` (rewritten atomically); rows whose index does not parse are kept (the
    validator reports them). Returns the rows dropped (0, the file untouched, without an
    ``index`` column or without such rows)."""
    data = Path(path).read_bytes()
    lines = data.split(b"\n")
    if not lines or not lines[0].strip():
        return 0
    try:
        header = _split_line(lines[0].decode("utf-8").rstrip("\r"))
    except (UnicodeDecodeError, csv.Error):
        return 0
    if "index" not in header:
        return 0
    k = header.index("index")
    keep, dropped = [lines[0]], 0
    for line in lines[1:]:
        if not line.strip():
            continue
        try:
            idx = float(_split_line(line.decode("utf-8").rstrip("\r"))[k])
        except (UnicodeDecodeError, csv.Error, IndexError, ValueError):
            keep.append(line)
            continue
        if math.isfinite(idx) and idx > last_index:
            dropped += 1
        else:
            keep.append(line)
    if dropped:
        atomic_write_bytes(Path(path), b"\n".join(keep) + b"\n", durable)
    return dropped


class TableAppender:
    """Append rows to an existing CSV table, one ``write`` + ``flush`` per row.

    Parameters
    ----------
    path : the table (created with :func:`create_table`, header already present).
    columns : its declared columns, in header order.
    what : name used in error messages (``streams/stage.csv``).
    durable : also fsync each row (survives power loss; slower).
    """

    def __init__(self, path: Path, columns: Sequence[Column], what: str, durable: bool = False) -> None:
        self.path = Path(path)
        self.columns = tuple(columns)
        self.what = what
        self.durable = durable
        self.rows_written = 0
        self._f: TextIO | None = open(self.path, "a", encoding="utf-8", newline="")

    @property
    def closed(self) -> bool:
        return self._f is None

    def append(self, row: Mapping[str, Any]) -> None:
        if self._f is None:
            raise SessionError(f"{self.what} is closed: rows can no longer be appended to it")
        line = format_row(self.columns, row, self.what)  # raises before anything is written
        self._f.write(line)
        self._f.flush()
        if self.durable:
            os.fsync(self._f.fileno())
        self.rows_written += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


# =========================================================================== reading


@dataclass
class Table:
    """A CSV table as read: typed values, the line of each row, and the problems met.

    Attributes
    ----------
    file : path relative to the session folder.
    header : the column names in the file (None if even the header is incomplete).
    df : one row per good line, typed by the declared columns (missing declared
        columns are filled with their defaults).
    lines : (len(df),) 1-based line number of each row in the file.
    truncated_line : line number of a half-written last line (ignored), or None.
    problems : what was wrong (all ``error`` except the truncation, a ``warning``
        that the caller may raise to an error).
    """

    file: str
    header: list[str] | None
    df: pd.DataFrame
    lines: np.ndarray
    truncated_line: int | None = None
    problems: list[Problem] = field(default_factory=list)


def _split_line(text: str) -> list[str]:
    if '"' not in text:
        return text.split(",")
    return next(csv.reader([text], strict=True))


def empty_frame(columns: Sequence[Column]) -> pd.DataFrame:
    dtypes = {"int": "int64", "float": "float64", "bool": "bool"}
    return pd.DataFrame({c.name: pd.Series([], dtype=dtypes.get(c.kind, str)) for c in columns})


def read_table(path: Path, rel: str, columns: Sequence[Column] | None) -> Table:
    """Read ``path`` (shown as ``rel`` in problems) against declared ``columns``.

    ``columns=None`` reads every header column as kind ``auto``. Never raises for
    bad content: bad lines are dropped and described in ``Table.problems``.
    """
    problems: list[Problem] = []

    def err(line: int | None, msg: str, code: str, severity: str = "error") -> None:
        problems.append(Problem(severity, rel, line, msg, code))  # type: ignore[arg-type]

    data = Path(path).read_bytes()
    raw = data.split(b"\n")
    truncated_line = None
    if raw and raw[-1] == b"":
        raw.pop()
    elif raw:
        truncated_line = len(raw)
        err(
            truncated_line,
            "last line is incomplete (the writer was interrupted while writing it): ignored",
            "truncated_row",
            "warning",
        )
        raw.pop()
    declared = list(columns) if columns is not None else None
    if not raw:
        if truncated_line is None:
            err(1, "file is empty: expected a header line", "empty_table")
        cols = declared or []
        return Table(rel, None, empty_frame(cols), np.zeros(0, dtype=int), truncated_line, problems)

    try:
        header = _split_line(raw[0].decode("utf-8").rstrip("\r"))
    except (UnicodeDecodeError, csv.Error) as e:
        err(1, f"header line cannot be read ({e})", "malformed_header")
        cols = declared or []
        return Table(rel, None, empty_frame(cols), np.zeros(0, dtype=int), truncated_line, problems)
    if len(set(header)) != len(header):
        dup = sorted({h for h in header if header.count(h) > 1})
        err(1, f"duplicate column names {dup}", "wrong_columns")
    if declared is None:
        bad_names = [h for h in header if not _valid_name(h)]
        if bad_names:
            err(1, f"column name(s) {bad_names} are not identifiers: ignored", "wrong_columns")
        declared = [Column(h, "auto") for h in header if _valid_name(h)]
    else:
        names = [c.name for c in declared]
        missing = [n for n in names if n not in header]
        extra = [h for h in header if h not in names]
        if missing or extra:
            msg = []
            if missing:
                msg.append(f"missing column(s) {missing}")
            if extra:
                msg.append(f"unexpected column(s) {extra}")
            err(1, "; ".join(msg) + f"; expected: {','.join(names)}", "wrong_columns")
        elif header != names:
            err(1, f"columns out of order; expected: {','.join(names)}", "wrong_columns")
    pos = {h: i for i, h in enumerate(header)}
    n_fields = len(header)

    cells: list[list[str]] = []
    lines: list[int] = []
    for i, b in enumerate(raw[1:], start=2):
        try:
            text = b.decode("utf-8").rstrip("\r")
        except UnicodeDecodeError:
            err(i, "line is not valid UTF-8: ignored", "malformed_row")
            continue
        if text == "":
            err(i, "blank line: ignored", "malformed_row")
            continue
        try:
            fields = _split_line(text)
        except csv.Error as e:
            err(i, f"line cannot be parsed as CSV ({e}): ignored", "malformed_row")
            continue
        if len(fields) != n_fields:
            err(i, f"{len(fields)} field(s) where the header has {n_fields}: ignored", "malformed_row")
            continue
        cells.append(fields)
        lines.append(i)

    line_arr = np.asarray(lines, dtype=int)
    good = np.ones(len(cells), dtype=bool)
    out: dict[str, Any] = {}
    for c in declared:
        if c.name in pos:
            j = pos[c.name]
            raw_col = np.array([r[j] for r in cells], dtype=object)
        else:
            raw_col = None
        values, bad, reason = _convert_column(c, raw_col, len(cells))
        for k in np.flatnonzero(bad):
            err(int(line_arr[k]), f"column {c.name!r}: {reason} {raw_col[k]!r}: row ignored", "bad_value")
        good &= ~bad
        out[c.name] = values
    df = pd.DataFrame(out) if declared else pd.DataFrame(index=range(len(cells)))
    if not good.all():
        df = df[good].reset_index(drop=True)
        line_arr = line_arr[good]
    df = _retype(df, declared)
    problems.sort(key=lambda p: (p.line or 0))
    return Table(rel, header, df, line_arr, truncated_line, problems)


def _valid_name(h: str) -> bool:
    try:
        Column(h, "auto")
    except ValueError:
        return False
    return True


def _retype(df: pd.DataFrame, columns: Sequence[Column]) -> pd.DataFrame:
    """Final dtypes after bad rows were dropped (an ``auto`` column may now be numeric)."""
    for c in columns:
        if c.kind == "int":
            df[c.name] = df[c.name].astype("int64")
        elif c.kind == "float":
            df[c.name] = df[c.name].astype("float64")
        elif c.kind == "bool":
            df[c.name] = df[c.name].astype("bool")
    return df


def _to_float(col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Floats of text cells (empty -> NaN) and the mask of cells that are not numbers."""
    filled = np.where(col == "", "nan", col).astype(str)
    try:
        return filled.astype(np.float64), np.zeros(len(col), dtype=bool)
    except ValueError:
        pass
    vals = np.full(len(col), np.nan)
    bad = np.zeros(len(col), dtype=bool)
    for k, s in enumerate(filled):
        try:
            vals[k] = float(s)
        except ValueError:
            bad[k] = True
    return vals, bad


def _to_int(col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vals = np.zeros(len(col), dtype=np.int64)
    bad = np.zeros(len(col), dtype=bool)
    try:
        return col.astype(str).astype(np.int64), bad
    except (ValueError, OverflowError):
        pass
    for k, s in enumerate(col):
        try:
            vals[k] = int(s)
        except (ValueError, OverflowError):
            bad[k] = True
    return vals, bad


def _convert_column(c: Column, col: np.ndarray | None, n: int) -> tuple[Any, np.ndarray, str]:
    """(values, bad mask, reason) for one column of text cells (``None``: column absent)."""
    no_bad = np.zeros(n, dtype=bool)
    if col is None:
        d = c.default
        return (np.full(n, d, dtype=object) if isinstance(d, str) else np.full(n, d)), no_bad, ""
    empty = col == ""
    kind = c.kind
    if kind == "auto":
        kind = _infer_kind(col[~empty])
        if kind == "int" and empty.any():
            kind = "float"
    if kind == "float":
        vals, bad = _to_float(col)
        return vals, bad, "not a number:"
    if kind == "int":
        bad_empty = empty & c.required
        src = np.where(empty, str(c.default), col)
        vals, bad = _to_int(src)
        bad |= bad_empty
        return vals, bad, "not an integer:"
    if kind == "bool":
        vals = np.array([_BOOL_TEXT.get(s, c.default if s == "" else None) for s in col], dtype=object)
        bad = np.array([v is None for v in vals], dtype=bool) | (empty & c.required)
        vals[bad] = False
        return vals.astype(bool), bad, "not true/false:"
    bad = empty & c.required
    return col, bad, "required text missing:"


def _infer_kind(col: np.ndarray) -> str:
    if len(col) == 0:
        return "float"  # nothing but empty cells: unknown numbers
    if not _to_int(col)[1].any():
        return "int"
    if not _to_float(col)[1].any():
        return "float"
    if all(s in _BOOL_TEXT for s in col):
        return "bool"
    return "str"
