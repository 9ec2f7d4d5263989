"""Tests of jaxtma.io.tracks: the track table and CSV, its numpy angles, the track_log pipeline."""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import geometry, scenario
from jaxtma.filters import UKF, drivers
from jaxtma.filters.base import Estimates, StepInfo
from jaxtma.io import files, logs, tracks
from jaxtma.scenario import Measurements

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
    tracks.write_track(path, m, est, info)
    lines = path.read_text().splitlines()
    assert lines[0].split(",") == list(tracks.TRACK_COLUMNS)
    assert len(lines) == 7
    rows = [dict(zip(tracks.TRACK_COLUMNS, line.split(","), strict=True)) for line in lines[1:]]
    # Before initialisation: every cell empty but the time and the fused flag.
    for row in rows[:2]:
        empty = [c for c in tracks.TRACK_COLUMNS if c not in ("time_s", "fused")]
        assert all(row[c] == "" for c in empty), row
        assert row["fused"] == "0"
    r2 = rows[2]
    assert float(r2["time_s"]) == 4.5
    assert float(r2["course_deg"]) == pytest.approx(180.0, abs=1e-12)
    assert float(r2["speed_mps"]) == pytest.approx(10.0)
    assert float(r2["bearing_deg"]) == pytest.approx(135.0, abs=1e-12)
    assert float(r2["elevation_deg"]) == pytest.approx(45.0, abs=1e-12)
    assert float(r2["range_m"]) == pytest.approx(200.0, rel=1e-14)
    assert float(r2["var_vy_m2_s2"]) == 2.0 and float(r2["var_rz_m2"]) == 6.0
    assert float(r2["cov_vx_vy_m2_s2"]) == 0.0 and r2["maneuver"] == "0"
    assert float(r2["window_statistic"]) == 2.0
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

    monkeypatch.setattr(files.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        tracks.write_track(path, m, est, info)
    assert path.read_text() == "previous\n"
    assert os.listdir(tmp_path) == ["track.csv"]  # no temporary file left behind
    with pytest.raises(OSError):
        tracks.write_track(tmp_path / "no_such_dir" / "t.csv", m, est, info)


# --------------------------------------------------------------------------------------------
# The angles in numpy: the digits the JAX geometry gives


def _jax_angles(x):
    """Course, range, bearing, elevation by the JAX geometry, op by op (as io computed them)."""
    v, r = x[:, :3], x[:, 3:]
    rng, brg, elev = geometry.cartesian_to_polar(r)
    course = geometry.wrap_to_2pi(geometry.course(v))
    return tuple(
        np.asarray(a, dtype=np.float64) for a in (course, rng, geometry.wrap_to_2pi(brg), elev)
    )


def _states(dtype):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.standard_normal((500, 6)) * s for s in (1e-3, 1.0, 1e3, 1e6)])
    x[:10, 3:5] = 0.0  # straight below: horizontal distance 0
    x[10:20, :2] = 0.0  # vertical velocity: course of a zero horizontal velocity
    x[20:30] = 0.0
    x[30, 3], x[31, 1], x[32] = np.inf, -np.inf, np.nan
    return x.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_numpy_angles_equal_the_jax_geometry(dtype):
    # To a few ulps, never bit for bit: XLA compiles jnp.hypot for the host CPU (it may contract
    # 1 + t**2 into a fused multiply-add), so its last bit depends on the machine.
    x = _states(dtype)
    for name, got, want in zip(
        ("course", "range", "bearing", "elevation"),
        tracks._track_angles(x),
        _jax_angles(jnp.asarray(x)),
        strict=True,
    ):
        _assert_ulps(got, want, dtype, name)


def _assert_ulps(got, want, dtype, name):
    eps = np.finfo(dtype).eps
    both_nan = np.isnan(got) & np.isnan(want)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=name)
    np.testing.assert_allclose(got[~both_nan], want[~both_nan], rtol=8 * eps, atol=0, err_msg=name)


def test_numpy_angles_on_filter_estimates_and_against_closed_forms(sim_run):
    _, est, info = sim_run
    x = np.asarray(est.x)
    course, rng, brg, elev = tracks._track_angles(x)
    for name, got, want in zip(
        ("course", "range", "bearing", "elevation"),
        (course, rng, brg, elev),
        _jax_angles(jnp.asarray(x)),
        strict=True,
    ):
        _assert_ulps(got, want, x.dtype, name)
    # Independent closed forms (libm's hypot and atan2, a modulo for the wrap), once initialised
    # (before, the state is zero).
    init = np.asarray(info.initialised)
    x, course, rng, brg, elev = (a[init] for a in (x, course, rng, brg, elev))
    r = x[:, 3:]
    np.testing.assert_allclose(rng, np.linalg.norm(r, axis=1), rtol=1e-15)
    np.testing.assert_allclose(brg, np.mod(np.arctan2(r[:, 0], r[:, 1]), 2 * np.pi), rtol=1e-14)
    np.testing.assert_allclose(elev, np.arccos(r[:, 2] / np.linalg.norm(r, axis=1)), rtol=1e-9)
    np.testing.assert_allclose(course, np.mod(np.arctan2(x[:, 0], x[:, 1]), 2 * np.pi), rtol=1e-14)


