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
  origin (epoch seconds, UTM-like coordinates) is fine; :func:`shift_origin` recentres a log so
  that float32 keeps its precision.
* Time ``time_s`` strictly increasing (uneven steps allowed).
* ``range_m`` > 0 (zero range is the filter's singular point; a sonar that writes 0 for "no
  detection" should leave the cell empty instead).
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
  complete rows).

Track output (:func:`write_track`), one row per log row, columns :data:`TRACK_COLUMNS`:
time, estimated velocity and relative position (target minus observer), course [0, 360),
3-D speed, elevation of the estimated relative position (paper convention, from the vertical),
range and bearing [0, 360) of it, NIS (empty where the row was not fused), window statistic,
manoeuvre gate (0/1 for the hard gate, a value in [0, 1] for the soft one), fused flag and the
covariance diagonal. Rows before initialisation have empty estimate cells. Floats are written
with the shortest text that reads back to the same float64 (``repr``), or 9 significant digits
for float32 results.

Files are written atomically (a temporary file in the same folder, then ``os.replace``): a
failure leaves the destination as it was.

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

import csv
import json
import math
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtma import geometry
from jaxtma import params as params_lib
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
    "write_track",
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
# Atomic writes


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder + rename).

    Raises:
        OSError: if the folder does not exist or is not writable; ``path`` is then unchanged.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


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


def _where(row: int, line: int, column: str) -> str:
    return f"row {row} (line {line}), column {column}"


def _parse_cell(text: str, row: int, line: int, column: str, *, optional: bool) -> float:
    s = text.strip()
    if s.lower() in _MISSING_TEXT:
        if optional:
            return math.nan
        what = "empty" if s == "" else f"{s!r}"
        raise LogError(f"{_where(row, line, column)}: value is {what}; a number is required")
    try:
        v = float(s)
    except ValueError:
        raise LogError(f"{_where(row, line, column)}: {s!r} is not a number") from None
    if not math.isfinite(v):
        raise LogError(f"{_where(row, line, column)}: {s!r} is not a finite number")
    return v


def _check_range(v, low, high, row, line, column, unit, *, low_open=False):
    if math.isnan(v):
        return
    bad = (v <= low if low_open else v < low) or v > high
    if bad:
        lb = "(" if low_open else "["
        hb = ")" if math.isinf(high) else "]"
        raise LogError(
            f"{_where(row, line, column)}: {v!r} is out of range: "
            f"allowed {lb}{low:g}, {high:g}{hb} {unit}"
        )


def read_log(path, *, elevation_from_horizontal: bool = False, dtype=None) -> Measurements:
    """Read and validate a recorded sonar log (see the module docstring for the format).

    Args:
        path: CSV file.
        elevation_from_horizontal: the elevation column is from the horizontal plane, in
            [-90, 90], positive below the horizon (deeper); converted to the paper's
            convention ``90 - E``.
        dtype: float dtype of the result; default the JAX default float (float64 when x64 is
            enabled).

    Returns:
        :class:`Measurements`: ``time (T,)`` s, ``z (T, 3)`` range m, bearing rad in (-pi, pi],
        elevation rad from the vertical (NaN where a cell was empty), ``observer_position
        (T, 3)`` m.

    Raises:
        LogError: naming the row (1-based data row), the file line and the column.
        OSError: if the file cannot be read.
    """
    try:
        return _read_log(Path(path), elevation_from_horizontal, dtype)
    except LogError as err:
        raise LogError(f"{path}: {err}") from None
    except UnicodeDecodeError as err:
        raise LogError(
            f"{path}: not a UTF-8 text file ({err.reason} at byte {err.start})"
        ) from None
    except csv.Error as err:
        raise LogError(f"{path}: malformed CSV ({err})") from None


def _read_log(path: Path, elevation_from_horizontal: bool, dtype) -> Measurements:
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        header = None
        header_line = 0
        records = []
        for cells in reader:
            if not cells or all(c.strip() == "" for c in cells):
                continue
            if cells[0].lstrip().startswith("#"):
                continue
            if header is None:
                header = [c.strip().lower() for c in cells]
                header_line = reader.line_num
                continue
            records.append((reader.line_num, cells))
    if header is None:
        raise LogError(f"no header line; required columns: {', '.join(LOG_COLUMNS)}")
    index = {}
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
    if len(records) < 3:
        raise LogError(
            f"{len(records)} data row(s); at least 3 are needed (the filter initialises "
            "from two complete rows and updates from the third)"
        )

    if elevation_from_horizontal:
        elevation_range, elevation_unit = _ELEVATION_H_RANGE, "deg from the horizontal"
    else:
        elevation_range = _ELEVATION_RANGE
        elevation_unit = (
            "deg from the vertical (angles from the horizontal: --elevation-from-horizontal)"
        )
    values = np.empty((len(records), len(LOG_COLUMNS)), dtype=np.float64)
    previous_time = -math.inf
    for r, (line, cells) in enumerate(records):
        row = r + 1
        if len(cells) > len(header):
            raise LogError(
                f"row {row} (line {line}): {len(cells)} cells but the header has {len(header)}"
            )
        for j, column in enumerate(LOG_COLUMNS):
            k = index[column]
            if k >= len(cells):
                raise LogError(f"{_where(row, line, column)}: the row has only {len(cells)} cells")
            values[r, j] = _parse_cell(
                cells[k], row, line, column, optional=column in MEASUREMENT_COLUMNS
            )
        t, rng, brg, elev = values[r, :4].tolist()
        if not t > previous_time:
            raise LogError(
                f"{_where(row, line, TIME)}: {t!r} is not after the previous row's "
                f"{previous_time!r}; time must be strictly increasing"
            )
        previous_time = t
        _check_range(rng, 0.0, math.inf, row, line, "range_m", "m", low_open=True)
        _check_range(brg, *_BEARING_RANGE, row, line, "bearing_deg", "deg")
        _check_range(elev, *elevation_range, row, line, "elevation_deg", elevation_unit)

    complete = np.all(np.isfinite(values[:, 1:4]), axis=1)
    if int(complete.sum()) < 2:
        raise LogError(
            f"{int(complete.sum())} complete row(s) (range_m, bearing_deg and "
            "elevation_deg all present); at least 2 are needed to initialise the filter"
        )

    elevation_deg = values[:, 3]
    if elevation_from_horizontal:
        elevation_deg = 90.0 - elevation_deg
    bearing = np.deg2rad(values[:, 2])
    bearing = bearing - 2.0 * np.pi * np.round(bearing / (2.0 * np.pi))
    bearing = np.where(bearing <= -np.pi, bearing + 2.0 * np.pi, bearing)
    z = np.stack([values[:, 1], bearing, np.deg2rad(elevation_deg)], axis=-1)
    dtype = dtype or jnp.result_type(float)
    return Measurements(
        time=jnp.asarray(values[:, 0], dtype=dtype),
        z=jnp.asarray(z, dtype=dtype),
        observer_position=jnp.asarray(values[:, 4:7], dtype=dtype),
    )


