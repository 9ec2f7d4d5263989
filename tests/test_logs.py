"""Tests of jaxtma.io.logs: reading, validating and streaming recorded logs, writing them, the
origin shift."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, scenario
from jaxtma.io import logs
from jaxtma.scenario import Measurements

HEADER = "time_s,range_m,bearing_deg,elevation_deg,observer_x_m,observer_y_m,observer_z_m"
GOOD_ROWS = [
    "0,3000,45,45,0,0,10",
    "1,2990,45.5,45.2,5,0,10",
    "2,2980,46,45.4,10,0,10",
    "3,2970,46.5,45.6,15,0,10",
    "4,2960,47,45.8,20,0,10",
]


def _write(tmp_path, lines, name="log.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def _replace_cell(row: str, column: str, value: str) -> str:
    cells = row.split(",")
    cells[HEADER.split(",").index(column)] = value
    return ",".join(cells)


# --------------------------------------------------------------------------------------------
# Reading


def test_read_log_values_column_order_and_extras(tmp_path):
    # Columns shuffled, an extra column, a comment, a blank line and odd header spacing.
    lines = [
        "# sonar export v2",
        " Observer_Z_m , extra,time_s,bearing_deg,range_m,elevation_deg,observer_x_m,observer_y_m",
        "10,a,0,350,3000,45,1,2",
        "",
        "10,b,1.5,360,2990,90,6,2",
        "11,c,4,-10,2980,135,11,3",
    ]
    m = logs.read_log(_write(tmp_path, lines), dtype=jnp.float64)
    chex.assert_shape(m.time, (3,))
    chex.assert_shape(m.z, (3, 3))
    chex.assert_shape(m.observer_position, (3, 3))
    assert m.z.dtype == jnp.float64
    np.testing.assert_array_equal(m.time, [0.0, 1.5, 4.0])
    np.testing.assert_array_equal(m.z[:, 0], [3000.0, 2990.0, 2980.0])
    # 350 and -10 are the same bearing; 360 is north. Stored in (-pi, pi].
    np.testing.assert_allclose(m.z[:, 1], np.deg2rad([-10.0, 0.0, -10.0]), atol=1e-15)
    np.testing.assert_allclose(m.z[:, 2], np.deg2rad([45.0, 90.0, 135.0]), rtol=1e-15)
    np.testing.assert_array_equal(m.observer_position, [[1, 2, 10], [6, 2, 10], [11, 3, 11]])


def test_elevation_from_horizontal_hand_computed(tmp_path):
    # Target due east at 1000 m, 30 deg below the horizon (depression, positive), then 30 deg
    # above it. Paper elevation = 90 - 30 = 60 deg; z is down, so 30 deg below the horizon is
    # rz = +1000 sin(30 deg) = +500 m (deeper), east rx = 1000 cos(30 deg) = 866.025... m.
    lines = [HEADER, "0,1000,90,30,0,0,0", "1,1000,90,-30,0,0,0", "2,1000,90,0,0,0,0"]
    path = _write(tmp_path, lines)
    m = logs.read_log(path, elevation_from_horizontal=True, dtype=jnp.float64)
    np.testing.assert_allclose(np.rad2deg(m.z[:, 2]), [60.0, 120.0, 90.0], rtol=1e-14)
    r = geometry.polar_to_cartesian(m.z[:, 0], m.z[:, 1], m.z[:, 2])
    expected = [
        [1000 * math.sqrt(3) / 2, 0.0, 500.0],
        [1000 * math.sqrt(3) / 2, 0.0, -500.0],
        [1000.0, 0.0, 0.0],
    ]
    np.testing.assert_allclose(r, expected, atol=1e-9)
    # Read without the flag, 30 and -30 mean from the vertical: -30 is out of range.
    with pytest.raises(logs.LogError, match=r"row 2 \(line 3\), column elevation_deg"):
        logs.read_log(path, dtype=jnp.float64)


def test_missing_cells_are_nan_only_where_empty(tmp_path):
    rows = list(GOOD_ROWS)
    rows[2] = _replace_cell(rows[2], "range_m", "")
    rows[3] = _replace_cell(rows[3], "bearing_deg", " NaN ")
    rows[4] = _replace_cell(rows[4], "elevation_deg", "")
    m = logs.read_log(_write(tmp_path, [HEADER, *rows]), dtype=jnp.float64)
    nan = np.isnan(np.asarray(m.z))
    expected = np.zeros((5, 3), bool)
    expected[2, 0] = expected[3, 1] = expected[4, 2] = True
    np.testing.assert_array_equal(nan, expected)
    assert float(m.z[2, 1]) == pytest.approx(math.radians(46.0))


def test_read_log_float32(tmp_path):
    m = logs.read_log(_write(tmp_path, [HEADER, *GOOD_ROWS]), dtype=jnp.float32)
    for leaf in m:
        assert leaf.dtype == jnp.float32


def _bad_cases():
    r = GOOD_ROWS
    rep = _replace_cell
    return {
        "missing column": (
            [HEADER.replace(",observer_y_m", ""), *(x.rsplit(",", 1)[0] for x in r)],
            r"missing column\(s\) observer_y_m",
        ),
        "duplicate column": (
            [HEADER + ",range_m", *(x + ",1" for x in r)],
            r"column range_m appears twice",
        ),
        "no header": ([], r"no header line"),
        "non-numeric": (
            [HEADER, r[0], rep(r[1], "bearing_deg", "4x5"), *r[2:]],
            r"row 2 \(line 3\), column bearing_deg: '4x5' is not a number",
        ),
        "infinite": (
            [HEADER, r[0], r[1], rep(r[2], "range_m", "inf"), *r[3:]],
            r"row 3 \(line 4\), column range_m: 'inf' is not a finite number",
        ),
        "empty time": (
            [HEADER, r[0], r[1], rep(r[2], "time_s", ""), *r[3:]],
            r"row 3 \(line 4\), column time_s: value is empty",
        ),
        "empty observer": (
            [HEADER, *r[:3], rep(r[3], "observer_z_m", " "), r[4]],
            r"row 4 \(line 5\), column observer_z_m: value is empty",
        ),
        "nan observer": (
            [HEADER, *r[:3], rep(r[3], "observer_x_m", "nan"), r[4]],
            r"row 4 \(line 5\), column observer_x_m",
        ),
        "time repeated": (
            [HEADER, r[0], r[1], rep(r[2], "time_s", "1"), *r[3:]],
            r"row 3 \(line 4\), column time_s: 1.0 is not after .* strictly",
        ),
        "time decreasing": (
            [HEADER, *r[:4], rep(r[4], "time_s", "0.5")],
            r"row 5 \(line 6\), column time_s",
        ),
        "negative range": (
            [HEADER, rep(r[0], "range_m", "-3"), *r[1:]],
            r"row 1 \(line 2\), column range_m: -3.0 is out of range: allowed \[1, 1e\+06\] m",
        ),
        "zero range": (
            [HEADER, r[0], rep(r[1], "range_m", "0"), *r[2:]],
            r"row 2 \(line 3\), column range_m",
        ),
        "bearing high": (
            [HEADER, r[0], r[1], rep(r[2], "bearing_deg", "360.5"), *r[3:]],
            r"row 3 \(line 4\), column bearing_deg: 360.5 is out of range: "
            r"allowed \[-180, 360\] deg",
        ),
        "bearing low": (
            [HEADER, r[0], r[1], rep(r[2], "bearing_deg", "-181"), *r[3:]],
            r"row 3 \(line 4\), column bearing_deg",
        ),
        "elevation high": (
            [HEADER, *r[:4], rep(r[4], "elevation_deg", "180.1")],
            r"row 5 \(line 6\), column elevation_deg: 180.1 is out of range",
        ),
        "elevation negative": (
            [HEADER, rep(r[0], "elevation_deg", "-0.5"), *r[1:]],
            r"row 1 \(line 2\), column elevation_deg",
        ),
        "short row": (
            [HEADER, r[0], "1,2990,45.5", *r[2:]],
            r"row 2 \(line 3\), column elevation_deg: the row has only 3 cells",
        ),
        "long row": ([HEADER, r[0], r[1] + ",7", *r[2:]], r"row 2 \(line 3\): 8 cells"),
        "two rows": ([HEADER, r[0], r[1]], r"2 data row\(s\); at least 3"),
        "one complete row": (
            [HEADER, r[0], rep(r[1], "range_m", ""), rep(r[2], "elevation_deg", "")],
            r"1 complete row\(s\).*at least 2",
        ),
    }


BAD_CASES = _bad_cases()


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_logs_name_row_and_column(tmp_path, case):
    lines, pattern = BAD_CASES[case]
    path = _write(tmp_path, lines)
    with pytest.raises(logs.LogError, match=pattern) as err:
        logs.read_log(path)
    assert isinstance(err.value, ValueError)
    assert str(path) in str(err.value)


def test_line_numbers_count_comments_and_blank_lines(tmp_path):
    lines = ["# comment", HEADER, GOOD_ROWS[0], "", GOOD_ROWS[1], "abc,2980,46,45.4,10,0,10"]
    with pytest.raises(logs.LogError, match=r"row 3 \(line 6\), column time_s: 'abc'"):
        logs.read_log(_write(tmp_path, lines))


def test_binary_file_is_a_log_error(tmp_path):
    path = tmp_path / "log.csv"
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(logs.LogError, match="not a UTF-8 text file|malformed CSV"):
        logs.read_log(path)


def test_elevation_from_horizontal_range(tmp_path):
    rows = [GOOD_ROWS[0], _replace_cell(GOOD_ROWS[1], "elevation_deg", "95"), *GOOD_ROWS[2:]]
    with pytest.raises(logs.LogError, match=r"row 2 \(line 3\), column elevation_deg.*-90"):
        logs.read_log(_write(tmp_path, [HEADER, *rows]), elevation_from_horizontal=True)


# --------------------------------------------------------------------------------------------
# Writing logs


@pytest.mark.parametrize("from_horizontal", [False, True])
def test_write_log_round_trip(tmp_path, from_horizontal):
    _, m = scenario.simulate(jax.random.PRNGKey(3), scenario.scenario2(), 40)
    z = np.asarray(m.z).copy()
    z[5, 0] = np.nan
    z[9, :] = np.nan
    m = m._replace(z=jnp.asarray(z))
    path = tmp_path / "log.csv"
    logs.write_log(path, m, elevation_from_horizontal=from_horizontal)
    header = path.read_text().splitlines()[0]
    assert header == ",".join(logs.LOG_COLUMNS)
    back = logs.read_log(path, elevation_from_horizontal=from_horizontal, dtype=jnp.float64)
    np.testing.assert_array_equal(back.time, m.time)
    np.testing.assert_array_equal(back.observer_position, m.observer_position)
    np.testing.assert_array_equal(np.isnan(back.z), np.isnan(z))
    # Degree conversion (and 90 - E) cost at most a few ulps.
    np.testing.assert_allclose(back.z, z, rtol=1e-13, atol=1e-13)
    bearings = [
        float(line.split(",")[2])
        for line in path.read_text().splitlines()[1:]
        if line.split(",")[2]
    ]
    assert all(0.0 <= b < 360.0 for b in bearings)


def test_shift_origin_keeps_differences():
    t = jnp.asarray([1.7e9, 1.7e9 + 1.5, 1.7e9 + 2.25])
    obs = jnp.asarray([[4.5e5, 6.1e6, 3.0], [4.5e5 + 5, 6.1e6 + 1, 3.5], [4.5e5 + 9, 6.1e6, 4.0]])
    z = jnp.ones((3, 3))
    shifted = logs.shift_origin(Measurements(t, z, obs), jnp.float32)
    assert shifted.time.dtype == jnp.float32
    np.testing.assert_array_equal(shifted.time, [0.0, 1.5, 2.25])
    np.testing.assert_array_equal(shifted.observer_position, [[0, 0, 0], [5, 1, 0.5], [9, 0, 1.0]])


# --------------------------------------------------------------------------------------------
# Limits, streaming, messages (issue 10)


def _rows(n, step=1.0, rng=3000.0, obs=(0.0, 0.0, 10.0), t0=0.0):
    return [f"{t0 + i * step!r},{rng},45,45,{obs[0] + 5 * i},{obs[1]},{obs[2]}" for i in range(n)]


@pytest.mark.parametrize(
    "rows, pattern",
    [
        (_rows(5, rng=1e300), r"row 1 \(line 2\), column range_m: 1e\+300 is out of range: "),
        (_rows(5, rng=2e6), r"column range_m: 2000000.0 .*allowed \[1, 1e\+06\] m"),
        (_rows(5, rng=0.5), r"column range_m: 0.5 .*allowed \[1, 1e\+06\] m"),
        (_rows(5, obs=(1e15, 0.0, 0.0)), r"column observer_x_m: 1e\+15 is .*\[-1e\+08, 1e\+08\] m"),
        (_rows(5, obs=(0.0, -1e300, 0.0)), r"column observer_y_m"),
        (_rows(5, step=1e9), r"row 2 \(line 3\), column time_s: time step 1e\+09 s .*3600\] s"),
        (_rows(5, step=3e4), r"time step 30000 s from the previous row is out of range"),
        (_rows(5, step=1e-4), r"time step 0.0001 s .*allowed \[0.01, 3600\] s"),
    ],
)
def test_absurd_magnitudes_refused_with_the_allowed_range(tmp_path, rows, pattern):
    with pytest.raises(logs.LogError, match=pattern):
        logs.read_log(_write(tmp_path, [HEADER, *rows]), dtype=jnp.float64)


def test_float32_limits_and_resolution(tmp_path):
    assert logs.log_limits(jnp.float32) == logs.LIMITS_FLOAT32
    assert logs.log_limits(jnp.float64) == logs.log_limits(None) == logs.LIMITS_FLOAT64
    ok = _write(tmp_path, [HEADER, *_rows(5, step=3e4 / 100)])
    logs.read_log(ok, dtype=jnp.float32)
    with pytest.raises(logs.LogError, match=r"time step 3600 s .*\[0.01, 300\] s in float32"):
        logs.read_log(_write(tmp_path, [HEADER, *_rows(5, step=3600.0)]), dtype=jnp.float32)
    logs.read_log(_write(tmp_path, [HEADER, *_rows(5, step=3600.0)]), dtype=jnp.float64)
    with pytest.raises(logs.LogError, match=r"range_m: 5.0 .*\[10, 1e\+06\] m in float32"):
        logs.read_log(_write(tmp_path, [HEADER, *_rows(5, rng=5.0)]), dtype=jnp.float32)
    # Epoch times are fine in float32 (recentred in float64 first), but steps float32 cannot
    # hold once far from the first row are refused, naming the row.
    rows = _rows(700, step=300.0, t0=1.7e9)  # to 2.1e5 s from the first row: 1/64 s apart
    rows.append(f"{1.7e9 + 699 * 300.0 + 0.02!r},3000,45,45,0,0,10")
    path = _write(tmp_path, [HEADER, *rows])
    logs.read_log(path, dtype=jnp.float64)
    with pytest.raises(logs.LogError, match=r"row 701 .*time_s: .*float32 cannot hold the step"):
        logs.read_log(path, dtype=jnp.float32)


def test_read_log_recentre_keeps_epoch_differences_in_float32(tmp_path):
    rows = _rows(5, step=0.5, t0=1.7e9, obs=(4.5e7, -6.1e7, 3.0))
    path = _write(tmp_path, [HEADER, *rows])
    m = logs.read_log(path, dtype=jnp.float32, recentre=True)
    assert m.time.dtype == jnp.float32
    np.testing.assert_array_equal(m.time, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(m.observer_position[:, 0], [0.0, 5.0, 10.0, 15.0, 20.0])


def test_unterminated_quote_names_its_line_and_the_message_is_short(tmp_path):
    rows = [*GOOD_ROWS, *_rows(3000, t0=5.0)]
    rows[4] = rows[4].replace(",", ',"', 1)  # row 5, line 6
    with pytest.raises(logs.LogError, match="unterminated quote from line 6") as err:
        logs.read_log(_write(tmp_path, [HEADER, *rows]))
    assert len(str(err.value)) < 300
    # A huge cell is quoted only in part.
    rows = list(GOOD_ROWS)
    rows[1] = _replace_cell(rows[1], "range_m", "x" * 100_000)
    with pytest.raises(logs.LogError, match=r"row 2 \(line 3\), column range_m: 'xxx") as err:
        logs.read_log(_write(tmp_path, [HEADER, *rows]))
    assert len(str(err.value)) < 300


@pytest.mark.parametrize("chunk_rows", [1, 2, 7, 4096])
def test_iter_log_chunks_are_the_log_and_errors_do_not_depend_on_them(tmp_path, chunk_rows):
    path = _write(tmp_path, [HEADER, *_rows(20)])
    chunks = list(logs.iter_log(path, chunk_rows=chunk_rows))
    assert all(len(c.time) == chunk_rows for c in chunks[:-1])
    assert [c.first_row for c in chunks] == list(range(1, 21, chunk_rows))
    np.testing.assert_array_equal(np.concatenate([c.line for c in chunks]), np.arange(2, 22))
    whole = logs.read_log(path, dtype=jnp.float64)
    np.testing.assert_array_equal(np.concatenate([c.time for c in chunks]), whole.time)
    np.testing.assert_array_equal(np.concatenate([c.z for c in chunks]), whole.z)
    rows = _rows(20)
    rows[13] = _replace_cell(rows[13], "bearing_deg", "400")
    rows[17] = _replace_cell(rows[17], "time_s", "abc")
    with pytest.raises(logs.LogError, match=r"row 14 \(line 15\), column bearing_deg: 400.0"):
        list(logs.iter_log(_write(tmp_path, [HEADER, *rows]), chunk_rows=chunk_rows))


def test_chunks_shifted_on_the_first_rows_origin_are_the_log_recentred(tmp_path):
    # The one origin shift serves a whole log and a stream of its chunks alike.
    rows = _rows(20, step=0.5, t0=1.7e9, obs=(4.5e7, -6.1e7, 3.0))
    path = _write(tmp_path, [HEADER, *rows])
    chunks = list(logs.iter_log(path, chunk_rows=7))
    origin = logs.log_origin(chunks[0])
    assert origin.time == 1.7e9
    np.testing.assert_array_equal(origin.observer_position, [4.5e7, -6.1e7, 3.0])
    parts = [logs.shift_origin(c, jnp.float32, origin=origin) for c in chunks]
    whole = logs.read_log(path, dtype=jnp.float32, recentre=True)
    for name in ("time", "z", "observer_position"):
        joined = np.concatenate([np.asarray(getattr(p, name)) for p in parts])
        np.testing.assert_array_equal(joined, np.asarray(getattr(whole, name)), err_msg=name)
    assert whole.time.dtype == jnp.float32
    # Closed form: 0.5 s steps and 5 m per row east, exact in float32.
    np.testing.assert_array_equal(whole.time, 0.5 * np.arange(20))
    np.testing.assert_array_equal(whole.observer_position[:, 0], 5.0 * np.arange(20))
    np.testing.assert_array_equal(whole.observer_position[:, 1:], 0.0)
