"""Track tables: the per-sample track CSV of ``jaxtma track``, and the pipeline that makes it.

Track output (:func:`write_track`, :func:`track_log`), one row per log row, columns
:data:`TRACK_COLUMNS`: time, estimated velocity and relative position (target minus observer),
course [0, 360), 3-D speed, elevation of the estimated relative position (paper convention,
from the vertical), range and bearing [0, 360) of it, NIS (empty where the row was not fused),
window statistic, manoeuvre gate (0/1 for the hard gate, a value in [0, 1] for the soft one;
for the IMM, the high-noise mode probability), fused flag (0/1 on every row), the covariance
diagonal (``var_*``) and, appended at the end in 0.3, the covariance terms within the velocity
block and within the position block (``cov_*``) that the course, speed and elevation
uncertainties need (:func:`track_sigmas`; the velocity-position cross terms do not enter them).
Rows before initialisation have every cell empty except time and fused (0): no estimate, no
statistic, no gate yet. Floats are written with the precision they carry: 10 significant
digits for a float64 run (``%.10g``: the filter's results agree across CPUs to about 1e-12
relative, so more digits would be noise), 7 for a float32 run (``%.7g``); the time column is
the log's own, written so that it reads back exactly (``repr``).

A truth file (:func:`read_truth`, :func:`write_truth`) is a CSV with a header and the columns
:data:`TRUTH_COLUMNS`: time and the true filter state (target velocity and target minus
observer position, the simulator's ``Truth.state``), in any order; the track figure
(:func:`jaxtma.plots.track_figure`) draws the errors of the rows whose time it holds.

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
    "TRUTH_COLUMNS",
    "TrackSigmas",
    "track_table",
    "track_sigmas",
    "read_track",
    "read_truth",
    "write_truth",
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
_CROSS_COLUMNS = (
    "cov_vx_vy_m2_s2",
    "cov_vx_vz_m2_s2",
    "cov_vy_vz_m2_s2",
    "cov_rx_ry_m2",
    "cov_rx_rz_m2",
    "cov_ry_rz_m2",
)
# (row, column) of P for each cross term, in _CROSS_COLUMNS order (state [v, r]).
_CROSS_INDEX = ((0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5))
_STATE_COLUMNS = ("vx_mps", "vy_mps", "vz_mps", "rx_m", "ry_m", "rz_m")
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
    *_CROSS_COLUMNS,
)
#: Columns of a truth file (:func:`read_truth`): time and the true state ``[v, target - obs]``.
TRUTH_COLUMNS = (TIME, *_STATE_COLUMNS)


_TWO_PI = 2.0 * np.pi


def _wrap_to_2pi(a):
    w = a - _TWO_PI * np.floor(a / _TWO_PI)
    return np.where(w >= _TWO_PI, w - _TWO_PI, w)


def _track_angles(x):
    """Course, range, bearing, elevation (rad) of ``x (T, 6)``.

    Computed in x's dtype, returned as float64.
    """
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

    Args:
        measurements: :class:`jaxtma.scenario.Measurements` of one trajectory (``(T, ...)``).
        estimates: :class:`jaxtma.filters.Estimates` ``x (T, 6)``, ``P (T, 6, 6)``.
        info: :class:`jaxtma.filters.StepInfo` ``(T, ...)``.

    Returns:
        ``(T, len(TRACK_COLUMNS))`` float64 array.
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
    cross = np.stack([P[:, i, j] for i, j in _CROSS_INDEX], axis=-1)
    estimate = np.where(init[:, None], estimate, np.nan)
    variances = np.where(init[:, None], variances, np.nan)
    cross = np.where(init[:, None], cross, np.nan)
    nis = np.where(fused, np.asarray(info.nis, dtype=np.float64), np.nan)
    # No statistic or gate before the first estimate: a reader sees an empty row there.
    statistic = np.where(init, np.asarray(info.statistic, dtype=np.float64), np.nan)
    gate = np.where(init, np.asarray(info.gate, dtype=np.float64), np.nan)
    return np.column_stack(
        [
            np.asarray(measurements.time, dtype=np.float64),
            estimate,
            nis,
            statistic,
            gate,
            fused.astype(np.float64),
            variances,
            cross,
        ]
    )


def format_track_rows(time, table, dtype, time_dtype=np.float64) -> str:
    """CSV text (no header) of track rows: ``time (n,)`` and :func:`track_table` ``(n, 28)``.

    Floats as the module docstring says (``%.10g`` for a float64 ``dtype``, ``%.7g`` for
    float32); ``time`` so that it reads back exactly (``repr``; 9 significant digits if
    ``time_dtype`` is float32); non-finite cells empty; the fused flag and a hard gate as
    integers.

    Args:
        time: ``(n,)`` times of the rows (s).
        table: ``(n, 28)`` rows of :func:`track_table`.
        dtype: the run's float dtype (sets the printed digits).
        time_dtype: dtype of the times as read.

    Returns:
        The rows, newline-terminated ("" for no rows).
    """

    def column(values, kind, exact=False):
        values = np.asarray(values, dtype=np.float64)
        if np.dtype(kind) == np.float32:
            fmt = "{:.9g}".format if exact else "{:.7g}".format
        else:
            fmt = repr if exact else "{:.10g}".format
        cells = list(map(fmt, values.tolist()))  # map, not a lambda per cell: 2e7 cells/1e6 rows
        for i in np.flatnonzero(~np.isfinite(values)).tolist():
            cells[i] = ""
        return cells

    table = np.asarray(table, dtype=np.float64)
    if table.shape[0] == 0:
        return ""
    fused, maneuver = TRACK_COLUMNS.index("fused"), TRACK_COLUMNS.index("maneuver")
    out = [column(time, time_dtype, exact=True)]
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
# Reading tracks and truth, the uncertainties of the derived quantities


def _read_table(path, required, what):
    """``{column: (n,) float64}`` of a CSV with a header (empty cell = NaN; ``#`` comments)."""
    import csv

    with open(path, newline="") as fh:
        lines = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
    reader = csv.reader(lines)
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise ValueError(f"{path}: empty {what} file (no header)") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise ValueError(
            f"{path}: not a {what} file: missing column(s) {', '.join(missing)} "
            f"(required: {', '.join(required)})"
        )
    rows = []
    for number, row in enumerate(reader, start=1):
        if len(row) != len(header):
            raise ValueError(
                f"{path}: row {number}: {len(row)} cells, the header has {len(header)}"
            )
        try:
            rows.append([float(c) if c.strip() != "" else np.nan for c in row])
        except ValueError:
            bad = next(c for c in row if c.strip() != "" and not _is_float(c))
            raise ValueError(f"{path}: row {number}: {bad[:40]!r} is not a number") from None
    if not rows:
        raise ValueError(f"{path}: no data rows in the {what} file")
    table = np.asarray(rows, dtype=np.float64)
    return {name: table[:, j] for j, name in enumerate(header)}


def _is_float(text):
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_track(path) -> dict[str, np.ndarray]:
    """Read a track CSV written by :func:`write_track` / :func:`track_log`.

    Args:
        path: the track CSV. A file of 0.2 (without the ``cov_*`` columns) reads too.

    Returns:
        ``{column: (n,) float64}`` for every column of the file, NaN for an empty cell.

    Raises:
        ValueError: naming the file and the missing column or bad row.
    """
    required = [c for c in TRACK_COLUMNS if c not in _CROSS_COLUMNS]
    return _read_table(path, required, "track")


def read_truth(path) -> dict[str, np.ndarray]:
    """Read a truth file: columns :data:`TRUTH_COLUMNS` (any order; others ignored).

    Args:
        path: CSV with a header ``time_s, vx_mps, vy_mps, vz_mps, rx_m, ry_m, rz_m``: the true
            target velocity (m/s) and target minus observer position (m), x east, y north,
            z down.

    Returns:
        ``{column: (n,) float64}`` over :data:`TRUTH_COLUMNS`.

    Raises:
        ValueError: a missing column, a bad or empty cell, or times not strictly increasing.
    """
    table = _read_table(path, TRUTH_COLUMNS, "truth")
    out = {c: table[c] for c in TRUTH_COLUMNS}
    stacked = np.column_stack(list(out.values()))
    if not np.all(np.isfinite(stacked)):
        row = int(np.argmax(~np.all(np.isfinite(stacked), axis=1))) + 1
        raise ValueError(f"{path}: row {row}: every truth cell must be a finite number")
    if np.any(np.diff(out[TIME]) <= 0):
        row = int(np.argmax(np.diff(out[TIME]) <= 0)) + 2
        raise ValueError(f"{path}: row {row}: {TIME} must be strictly increasing")
    return out


def write_truth(path, time, state) -> None:
    """Write a truth file (:data:`TRUTH_COLUMNS`), atomically: the reference of a track figure.

    Args:
        path: output CSV.
        time: ``(T,)`` times (s), as in the log.
        state: ``(T, 6)`` true state ``[v_target (m/s), target - observer (m)]``, e.g. the
            simulator's ``Truth.state``.
    """
    time = np.asarray(time, dtype=np.float64)
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (time.shape[0], 6):
        raise ValueError(f"state: shape {state.shape}, expected ({time.shape[0]}, 6)")
    rows = (
        ",".join([repr(t), *map(repr, row)])
        for t, row in zip(time.tolist(), state.tolist(), strict=True)
    )
    atomic_write_text(path, ",".join(TRUTH_COLUMNS) + "\n" + "\n".join(rows) + "\n")


class TrackSigmas(NamedTuple):
    """One-sigma uncertainties of the derived track quantities, ``(n,)`` each, NaN = none.

    Attributes:
        course_deg: course sigma (deg).
        speed_mps: 3-D speed sigma (m/s).
        elevation_deg: elevation sigma (deg, paper convention).
        full_covariance: the ``cov_*`` terms were used (``False``: a file without them, the
            sigmas from the variances alone, correlations taken as zero).
    """

    course_deg: np.ndarray
    speed_mps: np.ndarray
    elevation_deg: np.ndarray
    full_covariance: bool


def track_sigmas(track) -> TrackSigmas:
    """First-order (linearised) sigmas of course, speed and elevation from the covariance.

    ``sigma^2 = g^T P g`` with ``g`` the gradient of the quantity: course ``atan2(vx, vy)`` and
    speed ``|v|`` use the velocity block of ``P``, elevation ``atan2(hypot(rx, ry), rz)`` the
    position block, each with its within-block covariances (``cov_*`` columns; zero if the
    file lacks them, flagged in ``full_covariance``). Near zero horizontal speed or range the
    linearisation fails; the sigma is then large, as the angle is undefined.

    Args:
        track: ``{column: (n,)}`` from :func:`read_track` (or any mapping of those columns).

    Returns:
        :class:`TrackSigmas`.
    """
    full = all(c in track for c in _CROSS_COLUMNS)

    def block(names, offset):
        n = len(np.asarray(track[names[0]]))
        P = np.zeros((n, 3, 3))
        for i in range(3):
            P[:, i, i] = np.asarray(track[_COV_COLUMNS[offset + i]], dtype=np.float64)
        if full:
            for name, (i, j) in zip(_CROSS_COLUMNS, _CROSS_INDEX, strict=True):
                if i >= offset and i < offset + 3:
                    P[:, i - offset, j - offset] = P[:, j - offset, i - offset] = track[name]
        return P

    def quadratic(g, P):
        return np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", g, P, g), 0.0))

    v = np.column_stack([np.asarray(track[c], dtype=np.float64) for c in _STATE_COLUMNS[:3]])
    r = np.column_stack([np.asarray(track[c], dtype=np.float64) for c in _STATE_COLUMNS[3:]])
    Pv, Pr = block(_STATE_COLUMNS[:3], 0), block(_STATE_COLUMNS[3:], 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.linalg.norm(v, axis=1)
        h2 = v[:, 0] ** 2 + v[:, 1] ** 2
        g_course = np.column_stack([v[:, 1] / h2, -v[:, 0] / h2, np.zeros_like(h2)])
        g_speed = v / speed[:, None]
        hr = np.hypot(r[:, 0], r[:, 1])
        rho2 = hr**2 + r[:, 2] ** 2
        g_elev = np.column_stack(
            [r[:, 2] * r[:, 0] / (hr * rho2), r[:, 2] * r[:, 1] / (hr * rho2), -hr / rho2]
        )
    return TrackSigmas(
        course_deg=np.rad2deg(quadratic(g_course, Pv)),
        speed_mps=quadratic(g_speed, Pv),
        elevation_deg=np.rad2deg(quadratic(g_elev, Pr)),
        full_covariance=full,
    )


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
_ESTIMATE_CELLS = [_COLUMN[c] for c in (*_ESTIMATE_COLUMNS, *_COV_COLUMNS, *_CROSS_COLUMNS)]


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
        ok &= np.where(init, np.isfinite(table[:, _COLUMN["window_statistic"]]), True)
        ok &= np.where(init, np.isfinite(table[:, _COLUMN["maneuver"]]), True)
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
            for est, info in drivers.stream_filter(
                filter, params, chunks, chunk_length=chunk_rows, validated=True
            ):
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
