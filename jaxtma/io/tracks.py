"""Track tables: the per-sample track CSV of ``jaxtma track``, and the pipeline that makes it.

Track output (:func:`write_track`, :func:`track_log`), one row per log row, columns
:data:`TRACK_COLUMNS`: time, estimated velocity and relative position (target minus observer),
course [0, 360), 3-D speed, elevation of the estimated relative position (paper convention,
from the vertical), range and bearing [0, 360) of it, NIS (empty where the row was not fused),
window statistic, manoeuvre gate (0/1 for the hard gate, a value in [0, 1] for the soft one),
fused flag and the covariance diagonal. Rows before initialisation have empty estimate cells.
Floats are written with the shortest text that reads back to the same float64 (``repr``), or 9
significant digits for float32 results.

The table is plain numpy: the angles are computed in the estimates' dtype with the formulas of
:func:`jaxtma.geometry.cartesian_to_polar`, :func:`~jaxtma.geometry.course` and
:func:`~jaxtma.geometry.wrap_to_2pi`. They agree with those JAX functions to a few ulps, not bit
for bit: libm's ``hypot`` and XLA's compiled one round differently (XLA may contract
``1 + t**2`` into a fused multiply-add, depending on the CPU), as every CPU's XLA code does.

:func:`track_log` is the whole ``jaxtma track`` pipeline as a library call: read and validate
the log in chunks (:func:`jaxtma.io.logs.iter_log`), recentre them on the first row
(:func:`jaxtma.io.logs.shift_origin`), filter them with the scan carry carried across
(:func:`jaxtma.filters.drivers.stream_filter`), and write the table as it goes to a temporary
file that replaces the output only once the whole log has been read
(:func:`jaxtma.io.files.atomic_writer`). It returns a :class:`TrackResult`.
"""

from __future__ import annotations

import collections
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma.filters import drivers
from jaxtma.filters.base import Estimates, StepInfo
from jaxtma.io import logs
from jaxtma.io.files import atomic_write_text, atomic_writer
from jaxtma.io.logs import TIME, Origin
from jaxtma.scenario import Measurements

__all__ = [
    "TRACK_COLUMNS",
    "track_table",
    "format_track_rows",
    "write_track",
    "TrackResult",
    "track_log",
]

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


_TWO_PI = 2.0 * np.pi


def _wrap_to_2pi(a):
    w = a - _TWO_PI * np.floor(a / _TWO_PI)
    return np.where(w >= _TWO_PI, w - _TWO_PI, w)


def _track_angles(x):
    """Course, range, bearing, elevation (rad) of ``x (T, 6)``, computed in x's dtype, as
    float64."""
    v, r = x[:, :3], x[:, 3:]
    horizontal = np.hypot(r[:, 0], r[:, 1])
    rng = np.sqrt(horizontal**2 + r[:, 2] ** 2)
    angles = (
        _wrap_to_2pi(np.arctan2(v[:, 0], v[:, 1])),
        rng,
        _wrap_to_2pi(np.arctan2(r[:, 0], r[:, 1])),
        np.arctan2(horizontal, r[:, 2]),
    )
    return tuple(np.asarray(a, dtype=np.float64) for a in angles)


def track_table(measurements: Measurements, estimates: Estimates, info: StepInfo) -> np.ndarray:
    """Per-sample track table ``(T, len(TRACK_COLUMNS))`` float64, NaN = empty cell.

    Degrees for angles (course and bearing in [0, 360), elevation from the vertical).
    """
    x = np.asarray(estimates.x)
    # The angles in the filter's dtype (dtype follows the inputs), the table in float64.
    work = np.float32 if x.dtype == np.float32 else np.float64
    course, rng, brg, elev = _track_angles(x.astype(work))
    x = x.astype(np.float64)
    P = np.asarray(estimates.P, dtype=np.float64)
    init = np.asarray(info.initialised, dtype=bool)
    fused = np.asarray(info.fused, dtype=bool)
    v, r = x[:, :3], x[:, 3:]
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
# The track pipeline


