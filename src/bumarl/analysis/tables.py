"""CSV tables of the results contract (SPEC §6), read and written with the standard library.

A table in memory is a dict of columns (:data:`Table`): a column whose non-empty cells all
parse as numbers is a float array with NaN for empty cells, any other column an array of
strings. Files are written atomically (:func:`atomic_open`), so a crashed or interrupted run
never leaves a half-written ``summary.json`` or figure behind; :class:`CsvAppender` grows a CSV
row by row during a long run, so that the episodes finished so far survive a crash.

Floats are written as the shortest decimal string that reads back to the same value (Python's
``repr``; NumPy's ``str`` for NumPy floats, shortest for their own precision, so a float32 0.1
is ``0.1``), hence statistics recomputed from a CSV equal those computed in memory. NaN and
``None`` are written as empty cells, the contract's "not defined"; infinities are written as
they are, for ``check_results.py`` to flag rather than for this module to hide.
"""

from __future__ import annotations

import csv
import math
import numbers
import os
import re
import secrets
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from bumarl.config import parse_number

Table = dict[str, np.ndarray]
"""Columns by name: float arrays (NaN = empty cell) or string arrays."""

_CSV_FORMAT: dict[str, Any] = {"lineterminator": "\n"}


TEMPORARY = re.compile(r"^\..+\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")
"""The name of :func:`atomic_open`'s temporary file (:func:`_temporary_name`), with its
writer's pid (:func:`bumarl.experiments.checkpoint.remove_stale_temporaries` reads it)."""


