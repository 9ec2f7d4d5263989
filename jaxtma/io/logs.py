"""Recorded logs (input of ``jaxtma track``): reading, validating and streaming them.

Everything here runs in plain Python/numpy *before* any JAX tracing: user input is validated
once, at the boundary, and a bad file raises :class:`LogError` (a ``ValueError``) whose message
names the data row (1-based, the header excluded), the file line and the column.

The format, a CSV file with a header line:

* Required columns ``time_s, range_m, bearing_deg, elevation_deg, observer_x_m, observer_y_m,
  observer_z_m``, in any order; extra columns are ignored; header names are matched after
  stripping blanks, case-insensitively; a column named twice is an error. Lines whose first cell
  starts with ``#`` are comments, and blank lines are skipped (both still count as file lines).
* Observer positions come from navigation, in the library's frame: x east, y north, **z down**
  (depth, m). Only differences of times and of observer positions enter the filter, so any
  origin (epoch seconds, UTM-like coordinates) is fine: the reader keeps the values in float64,
  and ``read_log(recentre=True)`` (or ``jaxtma track``) shifts them to the first row's before
  any cast to float32.
* Time ``time_s`` strictly increasing (uneven steps allowed).
* Physical limits (:data:`LIMITS_FLOAT64`; :data:`LIMITS_FLOAT32` for a float32 ``dtype``),
  refused with the allowed range named: ``range_m`` in [1 m, 1000 km] (float32: from 10 m);
  the time step between consecutive rows in [0.01 s, 1 h] (float32: up to 300 s);
  ``|observer_*_m|`` <= 1e8 m. Beyond them the filters' covariances span more decades than
  floating point holds (measured, issue 10: tracks went NaN at 1e7 m in float32, at one-hour
  gaps in float32 and 1e9 s gaps in float64, and observer coordinates of 1e15 m shift the
  velocity by the observer's speed). A sonar that writes 0 for "no detection" should leave the
  range cell empty instead. In float32 the recentred times must also keep every step to
  0.1 % (a log that runs for days with sub-second steps needs float64).
* ``bearing_deg`` clockwise from true north, accepted in [-180, 360] (so both the [0, 360) and
  the (-180, 180] conventions read unchanged; 360 is north), stored wrapped to (-pi, pi].
* ``elevation_deg``: by default the paper's convention, **from the vertical (down) axis**, in
  [0, 180]: 90 is the observer's depth, below 90 is deeper. With
  ``elevation_from_horizontal=True`` the column is an angle from the horizontal plane in
  [-90, 90], **positive below the horizon** (a depression angle: the target is deeper than the
  observer, since z is down), and ``E_paper = 90 - E_horizontal``. A log whose angle is
  positive *upwards* must be negated first.
* An empty measurement cell (or the text ``nan``) means "not measured": that component is NaN
  in ``z`` and the filter predicts through the row (it is not fused). Time and observer cells
  must always be present. ``inf`` is an error everywhere.
* At least 3 data rows, and at least 2 complete rows (the filter initialises from the first two
  complete rows). A target straight below or above the observer (elevation 0 or 180, or 90
  from the horizontal) is fine, at the start too (:func:`jaxtma.filters.scaffold.vertical_floor`).
* Cells do not span lines: a quote left open is reported as "unterminated quote from line N";
  a cell quoted in a message is cut to 40 characters.
* The reader streams (:func:`iter_log`: validated chunks of rows, memory independent of the
  length); :func:`read_log` concatenates them.

The origin shift (times from the first row's, observer positions from the first row's, in
float64 before any cast) is made in one place, :func:`shift_origin`; :func:`read_log` with
``recentre=True`` and the track pipeline (:func:`jaxtma.io.tracks.track_log`) call it.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma._checks import short as _short
from jaxtma.io.files import atomic_write_text
from jaxtma.scenario import Measurements

__all__ = [
    "LogError",
    "LOG_COLUMNS",
    "TIME",
    "MEASUREMENT_COLUMNS",
    "OBSERVER_COLUMNS",
    "LogLimits",
    "LIMITS_FLOAT64",
    "LIMITS_FLOAT32",
    "log_limits",
    "LogChunk",
    "DEFAULT_CHUNK_ROWS",
    "iter_log",
    "read_log",
    "Origin",
    "log_origin",
    "shift_origin",
    "write_log",
]

TIME = "time_s"
MEASUREMENT_COLUMNS = ("range_m", "bearing_deg", "elevation_deg")
OBSERVER_COLUMNS = ("observer_x_m", "observer_y_m", "observer_z_m")
#: Required input columns, in the order :func:`write_log` writes them.
LOG_COLUMNS = (TIME, *MEASUREMENT_COLUMNS, *OBSERVER_COLUMNS)

_BEARING_RANGE = (-180.0, 360.0)
_ELEVATION_RANGE = (0.0, 180.0)
_ELEVATION_H_RANGE = (-90.0, 90.0)
_MISSING_TEXT = ("", "nan")


class LogError(ValueError):
    """A recorded log that cannot be used; the message names the row, line and column."""


def _csv_text(header, rows) -> str:
    lines = [",".join(header)]
    lines.extend(",".join(r) for r in rows)
    return "\n".join(lines) + "\n"


def _formatter(dtype):
    if np.dtype(dtype) == np.float32:
        return lambda v: "" if not math.isfinite(v) else f"{v:.9g}"
    return lambda v: "" if not math.isfinite(v) else repr(v)


# --------------------------------------------------------------------------------------------
# Recorded logs


class LogLimits(NamedTuple):
    """Physical limits of a recorded log, checked row by row by the reader.

    Attributes:
        range_m: allowed ``[low, high]`` measured range (m).
        time_step_s: allowed ``[low, high]`` interval between consecutive rows (s).
        observer_m: largest ``|observer_x_m|``, ``|observer_y_m|``, ``|observer_z_m|`` (m).
    """

    range_m: tuple[float, float]
    time_step_s: tuple[float, float]
    observer_m: float


#: Limits of a log filtered in float64: ranges 1 m to 1000 km, time steps 10 ms to one hour,
#: navigation coordinates within 1e8 m (the simulator's limit; about 1e-8 m resolution left).
LIMITS_FLOAT64 = LogLimits(range_m=(1.0, 1e6), time_step_s=(0.01, 3600.0), observer_m=1e8)
#: Limits in float32 (24-bit significand): ranges from 10 m, steps up to 5 minutes; beyond
#: these the filters' covariances are too ill-conditioned for float32 (measured).
LIMITS_FLOAT32 = LogLimits(range_m=(10.0, 1e6), time_step_s=(0.01, 300.0), observer_m=1e8)


def log_limits(dtype=None) -> LogLimits:
    """:data:`LIMITS_FLOAT32` for a float32 ``dtype``, else :data:`LIMITS_FLOAT64`.

    Args:
        dtype: the dtype the log will be read as (``None``: float64 limits).

    Returns:
        :class:`LogLimits`.
    """
    if dtype is not None and np.dtype(dtype) == np.float32:
        return LIMITS_FLOAT32
    return LIMITS_FLOAT64


class LogChunk(NamedTuple):
    """Consecutive validated rows of a recorded log (numpy float64, the values as read).

    Attributes:
        first_row: 1-based data row number of the first row.
        line: ``(n,)`` int file line of each row.
        time: ``(n,)`` s, as in the file (no origin shift).
        z: ``(n, 3)`` range m, bearing rad in (-pi, pi], elevation rad from the vertical;
            NaN where a cell was empty.
        observer_position: ``(n, 3)`` m, as in the file.
    """

    first_row: int
    line: np.ndarray
    time: np.ndarray
    z: np.ndarray
    observer_position: np.ndarray


_FLOAT32_STEP_TOLERANCE = 1e-3
#: Rows per chunk of :func:`iter_log` (and of ``jaxtma track``'s filter).
DEFAULT_CHUNK_ROWS = 4096
_MESSAGE_TEXT = 40  # characters of a cell quoted in a message


def _where(row: int, line: int, column: str) -> str:
    return f"row {row} (line {line}), column {column}"


def _quote(text: str) -> str:
    """``repr`` of a cell, capped (a runaway cell must not flood the message)."""
    return _short(text, _MESSAGE_TEXT)


def _parse_cell(text: str, row: int, line: int, column: str, *, optional: bool) -> float:
    s = text.strip()
    if s.lower() in _MISSING_TEXT:
        if optional:
            return math.nan
        what = "empty" if s == "" else _quote(s)
        raise LogError(f"{_where(row, line, column)}: value is {what}; a number is required")
    try:
        v = float(s)
    except ValueError:
        raise LogError(f"{_where(row, line, column)}: {_quote(s)} is not a number") from None
    if not math.isfinite(v):
        raise LogError(f"{_where(row, line, column)}: {_quote(s)} is not a finite number")
    return v


def _number(v: float) -> str:
    """``repr`` of a float, or its ``%g`` form where that is shorter and exact.

    ``1e+15``, not ``1000000000000000.0``: ``%g`` is used for a ``repr`` longer than 12
    characters that it gives exactly.
    """
    text = repr(v)
    return f"{v:g}" if len(text) > 12 and float(f"{v:g}") == v else text


def _check_range(v, low, high, row, line, column, unit, *, low_open=False):
    if math.isnan(v):
        return
    bad = (v <= low if low_open else v < low) or v > high
    if bad:
        lb = "(" if low_open else "["
        hb = ")" if math.isinf(high) else "]"
        raise LogError(
            f"{_where(row, line, column)}: {_number(v)} is out of range: "
            f"allowed {lb}{low:g}, {high:g}{hb} {unit}"
        )


def read_log(
    path, *, elevation_from_horizontal: bool = False, dtype=None, recentre: bool = False
) -> Measurements:
    """Read and validate a recorded sonar log (see the module docstring for the format).

    Args:
        path: CSV file.
        elevation_from_horizontal: the elevation column is from the horizontal plane, in
            [-90, 90], positive below the horizon (deeper); converted to the paper's
            convention ``90 - E``.
        dtype: float dtype of the result; default the JAX default float (float64 when x64 is
            enabled). The limits checked are :func:`log_limits` of it.
        recentre: return times from the first row's and observer positions from the first
            row's (the shift is made in float64, before the cast to ``dtype``: with float32
            and epoch times or large navigation coordinates, ask for it here, since casting
            first loses the differences the filter needs).

    Returns:
        :class:`Measurements`: ``time (T,)`` s, ``z (T, 3)`` range m, bearing rad in (-pi, pi],
        elevation rad from the vertical (NaN where a cell was empty), ``observer_position
        (T, 3)`` m.

    Raises:
        LogError: naming the row (1-based data row), the file line and the column.
        OSError: if the file cannot be read.
    """
    chunks = list(iter_log(path, elevation_from_horizontal=elevation_from_horizontal, dtype=dtype))
    time = np.concatenate([c.time for c in chunks])
    z = np.concatenate([c.z for c in chunks])
    observer = np.concatenate([c.observer_position for c in chunks])
    dtype = dtype or jnp.result_type(float)
    if recentre:
        # The numpy values as read (shift_origin only reads them, np.asarray).
        as_read = Measurements(cast(jax.Array, time), cast(jax.Array, z), cast(jax.Array, observer))
        return shift_origin(as_read, dtype)
    return Measurements(*(jnp.asarray(a, dtype=dtype) for a in (time, z, observer)))


def iter_log(
    path,
    *,
    elevation_from_horizontal: bool = False,
    dtype=None,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
):
    """Read a recorded log as a stream of validated :class:`LogChunk` s (bounded memory).

    Every row is checked as it is read (format in the module docstring; limits
    :func:`log_limits` of ``dtype``); the counts (at least 3 rows, 2 of them complete) are
    checked at the end of the file. A consumer that writes as it reads must therefore write to
    a temporary file and keep it only once the iteration has finished (``jaxtma track`` does).
    With ``dtype`` float32, times shifted to the first row's must also stay strictly
    increasing once cast to float32.

    Args:
        path: the log file (CSV).
        elevation_from_horizontal: the file's elevation is from the horizontal, positive
            deeper (else the paper's convention, from the vertical).
        dtype: dtype of the chunks' arrays (``None``: the default float).
        chunk_rows: most rows per chunk.

    Yields:
        :class:`LogChunk` of at most ``chunk_rows`` rows.

    Raises:
        LogError: (during the iteration) naming the file, the row, the line and the column.
        OSError: if the file cannot be read.
    """
    try:
        yield from _iter_log(Path(path), elevation_from_horizontal, dtype, int(chunk_rows))
    except LogError as err:
        raise LogError(f"{path}: {err}") from None
    except UnicodeDecodeError as err:
        raise LogError(
            f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})"
        ) from None


def _header_index(header: list[str], header_line: int) -> list[int]:
    index: dict[str, int] = {}
    for i, name in enumerate(header):
        if name in LOG_COLUMNS:
            if name in index:
                raise LogError(f"line {header_line}: column {name} appears twice in the header")
            index[name] = i
    missing = [c for c in LOG_COLUMNS if c not in index]
    if missing:
        raise LogError(
            f"line {header_line}: missing column(s) {', '.join(missing)} in the header; "
            f"required: {', '.join(LOG_COLUMNS)}"
        )
    return [index[c] for c in LOG_COLUMNS]


def _iter_log(path: Path, elevation_from_horizontal: bool, dtype, chunk_rows: int):
    if path.is_dir():
        raise LogError("is a folder, not a CSV file")
    limits = log_limits(dtype)
    float32 = dtype is not None and np.dtype(dtype) == np.float32
    if elevation_from_horizontal:
        elevation_range, elevation_unit = _ELEVATION_H_RANGE, "deg from the horizontal"
    else:
        elevation_range = _ELEVATION_RANGE
        elevation_unit = (
            "deg from the vertical (angles from the horizontal: --elevation-from-horizontal)"
        )
    checker = _RowChecker(
        limits, elevation_range, elevation_unit, float32, elevation_from_horizontal
    )
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        header_cells = None
        header_line = 0
        columns: list[int] = []  # from the header line
        rows = 0
        block_lines: list[int] = []
        block_values: list[list[float]] = []
        previous_line = 0
        while True:
            start = previous_line + 1
            try:
                cells = next(reader)
            except StopIteration:
                break
            except csv.Error as err:
                raise LogError(
                    f"line {start}: malformed CSV ({_quote(str(err))[1:-1]}); "
                    f"unterminated quote from line {start}?"
                ) from None
            line = reader.line_num
            previous_line = line
            if not cells:
                continue
            if line != start:
                raise LogError(
                    f"line {start}: unterminated quote from line {start} (a quoted cell runs "
                    f"to line {line}); cells must not span lines"
                )
            c0 = cells[0]
            if not c0 or c0[0] in " \t#":  # (cheap test first: most rows start with a digit)
                s0 = c0.lstrip()
                if s0.startswith("#") or (not s0 and all(c.strip() == "" for c in cells)):
                    continue
            if header_cells is None:
                header_cells = [c.strip().lower() for c in cells]
                header_line = line
                columns = _header_index(header_cells, header_line)
                width = len(header_cells)
                continue
            rows += 1
            fast = False
            if len(cells) <= width:
                try:
                    values = [float(cells[k]) for k in columns]
                    total = sum(values)
                    fast = total - total == 0.0  # all finite (NaN and inf take the slow path)
                except (ValueError, IndexError):
                    pass
            if not fast:  # short or long rows, empty, non-numeric or non-finite cells
                try:
                    values = _parse_row(cells, columns, width, rows, line)
                except LogError:
                    if block_values:  # an earlier row of this block may be bad: it comes first
                        checker.chunk(rows - len(block_values), block_lines, block_values)
                    raise
            block_values.append(values)
            block_lines.append(line)
            if len(block_values) == chunk_rows:
                yield checker.chunk(rows - len(block_values) + 1, block_lines, block_values)
                block_lines, block_values = [], []
        if header_cells is None:
            raise LogError(f"no header line; required columns: {', '.join(LOG_COLUMNS)}")
        if block_values:
            final = checker.chunk(rows - len(block_values) + 1, block_lines, block_values)
        else:
            final = None
    if rows < 3:
        raise LogError(
            f"{rows} data row(s); at least 3 are needed (the filter initialises "
            "from two complete rows and updates from the third)"
        )
    if checker.complete < 2:
        raise LogError(
            f"{checker.complete} complete row(s) (range_m, bearing_deg and "
            "elevation_deg all present); at least 2 are needed to initialise the filter"
        )
    if final is not None:
        yield final


def _parse_row(cells, columns, width, row, line) -> list[float]:
    """One row's values, cell by cell, with the exact message of the first bad cell."""
    if len(cells) > width:
        raise LogError(f"row {row} (line {line}): {len(cells)} cells but the header has {width}")
    values = []
    for column, k in zip(LOG_COLUMNS, columns, strict=True):
        if k >= len(cells):
            raise LogError(f"{_where(row, line, column)}: the row has only {len(cells)} cells")
        values.append(
            _parse_cell(cells[k], row, line, column, optional=column in MEASUREMENT_COLUMNS)
        )
    return values


class _RowChecker:
    """Validates blocks of parsed rows (vectorised), carrying the previous row across blocks.

    The first bad row of a block is then re-checked cell by cell, so that the message (and the
    order of the checks) is the same whatever the block boundaries.
    """

    def __init__(self, limits, elevation_range, elevation_unit, float32, from_horizontal):
        self.limits = limits
        self.elevation_range = elevation_range
        self.elevation_unit = elevation_unit
        self.float32 = float32
        self.from_horizontal = from_horizontal
        self.previous_time = -math.inf
        self.origin = None
        self.previous_time32 = -math.inf
        self.complete = 0

    def chunk(self, first_row: int, lines, values) -> LogChunk:
        v = np.asarray(values, dtype=np.float64)
        t = v[:, 0]
        previous = np.concatenate([[self.previous_time], t[:-1]])
        step = t - previous
        lo_r, hi_r = self.limits.range_m
        lo_s, hi_s = self.limits.time_step_s
        lo_e, hi_e = self.elevation_range
        rng, brg, elev = v[:, 1], v[:, 2], v[:, 3]
        with np.errstate(invalid="ignore"):
            bad = np.isinf(v).any(axis=1) | np.isnan(v[:, [0, 4, 5, 6]]).any(axis=1)
            bad |= ~(step > 0)
            first = np.isinf(previous)
            bad |= ~first & ((step < lo_s) | (step > hi_s))
            bad |= (rng < lo_r) | (rng > hi_r)
            bad |= (brg < _BEARING_RANGE[0]) | (brg > _BEARING_RANGE[1])
            bad |= (elev < lo_e) | (elev > hi_e)
            bad |= (np.abs(v[:, 4:7]) > self.limits.observer_m).any(axis=1)
        if self.origin is None:
            self.origin = float(t[0])
        t32 = None
        if self.float32:
            # The filter sees float32 steps of the recentred times: they must stay positive
            # and within 0.1 % of the true steps (epoch times are recentred first, in float64).
            t32 = (t - self.origin).astype(np.float32)
            step32 = np.diff(np.concatenate([[self.previous_time32], t32]).astype(np.float64))
            with np.errstate(invalid="ignore"):
                off = np.abs(step32 - step) > _FLOAT32_STEP_TOLERANCE * np.abs(step)
            bad |= ~(step32 > 0) | (~first & off)
        if bad.any():
            i = int(np.argmax(bad))
            self._explain(first_row + i, lines[i], v[i], float(previous[i]), t32, i)
            raise AssertionError("unreachable: a bad row without a message")  # pragma: no cover
        self.previous_time = float(t[-1])
        if t32 is not None:
            self.previous_time32 = float(t32[-1])
        self.complete += int(np.isfinite(v[:, 1:4]).all(axis=1).sum())
        elevation_deg = v[:, 3]
        if self.from_horizontal:
            elevation_deg = 90.0 - elevation_deg
        bearing = np.deg2rad(brg)
        bearing = bearing - 2.0 * np.pi * np.round(bearing / (2.0 * np.pi))
        bearing = np.where(bearing <= -np.pi, bearing + 2.0 * np.pi, bearing)
        return LogChunk(
            first_row=first_row,
            line=np.asarray(lines, dtype=np.int64),
            time=t,
            z=np.stack([rng, bearing, np.deg2rad(elevation_deg)], axis=-1),
            observer_position=v[:, 4:7],
        )

    def _explain(self, row, line, v, previous, t32, i):
        """Raise the message for one bad row, checks in column order."""
        for j, column in enumerate(LOG_COLUMNS):  # (the parser refuses these first)
            x = float(v[j])
            if math.isinf(x) or (math.isnan(x) and column not in MEASUREMENT_COLUMNS):
                raise LogError(f"{_where(row, line, column)}: {x!r} is not a finite number")
        t = float(v[0])
        if not t > previous:
            raise LogError(
                f"{_where(row, line, TIME)}: {t!r} is not after the previous row's "
                f"{previous!r}; time must be strictly increasing"
            )
        lo_s, hi_s = self.limits.time_step_s
        step = t - previous
        if not math.isinf(previous) and (step < lo_s or step > hi_s):
            raise LogError(
                f"{_where(row, line, TIME)}: time step {step:g} s from the previous row is out "
                f"of range: allowed [{lo_s:g}, {hi_s:g}] s"
                + (" in float32 (float64 allows more)" if self.float32 else "")
            )
        unit_r = "m" + (" in float32 (float64 allows more)" if self.float32 else "")
        _check_range(float(v[1]), *self.limits.range_m, row, line, "range_m", unit_r)
        _check_range(float(v[2]), *_BEARING_RANGE, row, line, "bearing_deg", "deg")
        _check_range(float(v[3]), *self.elevation_range, row, line, "elevation_deg",
                     self.elevation_unit)  # fmt: skip
        for j, column in enumerate(OBSERVER_COLUMNS):
            bound = self.limits.observer_m
            _check_range(float(v[4 + j]), -bound, bound, row, line, column, "m")
        if t32 is not None:
            raise LogError(
                f"{_where(row, line, TIME)}: {t!r} is {t - self.origin:.17g} s after the first "
                f"row, where float32 cannot hold the step {step:g} s from the previous row "
                f"to {100 * _FLOAT32_STEP_TOLERANCE:g} %; use --dtype float64"
            )


class Origin(NamedTuple):
    """The origin a log is recentred on (its first row's), float64 as read.

    Attributes:
        time: s.
        observer_position: ``(3,)`` m.
    """

    time: float
    observer_position: np.ndarray


def log_origin(measurements) -> Origin:
    """The origin :func:`shift_origin` recentres on: the first row's time and position.

    Args:
        measurements: :class:`Measurements` or a :class:`LogChunk` (``(T, ...)`` leaves).

    Returns:
        :class:`Origin` with the first row's time and observer position ``(3,)``, float64.
    """
    time = np.asarray(measurements.time, dtype=np.float64)
    observer = np.asarray(measurements.observer_position, dtype=np.float64)
    return Origin(time=time[0], observer_position=observer[0].copy())


def shift_origin(measurements, dtype=None, *, origin: Origin | None = None) -> Measurements:
    """Recentre a log on an origin: time from it, observer positions from its position.

    The filter uses only time differences and observer displacements (its state is relative),
    so its output is unchanged, but float32 keeps its resolution on epoch times and large
    navigation coordinates. The shift is done in float64 (numpy), then cast to ``dtype``
    (default: the input's dtype). The input must still hold the differences: float64 (or
    :func:`read_log` with ``recentre=True``); a float32 input has already lost them. This is
    the one place the library shifts an origin (:func:`read_log` and the chunks of a streamed
    log go through it).

    Args:
        measurements: :class:`Measurements` (or a :class:`LogChunk`), ``time (T,)``, ``z
            (T, 3)``, ``observer_position (T, 3)``.
        dtype: dtype of the result.
        origin: the origin (:func:`log_origin`); default the first row's. A stream of chunks
            passes the first chunk's origin to every chunk.

    Returns:
        :class:`Measurements` of ``dtype``, recentred.
    """
    t = np.asarray(measurements.time, dtype=np.float64)
    obs = np.asarray(measurements.observer_position, dtype=np.float64)
    if origin is None:
        origin = log_origin(measurements)
    dtype = dtype or measurements.z.dtype
    return Measurements(
        time=jnp.asarray(t - origin.time, dtype=dtype),
        z=jnp.asarray(np.asarray(measurements.z), dtype=dtype),
        observer_position=jnp.asarray(obs - origin.observer_position, dtype=dtype),
    )


def write_log(path, measurements: Measurements, *, elevation_from_horizontal: bool = False):
    """Write measurements as a recorded log (the input format of :func:`read_log`).

    Bearing is written in [0, 360), elevation in the paper's convention (or from the
    horizontal, positive deeper, with ``elevation_from_horizontal``); NaN components become
    empty cells. Atomic.

    Args:
        path: the CSV file to write.
        measurements: :class:`jaxtma.scenario.Measurements` of one trajectory (``time (T,)``,
            ``z (T, 3)``, ``observer_position (T, 3)``).
        elevation_from_horizontal: write the elevation from the horizontal.
    """
    z = np.asarray(measurements.z, dtype=np.float64)
    t = np.asarray(measurements.time, dtype=np.float64)
    obs = np.asarray(measurements.observer_position, dtype=np.float64)
    bearing = np.rad2deg(np.mod(z[:, 1], 2.0 * np.pi))
    bearing = np.where(bearing >= 360.0, bearing - 360.0, bearing)
    elevation = np.rad2deg(z[:, 2])
    if elevation_from_horizontal:
        elevation = 90.0 - elevation
    table = np.column_stack([t, z[:, 0], bearing, elevation, obs])
    fmt = _formatter(measurements.z.dtype)
    rows = ([fmt(v) for v in row] for row in table.tolist())
    atomic_write_text(path, _csv_text(LOG_COLUMNS, rows))
