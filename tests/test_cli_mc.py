"""Tests of ``jaxtma mc`` (jaxtma.cli.mc): the printed table and JSON against the library engine,
padding, and bad input refused before anything is traced or written."""

import json

import jax
import jax.numpy as jnp
import pytest

from jaxtma import cli, families, stats
from jaxtma import montecarlo as mc
from jaxtma.filters import UKF
from jaxtma.params import make_bank

T = 40
BLOCK = 4
SEED = 3


def test_cli_mc_tiny_run_writes_json(tmp_path, capsys):
    path = tmp_path / "mc.json"
    rc = cli.main(
        [
            "mc",
            "--family",
            "paper",
            "--runs",
            "5",
            "--samples",
            str(T),
            "--bank",
            "fudge=1,10",
            "--block-size",
            str(BLOCK),
            "--seed",
            str(SEED),
            "--json",
            str(path),
            "--no-progress",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "fudge=1" in out and "fudge=10" in out
    assert "padding 37.5 %" in out  # 5 runs in 2 blocks of 4
    data = json.loads(path.read_text())
    assert data["runs"] == 5 and len(data["results"]) == 2
    assert data["padding_fraction"] == pytest.approx(3 / 8)
    assert data["results"][1]["params"]["fudge"] == 10.0
    # The library engine on the same inputs (an independent call, the same compiled kernel).
    filt = UKF()
    result = mc.run(
        jax.random.PRNGKey(SEED),
        families.Paper(0.5, T, jnp.float64),
        filt,
        make_bank(filt, {"fudge": [1.0, 10.0]}),
        num_samples=T,
        num_runs=5,
        block_size=BLOCK,
        progress=False,
        devices=jax.local_devices()[:1],
    )
    expected = stats.summarise_bank(result)
    assert data["results"][0]["total"] == expected[0]["total"]
    # Bad input: a clear error before anything is traced.
    assert cli.main(["mc", "--runs", "0"]) == 2
    assert cli.main(["mc", "--bank", "fudge=0.5", "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert "--runs" in err and "fudge" in err


def test_cli_mc_refuses_bad_seeds_banks_and_json_paths(tmp_path, capsys):
    for seed in ("-1", str(2**32)):
        with pytest.raises(SystemExit) as exc:
            cli.main(["mc", "--seed", seed])
        assert exc.value.code == 2
        assert "--seed" in capsys.readouterr().err
    assert cli.main(["mc", "--json", str(tmp_path / "no_dir" / "m.json")]) == 2
    assert "does not exist" in capsys.readouterr().err  # no longer created silently
    big = tmp_path / "bank.json"
    big.write_text('[{"fudge": ' + "9" * 401 + "}]")
    assert cli.main(["mc", "--bank-file", str(big), "--runs", "2"]) == 2
    assert "fudge = 999" in capsys.readouterr().err  # no OverflowError traceback
    big.write_text('[{"fudge": ' + "9" * 5000 + "}]")
    assert cli.main(["mc", "--bank-file", str(big), "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert "cannot read the bank" in err and len(err) < 400
    assert cli.main(["mc", "--bank", "fudge=1,2;" + "x" * 10_000, "--runs", "2"]) == 2
    assert len(capsys.readouterr().err) < 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bank.json"]