class TrackResult(NamedTuple):
    """What :func:`track_log` did: counts over the whole log and the final estimate.

    Attributes:
        rows: data rows read and filtered.
        fused: rows fused (used in an update).
        missing: rows with at least one empty measurement cell.
        maneuver_on: rows whose manoeuvre gate is above 0.5.
        repairs: rows whose covariance update needed a repair.
        first_initialised_row: 1-based data row of the first estimate (``None``: none).
        final: the last row of the track table, ``{column: value}`` over
            :data:`TRACK_COLUMNS` (float64; NaN for an empty cell).
        nonfinite_row: 1-based data row of the first row whose estimate is not finite (NaN
            or infinite) where a number belongs, or ``None``. When set, nothing was written.
        nonfinite_line: the file line of that row, or ``None``.
        written: the output file was written (replaced); ``False`` exactly when
            ``nonfinite_row`` is set.
    """

    rows: int
    fused: int
    missing: int
    maneuver_on: int
    repairs: int
    first_initialised_row: int | None
    final: dict[str, float]
    nonfinite_row: int | None
    nonfinite_line: int | None
    written: bool


_COLUMN = {c: i for i, c in enumerate(TRACK_COLUMNS)}
# Every cell that should hold a number once initialised: estimates and variances.
_ESTIMATE_CELLS = [_COLUMN[c] for c in (*_ESTIMATE_COLUMNS, *_COV_COLUMNS)]


class _Totals:
    """The counts of :class:`TrackResult`, accumulated over the chunks."""

    def __init__(self):
        self.rows = self.fused = self.missing = self.gate_on = self.repairs = 0
        self.first_init: int | None = None
        self.last_row = np.full(len(TRACK_COLUMNS), np.nan)
        self.nonfinite: tuple[int, int] | None = None  # (row, line) of the first one

    def add(self, chunk: logs.LogChunk, info: StepInfo, table: np.ndarray) -> None:
        fused = np.asarray(info.fused)
        init = np.asarray(info.initialised)
        self.rows += len(chunk.time)
        self.fused += int(fused.sum())
        self.missing += int((~np.all(np.isfinite(chunk.z), axis=1)).sum())
        self.gate_on += int((np.asarray(info.gate) > 0.5).sum())
        self.repairs += int(np.asarray(info.repaired).sum())
        if self.first_init is None and init.any():
            self.first_init = chunk.first_row + int(np.argmax(init))
        self.last_row = table[-1]
        # NIS where fused, window statistic and gate everywhere.
        ok = np.where(init, np.all(np.isfinite(table[:, _ESTIMATE_CELLS]), axis=1), True)
        ok &= np.where(fused, np.isfinite(table[:, _COLUMN["nis"]]), True)
        ok &= np.isfinite(table[:, _COLUMN["window_statistic"]])
        ok &= np.isfinite(table[:, _COLUMN["maneuver"]])
        if not ok.all():
            i = int(np.argmax(~ok))
            self.nonfinite = (chunk.first_row + i, int(chunk.line[i]))

    def result(self) -> TrackResult:
        row, line = self.nonfinite if self.nonfinite is not None else (None, None)
        return TrackResult(
            rows=self.rows,
            fused=self.fused,
            missing=self.missing,
            maneuver_on=self.gate_on,
            repairs=self.repairs,
            first_initialised_row=self.first_init,
            final=dict(zip(TRACK_COLUMNS, self.last_row.tolist(), strict=True)),
            nonfinite_row=row,
            nonfinite_line=line,
            written=self.nonfinite is None,
        )


class _NonFinite(Exception):
    """The filter's output went non-finite at a row (raised to abandon the output file)."""


