"""Property-based fuzz suite of the edges (hypothesis, derandomised).

Properties (issue 10):

* ``jaxtma track`` on generated logs (geometry from absurd to ordinary, epoch times, large
  navigation coordinates, float32 and float64, elevation from the vertical or the horizontal,
  and mutated cells, rows and headers) and on generated parameter JSON files: the command
  either tracks, with every estimate cell finite from initialisation on (exit 0), or refuses
  before anything is written (exit 2) with a message of bounded length that names the row,
  line, column or field, with the allowed range for a value out of range. Never a traceback,
  never exit 3 (a non-finite track caught at the end) for input the checks let through, never
  a temporary or partial file left behind, never the input changed: the output never aliases
  the input (outputs that are the input, a link to it or a hard link to it are part of the
  generated cases).
* ``--bank`` grids and bank files (``jaxtma.cli.mc``) and the public constructors
  (``make_params``, ``UKF/EKF/IMM.make_params``, ``make_scenario``): either a valid result,
  every leaf finite and in its schema range, or a ``ValueError`` of bounded length naming the
  field; never another exception.

``cli.main`` runs in process. Compiles are bounded: the track's chunk length is fixed
(``CHUNK_ROWS = 16``, so every log length shares one compiled chunk per filter and dtype and
logs longer than 16 rows stream over several chunks), and the generated filter
configurations come from a small set. The default profile takes well under two minutes; the
``slow`` tests run the same properties on more examples (``pytest -m slow``).

The figures for the closing note are counted in :data:`FIGURES` and printed at the end of the
module (``pytest -s``), and written as JSON to ``$JAXTMA_FUZZ_REPORT`` when it is set.
"""

from __future__ import annotations

import collections
import contextlib
import io as _stdio
import json
import math
import os
import re
import tempfile
import traceback

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxtma import cli, io, params, scenario
from jaxtma.cli import mc as cli_mc
from jaxtma.cli import track as cli_track
from jaxtma.filters import EKF, IMM, UKF

FIGURES: collections.Counter = collections.Counter()
ZERO_KEYS = (
    "tracebacks",
    "partial writes",
    "silent NaNs",
    "inputs overwritten",
    "exit 3 (non-finite track caught, nothing written)",
)
MESSAGE_LIMIT = 600  # characters of the error line (paths of the temporary folder included)

_BASE = dict(
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
    print_blob=True,
)


def DEFAULT(n):  # noqa: N802 - a settings decorator, named like one
    return settings(max_examples=n, **_BASE)


def SLOW(n):  # noqa: N802
    return settings(max_examples=10 * n, **_BASE)


N_LOGS, N_PARAMS, N_PARSE = 250, 150, 300


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    for key in ZERO_KEYS:  # printed even when zero: the closing note's figures
        FIGURES.setdefault(key, 0)
    rows = [(k, FIGURES[k]) for k in sorted(FIGURES)]
    width = max((len(k) for k, _ in rows), default=10)
    print("\nfuzz figures (this run):")
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    path = os.environ.get("JAXTMA_FUZZ_REPORT")
    if path:
        with open(path, "w") as fh:
            json.dump(dict(FIGURES), fh, indent=2, sort_keys=True)


@pytest.fixture(scope="module", autouse=True)
def _small_chunks():
    old = cli_track.CHUNK_ROWS
    cli_track.CHUNK_ROWS = 16
    yield
    cli_track.CHUNK_ROWS = old


def _run_cli(argv):
    """``(rc, stderr, traceback_text)`` of ``cli.main(argv)`` in process."""
    err, out = _stdio.StringIO(), _stdio.StringIO()
    tb = None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
        except BaseException:  # noqa: BLE001 - any escape is the failure being looked for
            rc, tb = None, traceback.format_exc()
    return rc, err.getvalue(), tb


# --------------------------------------------------------------------------------------------
# Logs


