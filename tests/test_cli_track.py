"""End-to-end tests of ``jaxtma track`` (in process, through ``jaxtma.cli.main``)."""

from __future__ import annotations

import csv
import json
import math
import os
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import cli, geometry, io, scenario
from jaxtma import params as params_lib
from jaxtma.cli import track as cli_track
from jaxtma.detect import FilterConfig
from jaxtma.filters import UKF, drivers, ukf
from jaxtma.scenario import Measurements

T = 600
# Independent of the CLI's own jitted function: the reference filter.
reference_filter = jax.jit(ukf.run_filter, static_argnums=2)


@pytest.fixture(scope="module")
def sim():
    """Scenario 2 (Table 4), 650 samples: the first 600 for even logs, all for dropped rows."""
    simulate = jax.jit(scenario.simulate, static_argnums=2)
    return simulate(jax.random.PRNGKey(11), scenario.scenario2(), T + 50)


def _head(tree, n):
    return jax.tree_util.tree_map(lambda a: a[:n], tree)


def _read_csv(path):
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = list(reader)
    table = np.array([[float(c) if c != "" else np.nan for c in r] for r in rows])
    return header, table


def _col(header, table, name):
    return table[:, header.index(name)]


def _track(tmp_path, log, *extra, out="out.csv"):
    out_path = tmp_path / out
    rc = cli.main(["track", str(log), "-o", str(out_path), *extra])
    return rc, out_path