def _temporary_name(target: Path) -> Path:
    """``.NAME.PID.HEX8.tmp`` beside ``target`` (:data:`TEMPORARY`)."""
    return target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` that replaces ``path`` only once fully written.

    The temporary file lives in the same directory, so that ``os.replace`` is an atomic rename
    on POSIX; it is flushed and fsync'ed before the rename, and removed if the body raises.
    ``mode`` is ``"w"`` (text, ``newline=""`` for the csv module) or ``"wb"``. Missing parent
    directories are created; permissions follow the umask.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_name(target)
    # os.open with mode 0o666 lets the umask decide the permissions, as for a plain open();
    # tempfile.mkstemp would leave every output readable by its owner only (0o600).
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, mode, newline=None if mode == "wb" else "") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        os.unlink(tmp)
        raise


def write_problem(folder: str | os.PathLike[str], create: bool = False) -> str | None:
    """Why files could not be written into ``folder`` (None: they can, as far as a check
    beforehand can tell): the nearest part of it that exists, where :func:`atomic_open` would
    create the rest, must be a folder that this process may write into. For a check before a
    long task, whose result would otherwise be lost when it is written.

    ``create``: also make ``folder`` now, since some folders pass the access check but take no
    new entry (``/proc``, even for root), which only the attempt shows."""
    nearest = Path(folder)
    while not nearest.exists() and nearest != nearest.parent:
        nearest = nearest.parent
    if not nearest.is_dir():
        return f"{nearest} is not a folder"
    if not os.access(nearest, os.W_OK | os.X_OK):
        return f"{nearest} is not writable"
    if create:
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            return f"{folder} cannot be created ({e.strerror or e})"
    return None


def format_cell(x: object) -> str:
    """One CSV cell: empty for ``None``/NaN, exact shortest form for floats, ``str`` otherwise."""
    if x is None:
        return ""
    if isinstance(x, str):
        return x
    if isinstance(x, np.floating):
        return "" if np.isnan(x) else str(x)
    if not isinstance(x, numbers.Number) and hasattr(x, "item"):
        # 0-d NumPy arrays and torch scalars; float32 ones were handled above via np.floating.
        x = x.item()
    if isinstance(x, numbers.Integral):  # bools included: written as 1/0, read back as numbers
        return str(int(x))
    if isinstance(x, numbers.Real):
        value = float(x)
        return "" if math.isnan(value) else repr(value)
    return str(x)


def _check_width(row: Sequence[object], columns: Sequence[str]) -> None:
    if len(row) != len(columns):
        raise ValueError(f"row has {len(row)} cells, header {len(columns)}: {list(row)!r}")


def write_csv(
    path: str | os.PathLike[str], columns: Sequence[str], rows: Iterable[Sequence[object]]
) -> Path:
    """Write a header and ``rows`` to ``path`` atomically; returns the path.

    Every row must have one cell per column; cells are formatted by :func:`format_cell`.
    """
    with atomic_open(path) as f:
        writer = csv.writer(f, **_CSV_FORMAT)
        writer.writerow(columns)
        for row in rows:
            _check_width(row, columns)
            writer.writerow([format_cell(x) for x in row])
    return Path(path)


def _is_number(cell: str) -> bool:
    """Whether a cell is a number as :func:`format_cell` writes it or a person types it
    (:func:`bumarl.config.parse_number`): ``float()`` also reads digit groups (``1_0`` is 10)
    and surrounding whitespace, which are never written, so such a cell is damage, read as
    text."""
    return parse_number(cell) is not None


def _column(cells: list[str]) -> np.ndarray:
    """A float column (NaN for empty cells) if every non-empty cell is a number
    (:func:`_is_number`), else strings."""
    values = []
    for c in cells:
        value = math.nan if c == "" else parse_number(c)
        if value is None:  # a label column: its other cells need not be parsed
            return np.array(cells, dtype=str)
        values.append(value)
    return np.array(values, dtype=np.float64)


def read_csv(
    path: str | os.PathLike[str], text: Mapping[str, Sequence[str] | None] | None = None
) -> Table:
    """Read a CSV with a header row into columns (see :data:`Table`).

    Integer columns such as ``trial`` or ``agent`` come back as floats too (NaN must fit);
    cast them with ``astype(int)`` where needed. ``text``, where the caller knows its table,
    names the label columns, each with its allowed values (None: any string); every other
    column must then hold numbers or empty cells, and no NaN spelled out (:func:`write_csv`
    writes NaN as an empty cell, so a "nan" cell is damage; an infinity is what it wrote for
    an overflowed score, and stays). Without it, each column's kind follows its cells. Blank
    lines are skipped. Raises ValueError naming the file (and the line and column of a bad
    cell) for a file that is not text, a row of the wrong width, or a cell ``text`` does not
    allow.
    """
    return read_csv_lines(path, text)[0]


def read_csv_lines(
    path: str | os.PathLike[str],
    text: Mapping[str, Sequence[str] | None] | None = None,
    required: Sequence[str] = (),
    optional: Sequence[str] | None = None,
    growing: bool = False,
) -> tuple[Table, np.ndarray]:
    """:func:`read_csv`, and each row's line in the file as a text editor counts them (the
    header's is 1 unless blank lines precede it), for messages about a row (:class:`RowCheck`).

    ``required``: columns the header must have, checked before any cell (a renamed column is
    named as missing, not blamed on its cells); ``optional``: further columns the file may
    have, where given (the message about a missing column names the others, which may be the
    missing one renamed). ``growing``: a file that its writer may still be appending to, or
    stopped while it wrote (an unfinished run's): a last line without its line end is a row not
    yet written whole (:class:`CsvAppender` writes every row with its end) and is left out.
    """
    lines: list[int] = []  # each row's line, for the errors
    with open(path, newline="") as f:
        reader = csv.reader(_ended_lines(f) if growing and not _ends_a_line(path) else f)
        try:
            header = next((row for row in reader if row), None)  # after any blank lines
            if header is None:
                raise ValueError(f"{path}: empty file, no header")
            if len(set(header)) != len(header):
                raise ValueError(f"{path}: duplicate column names in {header}")
            _check_header(path, reader.line_num, header, required, optional)
            cells: list[list[str]] = [[] for _ in header]
            for row in reader:
                if not row:  # a blank line (as csv.DictReader, skipped: it holds no cells)
                    continue
                if len(row) != len(header):
                    raise ValueError(
                        f"{path} line {reader.line_num}: {len(row)} cells, header has {len(header)}"
                    )
                lines.append(reader.line_num)
                for column, cell in zip(cells, row, strict=True):
                    column.append(cell)
        except UnicodeDecodeError:
            # Said in a line: the error's own text quotes the undecodable bytes.
            raise ValueError(
                f"{path} is not {f.encoding} text (a binary or damaged file)"
            ) from None
        except csv.Error as e:  # e.g. a NUL byte
            raise ValueError(f"{path} line {reader.line_num}: {e}") from None
    line_numbers = np.array(lines, dtype=np.int64)
    if text is None:
        table = {name: _column(column) for name, column in zip(header, cells, strict=True)}
        return table, line_numbers
    table = {}
    for name, column in zip(header, cells, strict=True):
        if name in text:
            allowed = text[name]
            table[name] = np.array(column, dtype=str)
            if allowed is None:
                continue
            outside = np.flatnonzero(~np.isin(table[name], np.asarray(allowed, dtype=str)))
            bad = int(outside[0]) if outside.size else None
            what = "is not allowed; allowed: " + ", ".join(map(repr, allowed))
        else:
            table[name] = _column(column)
            if table[name].dtype.kind == "f":  # every cell a number (or empty)
                missing = np.flatnonzero(np.isnan(table[name]))
                bad = next((int(i) for i in missing if column[i] != ""), None)
                what = "is not a number (an empty cell is a missing value)"
            else:
                bad = next(i for i, c in enumerate(column) if c != "" and not _is_number(c))
                what = "is not a number"
        if bad is not None:
            raise ValueError(
                f"{path} line {lines[bad]}, column {name!r}: {column[bad][:40]!r} {what}"
            )
    return table, line_numbers


def _ends_a_line(path: str | os.PathLike[str]) -> bool:
    """Whether the file is empty or its last byte ends a line (then every row is whole)."""
    with open(path, "rb") as f:
        if f.seek(0, os.SEEK_END) == 0:
            return True
        f.seek(-1, os.SEEK_END)
        return f.read(1) in (b"\n", b"\r")


def _ended_lines(f: Iterable[str]) -> Iterator[str]:
    """The lines of ``f`` that end in a line end (only the last line of a file can lack one)."""
    for line in f:
        if line.endswith(("\n", "\r")):
            yield line


def _check_header(
    path: str | os.PathLike[str],
    line: int,
    header: Sequence[str],
    required: Sequence[str],
    optional: Sequence[str] | None,
) -> None:
    missing = [c for c in required if c not in header]
    if not missing:
        return
    message = (
        f"{path} line {line} (the header), column{'s' if len(missing) > 1 else ''} "
        f"{shortened(missing, 3, quote=True)}: missing; required: {shortened(required)}"
    )
    if optional is not None:
        unknown = [c for c in header if c not in required and c not in optional]
        if unknown:
            message += f"; it has {shortened(unknown, 3, quote=True)}, which no run writes"
    raise ValueError(message)


class RowCheck:
    """Checks that every row of a table could have come from the run that wrote it.

    Built from :func:`read_csv_lines`' table and line numbers; each method raises ValueError
    for the first row that fails, naming the file, its line (as a text editor counts them),
    the column, the value and what is allowed (``why``: where the limit comes from, e.g.
    ``"trials: 2 in config.yaml"``). The checks are vectorised over the columns; only the
    first offending row is looked up, so that a table of a million rows is checked in a
    fraction of a second.
    """

    def __init__(self, path: str | os.PathLike[str], table: Table, lines: np.ndarray) -> None:
        self.path, self.table, self.lines = Path(path), table, lines

    def _fail(self, bad: np.ndarray, column: str, allowed: str) -> None:
        where = np.flatnonzero(bad)
        if where.size:
            row = int(where[0])
            value = _shown(self.table[column][row])
            raise ValueError(
                f"{self.path} line {self.lines[row]}, column {column!r}: {value} is not "
                f"allowed; allowed: {allowed}"
            )

    def complete(self, expected: int, why: str) -> None:
        """A finished run's table holds all its ``expected`` rows (``why``: the product of the
        config that gives them). With every row's ids checked in range and no row repeated,
        the count is what tells a table with rows missing."""
        if len(self.lines) != expected:
            raise ValueError(
                f"{self.path} holds {len(self.lines)} rows, but the finished run of its "
                f"config.yaml wrote {expected} ({why}): rows are missing"
            )

    def labels(
        self, column: str, allowed: Sequence[str], why: str = "", rule: str | None = None
    ) -> None:
        """The label column's cells are among ``allowed`` (a long list is shortened in the
        message; ``rule``, where given, says in words what is allowed instead)."""
        bad = ~np.isin(self.table[column], list(allowed))
        if rule is None:
            rule = shortened(allowed, quote=True) + (f" ({why})" if why else "")
        self._fail(bad, column, rule)

    def ids(self, column: str, count: int, field: str) -> None:
        """The cells are ids ``0 .. count - 1`` of the config's ``field`` (``count`` in it)."""
        self.integers(column, 0, count - 1, f"{field}: {count} in config.yaml")

    def integers(self, column: str, low: int, high: int, why: str = "") -> None:
        """The cells are integers from ``low`` to ``high`` (no empty cell)."""
        x = self.table[column]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(x) & (x == np.round(x)) & (x >= low) & (x <= high)
        span = f"{low}" if low == high else f"{low} to {high}"
        self._fail(~ok, column, f"integers {span}" + (f" ({why})" if why else ""))

    def numbers(
        self,
        column: str,
        low: float,
        high: float,
        why: str = "",
        empty: np.ndarray | None = None,
        empty_why: str = "",
    ) -> None:
        """The cells are numbers in ``[low, high]``; an empty cell (NaN) only in the rows of
        the mask ``empty`` (``empty_why``: which those are)."""
        x = self.table[column]
        with np.errstate(invalid="ignore"):
            ok = (x >= low) & (x <= high)
        allowed = f"numbers from {low:g} to {high:g}" + (f" ({why})" if why else "")
        if empty is not None:
            ok |= np.isnan(x) & empty
            allowed += f", or an empty cell {empty_why}".rstrip()
        self._fail(~ok, column, allowed)

    def unique(self, key: Sequence[str]) -> None:
        """No two rows share the cells of the ``key`` columns; the message names the first
        repeat in the file and the earlier line it repeats."""
        n = len(self.lines)
        if n == 0 or not key:
            return
        columns = [self.table[c] for c in key]
        order = np.lexsort(columns[::-1])  # stable: equal keys keep the file's order
        ordered = [c[order] for c in columns]
        same = np.logical_and.reduce([c[1:] == c[:-1] for c in ordered])
        repeat = np.flatnonzero(np.r_[False, same])  # positions in ``order``
        if repeat.size:
            starts = np.flatnonzero(np.r_[True, ~same])
            first_of = starts[np.searchsorted(starts, repeat, side="right") - 1]
            k = int(np.argmin(order[repeat]))  # the repeat that comes first in the file
            row, first = int(order[repeat[k]]), int(order[first_of[k]])
            cells = ", ".join(_shown(self.table[c][row]) for c in key)
            names = ", ".join(key)
            raise ValueError(
                f"{self.path} line {self.lines[row]}, columns ({names}): ({cells}) repeats line "
                f"{self.lines[first]}; allowed: one row per ({names})"
            )


def _shown(cell: object) -> str:
    """A cell as a message quotes it: ``'7'``, ``'0.5'``, ``'bogus'`` or ``an empty cell``."""
    if isinstance(cell, str):  # np.str_ too
        return "an empty cell" if cell == "" else repr(str(cell)[:40])
    value = float(cell)  # type: ignore[arg-type]
    if math.isnan(value):
        return "an empty cell"
    if value.is_integer() and abs(value) < 1e15:
        return repr(str(int(value)))
    return repr(repr(value))


def shortened(values: Sequence[object], limit: int = 6, quote: bool = False) -> str:
    """``values`` joined by commas for a message, the middle of a long list left out:
    ``"0, 0.05, 0.1, ..., 1"``."""
    shown = [repr(v) if quote else str(v) for v in values]
    if len(shown) > limit:
        shown = [*shown[: limit - 2], "...", shown[-1]]
    return ", ".join(shown)


class CsvAppender:
    """Append rows to a CSV as a run produces them; the header is written once.

    Re-opening an existing file (a resumed run) checks that its header matches ``columns`` and
    drops a trailing partial line left by a crash mid-write, so the file stays parseable. Every
    :meth:`append`/:meth:`extend` is flushed to the OS; :meth:`close` also fsyncs.

    >>> with CsvAppender(path, ["trial", "episode", "return"]) as out:  # doctest: +SKIP
    ...     out.append([0, 0, 1.5])
    """

    def __init__(self, path: str | os.PathLike[str], columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file():
            self._repair_tail()
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), None)
            if header != self.columns:
                raise ValueError(f"{self.path}: header {header} differs from {self.columns}")
            self._file = open(self.path, "a", newline="")
            self._writer = csv.writer(self._file, **_CSV_FORMAT)
        else:
            self._file = open(self.path, "w", newline="")
            self._writer = csv.writer(self._file, **_CSV_FORMAT)
            self._writer.writerow(self.columns)
            self._file.flush()

    def _repair_tail(self) -> None:
        """Truncate the file after its last newline (drops a row cut short by a crash)."""
        with open(self.path, "rb+") as f:
            data = f.read()
            if not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)

    def append(self, row: Sequence[object]) -> None:
        """Write one row and flush it."""
        self.extend([row])

    def extend(self, rows: Iterable[Sequence[object]]) -> None:
        """Write several rows (e.g. all agents of an episode) and flush once."""
        for row in rows:
            _check_width(row, self.columns)
            self._writer.writerow([format_cell(x) for x in row])
        self._file.flush()

    def close(self) -> None:
        """Flush, fsync and close the file (idempotent)."""
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> CsvAppender:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def ordered_values(column: np.ndarray) -> list[str]:
    """Distinct values of a column as strings, in order of first appearance.

    As strings, because a column of numbers alone is read back as floats.
    """
    names, first = np.unique(column.astype(str), return_index=True)
    return [str(n) for n in names[np.argsort(first)]]


def per_trial_mean(
    table: Table, column: str, rows: np.ndarray, n_trials: int | None = None
) -> np.ndarray:
    """Per trial, the mean of ``column`` over the selected ``rows`` (a mask).

    Without ``n_trials``: one entry per trial that has rows, in trial order. With it: entry k is
    trial k's mean (``n_trials`` entries), NaN where trial k has no rows, so that two such
    arrays pair the same trials for a paired test even when one lacks a trial.
    """
    ids = table["trial"][rows]
    if (
        n_trials is not None
        and ids.size
        and not (
            np.isfinite(ids).all()
            and (ids == np.round(ids)).all()
            and 0 <= ids.min()
            and ids.max() < n_trials
        )
    ):
        raise ValueError(
            f"trial ids must be integers in [0, {n_trials}), got {sorted(set(ids.tolist()))[:5]}"
        )
    trials = ids.astype(int)
    length = 0 if n_trials is None else n_trials
    sums = np.bincount(trials, weights=table[column][rows], minlength=length)
    counts = np.bincount(trials, minlength=length)
    if n_trials is None:
        return sums[counts > 0] / counts[counts > 0]
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