# --------------------------------------------------------------------------------------------
# track_log: the pipeline as a library call

T_LOG = 40


@pytest.fixture(scope="module")
def sim_run():
    """Scenario 2, 40 samples, and the UKF run in one pass over them (the reference)."""
    _, m = scenario.simulate(jax.random.PRNGKey(3), scenario.scenario2(), T_LOG)
    est, info = UKF().run(UKF().default_params(), m)
    return m, jax.tree_util.tree_map(np.asarray, est), jax.tree_util.tree_map(np.asarray, info)


def _log(tmp_path, m):
    path = tmp_path / "log.csv"
    logs.write_log(path, m)
    return path


def test_track_log_streams_equal_one_pass_and_returns_the_counts(tmp_path, sim_run):
    m, _, _ = sim_run
    log = _log(tmp_path, m)
    out = tmp_path / "track.csv"
    out.write_text("old\n")
    filt, params = UKF(), UKF().default_params()
    result = tracks.track_log(log, out, filt, params, dtype=jnp.float64, chunk_rows=16)
    # Reference: the log read whole, recentred, one filter pass, the table written at once.
    whole = logs.read_log(log, dtype=jnp.float64, recentre=True)
    est, info = filt.run(params, whole)
    as_read = logs.read_log(log, dtype=jnp.float64)
    ref = tmp_path / "ref.csv"
    tracks.write_track(ref, as_read, est, info)
    assert out.read_bytes() == ref.read_bytes()
    fused, init = np.asarray(info.fused), np.asarray(info.initialised)
    assert isinstance(result, tracks.TrackResult) and result.written
    assert result.rows == T_LOG and result.fused == int(fused.sum()) and result.missing == 0
    assert result.maneuver_on == int((np.asarray(info.gate) > 0.5).sum())
    assert result.first_initialised_row == 1 + int(np.argmax(init))
    assert result.nonfinite_row is None and result.nonfinite_line is None
    last = ref.read_text().splitlines()[-1].split(",")
    for name, cell in zip(tracks.TRACK_COLUMNS, last, strict=True):
        if cell == "":
            assert math.isnan(result.final[name]), name
        else:  # the file holds 10 significant digits (%.10g), the result the float64
            assert result.final[name] == pytest.approx(float(cell), rel=1e-9, abs=1e-300), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "ref.csv", "track.csv"]


def test_track_log_bad_log_and_nonfinite_estimates_write_nothing(tmp_path, sim_run, monkeypatch):
    m, _, _ = sim_run
    log = _log(tmp_path, m)
    out = tmp_path / "track.csv"
    out.write_text("keep me\n")
    filt, params = UKF(), UKF().default_params()
    # A bad row in the last chunk: a LogError, the output untouched.
    lines = log.read_text().splitlines()
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([*lines[:-1], lines[-1].replace(",", ",x", 1)]) + "\n")
    with pytest.raises(logs.LogError, match=rf"row {T_LOG} \(line {T_LOG + 1}\), column range_m"):
        tracks.track_log(bad, out, filt, params, dtype=jnp.float64, chunk_rows=16)
    assert out.read_text() == "keep me\n"
    # The output may not be the log.
    with pytest.raises(ValueError, match="--output .*is the input"):
        tracks.track_log(log, log, filt, params, dtype=jnp.float64, flag="--output")
    # Non-finite estimates in the second chunk: returned, named, nothing written.
    real = drivers.stream_filter

    def poisoned(*args, **kwargs):
        for i, (est, info) in enumerate(real(*args, **kwargs)):
            if i == 1:
                x = np.array(est.x)
                x[3, 0] = np.nan  # row 16 + 4 = 20 (line 21)
                est = est._replace(x=x)
            yield est, info

    monkeypatch.setattr(drivers, "stream_filter", poisoned)
    result = tracks.track_log(log, out, filt, params, dtype=jnp.float64, chunk_rows=16)
    assert not result.written and (result.nonfinite_row, result.nonfinite_line) == (20, 21)
    assert out.read_text() == "keep me\n"
    # After a non-finite chunk the rest of the log is still validated: a bad row is bad input.
    with pytest.raises(logs.LogError, match="column range_m"):
        tracks.track_log(bad, out, filt, params, dtype=jnp.float64, chunk_rows=16)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv", "log.csv", "track.csv"]


