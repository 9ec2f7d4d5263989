"""Tests of jaxtma.io: log reading and validation, log/track writing, parameter JSON."""

from __future__ import annotations

import json
import math
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, io, scenario
from jaxtma import params as params_lib
from jaxtma.detect import FilterConfig
from jaxtma.filters import IMM, UKF
from jaxtma.filters.base import Estimates, StepInfo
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
    m = io.read_log(_write(tmp_path, lines), dtype=jnp.float64)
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
    m = io.read_log(path, elevation_from_horizontal=True, dtype=jnp.float64)
    np.testing.assert_allclose(np.rad2deg(m.z[:, 2]), [60.0, 120.0, 90.0], rtol=1e-14)
    r = geometry.polar_to_cartesian(m.z[:, 0], m.z[:, 1], m.z[:, 2])
    expected = [
        [1000 * math.sqrt(3) / 2, 0.0, 500.0],
        [1000 * math.sqrt(3) / 2, 0.0, -500.0],
        [1000.0, 0.0, 0.0],
    ]
    np.testing.assert_allclose(r, expected, atol=1e-9)
    # Read without the flag, 30 and -30 mean from the vertical: -30 is out of range.
    with pytest.raises(io.LogError, match=r"row 2 \(line 3\), column elevation_deg"):
        io.read_log(path, dtype=jnp.float64)


def test_missing_cells_are_nan_only_where_empty(tmp_path):
    rows = list(GOOD_ROWS)
    rows[2] = _replace_cell(rows[2], "range_m", "")
    rows[3] = _replace_cell(rows[3], "bearing_deg", " NaN ")
    rows[4] = _replace_cell(rows[4], "elevation_deg", "")
    m = io.read_log(_write(tmp_path, [HEADER, *rows]), dtype=jnp.float64)
    nan = np.isnan(np.asarray(m.z))
    expected = np.zeros((5, 3), bool)
    expected[2, 0] = expected[3, 1] = expected[4, 2] = True
    np.testing.assert_array_equal(nan, expected)
    assert float(m.z[2, 1]) == pytest.approx(math.radians(46.0))


def test_read_log_float32(tmp_path):
    m = io.read_log(_write(tmp_path, [HEADER, *GOOD_ROWS]), dtype=jnp.float32)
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
    with pytest.raises(io.LogError, match=pattern) as err:
        io.read_log(path)
    assert isinstance(err.value, ValueError)
    assert str(path) in str(err.value)


def test_line_numbers_count_comments_and_blank_lines(tmp_path):
    lines = ["# comment", HEADER, GOOD_ROWS[0], "", GOOD_ROWS[1], "abc,2980,46,45.4,10,0,10"]
    with pytest.raises(io.LogError, match=r"row 3 \(line 6\), column time_s: 'abc'"):
        io.read_log(_write(tmp_path, lines))


def test_binary_file_is_a_log_error(tmp_path):
    path = tmp_path / "log.csv"
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(io.LogError, match="not a UTF-8 text file|malformed CSV"):
        io.read_log(path)


def test_elevation_from_horizontal_range(tmp_path):
    rows = [GOOD_ROWS[0], _replace_cell(GOOD_ROWS[1], "elevation_deg", "95"), *GOOD_ROWS[2:]]
    with pytest.raises(io.LogError, match=r"row 2 \(line 3\), column elevation_deg.*-90"):
        io.read_log(_write(tmp_path, [HEADER, *rows]), elevation_from_horizontal=True)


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
    io.write_log(path, m, elevation_from_horizontal=from_horizontal)
    header = path.read_text().splitlines()[0]
    assert header == ",".join(io.LOG_COLUMNS)
    back = io.read_log(path, elevation_from_horizontal=from_horizontal, dtype=jnp.float64)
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
    shifted = io.shift_origin(Measurements(t, z, obs), jnp.float32)
    assert shifted.time.dtype == jnp.float32
    np.testing.assert_array_equal(shifted.time, [0.0, 1.5, 2.25])
    np.testing.assert_array_equal(shifted.observer_position, [[0, 0, 0], [5, 1, 0.5], [9, 0, 1.0]])


# --------------------------------------------------------------------------------------------
# Track output


