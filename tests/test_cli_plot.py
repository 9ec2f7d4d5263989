"""End-to-end tests of ``jaxtma plot`` and ``jaxtma track --plot`` (in process)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxtma import cli, io, scenario

T = 120


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """A scenario 1 log with a dropout (rows 40-49) and scattered empty cells, and its truth."""
    jax.config.update("jax_enable_x64", True)
    d = tmp_path_factory.mktemp("plot")
    truth, m = scenario.simulate(jax.random.PRNGKey(3), scenario.scenario1(), T)
    z = np.array(m.z)
    z[40:50] = np.nan
    z[[70, 90], [0, 2]] = np.nan
    io.write_log(d / "log.csv", m._replace(z=z))
    io.write_truth(d / "truth.csv", truth.time, truth.state)
    return d


def test_track_with_plot_then_plot_with_truth(example, capsys):
    d = example
    rc = cli.main(["track", str(d / "log.csv"), "-o", str(d / "t.csv"), "--plot", str(d / "a.png")])
    assert rc == 0
    err = capsys.readouterr().err
    # The header says what ran: command, version, filter, settings, family, dtype, devices.
    assert "jaxtma track 0." in err and "filter UKF(" in err and "settings defaults" in err
    assert "dtype float64" in err and "devices cpu" in err
    assert (d / "a.png").read_bytes()[:4] == b"\x89PNG"
    rc = cli.main(
        ["plot", str(d / "t.csv"), "--truth", str(d / "truth.csv"), "-o", str(d / "b.png")]
    )
    assert rc == 0 and (d / "b.png").stat().st_size > 10_000


def test_plot_bad_input_exits_2_and_writes_nothing(example, capsys):
    d = example
    out = d / "never.png"
    assert cli.main(["plot", str(d / "truth.csv"), "-o", str(out)]) == 2
    assert "not a track file" in capsys.readouterr().err and not out.exists()
    rc = cli.main(["track", str(d / "log.csv"), "-o", str(d / "t2.csv")])
    assert rc == 0
    assert cli.main(["plot", str(d / "t2.csv"), "--truth", str(d / "log.csv"), "-o", str(out)]) == 2
    assert "missing column" in capsys.readouterr().err and not out.exists()
    assert cli.main(["plot", str(d / "t2.csv"), "-o", str(d / "t2.csv")]) == 2  # the input
    assert cli.main(["plot", str(d / "t2.csv"), "--threshold", "-1", "-o", str(out)]) == 2
    assert not out.exists()


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith("jaxtma ")
