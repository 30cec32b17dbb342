"""Strict parsing of numeric text tables (csv or whitespace), shared by the loaders.

Every malformed file raises `DataFormatError` naming the file and the 1-based line:
wrong column count (a truncated row is one), empty or non-numeric fields, non-finite values
(`nan`, `inf`, and numbers beyond float64 such as `1e400`), integers beyond int64, and
timestamps that are not strictly increasing; bytes that are not UTF-8 text or a corrupt `.gz`
raise it naming the file. A missing file raises `FileNotFoundError` naming the path. Lines
starting with `#` and blank lines are skipped; a file whose name ends in `.gz` is decompressed
transparently.

Public names: `DataFormatError` (re-exported by `msjax.data`); helpers for the loaders: `Table`,
`error`, `open_text`, `iter_rows`, `parse_int`, `read_table`, `check_increasing`,
`first_of_duplicates`, `find_file`, `format_float`, `numpy_pose`.
"""

import gzip
import io
import math
import os
import zlib
from collections.abc import Iterator, Sequence
from typing import NamedTuple, cast

import numpy as np

from msjax.errors import DataFormatError
from msjax.geometry import se3

PathLike = str | os.PathLike


def _where(path: PathLike, line: int | None) -> str:
    return f"{os.fspath(path)}:{line}" if line is not None else os.fspath(path)


def error(path: PathLike, line: int | None, message: str) -> DataFormatError:
    """A `DataFormatError` with the message `"<path>:<line>: <message>"`."""
    return DataFormatError(f"{_where(path, line)}: {message}")