def _check_against_reference(header, table, meas, params, config=None):
    est, info = reference_filter(params, meas, config or FilterConfig())
    x = np.asarray(est.x)
    init = np.asarray(info.initialised)
    cols = ["vx_mps", "vy_mps", "vz_mps", "rx_m", "ry_m", "rz_m"]
    got = np.column_stack([_col(header, table, c) for c in cols])
    assert np.all(np.isnan(got[~init])) and np.all(np.isfinite(got[init]))
    np.testing.assert_allclose(got[init], x[init], rtol=1e-7, atol=1e-6)
    var = np.column_stack([_col(header, table, c) for c in header if c.startswith("var_")])
    np.testing.assert_allclose(
        var[init], np.diagonal(np.asarray(est.P), 0, 1, 2)[init], rtol=1e-6, atol=1e-9
    )
    cross = np.column_stack([_col(header, table, c) for c in header if c.startswith("cov_")])
    P = np.asarray(est.P)
    want = np.stack([P[:, i, j] for i, j in ((0, 1), (0, 2), (1, 2), (3, 4), (3, 5), (4, 5))], -1)
    np.testing.assert_allclose(cross[init], want[init], rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(_col(header, table, "fused"), np.asarray(info.fused))
    # No statistic or gate before the first estimate (empty cells).
    gate = np.where(init, np.asarray(info.gate), np.nan)
    np.testing.assert_array_equal(_col(header, table, "maneuver"), gate)
    fused = np.asarray(info.fused)
    np.testing.assert_allclose(
        _col(header, table, "nis")[fused], np.asarray(info.nis)[fused], rtol=1e-6, atol=1e-9
    )
    assert np.all(np.isnan(_col(header, table, "nis")[~fused]))
    np.testing.assert_allclose(
        _col(header, table, "window_statistic"),
        np.where(init, np.asarray(info.statistic), np.nan),
        rtol=1e-6,
        atol=1e-9,
    )
    return est, info


def _final_course_error_deg(header, table, truth, index):
    est_course = _col(header, table, "course_deg")[-1]
    true_course = math.degrees(float(geometry.course(truth.state[index, :3])))
    return abs((est_course - true_course + 180.0) % 360.0 - 180.0)


def test_round_trip_scenario2(tmp_path, sim, capsys):
    truth, m_all = sim
    truth, m = _head(truth, T), _head(m_all, T)
    log = tmp_path / "log.csv"
    io.write_log(log, m)
    rc, out = _track(tmp_path, log)
    assert rc == 0
    printed = capsys.readouterr().out
    assert f"{T} rows" in printed and "course" in printed and "fused 598" in printed
    header, table = _read_csv(out)
    assert header == list(io.TRACK_COLUMNS)
    assert table.shape == (T, len(io.TRACK_COLUMNS))
    np.testing.assert_array_equal(_col(header, table, "time_s"), np.asarray(m.time))
    # The estimate equals the filter run on the simulator's own (radian) measurements.
    est, info = _check_against_reference(header, table, m, params_lib.make_params())
    # Derived columns from the estimate, by independent formulas.
    x = np.asarray(est.x)[2:]
    course = np.degrees(np.arctan2(x[:, 0], x[:, 1])) % 360.0
    np.testing.assert_allclose(_col(header, table, "course_deg")[2:], course, atol=1e-7)
    np.testing.assert_allclose(
        _col(header, table, "speed_mps")[2:], np.linalg.norm(x[:, :3], axis=1), rtol=1e-9
    )
    elev = np.degrees(np.arccos(x[:, 5] / np.linalg.norm(x[:, 3:], axis=1)))
    np.testing.assert_allclose(_col(header, table, "elevation_deg")[2:], elev, atol=1e-7)
    bearing = np.degrees(np.arctan2(x[:, 3], x[:, 4])) % 360.0
    np.testing.assert_allclose(_col(header, table, "bearing_deg")[2:], bearing, atol=1e-7)
    # The manoeuvre is detected and the course converges to 290 deg.
    gate = _col(header, table, "maneuver")
    assert gate[300:340].sum() > 0 and np.nansum(gate[:290]) <= 5  # row 1: empty (no estimate)
    assert _final_course_error_deg(header, table, truth, T - 1) < 3.0


def test_uneven_time_log(tmp_path, sim):
    truth, m_all = sim
    rng = np.random.default_rng(5)
    drop = rng.choice(np.arange(5, T + 45), size=50, replace=False)
    keep = np.setdiff1d(np.arange(T + 50), drop)
    m = jax.tree_util.tree_map(lambda a: a[keep], m_all)
    assert len(np.unique(np.diff(np.asarray(m.time)))) > 1
    log = tmp_path / "uneven.csv"
    io.write_log(log, m)
    rc, out = _track(tmp_path, log)
    assert rc == 0
    header, table = _read_csv(out)
    assert table.shape[0] == T
    np.testing.assert_array_equal(_col(header, table, "time_s"), np.asarray(m.time))
    _check_against_reference(header, table, m, params_lib.make_params())
    assert _final_course_error_deg(header, table, truth, keep[-1]) < 3.0


def test_empty_cells_are_predicted_through(tmp_path, sim):
    truth, m_all = sim
    m = _head(m_all, T)
    log = tmp_path / "gaps.csv"
    io.write_log(log, m)
    lines = log.read_text().splitlines()
    blank = {100: 1, 101: 1, 102: 1, 250: 2, 251: 3, 400: 1}  # data row index -> column
    for r, c in blank.items():
        cells = lines[r + 1].split(",")
        cells[c] = ""
        lines[r + 1] = ",".join(cells)
    log.write_text("\n".join(lines) + "\n")
    rc, out = _track(tmp_path, log)
    assert rc == 0
    header, table = _read_csv(out)
    fused = _col(header, table, "fused")
    rows = np.array(sorted(blank))
    assert np.all(fused[rows] == 0) and fused.sum() == T - 2 - len(blank)
    assert np.all(np.isfinite(table[rows, 1:12]))
    z = np.asarray(m.z).copy()
    for r, c in blank.items():
        z[r, c - 1] = np.nan
    _check_against_reference(header, table, m._replace(z=jnp.asarray(z)), params_lib.make_params())


def test_params_file_and_flags(tmp_path, sim, monkeypatch):
    _, m_all = sim
    m = _head(m_all, T)
    log = tmp_path / "log.csv"
    io.write_log(log, m)
    pfile = tmp_path / "p.json"
    io.save_params(pfile, UKF(), params_lib.make_params(fudge=20.0, sigma_w=0.06, threshold=28.0))
    rc, out = _track(
        tmp_path, log, "--params", str(pfile), "--fudge", "5", "--sigma-bearing-deg", "0.4"
    )
    assert rc == 0
    header, table = _read_csv(out)
    expected = params_lib.make_params(
        fudge=5.0, sigma_w=0.06, threshold=28.0, sigma_bearing_deg=0.4
    )
    _check_against_reference(header, table, m, expected)

    # Config flags reach the filter (spy, stopped before the filter runs: no compile).
    seen = {}

    class Stop(Exception):
        pass

    def spy(filt, params, chunks, chunk_length, validated=False):
        seen.update(params=params, config=filt, dtype=next(iter(chunks)).z.dtype)
        raise Stop
        yield  # a generator, as stream_filter

    monkeypatch.setattr(drivers, "stream_filter", spy)
    out2 = tmp_path / "never.csv"
    with pytest.raises(Stop):
        cli.main(
            [
                "track",
                str(log),
                "-o",
                str(out2),
                "--params",
                str(pfile),
                "--detector",
                "bearing",
                "--gate",
                "soft",
                "--min-on",
                "4",
                "--threshold",
                "12",
                "--sigma-w",
                "0.02",
                "--sigma-range-m",
                "8",
                "--sigma-elevation-deg",
                "0.5",
                "--gate-temperature",
                "0.5",
            ]
        )
    assert seen["config"] == UKF(detector="bearing", gate="soft", min_on=4)
    p = seen["params"]
    assert float(p.fudge) == 20.0 and float(p.threshold) == 12.0
    assert float(p.sigma_w) == 0.02 and float(p.sigma_range) == 8.0
    assert float(p.sigma_elevation) == pytest.approx(math.radians(0.5))
    assert float(p.gate_temperature) == 0.5
    assert not out2.exists()


def test_float32_with_epoch_times_and_large_coordinates(tmp_path, sim):
    truth, m_all = sim
    truth, m = _head(truth, T), _head(m_all, T)
    offset = np.array([4.5e5, 6.1e6, 0.0])
    m_big = Measurements(time=m.time + 1.7e9, z=m.z, observer_position=m.observer_position + offset)
    log = tmp_path / "epoch.csv"
    io.write_log(log, m_big)
    rc64, out64 = _track(tmp_path, log, out="out64.csv")
    rc32, out32 = _track(tmp_path, log, "--dtype", "float32", out="out32.csv")
    assert rc64 == 0 and rc32 == 0
    h, t64 = _read_csv(out64)
    _, t32 = _read_csv(out32)
    # Shifting the origin changes nothing in float64 (the filter sees differences only).
    _check_against_reference(h, t64, m, params_lib.make_params())
    np.testing.assert_array_equal(_col(h, t32, "time_s"), np.asarray(m_big.time))
    assert np.all(np.isfinite(t32[2:, 1:12]))
    assert _final_course_error_deg(h, t32, truth, T - 1) < 3.0
    for name, tol in (("course_deg", 0.5), ("speed_mps", 0.05), ("range_m", 2.0)):
        np.testing.assert_allclose(_col(h, t32, name)[-100:], _col(h, t64, name)[-100:], atol=tol)


def _good_log(tmp_path, sim):
    log = tmp_path / "small.csv"
    io.write_log(log, _head(sim[1], 8))
    return log


def _corrupt(log, data_row, column, value):
    lines = log.read_text().splitlines()
    cells = lines[data_row].split(",")
    cells[list(io.LOG_COLUMNS).index(column)] = value
    lines[data_row] = ",".join(cells)
    log.write_text("\n".join(lines) + "\n")


BAD = {
    "non-numeric": (4, "range_m", "12a", r"row 4 \(line 5\), column range_m"),
    "negative range": (2, "range_m", "-1", r"row 2 \(line 3\), column range_m"),
    "time not increasing": (6, "time_s", "0", r"row 6 \(line 7\), column time_s"),
    "bearing out of range": (3, "bearing_deg", "400", r"row 3 \(line 4\), column bearing_deg"),
    "elevation out of range": (5, "elevation_deg", "190", r"row 5 \(line 6\), column elevat"),
    "empty observer": (7, "observer_y_m", "", r"row 7 \(line 8\), column observer_y_m"),
}


@pytest.mark.parametrize("existing", [False, True])
@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_log_exit_2_and_output_untouched(tmp_path, sim, capsys, case, existing):
    row, column, value, pattern = BAD[case]
    log = _good_log(tmp_path, sim)
    _corrupt(log, row, column, value)
    out = tmp_path / "out.csv"
    if existing:
        out.write_text("keep me\n")
    rc, _ = _track(tmp_path, log)
    assert rc == 2
    err = capsys.readouterr().err
    assert "error" in err
    assert re.search(pattern, err), err
    if existing:
        assert out.read_text() == "keep me\n"
    else:
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["small.csv"] + (["out.csv"] if existing else [])
    )


