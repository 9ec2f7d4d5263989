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

Nothing here knows about the Monte Carlo engine: a tuning study can keep one block per stage
(``Checkpoint.save("stage-global-ukf", {...})``) in the same way.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["FORMAT", "ManifestMismatch", "Checkpoint", "manifest_hash"]

#: Version of the checkpoint layout (part of every manifest).
FORMAT = 1
_MAGIC = b"JAXTMA-BLOCK"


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
        self.fields = {"kind": kind, "format": FORMAT, **fields}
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
                keys = sorted(set(stored_fields) | set(self.fields))
                diff = [
                    f"{k}: checkpoint {_short(stored_fields.get(k))}, "
                    f"now {_short(self.fields.get(k))}"
                    for k in keys
                    if stored_fields.get(k) != self.fields.get(k)
                ]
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
