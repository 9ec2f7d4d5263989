"""Output safety and JSON values: every file the command line writes, and how it is written.

Output files (every file the command line writes goes through :func:`atomic_writer`): the text
goes to a temporary file in the destination's folder and replaces the destination with
``os.replace`` only once it is complete, so a failure (or a bad row late in a streamed log)
leaves the destination as it was. A symbolic link is followed and its target replaced (the
link stays); a path that is or resolves to an input, a folder, a FIFO, a device, a socket or a
path ending in ``/`` is refused (:func:`check_output_path`). A replaced file keeps its mode; a
new one gets ``0666`` less the umask, as ``open`` would give it.

Folders a command creates for its figures (``--out``) are checked by
:func:`check_output_folder`, and files inside them by :func:`check_output_file`.

JSON values: :func:`read_json` reads a JSON file with a message naming it for any fault, and
:func:`to_jsonable` turns numpy/JAX values, NamedTuples and paths into plain JSON values.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
import tempfile
from pathlib import Path

import jax
import numpy as np

__all__ = [
    "check_output_path",
    "check_output_folder",
    "check_output_file",
    "atomic_writer",
    "atomic_write_text",
    "read_json",
    "to_jsonable",
]


# --------------------------------------------------------------------------------------------
# Output paths


def check_output_path(path, *, inputs=(), flag: str = "output") -> Path:
    """Check a file that is about to be written; returns the path that will be replaced.

    Rules (the same for every file the command line writes):

    * a path ending in ``/`` is refused (it names a folder, not a file), and so is a folder;
    * a symbolic link is followed: the file it points to is the one replaced (atomically), and
      the link is kept;
    * anything that exists and is not a regular file (a FIFO, a device, a socket) is refused;
    * a path that is, or resolves to, one of ``inputs`` (the same file by ``os.path.samefile``,
      so hard links and symlinks count) is refused: an output never overwrites an input;
    * the folder must exist and be writable.

    Args:
        path: the file to write (str or path-like).
        inputs: files the command reads (``None`` entries are skipped).
        flag: the option that named it, for the messages (``"--json"``).

    Returns:
        The resolved ``Path`` that will be replaced.

    Raises:
        ValueError: for a refused path (the message names ``flag`` and why).
        OSError: (``FileNotFoundError``, ``PermissionError``) for a missing or read-only
            folder.
    """
    text = os.fspath(path)
    label = f"{flag} {text}" if flag else text
    if text == "":
        raise ValueError(f"{flag}: empty path; give a file name")
    if text.endswith(("/", os.sep)) or (os.altsep and text.endswith(os.altsep)):
        raise ValueError(f"{label}: ends with '/'; give a file name, not a folder")
    target = Path(os.path.realpath(text))
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise NotADirectoryError(
            f"{label}: folder {_file_above(target)} is a file, not a folder"
        ) from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{label}: is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(
                f"{label}: is not a regular file (a FIFO, device or socket); refusing to write "
                "to it"
            )
    for source in inputs:
        if source is None:
            continue
        same = os.path.realpath(os.fspath(source)) == str(target)
        if not same and st is not None:
            try:
                same = os.path.samefile(os.fspath(source), target)
            except OSError:
                same = False
        if same:
            raise ValueError(
                f"{label}: is the input {os.fspath(source)}; choose another output file"
            )
    folder = target.parent
    if not folder.is_dir():
        if folder.exists():
            raise NotADirectoryError(f"{label}: folder {folder} is a file, not a folder")
        raise FileNotFoundError(f"{label}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"{label}: folder {folder} is not writable")
    _probe(folder, label)
    return target


def _file_above(path: Path) -> Path:
    """The nearest path above ``path`` that exists (the file a ``NotADirectoryError`` met)."""
    above = path.parent
    while not above.exists() and above != above.parent:
        above = above.parent
    return above


def _probe(folder: Path, label: str) -> None:
    """Create and delete a file in ``folder``, or raise ``PermissionError`` naming ``label``.

    ``os.access`` says yes to root everywhere, also where the file system refuses new files
    (``/proc``), so this is the only honest check.
    """
    try:
        fd, tmp = tempfile.mkstemp(prefix=".jaxtma-probe.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise PermissionError(
            f"{label}: cannot create a file in folder {folder} ({err.strerror or err})"
        ) from None
    os.close(fd)
    os.unlink(tmp)


def check_output_folder(path, flag: str) -> Path:
    """Check a folder a command will create (if missing) and write figures into.

    Args:
        path: the folder.
        flag: how messages name it (e.g. ``"--out"``).

    Returns:
        The folder, symbolic links resolved.

    Raises:
        ValueError: if ``path`` is empty or names an existing file (not a folder).
        OSError: if the nearest existing folder above it is not writable.
    """
    if not str(path).strip():
        raise ValueError(f"{flag}: empty path; give a folder")
    folder = Path(os.path.realpath(path))
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{flag} {path}: is a file, not a folder")
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{flag} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(f"{flag} {path}: folder {existing} is not writable")
    _probe(existing, f"{flag} {path}")
    return folder


def check_output_file(path, flag: str, *, inputs=(), created_folder=None) -> None:
    """:func:`check_output_path` of a file a command will write, possibly into a new folder.

    Args:
        path: the file.
        flag: how messages name it (e.g. ``"--json"``).
        inputs: files it must not replace (``None`` entries are skipped).
        created_folder: a folder the command creates before writing (its ``--out``); a file
            directly inside it may name a folder that does not exist yet.

    Raises:
        ValueError, OSError: naming the flag (see :func:`check_output_path`).
    """
    if created_folder is not None:
        parent = Path(os.path.realpath(path)).parent
        if parent == Path(os.path.realpath(created_folder)) and not parent.exists():
            if str(path).endswith(("/", os.sep)):
                raise ValueError(f"{flag} {path}: ends with '/'; give a file name, not a folder")
            return
    check_output_path(path, inputs=[p for p in inputs if p is not None], flag=flag)


# --------------------------------------------------------------------------------------------
# Atomic writes


def _umask() -> int:
    """The process umask (read from /proc where possible: ``os.umask`` has to set it to read)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_writer(path, *, inputs=(), flag: str = "output", binary: bool = False):
    """Context manager: a file handle whose content replaces ``path`` atomically on exit.

    The handle is UTF-8 text (newlines untranslated), or bytes with ``binary``. The text goes
    to a temporary file in the destination's folder (the symlink target's, for a link), which
    is flushed, fsynced and renamed over the destination only when the ``with`` block ends
    without an exception; on any exception it is deleted and the destination is left as it was
    (so nothing partial is ever visible). The new file gets the mode of the file it replaces,
    or ``0666`` less the umask for a new file (as ``open`` would give it); ownership is the
    writer's. The path is checked first (:func:`check_output_path`).

    Args:
        path: the file to replace (or create).
        inputs: paths of the command's input files, which the output may not be.
        flag: how messages name the path (e.g. ``"--json"``).
        binary: yield a bytes handle instead of a text one.

    Yields:
        The open temporary file.

    Raises:
        ValueError: for a refused path (:func:`check_output_path`).
        OSError: for a missing or read-only folder (:func:`check_output_path`), or from
            writing.
    """
    target = check_output_path(path, inputs=inputs, flag=flag)
    try:
        mode = stat.S_IMODE(os.stat(target).st_mode)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as err:  # the folder refuses new files: name the user's path, not the temp
        label = f"{flag} {os.fspath(path)}" if flag else os.fspath(path)
        raise PermissionError(
            f"{label}: cannot create a file in folder {target.parent} ({err.strerror or err})"
        ) from None
    try:
        opened = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="", encoding="utf-8")
        with opened as fh:
            yield fh
            fh.flush()
            os.fchmod(fh.fileno(), mode)
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path, text: str, *, inputs=(), flag: str = "output") -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_writer`).

    Every file the command line writes goes through :func:`atomic_writer`.

    Args:
        path: the file to replace (or create).
        text: its new content, written as UTF-8.
        inputs: paths of the command's input files, which the output may not be.
        flag: how messages name the path (e.g. ``"--json"``).

    Raises:
        ValueError: for a refused path (:func:`check_output_path`).
        OSError: if the folder does not exist or is not writable; ``path`` is then unchanged.
    """
    with atomic_writer(path, inputs=inputs, flag=flag) as fh:
        fh.write(text)


# --------------------------------------------------------------------------------------------
# JSON values


def read_json(path, what: str):
    """The JSON value of a UTF-8 file; every fault is a ``ValueError`` naming the file.

    Args:
        path: the file.
        what: what is being read, for the message of a value JSON cannot hold (e.g. ``"cannot
            read the parameters"``).

    Raises:
        ValueError: for a file that is not UTF-8 text or not valid JSON, or a value that
            cannot be read (e.g. a 5000-digit integer).
        OSError: if the file cannot be read.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a UTF-8 text file ({err.reason})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    except (ValueError, OverflowError, RecursionError) as err:  # e.g. a 5000-digit integer
        raise ValueError(f"{path}: {what}: {str(err)[:200]}") from None


def to_jsonable(obj):
    """Plain JSON value of ``obj``, for ``json.dumps``.

    Numpy/JAX scalars and arrays become numbers and nested lists, NamedTuples and dicts
    objects, lists and tuples lists, paths strings, dtypes their names. Non-finite floats
    (NaN, +-inf) become ``None`` (JSON ``null``); JSON has no infinities.

    Args:
        obj: the value to convert.

    Returns:
        A value of ``None``, bool, int, float, str, list and dict only.

    Raises:
        TypeError: for any other object.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        return {k: to_jsonable(v) for k, v in obj._asdict().items()}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (np.dtype, type)) and obj is not None:
        try:
            return np.dtype(obj).name
        except TypeError:
            return str(obj)
    if isinstance(obj, (np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(obj)
        if arr.dtype == np.bool_:
            return arr.tolist()
        if np.issubdtype(arr.dtype, np.integer):
            return arr.tolist()
        if np.issubdtype(arr.dtype, np.floating):
            return _clean_floats(arr.astype(np.float64).tolist())
        return to_jsonable(arr.tolist())
    raise TypeError(f"to_jsonable: cannot convert {type(obj).__name__}")


def _clean_floats(value):
    if isinstance(value, list):
        return [_clean_floats(v) for v in value]
    return value if math.isfinite(value) else None