_JUNK = st.one_of(
    st.sampled_from(
        ["", " ", "nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e400", "9" * 400,
         "-0", "0", "1e-320", "1e308", "abc", "1,5", '"', '"1"', "0x10", "1_000", "+-1",
         "\t", "#", "١٢", "1e", "--5", "1e5" * 50, "x" * 5000]
    ),
    st.text(max_size=12),
)  # fmt: skip


@st.composite
def _logs(draw):
    """Text of a log and how to run it: geometry, format and a few mutations."""
    n = draw(st.sampled_from([3, 4, 9, 16, 23, 40]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    magnitude = draw(st.sampled_from(["ordinary", "wide", "absurd"]))
    lo, hi = {"ordinary": (1.5, 4.5), "wide": (-0.5, 6.5), "absurd": (-4.0, 310.0)}[magnitude]
    range0 = 10 ** draw(st.floats(lo, min(hi, 300.0)))
    step = 10 ** draw(st.floats(-5.0, 5.0) if magnitude != "ordinary" else st.floats(-1.0, 2.4))
    vertical = draw(st.sampled_from([None, None, None, "below", "above"]))
    bearing0 = draw(st.floats(0.0, 360.0))
    elevation0 = {None: draw(st.floats(1.0, 179.0)), "below": 0.0, "above": 180.0}[vertical]
    t0 = draw(st.sampled_from([0.0, 0.0, 1.7e9, 1e6, -5e3, 1e12]))
    offsets = [0.0, 0.0, 1e5, 1e7, -1e7] + ([2e8, 1e15, 1e300] if magnitude != "ordinary" else [])
    obs0 = draw(st.sampled_from(offsets))
    dtype = draw(st.sampled_from(["float64", "float64", "float32"]))
    horizontal = draw(st.booleans())
    filt = draw(st.sampled_from(["ukf", "ukf", "ukf", "ekf", "imm"]))

    t = t0 + np.cumsum(np.concatenate([[0.0], step * rng.uniform(0.5, 1.5, n - 1)]))
    obs_v = rng.normal(0.0, 3.0, 3) * np.array([1.0, 1.0, 0.1])
    tgt_v = obs_v + (0.0 if vertical else 1.0) * rng.normal(0.0, 5.0, 3) * [1.0, 1.0, 0.1]
    b, e = math.radians(bearing0), math.radians(elevation0)
    r0 = range0 * np.array([math.sin(e) * math.sin(b), math.sin(e) * math.cos(b), math.cos(e)])
    dt = t - t[0]
    obs = obs0 + dt[:, None] * obs_v
    rel = r0 + dt[:, None] * (tgt_v - obs_v)
    with np.errstate(all="ignore"):
        R = np.linalg.norm(rel, axis=1) * (1.0 + 0.0 * rng.normal(size=n)) + rng.normal(0, 10, n)
        B = np.degrees(np.arctan2(rel[:, 0], rel[:, 1])) + rng.normal(0, 0.33, n)
        E = np.degrees(np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2]))
        E = np.clip(E + rng.normal(0, 0.33, n), 0.0, 180.0)
        if vertical:
            E[:2] = elevation0
    B = np.mod(B, 360.0)
    if horizontal:
        E = 90.0 - E
    rows = [
        [repr(float(v)) for v in (t[i], R[i], B[i], E[i], obs[i, 0], obs[i, 1], obs[i, 2])]
        for i in range(n)
    ]
    for _ in range(draw(st.integers(0, 2))):  # missing measurements
        rows[draw(st.integers(0, n - 1))][draw(st.integers(1, 3))] = ""
    header = list(io.LOG_COLUMNS)
    # Format variations.
    if draw(st.booleans()):
        order = draw(st.permutations(range(7)))
        header = [header[i] for i in order]
        rows = [[r[i] for i in order] for r in rows]
    if draw(st.integers(0, 3)) == 0:
        header = [h.upper() if i % 2 else f" {h} " for i, h in enumerate(header)]
    if draw(st.integers(0, 4)) == 0:
        header.append("extra")
        rows = [r + [str(i)] for i, r in enumerate(rows)]
    mutations = draw(st.integers(1, 3)) if draw(st.integers(0, 2)) == 0 else 0
    for _ in range(mutations):
        kind = draw(st.sampled_from(["cell", "cell", "drop", "add", "swap", "header", "dup"]))
        i = draw(st.integers(0, n - 1))
        if kind == "cell":
            rows[i][draw(st.integers(0, len(rows[i]) - 1))] = draw(_JUNK)
        elif kind == "drop" and len(rows[i]) > 1:
            rows[i].pop(draw(st.integers(0, len(rows[i]) - 1)))
        elif kind == "add":
            rows[i].append(draw(_JUNK))
        elif kind == "swap" and n > 1:
            rows[i], rows[i - 1] = rows[i - 1], rows[i]
        elif kind == "header":
            header[draw(st.integers(0, len(header) - 1))] = draw(
                st.sampled_from(["", "time_s", "range", "RANGE_M", "x y", '"time_s"'])
            )
        elif kind == "dup":
            rows.insert(i, list(rows[i]))
    lines = [",".join(header)] + [",".join(r) for r in rows]
    if draw(st.integers(0, 5)) == 0:
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["", "# note", " "])))
    newline = draw(st.sampled_from(["\n", "\n", "\r\n"]))
    text = newline.join(lines) + (newline if draw(st.booleans()) else "")
    bom = draw(st.integers(0, 9)) == 0
    alias = draw(st.sampled_from([None] * 20 + ["self", "symlink", "hardlink", "dir", "slash"]))
    existing = draw(st.booleans())
    return dict(
        text=text, bom=bom, dtype=dtype, horizontal=horizontal, filter=filt, alias=alias,
        existing=existing, n=n, magnitude=magnitude,
    )  # fmt: skip


