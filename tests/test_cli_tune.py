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


@pytest.mark.slow
def test_cli_tune_end_to_end(tmp_path):
    out, js, preset = tmp_path / "tuned.json", tmp_path / "study.json", tmp_path / "p.json"
    rc = cli.main(
        ["tune", "--filter", "imm", "--study", "test", "--samples", "320", "--params-out",
         str(out), "--json", str(js), "--preset-out", str(preset), "--quiet"]
    )  # fmt: skip
    assert rc == 0
    filt, params = io.load_params(out)
    assert filt.kind == "imm"
    f2, _ = io.load_params(preset)
    assert f2 == filt and "about" in json.loads(preset.read_text())
    report = json.loads(js.read_text())
    assert {"default", "clairvoyant", "imm", "preset"} <= set(report["evaluation"])
    assert report["gap_closed"]["clairvoyant"] == pytest.approx(1.0)
    assert cli.main(["tune", "--samples", "10"]) == 2
