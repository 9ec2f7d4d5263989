"""Input and output at the edges: recorded CSV logs, per-sample track CSVs, parameter JSON.

Everything here runs in plain Python/numpy *before* any JAX tracing: user input is validated
once, at the boundary, and a bad file raises :class:`LogError` (a ``ValueError``) whose message
names the data row (1-based, the header excluded), the file line and the column.

Recorded log (input of ``jaxtma track``), CSV with a header line:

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

Track output (:func:`write_track`), one row per log row, columns :data:`TRACK_COLUMNS`:
time, estimated velocity and relative position (target minus observer), course [0, 360),
3-D speed, elevation of the estimated relative position (paper convention, from the vertical),
range and bearing [0, 360) of it, NIS (empty where the row was not fused), window statistic,
manoeuvre gate (0/1 for the hard gate, a value in [0, 1] for the soft one), fused flag and the
covariance diagonal. Rows before initialisation have empty estimate cells. Floats are written
with the shortest text that reads back to the same float64 (``repr``), or 9 significant digits
for float32 results.

Output files (every file the command line writes goes through :func:`atomic_writer`): the text
goes to a temporary file in the destination's folder and replaces the destination with
``os.replace`` only once it is complete, so a failure (or a bad row late in a streamed log)
leaves the destination as it was. A symbolic link is followed and its target replaced (the
link stays); a path that is or resolves to an input, a folder, a FIFO, a device, a socket or a
path ending in ``/`` is refused (:func:`check_output_path`). A replaced file keeps its mode; a
new one gets ``0666`` less the umask, as ``open`` would give it.

Parameter JSON (:func:`save_params`, :func:`load_params`; also the shipped presets in
``jaxtma/presets/``, :func:`load_preset`)::

    {"filter": "ukf",
     "params": {"fudge": 10.0, "threshold": 30.578, "sigma_w": 0.04, "gate_temperature": 1.0,
                "alpha": 0.5, "beta": 2.0, "kappa": 0.0, "sigma_range_m": 10.0,
                "sigma_bearing_deg": 0.33, "sigma_elevation_deg": 0.33},
     "config": {"detector": "full", "gate": "hard", "window": 5, "min_on": 0},
     ...any other top-level keys (provenance, results) are ignored on load}

``"filter"`` is ``"ukf"``, ``"ekf"`` or ``"imm"`` (a file without it, as written before filters
became values, is a UKF file); ``"params"`` holds that filter's schema keys in user units
(:data:`jaxtma.params.UKF_SCHEMA`, :data:`jaxtma.params.IMM_SCHEMA`; degrees at the edges, as
everywhere) and ``"config"`` the filter value's static fields. A missing key, or ``null``, takes
the default (``threshold``: the chi-square 99 % quantile for the file's detector and window). An
unknown key inside ``"params"`` or ``"config"`` is an error (a misspelt field must not be
silently dropped), and so is a parameter key at the top level (a flat file). Values are
validated by the filter's schema before anything is traced.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import geometry
from jaxtma import params as params_lib
from jaxtma._checks import short as _short
from jaxtma.filters import FILTER_CLASSES
from jaxtma.filters.base import Estimates, StepInfo
from jaxtma.scenario import Measurements

__all__ = [
    "LogError",
    "LOG_COLUMNS",
    "TRACK_COLUMNS",
    "read_log",
    "write_log",
    "shift_origin",
    "track_table",
    "format_track_rows",
    "write_track",
    "iter_log",
    "LogChunk",
    "LogLimits",
    "LIMITS_FLOAT64",
    "LIMITS_FLOAT32",
    "log_limits",
    "check_output_path",
    "atomic_writer",
    "filter_to_dict",
    "filter_from_dict",
    "params_to_dict",
    "params_from_dict",
    "save_params",
    "load_params",
    "preset_names",
    "load_preset",
    "to_jsonable",
    "atomic_write_text",
]

TIME = "time_s"
MEASUREMENT_COLUMNS = ("range_m", "bearing_deg", "elevation_deg")
OBSERVER_COLUMNS = ("observer_x_m", "observer_y_m", "observer_z_m")
#: Required input columns, in the order :func:`write_log` writes them.
LOG_COLUMNS = (TIME, *MEASUREMENT_COLUMNS, *OBSERVER_COLUMNS)

_COV_COLUMNS = (
    "var_vx_m2_s2",
    "var_vy_m2_s2",
    "var_vz_m2_s2",
    "var_rx_m2",
    "var_ry_m2",
    "var_rz_m2",
)
_ESTIMATE_COLUMNS = (
    "vx_mps",
    "vy_mps",
    "vz_mps",
    "rx_m",
    "ry_m",
    "rz_m",
    "course_deg",
    "speed_mps",
    "elevation_deg",
    "range_m",
    "bearing_deg",
)
#: Columns of the per-sample track CSV written by :func:`write_track`.
TRACK_COLUMNS = (
    TIME,
    *_ESTIMATE_COLUMNS,
    "nis",
    "window_statistic",
    "maneuver",
    "fused",
    *_COV_COLUMNS,
)

_BEARING_RANGE = (-180.0, 360.0)
_ELEVATION_RANGE = (0.0, 180.0)
_ELEVATION_H_RANGE = (-90.0, 90.0)
_MISSING_TEXT = ("", "nan")


class LogError(ValueError):
    """A recorded log that cannot be used; the message names the row, line and column."""


# --------------------------------------------------------------------------------------------
# Output files: path checks and atomic writes


def check_output_path(path, *, inputs=(), flag: str = "output") -> Path:
    """Check a file that is about to be written; returns the path that will be replaced.

    Rules (the same for every file the command line writes):

    * a path ending in ``/`` is refused (it names a folder, not a file), and so is a folder;
    * a symbolic link is followed: the file it points to is the one replaced (atomically), and
      the link is kept;
    * anything that exists and is not a regular file (a FIFO, a device, a socket) is refused;
    * a path that is, or resolves to, one of ``inputs`` (the same file by ``os.path.samefile``,
      so hard links and symlinks count) is refused: an output never overwrites an input;
    * the folder must exist and be writable.

    Raises:
        ValueError: for a refused path (the message names ``flag`` and why).
        OSError: (``FileNotFoundError``, ``PermissionError``) for a missing or read-only
            folder.
    """
    text = os.fspath(path)
    label = f"{flag} {text}" if flag else text
    if text == "":
        raise ValueError(f"{flag}: empty path; give a file name")
    if text.endswith(("/", os.sep)) or (os.altsep and text.endswith(os.altsep)):
        raise ValueError(f"{label}: ends with '/'; give a file name, not a folder")
    target = Path(os.path.realpath(text))
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{label}: is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(
                f"{label}: is not a regular file (a FIFO, device or socket); refusing to write "
                "to it"
            )
    for source in inputs:
        if source is None:
            continue
        same = os.path.realpath(os.fspath(source)) == str(target)
        if not same and st is not None:
            try:
                same = os.path.samefile(os.fspath(source), target)
            except OSError:
                same = False
        if same:
            raise ValueError(
                f"{label}: is the input {os.fspath(source)}; choose another output file"
            )
    folder = target.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"{label}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"{label}: folder {folder} is not writable")
    return target


def _umask() -> int:
    """The process umask (read from /proc where possible: ``os.umask`` has to set it to read)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_writer(path, *, inputs=(), flag: str = "output", binary: bool = False):
    """Context manager: a file handle (text, or bytes with ``binary``) whose content replaces
    ``path`` atomically on exit.

    The text goes to a temporary file in the destination's folder (the symlink target's, for a
    link), which is flushed, fsynced and renamed over the destination only when the ``with``
    block ends without an exception; on any exception it is deleted and the destination is
    left as it was (so nothing partial is ever visible). The new file gets the mode of the file
    it replaces, or ``0666`` less the umask for a new file (as ``open`` would give it);
    ownership is the writer's. The path is checked first (:func:`check_output_path`).

    Raises:
        ValueError, OSError: see :func:`check_output_path`; OSError from writing.
    """
    target = check_output_path(path, inputs=inputs, flag=flag)
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        opened = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8")
        with opened as fh:
            yield fh
            fh.flush()
            os.fchmod(fh.fileno(), mode)
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path, text: str, *, inputs=(), flag: str = "output") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_writer`: every file the command
    line writes goes through it).

    Raises:
        ValueError: for a refused path (:func:`check_output_path`).
        OSError: if the folder does not exist or is not writable; ``path`` is then unchanged.
    """
    with atomic_writer(path, inputs=inputs, flag=flag) as fh:
        fh.write(text)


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
    """:data:`LIMITS_FLOAT32` for a float32 ``dtype``, else :data:`LIMITS_FLOAT64`."""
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
    """``repr`` of a float, or ``%g`` for a long one that it gives exactly (1e+15, not
    1000000000000000.0)."""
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
    if recentre:
        time, observer = time - time[0], observer - observer[0]
    dtype = dtype or jnp.result_type(float)
    return Measurements(
        time=jnp.asarray(time, dtype=dtype),
        z=jnp.asarray(z, dtype=dtype),
        observer_position=jnp.asarray(observer, dtype=dtype),
    )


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


def shift_origin(measurements: Measurements, dtype=None) -> Measurements:
    """Recentre a log on its first row: time from 0, observer positions from the first one.

    The filter uses only time differences and observer displacements (its state is relative),
    so its output is unchanged, but float32 keeps its resolution on epoch times and large
    navigation coordinates. The shift is done in float64 (numpy), then cast to ``dtype``
    (default: the input's dtype). The input must still hold the differences: float64 (or
    :func:`read_log` with ``recentre=True``); a float32 input has already lost them.
    """
    t = np.asarray(measurements.time, dtype=np.float64)
    obs = np.asarray(measurements.observer_position, dtype=np.float64)
    dtype = dtype or measurements.z.dtype
    return Measurements(
        time=jnp.asarray(t - t[0], dtype=dtype),
        z=jnp.asarray(np.asarray(measurements.z), dtype=dtype),
        observer_position=jnp.asarray(obs - obs[0], dtype=dtype),
    )


def write_log(path, measurements: Measurements, *, elevation_from_horizontal: bool = False):
    """Write measurements as a recorded log (the input format of :func:`read_log`).

    Bearing is written in [0, 360), elevation in the paper's convention (or from the
    horizontal, positive deeper, with ``elevation_from_horizontal``); NaN components become
    empty cells. Atomic.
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


# --------------------------------------------------------------------------------------------
# Track output


def _angles(x):
    # Op by op, not under jit: a fused computation rounds differently (range by an ulp), and
    # the written track must not depend on how it was computed.
    v, r = x[:, :3], x[:, 3:]
    rng, brg, elev = geometry.cartesian_to_polar(r)
    return geometry.wrap_to_2pi(geometry.course(v)), rng, geometry.wrap_to_2pi(brg), elev


def _track_angles(x):
    """Course, range, bearing, elevation (rad) of ``x (T, 6)`` float64, as numpy float64.

    Rows are padded to a power of two (at least 256): each array operation compiles once per
    shape, so a stream of chunks and its shorter last chunk compile at most twice.
    """
    T = x.shape[0]
    size = max(256, 1 << max(T - 1, 0).bit_length())
    padded = np.concatenate([x, np.ones((size - T, x.shape[1]), x.dtype)]) if size > T else x
    return tuple(np.asarray(a, dtype=np.float64)[:T] for a in _angles(padded))


def track_table(measurements: Measurements, estimates: Estimates, info: StepInfo) -> np.ndarray:
    """Per-sample track table ``(T, len(TRACK_COLUMNS))`` float64, NaN = empty cell.

    Degrees for angles (course and bearing in [0, 360), elevation from the vertical).
    """
    x = np.asarray(estimates.x, dtype=np.float64)
    P = np.asarray(estimates.P, dtype=np.float64)
    init = np.asarray(info.initialised, dtype=bool)
    fused = np.asarray(info.fused, dtype=bool)
    v, r = x[:, :3], x[:, 3:]
    course, rng, brg, elev = _track_angles(x)
    course = np.rad2deg(course)
    brg = np.rad2deg(brg)
    # Rounding can put 359.99999999999997 at 360.0 after the degree conversion.
    course = np.where(course >= 360.0, course - 360.0, course)
    brg = np.where(brg >= 360.0, brg - 360.0, brg)
    estimate = np.column_stack(
        [
            v,
            r,
            course,
            np.linalg.norm(v, axis=-1),
            np.rad2deg(np.asarray(elev, dtype=np.float64)),
            np.asarray(rng, dtype=np.float64),
            brg,
        ]
    )
    variances = np.diagonal(P, axis1=-2, axis2=-1)
    estimate = np.where(init[:, None], estimate, np.nan)
    variances = np.where(init[:, None], variances, np.nan)
    nis = np.where(fused, np.asarray(info.nis, dtype=np.float64), np.nan)
    return np.column_stack(
        [
            np.asarray(measurements.time, dtype=np.float64),
            estimate,
            nis,
            np.asarray(info.statistic, dtype=np.float64),
            np.asarray(info.gate, dtype=np.float64),
            fused.astype(np.float64),
            variances,
        ]
    )


def format_track_rows(time, table, dtype, time_dtype=np.float64) -> str:
    """CSV text (no header) of track rows: ``time (n,)`` and :func:`track_table` ``(n, 22)``.

    Floats as the module docstring says (``repr`` of float64, 9 significant digits for a
    float32 ``dtype``; ``time`` by ``time_dtype``); non-finite cells empty; the fused flag
    and a hard gate as integers.
    """

    def column(values, kind):
        values = np.asarray(values, dtype=np.float64)
        fmt = "{:.9g}".format if np.dtype(kind) == np.float32 else repr
        cells = list(map(fmt, values.tolist()))  # map, not a lambda per cell: 2e7 cells/1e6 rows
        for i in np.flatnonzero(~np.isfinite(values)).tolist():
            cells[i] = ""
        return cells

    table = np.asarray(table, dtype=np.float64)
    if table.shape[0] == 0:
        return ""
    fused, maneuver = TRACK_COLUMNS.index("fused"), TRACK_COLUMNS.index("maneuver")
    out = [column(time, time_dtype)]
    for j in range(1, len(TRACK_COLUMNS)):
        if j == fused:
            out.append(["1" if v else "0" for v in table[:, j].tolist()])
        elif j == maneuver:
            gate = table[:, j]
            cells = column(gate, dtype)
            for i in np.flatnonzero((gate == 0.0) | (gate == 1.0)).tolist():
                cells[i] = str(int(gate[i]))
            out.append(cells)
        else:
            out.append(column(table[:, j], dtype))
    return "\n".join(map(",".join, zip(*out, strict=True))) + "\n"


def write_track(path, measurements: Measurements, estimates: Estimates, info: StepInfo):
    """Write the per-sample track CSV (columns :data:`TRACK_COLUMNS`), atomically.

    Args:
        path: output CSV (checked by :func:`check_output_path`).
        measurements: the log the filter ran on (its ``time`` is written, formatted by its
            dtype: pass the float64 times as read to keep epoch times exact).
        estimates: ``run_filter`` estimates, ``x (T, 6)``, ``P (T, 6, 6)``.
        info: ``run_filter`` step info.
    """
    table = track_table(measurements, estimates, info)
    text = format_track_rows(
        measurements.time, table, estimates.x.dtype, time_dtype=measurements.time.dtype
    )
    atomic_write_text(path, ",".join(TRACK_COLUMNS) + "\n" + text)


# --------------------------------------------------------------------------------------------
# Parameter JSON


def _kinds() -> dict:
    return {cls.kind: cls for cls in FILTER_CLASSES}


def _kind(data: dict, prefix: str) -> str:
    """The ``"filter"`` of a parameter dict (default ``"ukf"``), one of the known kinds."""
    kind = data.get("filter", "ukf")
    kinds = _kinds()
    if not isinstance(kind, str) or kind not in kinds:
        raise ValueError(f"{prefix}filter = {_short(kind)}: allowed {', '.join(map(repr, kinds))}")
    return kind


def filter_to_dict(filter) -> dict:
    """``{"filter": kind, "config": {...static fields...}}`` of a filter value."""
    inner = getattr(filter, "filter", filter)  # a Vmapped wrapper is saved as its filter
    return {"filter": inner.kind, "config": dict(inner._asdict())}


def filter_from_dict(data: dict, source: str = ""):
    """The filter value of ``{"filter": kind, "config": {...}}`` (kind default ``"ukf"``).

    Raises:
        ValueError: naming the key, for an unknown kind or config field or a bad value.
    """
    prefix = f"{source}: " if source else ""
    kind = _kind(data, prefix)
    kinds = _kinds()
    cls = kinds[kind]
    config = _section(data, "config", cls._fields, prefix)
    for key, value in config.items():
        default = cls._field_defaults[key]
        if isinstance(default, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{prefix}config.{key} = {_short(value)}: must be an integer")
        elif isinstance(default, str) and not isinstance(value, str):
            raise ValueError(f"{prefix}config.{key} = {_short(value)}: must be a string")
        config[key] = value
    filt = cls(**config)
    try:
        filt.validate()
    except ValueError as err:
        raise ValueError(f"{prefix}config.{err}") from None
    return filt


def params_to_dict(filter, params) -> dict:
    """``{"filter": ..., "params": {...user units, degrees...}, "config": {...}}``."""
    out = filter_to_dict(filter)
    return {
        "filter": out["filter"],
        "params": params_lib.to_user(filter.schema, params),
        "config": out["config"],
    }


def _section(data, name, allowed, source):
    section = data.get(name, {})
    if section is None:
        section = {}
    if not isinstance(section, dict):
        raise ValueError(f"{source}{name}: must be an object, got {type(section).__name__}")
    unknown = sorted(set(section) - set(allowed))
    if unknown:
        raise ValueError(
            f"{source}{name}: unknown field {_short(unknown[0])}; allowed: {', '.join(allowed)}"
        )
    return {k: v for k, v in section.items() if v is not None}


def params_from_dict(
    data: dict,
    *,
    expect=None,
    overrides: dict | None = None,
    dtype=None,
    source: str = "",
):
    """Validated ``(filter, params)`` from a parameter dict (the JSON format).

    Args:
        data: ``{"filter": ..., "params": {...}, "config": {...}, ...}``; other top-level keys
            are ignored; missing or null fields take the defaults.
        expect: a filter class or value; if given, the file must hold that kind of filter.
        overrides: flat ``{field: value}`` over both sections (e.g. from CLI flags); ``None``
            values are ignored.
        dtype: dtype of the parameter leaves (default: the JAX default float).
        source: prefix for error messages (e.g. the file name).

    Raises:
        ValueError: naming the field (``params.fudge``...) and its allowed range.
    """
    prefix = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise ValueError(f"{prefix}top level must be a JSON object")
    kind = _kind(data, prefix)
    kinds = _kinds()
    cls = kinds.get(kind)
    flat = sorted(k for k in data if cls is not None and k in cls.schema.keys())
    if flat:
        raise ValueError(
            f'{prefix}{flat[0]} is at the top level: filter parameters go under "params" '
            f'(format: {{"filter": "{kind}", "params": {{"{flat[0]}": ...}}}})'
        )
    if expect is not None and kind in kinds and expect.kind != kind:
        raise ValueError(
            f'{prefix}holds {kind!r} parameters ("filter": {kind!r}); expected {expect.kind!r}'
        )
    data = dict(data)
    config = dict(data.get("config") or {})
    p = (
        dict(data.get("params") or {})
        if isinstance(data.get("params"), dict)
        else data.get("params")
    )
    if overrides:
        if cls is None:
            raise ValueError(f"{prefix}filter = {kind!r}: allowed {', '.join(map(repr, kinds))}")
        if not isinstance(p, dict):
            p = {}
        for key, value in overrides.items():
            if value is None:
                continue
            if key in cls.schema.keys():
                p[key] = value
            elif key in cls._fields:
                config[key] = value
            else:
                raise ValueError(
                    f"{key} does not apply to the {kind.upper()}; allowed: "
                    f"{', '.join(cls.schema.keys() + cls._fields)}"
                )
    data["config"], data["params"] = config, p
    filt = filter_from_dict(data, source)
    values = _section(data, "params", filt.schema.keys(), prefix)
    try:
        params = filt.make_params(dtype=dtype, **values)
    except ValueError as err:
        raise ValueError(f"{prefix}params.{err}") from None
    return filt, params


def save_params(path, filter, params, extra: dict | None = None, *, inputs=()):
    """Write a parameter JSON (atomic, :func:`atomic_write_text`; ``inputs``: files it must not
    replace); ``extra`` top-level keys are added via :func:`to_jsonable` and ignored by
    :func:`load_params`."""
    data = params_to_dict(filter, params)
    for key, value in (extra or {}).items():
        if key in data:
            raise ValueError(f"extra key {key!r} clashes with the parameter sections")
        data[key] = to_jsonable(value)
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n", inputs=inputs)


def _read_json(path: Path, what: str):
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a UTF-8 text file ({err.reason})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    except (ValueError, OverflowError, RecursionError) as err:  # e.g. a 5000-digit integer
        raise ValueError(f"{path}: {what}: {str(err)[:200]}") from None


def load_params(path, *, expect=None, overrides: dict | None = None, dtype=None):
    """Read a parameter JSON (see the module docstring) and validate it.

    Args:
        path: the file.
        expect: a filter class or value; the file must hold that kind of filter.
        overrides: flat ``{field: value}`` applied over the file (``None`` values ignored).
        dtype: leaf dtype.

    Returns:
        ``(filter, params)``: the filter value and its params container.

    Raises:
        ValueError: for malformed JSON or a bad field, naming the file and the field.
        OSError: if the file cannot be read.
    """
    path = Path(path)
    data = _read_json(path, "cannot read the parameters")
    return params_from_dict(data, expect=expect, overrides=overrides, dtype=dtype, source=str(path))


def preset_names() -> tuple[str, ...]:
    """Names of the shipped presets (``jaxtma/presets/<name with _>.json``), with ``-``."""
    from importlib import resources

    files = resources.files("jaxtma.presets").iterdir()
    return tuple(sorted(f.name[:-5].replace("_", "-") for f in files if f.name.endswith(".json")))


def load_preset(name: str, *, expect=None, overrides: dict | None = None, dtype=None):
    """``(filter, params)`` of a shipped preset by name (e.g. ``"tuned-mixed"``).

    Raises:
        ValueError: for an unknown name (the allowed names listed) or a bad override.
    """
    from importlib import resources

    names = preset_names()
    if name not in names:
        raise ValueError(f"preset = {name!r}: allowed {', '.join(names)}")
    ref = resources.files("jaxtma.presets").joinpath(name.replace("-", "_") + ".json")
    data = json.loads(ref.read_text(encoding="utf-8"))
    return params_from_dict(
        data, expect=expect, overrides=overrides, dtype=dtype, source=f"preset {name}"
    )


# --------------------------------------------------------------------------------------------
# JSON values


def to_jsonable(obj):
    """Plain JSON value of ``obj``: numpy/JAX scalars and arrays (nested lists), NamedTuples
    (objects), dicts, lists, tuples, paths (strings), dtypes (names).

    Non-finite floats (NaN, +-inf) become ``None`` (JSON ``null``); JSON has no infinities.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return {k: to_jsonable(v) for k, v in obj._asdict().items()}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (np.dtype, type)) and obj is not None:
        try:
            return np.dtype(obj).name
        except TypeError:
            return str(obj)
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(obj)
        if arr.dtype == np.bool_:
            return arr.tolist()
        if np.issubdtype(arr.dtype, np.integer):
            return arr.tolist()
        if np.issubdtype(arr.dtype, np.floating):
            return _clean_floats(arr.astype(np.float64).tolist())
        return to_jsonable(arr.tolist())
    raise TypeError(f"to_jsonable: cannot convert {type(obj).__name__}")


def _clean_floats(value):
    if isinstance(value, list):
        return [_clean_floats(v) for v in value]
    return value if math.isfinite(value) else None