_ROW_WORDS = re.compile(r"row \d+|line \d+|column |header|cells|data row|complete row|UTF-8")


def _check_track_outcome(rc, err, tb, folder, before, names, log, out, *, expect_refused):
    """The property shared by the log and the params fuzz; counts the figures."""
    FIGURES["inputs generated"] += 1
    if tb is not None:
        FIGURES["tracebacks"] += 1
        pytest.fail(f"traceback:\n{tb}")
    if log.read_bytes() != before:
        FIGURES["inputs overwritten"] += 1
        pytest.fail("the input was changed")
    left = sorted(os.listdir(folder))
    if rc == 0:
        assert not expect_refused, "an output aliasing the input was accepted"
        FIGURES["tracked, all output finite"] += 1
        lines = out.read_text().splitlines()
        assert lines[0] == ",".join(io.TRACK_COLUMNS)
        table = [line.split(",") for line in lines[1:]]
        # Estimate, detector and covariance cells; before the first estimate only time_s and
        # fused (0) are written (README, "Recorded logs").
        estimate = list(range(1, 12)) + [13, 14] + list(range(16, len(io.TRACK_COLUMNS)))
        started = False
        for cells in table:
            started = started or cells[1] != ""
            need = (estimate if started else []) + [15]
            bad = [j for j in need if cells[j] == "" or not math.isfinite(float(cells[j]))]
            if bad:
                FIGURES["silent NaNs"] += 1
                pytest.fail(f"empty or non-finite output cells {bad} in {cells}")
        assert started, "never initialised, yet exit 0"
        return
    if rc == 3:
        FIGURES["exit 3 (non-finite track caught, nothing written)"] += 1
    elif rc == 2:
        FIGURES["refused cleanly (exit 2, nothing written)"] += 1
    else:
        pytest.fail(f"exit code {rc!r}\n{err}")
    if left != names:
        FIGURES["partial writes"] += 1
        pytest.fail(f"files left behind: {left} (expected {names})")
    message = err.strip().splitlines()[-1]
    assert message.startswith("jaxtma track: error: "), message
    assert len(message) <= MESSAGE_LIMIT, len(message)
    if "out of range" in message:
        assert "allowed" in message, message
    if rc == 3:
        pytest.fail(f"exit 3 for input the checks let through: {message}")
    return message


