"""``jaxtma families``: the list, ``show`` round trips, ``--family FILE`` errors exit 2."""

import pytest

from jaxtma import families
from jaxtma.cli import main


def test_list_names_every_family_on_one_line_each(capsys):
    assert main(["families"]) == 0
    out = capsys.readouterr().out.splitlines()
    listed = [line.split()[0] for line in out if line and not line.startswith("'")]
    assert listed == list(families.names())
    assert "mixed" in listed and "two_leg" in listed
    assert all(len(line) <= 100 for line in out)


@pytest.mark.parametrize("name", ["paper", "mixed", "scenario2", "two_leg", "zigzag"])
def test_show_prints_a_file_that_loads_back_equal(name, capsys, tmp_path):
    assert main(["families", "show", name]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "copy.toml"
    path.write_text(text)
    assert families.load(path) == families.shipped(name)


def test_show_refuses_unknown_and_python_families(capsys):
    assert main(["families", "show", "nope"]) == 2
    err = capsys.readouterr().err
    assert "allowed broad, mixed, paper" in err and "Traceback" not in err
    assert main(["families", "show", "broad"]) == 2
    assert "Python family" in capsys.readouterr().err


def test_mc_family_file_errors_exit_2_naming_the_key(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[target]\nspeed = -3.0\n")
    assert main(["mc", "--family", str(bad), "--runs", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "target.speed = -3.0 is out of range" in err and "Traceback" not in err
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[target]\nsped = 3.0\n")
    assert main(["mc", "--family", str(unknown), "--runs", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'target.sped'" in err and "allowed range, bearing" in err
    assert main(["mc", "--family", "nope", "--runs", "2", "--no-progress"]) == 2
    assert "or the path of a family file" in capsys.readouterr().err


def test_mc_runs_a_family_file(capsys, tmp_path):
    path = tmp_path / "mine.toml"
    text = families.to_toml(families.shipped("two_leg")._replace(samples=40))
    path.write_text(text)
    assert main(["mc", "--family", str(path), "--runs", "4", "--no-progress",
                 "--dtype", "float32"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert f"family {path}, 4 runs x 40 samples" in out
