"""Atomic file writes: a reader never sees a half-written file, a crash leaves only a stray temp."""
from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import OverwriteError

_CHUNK = 1 << 20
_UMASK = os.umask(0)  # read once: mkstemp makes 0600 files, shards must be readable like open()'s
os.umask(_UMASK)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, streamed (shards can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def _publish(tmp: Path, path: Path, overwrite: bool) -> None:
    """Move tmp to path; with overwrite=False only an identical existing file is accepted."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)  # atomic create-if-absent: two writers cannot both win
    except FileExistsError:
        if sha256_file(path) != sha256_file(tmp):
            raise OverwriteError(path) from None
        # Same bytes: nothing to do.
    except OSError:  # filesystem without hard links: best-effort check then replace
        if path.exists() and sha256_file(path) != sha256_file(tmp):
            raise OverwriteError(path) from None
        os.replace(tmp, path)
        return
    tmp.unlink()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success move it into place, on error delete it.

    The temp lives in the same folder so the final `os.replace` is a rename on one filesystem.
    With overwrite=False an existing file with different content raises OverwriteError (an
    identical one is left as is).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o666 & ~_UMASK)
    try:
        yield tmp
        with open(tmp, "rb+") as f:  # data on disk before the rename makes it visible
            os.fsync(f.fileno())
        _publish(tmp, path, overwrite)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
