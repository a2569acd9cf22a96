"""Atomic file writes: a crash never leaves a half-written file behind under the final name."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it is renamed onto ``path`` only if the block succeeds."""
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
