"""Atomic file writing and the checks every reader shares.

Writers never leave a half-written file behind: the content goes to a
temporary file in the destination folder, which then replaces the target
with ``os.replace`` (atomic on POSIX and Windows when both are on the same
file system). Parent folders are created as needed.
"""

from __future__ import annotations

import os
import tempfile
from os import PathLike
from pathlib import Path

from effiscene.errors import FormatError, InputError

__all__ = ["atomic_write_bytes", "atomic_write_text", "check_file", "read_bytes", "read_text", "file_sha256"]

PathArg = str | PathLike[str]


def check_file(path: PathArg) -> Path:
    """Return ``path`` as a Path, or raise ``InputError(path, "no such file")``.

    A directory where a file is expected raises ``InputError(path, "is a
    directory, not a file")``.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file")
    if p.is_dir():
        raise InputError(p, "is a directory, not a file")
    return p


def read_bytes(path: PathArg) -> bytes:
    """Read a whole file after ``check_file``; an unreadable file raises InputError."""
    p = check_file(path)
    try:
        return p.read_bytes()
    except OSError as exc:  # permissions, I/O errors
        raise InputError(p, f"cannot read ({exc.strerror or exc})") from exc


def read_text(path: PathArg) -> str:
    """Read a text file (UTF-8, falling back to Latin-1); undecodable → FormatError."""
    data = read_bytes(path)
    if b"\x00" in data:
        raise FormatError(path, "not a text file (contains NUL bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def atomic_write_bytes(path: PathArg, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder + ``os.replace``).

    Creates missing parent folders. The file gets the permissions a plain
    ``open()`` would give it (0666 minus the umask), not ``mkstemp``'s 0600.
    Returns the final path.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return p


def atomic_write_text(path: PathArg, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def file_sha256(path: PathArg) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks (what records of a run's inputs hold)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