def _prepare_output(folder, log, alias, existing):
    out = folder / "out.csv"
    if alias == "self":
        out = log
    elif alias == "symlink":
        out = folder / "link.csv"
        out.symlink_to(log)
    elif alias == "hardlink":
        out = folder / "hard.csv"
        os.link(log, out)
    elif alias == "dir":
        out = folder / "sub"
        out.mkdir()
    elif alias == "slash":
        out = folder / "out.csv/"
    if existing and alias is None:
        out.write_text("previous output\n")
    return out


def _fuzz_log(case):
    with tempfile.TemporaryDirectory() as tmp:
        folder = __import__("pathlib").Path(tmp)
        log = folder / "log.csv"
        data = case["text"].encode("utf-8")
        log.write_bytes((b"\xef\xbb\xbf" if case["bom"] else b"") + data)
        out = _prepare_output(folder, log, case["alias"], case["existing"])
        before = log.read_bytes()
        names = sorted(os.listdir(folder))
        argv = [
            "track",
            str(log),
            "-o",
            str(out).rstrip("/") + ("/" if case["alias"] == "slash" else ""),
        ]
        argv += ["--dtype", case["dtype"], "--filter", case["filter"]]
        if case["horizontal"]:
            argv.append("--elevation-from-horizontal")
        rc, err, tb = _run_cli(argv)
        refused = case["alias"] is not None
        message = _check_track_outcome(
            rc, err, tb, folder, before, names, log, out, expect_refused=refused
        )
        if case["existing"] and case["alias"] is None and rc != 0:
            assert out.read_text() == "previous output\n"
        if rc == 2 and not refused:
            FIGURES[f"refused: {case['magnitude']} log"] += 1
            FIGURES[f"refused because: {_reason(message)}"] += 1
            assert _ROW_WORDS.search(message) or "--output" in message, message
        elif rc == 2:
            FIGURES["refused because: output aliases the input or is not a file"] += 1


def _reason(message):
    for pattern, reason in (
        (r"time step", "time step out of range"),
        (r"column (range_m|observer_\w+|bearing_deg|elevation_deg)\b.*out of range", "value range"),
        (r"not after the previous", "time not increasing"),
        (r"float32 cannot hold", "float32 resolution"),
        (r"not a number|not a finite|value is", "cell not a number"),
        (r"header|column\(s\)|appears twice", "header"),
        (r"cells|quote|malformed", "row structure"),
        (r"data row|complete row", "too few rows"),
        (r"UTF-8", "encoding"),
    ):
        if re.search(pattern, message):
            return reason
    return "other"


@DEFAULT(N_LOGS)
@given(_logs())
def test_fuzz_track_logs(case):
    _fuzz_log(case)


@pytest.mark.slow
@SLOW(N_LOGS)
@given(_logs())
def test_fuzz_track_logs_long(case):
    _fuzz_log(case)


# --------------------------------------------------------------------------------------------
# Parameter JSON files


def _good_log_text(n=40):
    t = np.arange(n, dtype=float)
    rng = np.random.default_rng(1)
    rel = np.array([2000.0, 2100.0, 900.0]) + t[:, None] * np.array([-3.0, -9.0, 0.2])
    obs = t[:, None] * np.array([5.0, 0.0, 0.0])
    rel = rel - obs
    R = np.linalg.norm(rel, axis=1) + rng.normal(0, 10, n)
    B = np.mod(np.degrees(np.arctan2(rel[:, 0], rel[:, 1])) + rng.normal(0, 0.33, n), 360)
    E = np.degrees(np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2])) + rng.normal(0, 0.33, n)
    lines = [",".join(io.LOG_COLUMNS)]
    cells = np.column_stack([t, R, B, E, obs[:, 0]]).tolist()
    lines += [",".join(map(repr, row)) + ",0.0,0.0" for row in cells]
    return "\n".join(lines) + "\n"


