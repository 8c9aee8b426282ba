"""Files in and out at the edges of the product: checked paths, atomic writes, one-line errors.

Every command reads its inputs and writes its outputs through these helpers, so that

- an output path that is a directory, a device (``/dev/full``, ``/dev/null``) or lies in a folder
  that does not exist is refused before any work is done (nothing is created at the root by
  surprise);
- an input path that exists but is not a regular file (``/dev/zero``, a folder) is named as such,
  not as "does not exist";
- summaries and tables are written atomically (temporary file in the same folder, fsync, rename):
  a full disk or a crash leaves the previous file or none, never a truncated one;
- an ``OSError`` becomes one line naming the path and the system's reason (:func:`os_error_line`).
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path


class PathError(ValueError):
    """An input or output path that cannot be used; the message is one line naming it."""


def os_error_line(exc: OSError, path=None) -> str:
    """``cannot write /x/summary.json: No space left on device`` style text for an OSError."""
    where = path if path is not None else (exc.filename or "")
    reason = exc.strerror or type(exc).__name__
    if exc.errno == errno.ENOSPC:
        reason = "No space left on device (disk full)"
    return f"{where}: {reason}" if where else reason


def check_input_file(path, what: str = "file") -> Path:
    """The path of a readable regular file, or PathError naming what is wrong with it."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise PathError(f"{what} {p} does not exist") from None
    except OSError as exc:
        raise PathError(f"{what} {os_error_line(exc, p)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise PathError(f"{what} {p} is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise PathError(f"{what} {p} is not a regular file (a device, pipe or socket)")
    return p


def check_output_file(path, what: str = "output") -> Path:
    """The path a file may be written to, or PathError.

    Refused: an existing directory or anything but a regular file (devices such as ``/dev/full``),
    a path ending in ``/``, a parent folder that does not exist or is not a folder.
    """
    text = os.fspath(path)
    p = Path(text)
    if text.endswith(os.sep) or p.is_dir():
        raise PathError(f"{what} {text} is a directory; give a file name")
    if p.exists() or p.is_symlink():
        try:
            st = p.stat()
        except OSError as exc:
            raise PathError(f"{what} {os_error_line(exc, p)}") from None
        if not stat.S_ISREG(st.st_mode):
            raise PathError(f"{what} {p} is not a regular file (a device, pipe or socket)")
    parent = p.parent
    if not parent.exists():
        raise PathError(f"{what} {p}: folder {parent} does not exist")
    if not parent.is_dir():
        raise PathError(f"{what} {p}: {parent} is not a folder")
    return p


def check_output_dir(path, what: str = "output folder", note=None) -> Path:
    """A folder outputs may be written into (created with its parents if missing), or PathError.

    ``note(text)`` (e.g. a print to stderr) is told when folders above the output folder itself
    had to be created, so that a typo in an absolute path does not silently create folders at
    the root.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise PathError(f"{what} {p} exists and is not a folder")
    missing_parents = []
    for anc in p.parents:  # the first existing ancestor must be a folder
        if anc.exists():
            if not anc.is_dir():
                raise PathError(f"{what} {p}: {anc} is not a folder")
            break
        missing_parents.append(anc)
    if missing_parents and note is not None:
        note(f"creating {missing_parents[-1]} (did not exist) for {what} {p}")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PathError(f"cannot create {what} {os_error_line(exc, p)}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise PathError(f"{what} {p} is not writable")
    return p


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: temp file in the same folder, fsync, rename.

    On any OSError (ENOSPC, EROFS, ...) the temporary file is removed, ``path`` is untouched and
    the error propagates.
    """
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    _fsync_dir(p.parent)
    return p


def atomic_write_text(path, text: str) -> Path:
    """Write ``text`` as UTF-8 to ``path`` atomically (see :func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def read_jsonl(path) -> list:
    """The records of a JSON-lines file written by :func:`append_jsonl`, in order; [] if it does
    not exist. A line that does not parse (the torn last line of an interrupted job) is skipped."""
    import json

    p = Path(path)
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def append_jsonl(path, record: dict) -> None:
    """Append ``record`` as one JSON line to ``path`` and fsync it (results of a resumable job).

    A crash loses at most the line being written; readers skip a torn last line.
    """
    import json

    with open(path, "a") as fh:
        fh.write(json.dumps(record, sort_keys=True) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
