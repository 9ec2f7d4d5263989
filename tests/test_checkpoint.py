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


# Stage records (the tuning study's units): a structured value per block file.


def _same(a, b):
    """Equal in type and bits, recursively (NaN equals NaN; -0.0 is not 0.0)."""
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, float):
        assert np.float64(a).tobytes() == np.float64(b).tobytes(), (a, b)
    elif isinstance(a, np.ndarray | np.generic):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    else:
        assert a == b


def test_record_round_trips_jaxtma_values_exactly(tmp_path):
    import jax.numpy as jnp

    from jaxtma import stats
    from jaxtma.filters import IMM, UKF
    from jaxtma.tune import Axis

    params = UKF().make_params(fudge=3.0)
    value = {
        "filter": UKF(min_on=2, statistic="ewma"),
        "imm": IMM(),
        "metrics": stats.MemberMetrics(false_alarm_rate=0.1 / 3, anees_straight=None),
        "axes": [Axis("fudge", 1.0, 1e6, True)],
        "by_index": {0: 1.5, 7: (1, "a", None, True)},
        "floats": [float("inf"), -float("inf"), float("nan"), -0.0, 1e-310, 0.1 + 0.2],
        "scalar": np.float64(2.0) / 3,
        "ints": np.arange(5, dtype=np.int32),
        "empty": np.zeros((0, 3)),
    }
    c = ck.Checkpoint(tmp_path, "tune", FIELDS)
    c.save_record("stage", {**value, "params": params, "jax": jnp.linspace(0.0, 1.0, 7)})
    back = ck.Checkpoint(tmp_path, "tune", FIELDS, resume=True).load_record("stage")
    _same({k: back[k] for k in value}, value)
    # jax arrays come back as numpy arrays with the same dtype and bits.
    assert type(back["params"]) is type(params)
    for got, want in zip(back["params"], params, strict=True):
        _same(got, np.asarray(want))
    _same(back["jax"], np.asarray(jnp.linspace(0.0, 1.0, 7)))
    assert back["filter"] == value["filter"] and hash(back["filter"]) == hash(value["filter"])


_plain = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**62), 2**62) | st.floats() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.tuples(inner, inner)
        | st.dictionaries(st.text(max_size=3) | st.integers(0, 9), inner, max_size=3)
    ),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None)
@given(value=_plain)
def test_record_round_trips_any_plain_value(tmp_path_factory, value):
    c = ck.Checkpoint(tmp_path_factory.mktemp("r"), "tune", FIELDS)
    c.save_record("r", value)
    _same(c.load_record("r"), value)


def test_record_refuses_what_it_cannot_rebuild_before_writing(tmp_path):
    import collections

    c = ck.Checkpoint(tmp_path, "tune", FIELDS)
    Foreign = collections.namedtuple("Foreign", "a")
    for bad, text in (({1, 2}, "type set"), (Foreign(1), "not a module-level class of jaxtma"),
                      (np.array([None]), "object array")):  # fmt: skip
        with pytest.raises(TypeError, match=text):
            c.save_record("bad", {"x": bad})
    assert c.names() == []
    # A checksummed block naming a class outside jaxtma (never imported) is not used.
    forged = json.dumps({"$nt": "os:system", "v": ["true"]}).encode()
    c.save("forged", {"__record__": np.frombuffer(forged, np.uint8)})
    assert c.load_record("forged") is ck.MISSING
    assert c.corrupt == ["forged (ValueError)"] and c.names() == []


def test_stage_computes_once_and_recomputes_a_corrupt_record(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"mean": 1.0 / 3, "n": len(calls)}

    c = ck.Checkpoint(tmp_path, "tune", FIELDS)
    assert c.stage("s", compute) == {"mean": 1.0 / 3, "n": 1}
    again = ck.Checkpoint(tmp_path, "tune", FIELDS, resume=True)
    assert again.stage("s", compute) == {"mean": 1.0 / 3, "n": 1} and len(calls) == 1
    assert again.restored == ["s"]
    raw = bytearray(again.path("s").read_bytes())
    raw[-5] ^= 0xFF
    again.path("s").write_bytes(bytes(raw))
    third = ck.Checkpoint(tmp_path, "tune", FIELDS, resume=True)
    assert third.stage("s", compute) == {"mean": 1.0 / 3, "n": 2}  # computed again
    assert third.corrupt == ["s"] and third.restored == [] and len(calls) == 2
    assert ck.Checkpoint(tmp_path, "tune", FIELDS, resume=True).load_record("s")["n"] == 2


def test_manifest_fields_with_tuples_resume_without_a_false_mismatch(tmp_path):
    fields = {"margins": (0, 2), "size": {"points": 4}}
    ck.Checkpoint(tmp_path, "tune", fields)
    ck.Checkpoint(tmp_path, "tune", fields, resume=True)  # (0, 2) is stored as [0, 2]
    with pytest.raises(ck.ManifestMismatch, match=r"margins: checkpoint \[0, 2\], now \[0, 1\]"):
        ck.Checkpoint(tmp_path, "tune", {**fields, "margins": (0, 1)}, resume=True)
