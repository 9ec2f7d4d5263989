"""Tests of ``jaxtma tune`` (jaxtma.cli.tune): output files checked before the study starts, and
a tiny study end to end (slow)."""

import json
import os

import pytest

from jaxtma import cli, io


def test_cli_tune_refuses_bad_output_files_and_seeds(tmp_path, capsys):
    # These raised tracebacks (FileNotFoundError, OverflowError) before (issue 10, item 9);
    # every output is checked before the study starts.
    same = str(tmp_path / "t.json")
    assert cli.main(["tune", "--params-out", same, "--json", same]) == 2
    assert "give separate files" in capsys.readouterr().err
    out = tmp_path / "no_dir" / "t.json"
    assert cli.main(["tune", "--params-out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["tune", "--params-out", str(tmp_path / "t.json"), "--json", "x/"]) == 2
    assert "ends with '/'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(["tune", "--seed", str(2**64)])
    assert exc.value.code == 2
    assert os.listdir(tmp_path) == []


def test_cli_tune_refuses_bad_constraints_budget_and_family(tmp_path, capsys):
    out = str(tmp_path / "t.json")
    for argv, text in (
        (["--nees-outlier-ratio", "0"], "--nees-outlier-ratio"),
        (["--nees-peak-ratio", "two"], "--nees-peak-ratio"),
        (["--budget", "5 parsecs"], "budget"),
        (["--budget", "0.001m"], "smallest study"),
        (["--family", str(tmp_path / "none.toml")], "none.toml"),
        (["--generalise", "no_such_family"], "no_such_family"),
    ):
        assert cli.main(["tune", "--params-out", out, *argv]) == 2
        err = capsys.readouterr().err
        assert text in err and "Traceback" not in err
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
def test_cli_tune_end_to_end(tmp_path, capsys):
    out, js, preset = tmp_path / "tuned.json", tmp_path / "study.json", tmp_path / "p.json"
    rc = cli.main(
        ["tune", "--family", "two_leg", "--filter", "imm", "--study", "test", "--samples", "320",
         "--params-out", str(out), "--json", str(js), "--preset-out", str(preset), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    stdout = capsys.readouterr().out
    lines = stdout.splitlines()
    assert lines[0].startswith("jaxtma tune: family two_leg, filter imm")
    tables = lines[: lines.index("wrote:")]  # the paths written are the user's
    assert all(len(line) <= 100 for line in tables), max(tables, key=len)
    # One row per setting: 'preset' is the IMM row, named in the legend; no UKF baselines
    # beyond the defaults and the bound.
    rows = [ln[:13].strip() for ln in tables if ln[:1].isalpha() and len(ln.split()) >= 7]
    assert rows.count("imm") == 2 and rows.count("default") == 2  # both tables, once each
    assert "preset" not in rows and "no inflation" not in rows and "ukf" not in rows
    assert "row 'imm' is also 'preset'" in stdout
    for column in ("mean delay", "vs default", "str p90", "FA %", "compute", "ANEES str",
                   "out %", "peak p99"):  # fmt: skip
        assert any(ln.strip().startswith(column.split()[0]) for ln in lines if ln[:2] == "  ")
    # The winner's values in user units and the paths written, on stdout.
    filt, params = io.load_params(out)
    assert filt.kind == "imm"
    from jaxtma.params import to_user

    user = to_user(filt.schema, params)
    winner = stdout[stdout.index("winner:") :]
    assert f"  {'sigma_w_high':<26} {user['sigma_w_high']:.6g}  tuned" in winner.splitlines()
    assert f"  preset      {preset}" in lines and f"  winner      {out}" in lines
    f2, _ = io.load_params(preset)
    data = json.loads(preset.read_text())
    assert f2 == filt and "about" in data
    rec = data["tuned_on"]
    assert rec["family"] == "two_leg" and rec["seed"] == 0 and rec["study"] == "test"
    assert rec["family_spec"]["observer"]["legs"][1]["turn"] == -60.0
    assert "[[observer.legs]]" in rec["family_toml"] and rec["jaxtma_version"]
    assert rec["held_out"]["all"]["n"] == 4
    report = json.loads(js.read_text())
    assert {"default", "clairvoyant", "imm", "preset"} <= set(report["evaluation"])
    assert "no inflation" not in report["evaluation"]
    assert report["gap_closed"]["clairvoyant"] == pytest.approx(1.0)
    assert report["compute_trajectory_steps"]["preset"] == report["compute_trajectory_steps"]["imm"]
    assert cli.main(["tune", "--samples", "10"]) == 2


class _Stop(Exception):
    pass


def test_header_names_kinds_settings_family_dtype_and_devices(tmp_path, monkeypatch, capsys):
    """The header (issue 17 item 2) is printed on stderr before the study starts."""
    from jaxtma.experiments import tuning_study

    def stop(*a, **k):
        raise _Stop

    monkeypatch.setattr(tuning_study, "search_study", stop)
    with pytest.raises(_Stop):
        cli.main(["tune", "--family", "two_leg", "--filter", "imm", "--study", "test",
                  "--params-out", str(tmp_path / "t.json"), "--quiet"])  # fmt: skip
    captured = capsys.readouterr()
    header = captured.err.splitlines()[0]
    assert header.startswith("jaxtma tune ") and "filter imm (searched)" in header
    assert "settings the paper defaults, study test" in header and "family two_leg" in header
    assert "dtype float64" in header and "devices cpu x1" in header
    assert captured.out == "" and not (tmp_path / "t.json").exists()