def test_bad_structure_and_settings_exit_2(tmp_path, sim, capsys):
    log = _good_log(tmp_path, sim)
    out = tmp_path / "out.csv"
    # Missing column.
    lines = log.read_text().splitlines()
    cut = tmp_path / "cut.csv"
    cut.write_text("\n".join(",".join(line.split(",")[:-1]) for line in lines) + "\n")
    assert _track(tmp_path, cut)[0] == 2
    assert "missing column(s) observer_z_m" in capsys.readouterr().err
    # Fewer than three rows.
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:3]) + "\n")
    assert _track(tmp_path, short)[0] == 2
    assert "at least 3" in capsys.readouterr().err
    # Bad parameter file and flag values name the field.
    pfile = tmp_path / "p.json"
    pfile.write_text(json.dumps({"params": {"fudge": 0.5}}))
    assert _track(tmp_path, log, "--params", str(pfile))[0] == 2
    assert "params.fudge = 0.5 is out of range" in capsys.readouterr().err
    assert _track(tmp_path, log, "--sigma-w", "-1")[0] == 2
    assert "sigma_w = -1.0 is out of range" in capsys.readouterr().err
    assert _track(tmp_path, log, "--params", str(tmp_path / "none.json"))[0] == 2
    capsys.readouterr()
    # Output onto the input, or into a missing folder.
    before = log.read_text()
    assert cli.main(["track", str(log), "-o", str(log)]) == 2
    assert log.read_text() == before
    assert _track(tmp_path, log, out="no_dir/out.csv")[0] == 2
    assert not out.exists()
    capsys.readouterr()