# --------------------------------------------------------------------------------------------
# Precision, covariance terms, reading tracks and truth, the derived sigmas (issue 19)


def test_numbers_are_printed_with_the_precision_they_carry():
    table = np.full((1, len(tracks.TRACK_COLUMNS)), np.pi)
    table[0, tracks.TRACK_COLUMNS.index("fused")] = 1.0
    t = np.array([1700000000.123456])
    for dtype, digits in ((np.float64, 10), (np.float32, 7)):
        cells = tracks.format_track_rows(t, table, dtype).strip().split(",")
        assert cells[0] == repr(1700000000.123456)  # the log's time, exactly
        assert cells[1] == f"{np.pi:.{digits}g}" and len(cells[1]) == digits + 1


def test_covariance_terms_and_the_sigmas_equal_a_finite_difference_reference():
    rng = np.random.default_rng(4)
    n = 20
    x = np.column_stack([rng.normal(0, 8, (n, 3)), rng.normal(0, 2000, (n, 3))])
    A = rng.normal(size=(n, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    init = np.ones(n, bool)
    info = StepInfo(
        innovation=jnp.zeros((n, 3)),
        innovation_cov=jnp.broadcast_to(jnp.eye(3), (n, 3, 3)),
        nis=jnp.ones(n),
        statistic=jnp.ones(n),
        gate=jnp.zeros(n),
        fused=jnp.asarray(init),
        initialised=jnp.asarray(init),
        repaired=jnp.zeros(n, bool),
    )
    m = Measurements(jnp.arange(n) * 1.0, jnp.ones((n, 3)), jnp.zeros((n, 3)))
    table = tracks.track_table(m, Estimates(jnp.asarray(x), jnp.asarray(P)), info)
    col = {c: table[:, j] for j, c in enumerate(tracks.TRACK_COLUMNS)}
    np.testing.assert_array_equal(col["cov_vx_vz_m2_s2"], P[:, 0, 2])
    np.testing.assert_array_equal(col["cov_ry_rz_m2"], P[:, 4, 5])
    sig = tracks.track_sigmas(col)
    assert sig.full_covariance

    def quantities(s):
        v, r = s[:3], s[3:]
        return np.array(
            [
                math.atan2(v[0], v[1]),
                np.linalg.norm(v),
                math.atan2(math.hypot(r[0], r[1]), r[2]),
            ]
        )

    for i in range(n):  # central differences of the formulas, then g^T P g
        J = np.zeros((3, 6))
        for k in range(6):
            h = 1e-6 * max(1.0, abs(x[i, k]))
            e = np.zeros(6)
            e[k] = h
            J[:, k] = (quantities(x[i] + e) - quantities(x[i] - e)) / (2 * h)
        want = np.sqrt(np.diag(J @ P[i] @ J.T))
        got = [
            math.radians(sig.course_deg[i]),
            sig.speed_mps[i],
            math.radians(sig.elevation_deg[i]),
        ]
        np.testing.assert_allclose(got, want, rtol=1e-5)
    # Without the cov_* columns (a 0.2 file): the variances alone, flagged.
    diag_only = {c: v for c, v in col.items() if not c.startswith("cov_")}
    assert not tracks.track_sigmas(diag_only).full_covariance


def test_read_track_and_truth_round_trip_and_refuse_bad_files(tmp_path):
    m, est, info = _fake_run()
    path = tmp_path / "track.csv"
    tracks.write_track(path, m, est, info)
    got = tracks.read_track(path)
    assert list(got) == list(tracks.TRACK_COLUMNS)
    assert np.isnan(got["vx_mps"][:2]).all() and got["var_rz_m2"][2] == 6.0
    truth = tmp_path / "truth.csv"
    state = np.arange(18.0).reshape(3, 6)
    tracks.write_truth(truth, [0.0, 1.0, 2.5], state)
    t = tracks.read_truth(truth)
    np.testing.assert_array_equal(np.column_stack([t[c] for c in tracks.TRUTH_COLUMNS[1:]]), state)
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,vx_mps\n0,1\n")
    with pytest.raises(ValueError, match="missing column.*vy_mps"):
        tracks.read_truth(bad)
    bad.write_text(",".join(tracks.TRUTH_COLUMNS) + "\n1,1,1,1,1,1,1\n0,1,1,1,1,1,1\n")
    with pytest.raises(ValueError, match="row 2: time_s must be strictly increasing"):
        tracks.read_truth(bad)
    bad.write_text(",".join(tracks.TRUTH_COLUMNS) + "\n0,1,x,1,1,1,1\n")
    with pytest.raises(ValueError, match="row 1: 'x' is not a number"):
        tracks.read_truth(bad)
    with pytest.raises(ValueError, match="not a track file"):
        tracks.read_track(truth)
