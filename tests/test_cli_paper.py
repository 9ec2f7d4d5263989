"""Tests of ``jaxtma paper`` (jaxtma.cli.paper): tables, figures and JSON written, and bad seeds,
runs and output paths refused before running, with nothing written."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxtma import cli


def test_paper_command_writes_table_figures_and_json(tmp_path, capsys):
    out = tmp_path / "figs"
    path = tmp_path / "results.json"
    rc = cli.main(
        [
            "paper",
            "--runs",
            "5",
            "--samples",
            "330",
            "--out",
            str(out),
            "--json",
            str(path),
            "--seed",
            "1",
        ]
    )
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "Table 3" in printed and "Table 5" in printed and "MC median" in printed
    tables = printed[: printed.index("figures:")].splitlines()  # the paths after are the user's
    assert max(map(len, tables)) <= 100, max(tables, key=len)
    # The header (stderr, so that the tables stay as they were) says what ran.
    assert "jaxtma paper 0." in captured.err and "filter UKF(" in captured.err
    assert "settings defaults" in captured.err and "dtype float64" in captured.err
    assert "family the paper's scenarios 1 and 2" in captured.err and "devices " in captured.err
    pngs = sorted(os.listdir(out))
    assert len(pngs) == 8 and all(p.endswith(".png") for p in pngs)
    assert any(p.startswith("fig05_") for p in pngs) and any(p.startswith("fig12_") for p in pngs)
    data = json.loads(path.read_text())
    assert [s["id"] for s in data["scenarios"]] == [1, 2]
    assert data["scenarios"][1]["maneuvering"] is True
    assert data["config"]["runs"] == 5 and data["config"]["dtype"] == "float64"
    assert data["config"]["filter"]["fudge"] == 10.0
    for s in data["scenarios"]:
        for v in s["single_run"].values():
            assert v is None or (isinstance(v, int) and v >= 3)


def test_paper_command_rejects_bad_runs(capsys):
    assert cli.main(["paper", "--runs", "0"]) == 2
    assert "--runs" in capsys.readouterr().err


def test_paper_refuses_bad_seeds_and_output_paths_before_running(tmp_path, capsys):
    for seed in ("-1", str(2**32), "9" * 100):
        with pytest.raises(SystemExit) as exc:
            cli.main(["paper", "--seed", seed])
        assert exc.value.code == 2
        assert "--seed" in capsys.readouterr().err
    assert cli.main(["paper", "--no-figures", "--json", str(tmp_path / "nope" / "r.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert cli.main(["paper", "--out", str(tmp_path / "file")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert cli.main(["paper", "--json", str(tmp_path / "r.json") + "/"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_paper_json_into_the_new_out_folder_is_atomic_with_the_umask(tmp_path, capsys):
    # The README's first command: --json inside --out, which does not exist yet.
    out = tmp_path / "paper_out"
    path = out / "results.json"
    old = os.umask(0o027)
    try:
        rc = cli.main(
            [
                "paper",
                "--runs",
                "5",
                "--samples",
                "330",
                "--seed",
                "1",
                "--out",
                str(out),
                "--json",
                str(path),
            ]
        )  # fmt: skip (the same run as test_paper_command_writes_table_figures_and_json)
    finally:
        os.umask(old)
    assert rc == 0
    assert os.stat(path).st_mode & 0o777 == 0o640  # 0666 less the umask, as open() gives
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary left
    capsys.readouterr()


@pytest.mark.slow  # two subprocesses, each compiling the kernel's block: ~80 s on 2 cores
def test_paper_on_two_devices_equals_one_device(tmp_path):
    # The float64 Monte Carlo shards the UKF kernel's blocks over the devices (issue 17): the
    # JSON (every table number) is the same on 1 and 2 devices, and stdout has the same tables.
    # 10 runs: 5 per device (9 would run on one, montecarlo.auto_block avoiding the padding).
    outputs = {}
    for n in ("1", "2"):
        path = tmp_path / f"d{n}.json"
        proc = subprocess.run(
            [sys.executable, "-m", "jaxtma", "paper", "--runs", "10", "--samples", "330",
             "--seed", "4", "--no-figures", "--devices", n, "--json", str(path)],
            capture_output=True, text=True, timeout=600, cwd=Path(__file__).parent.parent,
            env={**os.environ, "JAXTMA_NO_CACHE": "1"},
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert f"devices cpu x{n}" in proc.stderr
        data = json.loads(path.read_text())
        data["config"].pop("wall_time_s")
        tables = [line for line in proc.stdout.splitlines() if not line.startswith("results:")]
        outputs[n] = (data, tables)
    assert outputs["1"] == outputs["2"]
    assert outputs["2"][0]["scenarios"][0]["monte_carlo"]["runs"] == 10
