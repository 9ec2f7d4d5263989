"""Input and output at the edges: recorded CSV logs, per-sample track CSVs, parameter JSON.

Everything here runs in plain Python/numpy *before* any JAX tracing: user input is validated
once, at the boundary, and a bad value raises a ``ValueError`` naming the row, line and
column, or the field, and the allowed range. One concern per module:

* :mod:`jaxtma.io.files`: output safety (every file the command line writes is checked and
  replaced atomically) and JSON values;
* :mod:`jaxtma.io.logs`: recorded logs (the input of ``jaxtma track``): reading, validating and
  streaming them, and the one origin shift;
* :mod:`jaxtma.io.tracks`: track tables, and :func:`track_log`, the whole ``jaxtma track``
  pipeline (read, filter in chunks, write) as a library call;
* :mod:`jaxtma.io.settings`: parameter JSON files and the shipped presets.

The names below are re-exported here, so ``from jaxtma import io; io.read_log(...)`` works.
"""

from jaxtma.io.files import (
    atomic_write_text,
    atomic_writer,
    check_output_file,
    check_output_folder,
    check_output_path,
    read_json,
    to_jsonable,
)
from jaxtma.io.logs import (
    DEFAULT_CHUNK_ROWS,
    LIMITS_FLOAT32,
    LIMITS_FLOAT64,
    LOG_COLUMNS,
    LogChunk,
    LogError,
    LogLimits,
    Origin,
    iter_log,
    log_limits,
    log_origin,
    read_log,
    shift_origin,
    write_log,
)
from jaxtma.io.settings import (
    filter_classes,
    filter_from_dict,
    filter_kind,
    filter_to_dict,
    load_params,
    load_preset,
    load_settings,
    params_from_dict,
    params_to_dict,
    preset_names,
    read_preset,
    save_params,
)
from jaxtma.io.tracks import (
    TRACK_COLUMNS,
    TRUTH_COLUMNS,
    TrackResult,
    TrackSigmas,
    format_track_rows,
    read_track,
    read_truth,
    track_log,
    track_sigmas,
    track_table,
    write_track,
    write_truth,
)

__all__ = [
    # files
    "check_output_path",
    "check_output_folder",
    "check_output_file",
    "atomic_writer",
    "atomic_write_text",
    "read_json",
    "to_jsonable",
    # logs
    "LogError",
    "LOG_COLUMNS",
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
    # tracks
    "TRACK_COLUMNS",
    "track_table",
    "format_track_rows",
    "write_track",
    "TrackResult",
    "track_log",
    "TRUTH_COLUMNS",
    "read_track",
    "read_truth",
    "write_truth",
    "TrackSigmas",
    "track_sigmas",
    # settings
    "filter_classes",
    "filter_kind",
    "filter_to_dict",
    "filter_from_dict",
    "params_to_dict",
    "params_from_dict",
    "save_params",
    "load_params",
    "load_settings",
    "preset_names",
    "read_preset",
    "load_preset",
]
