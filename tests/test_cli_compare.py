"""``jaxtma compare``: tiny end-to-end run writes JSON and CSV, its tables fit 100 columns, one
"% outside" everywhere; verdict and argument checks."""

import argparse
import csv
import json

import numpy as np
import pytest
from scipy import stats

from jaxtma import cli
from jaxtma.cli import compare as cli_compare


def _args(**kw):
    p = argparse.ArgumentParser()
    cli_compare.configure(p)
    argv = []
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def _table(out, title):
    """``{filter: {column: cell}}`` of the case table whose title starts with ``title``."""
    lines = out.splitlines()
    i = next(j for j, line in enumerate(lines) if line.startswith(title))
    head = lines[i + 1].replace("NIS out%", "NIS-out%").split()
    assert head[:4] == ["filter", "conv", "med", "[p10,p90]"], head
    head = ["filter", "conv med [p10,p90]"] + head[4:]
    rows = {}
    for line in lines[i + 2 :]:
        if not line.strip():
            break
        cells = line.split()
        # The convergence cell "m [a,b]" is two words.
        cells = [cells[0], " ".join(cells[1:3])] + cells[3:]
        rows[cells[0]] = dict(zip(head, cells, strict=True))
    return rows


def test_tiny_compare_writes_json_csv_and_narrow_tables(tmp_path, capsys, monkeypatch):
    from jaxtma import plots

    titles = {}
    captured = {}
    consistency_figure, format_text = plots.consistency_figure, cli_compare.format_text

    def spy_figure(result, title="", path=None):
        fig = consistency_figure(result, title, path)
        titles[title] = fig.axes[0].get_title()
        return fig

    def spy_text(comparison, **kw):
        captured["comparison"] = comparison
        return format_text(comparison, **kw)

    monkeypatch.setattr(plots, "consistency_figure", spy_figure)
    monkeypatch.setattr(cli_compare, "format_text", spy_text)
    path, csv_path = tmp_path / "compare.json", tmp_path / "compare.csv"
    rc = cli.main(
        [
            "compare",
            "--runs",
            "3",
            "--samples",
            "60",
            "--filters",
            "ukf-full,clairvoyant",
            "--cases",
            "scenario1,matched",
            "--at",
            "10,20,600",
            "--json",
            str(path),
            "--csv",
            str(csv_path),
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
    assert len(data["cases"]["matched"]["bound"]["position_m"]) == 60
    assert data["cases"]["matched"]["bound"]["defined"][0] is False
    assert set(data["matched_check"]) == {"ukf-full", "clairvoyant"}
    assert "gap_closed" in r  # the reference and the bound rows ran
    assert not [k for k in r if k.startswith("_")]
    assert set(data["matched_check"]["ukf-full"]) >= {"from_sample", "anees_band", "passed"}
    assert (tmp_path / "figs" / "rmse_bound_scenario1.png").exists()
    assert (tmp_path / "figs" / "consistency_matched_ukf-full.png").exists()
    out = capsys.readouterr().out
    assert "scenario 1" in out and "Matched-truth check" in out

    # The default output fits 100 columns; RMSE at one sample (the last tabled: 20).
    assert max(len(line) for line in out.splitlines()) <= 100
    table = _table(out, "scenario 1:")
    assert set(table) == {"ukf-full", "clairvoyant"}
    cols = list(table["ukf-full"])
    assert cols == ["filter", "conv med [p10,p90]", "conv%", "pos@20", "vel@20", "ANEES", "out%",
                    "steps/s", "gap"]  # fmt: skip
    # Every column has a legend line under the tables.
    legend = out[out.index("Legend") :]
    for col in ("filter", "conv med [p10,p90]", "conv%", "pos@K", "vel@K", "ANEES", "out%",
                "steps/s", "gap"):  # fmt: skip
        assert f"\n  {col} " in legend, col
    assert "from 50 on" in legend and "chi2 95 % band" in legend

    # One "% outside": the table's, the figure's, the JSON's and the matched check's agree.
    matched = _table(out, "matched truth")
    for name in ("ukf-full", "clairvoyant"):
        js = data["cases"]["matched"]["filters"][name]
        assert js["outside_from_sample"] == 50
        frac = js["anees_fraction_outside"]
        assert data["matched_check"][name]["anees_fraction_outside"] == frac
        assert matched[name]["out%"] == f"{100 * frac:.1f}"
        title = titles[f"{data['cases']['matched']['label']}: {name}"]
        assert title.startswith(f"ANEES: {100 * frac:.1f} % outside"), title
        assert "from 50 on" in title
    # ... and the number is the share of samples 50..60 outside the band (independent count).
    comp = captured["comparison"]
    cons = comp.cases["matched"].rows["ukf-full"].consistency
    band = (
        stats.chi2.ppf([0.025, 0.975], 6 * cons.nees_count[49:, None]) / cons.nees_count[49:, None]
    )
    ref = np.mean((cons.anees[49:] < band[:, 0]) | (cons.anees[49:] > band[:, 1]))
    # 1e-12: the same count, the quantiles from scipy here and from jaxtma.detect there.
    assert data["cases"]["matched"]["filters"]["ukf-full"]["anees_fraction_outside"] == (
        pytest.approx(ref, rel=1e-12)
    )

    # --wide: every tabled sample and the NIS columns.
    wide = cli_compare.format_text(comp, wide=True)
    wcols = list(_table(wide, "scenario 1:")["ukf-full"])
    assert {"pos@10", "vel@10", "pos@20", "vel@20", "ANIS", "NIS-out%", "s"} <= set(wcols)
    assert "pos@10" not in cols
    wlegend = wide[wide.index("Legend") :]
    for col in ("ANIS", "s"):
        assert f"\n  {col} " in wlegend, col

    # --csv: a header and one row per case and filter, the JSON's figures.
    with open(csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(row["case"], row["filter"]) for row in rows] == [
        (c, f) for c in ("scenario1", "matched") for f in ("ukf-full", "clairvoyant")
    ]
    for row in rows:
        js = data["cases"][row["case"]]["filters"][row["filter"]]
        # 1e-9: the CSV prints 10 significant digits.
        assert float(row["anees_fraction_outside"]) == pytest.approx(
            js["anees_fraction_outside"], rel=1e-9, abs=1e-12
        )
        assert float(row["position_m_at_10"]) == pytest.approx(
            js["rmse_at"]["10"]["position_m"], rel=1e-9
        )
        assert row["kind"] == "ukf" and row["outside_from_sample"] == "50"
    assert "position_m_at_600" not in rows[0]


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
    # --csv is checked before the run like every output flag; nothing is written.
    assert cli.main(["compare", "--csv", str(tmp_path / "no_dir" / "c.csv")]) == 2
    assert "--csv" in capsys.readouterr().err
    assert cli.main(["compare", "--csv", str(tmp_path)]) == 2
    assert "--csv" in capsys.readouterr().err
    same = str(tmp_path / "c.json")
    assert cli.main(["compare", "--csv", same, "--json", same]) == 2
    assert "the same file as --json" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_verdict_lines_fit_100_columns():
    from jaxtma.experiments.compare import PairedDelay, Verdict

    others = {f"ukf-bearing{i}": PairedDelay(None, None, None) for i in range(6)}
    v = Verdict("clairvoyant", None, others, tuple(others), 300)
    lines = cli_compare.verdict_lines(v)
    assert max(len(line) for line in lines) <= 100
    assert [line[:19] for line in lines if line.startswith("  ")] == [
        f"  ukf-bearing{i} n.c." for i in range(6)
    ]  # one line per other row
    # The same words as the JSON's one-line sentence.
    assert " ".join(" ".join(lines).split()) == cli_compare.verdict_text(v)


def test_wide_and_csv_flags_parse():
    assert _args().wide is False and _args().csv is None
    args = _args(csv="out.csv")
    assert args.csv == "out.csv"
    p = argparse.ArgumentParser()
    cli_compare.configure(p)
    assert p.parse_args(["--wide"]).wide is True


def test_num_fits_its_width():
    assert cli_compare._num(12.345, 2, 6) == "12.35"
    assert cli_compare._num(12345.6, 1, 6) == "12346"
    assert cli_compare._num(1.5e9, 0, 6) == "2e9"
    assert cli_compare._num(None, 1, 4) == "n.c."
    assert cli_compare._num(float("nan"), 1, 4) == "nan"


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