def _inside(field):
    """A value in the field's range, log-uniform where it spans decades (down to 1e-12 above
    an open zero bound), the bounds themselves included where closed."""
    lo, hi = field.low, field.high
    if field.scale == "log":
        a, b = math.log10(max(lo, 1e-12) if lo <= 0 else lo), math.log10(hi)
        inside = st.floats(a, b).map(lambda x: 10**x)
    else:
        inside = st.floats(lo, hi, exclude_min=field.low_open, exclude_max=field.high_open)
    return inside.filter(lambda v: params_ok(field, v))


def params_ok(field, v):
    try:
        field.check(v)
    except ValueError:
        return False
    return True


def _value(field):
    """A value for a schema field: in range, at or beyond its bounds, or not a number."""
    lo, hi = field.low, field.high
    inside = _inside(field)
    edges = st.sampled_from([lo, hi, lo - 1, hi * 10, -hi, 0.0, float("nan"), float("inf")])
    junk = st.one_of(
        st.none(), st.booleans(), st.text(max_size=8), st.integers(-(10**450), 10**450),
        st.lists(st.integers(0, 3), max_size=2), st.dictionaries(st.text(max_size=3), st.none()),
    )  # fmt: skip
    return st.one_of(inside, inside, inside, edges, junk)


_CONFIGS = [
    ("ukf", {}),
    ("ukf", {"detector": "bearing", "gate": "soft"}),
    ("ekf", {}),
    ("imm", {}),
]
_BAD_CONFIG = st.fixed_dictionaries(
    {},
    optional={
        "detector": st.sampled_from(["full", "both", "", None, 3]),
        "gate": st.sampled_from(["hard", "sigmoid", None, 1.5]),
        "window": st.sampled_from([5, 0, 2.5, -1, 10**400, "5", None]),
        "min_on": st.sampled_from([0, -1, 1.5, None]),
        "update": st.sampled_from(["ukf", "kf"]),
        "bogus": st.just(1),
    },
)


@st.composite
def _params_files(draw):
    kind, config = draw(st.sampled_from(_CONFIGS))
    cls = {"ukf": UKF, "ekf": EKF, "imm": IMM}[kind]
    values = {}
    valid = draw(st.integers(0, 2)) > 0  # two thirds: every value in its range
    for f in cls.schema.fields:
        if draw(st.integers(0, 2)) == 0:
            values[f.key] = draw(_inside(f) if valid else _value(f))
    doc = {"filter": kind, "params": values, "config": dict(config)}
    shape = draw(st.integers(0, 11)) if not valid else 99
    if shape == 0:
        doc["config"] = draw(_BAD_CONFIG)
    elif shape == 1:
        doc = {**values}  # a flat file
    elif shape == 2:
        doc["filter"] = draw(st.sampled_from(["UKF", "kalman", 1, None, ["ukf"]]))
    elif shape == 3:
        doc["params"] = draw(st.sampled_from([[], "fudge=3", 5, None]))
    elif shape == 4:
        doc["params"][draw(st.text(min_size=1, max_size=6))] = 1.0
    elif shape == 5:
        doc["provenance"] = {"note": draw(st.text(max_size=20))}  # ignored on load
    try:
        text = json.dumps(doc, allow_nan=True)
    except (ValueError, TypeError):
        text = "{}"
    raw = draw(st.integers(0, 9)) if not valid else 99
    if raw == 0:
        text = draw(st.sampled_from(["", "{", "[" * 5000 + "]" * 5000, "null", '{"a": 1e400}']))
    elif raw == 1:
        text = '{"params": {"fudge": ' + "7" * draw(st.sampled_from([20, 401, 5000])) + "}}"
    return text


