"""Atomic file writes: a crash never leaves a half-written file behind under the final name."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG)
"""Errors of writing a file (a full disk, a quota, a read-only or forbidden place)."""


def naming(e: OSError, path: str | Path) -> OSError:
    """``e`` with ``path`` as its file name where it names none (a write() or fsync() on a full disk names no file)."""
    if e.filename is None and e.errno is not None:
        return OSError(e.errno, e.strerror or os.strerror(e.errno), str(path))
    return e


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it is renamed onto ``path`` only if the block succeeds. A write error
    that names no file (a full disk's) is raised naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.is_file():
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp_path, path)
    except OSError as e:
        raise naming(e, path) from None
    finally:
        tmp_path.unlink(missing_ok=True)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_writable(folder: str | Path, option: str) -> Path:
    """Make sure files can be written in ``folder`` (or, if it does not exist yet, that its nearest existing
    parent lets it be created), before any long work, without creating anything; a ConfigError naming the
    option and the reason otherwise."""
    from smv2d.errors import ConfigError

    folder = Path(folder)
    probe_in = folder
    while not probe_in.exists() and probe_in != probe_in.parent:
        probe_in = probe_in.parent
    try:
        if not probe_in.is_dir():
            raise NotADirectoryError(20, "not a directory", str(probe_in))
        fd, probe = tempfile.mkstemp(prefix=".smv2d-write-check.", dir=probe_in)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        where = f": {e.filename}" if e.filename and str(e.filename) != str(folder) else ""
        raise ConfigError(f"{option} {folder}: cannot write there ({e.strerror or type(e).__name__}{where})") from None
    return folder


@contextlib.contextmanager
def output_folder(folder: str | Path) -> Iterator[Path]:
    """Create ``folder`` (and its missing parents) for a command's outputs. If the block fails, what this created
    is removed again, so a failed evaluation leaves no empty or partial folder behind (a folder that existed is left
    as it was); a write error that names no file (a full disk's, from a library's writer) is raised naming
    ``folder``."""
    folder = Path(folder)
    created = [p for p in (folder, *folder.parents) if not p.exists()]
    folder.mkdir(parents=True, exist_ok=True)
    try:
        yield folder
    except BaseException as e:
        if created:
            shutil.rmtree(created[-1], ignore_errors=True)
        if isinstance(e, OSError) and e.errno in WRITE_ERRNOS:
            raise naming(e, folder) from None
        raise