def test_help_lists_flags(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["track", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for flag in (
        "--elevation-from-horizontal",
        "--params",
        "--fudge",
        "--threshold",
        "--sigma-w",
        "--sigma-range-m",
        "--sigma-bearing-deg",
        "--sigma-elevation-deg",
        "--detector",
        "--gate",
        "--min-on",
        "--dtype",
    ):
        assert flag in text


def test_chex_shapes_of_read_log(tmp_path, sim):
    m = io.read_log(_good_log(tmp_path, sim))
    chex.assert_shape([m.time, m.z, m.observer_position], [(8,), (8, 3), (8, 3)])


# --------------------------------------------------------------------------------------------
# Streaming, exit 3, output paths, float32 epoch logs, the vertical (issue 10)


def test_streamed_track_equals_one_shot_over_many_chunks(tmp_path, sim, monkeypatch):
    log = tmp_path / "log.csv"
    io.write_log(log, _head(sim[1], 300))
    rc, whole = _track(tmp_path, log, out="whole.csv")  # one chunk (CHUNK_ROWS = 4096)
    assert rc == 0
    monkeypatch.setattr(cli_track, "CHUNK_ROWS", 64)  # 4 full chunks and a padded fifth
    rc, parts = _track(tmp_path, log, out="parts.csv")
    assert rc == 0
    assert parts.read_bytes() == whole.read_bytes()
    header, table = _read_csv(parts)
    _check_against_reference(header, table, _head(sim[1], 300), params_lib.make_params())


@pytest.mark.parametrize("where", ["bad cell", "too few complete rows"])
def test_a_bad_row_in_the_last_chunk_leaves_no_output(tmp_path, sim, monkeypatch, capsys, where):
    monkeypatch.setattr(cli_track, "CHUNK_ROWS", 16)
    log = tmp_path / "log.csv"
    io.write_log(log, _head(sim[1], 100))
    if where == "bad cell":
        _corrupt(log, 97, "bearing_deg", "999")
        pattern = r"row 97 \(line 98\), column bearing_deg"
    else:
        lines = log.read_text().splitlines()
        for i in range(2, len(lines)):  # one complete row left
            cells = lines[i].split(",")
            cells[1] = ""
            lines[i] = ",".join(cells)
        log.write_text("\n".join(lines) + "\n")
        pattern = r"1 complete row\(s\)"
    out = tmp_path / "out.csv"
    out.write_text("keep me\n")
    assert _track(tmp_path, log)[0] == 2
    assert re.search(pattern, capsys.readouterr().err)
    assert out.read_text() == "keep me\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "out.csv"]


def test_a_nonfinite_track_exits_3_names_the_row_and_writes_nothing(
    tmp_path, sim, monkeypatch, capsys
):
    # Whatever the cause (the log limits are there to prevent it), a NaN estimate is never
    # written as blank cells that look like "not measured" rows.
    monkeypatch.setattr(cli_track, "CHUNK_ROWS", 32)
    real = drivers.stream_filter

    def poisoned(*args, **kwargs):
        for i, (est, info) in enumerate(real(*args, **kwargs)):
            if i == 2:
                x = np.array(est.x)
                x[5, 4] = np.nan  # row 2 * 32 + 6 = 70 (line 71)
                est = est._replace(x=x)
            yield est, info

    monkeypatch.setattr(drivers, "stream_filter", poisoned)
    log = tmp_path / "log.csv"
    io.write_log(log, _head(sim[1], 120))
    out = tmp_path / "out.csv"
    out.write_text("keep me\n")
    assert _track(tmp_path, log)[0] == 3
    err = capsys.readouterr().err
    assert "row 70 (line 71): the filter's estimate is not finite" in err
    assert out.read_text() == "keep me\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "out.csv"]
    # A bad row later in the log is still bad input (exit 2), not 3.
    _corrupt(log, 110, "range_m", "x")
    assert _track(tmp_path, log)[0] == 2
    assert "row 110 (line 111), column range_m" in capsys.readouterr().err


def test_output_paths_symlinks_fifos_and_trailing_slash(tmp_path, sim, capsys):
    log = _good_log(tmp_path, sim)
    before = log.read_bytes()
    to_input = tmp_path / "to_input.csv"
    to_input.symlink_to(log)
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    for bad, why in (
        (to_input, "is the input"),
        (fifo, "not a regular file"),
        (str(tmp_path / "track.csv") + "/", "ends with '/'"),
        (tmp_path, "is a folder"),
    ):
        assert cli.main(["track", str(log), "-o", str(bad)]) == 2
        assert why in capsys.readouterr().err
    assert log.read_bytes() == before and to_input.is_symlink()
    # A link to another regular file: its target is replaced (atomically), the link kept,
    # the target's mode too.
    target = tmp_path / "real.csv"
    target.write_text("old\n")
    os.chmod(target, 0o604)
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    assert cli.main(["track", str(log), "-o", str(link)]) == 0
    assert link.is_symlink() and target.read_text().startswith("time_s,")
    assert os.stat(target).st_mode & 0o777 == 0o604
    capsys.readouterr()


def test_help_says_an_existing_output_is_replaced(capsys):
    with pytest.raises(SystemExit):
        cli.main(["track", "--help"])
    assert "existing file is replaced" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("convention", ["vertical", "horizontal"])
def test_target_straight_below_at_the_start(tmp_path, convention):
    # Elevation 0 (or 90 from the horizontal) in the first rows made every later row NaN.
    T = 60
    t = np.arange(T, dtype=float)
    obs = np.column_stack([5.0 * t, np.zeros(T), np.zeros(T)])
    rel = np.column_stack([np.zeros(T), 2.0 * np.maximum(t - 1, 0), np.full(T, 400.0)])
    rng = np.random.default_rng(0)
    R = np.linalg.norm(rel, axis=1) + 10 * rng.standard_normal(T)
    B = np.where(t < 2, 0.0, 0.33 * rng.standard_normal(T)) % 360.0
    E = np.degrees(np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2]))
    E = np.where(t < 2, 0.0, np.clip(E + 0.33 * rng.standard_normal(T), 0, 180))
    flag = []
    if convention == "horizontal":
        E, flag = 90.0 - E, ["--elevation-from-horizontal"]
    lines = [",".join(io.LOG_COLUMNS)] + [
        f"{t[i]},{R[i]},{B[i]},{E[i]},{obs[i, 0]},{obs[i, 1]},{obs[i, 2]}" for i in range(T)
    ]
    log = tmp_path / "below.csv"
    log.write_text("\n".join(lines) + "\n")
    rc, out = _track(tmp_path, log, *flag)
    assert rc == 0
    header, table = _read_csv(out)
    assert np.all(np.isfinite(table[1:, 1:12])) and np.all(np.isfinite(table[1:, -6:]))