def _fuzz_params(text):
    with tempfile.TemporaryDirectory() as tmp:
        folder = __import__("pathlib").Path(tmp)
        log = folder / "log.csv"
        log.write_text(_good_log_text())
        pfile = folder / "p.json"
        pfile.write_text(text)
        before, names = log.read_bytes(), sorted(os.listdir(folder))
        out = folder / "out.csv"
        rc, err, tb = _run_cli(["track", str(log), "-o", str(out), "--params", str(pfile)])
        if pfile.read_text() != text:
            FIGURES["inputs overwritten"] += 1
            pytest.fail("the params file was changed")
        message = _check_track_outcome(
            rc, err, tb, folder, before, names, log, out, expect_refused=False
        )
        if rc == 2:
            FIGURES["refused: params file"] += 1
            assert "p.json" in message, message


@DEFAULT(N_PARAMS)
@given(_params_files())
def test_fuzz_params_json(text):
    _fuzz_params(text)


@pytest.mark.slow
@SLOW(N_PARAMS)
@given(_params_files())
def test_fuzz_params_json_long(text):
    _fuzz_params(text)


# --------------------------------------------------------------------------------------------
# --bank grids and files, the public constructors (no filter runs: validation only)


def _number_text():
    return st.one_of(
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.integers(-(10**500), 10**500).map(str),
        st.sampled_from(["", " ", "1e400", "nan", "inf", "x", "1e-400", "0x1"]),
    )


@st.composite
def _grids(draw):
    fields = list(UKF().schema.fields)
    keys = [f.key for f in fields] + ["bogus", "", "FUDGE"]
    valid = draw(st.booleans())  # half: well-formed grids of in-range values
    groups = []
    for _ in range(draw(st.integers(1 if valid else 0, 3))):
        if valid:
            f = draw(st.sampled_from(fields))
            key, sep = f.key, "="
            vals = [repr(v) for v in draw(st.lists(_inside(f), min_size=1, max_size=3))]
        else:
            key = draw(st.sampled_from(keys))
            vals = draw(st.lists(_number_text(), min_size=0, max_size=3))
            sep = draw(st.sampled_from(["=", "=", ":", "=="]))
        groups.append(f" {key} {sep}{','.join(vals)}")
    text = ";".join(groups)
    if not valid and draw(st.integers(0, 4)) == 0:
        text += draw(st.text(max_size=30))
    return text


def _expect_valid_or_value_error(build, what):
    FIGURES[f"{what}: inputs generated"] += 1
    try:
        result = build()
    except ValueError as err:
        FIGURES[f"{what}: refused (ValueError)"] += 1
        assert 0 < len(str(err)) <= MESSAGE_LIMIT, len(str(err))
        return None
    except Exception:  # noqa: BLE001
        FIGURES["tracebacks"] += 1
        raise
    FIGURES[f"{what}: valid"] += 1
    return result


def _check_bank(filt, bank):
    params.check(filt.schema, bank)  # every member finite and within its range
    for leaf in bank:
        assert np.all(np.isfinite(np.asarray(leaf)))


def _fuzz_grid(text):
    filt = UKF()

    def build():
        grid = cli_mc._parse_grid(text)
        return params.make_bank(filt, grid)

    bank = _expect_valid_or_value_error(build, "--bank grids")
    if bank is not None:
        _check_bank(filt, bank)


@DEFAULT(N_PARSE)
@given(_grids())
def test_fuzz_bank_grids(text):
    _fuzz_grid(text)


_JSON_VALUES = st.recursive(
    st.one_of(
        st.none(), st.booleans(), st.floats(), st.integers(-(10**500), 10**500), st.text(max_size=5)
    ),
    lambda children: st.one_of(
        st.lists(children, max_size=3), st.dictionaries(st.text(max_size=6), children, max_size=3)
    ),
    max_leaves=8,
)