def _fake_run(T=6):
    """Hand-made filter outputs: two rows before initialisation, one non-fused row."""
    x = np.zeros((T, 6))
    x[2:] = [0.0, -10.0, 0.0, 100.0, -100.0, 100.0 * math.sqrt(2)]  # course 180, bearing 135
    x[5] = [-3.0, 4.0, 0.0, -1.0, 0.0, 0.0]  # course 323.13, bearing 270, elevation 90
    P = np.zeros((T, 6, 6))
    P[2:] = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    init = np.arange(T) >= 2
    fused = init & (np.arange(T) != 4)
    info = StepInfo(
        innovation=jnp.zeros((T, 3)),
        innovation_cov=jnp.broadcast_to(jnp.eye(3), (T, 3, 3)),
        nis=jnp.asarray(np.where(fused, 2.5, 0.0)),
        statistic=jnp.asarray(np.arange(T, dtype=float)),
        gate=jnp.asarray([0, 0, 0, 1, 1, 0], dtype=float),
        fused=jnp.asarray(fused),
        initialised=jnp.asarray(init),
        repaired=jnp.zeros(T, bool),
    )
    m = Measurements(
        time=jnp.arange(T) * 2.0 + 0.5, z=jnp.ones((T, 3)), observer_position=jnp.zeros((T, 3))
    )
    return m, Estimates(jnp.asarray(x), jnp.asarray(P)), info


def test_write_track_columns_and_values(tmp_path):
    m, est, info = _fake_run()
    path = tmp_path / "track.csv"
    io.write_track(path, m, est, info)
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == list(io.TRACK_COLUMNS)
    assert len(lines) == 7
    rows = [dict(zip(io.TRACK_COLUMNS, line.split(","), strict=True)) for line in lines[1:]]
    # Before initialisation: estimate and covariance cells empty, flags present.
    for row in rows[:2]:
        for col in ("vx_mps", "course_deg", "range_m", "var_rz_m2", "nis"):
            assert row[col] == ""
        assert row["fused"] == "0" and row["maneuver"] == "0"
    r2 = rows[2]
    assert float(r2["time_s"]) == 4.5
    assert float(r2["course_deg"]) == pytest.approx(180.0, abs=1e-12)
    assert float(r2["speed_mps"]) == pytest.approx(10.0)
    assert float(r2["bearing_deg"]) == pytest.approx(135.0, abs=1e-12)
    assert float(r2["elevation_deg"]) == pytest.approx(45.0, abs=1e-12)
    assert float(r2["range_m"]) == pytest.approx(200.0, rel=1e-14)
    assert float(r2["var_vy_m2_s2"]) == 2.0 and float(r2["var_rz_m2"]) == 6.0
    assert float(r2["nis"]) == 2.5 and r2["fused"] == "1"
    assert rows[3]["maneuver"] == "1"
    assert rows[4]["nis"] == "" and rows[4]["fused"] == "0"  # predicted through
    assert float(rows[5]["course_deg"]) == pytest.approx(360.0 - math.degrees(math.atan2(3, 4)))
    assert float(rows[5]["bearing_deg"]) == pytest.approx(270.0)
    assert float(rows[5]["elevation_deg"]) == pytest.approx(90.0)
    assert float(rows[5]["window_statistic"]) == 5.0


