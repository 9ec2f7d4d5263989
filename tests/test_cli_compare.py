"""``jaxtma compare``: tiny end-to-end run writes JSON; verdict and argument checks."""

import argparse
import json

import numpy as np
import pytest

from jaxtma import cli, cli_compare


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
    assert r["rmse_at"]["20"]["position_ratio"] > 0
    assert len(data["cases"]["matched"]["bound"]["position_m"]) == 30
    assert data["cases"]["matched"]["bound"]["defined"][0] is False
    assert "ukf-full" in data["matched_check"]
    assert (tmp_path / "figs" / "rmse_bound_scenario1.png").exists()
    assert (tmp_path / "figs" / "consistency_matched_ukf-full.png").exists()
    out = capsys.readouterr().out
    assert "scenario 1" in out and "Matched-truth check" in out


def test_bad_arguments_return_2(capsys):
    assert cli_compare.main(_args(runs=1)) == 2
    assert "--runs" in capsys.readouterr().err
    assert cli_compare.main(_args(filters="kalman")) == 2
    assert "unknown filter" in capsys.readouterr().err
    assert cli_compare.main(_args(cases="scenario9")) == 2


def test_scenario2_verdict_paired():
    conv = np.ones(4, bool)

    def res(samples, converged=conv):
        return dict(
            convergence_measure="sample",
            _values=np.asarray(samples, float),
            _conv=np.asarray(converged),
        )

    v = cli_compare._scenario2_verdict(
        {
            "a": res([340, 350, 360, 370]),
            "b": res([320, 330, 335, 345]),
            "c": res([400, 400, 400, 400], np.zeros(4, bool)),
        },
        300,
    )
    assert v["first"] == "b"
    assert v["median_delay"] == pytest.approx(32.5)
    assert v["others"]["a"]["paired_median_difference"] == pytest.approx(22.5)
    assert v["others"]["a"]["fraction_best_earlier"] == 1.0
    assert v["others"]["c"]["median_delay"] is None
    assert "b converges first" in v["text"]