def open_text(path: PathLike) -> io.TextIOWrapper:
    """Open a text file for reading, decompressing it when its name ends in `.gz`.

    (Annotated with the concrete class both branches return: beartype's runtime check of
    `typing.IO[str]` against a `TextIOWrapper` went through a protocol and once refused one.)
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    if path.endswith(".gz"):
        return cast(io.TextIOWrapper, gzip.open(path, "rt", encoding="utf-8", newline=""))
    return open(path, encoding="utf-8", newline="")


def find_file(candidates: Sequence[PathLike]) -> str:
    """The first existing file among `candidates` (e.g. `data.csv`, `data.csv.gz`)."""
    for c in candidates:
        if os.path.isfile(c):
            return os.fspath(c)
    names = ", ".join(str(os.fspath(c)) for c in candidates)
    raise FileNotFoundError(f"none of these files exists: {names}")


def format_float(x: float) -> str:
    """Shortest decimal text that parses back to exactly the same float64 (`repr`)."""
    return repr(float(x))


def _lines(path: PathLike) -> Iterator[tuple[int, str]]:
    # Read whole, then close: a caller that stops at a bad row leaves no file open.
    try:
        with open_text(path) as f:
            text = f.readlines()
    except (OSError, EOFError, UnicodeDecodeError, zlib.error) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DataFormatError(f"{os.fspath(path)}: cannot be read as text: {e}") from e
    yield from enumerate(text, start=1)


class Table(NamedTuple):
    """A parsed numeric table.

    Attributes:
        values: (n, c) float64, every column (the integer columns too, as floats).
        integers: (n, k) int64, the columns named in `int_columns` parsed exactly, in that order.
        lines: (n,) int64, the 1-based line number of each row in the file.
    """

    values: np.ndarray
    integers: np.ndarray
    lines: np.ndarray


def iter_rows(
    path: PathLike,
    *,
    columns: int | Sequence[int],
    delimiter: str | None = None,
    header: Sequence[str] | None = None,
) -> Iterator[tuple[int, list[str]]]:
    """Yield `(line_number, fields)` of each data row, checking the column count.

    Comment (`#`) and blank lines are skipped. Args as `read_table`; fields are stripped strings.
    """
    allowed = (columns,) if isinstance(columns, int) else tuple(columns)
    width: int | None = None
    need_header = header is not None
    for number, raw in _lines(path):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split(delimiter)] if delimiter else line.split()
        if need_header:
            if fields != list(header or ()):
                raise error(path, number, f"expected header {list(header or ())}, got {fields}")
            need_header = False
            continue
        if width is None:
            if len(fields) not in allowed:
                raise error(path, number, f"expected {_counts(allowed)} columns, got {len(fields)}")
            width = len(fields)
        elif len(fields) != width:
            hint = " (truncated row?)" if len(fields) < width else ""
            raise error(path, number, f"expected {width} columns, got {len(fields)}{hint}")
        for col, text in enumerate(fields):
            if not text:
                raise error(path, number, f"empty field in column {col + 1}")
        yield number, fields
    if need_header:
        raise error(path, None, f"missing header line {list(header or ())}")


_INT64 = (-(2**63), 2**63 - 1)


def parse_int(path: PathLike, line: int, text: str, column: int) -> int:
    """`int(text)` within int64, or a `DataFormatError` naming file, line and (1-based) column."""
    try:
        value = int(text)
    except ValueError:
        raise error(path, line, f"column {column} must be an integer, got {text!r}") from None
    if not _INT64[0] <= value <= _INT64[1]:
        raise error(path, line, f"column {column}: {text!r} does not fit in a 64-bit integer")
    return value


def read_table(
    path: PathLike,
    *,
    columns: int | Sequence[int],
    delimiter: str | None = None,
    header: Sequence[str] | None = None,
    int_columns: Sequence[int] = (),
) -> Table:
    """Parse a numeric table strictly, row by row, with errors naming file and line.

    Args:
        path: the file (`.gz` is decompressed).
        columns: the allowed number(s) of columns; every row must have one and the same count.
        delimiter: "," for csv (spaces around fields are ignored), None for runs of whitespace.
        header: the exact field names of a required first non-comment line (e.g. the
            `Time dt accelX ...` line of gtsam's KITTI IMU text), or None for no header line.
        int_columns: columns (0-based) that must be integers (nanosecond stamps), parsed
            exactly as int64.

    Returns:
        a `Table`. A file with no data rows gives an (0, c) table, c the smallest allowed count.
    """
    allowed = (columns,) if isinstance(columns, int) else tuple(columns)
    rows: list[list[float]] = []
    ints: list[list[int]] = []
    numbers: list[int] = []
    width = min(allowed)
    for number, fields in iter_rows(path, columns=allowed, delimiter=delimiter, header=header):
        width = len(fields)
        row: list[float] = []
        for col, text in enumerate(fields):
            try:
                value = float(text)
            except ValueError:
                msg = f"non-numeric field {text!r} in column {col + 1}"
                raise error(path, number, msg) from None
            if not math.isfinite(value):
                raise error(path, number, f"non-finite value {text!r} in column {col + 1}")
            row.append(value)
        irow = [parse_int(path, number, fields[c], c + 1) for c in int_columns if c < width]
        if len(irow) != len(int_columns):
            raise error(path, number, f"integer columns {list(int_columns)} beyond {width}")
        rows.append(row)
        ints.append(irow)
        numbers.append(number)
    values = np.asarray(rows, dtype=np.float64).reshape(len(rows), width)
    integers = np.asarray(ints, dtype=np.int64).reshape(len(rows), len(int_columns))
    return Table(values, integers, np.asarray(numbers, dtype=np.int64))


def _counts(allowed: tuple[int, ...]) -> str:
    return " or ".join(str(a) for a in allowed)


def check_increasing(
    path: PathLike, times: np.ndarray, lines: np.ndarray, *, what: str = "timestamp"
) -> None:
    """Raise `DataFormatError` at the first row whose time is not strictly above the previous.

    Args:
        path: the file, for the message.
        times: (n,) times (any numeric dtype; int64 nanoseconds are compared exactly).
        lines: (n,) 1-based line numbers of the rows.
        what: the quantity's name in the message.
    """
    t = np.asarray(times)
    if t.shape[0] < 2:
        return
    bad = np.nonzero(t[1:] <= t[:-1])[0]
    if bad.size:
        i = int(bad[0]) + 1
        kind = "duplicated" if t[i] == t[i - 1] else "decreasing"
        raise error(
            path,
            int(lines[i]),
            f"{kind} {what}: {t[i].item()!r} after {t[i - 1].item()!r} (line {int(lines[i - 1])}); "
            "strictly increasing times are required",
        )


def first_of_duplicates(times: np.ndarray) -> np.ndarray:
    """(n,) bool mask keeping the first row of each run of equal consecutive times."""
    t = np.asarray(times)
    keep = np.ones(t.shape[0], dtype=bool)
    keep[1:] = t[1:] != t[:-1]
    return keep


def numpy_pose(rotation: np.ndarray, translation: np.ndarray) -> se3.Pose:
    """An `se3.Pose` holding numpy float64 arrays (the loaders' output, whatever JAX's dtype)."""
    r = np.asarray(rotation, dtype=np.float64).copy()
    t = np.asarray(translation, dtype=np.float64).copy()
    return se3.Pose(r, t)  # type: ignore[arg-type]  # Pose is annotated with jax Arrays only