@st.composite
def _bank_files(draw):
    keys = [f.key for f in IMM().schema.fields + UKF().schema.fields] + ["bogus"]
    members = draw(
        st.lists(
            st.dictionaries(
                st.sampled_from(keys),
                st.one_of(st.floats(1e-3, 1e3), st.floats(), _JSON_VALUES),
                max_size=3,
            ),
            max_size=3,
        )
    )
    doc = draw(st.sampled_from(["list", "wrapped", "other"]))
    data = (
        members if doc == "list" else {"bank": members} if doc == "wrapped" else draw(_JSON_VALUES)
    )
    return draw(st.sampled_from([UKF(), IMM()])), json.dumps(data, allow_nan=True)


def _fuzz_bank_file(filt, text):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bank.json")
        with open(path, "w") as fh:
            fh.write(text)

        def build():
            return params.make_bank(filt, cli_mc._read_bank_file(path))

        bank = _expect_valid_or_value_error(build, "--bank-file documents")
        if bank is not None:
            _check_bank(filt, bank)


@DEFAULT(N_PARSE)
@given(_bank_files())
def test_fuzz_bank_files(case):
    _fuzz_bank_file(*case)


@st.composite
def _constructor_calls(draw):
    which = draw(st.sampled_from(["make_params", "UKF", "EKF", "IMM", "make_scenario"]))
    if which == "make_scenario":
        import inspect

        names = [n for n in inspect.signature(scenario.make_scenario).parameters if n != "dtype"]
    elif which == "IMM":
        names = list(IMM().schema.keys())
    else:
        names = list(UKF().schema.keys())
    names = names + ["bogus"]
    kwargs = {}
    for name in draw(st.lists(st.sampled_from(names), max_size=4, unique=True)):
        kwargs[name] = draw(
            st.one_of(
                st.floats(-1e3, 1e4), st.floats(), st.integers(-(10**400), 10**400),
                st.none(), st.text(max_size=4), st.booleans(),
                st.lists(st.floats(-10, 10), max_size=4),
            )
        )  # fmt: skip
    if which == "make_params" and draw(st.booleans()):
        kwargs["threshold_probability"] = draw(st.one_of(st.floats(), st.text(max_size=2)))
    if draw(st.integers(0, 5)) == 0:
        kwargs["dtype"] = draw(st.sampled_from(["float32", "int32", "bool", None, "x"]))
    return which, kwargs


def _fuzz_constructor(which, kwargs):
    def build():
        if which == "make_params":
            return params.make_params(**kwargs)
        if which == "make_scenario":
            return scenario.make_scenario(**kwargs)
        filt = {"UKF": UKF(), "EKF": EKF(), "IMM": IMM()}[which]
        return filt.make_params(**kwargs)

    FIGURES["constructors: calls generated"] += 1
    try:
        result = build()
    except ValueError as err:
        FIGURES["constructors: refused (ValueError)"] += 1
        text = str(err)
        assert 0 < len(text) <= MESSAGE_LIMIT
        named = [k for k in (*kwargs, "dtype", "threshold_probability") if k in text]
        assert named or "unknown" in text, text
        return
    except TypeError as err:
        # Python's own argument check: an unknown keyword of make_params or make_scenario.
        assert "bogus" in kwargs and "unexpected keyword" in str(err), err
        FIGURES["constructors: refused (unknown keyword, TypeError)"] += 1
        return
    except Exception:  # noqa: BLE001
        FIGURES["tracebacks"] += 1
        raise
    FIGURES["constructors: valid"] += 1
    for leaf in result:
        assert np.all(np.isfinite(np.asarray(leaf, dtype=np.float64)))
    if which != "make_scenario":
        schema = IMM().schema if which == "IMM" else UKF().schema
        params.check(schema, result)


@DEFAULT(N_PARSE)
@given(_constructor_calls())
def test_fuzz_public_constructors(call):
    _fuzz_constructor(*call)


@pytest.mark.slow
@SLOW(N_PARSE)
@given(_grids(), _bank_files(), _constructor_calls())
def test_fuzz_parsers_and_constructors_long(grid, bank_file, call):
    _fuzz_grid(grid)
    _fuzz_bank_file(*bank_file)
    _fuzz_constructor(*call)
