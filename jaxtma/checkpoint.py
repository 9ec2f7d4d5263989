"""Checkpoints of long jobs: a manifest, atomic block files with checksums, and a resume scan.

A checkpoint is a folder::

    DIR/manifest.json          what the job is: {"kind", "fields": {...}, "hash"}
    DIR/<name>.blk             one finished unit of work each (a block of trajectories, a stage)

The **manifest** names everything the results depend on (for the Monte Carlo engine: filter,
params, family, seed, sizes, block layout, device count, dtype, version) as plain JSON values,
and the SHA-256 of their canonical JSON. Opening a checkpoint for a job whose fields differ
from the stored ones is refused with a :class:`ManifestMismatch` naming every field that
differs (``block_size: checkpoint 512, now 256``): results of another job are never mixed in.

A **block file** holds a dict of numpy arrays (``np.savez``) behind a header line with the
SHA-256 of the payload and its length. It is written to a temporary file in the same folder,
fsynced and renamed over its name (:func:`os.replace`), so a kill at any point leaves either
no file or a complete one; a file that is truncated or corrupt all the same (a full disk, a
copy gone wrong) fails its checksum, is deleted and reported as missing (:meth:`load` returns
``None``), so its work is recomputed and never used.

Nothing here knows about the Monte Carlo engine. A **stage record** (:meth:`Checkpoint.stage`,
:meth:`Checkpoint.save_record`, :meth:`Checkpoint.load_record`) keeps a whole structured result
in one block file, as the tuning study does per stage: nested ``NamedTuple`` values of jaxtma
(filters, params, metrics), dicts, lists, tuples, numbers, strings, ``None`` and arrays. The
structure is stored as JSON (floats by their 8 bytes, so exactly, NaNs included) beside
the arrays, with the same checksum and atomic write as any block; nothing is pickled, and only
``NamedTuple`` classes of ``jaxtma`` modules are rebuilt. Arrays come back as numpy arrays
(a jax array as a numpy array of the same dtype and bits), numpy scalars as numpy scalars.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FORMAT", "MISSING", "ManifestMismatch", "Checkpoint", "manifest_hash"]

#: Version of the checkpoint layout (part of every manifest).
FORMAT = 1
_MAGIC = b"JAXTMA-BLOCK"


#: What :meth:`Checkpoint.load_record` returns for a record that is missing or corrupt.
MISSING: Any = type("Missing", (), {"__repr__": lambda self: "MISSING"})()
_RECORD = "__record__"


class ManifestMismatch(ValueError):
    """The checkpoint folder holds another job (the message names the fields that differ)."""


def _canonical(fields: dict) -> bytes:
    return json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def manifest_hash(fields: dict) -> str:
    """SHA-256 (hex) of the canonical JSON of ``fields``.

    Args:
        fields: the JSON-ready manifest (:func:`jaxtma.montecarlo.manifest_fields`).

    Returns:
        64 hex digits.
    """
    return hashlib.sha256(_canonical(fields)).hexdigest()


def _short(value, limit: int = 80) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _differences(stored: dict, now: dict, prefix: str = "") -> list[str]:
    """``key: checkpoint A, now B`` per field that differs (in a dict: ``field: key: ...``)."""
    out = []
    for k in sorted(set(stored) | set(now)):
        a, b = stored.get(k), now.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}: ")
        else:
            out.append(f"{prefix}{k}: checkpoint {_short(a)}, now {_short(b)}")
    return out


def _encode(value, arrays: list):
    """JSON-able form of ``value``; arrays are appended to ``arrays`` and stored by index."""
    if isinstance(value, np.generic):  # before float: np.float64 is a float
        arrays.append(np.asarray(value))
        return {"$s": len(arrays) - 1}
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        # The 8 bytes: exact for every value (a NaN's sign and payload too), no JSON NaN token.
        return {"$f": struct.pack("<d", value).hex()}
    if isinstance(value, tuple) and hasattr(type(value), "_fields"):
        cls = type(value)
        if not cls.__module__.startswith("jaxtma") or "<locals>" in cls.__qualname__:
            raise TypeError(
                f"cannot record {cls.__module__}.{cls.__qualname__}: not a module-level class "
                "of jaxtma"
            )
        return {"$nt": f"{cls.__module__}:{cls.__qualname__}",
                "v": [_encode(v, arrays) for v in value]}  # fmt: skip
    if isinstance(value, tuple):
        return {"$t": [_encode(v, arrays) for v in value]}
    if isinstance(value, list):
        return [_encode(v, arrays) for v in value]
    if isinstance(value, dict):
        return {"$d": [[_encode(k, arrays), _encode(v, arrays)] for k, v in value.items()]}
    if hasattr(value, "__array__") and hasattr(value, "dtype"):  # numpy or jax arrays
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError("cannot record an object array")
        arrays.append(arr)
        return {"$a": len(arrays) - 1}
    raise TypeError(f"cannot record a value of type {type(value).__name__}")


def _class(path: str):
    module, _, qualname = path.partition(":")
    if not module.startswith("jaxtma"):
        raise ValueError(f"record names a class outside jaxtma: {path}")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, tuple) and hasattr(obj, "_fields")):
        raise ValueError(f"record names {path}, not a NamedTuple")
    return obj


def _decode(data, arrays: dict):
    if isinstance(data, list):
        return [_decode(v, arrays) for v in data]
    if not isinstance(data, dict):
        return data
    if "$f" in data:
        return float(struct.unpack("<d", bytes.fromhex(data["$f"]))[0])
    if "$s" in data:
        return arrays[f"a{data['$s']}"][()]
    if "$a" in data:
        return arrays[f"a{data['$a']}"]
    if "$t" in data:
        return tuple(_decode(v, arrays) for v in data["$t"])
    if "$d" in data:
        return {_decode(k, arrays): _decode(v, arrays) for k, v in data["$d"]}
    cls = _class(data["$nt"])
    return cls(*(_decode(v, arrays) for v in data["v"]))


def _atomic_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class Checkpoint:
    """A checkpoint folder bound to one job's manifest.

    Args:
        folder: the folder (created if missing, parents included).
        kind: what kind of job (e.g. ``"mc"``); part of the manifest.
        fields: the job's defining values (JSON-able: str, int, float, bool, lists, dicts).
        resume: continue a checkpoint already in ``folder``. Without it, a folder that holds
            a checkpoint is refused (its work would be overwritten or mixed in).
        flag: how messages name the folder (e.g. ``"--checkpoint"``).

    Raises:
        ManifestMismatch: ``resume`` and the stored manifest differs (fields named).
        ValueError: the folder holds a checkpoint and ``resume`` is false; the folder is a
            file; the stored manifest is unreadable.
        OSError: the folder cannot be created or written.
    """

    def __init__(self, folder, kind: str, fields: dict, *, resume: bool = False,
                 flag: str = "checkpoint"):  # fmt: skip
        self.folder = Path(folder)
        self.flag = flag
        #: Names of the blocks found corrupt (and deleted) by :meth:`load`.
        self.corrupt: list[str] = []
        #: Stage records read back by :meth:`stage` (the rest were computed).
        self.restored: list[str] = []
        # As stored: JSON-normalised (tuples are lists), so a resume compares like with like.
        self.fields = json.loads(_canonical({"kind": kind, "format": FORMAT, **fields}))
        self.hash = manifest_hash(self.fields)
        label = f"{flag} {folder}"
        if self.folder.exists() and not self.folder.is_dir():
            raise ValueError(f"{label}: is a file, not a folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        for stale in self.folder.glob(".*.tmp"):  # left by a write that was killed mid-way
            stale.unlink(missing_ok=True)
        manifest = self.folder / "manifest.json"
        if manifest.exists():
            try:
                stored = json.loads(manifest.read_text(encoding="utf-8"))
                stored_fields = stored["fields"]
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise ValueError(f"{label}: unreadable manifest.json ({err})") from None
            if not resume:
                raise ValueError(
                    f"{label}: holds a checkpoint already; add --resume to continue it, or "
                    "choose an empty folder"
                )
            if stored_fields != self.fields:
                diff = _differences(stored_fields, self.fields)
                raise ManifestMismatch(
                    f"{label}: the checkpoint is of another job; differs in "
                    + "; ".join(diff)
                    + " (run with the checkpoint's settings, or use another folder)"
                )
        else:
            payload = {"fields": self.fields, "hash": self.hash}
            _atomic_bytes(manifest, (json.dumps(payload, indent=2) + "\n").encode())

    # ----------------------------------------------------------------------------------------

    def path(self, name: str) -> Path:
        """The file of block ``name``.

        Args:
            name: the block's name (from the global index of its first trajectory).

        Returns:
            Its path in the checkpoint folder.
        """
        return self.folder / f"{name}.blk"

    def save(self, name: str, arrays: dict) -> None:
        """Write block ``name`` (``{key: array}``) atomically, with its checksum.

        Args:
            name: the block's name.
            arrays: ``{key: numpy array}`` of the block's results.
        """
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]
        payload = buf.getvalue()
        digest = hashlib.sha256(payload).hexdigest()
        header = b"%s %s %d %s\n" % (_MAGIC, digest.encode(), len(payload), self.hash.encode())
        _atomic_bytes(self.path(name), header + payload)

    def load(self, name: str) -> dict | None:
        """Block ``name``'s arrays, or ``None`` if it is missing, corrupt or of another job.

        A corrupt file (bad header, wrong length or checksum, another manifest's hash) is
        deleted and counted in :attr:`corrupt`, so its work is recomputed.

        Args:
            name: the block's name.

        Returns:
            ``{key: numpy array}``, or ``None``.
        """
        path = self.path(name)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            header, payload = data.split(b"\n", 1)
            magic, digest, length, job = header.split(b" ")
            ok = (
                magic == _MAGIC
                and int(length) == len(payload)
                and job.decode() == self.hash
                and hashlib.sha256(payload).hexdigest() == digest.decode()
            )
            if ok:
                with np.load(io.BytesIO(payload), allow_pickle=False) as npz:
                    return {k: npz[k] for k in npz.files}
        except (ValueError, OSError, UnicodeDecodeError):
            pass
        self.corrupt.append(name)
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        return None

    def names(self) -> list[str]:
        """Names of the block files present (not yet verified), sorted."""
        return sorted(p.name[:-4] for p in self.folder.glob("*.blk"))

    # ----------------------------------------------------------------------------------------
    # Stage records: a whole structured result per block file

    def save_record(self, name: str, value) -> None:
        """Write ``value`` (see the module docstring for what it may hold) as block ``name``.

        Args:
            name: the block's name (file ``name.blk`` in the folder).
            value: the result to store.

        Raises:
            TypeError: ``value`` holds something a record cannot (an object not of jaxtma,
                a set, ...), before anything is written.
        """
        arrays: list = []
        tree = json.dumps(_encode(value, arrays), separators=(",", ":"), allow_nan=False)
        blob = {_RECORD: np.frombuffer(tree.encode(), np.uint8)}
        blob.update({f"a{i}": a for i, a in enumerate(arrays)})
        self.save(name, blob)

    def load_record(self, name: str):
        """The value stored by :meth:`save_record` as ``name``, or :data:`MISSING`.

        A missing, corrupt or unreadable record is :data:`MISSING` (a corrupt file is deleted
        and counted in :attr:`corrupt`, as by :meth:`load`).

        Args:
            name: the block's name, as given to :meth:`save_record`.

        Returns:
            The decoded value (arrays as numpy arrays), or :data:`MISSING`.
        """
        data = self.load(name)
        if data is None:
            return MISSING
        try:
            tree = json.loads(data.pop(_RECORD).tobytes().decode())
            return _decode(tree, data)
        except (KeyError, ValueError, TypeError, AttributeError, ImportError) as err:
            # Checksummed, so written like this: a record of another code version. Redo it.
            self.corrupt.append(f"{name} ({type(err).__name__})")
            self.path(name).unlink(missing_ok=True)
            return MISSING

    def stage(self, name: str, compute):
        """``compute()``'s result, read from record ``name`` when a finished one is there.

        Otherwise ``compute()`` runs and its result is saved as ``name`` (atomically) before it
        is returned, so an interruption loses at most the stage that was running.

        Args:
            name: the record's block name.
            compute: callable of no arguments returning the stage's result (a value
                :meth:`save_record` accepts).

        Returns:
            The stored result, or ``compute()``'s.

        Raises:
            TypeError: ``compute()``'s result holds something a record cannot (as
                :meth:`save_record`); nothing is saved.
        """
        value = self.load_record(name)
        if value is not MISSING:
            self.restored.append(name)
            return value
        value = compute()
        self.save_record(name, value)
        return value
