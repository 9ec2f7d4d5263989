"""Filter settings files: parameter JSON (read, validated, written) and the shipped presets.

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

Presets are looked up by name in one place (:func:`read_preset`); :func:`load_settings` reads
a file without validating it yet, for a caller that adds settings of its own (the command
line's flags) before :func:`params_from_dict` validates them all.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from jaxtma import params as params_lib
from jaxtma._checks import short as _short
from jaxtma.filters import FILTER_CLASSES
from jaxtma.io.files import atomic_write_text, read_json, to_jsonable

__all__ = [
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

_WHAT = "cannot read the parameters"


def filter_classes() -> dict:
    """``{kind: filter class}`` of the known filters (``"ukf"``, ``"ekf"``, ``"imm"``)."""
    return {cls.kind: cls for cls in FILTER_CLASSES}


def filter_kind(data: dict, source: str = "") -> str:
    """The ``"filter"`` of a settings dict (default ``"ukf"``), one of the known kinds.

    Args:
        data: a settings dict (the parameter JSON's top level).
        source: prefix for error messages (e.g. the file name).

    Raises:
        ValueError: for an unknown kind, the allowed ones listed.
    """
    prefix = f"{source}: " if source else ""
    kind = data.get("filter", "ukf")
    kinds = filter_classes()
    if not isinstance(kind, str) or kind not in kinds:
        raise ValueError(f"{prefix}filter = {_short(kind)}: allowed {', '.join(map(repr, kinds))}")
    return kind


def filter_to_dict(filter) -> dict:
    """``{"filter": kind, "config": {...static fields...}}`` of a filter value.

    Args:
        filter: a filter value (UKF, EKF, IMM, ...).

    Returns:
        The JSON-ready dict.
    """
    inner = getattr(filter, "filter", filter)  # a Vmapped wrapper is saved as its filter
    return {"filter": inner.kind, "config": dict(inner._asdict())}


def filter_from_dict(data: dict, source: str = ""):
    """The filter value of ``{"filter": kind, "config": {...}}`` (kind default ``"ukf"``).

    Args:
        data: the settings dict (other keys are ignored).
        source: prefix for error messages (e.g. the file name).

    Returns:
        The filter value.

    Raises:
        ValueError: naming the key, for an unknown kind or config field or a bad value.
    """
    prefix = f"{source}: " if source else ""
    kind = filter_kind(data, source)
    cls = filter_classes()[kind]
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
    """``{"filter": ..., "params": {...user units, degrees...}, "config": {...}}``.

    Args:
        filter: the filter value.
        params: its params container (scalar leaves).

    Returns:
        The JSON-ready dict (the parameter file format).
    """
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
    kind = filter_kind(data, source)
    kinds = filter_classes()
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
    """Write a parameter JSON (atomically, :func:`atomic_write_text`).

    Args:
        path: the file to write.
        filter: the filter value (its kind and configuration are written).
        params: its params container (written in user units).
        extra: top-level keys added via :func:`to_jsonable` and ignored by
            :func:`load_params`; one may not clash with the parameter sections.
        inputs: files the output must not replace.

    Raises:
        ValueError: before anything is written: ``filter`` is not a filter value, ``params``
            is not its container, a value is out of range or not finite (naming the field,
            ``params.fudge = nan``, and its allowed range), or an ``extra`` key clashes.
        OSError: if the file cannot be written (:func:`atomic_write_text`).
    """
    params_lib.check_pairing(filter, params)
    schema = filter.schema
    params_lib.check(schema, params, prefix="params.")
    data = params_to_dict(filter, params)
    for key, value in (extra or {}).items():
        if key in data:
            raise ValueError(f"extra key {key!r} clashes with the parameter sections")
        data[key] = to_jsonable(value)
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n", inputs=inputs)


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
    data = read_json(path, _WHAT)
    return params_from_dict(data, expect=expect, overrides=overrides, dtype=dtype, source=str(path))


def preset_names() -> tuple[str, ...]:
    """Names of the shipped presets (``jaxtma/presets/<name with _>.json``), with ``-``."""
    files = resources.files("jaxtma.presets").iterdir()
    return tuple(sorted(f.name[:-5].replace("_", "-") for f in files if f.name.endswith(".json")))


def read_preset(name: str, *, label: str = "preset =") -> dict:
    """The settings dict of a shipped preset by name (the one place presets are looked up).

    Args:
        name: e.g. ``"tuned-mixed"`` (:func:`preset_names`).
        label: how the message of an unknown name starts (``"--preset"`` on the command
            line).

    Raises:
        ValueError: for an unknown name, the allowed names listed.
    """
    names = preset_names()
    if name not in names:
        raise ValueError(f"{label} {name!r}: allowed {', '.join(names)}")
    ref = resources.files("jaxtma.presets").joinpath(name.replace("-", "_") + ".json")
    return json.loads(ref.read_text(encoding="utf-8"))


def load_preset(name: str, *, expect=None, overrides: dict | None = None, dtype=None):
    """``(filter, params)`` of a shipped preset by name (e.g. ``"tuned-mixed"``).

    Args:
        name: the preset's name.
        expect: a filter class or value; if given, the preset must hold that kind of filter.
        overrides: flat ``{field: value}`` over the preset's settings (``None`` values
            ignored).
        dtype: dtype of the parameter leaves (default: the JAX default float).

    Returns:
        ``(filter, params)``.

    Raises:
        ValueError: for an unknown name (the allowed names listed) or a bad override.
    """
    return params_from_dict(
        read_preset(name), expect=expect, overrides=overrides, dtype=dtype, source=f"preset {name}"
    )


def load_settings(path, *, flag: str = "") -> dict:
    """The settings dict of a parameter JSON file (the format above), not yet validated.

    For callers that combine the file with more settings before validating them all
    (:func:`params_from_dict`), as the command line does with its flags.

    Args:
        path: the file.
        flag: how messages name the file (e.g. ``"--params"``); default the path alone.

    Raises:
        ValueError: for a folder, a missing file, a file that is not JSON text, or a top
            level that is not a JSON object.
        OSError: if the file cannot be read.
    """
    label = f"{flag} {path}" if flag else f"{path}"
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{label}: is a folder, not a JSON file")
    if not p.exists():
        raise ValueError(f"{label}: no such file")
    data = read_json(p, _WHAT)
    if not isinstance(data, dict):
        raise ValueError(f"{label}: top level must be a JSON object")
    return data