def shift_origin(measurements: Measurements, dtype=None) -> Measurements:
    """Recentre a log on its first row: time from 0, observer positions from the first one.

    The filter uses only time differences and observer displacements (its state is relative),
    so its output is unchanged, but float32 keeps its resolution on epoch times and large
    navigation coordinates. The shift is done in float64 (numpy), then cast to ``dtype``
    (default: the input's dtype).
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


def track_table(measurements: Measurements, estimates: Estimates, info: StepInfo) -> np.ndarray:
    """Per-sample track table ``(T, len(TRACK_COLUMNS))`` float64, NaN = empty cell.

    Degrees for angles (course and bearing in [0, 360), elevation from the vertical).
    """
    x = np.asarray(estimates.x, dtype=np.float64)
    P = np.asarray(estimates.P, dtype=np.float64)
    init = np.asarray(info.initialised, dtype=bool)
    fused = np.asarray(info.fused, dtype=bool)
    v, r = x[:, :3], x[:, 3:]
    course = np.rad2deg(np.asarray(geometry.wrap_to_2pi(geometry.course(v)), dtype=np.float64))
    rng, brg, elev = geometry.cartesian_to_polar(r)
    brg = np.rad2deg(np.asarray(geometry.wrap_to_2pi(brg), dtype=np.float64))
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


def write_track(path, measurements: Measurements, estimates: Estimates, info: StepInfo):
    """Write the per-sample track CSV (columns :data:`TRACK_COLUMNS`), atomically.

    Args:
        path: output CSV.
        measurements: the log the filter ran on (its ``time`` is written).
        estimates: ``run_filter`` estimates, ``x (T, 6)``, ``P (T, 6, 6)``.
        info: ``run_filter`` step info.
    """
    table = track_table(measurements, estimates, info)
    fmt = _formatter(estimates.x.dtype)
    time_fmt = _formatter(measurements.time.dtype)
    flag_cols = {TRACK_COLUMNS.index("fused")}
    maneuver = TRACK_COLUMNS.index("maneuver")

    def cells(row):
        out = [time_fmt(row[0])]
        for j in range(1, len(row)):
            v = row[j]
            if j in flag_cols or (j == maneuver and v in (0.0, 1.0)):
                out.append(str(int(v)))
            else:
                out.append(fmt(v))
        return out

    atomic_write_text(path, _csv_text(TRACK_COLUMNS, (cells(r) for r in table.tolist())))


# --------------------------------------------------------------------------------------------
# Parameter JSON


def _kinds() -> dict:
    return {cls.kind: cls for cls in FILTER_CLASSES}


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
    kind = data.get("filter", "ukf")
    kinds = _kinds()
    if kind not in kinds:
        raise ValueError(f"{prefix}filter = {kind!r}: allowed {', '.join(map(repr, kinds))}")
    cls = kinds[kind]
    config = _section(data, "config", cls._fields, prefix)
    for key, value in config.items():
        default = cls._field_defaults[key]
        if isinstance(default, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{prefix}config.{key} = {value!r}: must be an integer")
        elif isinstance(default, str) and not isinstance(value, str):
            raise ValueError(f"{prefix}config.{key} = {value!r}: must be a string")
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
            f"{source}{name}.{unknown[0]}: unknown field; allowed: {', '.join(allowed)}"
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
    kind = data.get("filter", "ukf")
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


def save_params(path, filter, params, extra: dict | None = None):
    """Write a parameter JSON (atomic); ``extra`` top-level keys are added via
    :func:`to_jsonable` and ignored by :func:`load_params`."""
    data = params_to_dict(filter, params)
    for key, value in (extra or {}).items():
        if key in data:
            raise ValueError(f"extra key {key!r} clashes with the parameter sections")
        data[key] = to_jsonable(value)
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def _read_json(path: Path, what: str):
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a UTF-8 text file ({err.reason})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    except (ValueError, OverflowError) as err:  # e.g. an integer beyond the digit limit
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