def track_log(
    log,
    output,
    filter,
    params,
    *,
    dtype=None,
    elevation_from_horizontal: bool = False,
    chunk_rows: int = logs.DEFAULT_CHUNK_ROWS,
    flag: str = "output",
) -> TrackResult:
    """Filter a recorded log and write its track CSV: the whole ``jaxtma track`` pipeline.

    The log streams: it is read and validated (:func:`jaxtma.io.logs.iter_log`, the limits of
    ``dtype``) and filtered in chunks of ``chunk_rows`` rows (one compiled chunk function, the
    scan carry carried across: :func:`jaxtma.filters.drivers.stream_filter`, equal bit for bit to
    one pass over the whole log), each chunk recentred on the log's first row in float64
    before the cast to ``dtype`` (:func:`jaxtma.io.logs.shift_origin`: the filter only sees
    differences, so float32 keeps its precision on epoch times and large navigation
    coordinates). The table (:func:`track_table`; the times as read, float64) is written as it
    goes to a temporary file beside ``output`` that replaces it only once the whole log has
    been read (:func:`jaxtma.io.files.atomic_writer`): memory does not grow with the log's
    length, and a bad row anywhere, or too few rows, leaves ``output`` as it was.

    If the estimates go non-finite (which the log limits are there to prevent), the rest of
    the log is still validated (a bad row there is still a :class:`LogError`), nothing is
    written, and the result names the first such row (``nonfinite_row``).

    This function does not enable x64: for ``dtype`` float64 the caller enables it first.

    Args:
        log: the recorded log (format: :mod:`jaxtma.io.logs`).
        output: the track CSV to write (columns :data:`TRACK_COLUMNS`); checked by
            :func:`jaxtma.io.files.check_output_path` (never the log itself).
        filter: a filter value (e.g. ``UKF()``, from :func:`jaxtma.io.settings.load_params`).
        params: its parameters.
        dtype: computation dtype (float32 or float64); default the JAX default float.
        elevation_from_horizontal: the log's elevation column is from the horizontal
            (:func:`jaxtma.io.logs.read_log`).
        chunk_rows: rows per chunk (the compiled length of the filter's chunk function).
        flag: how messages about ``output`` name it (e.g. ``"--output"``).

    Returns:
        :class:`TrackResult`: the counts the command prints, the final row, and whether the
        output was written.

    Raises:
        LogError: for a bad log (naming the file, row, line and column); nothing written.
        ValueError, OSError: for a refused or unwritable output, or an unreadable log.
    """
    dtype = np.dtype(dtype) if dtype is not None else np.dtype(jnp.result_type(float))
    totals = _Totals()
    held: collections.deque[logs.LogChunk] = collections.deque()
    origin: Origin | None = None

    def measurements(reader):
        nonlocal origin
        for chunk in reader:
            if totals.nonfinite is not None:
                continue  # validate the rest of the log (a bad row is still bad input)
            if origin is None:
                origin = logs.log_origin(chunk)
            held.append(chunk)
            yield logs.shift_origin(chunk, dtype, origin=origin)

    try:
        with atomic_writer(output, inputs=[log], flag=flag) as fh:
            fh.write(",".join(TRACK_COLUMNS) + "\n")
            reader = logs.iter_log(
                log,
                elevation_from_horizontal=elevation_from_horizontal,
                dtype=dtype,
                chunk_rows=chunk_rows,
            )
            chunks = measurements(reader)
            for est, info in drivers.stream_filter(filter, params, chunks, chunk_length=chunk_rows):
                chunk = held.popleft()
                # The file's numpy values: track_table only reads them (np.asarray).
                meas = Measurements(
                    cast(jax.Array, chunk.time),
                    cast(jax.Array, chunk.z),
                    cast(jax.Array, chunk.observer_position),
                )
                table = track_table(meas, est, info)
                totals.add(chunk, info, table)
                if totals.nonfinite is not None:
                    continue
                fh.write(format_track_rows(chunk.time, table, dtype))
            if totals.nonfinite is not None:
                raise _NonFinite()
    except _NonFinite:
        pass
    return totals.result()