def test_write_is_atomic(tmp_path, monkeypatch):
    m, est, info = _fake_run()
    path = tmp_path / "track.csv"
    path.write_text("previous\n")

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(io.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        io.write_track(path, m, est, info)
    assert path.read_text() == "previous\n"
    assert os.listdir(tmp_path) == ["track.csv"]  # no temporary file left behind
    with pytest.raises(OSError):
        io.write_track(tmp_path / "no_such_dir" / "t.csv", m, est, info)


# --------------------------------------------------------------------------------------------
# Parameter JSON


def test_params_json_round_trip(tmp_path):
    p = params_lib.make_params(
        fudge=7.5,
        threshold=25.0,
        sigma_w=0.07,
        gate_temperature=0.3,
        alpha=0.8,
        beta=1.5,
        kappa=1.0,
        sigma_range_m=12.0,
        sigma_bearing_deg=0.5,
        sigma_elevation_deg=0.25,
    )
    c = UKF(detector="bearing", gate="soft", window=7, min_on=3)
    path = tmp_path / "p.json"
    io.save_params(path, c, p, extra={"seed": np.int64(3), "loss": jnp.asarray(np.nan)})
    data = json.loads(path.read_text())
    assert data["filter"] == "ukf"
    assert set(data["params"]) == set(params_lib.UKF_SCHEMA.keys())
    assert set(data["config"]) == set(FilterConfig._fields)
    assert data["params"]["sigma_bearing_deg"] == pytest.approx(0.5, rel=1e-15)
    assert data["seed"] == 3 and data["loss"] is None
    c2, p2 = io.load_params(path)
    assert c2 == c and type(c2) is UKF
    chex.assert_trees_all_close(p2, p, rtol=1e-15)


def test_imm_params_round_trip_and_wrong_filter(tmp_path):
    filt = IMM(window=4, update="ekf")
    p = filt.make_params(sigma_w=0.02, sigma_w_high=1.5, rate_up=1e-4, rate_down=0.2)
    path = tmp_path / "imm.json"
    io.save_params(path, filt, p)
    f2, p2 = io.load_params(path)
    assert f2 == filt and type(f2) is IMM
    chex.assert_trees_all_close(p2, p, rtol=1e-15)
    f3, _ = io.load_params(path, expect=IMM)
    assert f3 == filt
    with pytest.raises(ValueError, match="holds 'imm' parameters.*expected 'ukf'"):
        io.load_params(path, expect=UKF())
    with pytest.raises(ValueError, match="fudge does not apply to the IMM"):
        io.load_params(path, overrides={"fudge": 3.0})


def test_legacy_files_without_filter_are_ukf_files(tmp_path):
    # The format written by save_params before filters became values: no "filter" key.
    path = tmp_path / "old.json"
    path.write_text(
        json.dumps(
            {
                "params": {"fudge": 3.62, "threshold": 29.66, "sigma_w": 0.04,
                           "gate_temperature": 1.0, "alpha": 0.5, "beta": 2.0, "kappa": 0.0,
                           "sigma_range_m": 10.0, "sigma_bearing_deg": 0.33,
                           "sigma_elevation_deg": 0.33},
                "config": {"detector": "full", "gate": "hard", "window": 5, "min_on": 0},
                "evaluation": {"table": {}},
            }
        )
    )  # fmt: skip
    f, p = io.load_params(path)
    assert f == UKF() and float(p.fudge) == 3.62 and float(p.threshold) == 29.66


def test_flat_file_is_refused(tmp_path):
    path = tmp_path / "flat.json"
    path.write_text(json.dumps({"fudge": 5}))
    with pytest.raises(ValueError, match="fudge is at the top level"):
        io.load_params(path)


def test_presets_load_by_name():
    names = io.preset_names()
    assert "paper-defaults" in names
    for name in names:
        f, p = io.load_preset(name)
        params_lib.check(f.schema, p)
    f, p = io.load_preset("paper-defaults")
    assert f == UKF()
    chex.assert_trees_all_close(p, UKF().default_params())
    with pytest.raises(ValueError, match="allowed"):
        io.load_preset("no-such-preset")


def test_params_missing_keys_take_defaults(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(
        json.dumps(
            {
                "params": {"fudge": 4, "threshold": None},
                "config": {"detector": "bearing"},
                "notes": "ignored",
            }
        )
    )
    c, p = io.load_params(path)
    assert c == UKF(detector="bearing")
    assert float(p.fudge) == 4.0
    assert float(p.threshold) == pytest.approx(15.086, abs=1e-3)  # chi2 99 % of 5 dof
    assert float(p.sigma_w) == params_lib.DEFAULT_SIGMA_W
    c0, p0 = io.params_from_dict({})
    chex.assert_trees_all_close(p0, params_lib.make_params())
    assert c0 == UKF()


def test_params_overrides_win_over_file(tmp_path):
    path = tmp_path / "p.json"
    path.write_text(
        json.dumps(
            {"params": {"fudge": 20, "sigma_w": 0.1}, "config": {"min_on": 4, "gate": "soft"}}
        )
    )
    c, p = io.load_params(path, overrides={"fudge": 5.0, "sigma_w": None, "gate": "hard"})
    assert float(p.fudge) == 5.0 and float(p.sigma_w) == 0.1
    assert c == UKF(gate="hard", min_on=4)


@pytest.mark.parametrize(
    "data, pattern",
    [
        ({"params": {"fudge": 0.5}}, r"params\.fudge = 0.5 is out of range"),
        ({"params": {"sigma_bearing_deg": -1}}, r"params\.sigma_bearing_deg"),
        ({"params": {"sigma_w": "big"}}, r"params\.sigma_w = 'big': must be a number"),
        ({"params": {"fudge_factor": 3}}, r"params: unknown field 'fudge_factor'"),
        ({"filter": "kf"}, r"filter = 'kf': allowed 'ukf', 'ekf', 'imm'"),
        ({"config": {"detector": "nis"}}, r"config\.detector = 'nis'"),
        ({"config": {"window": 2.5}}, r"config\.window = 2.5: must be an integer"),
        ({"config": {"min_on": -1}}, r"config\.min_on"),
        ({"params": [1, 2]}, r"params: must be an object"),
    ],
)
def test_params_bad_values_name_the_field(tmp_path, data, pattern):
    path = tmp_path / "p.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=pattern) as err:
        io.load_params(path)
    assert str(path) in str(err.value)


def test_params_bad_json(tmp_path):
    path = tmp_path / "p.json"
    path.write_text("{fudge: 3}")
    with pytest.raises(ValueError, match="not valid JSON"):
        io.load_params(path)


def test_to_jsonable():
    out = io.to_jsonable(
        {
            "a": np.float32(1.5),
            "b": jnp.asarray([1.0, jnp.nan, jnp.inf]),
            "c": FilterConfig(),
            "d": (np.int32(2), np.bool_(True), None, float("nan")),
            "e": jnp.arange(4).reshape(2, 2),
            "f": jnp.float64,
            "g": np.array(True),
        }
    )
    assert out == {
        "a": 1.5,
        "b": [1.0, None, None],
        "c": {
            "detector": "full",
            "gate": "hard",
            "window": 5,
            "min_on": 0,
            "statistic": "window",
            "gate_source": "detector",
            "truth_margin": 0,
        },
        "d": [2, True, None, None],
        "e": [[0, 1], [2, 3]],
        "f": "float64",
        "g": True,
    }
    json.dumps(out, allow_nan=False)
    assert type(out["d"][0]) is int and type(out["a"]) is float
    with pytest.raises(TypeError):
        io.to_jsonable(object())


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
    with pytest.raises(io.LogError, match=pattern):
        io.read_log(_write(tmp_path, [HEADER, *rows]), dtype=jnp.float64)


def test_float32_limits_and_resolution(tmp_path):
    assert io.log_limits(jnp.float32) == io.LIMITS_FLOAT32
    assert io.log_limits(jnp.float64) == io.log_limits(None) == io.LIMITS_FLOAT64
    ok = _write(tmp_path, [HEADER, *_rows(5, step=3e4 / 100)])
    io.read_log(ok, dtype=jnp.float32)
    with pytest.raises(io.LogError, match=r"time step 3600 s .*\[0.01, 300\] s in float32"):
        io.read_log(_write(tmp_path, [HEADER, *_rows(5, step=3600.0)]), dtype=jnp.float32)
    io.read_log(_write(tmp_path, [HEADER, *_rows(5, step=3600.0)]), dtype=jnp.float64)
    with pytest.raises(io.LogError, match=r"range_m: 5.0 .*\[10, 1e\+06\] m in float32"):
        io.read_log(_write(tmp_path, [HEADER, *_rows(5, rng=5.0)]), dtype=jnp.float32)
    # Epoch times are fine in float32 (recentred in float64 first), but steps float32 cannot
    # hold once far from the first row are refused, naming the row.
    rows = _rows(700, step=300.0, t0=1.7e9)  # to 2.1e5 s from the first row: 1/64 s apart
    rows.append(f"{1.7e9 + 699 * 300.0 + 0.02!r},3000,45,45,0,0,10")
    path = _write(tmp_path, [HEADER, *rows])
    io.read_log(path, dtype=jnp.float64)
    with pytest.raises(io.LogError, match=r"row 701 .*time_s: .*float32 cannot hold the step"):
        io.read_log(path, dtype=jnp.float32)


def test_read_log_recentre_keeps_epoch_differences_in_float32(tmp_path):
    rows = _rows(5, step=0.5, t0=1.7e9, obs=(4.5e7, -6.1e7, 3.0))
    path = _write(tmp_path, [HEADER, *rows])
    m = io.read_log(path, dtype=jnp.float32, recentre=True)
    assert m.time.dtype == jnp.float32
    np.testing.assert_array_equal(m.time, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(m.observer_position[:, 0], [0.0, 5.0, 10.0, 15.0, 20.0])


def test_unterminated_quote_names_its_line_and_the_message_is_short(tmp_path):
    rows = [*GOOD_ROWS, *_rows(3000, t0=5.0)]
    rows[4] = rows[4].replace(",", ',"', 1)  # row 5, line 6
    with pytest.raises(io.LogError, match="unterminated quote from line 6") as err:
        io.read_log(_write(tmp_path, [HEADER, *rows]))
    assert len(str(err.value)) < 300
    # A huge cell is quoted only in part.
    rows = list(GOOD_ROWS)
    rows[1] = _replace_cell(rows[1], "range_m", "x" * 100_000)
    with pytest.raises(io.LogError, match=r"row 2 \(line 3\), column range_m: 'xxx") as err:
        io.read_log(_write(tmp_path, [HEADER, *rows]))
    assert len(str(err.value)) < 300


@pytest.mark.parametrize("chunk_rows", [1, 2, 7, 4096])
def test_iter_log_chunks_are_the_log_and_errors_do_not_depend_on_them(tmp_path, chunk_rows):
    path = _write(tmp_path, [HEADER, *_rows(20)])
    chunks = list(io.iter_log(path, chunk_rows=chunk_rows))
    assert all(len(c.time) == chunk_rows for c in chunks[:-1])
    assert [c.first_row for c in chunks] == list(range(1, 21, chunk_rows))
    np.testing.assert_array_equal(np.concatenate([c.line for c in chunks]), np.arange(2, 22))
    whole = io.read_log(path, dtype=jnp.float64)
    np.testing.assert_array_equal(np.concatenate([c.time for c in chunks]), whole.time)
    np.testing.assert_array_equal(np.concatenate([c.z for c in chunks]), whole.z)
    rows = _rows(20)
    rows[13] = _replace_cell(rows[13], "bearing_deg", "400")
    rows[17] = _replace_cell(rows[17], "time_s", "abc")
    with pytest.raises(io.LogError, match=r"row 14 \(line 15\), column bearing_deg: 400.0"):
        list(io.iter_log(_write(tmp_path, [HEADER, *rows]), chunk_rows=chunk_rows))


# --------------------------------------------------------------------------------------------
# Output paths and the atomic writer (issue 10, items 6-7)


def test_output_path_refusals(tmp_path):
    log = _write(tmp_path, [HEADER, *GOOD_ROWS])
    (tmp_path / "dir").mkdir()
    link = tmp_path / "link.csv"
    link.symlink_to(log)
    hard = tmp_path / "hard.csv"
    os.link(log, hard)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    cases = {
        str(tmp_path / "out.csv") + "/": "ends with '/'",
        str(tmp_path / "dir"): "is a folder",
        str(link): "is the input",
        str(hard): "is the input",
        str(log): "is the input",
        str(fifo): "not a regular file",
        "/dev/null": "not a regular file",
    }
    for path, what in cases.items():
        with pytest.raises(ValueError, match=what):
            io.check_output_path(path, inputs=[log])
        with pytest.raises(ValueError, match=what):
            io.atomic_write_text(path, "x", inputs=[log])
    assert log.read_text().startswith(HEADER)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        io.check_output_path(tmp_path / "nope" / "x.csv")
    assert sorted(os.listdir(tmp_path)) == ["dir", "fifo", "hard.csv", "link.csv", "log.csv"]


def test_atomic_writer_follows_symlinks_keeps_modes_and_respects_the_umask(tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old\n")
    os.chmod(target, 0o640)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    io.atomic_write_text(link, "new\n")
    assert link.is_symlink() and target.read_text() == "new\n"
    assert stat_mode(target) == 0o640  # an existing file keeps its mode
    old = os.umask(0o027)
    try:
        io.atomic_write_text(tmp_path / "fresh.json", "x")
        os.umask(0o002)
        io.atomic_write_text(tmp_path / "fresh2.json", "x")
    finally:
        os.umask(old)
    assert stat_mode(tmp_path / "fresh.json") == 0o640  # 0666 less the umask, not 0600
    assert stat_mode(tmp_path / "fresh2.json") == 0o664
    assert sorted(os.listdir(tmp_path)) == ["fresh.json", "fresh2.json", "link.json", "real.json"]


def stat_mode(path):
    return os.stat(path).st_mode & 0o777
