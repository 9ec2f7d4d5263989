"""``jaxtma compare``: tiny end-to-end run writes JSON; verdict and argument checks."""

import argparse
import json

from jaxtma import cli
from jaxtma.cli import compare as cli_compare


def _args(**kw):
    p = argparse.ArgumentParser()
    cli_compare.configure(p)
    argv = []
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def test_tiny_compare_writes_json(tmp_path, capsys):
    path = tmp_path / "compare.json"
    rc = cli.main(
        [
            "compare",
            "--runs",
            "3",
            "--samples",
            "30",
            "--filters",
            "ukf-full",
            "--cases",
            "scenario1,matched",
            "--at",
            "10,20,600",
            "--json",
            str(path),
            "--out",
            str(tmp_path / "figs"),
        ]
    )
    assert rc == 0
    data = json.loads(path.read_text())
    assert set(data["cases"]) == {"scenario1", "matched"}
    r = data["cases"]["scenario1"]["filters"]["ukf-full"]
    assert set(r["rmse_at"]) == {"10", "20"}  # 600 > samples is dropped
    assert 0.0 <= r["fraction_converged"] <= 1.0
    assert r["throughput_steps_per_s"] > 0 and r["nonfinite"] == 0
    # Consistency of the row (jaxtma.stats.MemberMetrics): scenario 1 has no manoeuvre.
    assert r["anees_straight"] > 0 and 0.0 <= r["nees_outlier_fraction"] <= 1.0
    assert r["nees_outlier_fraction_straight"] == r["nees_outlier_fraction"]
    assert r["anees_maneuvering"] is None and r["nees_peak_p99"] is None
    assert r["rmse_at"]["20"]["position_ratio"] > 0
    assert len(data["cases"]["matched"]["bound"]["position_m"]) == 30
    assert data["cases"]["matched"]["bound"]["defined"][0] is False
    assert "ukf-full" in data["matched_check"]
    assert "gap_closed" not in r  # no clairvoyant row: no gap measured
    assert not [k for k in r if k.startswith("_")]
    assert set(data["matched_check"]["ukf-full"]) >= {"from_sample", "anees_band", "passed"}
    assert (tmp_path / "figs" / "rmse_bound_scenario1.png").exists()
    assert (tmp_path / "figs" / "consistency_matched_ukf-full.png").exists()
    out = capsys.readouterr().out
    assert "scenario 1" in out and "Matched-truth check" in out


def test_verdict_text():
    from jaxtma.experiments.compare import PairedDelay, Verdict

    v = Verdict("b", 32.5, {"a": PairedDelay(55.0, 22.5, 1.0), "c": PairedDelay(None, None, None)},
                (), 300)  # fmt: skip
    assert cli_compare.verdict_text(v) == (
        "Scenario 2: b converges first after the manoeuvre, median total convergence delay 32 "
        "samples after the onset (sample 300); others: a 55 (paired median +22, b earlier in "
        "100 % of runs); c n.c. (paired median n/a, b earlier in n/a of runs)."
    )
    tied = cli_compare.verdict_text(v._replace(tied_with=("a",)))
    assert tied.startswith("Scenario 2: b ties with a on the median convergence")


def test_bad_arguments_return_2(capsys):
    assert cli_compare.main(_args(runs=1)) == 2
    assert "--runs" in capsys.readouterr().err
    assert cli_compare.main(_args(filters="kalman")) == 2
    assert "unknown filter" in capsys.readouterr().err
    assert cli_compare.main(_args(cases="scenario9")) == 2


def test_tuned_row_needs_its_settings(capsys):
    assert cli_compare.main(_args(filters="ukf-full,tuned")) == 2
    assert "--params FILE or --preset NAME" in capsys.readouterr().err
    assert cli_compare.main(_args(filters="imm,tuned", preset="nope")) == 2
    assert "preset" in capsys.readouterr().err


def test_seeds_and_output_paths_are_refused_before_running(tmp_path, capsys):
    # One rule for seeds everywhere: integers in [0, 2**32 - 1] (issue 10, item 10b).
    for seed in ("-1", str(2**32), "9" * 400, "1.5"):
        try:
            rc = cli.main(["compare", "--seed", seed])
        except SystemExit as exc:  # argparse refuses it: exit 2, usage and message
            rc = exc.code
        assert rc == 2
        assert "--seed" in capsys.readouterr().err
    assert cli.main(["compare", "--json", str(tmp_path / "no_dir" / "c.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert cli.main(["compare", "--out", str(tmp_path / "file")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert cli.main(["compare", "--at", "0,10"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


class _Stop(Exception):
    pass


def test_header_names_filters_settings_family_dtype_and_devices(monkeypatch, capsys):
    """The header (issue 17 item 2) is printed on stderr before the comparison runs."""
    import pytest

    from jaxtma.experiments import compare

    def stop(*a, **k):
        raise _Stop

    monkeypatch.setattr(compare, "run", stop)
    with pytest.raises(_Stop):
        cli.main(["compare", "--filters", "ekf,imm", "--family", "two_leg", "--preset",
                  "tuned-mixed", "--runs", "2", "--samples", "30"])  # fmt: skip
    captured = capsys.readouterr()
    header = captured.err.splitlines()[0]
    assert header.startswith("jaxtma compare ") and "filter ekf, imm | " in header
    assert "settings --preset tuned-mixed" in header and "family two_leg" in header
    assert "dtype float64" in header and "devices cpu x1" in header
    assert captured.out == ""