_FLOAT32_SCRIPT = """
import sys
from jaxtma import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_float32_epoch_log_matches_float64_in_a_fresh_process(tmp_path, sim):
    # In a fresh process x64 is off: the log used to be cast to float32 before the origin
    # shift, so every step became 0 and 298 of 300 rows NaN (issue 10, item 4).
    import subprocess
    import sys

    truth, m_all = sim
    m = _head(m_all, 300)
    offset = np.array([1e7, -1e7, 0.0])
    log = tmp_path / "epoch.csv"
    io.write_log(log, Measurements(m.time + 1.7e9, m.z, m.observer_position + offset))
    outs = {"float32": tmp_path / "float32.csv"}
    proc = subprocess.run(
        [sys.executable, "-c", _FLOAT32_SCRIPT, "track", str(log), "-o", str(outs["float32"]),
         "--dtype", "float32"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "final (t = 1700000299.0 s)" in proc.stdout  # not 1.7e+09
    rc, outs["float64"] = _track(tmp_path, log, out="float64.csv")  # in process: x64 on
    assert rc == 0
    h, t32 = _read_csv(outs["float32"])
    _, t64 = _read_csv(outs["float64"])
    np.testing.assert_array_equal(_col(h, t32, "time_s"), np.asarray(m.time) + 1.7e9)
    assert np.all(np.isfinite(t32[1:, 1:12]))
    pos = ["rx_m", "ry_m", "rz_m"]
    vel = ["vx_mps", "vy_mps", "vz_mps"]
    dpos = np.max(np.abs(np.column_stack([_col(h, t32, c) - _col(h, t64, c) for c in pos]))[1:])
    dvel = np.max(np.abs(np.column_stack([_col(h, t32, c) - _col(h, t64, c) for c in vel]))[1:])
    assert dpos < 0.01 and dvel < 1e-3, (dpos, dvel)


def test_detector_flag_and_the_files_threshold(tmp_path, sim, monkeypatch, capsys):
    # The threshold follows the detector that runs (issue 10, item 12): a file's explicit
    # threshold set for another detector is refused, a derived one is re-derived.
    log = _good_log(tmp_path, sim)
    explicit = tmp_path / "explicit.json"
    io.save_params(explicit, UKF(), UKF().default_params())  # threshold 30.578 written out
    assert _track(tmp_path, log, "--params", str(explicit), "--detector", "bearing")[0] == 2
    assert "give --threshold too" in capsys.readouterr().err
    derived = tmp_path / "derived.json"
    derived.write_text(json.dumps({"filter": "ukf", "params": {"fudge": 5.0}}))
    seen = {}

    class Stop(Exception):
        pass

    def spy(filt, params, chunks, chunk_length, validated=False):
        seen.update(filt=filt, threshold=float(params.threshold))
        raise Stop
        yield

    monkeypatch.setattr(drivers, "stream_filter", spy)
    with pytest.raises(Stop):
        cli.main(["track", str(log), "-o", str(tmp_path / "o.csv"), "--params", str(derived),
                  "--detector", "bearing"])  # fmt: skip
    assert seen["filt"] == UKF(detector="bearing")
    assert seen["threshold"] == pytest.approx(15.086, abs=1e-3)
