"""Tests of jaxtma.io.files: output paths, the atomic writer, JSON values."""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma.detect import FilterConfig
from jaxtma.io import files

HEADER = "time_s,range_m,bearing_deg,elevation_deg,observer_x_m,observer_y_m,observer_z_m"
GOOD_ROWS = ["0,3000,45,45,0,0,10", "1,2990,45.5,45.2,5,0,10", "2,2980,46,45.4,10,0,10"]


def _write(tmp_path, lines, name="log.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_to_jsonable():
    out = files.to_jsonable(
        {
            "a": np.float32(1.5),
            "b": jnp.asarray([1.0, jnp.nan, jnp.inf]),
            "c": FilterConfig(),
            "d": (np.int32(2), np.bool_(True), None, float("nan")),
            "e": jnp.arange(4).reshape(2, 2),
            "f": jnp.float64,
            "g": np.array(True),
        }
    )
    assert out == {
        "a": 1.5,
        "b": [1.0, None, None],
        "c": {
            "detector": "full",
            "gate": "hard",
            "window": 5,
            "min_on": 0,
            "statistic": "window",
            "gate_source": "detector",
            "truth_margin": 0,
        },
        "d": [2, True, None, None],
        "e": [[0, 1], [2, 3]],
        "f": "float64",
        "g": True,
    }
    json.dumps(out, allow_nan=False)
    assert type(out["d"][0]) is int and type(out["a"]) is float
    with pytest.raises(TypeError):
        files.to_jsonable(object())


# --------------------------------------------------------------------------------------------
# Output paths and the atomic writer (issue 10, items 6-7)


def test_output_path_refusals(tmp_path):
    log = _write(tmp_path, [HEADER, *GOOD_ROWS])
    (tmp_path / "dir").mkdir()
    link = tmp_path / "link.csv"
    link.symlink_to(log)
    hard = tmp_path / "hard.csv"
    os.link(log, hard)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    cases = {
        str(tmp_path / "out.csv") + "/": "ends with '/'",
        str(tmp_path / "dir"): "is a folder",
        str(link): "is the input",
        str(hard): "is the input",
        str(log): "is the input",
        str(fifo): "not a regular file",
        "/dev/null": "not a regular file",
    }
    for path, what in cases.items():
        with pytest.raises(ValueError, match=what):
            files.check_output_path(path, inputs=[log])
        with pytest.raises(ValueError, match=what):
            files.atomic_write_text(path, "x", inputs=[log])
    assert log.read_text().startswith(HEADER)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        files.check_output_path(tmp_path / "nope" / "x.csv")
    assert sorted(os.listdir(tmp_path)) == ["dir", "fifo", "hard.csv", "link.csv", "log.csv"]


def test_atomic_writer_follows_symlinks_keeps_modes_and_respects_the_umask(tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old\n")
    os.chmod(target, 0o640)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    files.atomic_write_text(link, "new\n")
    assert link.is_symlink() and target.read_text() == "new\n"
    assert stat_mode(target) == 0o640  # an existing file keeps its mode
    old = os.umask(0o027)
    try:
        files.atomic_write_text(tmp_path / "fresh.json", "x")
        os.umask(0o002)
        files.atomic_write_text(tmp_path / "fresh2.json", "x")
    finally:
        os.umask(old)
    assert stat_mode(tmp_path / "fresh.json") == 0o640  # 0666 less the umask, not 0600
    assert stat_mode(tmp_path / "fresh2.json") == 0o664
    assert sorted(os.listdir(tmp_path)) == ["fresh.json", "fresh2.json", "link.json", "real.json"]


def stat_mode(path):
    return os.stat(path).st_mode & 0o777


def test_output_folders_and_files_in_a_folder_to_be_created(tmp_path):
    (tmp_path / "file").write_text("x")
    assert (
        files.check_output_folder(tmp_path / "new" / "deeper", "--out")
        == tmp_path / "new" / "deeper"
    )
    with pytest.raises(ValueError, match=r"^--out: empty path"):
        files.check_output_folder(" ", "--out")
    with pytest.raises(ValueError, match=r"^--out .*file: is a file, not a folder"):
        files.check_output_folder(tmp_path / "file", "--out")
    with pytest.raises(ValueError, match=r"file is a file, not a folder"):
        files.check_output_folder(tmp_path / "file" / "sub", "--out")
    new = tmp_path / "new"
    files.check_output_file(new / "r.json", "--json", created_folder=new)  # folder comes later
    with pytest.raises(FileNotFoundError, match="does not exist"):
        files.check_output_file(new / "r.json", "--json")
    with pytest.raises(ValueError, match=r"^--json .*ends with '/'"):
        files.check_output_file(str(new / "r") + "/", "--json", created_folder=new)
    log = tmp_path / "file"
    with pytest.raises(ValueError, match=r"^--json .*is the input"):
        files.check_output_file(log, "--json", inputs=[None, log])
    assert not new.exists()


def test_read_json_names_the_file(tmp_path):
    good = tmp_path / "a.json"
    good.write_text('{"x": [1, 2.5, null]}')
    assert files.read_json(good, "cannot read it") == {"x": [1, 2.5, None]}
    binary = tmp_path / "b.json"
    binary.write_bytes(b"\xff\xfe{}")
    with pytest.raises(ValueError, match=r"b.json: not a UTF-8 text file"):
        files.read_json(binary, "cannot read it")
    huge = tmp_path / "c.json"
    huge.write_text("1" * 5000)
    with pytest.raises(ValueError, match=r"c.json: cannot read it: "):
        files.read_json(huge, "cannot read it")


def test_the_package_reexports_the_public_names():
    from jaxtma import io

    for name in io.__all__:
        assert getattr(io, name) is not None, name
    for name in (
        "LogError",
        "load_params",
        "load_preset",
        "read_log",
        "save_params",
        "write_track",
    ):
        assert name in io.__all__
    assert io.check_output_path is files.check_output_path


# Issue 18: output-path errors name the flag and the folder.


def test_parent_that_is_a_file_names_the_flag_and_the_file(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("keep")
    for path in (f / "out.csv", f / "deeper" / "x.json"):
        with pytest.raises(NotADirectoryError) as err:
            files.check_output_path(path, flag="--json")
        msg = str(err.value)
        assert msg.startswith(f"--json {path}: folder {f} is a file") and "Errno" not in msg
        with pytest.raises(NotADirectoryError, match="--json"):
            files.atomic_write_text(path, "x", flag="--json")
    assert f.read_text() == "keep"


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_folder_that_refuses_new_files_names_the_users_path():
    # /proc takes no new files, yet os.access says yes to root: only creating one tells.
    with pytest.raises(PermissionError) as err:
        files.check_output_path("/proc/x.csv", flag="-o")
    assert str(err.value).startswith("-o /proc/x.csv: cannot create a file in folder /proc")
    with pytest.raises(PermissionError) as err:
        files.atomic_write_text("/proc/x.csv", "x", flag="-o")
    assert "-o /proc/x.csv" in str(err.value) and ".tmp" not in str(err.value)
    with pytest.raises(PermissionError, match="--out /proc/figs: cannot create a file"):
        files.check_output_folder("/proc/figs", "--out")


def test_creatability_probe_leaves_nothing_behind(tmp_path):
    files.check_output_path(tmp_path / "a.json", flag="--json")
    files.check_output_folder(tmp_path / "new" / "figs", "--out")
    assert list(tmp_path.iterdir()) == []
