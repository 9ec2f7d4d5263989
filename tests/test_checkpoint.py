"""Checkpoint folders (jaxtma.checkpoint): manifest, atomic checksummed block files, resume scan.

The Monte Carlo engine's use of them is tested in test_montecarlo (resume, corrupt blocks) and
test_cli_mc (kills at random points)."""

import hashlib
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtma import checkpoint as ck

FIELDS = {"seed": [0, 3], "num_samples": 40, "params": {"fudge": [1.0, 10.0]}}


def test_manifest_is_written_with_the_hash_of_its_fields(tmp_path):
    c = ck.Checkpoint(tmp_path / "a" / "b", "mc", FIELDS)
    stored = json.loads((tmp_path / "a" / "b" / "manifest.json").read_text())
    expected = {"kind": "mc", "format": ck.FORMAT, **FIELDS}
    assert stored["fields"] == expected
    canonical = json.dumps(expected, sort_keys=True, separators=(",", ":")).encode()
    assert stored["hash"] == hashlib.sha256(canonical).hexdigest() == c.hash


def test_blocks_round_trip_and_names(tmp_path):
    c = ck.Checkpoint(tmp_path, "mc", FIELDS)
    a = {"x": np.arange(6.0).reshape(2, 3) / 7, "n": np.int32(5), "b": np.array([True, False])}
    c.save("block-0000000004", a)
    c.save("block-0000000000", a)
    assert c.names() == ["block-0000000000", "block-0000000004"]
    back = ck.Checkpoint(tmp_path, "mc", FIELDS, resume=True).load("block-0000000004")
    assert set(back) == set(a)
    for k in a:
        np.testing.assert_array_equal(back[k], a[k])
        assert back[k].dtype == np.asarray(a[k]).dtype
    assert c.load("block-0000000099") is None and c.corrupt == []
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary file left behind


@settings(max_examples=30, deadline=None)
@given(cut=st.integers(0, 400), flip=st.integers(0, 400))
def test_truncated_or_flipped_block_is_detected_and_deleted(tmp_path_factory, cut, flip):
    folder = tmp_path_factory.mktemp("c")
    c = ck.Checkpoint(folder, "mc", FIELDS)
    c.save("b", {"x": np.linspace(0, 1, 40)})
    raw = c.path("b").read_bytes()
    damaged = [raw[: min(cut, len(raw) - 1)], bytearray(raw)]
    damaged[1][flip % len(raw)] ^= 0x01
    for data in damaged:
        c.path("b").write_bytes(bytes(data))
        assert c.load("b") is None
        assert not c.path("b").exists()
    assert c.corrupt == ["b", "b"]


def test_a_block_of_another_manifest_is_not_used(tmp_path):
    a = ck.Checkpoint(tmp_path / "a", "mc", FIELDS)
    a.save("b", {"x": np.ones(3)})
    other = ck.Checkpoint(tmp_path / "b", "mc", {**FIELDS, "num_samples": 41})
    other.path("b").write_bytes(a.path("b").read_bytes())  # copied across folders
    assert other.load("b") is None and other.corrupt == ["b"]


def test_manifest_mismatch_names_every_field_that_differs(tmp_path):
    ck.Checkpoint(tmp_path, "mc", FIELDS)
    with pytest.raises(ck.ManifestMismatch) as err:
        ck.Checkpoint(tmp_path, "mc", {**FIELDS, "num_samples": 60, "seed": [0, 4]}, resume=True)
    msg = str(err.value)
    assert (
        "num_samples: checkpoint 40, now 60" in msg and "seed: checkpoint [0, 3], now [0, 4]" in msg
    )
    assert "params" not in msg
    with pytest.raises(ValueError, match="add --resume"):
        ck.Checkpoint(tmp_path, "mc", FIELDS, resume=False)
    ck.Checkpoint(tmp_path, "mc", FIELDS, resume=True)  # the same job: accepted
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="unreadable manifest.json"):
        ck.Checkpoint(tmp_path, "mc", FIELDS, resume=True)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        ck.Checkpoint(f, "mc", FIELDS)
